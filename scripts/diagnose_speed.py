"""How long ``dds diagnose`` takes on a real-size capture: 640 x 480, 8 frames, an effect applied with numpy.

    OMP_NUM_THREADS=2 .venv/bin/python scripts/diagnose_speed.py [--scale 1] [--frames 8] [--effect E] [--out D]

Uses the paper's Kinect V1 (configs/sensors/kinect_v1_paper.yaml) at 1/scale resolution and the room of
``tests/test_diagnose.py`` (turning 12 deg and moving 10 cm across the frames), a hidden effect applied by numpy to
the depth PNGs (``--effect``: a depth scale 1.02, or lens distortion k1 0.015 as a radial disparity field). Prints
the simulation time, the diagnosis time, the cause and its parameters, and the torch thread count (the target is on
2 cores). A benchmark, not a test: the time depends on the machine and on what else runs on it.
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dds_model.config import load_sensor, save_sensor  # noqa: E402
from dds_model.diagnose import diagnose  # noqa: E402
from dds_model.io import read_png_u16, write_png_u16  # noqa: E402
from dds_model.simulate import simulate_capture  # noqa: E402
from tests.conftest import small_kinect  # noqa: E402
from tests.test_diagnose import FRAME_PERIOD_NS, scene  # noqa: E402

HIDDEN = {"depth_scale": {"scale": 1.02}, "lens_distortion": {"k1": 0.015}}  # applied by numpy to the depth PNGs


def apply(z: np.ndarray, sensor, effect: str) -> np.ndarray:
    """A hidden effect on one depth image (mm, 0 invalid), outside the registry's code."""
    p = HIDDEN[effect]
    if effect == "depth_scale":
        return z * p["scale"]
    v, u = np.mgrid[: z.shape[0], : z.shape[1]]
    x, y = (u - sensor.cx_px) / sensor.fx_px, (v - sensor.cy_px) / sensor.fy_px
    fb_mm = sensor.focal_baseline * 1000.0
    return fb_mm / (fb_mm / np.where(z > 0, z, 1.0) - x * sensor.fx_px * p["k1"] * (x * x + y * y))


def poses(n: int):
    out = []
    for i in range(n):
        yaw = math.radians(-6 + 12 * i / max(n - 1, 1))
        c, s = math.cos(yaw), math.sin(yaw)
        out.append((np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]), np.array([0.1 * i / max(n - 1, 1) - 0.05, 0, 0])))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scale", type=int, default=1, help="1/scale of the 640 x 480 sensor (default 1)")
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--effect", choices=sorted(HIDDEN), default="depth_scale", help="the hidden effect")
    ap.add_argument("--out", default=str(ROOT / "out" / "diagnose_speed"))
    args = ap.parse_args(argv)
    out = Path(args.out)
    shutil.rmtree(out, ignore_errors=True)
    sensor = load_sensor(ROOT / "configs" / "sensors" / "kinect_v1_paper.yaml")
    if args.scale > 1:
        sensor = small_kinect(sensor, args.scale)
    t0 = time.monotonic()
    data = simulate_capture(sensor, scene(), out / "data", poses=poses(args.frames), seed=1,
                            stamps_ns=[i * FRAME_PERIOD_NS for i in range(args.frames)])  # fmt: skip
    save_sensor(sensor, data / "sensor.yaml")
    for png in sorted((data / "depth").glob("*.png")):
        z = read_png_u16(png, png, "depth").astype(np.float64)
        write_png_u16(png, np.where(z > 0, np.round(apply(z, sensor, args.effect)), 0).astype(np.uint16))
    t1 = time.monotonic()
    result = diagnose(data, out / "report")
    t2 = time.monotonic()
    print(f"{sensor.width_px} x {sensor.height_px}, {args.frames} frames, torch threads {torch.get_num_threads()}, "
          f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}: simulate {t1 - t0:.0f} s, diagnose {t2 - t1:.0f} s; "
          f"cause {result['cause']} {result['parameters']} (hidden: {args.effect} {HIDDEN[args.effect]})")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
