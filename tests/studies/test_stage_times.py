"""``dds bench``'s per-stage section (dds_model/studies/stage_times.py) at 1/4 resolution: every stage has a time, the
derived rows are differences of measured ones, and the table lists them."""

from __future__ import annotations

from pathlib import Path

from dds_model.config import load_sensor
from dds_model.config.rescale import scaled_sensor
from dds_model.studies import stage_times

ROOT = Path(__file__).resolve().parents[2]


def test_every_stage_is_timed_and_the_stages_make_up_the_frame():
    sensor = scaled_sensor(load_sensor(ROOT / "configs/sensors/kinect_v1.yaml"), 4)
    r = stage_times.measure(sensor, ROOT / "configs/scenes/tabletop.yaml", repeats=2)
    ms = r["ms"]
    assert {key for key, _ in stage_times.ROWS} <= set(ms)
    assert all(v >= 0 for v in ms.values())
    assert ms["camera_rays_ms"] > 0 and ms["frame_ms"] > 0  # (no bound on a time: a shared machine's noise)
    assert ms["emitter_rays_ms"] == max(ms["trace_ms"] - ms["camera_rays_ms"], 0.0)
    assert abs(r["share_of_frame"]["frame_ms"] - 1.0) < 1e-12
    text = stage_times.table(r)
    assert all(label in text for _, label in stage_times.ROWS)
