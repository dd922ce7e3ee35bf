"""The hidden-effect table of the README: run ``dds diagnose`` on the test suite's scenarios and print markdown.

    .venv/bin/python scripts/diagnose_table.py [--out out/diagnose_table] [--mismatch]

Uses ``tests/test_diagnose.py``'s data generator (160 x 120 Kinect, four frames of a floor / wall / box / ball scene,
20 s apart) and its seeded magnitudes: one row per hidden effect, nothing hidden, the ripple and two effects. With
``--mismatch``, the table of data the diagnosis did not make: the nuisance mismatch (IR noise x1.3, reflectance
-10 %, pose jitter 2 mm / 0.2 deg) with each effect applied by numpy to the depth PNGs, nothing hidden (two rooms, two
seeds each) and a 1/12 px lattice (not a step choice).
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dds_model.data.io import read_png_u16, write_png_u16  # noqa: E402
from dds_model.diagnosis.diagnose import diagnose  # noqa: E402
from tests.test_diagnose import (  # noqa: E402
    HIDDEN,
    NUMPY_HIDDEN,
    apply_in_numpy,
    draw,
    make_measured,
    make_mismatched,
    scene,
    scene_b,
)


def fmt(params: dict) -> str:
    return ", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in params.items())


def ripple(folder: Path) -> None:
    for png in sorted((folder / "depth").glob("*.png")):
        z = read_png_u16(png, png, "depth").astype(np.float64)
        r = 1.0 + 0.02 * np.sin(2 * np.pi * np.arange(z.shape[1]) / 20.0)
        write_png_u16(png, np.where(z > 0, np.round(z * r[None]), 0).astype(np.uint16))


def mismatch_table(out: Path) -> list[str]:
    cases = [(e, p, 5, scene) for e, p in NUMPY_HIDDEN.items()]
    cases.append(("disparity_quantization", {"steps_per_px": 12, "offset_px": 0.02}, 5, scene))
    cases += [("-", {}, seed, room) for room, seed in ((scene, 11), (scene, 12), (scene_b, 13), (scene_b, 14))]
    rows = ["| hidden (numpy) | its parameters | room, seed | named (in order) | fitted | paired gain mm (sd) | p | "
            "score D before -> after (floor) mm |", "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for i, (effect, params, seed, room) in enumerate(cases):
        data = make_mismatched(out / f"data{i}", seed, room)
        if effect != "-":
            apply_in_numpy(data, effect, params)
        r = diagnose(data, out / f"report{i}")
        s = r["heldout_score_mm"]
        named = " then ".join(n["effect"] for n in r["named"]) or r["cause"]
        sig = r["significance"] or {}
        shown = {k: (np.round(v, 3).tolist() if isinstance(v, list) else v) for k, v in params.items()}
        fitted = fmt(r["parameters"]) if effect != "depth_distortion_field" else "12 knots (see the report)"
        row = (f"| {effect} | {fmt(shown) or '-'} | {room.__name__}, {seed} | {named} | {fitted or '-'} | "
               f"{sig.get('gain_mm', '-')} ({sig.get('sd_mm', '-')}) | {sig.get('p', '-')} | {s['before']} -> "
               f"{s['after']} ({s['floor']}) |")  # fmt: skip
        rows.append(row)
        print(row, flush=True)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "out" / "diagnose_table"))
    ap.add_argument("--only", help="comma-separated case labels (prefixes) to run")
    ap.add_argument("--mismatch", action="store_true", help="the table of data the diagnosis did not make")
    args = ap.parse_args(argv)
    out = Path(args.out)
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    if args.mismatch:
        rows = mismatch_table(out)
        (out / "table.md").write_text("\n".join(rows) + "\n")
        print("\n".join(rows))
        return 0
    cases = [(e, {e: draw(e)}) for e in HIDDEN]
    cases += [("nothing", {}), ("column ripple (not in the registry)", {}),
              ("two: depth_scale 1.03 + temporal_drift 0.01/min",
               {"depth_scale": {"scale": 1.03}, "temporal_drift": {"rate_per_min": 0.01}})]  # fmt: skip
    rows = ["| hidden | its parameters | cause found | fitted | score D before -> after (floor) mm | gain | "
            "RMSE before -> after mm |", "|---|---|---|---|---|---|---|"]  # fmt: skip
    for i, (label, effects) in enumerate(cases):
        if args.only and not any(label.startswith(p) for p in args.only.split(",")):
            continue
        data = make_measured(out / f"data{i}", effects)
        if label.startswith("column"):
            ripple(data)
        r = diagnose(data, out / f"report{i}")
        s, m = r["heldout_score_mm"], r["heldout_rmse_mm"]
        cause = r["cause"] + (f" (next: {r['next']['effect']})" if r["next"] else "")
        if r["cause"] == "unexplained":
            cause += f", correlates with {r['correlates_with']}"
        hidden = "; ".join(fmt(p) for p in effects.values()) or "-"
        row = (f"| {label} | {hidden} | {cause} | {fmt(r['parameters']) or '-'} | {s['before']} -> {s['after']} "
               f"({s['floor']}) | {r['gain']} | {m['before']} -> {m['after']} |")  # fmt: skip
        rows.append(row)
        print(row, flush=True)
    (out / "table.md").write_text("\n".join(rows) + "\n")
    print("\n".join(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
