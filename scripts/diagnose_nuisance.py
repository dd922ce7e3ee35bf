"""What the nuisance fit and a robust loss buy: the mismatched test scenarios, gains in floors of the score.

    OMP_NUM_THREADS=2 .venv/bin/python scripts/diagnose_nuisance.py [--out out/diagnose_nuisance] [--only a,b]
        [--nuisance] [--seed-data K] [--effect-seed K] [--effect-room R] [--trim SHARE] [--circular]

Runs ``dds diagnose`` on ``tests/test_diagnose.py``'s data the diagnosis did not make (the nuisance mismatch: real
pattern in the data, IR noise x1.3, reflectance -10 %, pose jitter; effects applied by numpy to the depth PNGs) and
prints one line per case: what was named, the fitted nuisance, the best candidate's paired gain in floors (the
rule's minimum is ``MIN_EFFECT_OF_FLOOR``) and, where an effect is hidden, that effect's own gain in floors.
``--seed-data`` renders the nuisance-only rooms with other seeds than the tests', ``--effect-seed`` /
``--effect-room`` the effects' captures (the floor's check on data it was not calibrated on); ``--trim`` sets the
effect fits' trimmed share (``diagnose_fit.FIT_TRIM``); ``--circular`` runs the IR effects of the project's own
simulator instead (``make_measured``, where the smallest true gain was). A measurement, not a test.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dds_model.diagnosis import fit as diagnose_fit  # noqa: E402
from dds_model.diagnosis.diagnose import diagnose  # noqa: E402
from tests.test_diagnose import (  # noqa: E402
    NUMPY_HIDDEN,
    apply_in_numpy,
    draw,
    make_measured,
    make_mismatched,
    scene,
    scene_b,
)

CIRCULAR = ("ir_noise", "pattern_blur", "ambient_ir")


def cases(seed_data: int | None, effect_seed: int = 5, effect_room=scene):
    out = [(e, p, effect_seed, effect_room) for e, p in NUMPY_HIDDEN.items()]
    out.append(("lattice_1_12", {"steps_per_px": 12, "offset_px": 0.02}, effect_seed, effect_room))
    seeds = (11, 12, 13, 14) if seed_data is None else tuple(seed_data + k for k in range(4))
    out += [("-", {}, s, room) for room, s in zip((scene, scene, scene_b, scene_b), seeds, strict=True)]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "out" / "diagnose_nuisance"))
    ap.add_argument("--only", help="comma-separated case labels")
    ap.add_argument("--nuisance", action="store_true", help="fit the IR noise level first")
    ap.add_argument("--seed-data", type=int, help="first seed of the four nuisance-only captures")
    ap.add_argument("--trim", type=float, default=diagnose_fit.FIT_TRIM)
    ap.add_argument("--circular", action="store_true")
    ap.add_argument("--effect-seed", type=int, default=5, help="seed of the captures the effects are applied to")
    ap.add_argument("--effect-room", choices=("scene", "scene_b"), default="scene")
    args = ap.parse_args(argv)
    diagnose_fit.FIT_TRIM = args.trim
    out = Path(args.out)
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    rows = []
    todo = (
        [(e, draw(e), 123, scene) for e in CIRCULAR]
        if args.circular
        else cases(args.seed_data, args.effect_seed, scene_b if args.effect_room == "scene_b" else scene)
    )
    for i, (effect, params, seed, room) in enumerate(todo):
        if args.only and effect not in args.only.split(","):
            continue
        t0 = time.monotonic()
        if args.circular:
            data = make_measured(out / f"data{i}", {effect: params})
        else:
            data = make_mismatched(out / f"data{i}", seed, room)
            if effect != "-":
                apply_in_numpy(data, "disparity_quantization" if effect == "lattice_1_12" else effect, params)
        r = diagnose(data, out / f"report{i}", nuisance=args.nuisance)
        floor = r["heldout_score_mm"]["floor"]
        gains = {c["effect"]: round(c["significance"]["gain_mm"] / floor, 3) for c in r["candidates"]}
        best = max(gains, key=gains.get)
        row = {"case": effect, "room": room.__name__, "seed": seed, "named": [n["effect"] for n in r["named"]],
               "cause": r["cause"], "nuisance": (r["nuisance"] or {}).get("parameters"),
               "score_nominal_mm": r["nominal_heldout_score_mm"], "baseline_mm": r["heldout_score_mm"]["before"],
               "floor_mm": floor, "best": [best, gains[best]], "own_gain_floors": gains.get(effect),
               "p": {c["effect"]: c["significance"]["p"] for c in r["candidates"]},
               "fitted": r["parameters"], "gains_floors": gains, "s": round(time.monotonic() - t0)}  # fmt: skip
        rows.append(row)
        print(json.dumps(row), flush=True)
    (out / "rows.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
