"""``dds bench``: DDS side by side with OpenCV StereoBM (docs/bench.md); ``--scaling-only`` runs only the size /
disparity sweep (its JSON and plot). The node's frame rate (``bench-node``) and the dataset renderer's scaling
(``bench-dataset``) are subcommands of their own."""

from __future__ import annotations

import argparse

from dds_model.cli.common import DOCS, KINECT_PRESET, SENSOR_HELP, TABLETOP_SCENE, options, sensor_file

DEFAULT_SENSOR = KINECT_PRESET
SCENE = TABLETOP_SCENE
SCALING_PLOT = DOCS / "images" / "bench_scaling.png"


def add_arguments(b: argparse.ArgumentParser) -> None:
    b.add_argument("--out", required=True, help="JSON file to write")
    b.add_argument("--sensor", default=None, type=sensor_file, help=f"{SENSOR_HELP} (default: kinect_v1)")
    b.add_argument("--quick", action="store_true", help="small images and few repeats (CI)")
    b.add_argument("--repeats", type=int, default=None, help="timed repeats per figure")
    b.add_argument("--scaling", action="store_true", help="also sweep image size and disparities (plot)")
    b.add_argument("--scaling-only", action="store_true", help="only the sweep (JSON and plot)")
    b.add_argument("--plot", default=str(SCALING_PLOT), help=f"where the sweep's plot goes (default {SCALING_PLOT})")
    b.add_argument("--overwrite", action="store_true", help="replace an existing JSON file (and plot)")
    b.add_argument("--diagnose", action="store_true",
                   help="also time dds diagnose on an 8-frame capture at the sensor's size (minutes)")  # fmt: skip


def add_parser(subparsers) -> argparse.ArgumentParser:
    b = subparsers.add_parser("bench", help="benchmark DDS side by side with OpenCV StereoBM")
    add_arguments(b)
    return b


def bench_options(args: argparse.Namespace):
    from dds_model.studies.bench import BenchOptions

    return options(BenchOptions, args, sensor=args.sensor or DEFAULT_SENSOR, scene=SCENE, plot=args.plot)


def run(args: argparse.Namespace) -> int:
    from dds_model.studies.bench import run_bench, run_scaling_only

    opts = bench_options(args)
    return run_scaling_only(opts) if args.scaling_only else run_bench(opts)
