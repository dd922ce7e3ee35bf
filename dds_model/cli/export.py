"""``dds export``: matching + post-processing of a checkpoint (or a sensor file) as one ONNX graph."""

from __future__ import annotations

import argparse

from dds_model.cli.common import SENSOR_HELP, options, sensor_file


def add_parser(subparsers) -> argparse.ArgumentParser:
    e = subparsers.add_parser("export", help="export matching + post-processing to ONNX")
    e.add_argument("checkpoint", nargs="?", help="checkpoint written by dds train")
    e.add_argument("--sensor", type=sensor_file, help=f"{SENSOR_HELP}, instead of a checkpoint")
    e.add_argument("--out", required=True, help="ONNX file to write")
    # Not ExportOptions.opset: importing onnx would slow every dds command's start by most of a second.
    e.add_argument("--opset", type=int, default=17, help="ONNX opset (default 17)")
    e.add_argument("--overwrite", action="store_true", help="replace an existing ONNX file")
    return e


def run(args: argparse.Namespace) -> int:
    from dds_export.onnx_export import ExportOptions, run_export

    return run_export(options(ExportOptions, args))
