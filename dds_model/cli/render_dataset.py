"""``dds render-dataset``: a labelled dataset of many scenes and views, rendered on Ray (docs/dataset.md)."""

from __future__ import annotations

import argparse

from dds_model.base.extras import require
from dds_model.cli.common import SENSOR_HELP, options, sensor_file


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "render-dataset", help="render a labelled dataset of many scenes and views on Ray (shards)"
    )
    p.add_argument("--sensor", type=sensor_file, help=f"{SENSOR_HELP}; with --model it must be the model's")
    p.add_argument("--model", help="a dds train checkpoint or dds export ONNX file to render with (torch backend)")
    p.add_argument("--scenes", required=True, help="a folder of scene files (*.yaml), or a text file listing them")
    p.add_argument("--views", type=int, required=True, help="views per scene")
    p.add_argument("--views-config", help="viewpoint sampler YAML (orbit / hemisphere / poses; default hemisphere)")
    p.add_argument("--out", required=True, help="dataset folder (created, or resumed when it holds a manifest)")
    p.add_argument("--workers", type=int, default=None, help="Ray workers (default: what the cores and memory hold)")
    p.add_argument("--address", help="a Ray cluster's HOST:PORT on this machine (127.0.0.0/8; default: a local one)")
    p.add_argument("--seed", type=int, default=0, help="seed of the viewpoints and the noise (default 0)")
    p.add_argument("--shard-views", type=int, default=8, help="views per shard (default 8)")
    p.add_argument("--color", action="store_true",
                   help="also render the sensor's colour camera: KEY.rgb.png and KEY.depth_registered.png (on when "
                        "the sensor file sets color.enabled)")  # fmt: skip
    return p


def run(args: argparse.Namespace) -> int:
    require("dataset", "dds render-dataset")  # before any work: Ray is what renders
    from dds_model.dataset.run import DatasetOptions, run_render_dataset_cli

    return run_render_dataset_cli(options(DatasetOptions, args))
