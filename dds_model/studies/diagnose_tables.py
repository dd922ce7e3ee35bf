"""What ``dds diagnose`` finds on the scenarios of ``diagnosis.scenarios``: docs/diagnosis.md's hidden-effect tables
and the nuisance measurement (``examples/diagnose_table.py`` and ``examples/diagnose_nuisance.py`` print them).

``hidden_table``: one row per hidden effect (drawn magnitudes), nothing hidden, a column ripple (not in the
registry) and two effects. ``mismatch_table``: data the diagnosis did not make (the nuisance mismatch) with each
effect applied by numpy to the depth PNGs, nothing hidden (two rooms, five seeds each) and a 1/12 px lattice (not a
step choice). ``nuisance_rows``: the same cases as JSON rows with what the nuisance fit and the rule's gains in
floors say. Measurements, not tests.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from dds_model.diagnosis.diagnose import diagnose
from dds_model.diagnosis.scenarios import (
    HIDDEN,
    NOTHING_HIDDEN,
    NUMPY_HIDDEN,
    apply_in_numpy,
    column_ripple,
    draw,
    make_measured,
    make_mismatched,
    nominal,
    scene,
)

# A lattice of 1/12 px (no step choice of disparity_quantization), applied by numpy as disparity_quantization.
OFF_CHOICE_LATTICE = {"steps_per_px": 12, "offset_px": 0.02}
CIRCULAR = ("ir_noise", "pattern_blur", "ambient_ir")  # nuisance_rows(circular=True): the simulator's own IR effects


def _print_row(row: str) -> None:
    print(row, flush=True)


def fmt(params: dict) -> str:
    return ", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in params.items())


def hidden_table(
    out: Path, preset: str | Path, only: str | None = None, on_row: Callable[[str], object] | None = None
) -> list[str]:
    """The markdown table of the hidden effects on the project's own simulation by ``preset``'s sensor (a sensor
    file, ``scenarios.nominal``); ``only``: comma-separated label prefixes to run. Each row is passed to ``on_row``
    as it is done."""
    cases = [(e, {e: draw(e)}) for e in HIDDEN]
    cases += [("nothing", {}), ("column ripple (not in the registry)", {}),
              ("two: depth_scale 1.03 + temporal_drift 0.01/min",
               {"depth_scale": {"scale": 1.03}, "temporal_drift": {"rate_per_min": 0.01}})]  # fmt: skip
    rows = ["| hidden | its parameters | cause found | fitted | score D before -> after (floor) mm | gain | "
            "RMSE before -> after mm |", "|---|---|---|---|---|---|---|"]  # fmt: skip
    for i, (label, effects) in enumerate(cases):
        if only and not any(label.startswith(p) for p in only.split(",")):
            continue
        data = make_measured(out / f"data{i}", effects, preset=preset)
        if label.startswith("column"):
            column_ripple(data)
        r = diagnose(data, out / f"report{i}")
        s, m = r.heldout_score_mm, r.heldout_rmse_mm
        cause = r.cause + (f" (next: {r.next['effect']})" if r.next else "")
        if r.cause == "unexplained":
            cause += f", correlates with {r.correlates_with}"
        hidden = "; ".join(fmt(p) for p in effects.values()) or "-"
        row = (f"| {label} | {hidden} | {cause} | {fmt(r.parameters) or '-'} | {s['before']} -> {s['after']} "
               f"({s['floor']}) | {r.gain} | {m['before']} -> {m['after']} |")  # fmt: skip
        rows.append(row)
        (on_row or _print_row)(row)
    return rows


def mismatch_table(
    out: Path, real_pattern: Path, preset: str | Path, on_row: Callable[[str], object] | None = None
) -> list[str]:
    """The markdown table of data the diagnosis did not make (see the module doc); ``real_pattern``: the real Kinect
    pattern image the data is rendered with; ``preset``: the nominal sensor's file (``scenarios.nominal``)."""
    cases = [(e, p, 5, scene) for e, p in NUMPY_HIDDEN.items()]
    cases.append(("disparity_quantization", OFF_CHOICE_LATTICE, 5, scene))
    cases += [("-", {}, seed, room) for room, seed in NOTHING_HIDDEN]
    rows = ["| hidden (numpy) | its parameters | room, seed | named (in order) | fitted | paired gain mm (sd) | p | "
            "score D before -> after (floor) mm |", "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for i, (effect, params, seed, room) in enumerate(cases):
        data = make_mismatched(out / f"data{i}", real_pattern, seed, room, preset=preset)
        if effect != "-":
            apply_in_numpy(data, effect, params, nominal(preset))
        r = diagnose(data, out / f"report{i}")
        s = r.heldout_score_mm
        named = " then ".join(n["effect"] for n in r.named) or r.cause
        sig = r.significance or {}
        shown = {k: (np.round(v, 3).tolist() if isinstance(v, list) else v) for k, v in params.items()}
        fitted = fmt(r.parameters) if effect != "depth_distortion_field" else "12 knots (see the report)"
        row = (f"| {effect} | {fmt(shown) or '-'} | {room.__name__}, {seed} | {named} | {fitted or '-'} | "
               f"{sig.get('gain_mm', '-')} ({sig.get('sd_mm', '-')}) | {sig.get('p', '-')} | {s['before']} -> "
               f"{s['after']} ({s['floor']}) |")  # fmt: skip
        rows.append(row)
        (on_row or _print_row)(row)
    return rows


def nuisance_cases(seed_data: int | None, effect_seed: int = 5, effect_room=scene) -> list[tuple]:
    """(label, parameters, seed, room) of ``nuisance_rows``: each NUMPY_HIDDEN effect and the 1/12 px lattice
    (``lattice_1_12``) on captures of ``effect_seed`` / ``effect_room``; the nothing-hidden captures of
    ``scenarios.NOTHING_HIDDEN`` (its rooms with its seeds, or with ``seed_data``, ``seed_data`` + 1, ...)."""
    out = [(e, p, effect_seed, effect_room) for e, p in NUMPY_HIDDEN.items()]
    out.append(("lattice_1_12", dict(OFF_CHOICE_LATTICE), effect_seed, effect_room))
    seeds = (
        tuple(s for _, s in NOTHING_HIDDEN)
        if seed_data is None
        else tuple(seed_data + k for k in range(len(NOTHING_HIDDEN)))
    )
    out += [("-", {}, s, room) for (room, _), s in zip(NOTHING_HIDDEN, seeds, strict=True)]
    return out


def nuisance_rows(
    out: Path,
    real_pattern: Path,
    preset: str | Path,
    *,
    only: str | None = None,
    nuisance: bool = False,
    seed_data: int | None = None,
    effect_seed: int = 5,
    effect_room=scene,
    circular: bool = False,
    on_row: Callable[[dict], object] = lambda row: print(json.dumps(row), flush=True),
) -> list[dict]:
    """Diagnose each case of ``nuisance_cases`` (or, ``circular``, the simulator's own IR effects of CIRCULAR on
    ``make_measured`` data) and report what was named, the fitted nuisance, the best candidate's paired gain in
    floors (the rule's minimum is ``rule.MIN_EFFECT_OF_FLOOR``) and, where an effect is hidden, that effect's own.

    Args:
        out: the working folder (data and reports).
        real_pattern: the real Kinect pattern image of the mismatched data.
        preset: the nominal sensor's file (``scenarios.nominal``).
        only: comma-separated case labels to run.
        nuisance: fit the IR noise level first.
        seed_data, effect_seed, effect_room: as for ``nuisance_cases``.
        circular: the IR effects of the project's own simulator instead.
        on_row: called with each row as it is done.
    """
    rows = []
    if circular:
        todo = [(e, draw(e), 123, scene) for e in CIRCULAR]
    else:
        todo = nuisance_cases(seed_data, effect_seed, effect_room)
    for i, (effect, params, seed, room) in enumerate(todo):
        if only and effect not in only.split(","):
            continue
        t0 = time.monotonic()
        if circular:
            data = make_measured(out / f"data{i}", {effect: params}, preset=preset)
        else:
            data = make_mismatched(out / f"data{i}", real_pattern, seed, room, preset=preset)
            if effect != "-":
                name = "disparity_quantization" if effect == "lattice_1_12" else effect
                apply_in_numpy(data, name, params, nominal(preset))
        r = diagnose(data, out / f"report{i}", nuisance=nuisance)
        floor = r.heldout_score_mm["floor"]
        gains = {c["effect"]: round(c["significance"]["gain_mm"] / floor, 3) for c in r.candidates}
        best = max(gains, key=gains.get)
        row = {"case": effect, "room": room.__name__, "seed": seed, "named": [n["effect"] for n in r.named],
               "cause": r.cause, "nuisance": (r.nuisance or {}).get("parameters"),
               "score_nominal_mm": r.nominal_heldout_score_mm, "baseline_mm": r.heldout_score_mm["before"],
               "floor_mm": floor, "best": [best, gains[best]], "own_gain_floors": gains.get(effect),
               "p": {c["effect"]: c["significance"]["p"] for c in r.candidates},
               "fitted": r.parameters, "gains_floors": gains, "s": round(time.monotonic() - t0)}  # fmt: skip
        rows.append(row)
        on_row(row)
    return rows
