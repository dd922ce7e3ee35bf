"""Stage checks for the post-process (dds_model/sim/postprocess.py, paper 3.1.1 and A.1): shapes, bad input, known
answers for each kind, and gradients (gradcheck in float64)."""

from __future__ import annotations

import pytest
import torch

from dds_model.base.errors import ShapeError
from dds_model.config import PostprocessConfig
from dds_model.sim.postprocess import PostProcess, normal_depth_noise

H, W = 24, 32


def inputs(dtype=torch.float32, seed=0):
    g = torch.Generator().manual_seed(seed)
    depth = 1.0 + torch.rand(2, 1, H, W, generator=g, dtype=dtype)
    clean = depth + 0.01 * torch.randn(2, 1, H, W, generator=g, dtype=dtype)
    shadow = torch.rand(2, 1, H, W, generator=g, dtype=dtype)
    valid = torch.rand(2, 1, H, W, generator=g) > 0.2
    return depth, clean, shadow, valid


def test_none_returns_the_depth_unchanged():
    depth, clean, shadow, valid = inputs()
    out = PostProcess(PostprocessConfig(kind="none"))(depth, clean, shadow, valid)
    assert out.shape == depth.shape and torch.equal(out, depth)


def test_normal_noise_has_the_configured_spread_on_valid_pixels_only():
    sigma = 0.004
    depth = torch.full((1, 1, 200, 200), 2.0)
    valid = torch.ones_like(depth, dtype=torch.bool)
    valid[..., :10] = False
    post = PostProcess(PostprocessConfig(kind="normal", sigma_m=sigma))
    out = post(depth, depth, torch.zeros_like(depth), valid, torch.Generator().manual_seed(1))
    noise = (out - depth).detach()[valid]
    # 39,800 samples: the sample std is within 1 % of sigma (3.5 standard errors), the mean within 4 standard errors.
    assert float(noise.std()) == pytest.approx(sigma, rel=0.01)
    assert abs(float(noise.mean())) < 4 * sigma / noise.numel() ** 0.5
    assert torch.equal(out[~valid], depth[~valid])


def test_conv_starts_as_the_identity():
    depth, clean, shadow, valid = inputs()
    post = PostProcess(PostprocessConfig(kind="conv", hidden=8))
    assert torch.equal(post(depth, clean, shadow, valid), depth)


def test_conv_adds_its_residual_on_valid_pixels_only():
    # Known answer: one hidden filter that copies the noise-free depth (its 5 x 5 kernel's centre tap), ReLU (the
    # depths are positive), and an output layer that keeps that filter: the result is depth + depth_clean.
    depth, clean, shadow, valid = inputs()
    post = PostProcess(PostprocessConfig(kind="conv", hidden=4))
    with torch.no_grad():
        post.conv1.weight.zero_()
        post.conv1.bias.zero_()
        post.conv1.weight[0, 1, 2, 2] = 1.0  # input channels: [depth, noise-free depth, shadow]
        post.conv2.weight.zero_()
        post.conv2.weight[0, 0] = 1.0
    out = post(depth, clean, shadow, valid)
    torch.testing.assert_close(out[valid], (depth + clean)[valid])
    assert torch.equal(out[~valid], depth[~valid])


def test_conv_gradients_pass_gradcheck():
    depth, clean, shadow, valid = inputs(torch.float64)
    depth, clean, shadow, valid = (x[:1, :, :6, :7] for x in (depth, clean, shadow, valid))
    post = PostProcess(PostprocessConfig(kind="conv", hidden=3)).double()
    with torch.no_grad():
        post.conv2.weight.normal_(generator=torch.Generator().manual_seed(2))  # away from the identity start
    depth, clean, shadow = (x.requires_grad_() for x in (depth, clean, shadow))
    assert torch.autograd.gradcheck(lambda d, c, s: post(d, c, s, valid), (depth, clean, shadow))


def test_normal_noise_is_reparameterised_in_sigma():
    depth = torch.full((1, 1, 5, 6), 1.5, dtype=torch.float64)
    valid = torch.ones_like(depth, dtype=torch.bool)
    sigma = torch.tensor(0.003, dtype=torch.float64, requires_grad=True)
    # A fresh generator per call: the same epsilon, so the function is deterministic for gradcheck.
    assert torch.autograd.gradcheck(
        lambda s: normal_depth_noise(depth, valid, s, torch.Generator().manual_seed(5)), (sigma,)
    )


@pytest.mark.parametrize(
    "which, bad, match",
    [
        (0, torch.zeros(1, H, W), "depth: expected shape"),
        (1, torch.zeros(2, 1, H, W + 1), "depth_clean: expected depth's shape"),
        (2, torch.zeros(2, 3, H, W), "shadow: expected 1 channel"),
        (3, torch.ones(2, 1, H, W), "valid: expected dtype torch.bool"),
        (3, torch.ones(2, 1, H - 1, W, dtype=torch.bool), "valid: expected depth's shape"),
    ],
)
def test_bad_inputs_raise_a_shape_error_naming_the_argument(which, bad, match):
    args = list(inputs())
    args[which] = bad
    with pytest.raises(ShapeError, match=match):
        PostProcess(PostprocessConfig(kind="conv", hidden=2))(*args)
