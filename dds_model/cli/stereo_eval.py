"""``dds stereo-eval``: the soft matcher against StereoBM / StereoSGBM on the Middlebury pairs (paper B.1)."""

from __future__ import annotations

import argparse

from dds_model import resources
from dds_model.cli.common import options

DEFAULT_DATA = resources.path(resources.MIDDLEBURY)  # the four pairs as shipped in the package (its NOTICE.md)
# dds_model.studies.stereo_eval's defaults and pair names, without importing torch (tests/cli/test_help.py).
DEFAULT_BETA, DEFAULT_MIN_ZNCC, DEFAULT_REPEATS = 15.0, 0.6, 5
PAIRS = ("tsukuba", "venus", "teddy", "cones")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``dds stereo-eval``."""
    parser.add_argument("--data", default=str(DEFAULT_DATA), help=f"Middlebury folder (default {DEFAULT_DATA})")
    parser.add_argument("--out", required=True, help="folder to write stereo_eval.{md,json,png} to")
    parser.add_argument("--beta", type=float, default=DEFAULT_BETA, help=f"softargmax beta (default {DEFAULT_BETA})")
    parser.add_argument(
        "--min-zncc",
        type=float,
        default=DEFAULT_MIN_ZNCC,
        help=f"soft matcher validity threshold (default {DEFAULT_MIN_ZNCC})",
    )
    parser.add_argument("--pairs", nargs="+", default=list(PAIRS), help=f"subset of {', '.join(PAIRS)} (default all)")
    parser.add_argument(
        "--repeats",
        type=int,
        default=DEFAULT_REPEATS,
        help=f"timed runs per method and pair (default {DEFAULT_REPEATS})",
    )
    parser.add_argument("--overwrite", action="store_true", help="replace an existing output folder")


def add_parser(subparsers) -> argparse.ArgumentParser:
    se = subparsers.add_parser("stereo-eval", help="the soft matcher against StereoBM / StereoSGBM on Middlebury")
    add_arguments(se)
    return se


def stereo_eval_options(args: argparse.Namespace):
    from dds_model.studies.stereo_eval import StereoEvalOptions

    return options(StereoEvalOptions, args, pairs=tuple(args.pairs))


def run(args: argparse.Namespace) -> int:
    from dds_model.studies.stereo_eval import run_stereo_eval

    return run_stereo_eval(stereo_eval_options(args))
