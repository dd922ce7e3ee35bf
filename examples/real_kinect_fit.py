"""Fit DDS's noise to a real Kinect V1 frame: the floor's residual standard deviation per 0.25 m depth band.

    .venv/bin/python examples/real_kinect_fit.py [--frame F] [--out out/real_kinect] [--steps 40] [--doc docs/train.md]

Reads the raw NYU Depth V2 frame (default: the package's copy, ``dds_model/resources/real_kinect_frames``), fits the
floor plane, the noise three ways, and writes ``OUT/real_frame.md``, ``OUT/real_frame.json``,
``OUT/fitted_*.sensor.yaml`` and the plot; with ``--doc``, replaces the table between the markers in that file. What it
does, step by step: ``dds_model.studies.real_frame_fit``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dds_model import resources
from dds_model.studies.real_frame_fit import fit_real_frame

ROOT = Path(__file__).resolve().parents[1]
FRAME = resources.path(resources.NYU_FRAME)
PRESET = resources.sensor_preset("kinect_v1_paper")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frame", default=str(FRAME), help="raw NYU Depth V2 Kinect frame (PGM)")
    ap.add_argument("--out", default=str(ROOT / "out" / "real_kinect"), help="output folder")
    ap.add_argument("--steps", type=int, default=40, help="Adam steps of the noise fit")
    ap.add_argument("--lr", type=float, default=0.05, help="Adam lr on log sigma_n")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--sensor", default=str(PRESET), help="the sensor the capture holds (NYU's intrinsics replace its own)"
    )
    ap.add_argument("--plot", default=str(ROOT / "docs" / "images" / "train_real_frame.png"))
    ap.add_argument("--doc", default=None, help="markdown file whose real-frame table to replace")
    args = ap.parse_args(argv)
    out = Path(args.out)
    doc = Path(args.doc) if args.doc else None
    print(
        fit_real_frame(Path(args.frame), out, Path(args.plot), Path(args.sensor), args.steps, args.lr, args.seed, doc)
    )
    print(f"wrote {out / 'real_frame.md'}, {out / 'real_frame.json'}, {out}/fitted_*.sensor.yaml, {args.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
