"""Run ``dds diagnose`` on the real Kinect V1 frame (NYU Depth V2, ``../shared/data/real_kinect_frames``).

    .venv/bin/python scripts/real_kinect_diagnose.py [--out out/real_kinect_diagnosis] [--scale 2]

The frame's scene model is its floor plane (fitted as in ``real_kinect_fit.py``), so the capture folder keeps the
bottom rows where the floor fills at least FLOOR_ROW_SHARE of the row (rows 391 .. 479; the other rows are mostly
furniture the scene does not describe), and sets the few non-floor pixels there to 0 ("no data").
``--scale k`` keeps every k-th pixel of every k-th row (the depth values are untouched, so the device's disparity
lattice survives: 1/8 px of the full image is 1/(8k) px of the subsampled one) and scales the intrinsics and the
pattern's focal length to match; the rows above the floor are cropped (only cy moves).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

from real_kinect_fit import (  # noqa: E402
    FLOOR_BAND_M,
    FRAME,
    NYU_INTRINSICS,
    PLANE_SIZE_M,
    fit_floor,
    plane_depth,
    plane_pose,
    read_nyu_depth,
)

from dds_model.base.conventions import depth_m_to_mm_u16  # noqa: E402
from dds_model.config import load_sensor, parse_scene  # noqa: E402
from dds_model.data.io import CaptureWriter  # noqa: E402
from dds_model.diagnosis.diagnose import diagnose  # noqa: E402

FLOOR_ROW_SHARE = 0.8  # a row is kept when this share of its pixels is floor


def make_floor_capture(out: Path, scale: int = 1, frame: Path = FRAME, seed: int = 0) -> Path:
    """Write the real frame's floor pixels as a capture folder (see the module doc); returns the folder."""
    z = read_nyu_depth(frame)
    n, d = fit_floor(z, seed)
    zp = plane_depth(n, d, *z.shape)
    floor = np.isfinite(z) & np.isfinite(zp) & (np.abs(z - zp) < FLOOR_BAND_M)
    full = floor.mean(1) >= FLOOR_ROW_SHARE
    top = int(np.flatnonzero(~full)[-1]) + 1 if not full.all() else 0  # the rows below the last mostly-other row
    top += (-top) % scale  # keep the subsampling grid of the full image
    z = np.where(floor, z, 0.0)[top::scale, ::scale]
    top //= scale
    preset = load_sensor(ROOT / "configs" / "sensors" / "kinect_v1_paper.yaml")
    k = NYU_INTRINSICS
    sensor = preset.replace(
        name=f"kinect_v1_nyu_1_{scale}",
        width_px=z.shape[1],
        height_px=z.shape[0],
        fx_px=k["fx_px"] / scale,
        fy_px=k["fy_px"] / scale,
        cx_px=k["cx_px"] / scale,
        cy_px=k["cy_px"] / scale - top,
        pattern=preset.pattern.__class__(**{**preset.pattern.__dict__, "focal_px": preset.pattern.focal_px / scale}),
    )
    scene = parse_scene(
        {"objects": [{"name": "floor", "primitive": "plane", "size": [PLANE_SIZE_M, PLANE_SIZE_M],
                      "pose": plane_pose(n, d)}]},
        "real_kinect_floor",
    )  # fmt: skip
    if out.exists():
        shutil.rmtree(out)
    with CaptureWriter(out, sensor, scene) as w:
        w.add(0, 0, depth_m_to_mm_u16(z, z > 0), np.eye(3), np.zeros(3), [0, 0, 0, 1.0])
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "out" / "real_kinect_diagnosis"), help="report folder (replaced)")
    ap.add_argument("--scale", type=int, default=2, help="keep every k-th pixel (default 2)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    out = Path(args.out)
    cap = make_floor_capture(out.with_name(out.name + "_capture"), args.scale)
    if out.exists():
        shutil.rmtree(out)
    result = diagnose(cap, out, seed=args.seed)
    print(json.dumps({k: result[k] for k in ("cause", "parameters", "heldout_rmse_mm", "next")}, indent=1))
    print(json.dumps(result["structure"]["distinct_values"], indent=1))
    print(f"report: {out / 'report.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
