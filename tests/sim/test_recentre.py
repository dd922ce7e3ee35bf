"""The second matching pass (sim/recentre.py): known answers on hand-made images, its gradients, and its effect on a
rendered tilted wall measured against the renderer's exact depth."""

from __future__ import annotations

import dataclasses

import pytest
import torch
import torch.nn.functional as F

from dds_model.sim.matching_kernels import window_means_with_grad
from dds_model.sim.matching_torch import box_mean
from dds_model.sim.pipeline import DDSPipeline
from dds_model.sim.recentre import block_centroid, local_slope, recentre_on_slope
from dds_model.studies.noise_measures import tilt_row
from tests.conftest import crop


def plane(h=40, w=50, a=30.0, gx=0.07, gy=-0.03):
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    return (a + gx * u + gy * v).view(1, 1, h, w)


def test_local_slope_recovers_a_plane_and_refuses_an_edge():
    d = plane()
    valid = torch.ones_like(d, dtype=torch.bool)
    gx, gy, ok = local_slope(d, valid, 15)
    inner = (slice(None), slice(None), slice(8, -8), slice(8, -8))
    assert torch.allclose(gx[inner], torch.full_like(gx[inner], 0.07), atol=1e-9)
    assert torch.allclose(gy[inner], torch.full_like(gy[inner], -0.03), atol=1e-9)
    assert bool((ok[inner] > 0.99).all())
    step = d.clone()
    step[..., 25:] += 5.0  # a depth edge: 5 px of disparity
    _, _, ok = local_slope(step, valid, 15)
    assert bool((ok[0, 0, 20, 18:32] < 1e-3).all())  # every window across the edge is refused
    assert bool((ok[0, 0, 20, 40:42] > 0.99).all())  # beyond the window's reach the plane is trusted again
    steep = plane(gx=0.5)
    _, _, ok = local_slope(steep, valid, 15)
    assert bool((ok < 1e-3).all())  # steeper than any surface the chip keeps
    holes = valid.clone()
    holes[..., ::2, :] = False
    holes[..., :, ::3] = False  # a third of the pixels left: too few to trust a plane
    _, _, ok = local_slope(d, holes, 15)
    assert bool((ok < 1e-6).all())


def test_block_centroid_and_the_correction_on_one_bright_column():
    """One bright column at x0: the x gradient's energy sits at x0 - 1 and x0 + 1 with equal weight, so every 9 px
    block holding both (|x - x0| <= 3) has its texture centroid at x0: c_x = x0 - x, c_y = 0. A matcher reports the
    centroid's disparity there, d(p) + g c; the pass subtracts g c (here on an exact plane: d - g_x (x0 - x))."""
    h, w, x0, gx = 40, 50, 25, 0.07
    ir = torch.zeros(1, 1, h, w, dtype=torch.float64)
    ir[..., x0] = 1.0
    cx, cy = block_centroid(ir, 9)
    rows, cols = slice(12, 28), torch.arange(x0 - 3, x0 + 4)
    expect_cx = (x0 - cols).to(torch.float64).expand(16, 7)
    assert torch.allclose(cx[0, 0, rows][:, cols], expect_cx, atol=1e-6)
    assert torch.allclose(cy[0, 0, rows][:, cols], torch.zeros(16, 7, dtype=torch.float64), atol=1e-6)
    d = plane(h, w, gx=gx, gy=0.0)
    out = recentre_on_slope(ir, d, torch.ones_like(d, dtype=torch.bool), 9, 21)
    assert torch.allclose((d - out)[0, 0, rows][:, cols], gx * expect_cx, atol=1e-4)  # trust 0.99995, not 1
    assert torch.equal(out[..., rows, :12], d[..., rows, :12])  # blocks without texture: nothing to move


def test_recentre_gradients():
    torch.manual_seed(0)
    ir = torch.rand(1, 1, 14, 16, dtype=torch.float64, requires_grad=True)
    d = (plane(14, 16) + 0.01 * torch.randn(1, 1, 14, 16, dtype=torch.float64)).requires_grad_(True)
    valid = torch.ones(1, 1, 14, 16, dtype=torch.bool)
    assert torch.autograd.gradcheck(lambda i, x: recentre_on_slope(i, x, valid, 3, 7), (ir, d), atol=1e-6)


def test_the_window_means_kernel_with_gradients_is_the_torch_box_mean():
    """window_means_with_grad (the C++ window means forward and, as their own adjoint, backward: what local_plane
    runs with gradients) against box_mean of the zero-padded image and its autograd, float64; then gradcheck."""
    torch.manual_seed(0)
    x = torch.randn(2, 3, 20, 30, dtype=torch.float64, requires_grad=True)
    ref, got = box_mean(F.pad(x, (7, 7, 7, 7)), 15), window_means_with_grad(x, 15)
    assert float((ref - got).detach().abs().max()) < 1e-13
    g = torch.randn_like(ref)
    (a,), (b,) = (torch.autograd.grad((y * g).sum(), x) for y in (ref, got))
    assert float((a - b).abs().max()) < 1e-13
    small = x[:1, :1, :8, :9].detach().clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda t: window_means_with_grad(t, 5), (small,))


@pytest.mark.parametrize(("tilt", "gain"), [(0.0, (0.97, 1.03)), (60.0, (0.0, 0.9))])
def test_the_pass_on_a_rendered_wall(kinect, tilt, gain):
    """At 60 deg the pass cuts the depth error's spread (against the renderer's exact depth, on the wall's pixels
    within 5 % of 1.5 m: noise_measures.tilt_row) by more than 10 % (measured: 1.53 -> 1.40 of Nguyen); on a
    fronto-parallel wall, where no slope is to be undone, it changes the spread by under 3 %."""
    spreads = []
    for window in (0, 15):
        m = dataclasses.replace(kinect.matching, slope_window_px=window, slanted_rematch=False)  # the slope pass alone
        cfg = crop(kinect.replace(matching=m))
        spreads.append(tilt_row(DDSPipeline(cfg).eval(), "pass", 1.5, tilt, seed=4)["sigma_m"])
    assert gain[0] <= spreads[1] / spreads[0] <= gain[1], spreads
