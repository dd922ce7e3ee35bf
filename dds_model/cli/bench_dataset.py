"""``dds bench-dataset``: the scaling figure of ``dds render-dataset`` (views/s against Ray workers here, and the
projection for N machines; ``dds_model.dataset.scaling``). Prints the numbers as JSON. Needs the ``dataset`` extra."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from dds_model.base.extras import require
from dds_model.cli.common import SENSOR_HELP, sensor_file


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("bench-dataset", help="views/s of dds render-dataset against Ray workers (a figure)")
    p.add_argument("--sensor", required=True, type=sensor_file, help=SENSOR_HELP)
    p.add_argument("--scenes", required=True, help="a folder of scene files (*.yaml), or a text file listing them")
    p.add_argument("--views", type=int, required=True, help="views per scene")
    p.add_argument("--views-config", help="viewpoint sampler YAML (default hemisphere)")
    p.add_argument("--seed", type=int, default=0, help="seed of the viewpoints and the noise (default 0)")
    p.add_argument("--shard-views", type=int, default=8, help="views per shard (default 8)")
    p.add_argument("--out", required=True, help="the figure to write (PNG)")
    p.add_argument("--cores", type=int, default=2, help="workers per machine in the projection (default 2)")
    p.add_argument("--json", help="also write the numbers here")
    return p


def run(args: argparse.Namespace) -> int:
    require("dataset", "dds bench-dataset")
    from dds_model.dataset.run import DatasetOptions
    from dds_model.dataset.scaling import measure_scaling, plot_scaling

    dataset = DatasetOptions(args.scenes, args.views, args.out, sensor=args.sensor, views_config=args.views_config,
                             seed=args.seed, shard_views=args.shard_views)  # fmt: skip
    numbers = measure_scaling(dataset)
    print(json.dumps(numbers, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(numbers, indent=1) + "\n")
    plot_scaling(numbers, dataset, args.out, args.cores)
    return 0
