"""What the nuisance fit and a robust loss buy: the mismatched test scenarios, gains in floors of the score.

    OMP_NUM_THREADS=2 .venv/bin/python examples/diagnose_nuisance.py [--out out/diagnose_nuisance] [--only a,b]
        [--nuisance] [--seed-data K] [--effect-seed K] [--effect-room R] [--trim SHARE] [--circular] [--pattern P]
        [--sensor S]

Runs ``dds diagnose`` on the diagnosis scenarios' data the diagnosis did not make (the nuisance mismatch: real
pattern in the data, IR noise x1.3, reflectance -10 %, pose jitter; effects applied by numpy to the depth PNGs) and
prints one line per case: what was named, the fitted nuisance, the best candidate's paired gain in floors (the
rule's minimum is ``MIN_EFFECT_OF_FLOOR``) and, where an effect is hidden, that effect's own gain in floors
(``dds_model.studies.diagnose_tables.nuisance_rows``). ``--seed-data`` renders the nuisance-only rooms with other
seeds than the tests', ``--effect-seed`` / ``--effect-room`` the effects' captures (the floor's check on data it was
not calibrated on); ``--trim`` sets the effect fits' trimmed share (``diagnosis.fit.FIT_TRIM``); ``--circular`` runs
the IR effects of the project's own simulator instead (``make_measured``, where the smallest true gain was). A
measurement, not a test.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from dds_model import resources
from dds_model.diagnosis import fit as diagnose_fit
from dds_model.diagnosis.scenarios import scene, scene_b
from dds_model.studies.diagnose_tables import nuisance_rows

ROOT = Path(__file__).resolve().parents[1]
REAL_PATTERN = resources.path(resources.KINECT_PATTERN)
PRESET = resources.sensor_preset("kinect_v1_paper")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "out" / "diagnose_nuisance"))
    ap.add_argument("--only", help="comma-separated case labels")
    ap.add_argument("--nuisance", action="store_true", help="fit the IR noise level first")
    ap.add_argument(
        "--seed-data", type=int, help="first seed of the nuisance-only captures (one per case of NOTHING_HIDDEN)"
    )
    ap.add_argument("--trim", type=float, default=diagnose_fit.FIT_TRIM)
    ap.add_argument("--circular", action="store_true")
    ap.add_argument("--effect-seed", type=int, default=5, help="seed of the captures the effects are applied to")
    ap.add_argument("--effect-room", choices=("scene", "scene_b"), default="scene")
    ap.add_argument("--pattern", default=str(REAL_PATTERN), help="the real Kinect pattern image of the data")
    ap.add_argument("--sensor", default=str(PRESET), help="the nominal sensor file (default: the paper's Kinect V1)")
    args = ap.parse_args(argv)
    diagnose_fit.FIT_TRIM = args.trim  # the effect fits read it at call time
    out = Path(args.out)
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    rows = nuisance_rows(out, Path(args.pattern), Path(args.sensor), only=args.only, nuisance=args.nuisance,
                         seed_data=args.seed_data, effect_seed=args.effect_seed,
                         effect_room=scene_b if args.effect_room == "scene_b" else scene,
                         circular=args.circular)  # fmt: skip
    (out / "rows.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
