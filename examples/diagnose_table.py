"""The hidden-effect table of the README: run ``dds diagnose`` on the test suite's scenarios and print markdown.

    .venv/bin/python examples/diagnose_table.py [--out out/diagnose_table] [--mismatch] [--pattern P] [--sensor S]

Uses the diagnosis scenarios (``dds_model.diagnosis.scenarios``: 160 x 120 Kinect, four frames of a floor / wall /
box / ball scene, 20 s apart) and their seeded magnitudes: one row per hidden effect, nothing hidden, the ripple and
two effects. With ``--mismatch``, the table of data the diagnosis did not make: the nuisance mismatch (IR noise x1.3,
reflectance -10 %, pose jitter 2 mm / 0.2 deg, the real Kinect pattern of ``--pattern``) with each effect applied by
numpy to the depth PNGs, nothing hidden (two rooms, five seeds each) and a 1/12 px lattice (not a step choice).
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

from dds_model import resources
from dds_model.studies.diagnose_tables import hidden_table, mismatch_table

ROOT = Path(__file__).resolve().parents[1]
REAL_PATTERN = resources.path(resources.KINECT_PATTERN)
PRESET = resources.sensor_preset("kinect_v1_paper")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "out" / "diagnose_table"))
    ap.add_argument("--only", help="comma-separated case labels (prefixes) to run")
    ap.add_argument("--mismatch", action="store_true", help="the table of data the diagnosis did not make")
    ap.add_argument("--pattern", default=str(REAL_PATTERN), help="the real Kinect pattern image (--mismatch)")
    ap.add_argument("--sensor", default=str(PRESET), help="the nominal sensor file (default: the paper's Kinect V1)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    preset = Path(args.sensor)
    rows = mismatch_table(out, Path(args.pattern), preset) if args.mismatch else hidden_table(out, preset, args.only)
    (out / "table.md").write_text("\n".join(rows) + "\n")
    print("\n".join(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
