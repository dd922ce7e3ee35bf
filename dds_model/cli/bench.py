"""``dds bench``: DDS side by side with OpenCV StereoBM (docs/bench.md).

``python -m dds_model.cli.bench`` takes ``dds bench``'s options plus ``--scaling-only`` (only the size / disparity
sweep) and ``--plot`` (where the sweep's plot goes).
"""

from __future__ import annotations

import argparse

from dds_model.cli.common import CONFIGS, DOCS, options

DEFAULT_SENSOR = CONFIGS / "sensors" / "kinect_v1.yaml"
SCENE = CONFIGS / "scenes" / "tabletop.yaml"
SCALING_PLOT = DOCS / "images" / "bench_scaling.png"


def add_arguments(b: argparse.ArgumentParser) -> None:
    b.add_argument("--out", required=True, help="JSON file to write")
    b.add_argument("--sensor", default=None, help="sensor file (default: the Kinect V1 preset)")
    b.add_argument("--quick", action="store_true", help="small images and few repeats (CI)")
    b.add_argument("--repeats", type=int, default=None, help="timed repeats per figure")
    b.add_argument("--scaling", action="store_true", help="also sweep image size and disparities (plot)")
    b.add_argument("--overwrite", action="store_true", help="replace an existing JSON file (and plot)")


def add_parser(subparsers) -> argparse.ArgumentParser:
    b = subparsers.add_parser("bench", help="benchmark DDS side by side with OpenCV StereoBM")
    add_arguments(b)
    return b


def bench_options(args: argparse.Namespace):
    from dds_model.studies.bench import BenchOptions

    plot = getattr(args, "plot", SCALING_PLOT)
    return options(BenchOptions, args, sensor=args.sensor or DEFAULT_SENSOR, scene=SCENE, plot=plot)


def run(args: argparse.Namespace) -> int:
    from dds_model.studies.bench import run_bench

    return run_bench(bench_options(args))


def main(argv: list[str] | None = None) -> int:
    """``python -m dds_model.cli.bench``: errors as a traceback, like any script (``dds bench`` prints one line)."""
    from dds_model.studies.bench import run_scaling_only

    p = argparse.ArgumentParser(prog="python -m dds_model.cli.bench")
    add_arguments(p)
    p.add_argument("--scaling-only", action="store_true", help="only the sweep (JSON and plot)")
    p.add_argument("--plot", default=str(SCALING_PLOT), help="where --scaling writes its plot")
    args = p.parse_args(argv)
    return run_scaling_only(bench_options(args)) if args.scaling_only else run(args)


if __name__ == "__main__":
    raise SystemExit(main())
