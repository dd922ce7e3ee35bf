"""The slanted re-match passes (sim/slanted_rematch.py): their effect on rendered walls and a plate's edge measured
against the renderer's exact depth, the C++ kernels against the torch path, gradients, batches and bad
configurations."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from dds_model.base.errors import ConfigError
from dds_model.config import parse_sensor, sensor_to_dict
from dds_model.sim import slanted_rematch as slant
from dds_model.sim.matching_kernels import FastMatcherUnavailable, fast_local_plane, fused_slanted_costs
from dds_model.sim.matching_torch import standardise_image
from dds_model.sim.pipeline import DDSPipeline
from dds_model.sim.recentre import local_plane
from dds_model.sim.scene import MitsubaScene
from dds_model.studies.noise_measures import lateral_row, tilt_row, wall
from tests.conftest import crop


def without_pass(cfg):
    return cfg.replace(matching=dataclasses.replace(cfg.matching, slanted_rematch=False))


@pytest.fixture(scope="module")
def steep_wall(kinect):
    """A wall at 1.5 m turned by 70 deg (a central crop of the preset): its captured image, references and the
    first pass's match."""
    pipe = DDSPipeline(crop(kinect)).eval()
    with torch.no_grad():
        cap = pipe.capture_stage(MitsubaScene(wall(1.5, 70.0)), torch.eye(3), torch.zeros(3))
        sensed = pipe.sense_stage(cap, torch.Generator().manual_seed(2))
        refs = pipe.references(pipe.capture)
        first = pipe.matcher(sensed.ir, refs, pipe.search_window(cap.depth_clean))
    return pipe, sensed, refs, first


def run_pass(pipe, sensed, refs, first, ir=None):
    m = pipe.cfg.matching
    return slant.rematch_slanted(sensed.ir if ir is None else ir, refs, first.disparity, first.valid, first.peak,
                                 pipe.d_min, pipe.cfg.block_size_px, m.slope_window_px, pipe.matcher.beta, m.window_px,
                                 m.min_zncc, m.eps)  # fmt: skip


@pytest.mark.parametrize(("tilt", "bound"), [(70.0, (0.0, 0.75)), (0.0, (0.98, 1.02))])
def test_the_passes_on_rendered_walls(kinect, tilt, bound):
    """At 70 deg the fronto-parallel blocks leave most of the wall without depth and the rest noisy (measured on this
    crop: 1,229 of 3,024 band pixels, x1.45 of Nguyen); with the passes nearly all of it has depth and the spread
    (against the renderer's exact depth: noise_measures.tilt_row) drops by more than a quarter (x0.82). On a
    fronto-parallel wall nothing is steep: the same frame to 2 %."""
    rows = [tilt_row(DDSPipeline(crop(c)).eval(), "p", 1.5, tilt, seed=2) for c in (without_pass(kinect), kinect)]
    before, after = rows
    assert bound[0] <= after["sigma_m"] / before["sigma_m"] <= bound[1], rows
    if tilt:
        assert before["valid"] < 0.6 and after["valid"] > 0.9, rows


def test_the_passes_keep_a_steep_plates_edge(kinect):
    """A plate turned by 60 deg: without the passes its edge's column (against the renderer's) spreads over rows by
    x3 of Nguyen's sigma_L (the fronto-parallel blocks lose the plate near its edge on some rows); with them within
    [0.6, 1.8] of Nguyen's (x1.66 measured; test_kinect_preset.test_lateral_noise_at_an_edge says why not 1.6)."""
    rows = [lateral_row(DDSPipeline(c).eval(), "p", 60.0, seed=3) for c in (without_pass(kinect), kinect)]
    before, after = (r["sigma_l_px"] / r["nguyen_px"] for r in rows)
    assert before > 2.5 and 0.6 <= after <= 1.8, rows


def test_the_kernel_is_the_torch_path(steep_wall):
    """The C++ pass (no gradients) and the torch path (what gradients and an ONNX export run) on the same steep wall:
    the same validity, the disparity and peak to float rounding."""
    pipe, sensed, refs, first = steep_wall
    with torch.no_grad():
        d_fast, p_fast = run_pass(pipe, sensed, refs, first)
    ir = sensed.ir.clone().requires_grad_(True)  # needs gradients: the torch path
    d_torch, p_torch = (t.detach() for t in run_pass(pipe, sensed, refs, first, ir))
    min_zncc = pipe.cfg.matching.min_zncc
    valid = p_fast >= min_zncc
    assert torch.equal(valid, p_torch >= min_zncc)
    assert valid.float().mean() > 0.8
    assert float((d_fast - d_torch)[valid].abs().max()) < 1e-3
    assert float((p_fast - p_torch).abs().max()) < 1e-3
    assert not torch.equal(d_fast, first.disparity)  # the pass did something


@pytest.mark.parametrize("h, w, window", [(50, 60, 15), (150, 77, 7)])  # one band of rows; three bands, 7 px
def test_the_plane_kernel_is_the_torch_plane(h, w, window):
    torch.manual_seed(0)
    x = torch.arange(w, dtype=torch.float64)
    d = (30.0 + 0.07 * x + 0.3 * torch.rand(2, 1, h, w, dtype=torch.float64)).requires_grad_(True)
    valid = torch.rand(2, 1, h, w) > 0.3
    for centre, lag in ((True, 1), (True, 5), (False, 1)):
        ref = local_plane(d, valid, window, centre, lag)
        got = fast_local_plane(d.detach(), valid, window, centre, lag)
        for a, b in zip(ref, got, strict=True):
            if a is not None:
                assert torch.allclose(a.detach(), b, atol=1e-10), (centre, lag)


def test_a_plane_at_known_slope_and_offset():
    """local_plane on an exact plane with a third of it missing: the slopes and the plane's value at every pixel."""
    v, u = torch.meshgrid(torch.arange(40.0, dtype=torch.float64), torch.arange(50.0, dtype=torch.float64),
                          indexing="ij")  # fmt: skip
    d = (30.0 + 0.11 * u - 0.04 * v).view(1, 1, 40, 50)
    valid = (torch.arange(40 * 50).view(1, 1, 40, 50) % 3) != 0
    gx, gy, d_c, filled, _ = local_plane(torch.where(valid, d, torch.zeros_like(d)), valid, 15, lag=5)
    inner = (..., slice(12, -12), slice(12, -12))
    assert torch.allclose(gx[inner], torch.full_like(gx[inner], 0.11), atol=1e-9)
    assert torch.allclose(gy[inner], torch.full_like(gy[inner], -0.04), atol=1e-9)
    assert torch.allclose(d_c[inner], d[inner], atol=1e-9)  # holes included: the plane's value there too
    assert torch.allclose(filled[inner], torch.full_like(filled[inner], 2 / 3), atol=0.01)


def test_gradients_of_the_slanted_costs():
    """gradcheck of slanted_costs in the image, the references and the plane (a few pixels of random images; the
    plane's values keep every sample off the reference's own samples, where the linear interpolation has a kink)."""
    torch.manual_seed(0)
    n_sub, pad, h, w = 4, 6, 14, 20
    ir = torch.randn(1, h, w, dtype=torch.float64, requires_grad=True)
    fine = torch.rand(h, n_sub * (w + pad), dtype=torch.float64, requires_grad=True)
    ys, xs = torch.tensor([5, 7, 8]), torch.tensor([6, 9, 12])
    bs = torch.zeros(3, dtype=torch.int64)
    d_c = torch.tensor([3.3137, 2.7113, 4.0571], dtype=torch.float64, requires_grad=True)
    gx = torch.tensor([0.13, -0.07, 0.02], dtype=torch.float64, requires_grad=True)
    gy = torch.tensor([0.05, 0.11, -0.09], dtype=torch.float64, requires_grad=True)

    def costs(i, f, d, a, b):
        return slant.slanted_costs(i, f, bs, ys, xs, d, a, b, 3, n_sub, pad, 1.0, 1e-10)[0]

    assert torch.autograd.gradcheck(costs, (ir, fine, d_c, gx, gy), atol=1e-6)


def test_the_fused_slanted_costs_are_the_torch_costs():
    """The C++ costs and their backward (what the torch pass runs with gradients) against slanted_costs and its
    autograd, float64: random images, planes and upstream gradients, a third of the pixels reading past the reference
    (clamped, as the torch version does); then gradcheck of the fused one, and a pixel at the edge refused."""
    torch.manual_seed(1)
    n_sub, pad, b, h, w, block, n = 4, 12, 2, 20, 40, 5, 40
    ir = torch.randn(b, h, w, dtype=torch.float64, requires_grad=True)
    fine = torch.randn(h, n_sub * (w + pad), dtype=torch.float64, requires_grad=True)
    bs, ys, xs = torch.randint(0, b, (n,)), torch.randint(2, h - 2, (n,)), torch.randint(2, w - 2, (n,))
    plane = [(torch.rand(n, dtype=torch.float64) * 60 - 5), torch.randn(n, dtype=torch.float64) * 0.1,
             torch.randn(n, dtype=torch.float64) * 0.1]  # fmt: skip
    plane = [t.requires_grad_(True) for t in plane]
    k = len(slant.candidate_offsets(n_sub))
    ref, ref_in = slant.slanted_costs(ir, fine, bs, ys, xs, *plane, block, n_sub, pad, 1.0, 1e-10)
    got, got_in = fused_slanted_costs(ir, fine, bs, ys, xs, *plane, block, n_sub, pad, 1.0, 1e-10, k)
    assert torch.equal(ref_in, got_in) and 0.2 < float(got_in.float().mean()) < 0.9
    assert float((ref - got).detach().abs().max()) < 1e-12
    g = torch.randn_like(ref)
    inputs = [ir, fine, *plane]
    grads = [torch.autograd.grad((c * g).sum(), inputs) for c in (ref, got)]
    for a, c in zip(*grads, strict=True):
        assert float((a - c).abs().max()) < 1e-10 * max(1.0, float(a.abs().max()))
    sel = slice(0, 6)

    def fused(i, f, d, a, c):
        return fused_slanted_costs(i, f, bs[sel], ys[sel], xs[sel], d, a, c, block, n_sub, pad, 1.0, 1e-10, k)[0]

    assert torch.autograd.gradcheck(fused, (ir, fine, *(t[sel].detach().requires_grad_(True) for t in plane)))
    with pytest.raises(FastMatcherUnavailable, match="edge"):
        fused_slanted_costs(ir, fine, bs[:1], torch.tensor([1]), xs[:1], *(t[:1] for t in plane), block, n_sub, pad,
                            1.0, 1e-10, k)  # fmt: skip


def test_gradients_reach_the_image_through_the_pipeline(kinect):
    """With gradients on, the pipeline's depth is differentiable in the captured image through the passes."""
    pipe = DDSPipeline(crop(kinect, 96, 72)).eval()
    with torch.no_grad():
        cap = pipe.capture_stage(MitsubaScene(wall(1.5, 65.0)), torch.eye(3), torch.zeros(3))
    ir = cap.ir_clean.clone().requires_grad_(True)
    res = pipe.run(dataclasses.replace(cap, ir_clean=ir), generator=torch.Generator().manual_seed(0))
    res.depth[res.valid].sum().backward()
    assert ir.grad is not None and bool(torch.isfinite(ir.grad).all()) and float(ir.grad.abs().sum()) > 0


def test_a_batch_is_its_frames_one_by_one(steep_wall):
    """Exactly: nothing of a frame's result depends on the batch beside it. (It once did: a float32 mean over one frame
    is split between torch's threads, over a batch of two it is not; the 224 x 168 frame's mean moved by 1 ulp.)"""
    pipe, sensed, refs, first = steep_wall
    flip = lambda t: t.flip(-1)  # noqa: E731
    two = [torch.cat([t, flip(t)]) for t in (sensed.ir, first.disparity, first.valid, first.peak)]
    m = pipe.cfg.matching
    for grad in (False, True):  # the kernel, then the torch path
        ir = two[0].clone().requires_grad_(grad)
        with torch.set_grad_enabled(grad):
            d, p = slant.rematch_slanted(ir, refs, *two[1:], pipe.d_min, 9, 15, pipe.matcher.beta, m.window_px,
                                         m.min_zncc, m.eps)  # fmt: skip
            d0, p0 = slant.rematch_slanted(ir[:1], refs, *(t[:1] for t in two[1:]), pipe.d_min, 9, 15,
                                           pipe.matcher.beta, m.window_px, m.min_zncc, m.eps)  # fmt: skip
        assert torch.equal(d[:1].detach(), d0.detach()) and torch.equal(p[:1].detach(), p0.detach())


def test_fine_reference_interleaves_the_references():
    refs = torch.arange(2 * 3 * 5, dtype=torch.float32).view(2, 3, 5)  # n_sub 2, H 3, W + P 5
    fine = slant.fine_reference(refs)
    assert fine.shape == (3, 10)
    # entry n c + n - 1 - i = refs[i, :, c]: reference 1 first, then 0, column by column
    assert torch.equal(fine[:, 0::2], refs[1]) and torch.equal(fine[:, 1::2], refs[0])


def test_the_pass_needs_its_window(kinect):
    raw = sensor_to_dict(kinect)
    raw["matching"].pop("slope_window_px")
    with pytest.raises(ConfigError) as err:
        parse_sensor(raw, "test.yaml")
    assert "matching.slanted_rematch" in str(err.value) and "slope_window_px" in str(err.value)
    raw["matching"]["slanted_rematch"] = "yes"
    with pytest.raises(ConfigError) as err:
        parse_sensor(raw, "test.yaml")
    assert "matching.slanted_rematch" in str(err.value)
    with pytest.raises(ValueError, match="slope_window_px"):
        DDSPipeline(kinect.replace(matching=dataclasses.replace(kinect.matching, slope_window_px=0)))


def test_standardised_image_is_what_the_pass_reads(steep_wall):
    """The pass is invariant to the image's offset and gain (ZNCC, standardised image)."""
    pipe, sensed, refs, first = steep_wall
    with torch.no_grad():
        d1, p1 = run_pass(pipe, sensed, refs, first)
        d2, p2 = run_pass(pipe, sensed, refs, first, 3.0 * sensed.ir + 0.5)
    assert torch.allclose(standardise_image(3.0 * sensed.ir + 0.5), standardise_image(sensed.ir), atol=1e-5)
    valid = (p1 >= 0.84) & (p2 >= 0.84)
    assert float((d1 - d2)[valid].abs().max()) < 1e-3


@pytest.mark.parametrize("tilt", [0.0, 70.0])
def test_skipping_a_pass_without_candidates_changes_nothing(kinect, tilt, monkeypatch):
    """The kernel path skips a pass where no pixel is steep enough to be re-matched (slant._candidates): a fronto
    wall's first pass is skipped, a steep wall's is not, and both results equal the kernel's run on every pass."""
    pipe = DDSPipeline(crop(kinect, 112, 84)).eval()
    with torch.no_grad():
        cap = pipe.capture_stage(MitsubaScene(wall(1.5, tilt)), torch.eye(3), torch.zeros(3))
        sensed = pipe.sense_stage(cap, torch.Generator().manual_seed(4))
        refs = pipe.references(pipe.capture)
        first = pipe.matcher(sensed.ir, refs, pipe.search_window(cap.depth_clean))
        counts, candidates = [], slant._candidates

        def counting(*args):
            out = candidates(*args)
            counts.append(int(out.sum()))
            return out

        monkeypatch.setattr(slant, "_candidates", counting)
        gated = run_pass(pipe, sensed, refs, first)
        monkeypatch.setattr(slant, "_candidates", lambda *args: torch.ones((), dtype=torch.bool))  # never skip
        every = run_pass(pipe, sensed, refs, first)
    assert (counts[0] == 0) == (tilt == 0.0), counts
    assert torch.equal(gated[0], every[0]) and torch.equal(gated[1], every[1])
