"""``dds diagnose DIR --out R`` (docs/diagnosis.md): what the simulation gets wrong on measured data, and why.

1. Every frame of the capture folder is ray traced once with the nominal sensor (``fit.Observed``).
2. The frames are split: with two or more frames, alternate frames fit and are held out (time interleaved, so a drift
   is interpolated, not extrapolated); a single frame is split into a checkerboard of tiles.
3. The nominal simulation is scored on the held-out part (``discrepancy``: a proper score D, mm, that is lowest when
   the simulated depth distribution is the measured one), and so is a nominal simulation against another draw of
   itself: the *floor*, what the score is when the model is right.
4. Every registered extension is fitted on the fitting part and scored on the held-out part.
5. The cause (``diagnose_rule``): a candidate is named when its held-out improvement over the model it extends is
   significant against the variation of the score across held-out frames and tiles (a paired, hierarchical
   bootstrap: p <= ``P_MAX``) and not negligible (at least ``MIN_EFFECT_OF_FLOOR`` of the floor); among the
   significant ones the lowest score after a penalty of ``PARAM_PENALTY`` per fitted parameter wins, unless another
   beats it significantly by the same paired rule (``choose``); those it does not beat are its ``alternatives``.
   The effects that were significant are refitted on top of the winner and the rule applied again, up to
   ``MAX_NAMED`` effects (``cause``, ``next``, ...). With none significant: ``"none"`` if the nominal score is within
   ``EXPLAINED_RATIO`` of the floor or not significantly above it, else ``"unexplained"``. A proper score rewards
   extra noise when the mean is wrong, so a noise-like extension can "explain" a deterministic error it does not
   model, and a mean-changing extension can lower the score as a proxy for a structure it does not model: a
   candidate is named only where it removes a structure it predicts (``confirmed``) and, if it changes the mean
   along factors, does not leave the dominant structure along a factor it does not predict
   (``explain.leaves_dominant``); otherwise it is listed in ``rejected`` and the residual is "unexplained".
6. ``diagnose_structure`` measures the residual's structure and ``diagnose_report`` writes report.md with figures;
   diagnosis.json and sensor_extended.yaml go beside it. The output folder appears complete or not at all.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np
import torch

from dds_model.base.atomic import atomic_folder, check_outputs
from dds_model.base.conventions import MM_PER_M
from dds_model.base.errors import ConfigError, DDSError
from dds_model.base.progress import note, progress
from dds_model.config import SensorConfig, load_sensor, save_sensor
from dds_model.config.inputs import read_files
from dds_model.data.io import CaptureFolder, check_valid_depth, input_files, read_capture
from dds_model.diagnosis import discrepancy, explain
from dds_model.diagnosis.fit import (
    EVAL_SEED_STREAM,
    FLOOR_SEED_STREAM,
    Fitted,
    Observed,
    Part,
    evaluate,
    fit,
    sensor_with,
    simulate,
)
from dds_model.diagnosis.nuisance import fit_nuisance
from dds_model.diagnosis.rule import (
    BOOTSTRAP_REPLICATES,
    BOOTSTRAP_SEED,
    STAT_TILE_PX,
    Significance,
    bootstrap_weights,
    criterion,
    paired,
    significant,
)
from dds_model.sim import extensions
from dds_model.sim.pipeline import DDSPipeline
from dds_model.sim.scene import MitsubaScene

EXPLAINED_RATIO = 1.5  # nominal held-out score <= this x the floor: the nominal model explains the data
MAX_NAMED = 3  # effects named in order at most (cause, next, ...)
PARAM_PENALTY = 0.03  # candidates are ranked by score x (1 + PARAM_PENALTY x fitted parameters)
# A significant candidate is named only where it removes at least this share of one of the structures it predicts
# (``explain``; ``Extension.explains``) from the residual of the model it extends: the cause is what explains the
# structure, not what lowers the score most.
EXPLAIN_MIN = explain.EXPLAIN_MIN
DEFAULT_TILE_PX = 12
MIN_COMPARABLE = 200  # measured valid pixels in the comparison mask needed to diagnose at all


@dataclass(frozen=True)
class Candidate:
    fitted: Fitted
    score: discrepancy.Score
    stats: discrepancy.TileStats
    structure: explain.Structure | None = None  # the residual's structures with this candidate (``explain``)
    significance: Significance | None = None  # against the model it extends (set by ``judge``)
    explains: dict | None = None  # share of each structure it predicts that it removes (set by ``judge``)
    confirming: dict | None = None  # those of ``explains`` that may confirm it (``explain.confirming``; ``judge``)
    leaves: str | None = None  # the dominant factor it leaves, unpredicted (``explain.leaves_dominant``; ``judge``)

    @property
    def explained(self) -> float | None:
        """The largest share it removes of a structure it predicts and that may confirm it (None: none of them is
        present); every share of ``explains`` where ``confirming`` was not set."""
        shares = self.explains if self.confirming is None else self.confirming
        return explain.explained_share(shares or {})

    def row(self) -> dict:
        sig = None if self.significance is None else self.significance.as_dict()
        return {"effect": self.fitted.name, "parameters": _round(self.fitted.parameters),
                "nominal_parameters": None if self.fitted.nominal is None else _round(self.fitted.nominal),
                "heldout_score_mm": _r(self.score.score_mm), "heldout_rmse_mm": _r(self.score.rmse_mm),
                "significance": sig, "explains": self.explains, "heldout": self.score.as_dict(),
                "structure": None if self.structure is None else self.structure.as_dict(),
                "leaves": self.leaves}  # fmt: skip


def _r(x: float, nd: int = 2):
    return None if not math.isfinite(x) else round(float(x), nd)


def _round(params: dict) -> dict:
    return {k: (round(v, 6) if isinstance(v, float) else v) for k, v in params.items()}


@dataclass(frozen=True)
class DiagnoseOptions:
    """What ``dds diagnose`` is asked to do (the option names of the command line, whose errors name them)."""

    capture: str | Path  # measured capture folder (docs/formats.md, "Capture folder")
    out: str | Path  # report folder to create (diagnosis.json, sensor_extended.yaml, report.md)
    sensor: str | Path | None = None  # nominal sensor file; None: the capture folder's sensor.yaml
    tile: int = DEFAULT_TILE_PX  # tile size of the one-frame checkerboard split, px, >= 4
    seed: int = 0  # seed of every simulated noise draw
    effects: str | None = None  # comma-separated extensions to consider; None: all registered
    nuisance: bool = False  # fit the IR noise level first and compare effects against that baseline


@dataclass(frozen=True)
class Diagnosis:
    """What ``diagnose`` found: the contents of R/diagnosis.json (docs/diagnosis.md), in its key order.

    Scores and RMSEs are held-out figures in mm (None where no pixel was comparable); rows of candidates are
    ``Candidate.row`` mappings.
    """

    cause: str  # the first named effect, or "none" (the nominal model explains the data) or "unexplained"
    parameters: dict  # the cause's fitted parameters ({} unless an effect is named)
    significance: dict | None  # the cause's paired gain over the nominal model (``rule.Significance``), or None
    alternatives: list[dict]  # significant candidates the data does not tell from the cause
    heldout_rmse_mm: dict  # {"before", "after"}: pixel-wise RMSE of the nominal and the extended model
    heldout_score_mm: dict  # {"before", "after", "floor", "floor_after"}: the proper score and each model's floor
    nominal_heldout_score_mm: float | None  # the nominal model's score before any nuisance is absorbed
    nuisance: dict | None  # the nuisance fit ({"parameters", "heldout_score_mm"}) with --nuisance, else None
    excess_over_floor: dict  # the nominal model's paired excess over its floor (``rule.Significance``)
    gain: float  # share of the score above its floor the cause removes (0 when nothing is named)
    heldout: dict  # {"before", "after", "floor", "floor_after"}: ``discrepancy.Score.as_dict`` of each
    candidates: list[dict]  # every candidate of the first round, best-ranked first
    named: list[dict]  # the effects named in order (cause, next, ...), each with its gain and alternatives
    next: dict | None  # the second named effect, or None
    next_candidates: list[dict]  # the candidates of the second round (fitted on top of the cause)
    fit_frames: list[int]  # frame indices the extensions were fitted on
    heldout_frames: list[int]  # frame indices they were scored on
    split: str  # how the frames were split (alternate frames, or a checkerboard of tiles)
    criterion: dict  # the decision rule's constants (``rule.criterion`` plus this module's)
    structure: dict  # the residual's structure (``structure.structure``, plus ``explained``: ``explain`` measures)
    remainder: dict  # what the last named model leaves: {"unexplained", "correlates_with", "r2", "excess_over_floor"}
    rejected: list | None = None  # significant candidates not named: they do not remove their structure; None: absent
    correlates_with: str | None = None  # the factor an unexplained residual (or remainder) lies along most, else None

    def to_dict(self) -> dict:
        """The mapping of diagnosis.json: every field in order, ``rejected`` and ``correlates_with`` only when set."""
        optional = ("rejected", "correlates_with")
        return {f.name: getattr(self, f.name) for f in fields(self)
                if not (f.name in optional and getattr(self, f.name) is None)}  # fmt: skip

    def to_json(self) -> str:
        """The text of diagnosis.json."""
        return json_text(self.to_dict())


def json_text(result: dict) -> str:
    return json.dumps(result, indent=1) + "\n"


def observe(capture, sensor: SensorConfig, sensor_source: str) -> Observed:
    """Read the measured depth and ray trace every frame once. Raises ConfigError on frames that disagree."""
    h, w = capture.sensor.height_px, capture.sensor.width_px
    if (sensor.height_px, sensor.width_px) != (h, w):
        raise ConfigError(sensor_source, "image", f"is {sensor.width_px} x {sensor.height_px}, the capture's frames "
                          f"are {w} x {h}")  # fmt: skip
    measured = torch.from_numpy(np.stack([capture.depth_mm(i).astype(np.float32) for i in range(len(capture.frames))]))
    measured = measured[:, None] / MM_PER_M
    pipe = DDSPipeline(sensor).eval()
    scene = MitsubaScene(capture.scene)
    rot = torch.from_numpy(np.stack([f.rotation for f in capture.frames])).float()
    trans = torch.from_numpy(np.stack([f.translation for f in capture.frames])).float()
    with torch.no_grad():
        cap = pipe.capture_stage(scene, rot, trans)
    ir, clean, shadow = cap.ir_clean, cap.depth_clean, cap.shadow
    stamps = torch.tensor([f.stamp_ns for f in capture.frames], dtype=torch.float64)
    time_s = ((stamps - stamps[0]) * 1e-9).float()
    mask = discrepancy.comparison_mask(clean, shadow, sensor.block_size_px, (sensor.z_min_m, sensor.z_max_m))
    comparable = int(((measured > 0) & mask).sum())
    if comparable < MIN_COMPARABLE:
        raise ConfigError(capture.root / "frames.csv", "depth", f"only {comparable} measured pixels with depth where "
                          f"the scene has a surface in range (need {MIN_COMPARABLE}): every pixel invalid, or the "
                          "scene/poses do not match the frames")  # fmt: skip
    return Observed(measured, ir, clean, shadow, time_s, mask)


def split(obs: Observed, tile: int) -> tuple[Part, Part, str]:
    """(fitting part, held-out part, how): alternate frames, or a checkerboard of tiles for a single frame."""
    n, _, h, w = obs.measured.shape
    if n >= 2:
        fit_f = list(range(0, n, 2))
        held_f = list(range(1, n, 2))
        ones = lambda k: torch.ones(k, 1, h, w, dtype=torch.bool)  # noqa: E731
        return Part(fit_f, ones(len(fit_f))), Part(held_f, ones(len(held_f))), "alternate frames"
    ty = torch.arange(h).view(h, 1) // tile
    tx = torch.arange(w).view(1, w) // tile
    board = ((ty + tx) % 2 == 0).view(1, 1, h, w)
    return Part([0], board), Part([0], ~board), "checkerboard of tiles (one frame)"


def floor_score(pipe: DDSPipeline, obs: Observed, part: Part, seed: int) -> discrepancy.Score:
    """The score of one nominal simulation against another: what the score is when the model is right."""
    with torch.no_grad():
        pseudo, pseudo_valid, _ = simulate(pipe, obs, part.frames, seed + FLOOR_SEED_STREAM, draws=1)
        depth, valid, _ = simulate(pipe, obs, part.frames, seed + EVAL_SEED_STREAM)
    mask = obs.mask[part.frames] & part.mask
    pseudo = torch.round(pseudo * MM_PER_M) / MM_PER_M  # whole mm, as a capture folder stores depth
    args = (pseudo, pseudo_valid, depth, valid, obs.depth_clean[part.frames], mask)
    return (discrepancy.score(*args, lattice=obs.lattice),
            discrepancy.tile_stats(*args, STAT_TILE_PX, lattice=obs.lattice))  # fmt: skip


def rank(c: Candidate) -> float:
    s = c.score.score_mm
    return s * (1 + PARAM_PENALTY * c.fitted.n_params) if math.isfinite(s) else math.inf


def fit_all(names, nominal, base, obs, fit_part, held_part, seed, label, maps) -> list[Candidate]:
    out = []
    for name in progress(names, label):
        fitted = fit(name, nominal, base, obs, fit_part, seed)
        pipe = DDSPipeline(sensor_with(nominal, fitted.blocks)).eval()
        score, stats, sim = evaluate(pipe, obs, held_part, seed, STAT_TILE_PX)
        structure = explain.measure(obs, maps, held_part.frames, held_part.mask, sim, score)
        out.append(Candidate(fitted, score, stats, structure))
    return sorted(out, key=rank)


def judge(cands: list[Candidate], reference: Candidate, weights) -> list[Candidate]:
    """The candidates with their paired significance against the reference model's held-out statistics and the
    share of each structure they predict that they remove from its residual."""
    out = []
    for c in cands:
        predicted = extensions.registry()[c.fitted.name].explains
        shares = explain.removed(reference.structure, c.structure, predicted)
        out.append(replace(c, significance=paired(reference.stats, c.stats, weights), explains=shares,
                           confirming=explain.confirming(reference.structure, shares),
                           leaves=explain.leaves_dominant(reference.structure, c.structure, predicted)))  # fmt: skip
    return out


def confirmed(c: Candidate) -> bool:
    """Significant by the rule's terms is not enough: the candidate removes at least EXPLAIN_MIN of a structure it
    predicts, and does not leave the dominant structure along a factor it does not predict
    (``explain.leaves_dominant``)."""
    return c.explained is not None and c.explained >= EXPLAIN_MIN and c.leaves is None


def choose(cands: list[Candidate], floor_mm: float, weights, dominant: str | None = None) -> Candidate | None:
    """The best-ranked significant, confirmed candidate (``rule.significant``, ``confirmed``), unless another beats
    it significantly by the same paired rule: then that one (the best-ranked of those that do), and so on. The rank's
    penalty per parameter only breaks what the data cannot tell apart; it does not overrule a significant
    difference (a 12-knot depth field 0.62 floors above the nuisance lost on rank to ambient light 0.26 above it).
    Of the confirmed candidates that no other beats significantly, the one with the fewest parameters is named.

    ``dominant``: the factor along which the reference residual has most structure (``Structure.dominant``). A
    candidate that predicts it and removes at least EXPLAIN_MIN of it outranks those that only lower the score (a
    disparity offset lowers the mean error of a drifting capture, but leaves its time ramp)."""
    ok = [c for c in cands if significant(c.significance, floor_mm) and confirmed(c)]
    if dominant is not None:
        first = [c for c in ok if (c.explains or {}).get(dominant) is not None and c.explains[dominant] >= EXPLAIN_MIN]
        ok = first or ok
    if not ok:
        return None
    win = min(ok, key=rank)
    while True:
        better = [c for c in ok if c is not win and significant(paired(win.stats, c.stats, weights), floor_mm)]
        if not better:
            break
        win = min(better, key=rank)  # its score is lower than the last winner's: the loop ends
    # Of the confirmed candidates that none beats significantly (the winner among them), the fewest parameters, then
    # the rank: the 3 % per parameter is a soft tie-break that a near-equal score overrules. On the independent
    # simulator's 1 px blur (paper preset, 640 x 480, room_b, seed 1) ir_noise (2 parameters, 16.46 mm) and
    # pattern_blur (1, 16.94 mm, p 0.12 against it, both confirmed) ranked 17.448 and 17.448, and ir_noise was named.
    beaten = lambda c: any(significant(paired(c.stats, d.stats, weights), floor_mm) for d in ok if d is not c)  # noqa: E731
    unbeaten = [c for c in ok if c is win or not beaten(c)]
    return min(unbeaten, key=lambda c: (c.fitted.n_params, rank(c)))


def alternatives(win: Candidate, cands: list[Candidate], weights, floor_mm: float) -> list[dict]:
    """The other significant candidates the held-out score does not tell from ``win``: the winner's paired gain over
    each is not significant by the same rule (``rule.significant``). The score supports each about as well (e.g. a
    blur, speckle or ambient light: each a loss of the IR's signal to noise); the winner was chosen because it is
    confirmed (``confirmed``) and best-ranked. Each row says whether it is confirmed too and what it ``explains``, so
    that an alternative that does not remove the structure is told from one that does."""
    out = []
    for c in cands:
        if c is win or not significant(c.significance, floor_mm):
            continue
        sig = paired(c.stats, win.stats, weights)
        if not significant(sig, floor_mm):
            out.append({"effect": c.fitted.name, "parameters": _round(c.fitted.parameters),
                        "heldout_score_mm": _r(c.score.score_mm), "winner_gain_over_it": sig.as_dict(),
                        "confirmed": confirmed(c), "explains": c.explains})  # fmt: skip
    return out


def unconfirmed(cands: list[Candidate], floor_mm: float) -> list[dict]:
    """The significant candidates not named because they do not remove the structure they predict."""
    return [{"effect": c.fitted.name, "why": _why(c), "explains": c.explains,
             "heldout_score_mm": _r(c.score.score_mm), "significance": c.significance.as_dict()}
            for c in cands if significant(c.significance, floor_mm) and not confirmed(c)]  # fmt: skip


def _why(c: Candidate) -> str:
    if c.leaves is not None and c.explained is not None and c.explained >= EXPLAIN_MIN:
        return f"leaves the dominant structure, along {c.leaves}, which it does not predict"
    closed = explain.explained_share(c.explains or {})
    if closed is not None and closed >= EXPLAIN_MIN:
        return "closes only the spread, beside a deterministic structure the spread does not confirm against"
    return "does not remove the structure it predicts"


def unnamed_cause(before: float, floor: float, excess: Significance) -> str:
    """With no significant effect: "none" when the nominal model explains the data (its score within
    EXPLAINED_RATIO of the floor, or not significantly above it), else "unexplained"."""
    if before <= EXPLAINED_RATIO * floor or not significant(excess, floor):
        return "none"
    return "unexplained"


@dataclass(frozen=True)
class Rounds:
    """What the rounds of fitting found: every round's judged candidates and the effects named, in order."""

    rounds: list[list[Candidate]]
    named: list[Candidate]
    alike: list[list[dict]]  # per named effect, the candidates the data does not tell from it
    unconfirmed: list[dict]  # the first round's significant candidates that do not explain their structure


def name_effects(names, nominal, nominal_c: Candidate, obs, fit_part, held_part, seed, weights, floor_mm, maps):
    """Rounds: fit every candidate on top of the effects named so far and name the best significant, confirmed one
    (``choose``, against the residual structure of the model it extends); the next round refits only the
    candidates that were significant in this one (an effect that does not help on its own is not tried on top: a
    stated shortcut that saves most of the later rounds)."""
    rounds, named, alike = [], [], []
    reference, names_left, base = nominal_c, names, {}
    for k in range(MAX_NAMED):
        label = "diagnose" if k == 0 else f"effect {k + 1} on top"
        fitted = fit_all(names_left, nominal, base, obs, fit_part, held_part, seed, label, maps)
        cands = judge(fitted, reference, weights)
        rounds.append(cands)
        win = choose(cands, floor_mm, weights, reference.structure.dominant())
        if win is None:
            break
        named.append(win)
        alike.append(alternatives(win, cands, weights, floor_mm))
        reference, base = win, win.fitted.blocks
        names_left = [c.fitted.name for c in cands if c is not win and significant(c.significance, floor_mm)]
        if not names_left:
            break
    first = unconfirmed(rounds[0], floor_mm) if rounds else []
    return Rounds(rounds, named, alike, first)


def remainder(last: Candidate, last_floor, weights, floor_mm: float) -> dict:
    """What the last model (the nominal one, or the last named effect on top of it) leaves: its paired excess over
    its own floor and, where that is significant, "unexplained" with the factor its residual's structure lies
    along most (``explain.Structure.dominant``)."""
    floor_score_, floor_stats = last_floor
    excess = paired(last.stats, floor_stats, weights)
    left = significant(excess, floor_mm) and last.score.score_mm > EXPLAINED_RATIO * floor_score_.score_mm
    factor = last.structure.dominant() if left else None
    r2 = None
    if factor is not None and last.structure.total_mm2 > 0:
        r2 = round(last.structure.along_mm2[factor] / last.structure.total_mm2, 3)
    return {"unexplained": bool(left), "correlates_with": factor, "r2": r2, "excess_over_floor": excess.as_dict()}


@dataclass(frozen=True)
class Inputs:
    """What a diagnosis looks at: the capture's frames ray traced once (``observe``), their split into a fitting and
    a held-out part, the distinct measured values and the factor maps the residual's structure is measured along."""

    capture: CaptureFolder
    obs: Observed
    fit_part: Part
    held_part: Part
    split: str  # how the frames were split
    distinct: object  # ``structure.distinct_values``
    maps: dict  # factor name -> (N, 1, H, W) map (``structure.factor_maps``, ``explain.reference_maps``)


@dataclass(frozen=True)
class Baseline:
    """The model effects are named against: the nominal sensor (with ``--nuisance``, its IR noise level fitted
    first), its held-out score, statistics and residual structure, its floor, and the paired excess over it."""

    sensor: SensorConfig
    pipe: DDSPipeline  # its pipeline (its references rendered already)
    candidate: Candidate  # the baseline as a candidate of no parameters (its score, stats and structure)
    floor: discrepancy.Score
    floor_stats: discrepancy.TileStats
    weights: torch.Tensor  # the bootstrap's replicate weights over held-out frames and tiles
    excess: Significance  # the baseline's paired excess over its floor
    nominal_score: discrepancy.Score  # the nominal sensor's score, before a nuisance fit
    nuisance: dict | None  # the nuisance row of diagnosis.json, or None

    @property
    def score(self) -> discrepancy.Score:
        return self.candidate.score


@dataclass(frozen=True)
class Outcome:
    """What the rounds named and what the last model leaves."""

    cause: str  # the first named effect, "none" or "unexplained"
    named: list[Candidate]
    chain: list[dict]  # per named effect its row, gain over the model it extends and alternatives
    extended: SensorConfig  # the nominal sensor with every named effect
    after: discrepancy.Score  # the extended model's held-out score
    after_floor: discrepancy.Score  # and its floor
    remainder: dict  # ``remainder``


def diagnose(
    capture_dir, out, sensor_path=None, tile: int = DEFAULT_TILE_PX, seed: int = 0, effects=None, nuisance: bool = False
) -> Diagnosis:
    """Run the diagnosis and write R/diagnosis.json (``Diagnosis.to_json``), R/sensor_extended.yaml, R/report.md
    (+ figures).

    With ``nuisance`` the nominal model's IR noise level is fitted first (``diagnose_nuisance``) and every effect is
    compared against that nuisance-absorbed baseline (off by default: see that module for what it cost).

    Raises:
        ConfigError: bad capture folder, sensor, options or data (``check_inputs``; nothing is written then).
        DDSError: a tile too large to split a one-frame capture.
    """
    from dds_model.diagnosis.report import write_report

    out = Path(out)
    if tile < 4:
        raise ConfigError("--tile", "", f"must be >= 4 px, got {tile}")
    capture = read_capture(capture_dir)
    source = str(sensor_path) if sensor_path else str(Path(capture_dir) / "sensor.yaml")
    nominal = load_sensor(sensor_path) if sensor_path else capture.sensor
    check_inputs(capture, nominal, out, sensor_path, tile)
    names = _effect_names(effects, nominal)
    clock = time.monotonic()
    inputs = read_inputs(capture, nominal, source, tile, clock)
    base = baseline(nominal, inputs, seed, nuisance, clock, len(names))
    found = name_effects(names, base.sensor, base.candidate, inputs.obs, inputs.fit_part, inputs.held_part, seed,
                         base.weights, base.floor.score_mm, inputs.maps)  # fmt: skip
    outcome = conclude(found, base, inputs, seed)
    note(f"diagnose: named {[c.fitted.name for c in outcome.named] or outcome.cause} ({time.monotonic() - clock:.0f} "
         "s); residual structure and report")  # fmt: skip
    residual, arrays = residual_structure(inputs, base, outcome, seed)
    result = to_diagnosis(inputs, base, found, outcome, residual, tile)
    _write(out, result.to_dict(), outcome.extended, lambda d: write_report(d, result.to_dict(), arrays, inputs.obs))
    return result


def read_inputs(capture: CaptureFolder, nominal: SensorConfig, source: str, tile: int, clock: float) -> Inputs:
    """Ray trace every frame once with the nominal sensor, split them, and find the measured values' lattice and
    the factor maps."""
    from dds_model.diagnosis.structure import distinct_values, factor_maps

    obs = observe(capture, nominal, source)
    fit_part, held_part, how = split(obs, tile)
    distinct = distinct_values(obs, nominal)
    obs = replace(obs, lattice=explain.score_lattice(distinct, nominal))
    maps = {**factor_maps(obs, nominal), **explain.reference_maps(obs, nominal, distinct)}
    note(f"diagnose: {len(capture.frames)} frames ray traced ({time.monotonic() - clock:.0f} s); scoring the nominal "
         f"model on frames {held_part.frames}")  # fmt: skip
    return Inputs(capture, obs, fit_part, held_part, how, distinct, maps)


def baseline(nominal: SensorConfig, inputs: Inputs, seed: int, nuisance: bool, clock: float, n_names: int) -> Baseline:
    """Score the nominal model (and, with ``nuisance``, fit its noise level first: the baseline is then that), its
    floor and its paired excess over the floor."""
    obs, held = inputs.obs, inputs.held_part
    nominal_score = evaluate(DDSPipeline(nominal).eval(), obs, held, seed, STAT_TILE_PX)[0]
    nuisance_row = None
    if nuisance:
        fitted_nuisance = fit_nuisance(nominal, obs, inputs.fit_part, seed)
        nominal = fitted_nuisance.sensor  # from here on "nominal" is the nuisance-absorbed baseline
        nuisance_row = {"parameters": fitted_nuisance.parameters}
    pipe = DDSPipeline(nominal).eval()
    before, before_stats, before_sim = evaluate(pipe, obs, held, seed, STAT_TILE_PX)
    before_c = Candidate(Fitted("nominal", {}, {}, 0), before, before_stats,
                         explain.measure(obs, inputs.maps, held.frames, held.mask, before_sim, before))  # fmt: skip
    floor, floor_stats = floor_score(pipe, obs, held, seed)
    if nuisance_row is not None:
        nuisance_row["heldout_score_mm"] = {"nominal": _r(nominal_score.score_mm), "nuisance": _r(before.score_mm)}
    absorbed = f", nuisance-absorbed {before.score_mm:.2f} mm" if nuisance else ""
    note(f"diagnose: nominal score {nominal_score.score_mm:.2f} mm{absorbed}, floor {floor.score_mm:.2f} mm "
         f"({time.monotonic() - clock:.0f} s); fitting {n_names} extensions")  # fmt: skip
    units = before_stats.crps_sum.size // len(held.frames)
    weights = bootstrap_weights(len(held.frames), units, BOOTSTRAP_REPLICATES, BOOTSTRAP_SEED + seed)
    excess = paired(before_stats, floor_stats, weights)  # how far above its floor the nominal model is
    return Baseline(nominal, pipe, before_c, floor, floor_stats, weights, excess, nominal_score, nuisance_row)


def conclude(found: Rounds, base: Baseline, inputs: Inputs, seed: int) -> Outcome:
    """The cause, each named effect's gain over the model it extends (against each model's own floor), the extended
    sensor and what it leaves."""
    named = found.named
    named_floors = [floor_score(DDSPipeline(sensor_with(base.sensor, c.fitted.blocks)).eval(), inputs.obs,
                                inputs.held_part, seed) for c in named]  # fmt: skip
    cause = named[0].fitted.name if named else unnamed_cause(base.score.score_mm, base.floor.score_mm, base.excess)
    last, last_floor = (named[-1], named_floors[-1]) if named else (base.candidate, (base.floor, base.floor_stats))
    chain = []
    prev, prev_floor = base.score, base.floor
    for c, (c_floor, _), alt in zip(named, named_floors, found.alike, strict=True):
        chain.append({**c.row(), "gain": _r(_gain(prev, c.score, prev_floor, c_floor), 3), "alternatives": alt})
        prev, prev_floor = c.score, c_floor
    extended = sensor_with(base.sensor, last.fitted.blocks if named else {})
    left = remainder(last, last_floor, base.weights, base.floor.score_mm)
    return Outcome(cause, named, chain, extended, last.score, last_floor[0], left)


def residual_structure(inputs: Inputs, base: Baseline, outcome: Outcome, seed: int) -> tuple[dict, dict]:
    """The residual's structure of the baseline and the extended model over every frame (``structure.structure``,
    with each named effect's ``explain`` measures), and the arrays of the report's figures."""
    from dds_model.diagnosis.structure import structure

    obs = inputs.obs
    with torch.no_grad():
        every = list(range(len(inputs.capture.frames)))
        sim_before = simulate(base.pipe, obs, every, seed + EVAL_SEED_STREAM)[:2]
        sim_after = simulate(DDSPipeline(outcome.extended).eval(), obs, every, seed + EVAL_SEED_STREAM)[:2]
    residual, arrays = structure(obs, sim_before, sim_after, inputs.maps, inputs.distinct)
    residual["explained"] = {"nominal": base.candidate.structure.as_dict(),
                             **{c.fitted.name: c.structure.as_dict() for c in outcome.named}}  # fmt: skip
    return residual, arrays


def to_diagnosis(inputs: Inputs, base: Baseline, found: Rounds, outcome: Outcome, residual: dict, tile: int):
    """The ``Diagnosis`` (diagnosis.json's contents) of what the steps found."""
    before, after, floor, after_floor = base.score, outcome.after, base.floor, outcome.after_floor
    winner, chain = (outcome.named[0] if outcome.named else None), outcome.chain
    correlates = None
    if outcome.cause == "unexplained":
        correlates = base.candidate.structure.dominant() or residual["correlations"][0]["factor"]
    elif outcome.named and outcome.remainder["unexplained"]:
        correlates = outcome.remainder["correlates_with"]
    return Diagnosis(
        cause=outcome.cause,
        parameters=_round(winner.fitted.parameters) if winner else {},
        significance=winner.significance.as_dict() if winner else None,
        alternatives=chain[0]["alternatives"] if chain else [],
        heldout_rmse_mm={"before": _r(before.rmse_mm), "after": _r(after.rmse_mm)},
        heldout_score_mm={
            "before": _r(before.score_mm),
            "after": _r(after.score_mm),
            "floor": _r(floor.score_mm),
            "floor_after": _r(after_floor.score_mm),
        },
        nominal_heldout_score_mm=_r(base.nominal_score.score_mm),
        nuisance=base.nuisance,
        excess_over_floor=base.excess.as_dict(),
        gain=chain[0]["gain"] if chain else 0.0,
        heldout={
            "before": before.as_dict(),
            "after": after.as_dict(),
            "floor": floor.as_dict(),
            "floor_after": after_floor.as_dict(),
        },
        candidates=[c.row() for c in found.rounds[0]] if found.rounds else [],
        named=chain,
        next=chain[1] if len(chain) > 1 else None,
        next_candidates=[c.row() for c in found.rounds[1]] if len(found.rounds) > 1 else [],
        fit_frames=inputs.fit_part.frames,
        heldout_frames=inputs.held_part.frames,
        split=inputs.split,
        criterion={
            **criterion(),
            "explained_ratio": EXPLAINED_RATIO,
            "explain_min": EXPLAIN_MIN,
            "dominant_left": explain.DOMINANT_LEFT,
            "proxy_leaves": explain.PROXY_LEAVES,
            "param_penalty": PARAM_PENALTY,
            "max_named": MAX_NAMED,
            "tile_px": tile,
        },
        structure=residual,
        remainder=outcome.remainder,
        rejected=found.unconfirmed or None,
        correlates_with=correlates,
    )


def _gain(before, after, floor, after_floor) -> float:
    """Share of the score above its floor that ``after`` removes (each Score against its own model's floor); 0 when
    ``before`` is at its floor already (nothing to gain)."""
    excess = before.score_mm - floor.score_mm
    if not excess > 0:
        return 0.0
    return 1.0 - (after.score_mm - after_floor.score_mm) / excess


def _effect_names(effects, nominal: SensorConfig) -> list[str]:
    known = extensions.registry()
    if effects is None:
        names = [n for n, cls in known.items() if cls.candidate]
    else:
        names = [t.strip() for t in str(effects).split(",") if t.strip()]
        for n in names:
            if n not in known:
                raise ConfigError("--effects", n, f"unknown extension (known: {', '.join(known)})")
    # An extension the nominal sensor already has is part of the nominal model. It is refitted (from its block,
    # ``fit``; its row gives ``nominal_parameters``) only where the measured values alone fit it (every parameter
    # prefitted: another unit's lattice at another phase). Refitted by the score, the nominal's own parameters absorb
    # the general mismatch with another device: with kinect_v1 on the independent simulator's lattice capture
    # (640 x 480) an ir_noise refit went to no speckle and a third less read noise and gained 9.8 mm, more than the
    # true lattice (9.7 mm), by closing the nominal model's 19 % hole gap, which was there with nothing hidden too.
    return [n for n in names if n not in nominal.extensions or refittable(known[n])]


def refittable(cls) -> bool:
    """Whether an extension the nominal sensor has is a candidate again (``_effect_names``)."""
    return bool(cls.prefitted) and not cls.fittable


def _write(out: Path, result: dict, extended: SensorConfig, report) -> None:
    """Write everything into a temporary folder beside ``out`` and rename it into place (all or nothing; a killed
    run's temporary is removed by the next run on the same ``out``: ``atomic.atomic_folder``)."""
    with atomic_folder(out) as tmp:
        (tmp / "diagnosis.json").write_text(json_text(result))
        save_sensor(extended, tmp / "sensor_extended.yaml")
        report(tmp)


def check_inputs(capture, sensor: SensorConfig, out: Path, sensor_path, tile: int) -> None:
    """What ``diagnose`` refuses before its minutes of fitting: an output folder that is an input, cannot be written
    or is not empty, a tile that leaves one frame no held-out part, measured depth with no pixel in the sensor's
    range (an all-zero capture among them).

    Args:
        capture: the read capture folder (``data.io.read_capture``).
        sensor: the nominal sensor; ``sensor_path``: its file when it is not the capture's sensor.yaml, else None.
        out: the report folder to create.
        tile: the one-frame checkerboard's tile, px.
    Raises:
        ConfigError: naming the file (or option) and field.
    """
    check_outputs([out], read_files(sensor_path, sensor, input_files(capture)), overwrite=True, folder=True)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ConfigError(out, "", "output folder exists and is not empty")
    longest = max(capture.sensor.width_px, capture.sensor.height_px)
    if len(capture.frames) == 1 and tile > longest // 2:
        raise DDSError(f"--tile: must be at most {longest // 2} px (half the image's longer side), so that the one "
                       f"frame splits into fitting and held-out tiles; got {tile}")  # fmt: skip
    depth = np.stack([capture.depth_mm(i) for i in range(len(capture.frames))]).astype(np.float32) / MM_PER_M
    check_valid_depth(capture, depth, sensor)


def run_diagnose(opts: DiagnoseOptions) -> Diagnosis:
    """``dds diagnose``: ``diagnose`` with the command line's options (it checks its inputs itself)."""
    return diagnose(opts.capture, opts.out, opts.sensor, opts.tile, opts.seed, opts.effects, nuisance=opts.nuisance)
