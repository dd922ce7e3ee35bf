"""``dds bench --diagnose``: the option reaches the benchmark and its figures print as one line (the run itself
takes minutes: ``examples/diagnose_speed.py`` and the README's table measure it)."""

from __future__ import annotations

import argparse

from dds_model.cli import bench as cli_bench
from dds_model.studies.bench import DIAGNOSE_TARGET_S, diagnose_line


def test_the_diagnose_option_reaches_the_benchmark_options():
    p = argparse.ArgumentParser()
    cli_bench.add_arguments(p)
    assert cli_bench.bench_options(p.parse_args(["--out", "b.json", "--diagnose"])).diagnose is True
    assert cli_bench.bench_options(p.parse_args(["--out", "b.json"])).diagnose is False


def test_the_diagnose_line_says_time_target_ratio_and_whether_it_was_right():
    m = {"image": [640, 480], "frames": 8, "diagnose_s": 151.4, "target_s": DIAGNOSE_TARGET_S,
         "vs_stereobm_frame": 12345.6, "cause": "depth_scale", "right": True, "load_before": 1.5,
         "load_after": 2.0}  # fmt: skip
    line = diagnose_line(m)
    assert "640 x 480, 8 frames: 151 s" in line and "target 180 s" in line and "12346 StereoBM frames" in line
    assert "(right)" in line
    assert "(WRONG)" in diagnose_line({**m, "right": False})
