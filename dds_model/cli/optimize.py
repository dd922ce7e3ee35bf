"""``dds optimize``: inverse problems through the simulator (paper 4.3, docs/inverse.md)."""

from __future__ import annotations

import argparse

from dds_model.cli.common import SENSOR_HELP, options, sensor_file

# dds_model.inverse.optimize.TASKS, without importing torch (tests/cli/test_help.py holds them equal).
TASKS = ("pose-for-precision", "pattern-for-scene", "pose-from-scan")
INITIALS = ("file", "icp")  # dds_model.inverse.optimize.INITIALS


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("optimize", help="solve an inverse problem through the simulator (scene pose, paper 4.3)")
    p.add_argument("--sensor", required=True, type=sensor_file, help=SENSOR_HELP)
    p.add_argument("--scene", required=True, help="scene file (the starting poses)")
    p.add_argument("--task", required=True, choices=TASKS, help="what to optimise")
    p.add_argument("--out", required=True, help="output folder (scene.yaml, sensor.yaml, history.csv, figures)")
    p.add_argument("--capture", help="pose-from-scan: the measured capture folder (frame 0 and its camera pose)")
    p.add_argument(
        "--object",
        action="append",
        help="the object to move (default: the scene's only object); pose-from-scan: repeat it for several, or "
        "'all' for every movable object (every object that is not a plane)",
    )
    p.add_argument("--steps", type=int, default=None, help="optimisation steps (default per task)")
    p.add_argument(
        "--lr",
        type=float,
        default=None,
        help="Adam's learning rate: degrees per step for poses, intensity for the pattern (default per task; "
        "not pose-from-scan, whose steps are Gauss-Newton's)",
    )
    p.add_argument("--seed", type=int, default=0, help="noise seed (pose-for-precision; pose-from-scan's simulation)")
    p.add_argument(
        "--no-global",
        action="store_true",
        help="pose-from-scan: no global stage over the rotation (a local descent from the start only)",
    )
    p.add_argument(
        "--initial",
        choices=INITIALS,
        default="file",
        help="pose-from-scan: 'icp' adds an open3d point-to-plane ICP start to the global stage's candidates "
        "(the lowest loss still wins; result.json's start_won says which did)",
    )
    p.add_argument(
        "--max-pixels",
        type=int,
        default=None,
        help="pose-from-scan: compare at most this many pixels, every k-th row and column of a larger frame "
        "(default 20000; 76800 keeps a 320 x 240 frame whole)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    return p


def run(args: argparse.Namespace) -> int:
    from dds_model.inverse.optimize import OptimizeOptions, run_optimize_cli

    return run_optimize_cli(options(OptimizeOptions, args))
