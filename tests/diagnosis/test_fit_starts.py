"""Each extension's fit reaches its optimum: on data whose only difference from the nominal model is that effect,
the fit lands within FIT_TOLERANCE of the hidden value from two starts (the table's ``fit_start`` and one on the
other side of the hidden value).

The data is the project's own simulator with the effect (``scenarios.make_measured``): here the question is the
fit's optimisation (the parameter's scale, its learning rate, the frames it sees, a bound), not the model's
mismatch with another device; the independent simulator's tests judge that.
"""

from __future__ import annotations

import pytest

from dds_model.diagnosis import scenarios
from dds_model.diagnosis.diagnose import observe, split
from dds_model.diagnosis.fit import fit
from dds_model.diagnosis.scenarios import HIDDEN, draw, nominal
from dds_model.sim.extensions import registry
from tests.conftest import KINECT_PAPER
from tests.diagnosis.test_diagnose import effect_size

FIT_TOLERANCE = 0.1  # of the effect's size (for a scale: of scale - 1)
SEED = 3  # the data's noise (the diagnosis fits with seed 0)


def second_start(effect: str, hidden: dict) -> dict:
    """A start beyond the hidden value, as far from it as the table's start is on the other side (x2 of the effect
    for a log coordinate)."""
    cls = registry()[effect]
    start = {}
    for key, (coordinate, _) in cls.fittable.items():
        if key not in hidden:
            continue
        first = {**cls.defaults, **cls.fit_start}[key]
        start[key] = hidden[key] * 2.0 if coordinate == "log" else 2.0 * hidden[key] - first
    return start


@pytest.fixture(scope="module")
def captures(tmp_path_factory):
    made = {}

    def get(effect):
        if effect not in made:
            folder = tmp_path_factory.mktemp(effect) / "data"
            made[effect] = scenarios.make_measured(folder, {effect: draw(effect)}, preset=KINECT_PAPER, seed=SEED)
        return made[effect]

    return get


# An ir fit's answer scatters with the data's own noise draw more than FIT_TOLERANCE on a capture this small (4 frames
# of 160 x 120, 2 fitting frames): ambient light 1.15 hidden, fitted from both starts to within 0.5 % of each other,
# came out 1.27, 1.03, 1.07, 1.26 for data seeds 3 .. 6 (-11 .. +10 %), each the loss's own optimum. For them the test
# of the optimisation is that both starts land on the same optimum (START_AGREEMENT), and the bar on the hidden
# value is the data's scatter (IR_TOLERANCE).
START_AGREEMENT = 0.02
IR_TOLERANCE = 0.15
# ir_noise is left out: its two parameters trade along a valley (a larger speckle shape raises the signal's mean gain
# shape x scale, so the read noise must grow with it), and on this data the loss at the hidden value (shape 3.99, read
# sigma 8.46 counts: 0.016369) is above points far along it ((4.99, 12.5): 0.016177; (6.2, 18.3): 0.016184). The fits
# from the two starts end at (4.99, 12.5) and (6.20, 18.3): not an optimiser's failure, the data does not pin both.
# What is left for the diagnosis issue, not a tolerance to widen.
NOT_REACHED = ("ir_noise",)


@pytest.mark.parametrize("effect", [e for e in HIDDEN if e not in NOT_REACHED])
def test_a_fit_reaches_the_hidden_value_from_two_starts(captures, effect):
    from dds_model.data.io import read_capture

    hidden = draw(effect)
    capture = read_capture(captures(effect))
    sensor = nominal(KINECT_PAPER)
    obs = observe(capture, sensor, "sensor.yaml")
    fit_part, _, _ = split(obs, 12)
    want = effect_size(effect, hidden)
    ir = registry()[effect].stage == "ir"
    got = []
    for start in (None, second_start(effect, hidden)):
        got.append(effect_size(effect, fit(effect, sensor, {}, obs, fit_part, seed=0, start=start).parameters))
        bar = IR_TOLERANCE if ir else FIT_TOLERANCE
        assert abs(got[-1] - want) <= bar * abs(want), (effect, start, got[-1], want)
    if ir:
        assert abs(got[0] - got[1]) <= START_AGREEMENT * abs(want), (effect, got, want)
