"""The training losses and parameter coordinates, each against a known answer."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dds_model.base.errors import ConfigError
from dds_model.config import MatchingConfig
from dds_model.sim.pipeline import DDSPipeline
from dds_model.sim.scene import MitsubaScene
from dds_model.train.fitting import PARAMS, FitParams, fitted_sensor, parse_params
from dds_model.train.losses import (
    LossConfig,
    band_std,
    border_mask,
    frame_losses,
    kernel_score,
    pseudo_huber,
    sobel,
    soft_validity,
    validity_term,
)
from tests.conftest import box_scene, small_kinect


def test_pseudo_huber_is_quadratic_then_linear():
    e = torch.tensor([1e-3, 10.0])
    r = pseudo_huber(e, 0.02)
    assert float(r[0]) == pytest.approx(0.5 * (1e-3 / 0.02) ** 2, rel=1e-3)
    assert float(r[1]) == pytest.approx(10.0 / 0.02 - 1.0, rel=1e-3)


def scores(sim_sigma: float, samples: int, n: int = 400_000) -> float:
    """Expected score of a simulation with noise sim_sigma against measurements with noise 1 (Monte Carlo)."""
    g = torch.Generator().manual_seed(0)
    y = torch.randn(1, 1, 1, n, generator=g)
    x1 = torch.randn(1, 1, 1, n, generator=g) * sim_sigma
    x2 = torch.randn(1, 1, 1, n, generator=g) * sim_sigma if samples == 2 else None
    return float(kernel_score(x1, x2, y, torch.ones_like(y, dtype=torch.bool), delta=1.0))


def test_two_sample_kernel_score_is_smallest_at_the_measured_noise_and_plain_huber_is_not():
    sigmas = [0.25, 0.5, 0.75, 1.0, 1.25, 1.5, 2.0]
    proper = [scores(s, 2) for s in sigmas]
    plain = [scores(s, 1) for s in sigmas]
    assert sigmas[int(np.argmin(proper))] == 1.0
    # The plain (one-sample) loss rewards a simulation quieter than the device: the reason for two samples.
    assert sigmas[int(np.argmin(plain))] == 0.25


def test_validity_term_estimates_the_squared_share_error_without_the_simulation_variance():
    g = torch.Generator().manual_seed(1)
    measured = torch.rand(1, 1, 64, 64, generator=g) < 0.8
    terms = []
    for share in (0.7, 0.8, 0.9):
        p1 = (torch.rand(1, 1, 64, 64, generator=g) < share).float()
        p2 = (torch.rand(1, 1, 64, 64, generator=g) < share).float()
        terms.append(float(validity_term(p1, p2, measured, tile=8)))
    # (share - 0.8)^2 = 0.01, 0, 0.01 up to the measurement's own variance (0.8 * 0.2 / 64 = 0.0025)
    assert terms[1] < min(terms[0], terms[2])
    assert abs(terms[1]) < 0.003


def test_sobel_gives_the_slope_of_a_plane_in_metres_per_pixel():
    v, u = torch.meshgrid(torch.arange(12.0), torch.arange(16.0), indexing="ij")
    g = sobel((2.0 + 0.01 * u - 0.003 * v)[None, None])
    assert torch.allclose(g[0, 0, 1:-1, 1:-1], torch.full((10, 14), 0.01), atol=1e-6)
    assert torch.allclose(g[0, 1, 1:-1, 1:-1], torch.full((10, 14), -0.003), atol=1e-6)


def test_soft_validity_follows_the_hard_rule_of_the_pipeline(kinect):
    cfg = small_kinect(kinect, 4, matching=MatchingConfig(zbuffer_range=True))
    pipe = DDSPipeline(cfg)
    with torch.no_grad():
        res = pipe(MitsubaScene(box_scene()), torch.eye(3), torch.zeros(3), generator=torch.Generator().manual_seed(0))
    inside = border_mask(res.peak.shape, cfg.block_size_px)
    p = soft_validity(res.peak, res.shadow, cfg.matching.min_zncc, 0.05, inside)
    agree = float(((p > 0.5) == res.valid).float().mean())
    assert agree > 0.99
    assert 0.5 < float(res.valid.float().mean()) < 1.0  # both kinds of pixel are present (the box's shadow)


def test_frame_losses_are_zero_mean_noise_free_and_differentiable(kinect):
    depth = torch.full((2, 1, 20, 24), 1.5, requires_grad=True)
    valid = torch.ones(2, 1, 20, 24, dtype=torch.bool)
    peak = torch.full((2, 1, 20, 24), 0.9, requires_grad=True)
    shadow = torch.zeros(2, 1, 20, 24)
    measured = torch.full((1, 1, 20, 24), 1.5)
    t = frame_losses(depth, valid, peak, shadow, measured, 2, 0.6, 9, LossConfig())
    assert float(t.depth) == 0.0 and float(t.grad) == 0.0 and t.rmse_m == 0.0
    t.total.backward()
    assert depth.grad is not None and peak.grad is not None and torch.isfinite(peak.grad).all()


def test_band_std_matches_numpy_and_has_a_gradient():
    g = torch.Generator().manual_seed(2)
    r = (torch.randn(1000, generator=g) * 0.01 + 3.0).requires_grad_(True)
    b = torch.randint(-1, 4, (1000,), generator=g)
    std, count = band_std(r, b, 3)
    for k in range(3):
        sel = r.detach().numpy()[b.numpy() == k]
        assert int(count[k]) == sel.size
        assert float(std[k].detach()) == pytest.approx(np.std(sel, ddof=1), rel=1e-4)
    std.sum().backward()
    assert torch.isfinite(r.grad).all() and float(r.grad[b == 3].abs().sum()) == 0.0


def test_parse_params_names_the_bad_one():
    assert parse_params("sigma_n, xi,beta") == ["xi", "beta", "sigma_n"]
    with pytest.raises(ConfigError, match="--params: gamma: unknown parameter"):
        parse_params("xi,gamma")
    with pytest.raises(ConfigError, match="named twice"):
        parse_params("xi,xi")


def test_coordinates_chain_rule_matches_autograd(kinect):
    pipe = DDSPipeline(small_kinect(kinect, 8))
    fp = FitParams(pipe, ["xi", "eta_c", "beta"])
    coords = [c.detach().clone().requires_grad_(True) for c in fp.coordinates()]
    # d/dc of a loss written on the values, by autograd through the coordinates ...
    xi, eta, beta = coords[0] * PARAMS["xi"].unit, torch.exp(coords[1]), torch.exp(coords[2])
    (xi * 3.0 + eta * 1e-6 + beta**2).backward()
    # ... and by FitParams' chain rule from the pipeline parameters' gradients.
    (pipe.capture.xi * 3.0 + pipe.capture.eta_c * 1e-6 + pipe.matcher.beta**2).backward()
    fp.pull_grads()
    for mine, ref in zip(fp.coordinates(), coords, strict=True):
        assert float(mine.grad) == pytest.approx(float(ref.grad), rel=1e-5)
    assert not pipe.capture.sigma_n.requires_grad and pipe.capture.xi.requires_grad


def test_log_coordinates_keep_values_positive_and_fitted_sensor_keeps_the_rest(kinect):
    cfg = small_kinect(kinect, 8)
    pipe = DDSPipeline(cfg)
    fp = FitParams(pipe, ["eta_c", "sigma_n"])
    with torch.no_grad():
        for c in fp.coordinates():
            c -= 50.0  # far below any value a linear coordinate could keep positive
    fp.push()
    assert float(pipe.capture.eta_c.detach()) > 0 and float(pipe.capture.sigma_n.detach()) > 0
    values = {"eta_c": 7.5e5, "sigma_n": 0.03}
    out = fitted_sensor(cfg, values)
    assert (out.eta_c, out.noise.sigma_n) == (7.5e5, 0.03)
    assert (out.xi_m, out.beta, out.noise.mu_n, out.pattern) == (cfg.xi_m, cfg.beta, cfg.noise.mu_n, cfg.pattern)
    with pytest.raises(ConfigError, match="non-finite"):
        fitted_sensor(cfg, {"beta": math.inf})
