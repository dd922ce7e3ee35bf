"""How long ``dds diagnose`` takes on a real-size capture: 640 x 480, 8 frames, an effect applied with numpy.

    OMP_NUM_THREADS=2 .venv/bin/python scripts/diagnose_speed.py [--scale 1] [--frames 8] [--effect E] [--out D]

Uses the paper's Kinect V1 (configs/sensors/kinect_v1_paper.yaml) at 1/scale resolution and the room of
``tests/test_diagnose.py`` (turning 12 deg and moving 10 cm across the frames), a hidden effect applied by numpy to
the depth PNGs (``--effect``: a depth scale 1.02; lens distortion k1 0.015 as a radial disparity field; the
device's 1/8 px disparity lattice (offset 0.05 px); a time ramp of the depth scale, 0.02 / min; a radial depth
field, z (1 + 0.02 r^2) with r the normalised image radius). Prints the simulation time, the diagnosis time, the
cause and its parameters, the torch thread count (the target is on 2 cores) and the load average before and after
(the machine is shared). ``--nuisance`` adds the nuisance fit. A benchmark, not a test: the time
depends on the machine and on what else runs on it.

Measured (the shared 2-core machine, OMP_NUM_THREADS=2, 640 x 480, 8 frames, no nuisance), under load 1.7 .. 3.5:
the lattice 79 s, the time ramp 173 s, the radial field 275 s; with the machine nearly idle (load 0.3 .. 1.6): 43 s,
53 s, 53 s. The same answers both times, each right: steps 8, offset 0.0497 px; 0.0201 / min; corner knots 1.018,
centre 0.999 (of 1.02 / 1.0).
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
from dds_model.data.io import read_png_u16, write_png_u16  # noqa: E402
from dds_model.data.simulate import simulate_capture  # noqa: E402
from dds_model.diagnosis.diagnose import diagnose  # noqa: E402
from tests.conftest import small_kinect  # noqa: E402
from tests.test_diagnose import FRAME_PERIOD_NS, scene  # noqa: E402

# Applied by numpy to the depth PNGs; the lattice's steps are per px of the full-size image (scaled with --scale).
HIDDEN = {
    "depth_scale": {"scale": 1.02},
    "lens_distortion": {"k1": 0.015},
    "disparity_quantization": {"steps_per_px": 8, "offset_px": 0.05},
    "temporal_drift": {"rate_per_min": 0.02},
    "radial_field": {"k": 0.02},
}
# What each hidden effect should be named as ("radial_field" is a smooth multiplier no single extension is: the
# depth field's knots or a radial distortion both describe it).
EXPECTED = {"radial_field": ("depth_distortion_field", "lens_distortion")}


def apply(z: np.ndarray, sensor, effect: str, frame: int = 0, scale: int = 1) -> np.ndarray:
    """A hidden effect on one depth image (mm, 0 invalid) of frame ``frame``, outside the registry's code."""
    p = HIDDEN[effect]
    fb_mm = sensor.focal_baseline * 1000.0
    d = fb_mm / np.where(z > 0, z, 1.0)
    v, u = np.mgrid[: z.shape[0], : z.shape[1]]
    x, y = (u - sensor.cx_px) / sensor.fx_px, (v - sensor.cy_px) / sensor.fy_px
    if effect == "depth_scale":
        return z * p["scale"]
    if effect == "lens_distortion":
        return fb_mm / (d - x * sensor.fx_px * p["k1"] * (x * x + y * y))
    if effect == "disparity_quantization":
        n, off = p["steps_per_px"] * scale, p["offset_px"] / scale
        return fb_mm / (np.round((d - off) * n) / n + off)
    if effect == "temporal_drift":
        return z * (1.0 + p["rate_per_min"] * frame * FRAME_PERIOD_NS * 1e-9 / 60.0)
    r2 = (x * x + y * y) / float(np.max(x * x + y * y))
    return z * (1.0 + p["k"] * r2)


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
    ap.add_argument("--nuisance", action="store_true", help="fit the IR noise level first")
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
    for i, png in enumerate(sorted((data / "depth").glob("*.png"))):
        z = read_png_u16(png, png, "depth").astype(np.float64)
        z2 = apply(z, sensor, args.effect, i, args.scale)
        write_png_u16(png, np.where(z > 0, np.round(z2), 0).astype(np.uint16))
    t1 = time.monotonic()
    load0 = os.getloadavg()
    result = diagnose(data, out / "report", nuisance=args.nuisance)
    t2 = time.monotonic()
    load1 = os.getloadavg()
    named = [(n["effect"], n["parameters"]) for n in result["named"]]
    right = result["cause"] in EXPECTED.get(args.effect, (args.effect,))
    print(f"{sensor.width_px} x {sensor.height_px}, {args.frames} frames, torch threads {torch.get_num_threads()}, "
          f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}: simulate {t1 - t0:.0f} s, diagnose {t2 - t1:.0f} s "
          f"(load average {load0[0]:.1f} before, {load1[0]:.1f} after, {load1[1]:.1f} over 5 min); "
          f"hidden: {args.effect} {HIDDEN[args.effect]}; cause {result['cause']} ({'right' if right else 'WRONG'}), "
          f"named {named}, nuisance {(result['nuisance'] or {}).get('parameters')}")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
