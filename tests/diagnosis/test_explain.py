"""``diagnosis.explain``: the structures of a residual made with numpy, and the share a model removes of each.

The measured frames are a noise-free depth (a tilted plane) times an effect written here in numpy; the "simulations"
are that depth with and without a correction, plus numpy noise. Nothing comes from the simulator.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dds_model.config import SensorConfig, load_sensor
from dds_model.diagnosis import discrepancy, explain
from dds_model.diagnosis.fit import Observed
from dds_model.diagnosis.structure import FACTORS, curve, distinct_values, factor_maps
from dds_model.sim.extensions import registry
from tests.conftest import KINECT_PAPER

H, W, N = 60, 80, 4
PERIOD_S = 20.0


def plane(n: int = N) -> torch.Tensor:
    v, u = np.mgrid[:H, :W]
    z = 1.5 + 0.004 * v + 0.002 * u
    return torch.from_numpy(np.broadcast_to(z, (n, 1, H, W)).copy()).float()


def observed(measured: torch.Tensor) -> Observed:
    clean = plane(measured.shape[0])
    t = torch.arange(measured.shape[0], dtype=torch.float32) * PERIOD_S
    mask = torch.ones_like(clean, dtype=torch.bool)
    return Observed(measured, clean.clone(), clean, torch.zeros_like(clean), t, mask)


def sensor() -> SensorConfig:
    return load_sensor(KINECT_PAPER).replace(width_px=W, height_px=H, fx_px=70.0, fy_px=70.0, cx_px=39.5, cy_px=29.5)


def noisy(z: torch.Tensor, seed: int, draws: int = 2, sigma: float = 0.001) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    depth = z.repeat(1, draws, 1, 1) + sigma * torch.randn(z.shape[0], draws, H, W, generator=g)
    return depth, torch.ones_like(depth, dtype=torch.bool)


def structure_of(obs: Observed, sim) -> explain.Structure:
    frames = list(range(obs.measured.shape[0]))
    mask = torch.ones_like(obs.measured, dtype=torch.bool)
    score = discrepancy.score(obs.measured, obs.valid, sim[0], sim[1], obs.depth_clean, mask)
    maps = {**factor_maps(obs, sensor()), **explain.reference_maps(obs, sensor(), distinct_values(obs, sensor()))}
    return explain.measure(obs, maps, frames, mask, sim, score)


def drifting(rate_per_frame: float, seed: int = 0) -> torch.Tensor:
    clean = plane()
    drift = 1.0 + rate_per_frame * torch.arange(N, dtype=torch.float32).view(N, 1, 1, 1)
    return noisy(clean * drift, seed, draws=1)[0]


def test_a_time_ramp_is_the_dominant_structure_and_only_a_drift_removes_it():
    obs = observed(drifting(0.01))
    nominal = structure_of(obs, noisy(plane(), 1))
    assert nominal.dominant() == "time_s", nominal.as_dict()
    # A constant scale that takes out the mean error leaves the ramp; a drift of the same size removes it.
    scaled = structure_of(obs, noisy(plane() * 1.015, 2))
    drift = 1.0 + 0.01 * torch.arange(N, dtype=torch.float32).view(N, 1, 1, 1)
    drifted = structure_of(obs, noisy(plane() * drift, 3))
    assert explain.removed(nominal, scaled, ["time_s"])["time_s"] < 0.1
    assert explain.removed(nominal, drifted, ["time_s"])["time_s"] > 0.9


def test_a_mean_model_that_leaves_the_dominant_structure_it_does_not_predict_is_a_proxy():
    """A time ramp: a constant scale (which predicts depth and the mean) lowers the mean error and leaves the ramp,
    the dominant structure, which it does not predict; a drift leaves no ramp; an effect that predicts no factor
    (holes, spread) is not judged by the mean's structure."""
    obs = observed(drifting(0.01))
    nominal = structure_of(obs, noisy(plane(), 1))
    scaled = structure_of(obs, noisy(plane() * 1.015, 2))
    drift = 1.0 + 0.01 * torch.arange(N, dtype=torch.float32).view(N, 1, 1, 1)
    drifted = structure_of(obs, noisy(plane() * drift, 3))
    assert explain.leaves_dominant(nominal, scaled, ("depth_m", "mean")) == "time_s", scaled.as_dict()
    assert explain.leaves_dominant(nominal, drifted, ("row", "column")) is None, drifted.as_dict()
    assert explain.leaves_dominant(nominal, scaled, ("time_s",)) is None
    assert explain.leaves_dominant(nominal, scaled, ("holes", "spread")) is None


def test_a_model_that_takes_part_of_a_dominant_structure_under_a_large_general_mismatch_is_a_proxy():
    """A time ramp under pixel noise ten times the ramp's spread (another device's general mismatch: the ramp's curve
    holds about 1 % of the residual's variance). A row/column model that takes 75 % of the ramp's variance (half its
    amplitude) leaves under DOMINANT_LEFT of the variance along time, yet it is a proxy for the ramp, which it does
    not predict; one that takes all of it is not; one that leaves the ramp untouched is not a proxy for it either
    (the ramp is a remainder beside whatever that model explains)."""
    g = torch.Generator().manual_seed(7)
    clean = plane()
    ramp = 1.0 + 0.004 * torch.arange(N, dtype=torch.float32).view(N, 1, 1, 1)
    obs = observed(clean * ramp + 0.04 * torch.randn(clean.shape, generator=g))

    def model(share_of_amplitude: float, seed: int) -> explain.Structure:
        return structure_of(obs, noisy(clean * (1.0 + share_of_amplitude * (ramp - 1.0)), seed, sigma=0.04))

    nominal, half, whole, untouched = model(0.0, 1), model(0.5, 2), model(1.0, 3), model(0.0, 4)
    assert nominal.dominant() == "time_s", nominal.as_dict()
    assert nominal.along_mm2["time_s"] < 0.05 * nominal.total_mm2, nominal.as_dict()
    assert half.along_mm2["time_s"] < explain.DOMINANT_LEFT * half.total_mm2, half.as_dict()
    taken = explain.removed(nominal, half, ["time_s"])["time_s"]
    assert 0.6 < taken < 0.85, taken
    assert explain.leaves_dominant(nominal, half, ("row", "column")) == "time_s"
    assert explain.leaves_dominant(nominal, whole, ("row", "column")) is None, whole.as_dict()
    assert explain.leaves_dominant(nominal, untouched, ("row", "column")) is None, untouched.as_dict()


def test_a_structure_the_residual_lacks_has_no_share():
    obs = observed(noisy(plane(), 0, draws=1)[0])
    nominal = structure_of(obs, noisy(plane(), 1))
    shares = explain.removed(nominal, structure_of(obs, noisy(plane(), 2)), FACTORS)
    assert all(v is None for v in shares.values()), (shares, nominal.as_dict())
    assert explain.explained_share(shares) is None


def test_a_lattice_of_depth_values_is_the_ties_structure():
    lattice = torch.round(plane() * 200.0) / 200.0  # 5 mm steps: many equal neighbours
    obs = observed(lattice)
    nominal = structure_of(obs, noisy(plane(), 1))
    assert nominal.present("ties") and nominal.ties > 0.3, nominal.as_dict()
    quantised = structure_of(obs, (lambda d, v: (torch.round(d * 200.0) / 200.0, v))(*noisy(plane(), 2, sigma=1e-4)))
    assert explain.removed(nominal, quantised, ["ties"])["ties"] > 0.8


def test_a_lattice_at_another_phase_is_the_lattice_structure():
    """Measured values on a 1/8 px disparity lattice (numpy); a simulation on the same steps half a step off has as
    many ties and as high a concentration, and its lattice structure (the complex resultant's gap) is ~2; the same
    lattice removes it."""
    fb, steps = sensor().focal_baseline, 8

    def on(z, offset):
        d = fb / z
        return torch.round(fb / (offset + torch.round((d - offset) * steps) / steps) * 1000.0) / 1000.0

    obs = observed(on(noisy(plane(), 0, draws=1, sigma=0.003)[0], 0.11))
    distinct = distinct_values(obs, sensor())
    assert distinct["lattice"]["steps_per_px"] == steps, distinct
    maps = {**factor_maps(obs, sensor()), **explain.reference_maps(obs, sensor(), distinct)}
    frames = list(range(N))

    def structure(offset, seed):
        depth, valid = noisy(plane(), seed, sigma=0.003)
        sim = (on(depth, offset), valid)
        args = (obs.measured, obs.valid, sim[0], sim[1], obs.depth_clean, obs.mask)
        return explain.measure(obs, maps, frames, torch.ones_like(obs.mask), sim, discrepancy.score(*args))

    off, same = structure(0.11 + 1 / 16, 1), structure(0.11, 2)
    assert off.present("lattice") and off.lattice > 1.5, off.as_dict()
    assert abs(off.ties - same.ties) < 0.05, (off.as_dict(), same.as_dict())
    assert explain.removed(off, same, ["lattice"])["lattice"] > 0.9


def test_noise_of_the_wrong_size_is_the_spread_structure():
    obs = observed(noisy(plane(), 0, draws=1, sigma=0.004)[0])
    nominal = structure_of(obs, noisy(plane(), 1, sigma=0.001))
    assert nominal.present("spread") and nominal.spread > 1.0, nominal.as_dict()
    right = structure_of(obs, noisy(plane(), 2, sigma=0.004))
    assert explain.removed(nominal, right, ["spread"])["spread"] > 0.8


def test_a_closed_spread_does_not_confirm_beside_a_deterministic_structure():
    """Noise of the wrong size and, in the second capture, a depth bias along time on top: noise of the right size
    closes the spread in both, but only where the residual has no deterministic structure may that confirm it (a
    proper score inflates a noise to cover a wrong mean)."""
    measured = noisy(plane(), 0, draws=1, sigma=0.004)[0]
    for ramp, counts in ((0.0, True), (0.01, False)):
        drift = 1.0 + ramp * torch.arange(N, dtype=torch.float32).view(N, 1, 1, 1)
        obs = observed(measured * drift)
        nominal = structure_of(obs, noisy(plane(), 1, sigma=0.001))
        right = structure_of(obs, noisy(plane(), 2, sigma=0.004))
        shares = explain.removed(nominal, right, ["spread"])
        assert shares["spread"] > 0.8, (ramp, shares, nominal.as_dict(), right.as_dict())
        assert (nominal.deterministic_share() < explain.SPREAD_MAX_STRUCTURE) == counts, nominal.as_dict()
        assert ("spread" in explain.confirming(nominal, shares)) == counts


def test_a_discrete_factor_gets_one_bin_per_value():
    """Two held-out frames: time takes two values, and its curve still explains a step between them."""
    x = np.repeat([0.0, 40.0], 500)
    r = np.where(x > 0, 0.01, 0.0) + np.random.default_rng(0).normal(0, 0.001, x.size)
    c = curve(x, r, 12)
    assert len(c["centres"]) == 2 and c["r2"] > 0.9, c


@pytest.mark.parametrize("name", list(registry()))
def test_every_extension_names_structures_the_diagnosis_measures(name):
    predicted = registry()[name].explains
    assert predicted and set(predicted) <= set(explain.STRUCTURES), (name, predicted)


def test_a_bias_on_a_wall_at_one_distance_is_the_mean_structure():
    """A depth scale on a fronto wall makes no structure along depth (one distance), only a bias."""
    wall = torch.full((N, 1, H, W), 2.0)
    t = torch.arange(N, dtype=torch.float32) * PERIOD_S
    mask = torch.ones_like(wall, dtype=torch.bool)
    obs = Observed(noisy(wall * 1.02, 0, draws=1)[0], wall.clone(), wall, torch.zeros_like(wall), t, mask)
    nominal = structure_of(obs, noisy(wall, 1))
    assert nominal.present("mean") and not nominal.present("depth_m"), nominal.as_dict()
    assert explain.removed(nominal, structure_of(obs, noisy(wall * 1.02, 2)), ["mean"])["mean"] > 0.9


def dotted(seed: int = 0) -> tuple[Observed, np.ndarray]:
    """A plane whose noise-free IR is random dots under an albedo ramp from left to right (block contrast from ~0
    to high), and that contrast map."""
    rng = np.random.default_rng(seed)
    dots = (rng.random((N, 1, H, W)) < 0.2).astype(np.float32)
    albedo = np.linspace(0.0, 1.0, W, dtype=np.float32)[None, None, None]
    clean = plane()
    t = torch.arange(N, dtype=torch.float32) * PERIOD_S
    ir = torch.from_numpy(dots * albedo)
    obs = Observed(clean.clone(), ir, clean, torch.zeros_like(clean), t, torch.ones_like(clean, dtype=torch.bool))
    return obs, explain.contrast_in_read_noises(obs, sensor())


def failing(obs: Observed, where: np.ndarray) -> Observed:
    measured = obs.measured.clone()
    measured[torch.from_numpy(where)[:, None]] = 0.0
    return Observed(measured, obs.ir_clean, obs.depth_clean, obs.shadow, obs.time_s, obs.mask)


def test_holes_are_failures_where_the_ir_contrast_is_not_the_lowest():
    """Failures a stricter matcher adds at the lowest contrast are not the holes structure; failures across the
    contrast range (an IR effect's) are, and a model with them removes it."""
    obs, contrast = dotted()
    rng = np.random.default_rng(1)
    low = contrast < explain.HOLES_MIN_SNR
    strict = structure_of(failing(obs, low & (rng.random(contrast.shape) < 0.5)), noisy(plane(), 1))
    assert not strict.present("holes"), strict.as_dict()
    everywhere = rng.random(contrast.shape) < 0.15
    data = failing(obs, everywhere)
    nominal = structure_of(data, noisy(plane(), 2))
    assert nominal.present("holes") and nominal.holes > 0.1, nominal.as_dict()
    depth, valid = noisy(plane(), 3)
    valid = valid & torch.from_numpy(rng.random(valid.shape) >= 0.15)
    assert explain.removed(nominal, structure_of(data, (depth, valid)), ["holes"])["holes"] > 0.8


def test_a_spread_gap_narrowed_but_not_closed_is_not_removed():
    """Noise added to a model whose data is noisier for another reason (another matcher's sub-pixel error) narrows
    the spread gap without closing it: that is not the spread explained."""
    obs = observed(noisy(plane(), 0, draws=1, sigma=0.004)[0])
    nominal = structure_of(obs, noisy(plane(), 1, sigma=0.001))
    half = structure_of(obs, noisy(plane(), 2, sigma=0.002))
    assert half.present("spread") and half.spread < nominal.spread, (half.as_dict(), nominal.as_dict())
    assert explain.removed(nominal, half, ["spread"])["spread"] <= 0.0
