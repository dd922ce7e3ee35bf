"""Capture: physics known answers and gradients (finite differences against autograd, Mitsuba AD for the scene)."""

from __future__ import annotations

import math

import pytest
import torch

from dds_model.sim.capture import Capture
from dds_model.sim.pipeline import DDSPipeline
from dds_model.sim.scene import MitsubaScene
from tests.conftest import box_scene, small_kinect, wall_scene


def render(cap, scene, seed=0, offsets=None):
    return cap(scene, torch.eye(3), torch.zeros(3), offsets, torch.Generator().manual_seed(seed))


def test_wall_depth_and_falloff(kinect):
    cfg = small_kinect(kinect)
    cap = Capture(cfg)
    with torch.no_grad():  # noise-free: the camera's soft floor at 0 lifts every dark pixel by ln 2 / 200
        near = cap(MitsubaScene(wall_scene(1.0)), torch.eye(3), torch.zeros(3), noise=False)
        far = cap(MitsubaScene(wall_scene(2.0)), torch.eye(3), torch.zeros(3), noise=False)
    assert torch.allclose(near.depth_clean, torch.ones_like(near.depth_clean), atol=1e-5)
    assert near.hit.all() and (near.shadow < 0.01).all()
    # The pattern's mean brightness follows eta_c / z^2: twice as far, a quarter as bright. Compared on the central
    # half of the image, which the emitter's cone covers at both depths (its spots there are the same share lit).
    h, w = cfg.height_px, cfg.width_px
    crop = (..., slice(h // 4, 3 * h // 4), slice(w // 4, 3 * w // 4))
    ratio = near.ir[crop].mean() / far.ir[crop].mean()
    assert ratio == pytest.approx(4.0, rel=0.05)


def test_box_casts_a_shadow_on_the_side_away_from_the_emitter(kinect):
    cfg = small_kinect(kinect)
    with torch.no_grad():
        res = render(Capture(cfg), MitsubaScene(box_scene()))
    row = res.shadow[0, 0, cfg.height_px // 2]
    u_left = cfg.cx_px - cfg.fx_px * 0.15 / 1.0
    band = cfg.focal_baseline * (1 / 1.0 - 1 / 1.5)  # the wall's shadow band left of the box, px (box_scene)
    assert row[round(u_left - band / 2)] > 0.99 and row[int(u_left) + 3] < 0.01  # just left of the box: shadowed
    u_right = cfg.cx_px + cfg.fx_px * 0.15 / 1.0
    assert (row[int(u_right) + 2 :] < 0.01).all()  # right of the box (towards the emitter): lit


@pytest.mark.parametrize("name", ["xi", "eta_c", "sigma_n", "mu_n"])
def test_capture_gradients_match_finite_differences(kinect, name):
    # float64 shading (Mitsuba's geometry stays float32 but is fixed, so it cancels in the differences): the
    # tolerance 1e-4 relative covers the central difference's O(h^2) error.
    cfg = small_kinect(kinect)
    cap = Capture(cfg).double()
    scene = MitsubaScene(box_scene())
    weights = torch.rand(
        1, 1, cfg.height_px, cfg.width_px, generator=torch.Generator().manual_seed(1), dtype=torch.float64
    )
    param = getattr(cap, name)
    step = {"xi": 1e-5, "eta_c": 1e3, "sigma_n": 1e-4, "mu_n": 1e-4}[name]

    def loss():
        return (render(cap, scene).ir * weights).sum()

    loss().backward()
    analytic = param.grad.item()
    with torch.no_grad():
        param += step
        up = loss().item()
        param -= 2 * step
        down = loss().item()
        param += step
    numeric = (up - down) / (2 * step)
    assert analytic != 0.0
    assert analytic == pytest.approx(numeric, rel=1e-4, abs=1e-9)


def test_capture_gradient_wrt_pattern_matches_finite_differences(kinect_paper):
    # The paper's sensor: its IR noise keeps most pixels off the soft floor's bend at 0, where a central difference
    # of step 1e-4 is no longer accurate to 1e-4 (the device preset has no sigma_n: its dark pixels sit on the bend).
    kinect = kinect_paper
    cfg = small_kinect(kinect)
    cap = Capture(cfg).double()
    scene = MitsubaScene(box_scene())
    g = torch.Generator().manual_seed(2)
    weights = torch.rand(1, 1, cfg.height_px, cfg.width_px, generator=g, dtype=torch.float64)
    direction = torch.randn(cap.pattern.image.shape, generator=g, dtype=torch.float64)

    def loss():
        return (render(cap, scene).ir * weights).sum()

    loss().backward()
    analytic = (cap.pattern.image.grad * direction).sum().item()
    h = 1e-4
    with torch.no_grad():
        cap.pattern.image += h * direction
        up = loss().item()
        cap.pattern.image -= 2 * h * direction
        down = loss().item()
    assert analytic == pytest.approx((up - down) / (2 * h), rel=1e-4)


def test_noise_free_depth_gradient_wrt_plane_distance_via_mitsuba(kinect):
    cfg = small_kinect(kinect)
    cap = Capture(cfg)
    scene = MitsubaScene(wall_scene(1.5))
    offsets = torch.zeros(1, 3, requires_grad=True)
    res = render(cap, scene, offsets=offsets)
    res.depth_clean.mean().backward()
    # A fronto-parallel plane moved by dz moves every hit by dz: d(depth)/d(t_z) = 1, d/d(t_x) = 0.
    assert offsets.grad[0, 2].item() == pytest.approx(1.0, abs=1e-4)
    assert abs(offsets.grad[0, 0].item()) < 1e-4
    # A plane tilted by 40 deg about y: depth = z0 / (1 + tan(p) x/z), so d(depth)/d(t_z) = 1 / (1 + tan(p) x/z).
    pitch = math.radians(40.0)
    scene = MitsubaScene(wall_scene(1.5, rpy=(0.0, 40.0, 0.0)))
    offsets = torch.zeros(1, 3, requires_grad=True)
    res = render(cap, scene, offsets=offsets)
    col = 20
    res.depth_clean[0, 0, :, col].sum().backward()
    x_over_z = (col - cfg.cx_px) / cfg.fx_px
    expect = cfg.height_px / (1 + math.tan(pitch) * x_over_z)
    assert offsets.grad[0, 2].item() == pytest.approx(expect, rel=1e-3)


def test_simulated_depth_gradient_wrt_plane_distance_matches_finite_differences(kinect):
    # End to end through Mitsuba's AD, the pattern lookup, ZNCC and the soft-argmax. The soft-argmax's bias varies
    # with the sub-pixel position, so d(depth)/d(z) is near but not exactly 1; finite differences (step 2 mm, below
    # the 0.5 px candidate spacing's 9 mm at this depth) of the same noise-free function must agree within 5 %.
    cfg = small_kinect(kinect, noise=kinect.noise.__class__(0.0, 0.0))
    pipe = DDSPipeline(cfg)
    scene = MitsubaScene(wall_scene(1.2))
    gen = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    offsets = torch.zeros(1, 3, requires_grad=True)
    res = pipe(scene, torch.eye(3), torch.zeros(3), offsets, gen())
    mask = res.valid.clone()
    (res.depth * mask).sum().backward()
    analytic = offsets.grad[0, 2].item() / mask.sum().item()
    h = 0.002
    with torch.no_grad():
        up = pipe(scene, torch.eye(3), torch.zeros(3), torch.tensor([[0.0, 0.0, h]]), gen())
        down = pipe(scene, torch.eye(3), torch.zeros(3), torch.tensor([[0.0, 0.0, -h]]), gen())
    both = mask & up.valid & down.valid
    numeric = ((up.depth - down.depth)[both] / (2 * h)).mean().item()
    assert 0.5 < analytic < 1.5
    assert analytic == pytest.approx(numeric, rel=0.05)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_fused_shading_gives_the_torch_shadings_image(kinect, dtype):
    # No gradient needed: Capture shades in one C++ pass (matching_kernels.fast_shade). Against the torch path of the
    # same trace on the tabletop at 320 x 240: grazing surfaces, shadows, spots at the pattern's edge, misses.
    from dds_model.config import load_scene
    from dds_model.sim.capture import shade
    from dds_model.sim.matching_kernels import fast_shade
    from tests.conftest import ROOT

    cfg = small_kinect(kinect, 2)
    cap = Capture(cfg).to(dtype)
    scene = MitsubaScene(load_scene(ROOT / "configs" / "scenes" / "tabletop.yaml"))
    c, s = math.cos(math.radians(35.0)), math.sin(math.radians(35.0))  # turned to see past the wall's right edge
    rot = torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    hits = scene.trace_camera(cap.rays_optical.reshape(-1, 3), rot, torch.tensor([0.1, -0.2, 0.0]), cfg.baseline_m)
    args = [t.to(dtype) for t in (hits.points, hits.normals)] + [hits.hit] + [
        t.to(dtype) for t in (hits.reflectance, hits.occluder_z)]  # fmt: skip
    pattern = cap.pattern().detach()
    scalars = (cap.pattern.focal_px, cfg.baseline_m)
    with torch.no_grad():
        want, want_shadow = shade(*args, pattern, *scalars, cap.eta_c, cap.xi, cfg.shadow_softness_m, 0.05)
        got, got_shadow, depth = fast_shade(*args, pattern, *scalars, float(cap.eta_c.detach()), float(cap.xi.detach()),
                                            cfg.shadow_softness_m, 0.05)  # fmt: skip
    assert bool(hits.hit.any()) and not bool(hits.hit.all())  # the test sees misses and hits
    # float32: the pattern is sharp (a dot's edge changes gamma by ~1 per pattern pixel), so the lookup coordinate's
    # rounding (one reciprocal of z here, torch's division and grid_sample's normalise-unnormalise there) moves a
    # pixel on a dot's edge by up to 5e-5 of the image's brightest; the frame's depth moved at 7 of 307200 pixels
    # (one lattice step each), its validity at none (the tabletop, shipped preset).
    tol = 1e-4 if dtype == torch.float32 else 1e-12
    assert torch.allclose(got, want, rtol=tol, atol=tol * float(want.abs().max()))
    assert torch.allclose(got_shadow, want_shadow, rtol=tol, atol=tol)
    assert torch.equal(depth, torch.where(hits.hit, args[0][:, 2], torch.zeros_like(args[0][:, 2])))
    # Capture picks it without gradients and gives the torch path's frame.
    with torch.no_grad():
        fast = cap(scene, rot, torch.tensor([0.1, -0.2, 0.0]), noise=False)
    slow = cap(scene, rot, torch.tensor([0.1, -0.2, 0.0]), noise=False)  # grad mode: the parameters require grad
    assert slow.ir.requires_grad and not fast.ir.requires_grad
    assert torch.allclose(fast.ir, slow.ir.detach(), rtol=tol, atol=tol * float(slow.ir.detach().abs().max()))
    assert torch.equal(fast.depth_clean, slow.depth_clean)
