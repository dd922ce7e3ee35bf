"""``dds diagnose`` judged on captures it did not make: the independent simulator of the tests
(``tests/diagnosis/indep_sim.py``: open3d ray casting, its own dot pattern and noise, a hard ZNCC matcher), one
hidden effect per capture (every registered extension, plus two no extension models), nothing hidden in several
seeds and rooms, with a shipped preset as the nominal sensor.

Run from a checkout (it imports the tests' simulator):

    python examples/diagnose_independent.py --preset kinect_v1_paper --scale 2 --out out/indep
    python examples/diagnose_independent.py --preset kinect_v1 --cases depth_scale,none --seeds 0,1

It writes OUT/PRESET/CASE/{data,report}/ and appends one JSON line per case to OUT/results.jsonl, then prints the
markdown table (hidden, named in order, fitted vs hidden, right or wrong). A benchmark of minutes per case, not a
test: tests/diagnosis/test_diagnose_independent.py runs a few of these cases.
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

from dds_model.diagnosis.diagnose import diagnose  # noqa: E402
from tests.diagnosis import indep_sim  # noqa: E402


def verdict(case: str, result: dict, scale: int) -> str:
    """'right', 'wrong cause', 'missed' or 'false positive', and for outside effects the correlate."""
    named = [n["effect"] for n in result["named"]]
    if case == "none":
        return "right" if not named else "false positive"
    if case in indep_sim.OUTSIDE:
        want = indep_sim.OUTSIDE[case][1]
        if named:
            return "wrong cause"
        got = result.get("correlates_with")
        return "right" if got == want else f"unexplained, correlates with {got}"
    if not named:
        return "missed"
    if named[0] != case:
        return "wrong cause"
    off = parameter_error(case, result["parameters"], indep_sim.expected_fit(case, indep_sim.HIDDEN[case], scale))
    return "right" if off <= TOLERANCE else f"right, parameters {off:.0%} off"


TOLERANCE = 0.2  # the issue's: parameters within 20 %


def parameter_error(case: str, fitted: dict, hidden: dict) -> float:
    """The largest relative error of the fitted parameters that the hidden effect sets: of scale - 1 for a depth
    scale, of m - 1 (against the largest |m - 1|) for the depth field's knots, of every non-zero one otherwise (a
    lattice's steps exactly, its offset within a step)."""
    if case == "depth_scale":
        return abs(fitted["scale"] - hidden["scale"]) / abs(hidden["scale"] - 1.0)
    if case == "depth_distortion_field":
        size = max(abs(v - 1.0) for v in hidden.values())
        return max(abs(fitted[k] - v) for k, v in hidden.items()) / size
    if case == "disparity_quantization":
        return 0.0 if int(fitted["steps_per_px"]) == int(hidden["steps_per_px"]) else 1.0
    keys = [k for k, v in hidden.items() if abs(v) > 1e-9 and k in fitted]
    return max(abs(fitted[k] - hidden[k]) / abs(hidden[k]) for k in keys) if keys else 0.0


def run_case(out: Path, case: str, preset: str, scale: int, seed: int, room: str) -> dict:
    folder = out / preset / f"{case}_{room}_{seed}"
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    effect = None if case == "none" else case
    indep_sim.make_capture(folder / "data", effect, preset=preset, scale=scale, seed=seed, scene=room)
    start = time.monotonic()
    result = diagnose(folder / "data", folder / "report").to_dict()
    hidden = None
    if effect in indep_sim.HIDDEN:
        hidden = indep_sim.expected_fit(effect, indep_sim.HIDDEN[effect], scale)
    return {"case": case, "preset": preset, "scale": scale, "seed": seed, "room": room,
            "seconds": round(time.monotonic() - start, 1), "named": [n["effect"] for n in result["named"]],
            "parameters": result["parameters"], "hidden": hidden, "correlates_with": result.get("correlates_with"),
            "remainder": result["remainder"], "verdict": verdict(case, result, scale),
            "score_mm": result["heldout_score_mm"]}  # fmt: skip


def table(rows: list[dict]) -> str:
    lines = ["| preset | hidden | room, seed | named (in order) | fitted | hidden value | remainder | verdict | s |",
             "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        fmt = lambda p: ", ".join(f"{k} {v:.4g}" for k, v in (p or {}).items() if not k.startswith("m_"))  # noqa: E731
        left = r["remainder"]["correlates_with"] if r["remainder"]["unexplained"] else "-"
        lines.append(f"| {r['preset']} | {r['case']} | {r['room']}, {r['seed']} | {' then '.join(r['named']) or '-'} "
                     f"| {fmt(r['parameters']) or '-'} | {fmt(r['hidden']) or '-'} | {left} | {r['verdict']} | "
                     f"{r['seconds']:.0f} |")  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="kinect_v1_paper")
    p.add_argument("--scale", type=int, default=2, help="1: 640 x 480, 2: 320 x 240")
    p.add_argument("--cases", default=",".join([*indep_sim.HIDDEN, *indep_sim.OUTSIDE, "none"]))
    p.add_argument("--seeds", default="0")
    p.add_argument("--rooms", default="room_a")
    p.add_argument("--out", default="out/indep")
    a = p.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for room in a.rooms.split(","):
        for seed in map(int, a.seeds.split(",")):
            for case in a.cases.split(","):
                row = run_case(out, case, a.preset, a.scale, seed, room)
                rows.append(row)
                with (out / "results.jsonl").open("a") as f:
                    f.write(json.dumps(row) + "\n")
                print(table([row]).splitlines()[-1], flush=True)
    print(table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
