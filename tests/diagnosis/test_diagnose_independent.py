"""``dds diagnose`` on captures another simulator made (``indep_sim``: open3d ray casting, its own dot pattern,
speckle, shot and read noise, a hard ZNCC matcher), the shipped presets as the nominal sensor.

The nominal model misses such data by several times its own floor before any effect is hidden (another pattern,
another matcher): these cases check that the rule names the effect that explains the residual's structure, and
reports what it leaves as an unexplained remainder, instead of naming the effect that lowers the mean most or
throwing a true effect away because a general mismatch remains. Each case is a full diagnosis of 8 frames of
320 x 240 (minutes on 2 cores), so the suite runs a few; ``examples/diagnose_independent.py`` runs the whole table
(every registered effect, the two outside effects, nothing hidden in several seeds and rooms, both presets).
"""

from __future__ import annotations

import pytest

from dds_model.diagnosis.diagnose import diagnose
from tests.diagnosis import indep_sim

SCALE = 2  # 320 x 240
RELATIVE_TOLERANCE = 0.2


@pytest.mark.parametrize("effect", ["temporal_drift"])
def test_a_drift_is_named_with_its_rate_and_the_general_mismatch_left_as_remainder(tmp_path, effect):
    """The case the rule got wrong: a depth scale drifting with time was named ``disparity_offset`` (it lowers the
    mean error); the drift is what removes the time ramp of the residual."""
    data = indep_sim.make_capture(tmp_path / "data", effect, preset="kinect_v1_paper", scale=SCALE, seed=0)
    result = diagnose(data, tmp_path / "report")
    assert result.cause == effect, (result.candidates[:3], result.rejected)
    want = indep_sim.expected_fit(effect, indep_sim.HIDDEN[effect], SCALE)["rate_per_min"]
    got = result.parameters["rate_per_min"]
    assert abs(got - want) <= RELATIVE_TOLERANCE * abs(want), (got, want)
    assert result.named[0]["explains"]["time_s"] >= 0.5, result.named[0]
    assert result.remainder["excess_over_floor"]["gain_mm"] > 0, result.remainder


def test_nothing_hidden_names_nothing_and_leaves_the_mismatch_unexplained(tmp_path):
    """The other device with nothing hidden: its matcher's general mismatch (more failures in dim blocks, a larger
    sub-pixel spread) used to be named as an IR effect (``pattern_blur``, p 0.0005). No effect is named; the
    mismatch is reported as unexplained."""
    data = indep_sim.make_capture(tmp_path / "data", None, preset="kinect_v1_paper", scale=SCALE, seed=0)
    result = diagnose(data, tmp_path / "report")
    assert result.named == [], (result.named, result.candidates[:3])
    assert result.cause == "unexplained", result.cause
    assert result.remainder["unexplained"], result.remainder


def test_a_slant_bias_outside_the_registry_is_unexplained_along_the_incidence(tmp_path):
    """A depth bias that grows with the surface's incidence (no registered extension models it): a 12-knot depth
    field took most of it on the slanted floor and was named, a confident wrong cause. The field leaves the
    dominant structure, along the incidence, which it does not predict: "unexplained", along the incidence."""
    effect = "incidence_bias"
    params, factor = indep_sim.OUTSIDE[effect]
    data = indep_sim.make_capture(tmp_path / "data", effect, params, preset="kinect_v1_paper", scale=SCALE, seed=0)
    result = diagnose(data, tmp_path / "report")
    assert result.named == [], (result.named, result.rejected)
    assert result.cause == "unexplained" and result.correlates_with == factor, result.correlates_with


def test_a_slant_bias_is_unexplained_at_full_size_beside_the_shipped_presets_larger_mismatch(tmp_path):
    """The same slant bias at 640 x 480 with the shipped preset as nominal: the other device's noise is most of the
    residual's variance there, so the 12-knot field left only 3 % of it along the incidence (18.0 -> 6.1 mm^2 of
    ~190) and was named, a confident wrong cause. It leaves a third of the incidence structure, which it does not
    predict (``explain.PROXY_LEAVES``): "unexplained", along the incidence. Only the field is fitted (the one that
    was named; the whole registry gave the same answer, docs/diagnosis.md), so the case takes seconds, not minutes."""
    effect = "incidence_bias"
    params, factor = indep_sim.OUTSIDE[effect]
    data = indep_sim.make_capture(tmp_path / "data", effect, params, preset="kinect_v1", scale=1, seed=0)
    result = diagnose(data, tmp_path / "report", effects="depth_distortion_field")
    assert result.named == [], (result.named, result.rejected)
    assert result.cause == "unexplained" and result.correlates_with == factor, result.correlates_with
    field = next(c for c in result.candidates if c["effect"] == "depth_distortion_field")
    assert field["leaves"] == factor, field


def test_a_blur_at_full_size_is_named_a_blur_not_ambient_light(tmp_path):
    """The other device's 1 px blur at 640 x 480 with the shipped preset as nominal, 4 frames: `ambient_ir` was
    named, a confident wrong cause. The blur's held-out score has a narrow valley near 0.67 px (29 mm; 43 at
    0.75 px) and from about 1.1 px every pixel is a hole, where the loss is its hole term alone (28 mm): Adam's steps
    crossed the valley into that plateau (1.31 px, no held-out pixel left to score). With 8 frames the fit stopped at
    0.736 px (held-out 40.8 mm against 28.5 near 0.67 px) and `ambient_ir` won as well. An ir fit now goes back to its
    lowest loss and ends with a search on the hard score of its fitting frames (``fit._polish``). Only the two
    candidates that competed are fitted."""
    data = indep_sim.make_capture(tmp_path / "data", "pattern_blur", preset="kinect_v1", scale=1, seed=0, frames=4)
    result = diagnose(data, tmp_path / "report", effects="pattern_blur,ambient_ir")
    assert result.cause == "pattern_blur", (result.candidates, result.rejected)
    scores = {c["effect"]: c["heldout_score_mm"] for c in result.candidates}
    assert scores["pattern_blur"] < scores["ambient_ir"], scores


@pytest.mark.parametrize("effect", ["disparity_quantization", None])
def test_another_units_lattice_phase_is_named_with_the_shipped_preset(tmp_path, effect):
    """The shipped preset already has the Kinect's 1/8 px lattice (offset 0.113 px); the other device's lattice at
    offset 0.05 px was missed: the preset's own extension was no candidate, and neither the tie share nor a
    concentration sees where a lattice lies. The lattice is refitted from the measured values (``refittable``) and
    the score's lattice term compares phases: named, at the data's offset. With nothing hidden the refit is the
    nominal's lattice and nothing is named. Only the after-matcher candidates that could take a lattice's place are
    fitted (a disparity offset acts before the lattice, so it cannot move its phase)."""
    data = indep_sim.make_capture(tmp_path / "data", effect, preset="kinect_v1", scale=SCALE, seed=0, frames=4)
    result = diagnose(data, tmp_path / "report", effects="disparity_quantization,disparity_offset")
    if effect is None:
        assert result.named == [], (result.named, result.candidates)
        return
    assert result.cause == effect, (result.candidates, result.rejected)
    want = indep_sim.expected_fit(effect, indep_sim.HIDDEN[effect], SCALE)
    got = result.parameters
    assert got["steps_per_px"] == want["steps_per_px"], got
    step = 1.0 / want["steps_per_px"]
    off = (got["offset_px"] - want["offset_px"] + step / 2) % step - step / 2  # the offset is known modulo a step
    assert abs(off) <= 0.1 * step, (got, want)
    row = result.named[0]
    assert row["nominal_parameters"]["offset_px"] == pytest.approx(0.11348 / SCALE, abs=1e-6), row
    assert row["explains"]["lattice"] >= 0.5, row
