"""``dds realism``: a two-sample score between a set of real depth frames and a set of simulated ones."""

from __future__ import annotations

import argparse

from dds_model.cli.common import options


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("realism", help="how far simulated depth frames are from real ones, as distributions")
    p.add_argument("--real", required=True, help="folder of real depth PNGs (uint16 mm) or a capture folder")
    p.add_argument("--sim", required=True, help="folder of simulated depth PNGs or a capture folder")
    p.add_argument("--out", required=True, help="folder to write realism.json, report.md and patches.png to")
    p.add_argument("--seed", type=int, default=0, help="patch positions, halves and the classifier's seed (default 0)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    return p


def run(args: argparse.Namespace) -> int:
    from dds_model.studies.realism import RealismOptions, realism

    result = realism(options(RealismOptions, args))
    lo, hi = result["interval"]
    print(f"accuracy {result['accuracy']:.3f} (95 % {lo:.3f} .. {hi:.3f}, {result['patches']['test']} held-out "
          f"patches; 0.5: indistinguishable); wrote {args.out}/realism.json, report.md, patches.png")  # fmt: skip
    return 0
