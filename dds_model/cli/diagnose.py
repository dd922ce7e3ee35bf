"""``dds diagnose``: what the simulation gets wrong on measured data (docs/diagnosis.md)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from dds_model.cli.common import SENSOR_HELP, options, sensor_file

DEFAULT_TILE_PX = 12  # dds_model.diagnosis.diagnose.DEFAULT_TILE_PX, without importing torch (tests/cli/test_help.py)


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "diagnose", help="what the simulation gets wrong on measured data: residuals, cause, gain"
    )
    p.add_argument("capture", help="measured capture folder (docs/formats.md)")
    p.add_argument(
        "--out", required=True, help="report folder to create (diagnosis.json, sensor_extended.yaml, report.md)"
    )
    p.add_argument("--sensor", type=sensor_file,
                   help=f"nominal {SENSOR_HELP} (default: the capture folder's sensor.yaml)")  # fmt: skip
    p.add_argument(
        "--tile",
        type=int,
        default=DEFAULT_TILE_PX,
        help=f"tile size of the one-frame checkerboard split, px ({DEFAULT_TILE_PX})",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of every simulated noise draw (default 0)")
    p.add_argument("--effects", help="comma-separated extensions to consider (default: all registered)")
    p.add_argument(
        "--nuisance", action="store_true", help="fit the IR noise level first and compare effects against that "
        "baseline (diagnose_nuisance; off by default: on the tests' data it doubled the floor and halved true gains)"
    )  # fmt: skip
    return p


def run(args: argparse.Namespace) -> int:
    from dds_model.diagnosis.diagnose import DiagnoseOptions, run_diagnose

    result = run_diagnose(options(DiagnoseOptions, args))
    rm = result.heldout_score_mm
    named = " then ".join(n["effect"] for n in result.named)
    left = result.remainder
    rest = ""
    if named and left["unexplained"]:
        rest = f"; unexplained remainder, correlates with {left['correlates_with']}"
    print(f"cause: {result.cause} {json.dumps(result.parameters)}{' (named: ' + named + ')' if named else ''}{rest}  "
          f"held-out score {rm['before']} -> {rm['after']} mm (floor {rm['floor']} mm)  report: "
          f"{Path(args.out) / 'report.md'}")  # fmt: skip
    return 0
