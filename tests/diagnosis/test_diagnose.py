"""``dds diagnose``: hidden effects are found, nothing hidden gives "none", an effect outside the registry gives
"unexplained", two effects are ranked, the real frame is diagnosed, bad input is refused.

Every test makes measured data with the project's own simulator and an effect at a magnitude drawn from a seeded
range, writes the NOMINAL sensor into the capture folder (what the data's owner believes), and gives the diagnosis
only that folder. The diagnosis never sees the generator's sensor, seed or effect.
"""

from __future__ import annotations

import io
import json
import shutil

import numpy as np
import pytest
import torch

from dds_model.base.errors import ConfigError
from dds_model.cli import main
from dds_model.config import load_sensor, save_sensor
from dds_model.data.io import read_png_u16, write_png_u16
from dds_model.diagnosis import discrepancy, scenarios
from dds_model.diagnosis.diagnose import diagnose
from dds_model.diagnosis.discrepancy import TileStats, crps_map
from dds_model.diagnosis.rule import (
    BOOTSTRAP_REPLICATES,
    MIN_EFFECT_OF_FLOOR,
    P_MAX,
    Significance,
    bootstrap_weights,
    paired,
    significant,
)
from dds_model.diagnosis.scenarios import (
    HIDDEN,
    NOTHING_HIDDEN,
    NUMPY_HIDDEN,
    bilinear,
    column_ripple,
    draw,
    nominal,
    scene,
)
from dds_model.sim.extensions import registry
from dds_model.sim.extensions.depth_distortion_field import KNOTS
from dds_model.sim.extensions.disparity_quantization import STEP_CHOICES
from dds_model.studies.real_frame import make_floor_capture
from tests.conftest import KINECT_PAPER, NYU_FRAME, REAL_PATTERN, small_kinect

RELATIVE_TOLERANCE = 0.2  # fitted effect vs hidden effect (for a scale: of scale - 1)
# diagnosis.json rounds a gain to 1e-3 mm and the floor to 1e-2 mm: the rule's minimum gain read back from it is off by
# up to 0.0005 + MIN_EFFECT_OF_FLOOR x 0.005 mm.
ROUNDING_MM = 0.002
NOMINAL = nominal(KINECT_PAPER)  # the nominal sensor of every capture here: the paper's Kinect V1 at 160 x 120


def make_measured(folder, effects: dict):
    """``scenarios.make_measured`` by the paper's Kinect V1."""
    return scenarios.make_measured(folder, effects, preset=KINECT_PAPER)


def apply_in_numpy(folder, effect: str, p: dict):
    """``scenarios.apply_in_numpy`` on a capture by the nominal sensor."""
    return scenarios.apply_in_numpy(folder, effect, p, NOMINAL)


# ir_noise's two parameters are not both pinned by a capture this small: a larger speckle shape raises the speckle's
# mean gain (shape x scale) against the read noise, so shape and read sigma trade along a valley (the hidden 3.99 /
# 8.46 counts came out 4.88 / 12.6, and fits on the same data from other starts end anywhere from 4.5 / 10.6 to
# 6.4 / 18.6 at losses within 1 % of each other; tests/diagnosis/test_fit_starts.py). What the data determines is the
# noise relative to the signal at the intensities it holds: sqrt(1 / shape + (read / (shape scale I))^2) at a dim
# and at a bright lit dot (35 and 350 counts; a lit spot of a wall at 1.5 m is ~350 counts, ir_noise's doc).
IR_NOISE_AT_COUNTS = (35.0, 350.0)


def relative_ir_noise(params: dict, counts: float) -> float:
    """The IR noise's standard deviation over the signal at ``counts`` (speckle and read noise together)."""
    k, read = float(params["speckle_shape"]), float(params["read_sigma_counts"])
    gain = k * float(registry()["ir_noise"].defaults["speckle_scale"])
    return float(np.sqrt(1.0 / k + (read / (gain * counts)) ** 2))


def effect_size(effect: str, params: dict) -> float:
    """The one number tested within RELATIVE_TOLERANCE: how strong the effect is."""
    key = next(iter(HIDDEN[effect]))
    if effect == "disparity_quantization":
        key = "steps_per_px"
    value = params[key]
    return value - 1.0 if effect == "depth_scale" else value


@pytest.mark.parametrize("effect", list(HIDDEN))
def test_a_hidden_effect_is_found_fitted_and_halves_the_heldout_score(tmp_path, effect):
    candidates = {n for n, cls in registry().items() if cls.candidate}
    assert set(HIDDEN) | set(NUMPY_HIDDEN) == candidates, "every candidate extension has a hidden-effect test"
    hidden = draw(effect)
    result = diagnose(make_measured(tmp_path / "data", {effect: hidden}), tmp_path / "report")
    assert result.cause == effect, (hidden, result.candidates[:3])
    if effect == "ir_noise":
        for counts in IR_NOISE_AT_COUNTS:
            got, want = relative_ir_noise(result.parameters, counts), relative_ir_noise(hidden, counts)
            assert abs(got - want) <= RELATIVE_TOLERANCE * want, (counts, got, want, result.parameters)
    else:
        got, want = effect_size(effect, result.parameters), effect_size(effect, hidden)
        assert abs(got - want) <= RELATIVE_TOLERANCE * abs(want), (got, want, result.parameters)
    # The score above its floor at least halves (the floor: D of the model against itself, see discrepancy).
    assert result.gain >= 0.5, (result.gain, result.heldout_score_mm)
    rm = result.heldout_rmse_mm
    if registry()[effect].stage != "ir" and effect != "disparity_quantization":
        assert rm["after"] < rm["before"], rm  # a deterministic error: the pixel-wise RMSE falls too
    for name in ("diagnosis.json", "sensor_extended.yaml", "report.md", "residual_maps.png", "error_curves.png"):
        assert (tmp_path / "report" / name).is_file()
    extended = load_sensor(tmp_path / "report" / "sensor_extended.yaml")
    assert effect in extended.extensions
    assert json.loads((tmp_path / "report" / "diagnosis.json").read_text())["cause"] == effect


def test_nothing_hidden_gives_none(tmp_path):
    result = diagnose(make_measured(tmp_path / "data", {}), tmp_path / "report")
    assert result.cause == "none", result.heldout_rmse_mm
    assert not load_sensor(tmp_path / "report" / "sensor_extended.yaml").extensions


def test_an_effect_outside_the_registry_is_unexplained_and_its_factor_named(tmp_path):
    """A periodic ripple of depth across the image columns (no extension models it)."""
    data = column_ripple(make_measured(tmp_path / "data", {}))
    result = diagnose(data, tmp_path / "report")
    assert result.cause == "unexplained", result.candidates[:3]
    assert result.correlates_with == "column", result.structure["correlations"]
    assert "column" in (tmp_path / "report" / "report.md").read_text()


def test_two_effects_the_larger_first_the_other_as_next_gain(tmp_path):
    effects = {"depth_scale": {"scale": 1.03}, "temporal_drift": {"rate_per_min": 0.01}}
    result = diagnose(make_measured(tmp_path / "data", effects), tmp_path / "report")
    assert result.cause == "depth_scale", result.candidates[:3]
    assert result.next is not None and result.next["effect"] == "temporal_drift", result.next_candidates[:3]
    assert set(load_sensor(tmp_path / "report" / "sensor_extended.yaml").extensions) == set(effects)


def test_the_real_kinect_frame_is_diagnosed_as_its_disparity_lattice(tmp_path):
    """The real NYU Kinect frame's floor at half size: the device's 1/8 px lattice (1/16 px of the half-size image)."""
    frame = NYU_FRAME
    assert frame.is_file()
    cap = make_floor_capture(tmp_path / "real", frame, KINECT_PAPER, scale=2)
    result = diagnose(cap, tmp_path / "report")
    assert result.structure["distinct_values"]["lattice"]["steps_per_px"] == 16
    assert result.cause == "disparity_quantization", result.candidates[:3]
    assert result.parameters["steps_per_px"] == 16
    assert result.split.startswith("checkerboard")


def test_bad_input_is_refused_with_one_line_and_nothing_written(tmp_path, capsys):
    data = make_measured(tmp_path / "data", {})
    bad = tmp_path / "missing"
    shutil.copytree(data, bad)
    (bad / "depth" / "000002.png").unlink()
    with pytest.raises(ConfigError, match="frames.csv.*line 4.depth"):
        diagnose(bad, tmp_path / "r1")
    wrong = tmp_path / "wrong.yaml"
    save_sensor(small_kinect(load_sensor(KINECT_PAPER), 2), wrong)
    with pytest.raises(ConfigError, match="wrong.yaml.*image"):
        diagnose(data, tmp_path / "r2", sensor_path=wrong)
    empty = tmp_path / "empty"
    shutil.copytree(data, empty)
    for png in (empty / "depth").glob("*.png"):
        write_png_u16(png, np.zeros((120, 160), np.uint16))
    # diagnose and the command line refuse it alike, before ray tracing: no depth in the sensor's range.
    with pytest.raises(ConfigError, match="frames.csv.*no pixel of any frame has a depth in the sensor's range"):
        diagnose(empty, tmp_path / "r3")
    assert main(["diagnose", str(empty), "--out", str(tmp_path / "r4")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "frames.csv" in err and "no pixel of any frame has a depth" in err
    assert not any(p.name.startswith(("r1", "r2", "r3", "r4", ".r")) for p in tmp_path.iterdir())


# --- Data the diagnosis did not make -------------------------------------------------------------------------------
# The data's sensor and scene differ from the nominal ones in ways no extension names (a nuisance mismatch: the real
# Kinect pattern, focal 460 px at full size, where the nominal sensor has the generated one; more IR noise; darker
# materials; pose errors), and the hidden effect is applied by numpy to the depth PNGs, outside the registry's code.


def make_mismatched(folder, seed: int = 0, room=scene):
    """``scenarios.make_mismatched`` with the real Kinect pattern (the package's data)."""
    assert REAL_PATTERN.is_file(), f"real pattern missing: {REAL_PATTERN}"
    return scenarios.make_mismatched(folder, REAL_PATTERN, seed, room, preset=KINECT_PAPER)


@pytest.mark.parametrize("effect", list(NUMPY_HIDDEN))
def test_an_effect_applied_outside_the_registry_on_mismatched_data_is_found(
    tmp_path, effect, mismatched_effect_capture
):
    hidden = NUMPY_HIDDEN[effect]
    data = apply_in_numpy(mismatched_effect_capture(tmp_path / "data"), effect, hidden)
    result = diagnose(data, tmp_path / "report")
    assert result.cause == effect, [(c["effect"], c["significance"]) for c in result.candidates[:4]]
    if effect == "depth_distortion_field":
        # The fields where the data has depth: their RMS difference within the tolerance of the field's own RMS (a
        # knot whose neighbourhood is all border or shadow is not comparable).
        h, w = NOMINAL.height_px, NOMINAL.width_px
        seen = np.any([read_png_u16(f, f, "depth") > 0 for f in sorted((data / "depth").glob("*.png"))], axis=0)
        want = bilinear(np.asarray(hidden["knots"]), h, w)[seen]
        knots = np.array([result.parameters[k] for k in KNOTS]).reshape(np.shape(hidden["knots"]))
        got = bilinear(knots, h, w)[seen]
        err, size = np.sqrt(np.mean((got - want) ** 2)), np.sqrt(np.mean((want - 1) ** 2))
        assert err <= RELATIVE_TOLERANCE * size, (knots.round(4), hidden["knots"], err, size)
    else:
        got, want = effect_size(effect, result.parameters), effect_size(effect, hidden)
        assert abs(got - want) <= RELATIVE_TOLERANCE * abs(want), (got, want, result.parameters)
    assert result.significance["p"] <= P_MAX and result.significance["gain_mm"] > 0
    assert result.named[0]["effect"] == effect


@pytest.mark.parametrize("room, seed", NOTHING_HIDDEN, ids=[f"{room.__name__}-{seed}" for room, seed in NOTHING_HIDDEN])
def test_nothing_hidden_on_mismatched_data_names_no_deterministic_effect(tmp_path, room, seed):
    """The nuisance mismatch alone (#13: 5 seeds x 2 rooms): the nominal model misses the data (noise, reflectance,
    poses), but no effect of the depth's geometry is named; only an extension that lowers the IR's signal to noise,
    as the data's noise does, may be, and never one below the rule's significance (p <= P_MAX and a gain of at
    least MIN_EFFECT_OF_FLOOR of the floor)."""
    result = diagnose(make_mismatched(tmp_path / "data", seed, room), tmp_path / "report")
    snr_like = {n for n, cls in registry().items() if cls.stage == "ir"}
    floor = result.heldout_score_mm["floor"]
    for named in result.named:
        sig = named["significance"]
        assert named["effect"] in snr_like, result.named
        assert sig["p"] <= P_MAX and sig["gain_mm"] >= MIN_EFFECT_OF_FLOOR * floor - ROUNDING_MM, (named, floor)
    assert result.cause in {"none", "unexplained"} | snr_like


def test_a_lattice_that_is_not_a_step_choice_is_not_reported_as_one(tmp_path, mismatched_effect_capture):
    data = apply_in_numpy(mismatched_effect_capture(tmp_path / "data"), "disparity_quantization",
                          {"steps_per_px": 12, "offset_px": 0.02})  # fmt: skip
    result = diagnose(data, tmp_path / "report")
    assert 12 not in STEP_CHOICES
    assert "disparity_quantization" not in [n["effect"] for n in result.named], result.named


# --- The score and the rule in isolation ---------------------------------------------------------------------------


def test_the_crps_is_lowest_at_the_matching_spread():
    """A proper score: measured depth spread 20 mm about the truth; simulated spreads 10 .. 30 mm; also a bias."""
    g = torch.Generator().manual_seed(0)
    shape = (1, 1, 300, 400)
    y = 2.0 + 0.02 * torch.randn(shape, generator=g)
    ok = torch.ones(shape, dtype=torch.bool)

    def mean_crps(sigma, bias=0.0):
        sim = 2.0 + bias + sigma * torch.randn((1, 2, *shape[2:]), generator=g)
        s, where = crps_map(y, ok, sim, torch.ones_like(sim, dtype=torch.bool), ok)
        return float(s[where].mean())

    spreads = [0.010, 0.015, 0.020, 0.025, 0.030]
    scores = [mean_crps(sd) for sd in spreads]
    assert spreads[int(np.argmin(scores))] == 0.020, scores
    assert mean_crps(0.020, bias=0.01) > mean_crps(0.020) + 0.001


def _crps_stats(per_unit_m: np.ndarray) -> TileStats:
    u = per_unit_m.size
    zero = np.zeros(u)
    return TileStats(per_unit_m * 100, np.full(u, 100.0), np.zeros((u, 1)), np.zeros((u, 1)), np.zeros((u, 1)),
                     zero, zero, zero, zero)  # fmt: skip


def test_the_paired_rule_at_its_thresholds():
    rng = np.random.default_rng(0)
    frames, units = 2, 60
    w = bootstrap_weights(frames, units, BOOTSTRAP_REPLICATES, 1)
    ref = 0.010 + 0.002 * rng.normal(size=frames * units)
    gain = 0.0005 + 0.0002 * rng.normal(size=ref.size)
    sig = paired(_crps_stats(ref), _crps_stats(ref - gain), w)
    assert sig.gain_mm == pytest.approx(gain.mean() * 1000, rel=1e-9)
    assert sig.p == pytest.approx(1 / (BOOTSTRAP_REPLICATES + 1)) and sig.z > 10
    # The minimum effect: a gain of exactly MIN_EFFECT_OF_FLOOR x floor counts, a hair less does not.
    at = sig.gain_mm / MIN_EFFECT_OF_FLOOR
    assert significant(sig, at * (1 - 1e-9)) and not significant(sig, at * 1.001)
    # The p threshold, on either side.
    assert significant(Significance(1.0, 0.3, 3.3, P_MAX), 1.0)
    assert not significant(Significance(1.0, 0.3, 3.3, P_MAX * 1.01), 1.0)
    # No gain on average: not significant.
    null = paired(_crps_stats(ref), _crps_stats(ref - 0.0005 * rng.normal(size=ref.size)), w)
    assert not significant(null, 1.0) and null.p > 0.01
    # A gain in one frame only (the other loses a little): the tiles alone would call it significant, the frames
    # resampled do not.
    one = np.r_[np.full(units, 0.001), np.full(units, -0.0002)] + 0.0001 * rng.normal(size=ref.size)
    tiles_only = bootstrap_weights(1, frames * units, BOOTSTRAP_REPLICATES, 1)
    assert significant(paired(_crps_stats(ref), _crps_stats(ref - one), tiles_only), 1.0)
    assert not significant(paired(_crps_stats(ref), _crps_stats(ref - one), w), 1.0)


def test_the_tile_sums_give_the_score_back():
    """D from the per-tile sums (all weights 1) is ``discrepancy.score``'s D: CRPS, failed shares per depth bin,
    ties."""
    g = torch.Generator().manual_seed(3)
    shape = (2, 1, 60, 80)
    clean = 1.0 + 2.0 * torch.rand(shape, generator=g)
    measured = torch.round((clean + 0.01 * torch.randn(shape, generator=g)) * 200) / 200  # a coarse lattice: ties
    valid_m = torch.rand(shape, generator=g) > 0.1
    sim = clean + 0.012 * torch.randn((2, 2, 60, 80), generator=g)
    valid_s = torch.rand(sim.shape, generator=g) > 0.05
    mask = torch.rand(shape, generator=g) > 0.2
    args = (measured * valid_m, valid_m, sim, valid_s, clean, mask)
    want = discrepancy.score(*args).score_mm
    got = discrepancy.weighted_score(discrepancy.tile_stats(*args, 16), np.ones((1, 2 * 4 * 5)))[0]
    assert got == pytest.approx(want, rel=1e-5)


def _on_lattice(z_m: np.ndarray, fb: float, steps: int, offset_px: float) -> np.ndarray:
    """Depth (m, whole mm) of a device that rounds its disparity f b / z to offset_px + k / steps (numpy)."""
    d = fb / z_m
    return np.round(fb / (offset_px + np.round((d - offset_px) * steps) / steps) * 1000.0) / 1000.0


def test_a_lattice_half_a_step_off_costs_the_score_what_the_ties_do_not_see():
    """Depth values on a 1/8 px lattice, simulated on the same steps at the same offset, at half a step off and
    continuous: the tie share is alike on both lattices and the lattice term tells them apart (|dR| ~ 2 half a step
    off, ~1 against continuous values, ~0 on the same lattice or without a lattice given); the tile sums give it
    back."""
    rng = np.random.default_rng(4)
    fb, steps = 43.5, 8
    shape = (2, 1, 60, 80)
    v, u = np.mgrid[:60, :80]
    clean = np.broadcast_to(1.2 + 0.02 * v + 0.01 * u, shape)  # 1.2 .. 3.2 m: many lattice steps
    noisy = lambda k: clean[:, :1] + 0.004 * rng.standard_normal((2, k, 60, 80))  # noqa: E731
    measured = torch.from_numpy(_on_lattice(noisy(1), fb, steps, 0.11))
    t = lambda x: torch.from_numpy(np.ascontiguousarray(x))  # noqa: E731
    args = lambda sim: (measured, measured > 0, t(sim), t(sim) > 0, t(clean), torch.ones(shape, dtype=torch.bool))  # noqa: E731
    lattice = discrepancy.Lattice(steps, fb)
    same, off, cont = _on_lattice(noisy(2), fb, steps, 0.11), _on_lattice(noisy(2), fb, steps, 0.11 + 1 / 16), noisy(2)
    scores = {
        k: discrepancy.score(*args(x), lattice=lattice) for k, x in (("same", same), ("off", off), ("cont", cont))
    }
    assert scores["same"].lattice_gap < 0.1, scores["same"]
    assert scores["off"].lattice_gap > 1.5, scores["off"]
    assert 0.7 < scores["cont"].lattice_gap < 1.2, scores["cont"]
    assert abs(scores["off"].ties_simulated - scores["same"].ties_simulated) < 0.05, scores
    gain = scores["off"].score_mm - scores["same"].score_mm
    assert gain > discrepancy.LATTICE_WEIGHT_MM * 1.4, scores
    assert discrepancy.score(*args(off)).lattice_gap == 0.0  # no lattice given: no term
    for x in (same, off):
        a = args(x)
        want = discrepancy.score(*a, lattice=lattice).score_mm
        got = discrepancy.weighted_score(discrepancy.tile_stats(*a, 16, lattice=lattice), np.ones((1, 2 * 4 * 5)))[0]
        assert got == pytest.approx(want, rel=1e-5)


def test_progress_writes_plain_lines_without_a_terminal_only_for_slow_work(monkeypatch):
    """A log or a pipe gets a line every PLAIN_EVERY_S once PLAIN_AFTER_S have passed (and a last one); quick work
    stays silent; DDS_PROGRESS=0 silences it."""
    from dds_model.base import progress as prog

    monkeypatch.delenv("DDS_PROGRESS", raising=False)
    clock = iter(range(0, 1000, 3))  # every call to the clock: 3 s later
    monkeypatch.setattr(prog.time, "monotonic", lambda: float(next(clock)))
    log = io.StringIO()
    assert list(prog.progress(range(10), "fit", stream=log)) == list(range(10))
    lines = log.getvalue().splitlines()
    assert lines[0] == "fit: 2/10  6.0 s" and lines[-1].startswith("fit: 10/10") and "\r" not in log.getvalue()
    assert 2 <= len(lines) <= 5
    quick = io.StringIO()
    monkeypatch.setattr(prog.time, "monotonic", lambda: 0.0)
    list(prog.progress(range(10), "fit", stream=quick))
    assert quick.getvalue() == ""
    monkeypatch.setenv("DDS_PROGRESS", "0")
    clock = iter(range(0, 1000, 3))
    monkeypatch.setattr(prog.time, "monotonic", lambda: float(next(clock)))
    silent = io.StringIO()
    list(prog.progress(range(10), "fit", stream=silent))
    prog.note("a phase", stream=silent)
    assert silent.getvalue() == ""


def test_alternatives_are_the_significant_candidates_the_winner_does_not_beat():
    """``diagnose.alternatives``: of three significant candidates, one as good as the winner (their paired
    difference is noise) is an alternative, one clearly worse is not; nor is one that is not significant."""
    from dds_model.diagnosis.diagnose import Candidate, alternatives
    from dds_model.diagnosis.fit import Fitted

    rng = np.random.default_rng(1)
    frames, units = 2, 60
    w = bootstrap_weights(frames, units, BOOTSTRAP_REPLICATES, 2)
    ref = 0.010 + 0.002 * rng.normal(size=frames * units)
    floor_mm = 1.0

    def cand(name, per_unit, share=0.9):
        stats = _crps_stats(per_unit)
        score = discrepancy.Score(float(per_unit.mean() * 1000), 0.0, 0.0, 0.0, 0.0, 0.0)
        sig = paired(_crps_stats(ref), stats, w)
        return Candidate(Fitted(name, {}, {}, 1), score, stats, significance=sig, explains={"depth_m": share})

    win = cand("a", ref - 0.004 + 0.0002 * rng.normal(size=ref.size))
    alike = cand("b", ref - 0.004 + 0.0002 * rng.normal(size=ref.size))
    worse = cand("c", ref - 0.002 + 0.0002 * rng.normal(size=ref.size))
    null = cand("d", ref + 0.0002 * rng.normal(size=ref.size))
    assert all(significant(c.significance, floor_mm) for c in (win, alike, worse))
    assert not significant(null.significance, floor_mm)
    got = alternatives(win, [win, alike, worse, null], w, floor_mm)
    assert [a["effect"] for a in got] == ["b"], got
    assert got[0]["confirmed"] is True
    # As good by the score but not removing its structure: listed, and said to be unconfirmed.
    unconfirmed = cand("e", ref - 0.004 + 0.0002 * rng.normal(size=ref.size), share=0.1)
    got = alternatives(win, [win, alike, unconfirmed], w, floor_mm)
    assert [(a["effect"], a["confirmed"]) for a in got] == [("b", True), ("e", False)], got


def _candidate(name, per_unit, n_params, ref, w, explains):
    """A ``diagnose.Candidate`` whose held-out statistics are ``per_unit`` CRPS (m per tile), judged against ``ref``."""
    from dds_model.diagnosis.diagnose import Candidate
    from dds_model.diagnosis.fit import Fitted

    stats = _crps_stats(per_unit)
    score = discrepancy.Score(float(per_unit.mean() * 1000), 0.0, 0.0, 0.0, 0.0, 0.0)
    sig = paired(_crps_stats(ref), stats, w)
    return Candidate(Fitted(name, {}, {}, n_params), score, stats, significance=sig, explains=explains)


def _choice_bed(seed: int, explains: dict):
    """(rng, bootstrap weights, the reference's per-unit CRPS, a candidate maker) of two frames of 60 units: what the
    choose tests draw their candidates from (the rng goes on from the reference's draws)."""
    rng = np.random.default_rng(seed)
    frames, units = 2, 60
    w = bootstrap_weights(frames, units, BOOTSTRAP_REPLICATES, 3)
    ref = 0.030 + 0.002 * rng.normal(size=frames * units)
    return rng, w, ref, lambda name, per_unit, n_params: _candidate(name, per_unit, n_params, ref, w, explains)


def test_a_candidate_that_beats_the_best_ranked_one_significantly_is_chosen():
    """``diagnose.choose``: the parameter penalty ranks a 12-parameter candidate behind a 1-parameter one whose gain
    is a third of its own; the paired rule between the two says the larger one is significantly better, so it is
    chosen. A 12-parameter candidate as good as the small one is not (the rank breaks that tie)."""
    from dds_model.diagnosis.diagnose import choose

    rng, w, ref, cand = _choice_bed(4, {"depth_m": 0.9})

    small = cand("small", ref - 0.002 + 0.0002 * rng.normal(size=ref.size), 1)
    large = cand("large", ref - 0.006 + 0.0002 * rng.normal(size=ref.size), 12)
    tie = cand("tie", ref - 0.002 + 0.0002 * rng.normal(size=ref.size), 12)
    floor_mm = 1.0
    assert all(significant(c.significance, floor_mm) for c in (small, large, tie))
    assert choose([small, large], floor_mm, w) is large
    assert choose([small, tie], floor_mm, w) is small


def test_of_two_candidates_the_data_do_not_tell_apart_the_one_with_fewer_parameters_is_named():
    """``diagnose.choose``: a 2-parameter candidate ranked ahead (a lower score by more than its 3 % penalty) but not
    significantly better than a 1-parameter one is not named: the fewer parameters are. Where it is significantly
    better, it is named."""
    from dds_model.diagnosis.diagnose import choose, rank

    rng, w, ref, cand = _choice_bed(5, {"holes": 0.9})

    one = cand("one", ref - 0.005 + 0.002 * rng.normal(size=ref.size), 1)
    two = cand("two", one.stats.crps_sum / 100 - 0.0009 + 0.010 * rng.normal(size=ref.size), 2)
    better = cand("better", one.stats.crps_sum / 100 - 0.008 + 0.0002 * rng.normal(size=ref.size), 2)
    floor_mm = 1.0
    assert rank(two) < rank(one), (rank(two), rank(one))
    assert not significant(paired(one.stats, two.stats, w), floor_mm)
    assert choose([one, two], floor_mm, w) is one
    assert choose([one, better], floor_mm, w) is better
