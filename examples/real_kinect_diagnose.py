"""Run ``dds diagnose`` on the real Kinect V1 frame (NYU Depth V2, the package's ``real_kinect_frames``).

    .venv/bin/python examples/real_kinect_diagnose.py [--frame F] [--out out/real_kinect_diagnosis] [--scale 2]

The frame's scene model is its floor plane, so the capture folder keeps the bottom rows where the floor fills most
of the row; ``--scale k`` keeps every k-th pixel of every k-th row (``dds_model.studies.real_frame``).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from dds_model import resources
from dds_model.diagnosis.diagnose import diagnose
from dds_model.studies.real_frame import make_floor_capture

ROOT = Path(__file__).resolve().parents[1]
FRAME = resources.path(resources.NYU_FRAME)
PRESET = resources.sensor_preset("kinect_v1_paper")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frame", default=str(FRAME), help="raw NYU Depth V2 Kinect frame (PGM)")
    ap.add_argument("--out", default=str(ROOT / "out" / "real_kinect_diagnosis"), help="report folder (replaced)")
    ap.add_argument("--scale", type=int, default=2, help="keep every k-th pixel (default 2)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--sensor", default=str(PRESET), help="the sensor the capture holds (NYU's intrinsics replace its own)"
    )
    args = ap.parse_args(argv)
    out = Path(args.out)
    cap = make_floor_capture(out.with_name(out.name + "_capture"), Path(args.frame), Path(args.sensor), args.scale)
    if out.exists():
        shutil.rmtree(out)
    result = diagnose(cap, out, seed=args.seed)
    print(json.dumps({k: getattr(result, k) for k in ("cause", "parameters", "heldout_rmse_mm", "next")}, indent=1))
    print(json.dumps(result.structure["distinct_values"], indent=1))
    print(f"report: {out / 'report.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
