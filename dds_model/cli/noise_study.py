"""``dds noise-study``: the sensor-noise protocol of paper 4.1 against the published Kinect models."""

from __future__ import annotations

import argparse

from dds_model import resources
from dds_model.cli.common import SENSOR_HELP, options, sensor_file

LATTICE_FILE = resources.path(resources.LATTICE_FILE)  # the real Kinect's depth values (package data)
NYU_FRAME = resources.path(resources.NYU_FRAME)  # the real Kinect frame (package data)


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "noise-study", help="the sensor-noise protocol of paper 4.1 against published Kinect models"
    )
    p.add_argument("--sensor", required=True, type=sensor_file, help=f"{SENSOR_HELP} (the first row)")
    p.add_argument(
        "--compare",
        action="append",
        default=[],
        metavar="SENSOR",
        type=sensor_file,
        help="another sensor file or preset to add as a row, labelled by its name (e.g. kinect_v1_paper); repeatable",
    )
    p.add_argument("--fitted", action="append", default=[], metavar="SENSOR",
                   help="a fitted sensor file (from dds train) to add as a row; repeatable")  # fmt: skip
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--no-quantized", action="store_true", help="skip the 1/8 px lattice part")
    p.add_argument(
        "--quick",
        action="store_true",
        help="a reduced study that runs in well under a minute (3 distances, 3 tilts, walls at 1/4 size)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    return p


def run(args: argparse.Namespace) -> int:
    from dds_model.studies.noise_study import NoiseStudyOptions, run_noise_study_cli

    opts = options(NoiseStudyOptions, args, lattice_file=LATTICE_FILE, nyu_frame=NYU_FRAME, compare=tuple(args.compare),
                   fitted=tuple(args.fitted), quantized=not args.no_quantized)  # fmt: skip
    return run_noise_study_cli(opts)
