"""Issue 27, item 5: memory bounded before the work: a checkpoint zip bomb is refused from the zip's directory (RSS
measured), ``--workers`` is bounded by the cores and the memory a worker needs."""

from __future__ import annotations

import os
import subprocess
import sys
import zipfile

import pytest

from tests.conftest import ROOT
from tests.test_robust import WALL_SCENE, cli

BOMB_BYTES = 3 * 1024**3  # what the bomb's one entry inflates to
RSS_BOUND_KIB = 1_500_000  # torch + Mitsuba imported are about 0.7 GB; the bomb inflated would be 3 GB more


def rss_run(*argv) -> tuple[subprocess.CompletedProcess, int]:
    """``dds ARGV`` in a child; (the run, its peak RSS in KiB: the child's own VmHWM. Not ru_maxrss: a child forked from
    a large pytest process keeps the parent's resident size as its maximum across exec, 2.4 GB late in the suite)."""
    code = ("import re, sys; from dds_model.cli import main; rc = main(sys.argv[1:]); "
            "print(re.search(r'VmHWM:\\s+(\\d+)', open('/proc/self/status').read()).group(1), file=sys.stderr); "
            "sys.exit(rc)")  # fmt: skip
    r = subprocess.run([sys.executable, "-c", code, *map(str, argv)], capture_output=True, text=True, cwd=ROOT,
                       timeout=600)  # fmt: skip
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 2 and "Traceback" not in r.stderr, (r.returncode, r.stderr[-2000:])
    return r, int(lines[1])


@pytest.fixture(scope="module")
def bomb(tmp_path_factory, small_sensor):
    """A real checkpoint whose largest tensor's record is replaced by 3 GB of zeros, deflated (about 3 MB)."""
    from dds_model.config import load_sensor
    from dds_model.data.checkpoint import save_checkpoint
    from dds_model.sim.pipeline import DDSPipeline

    folder = tmp_path_factory.mktemp("bomb")
    genuine = save_checkpoint(folder / "genuine.pt", DDSPipeline(load_sensor(small_sensor)))
    path = folder / "bomb.pt"
    with zipfile.ZipFile(genuine) as src, zipfile.ZipFile(path, "w") as dst:
        entries = src.infolist()
        target = max((e for e in entries if "/data/" in e.filename), key=lambda e: e.file_size)
        for e in entries:
            if e is target:
                info = zipfile.ZipInfo(e.filename)
                info.compress_type = zipfile.ZIP_DEFLATED
                with dst.open(info, "w", force_zip64=True) as fh:
                    chunk = bytes(64 * 1024**2)
                    for _ in range(BOMB_BYTES // len(chunk)):
                        fh.write(chunk)
            else:
                dst.writestr(e, src.read(e))
    if path.stat().st_size > 8 * 1024**2:
        path.unlink()
        raise AssertionError("the bomb did not deflate")
    return path


def test_a_checkpoint_zip_bomb_is_refused_in_little_memory(tmp_path, bomb):
    out = tmp_path / "out"
    r, rss = rss_run("simulate", "--model", bomb, "--scene", WALL_SCENE, "--out", out)
    line = r.stderr.splitlines()[0]
    assert str(bomb) in line and "larger than any DDS checkpoint" in line, line
    assert rss < RSS_BOUND_KIB, f"peak RSS {rss / 1e3:.0f} MB"
    r, rss = rss_run("export", bomb, "--out", tmp_path / "m.onnx")
    assert "larger than any DDS checkpoint" in r.stderr and rss < RSS_BOUND_KIB, (r.stderr, rss)
    assert list(tmp_path.iterdir()) == []


def test_workers_beyond_the_cores_are_refused_before_anything(tmp_path, capsys, small_sensor):
    cores = len(os.sched_getaffinity(0))
    out = tmp_path / "ds"
    for n in (cores + 1, 1024):
        line = cli(capsys, "render-dataset", "--sensor", small_sensor, "--scenes", WALL_SCENE.parent, "--views", "1",
                   "--workers", n, "--out", out)  # fmt: skip
        assert "--workers" in line and "at most" in line and f"{cores} cores" in line, line
    assert not out.exists()
