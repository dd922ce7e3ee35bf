"""``dds node``: the virtual depth camera from a launch file (docs/node.md)."""

from __future__ import annotations

import argparse

from dds_model.base.extras import require


def add_parser(subparsers) -> argparse.ArgumentParser:
    n = subparsers.add_parser("node", help="run the virtual depth camera from a launch file")
    n.add_argument("--launch", required=True, help="launch file (launch/*.yaml)")
    return n


def run(args: argparse.Namespace) -> int:
    require("node", "dds node")
    from dds_node.node import run_node

    return run_node(args.launch)
