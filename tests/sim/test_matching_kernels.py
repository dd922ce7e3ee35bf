"""The fused matcher (matching_kernels) against the torch reference (matching_torch.soft_block_match).

Tolerances: in float64 the two agree to rounding (1e-9 px asked, ~1e-14 seen). In float32 the costs, and so the peak
and the validity, are bit-identical (the kernel repeats the reference's order of operations); the disparities differ
by the softmax's float32 rounding, of which the reference has its own share: on the Kinect frame it is up to 3.6e-4 px
from an exact (float64) softmax of its own costs, the fused kernel up to 3.7e-4 px at the same pixels (where
LOCATE_BETA x cost, rounded alike in both, decides), and 4.6e-5 px from the reference. Hence 2e-4 px at most and
1e-5 px for nearly every pixel in float32.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

import dds_model.sim.matching_kernels as mf
from dds_model.base.errors import ShapeError
from dds_model.config import load_scene
from dds_model.sim.matcher import SoftBlockMatcher
from dds_model.sim.matching_kernels import FastMatcherUnavailable, fast_soft_block_match
from dds_model.sim.matching_torch import MASKED_COST, candidates, prepare_match, soft_block_match
from dds_model.sim.pipeline import DDSPipeline
from dds_model.sim.scene import MitsubaScene
from tests.conftest import ROOT, small_kinect
from tests.sim.test_matching_torch import shifted_pair

F64_TOL_PX = 1e-9
F32_MAX_TOL_PX = 2e-4
F32_TYPICAL_TOL_PX = 1e-5
F32_TYPICAL_SHARE = 0.97  # share of valid pixels within F32_TYPICAL_TOL_PX (99 % on the Kinect frame)
F64_GRAD_TOL = 1e-9  # relative to the largest gradient entry (~3e-14 seen)
F32_GRAD_FACTOR = 3.0  # float32: within this multiple of the float32 reference's own error against float64 ...
F32_GRAD_TOL = 1e-3  # ... or within this (relative to the largest entry)


def noisy_pair(h, w, n_d, block, n_sub, shift=3, seed=1, dtype=torch.float64, batch=1):
    ir, refs, _ = shifted_pair(h=h, w=w, n_d=n_d, block=block, shift=shift, n_sub=n_sub, seed=seed, dtype=dtype)
    g = torch.Generator().manual_seed(seed + 100)
    irs = [ir + 0.3 * torch.rand(ir.shape, generator=g, dtype=dtype) for _ in range(batch)]
    return torch.cat(irs), refs


def assert_same(ref, fast, tol_px):
    assert torch.equal(ref.valid, fast.valid)
    assert torch.equal(ref.peak, fast.peak)
    v = ref.valid
    assert v.any()
    assert (ref.disparity[v] - fast.disparity[v]).abs().max().item() <= tol_px
    assert torch.equal(fast.disparity[~v], torch.zeros_like(fast.disparity[~v]))


@pytest.mark.parametrize("window_px", [0.0, 1.0, 2.0])
@pytest.mark.parametrize(("block", "n_sub"), [(3, 1), (5, 2), (9, 2), (7, 3)])
def test_random_float64_equals_reference(window_px, block, n_sub):
    # 37 x 75: rows and columns end inside a kernel tile (16 x 64) and a reference band (7 rows).
    ir, refs = noisy_pair(37, 75, 9, block, n_sub)
    args = (ir, refs, 5, 9, block, 12.0, -1.0)
    ref = soft_block_match(*args, band_rows=7, window_px=window_px)
    assert_same(ref, fast_soft_block_match(*args, window_px=window_px), F64_TOL_PX)


def test_batch_and_a_block_width_without_written_out_sums():
    # Block 17 takes the kernel's generic window sums (by buffers); two images of a batch are matched independently
    # (to rounding: torch's per-image standardisation reduces in another order for another batch size).
    ir, refs = noisy_pair(40, 70, 6, 17, 2, batch=2)
    args = (ir, refs, 4, 6, 17, 9.0, -1.0)
    fast = fast_soft_block_match(*args, window_px=1.5)
    assert_same(soft_block_match(*args, window_px=1.5), fast, F64_TOL_PX)
    one = fast_soft_block_match(ir[1:], refs, 4, 6, 17, 9.0, -1.0, window_px=1.5)
    assert torch.allclose(one.disparity[0], fast.disparity[1], rtol=0, atol=F64_TOL_PX)


def test_search_window_and_threads():
    ir, refs = noisy_pair(30, 50, 12, 5, 2, shift=6)
    for first, n in [(0, 12), (4, 5), (11, 1)]:
        args = (ir, refs, 5, n, 5, 15.0, 0.5)
        ref = soft_block_match(*args, first_shift=first, window_px=2.0)
        for threads in (1, 3):
            fast = fast_soft_block_match(*args, first_shift=first, window_px=2.0, threads=threads)
            assert_same(ref, fast, F64_TOL_PX)


def test_random_float32_costs_are_bit_identical():
    ir, refs = noisy_pair(37, 75, 9, 9, 2, dtype=torch.float32)
    args = (ir, refs, 30, 9, 9, 15.0, 0.0)
    ref = soft_block_match(*args, window_px=2.0)
    fast = fast_soft_block_match(*args, window_px=2.0)
    assert_same(ref, fast, F32_MAX_TOL_PX)


@pytest.fixture(scope="module")
def kinect_frame(kinect_paper):
    # The paper's sensor: the kernels' equality with the reference does not need the device's noise and lattice.
    pipe = DDSPipeline(small_kinect(kinect_paper, 4)).eval()
    with torch.no_grad():
        cap = pipe.capture(MitsubaScene(load_scene(ROOT / "configs/scenes/tabletop.yaml")), torch.eye(3),
                           torch.zeros(3), None, torch.Generator().manual_seed(0))  # fmt: skip
        refs = pipe.references(pipe.capture)
    return pipe, cap, refs


def test_simulated_kinect_frame(kinect_frame):
    pipe, cap, refs = kinect_frame
    m = pipe.matcher
    with torch.no_grad():
        for dtype in (torch.float32, torch.float64):
            args = (cap.ir.to(dtype), refs.to(dtype), m.d_min, m.n_d, m.block, m.beta.to(dtype), m.min_zncc, m.eps)
            ref = soft_block_match(*args, m.band_rows, 0, m.window_px)
            fast = fast_soft_block_match(*args, 0, m.window_px)
            assert ref.valid.float().mean() > 0.5
            assert_same(ref, fast, F64_TOL_PX if dtype == torch.float64 else F32_MAX_TOL_PX)
            err = (ref.disparity - fast.disparity)[ref.valid].abs()
            assert (err <= F32_TYPICAL_TOL_PX).float().mean() >= F32_TYPICAL_SHARE


def test_matcher_dispatch(kinect_frame, monkeypatch):
    pipe, cap, refs = kinect_frame
    m = pipe.matcher
    window = (m.n_d // 4, m.n_d // 2)  # a z-buffer window (zbuffer_range: true) of half the range
    with torch.no_grad():
        assert m.uses_fast_path(cap.ir, refs)
        fast = m(cap.ir, refs, window)
        m.fast = False
        try:
            ref = m(cap.ir, refs, window)
        finally:
            m.fast = True
    assert_same(ref, fast, F32_MAX_TOL_PX)
    # beta requires grad: with gradients on, the fused kernels run (forward and backward) and the disparity has a graph.
    assert m.uses_fast_path(cap.ir, refs)
    assert m(cap.ir, refs, window).disparity.grad_fn is not None
    with torch.no_grad():
        monkeypatch.setattr(torch.onnx, "is_in_onnx_export", lambda: True)
        assert not m.uses_fast_path(cap.ir, refs)


def test_failed_build_falls_back_to_the_reference_with_one_warning(monkeypatch):
    def broken():
        raise FastMatcherUnavailable("fast matcher: no C++ compiler (set CXX or install g++)")

    monkeypatch.setattr(mf, "load_kernel", broken)
    monkeypatch.setattr(mf, "_BUILD_FAILURES", [])
    ir, refs = noisy_pair(20, 30, 4, 3, 1)
    m = SoftBlockMatcher(3, 4, 3, 10.0, min_zncc=-1.0).double()
    with torch.no_grad(), pytest.warns(RuntimeWarning, match="falling back to the torch matcher"):
        out = m(ir, refs)
    assert torch.equal(out.valid, soft_block_match(ir, refs, 3, 4, 3, 10.0, -1.0, window_px=2.0).valid)
    with torch.no_grad():
        assert not m.uses_fast_path(ir, refs)  # no second build attempt, no second warning


def test_library_goes_to_the_torch_extensions_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_EXTENSIONS_DIR", str(tmp_path))
    path = mf._library_path(mf._compiler())
    assert path.parent == tmp_path / "dds_soft_match" and path.suffix == ".so"
    assert mf.load_kernel().dds_soft_match_f32 is not None  # the cached build of this session still loads


def test_the_kernels_share_torchs_openmp_runtime():
    """The library is built with OpenMP and its libgomp is the copy torch loaded: one OpenMP runtime in the process,
    so the kernels run on torch's threads (two runtimes would each keep a pool spinning on the same cores)."""
    mf.load_kernel()
    mapped = {line.split()[-1] for line in Path("/proc/self/maps").read_text().splitlines() if "libgomp" in line}
    assert len(mapped) == 1 and "torch" in next(iter(mapped)), mapped
    assert "-fopenmp" in mf.CXX_FLAGS


def test_bad_input_raises_shape_error():
    ir, refs = noisy_pair(20, 30, 4, 3, 1)
    with pytest.raises(ShapeError, match="ir: expected shape"):
        fast_soft_block_match(ir[0], refs, 3, 4, 3, 10.0)
    with pytest.raises(ShapeError, match="refs: expected"):
        fast_soft_block_match(ir, refs[:, :, :20], 3, 4, 3, 10.0)
    with pytest.raises(ShapeError, match="refs: expected"):
        fast_soft_block_match(ir, refs[0], 3, 4, 3, 10.0)
    with pytest.raises(ShapeError, match="block must be odd"):
        fast_soft_block_match(ir, refs, 3, 4, 4, 10.0)
    with pytest.raises(ShapeError, match="floating dtype"):
        fast_soft_block_match(ir.long(), refs, 3, 4, 3, 10.0)
    with pytest.raises(ShapeError, match="float32 or float64"):
        fast_soft_block_match(ir.half(), refs, 3, 4, 3, 10.0)
    with pytest.raises(ShapeError, match="n_d >= 1"):
        fast_soft_block_match(ir, refs, 3, 0, 3, 10.0)
    # A span of the wrong shape would read past its end in the kernel: refused, by both matchers alike.
    span = torch.zeros((*ir.shape, 2), dtype=ir.dtype)
    for bad in (span[..., :1], span[:, :, :-1], span.long(), span[0]):
        for matcher in (fast_soft_block_match, soft_block_match):
            with pytest.raises(ShapeError, match="span: expected a floating tensor of shape"):
                matcher(ir, refs, 3, 4, 3, 10.0, span=bad)


def match_grads(fn, ir, refs, beta, upstream, **kw):
    """Gradients of sum(disparity * a) + sum(peak * p) (fixed random a, p) for ir, refs and beta."""
    ir, refs = ir.clone().requires_grad_(), refs.clone().requires_grad_()
    beta = torch.tensor(beta, dtype=ir.dtype, requires_grad=True)
    m = fn(ir, refs, beta=beta, **kw)
    ((m.disparity * upstream[0]).sum() + (m.peak * upstream[1]).sum()).backward()
    return ir.grad, refs.grad, beta.grad


def upstream_grads(shape, dtype, seed=7):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(shape, generator=g, dtype=dtype), torch.randn(shape, generator=g, dtype=dtype)


def rel_err(a, b):
    return ((a - b).abs().max() / b.abs().max()).item()


def reference(**band):
    return lambda *a, **k: soft_block_match(*a, band_rows=7, **k)


@pytest.mark.parametrize(("block", "n_sub", "window_px", "first", "n", "batch"), [
    (3, 1, 0.0, 0, 9, 1), (5, 2, 2.0, 0, 9, 1), (9, 2, 2.0, 2, 5, 2), (7, 3, 1.0, 0, 9, 1), (17, 2, 1.5, 1, 6, 1),
])  # fmt: skip
def test_gradients_float64_equal_the_references(block, n_sub, window_px, first, n, batch):
    # Random upstream gradients on the disparity and on the peak (the soft validity loss uses it), every input.
    ir, refs = noisy_pair(37, 75, 9, block, n_sub, batch=batch)
    up = upstream_grads(ir.shape, ir.dtype)
    kw = dict(d_min=5, n_d=n, block=block, min_zncc=-1.0, first_shift=first, window_px=window_px)
    want = match_grads(reference(), ir, refs, 12.0, up, **kw)
    for threads in (1, 3):
        got = match_grads(fast_soft_block_match, ir, refs, 12.0, up, threads=threads, **kw)
        for g, w in zip(got, want, strict=True):
            assert rel_err(g, w) <= F64_GRAD_TOL


@pytest.mark.parametrize("with_spans", [False, True])
def test_gradients_match_finite_differences(with_spans):
    # The fused function of its own inputs (the padded image, references and their block statistics, beta): torch's
    # standardisation in front of it uses detached statistics on purpose (so differences through ir itself would not
    # match any analytical gradient, the reference's included).
    ir, refs = noisy_pair(12, 18, 4, 3, 2)
    prep = prepare_match(ir, refs, 3, 4, 3)
    geometry = (prep.first_col, 4, 3, 1e-10, 0.5 / 1.5**2)
    span = random_spans(ir.shape, prep.cand) if with_spans else None

    def f(*x):
        return mf._FusedSoftMatch.apply(*x, prep.cand, span, geometry, 1)

    inputs = [t.detach().clone().contiguous().requires_grad_() for t in (prep.ir_p, prep.refs_p, prep.mc, prep.vc,
              prep.mo, prep.vo)]  # fmt: skip
    beta = torch.tensor(9.0, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(f, (*inputs, beta), eps=1e-6, atol=1e-6, rtol=1e-4)


def test_gradients_float32_kinect_frame(kinect_frame):
    # float32 against the float64 reference: the fused kernel's error is of the float32 reference's own size.
    pipe, cap, refs = kinect_frame
    m = pipe.matcher
    kw = dict(d_min=m.d_min, n_d=m.n_d, block=m.block, min_zncc=m.min_zncc, window_px=m.window_px)
    up = upstream_grads(cap.ir.shape, torch.float64)
    exact = match_grads(reference(), cap.ir.double(), refs.double(), m.beta.item(), up, **kw)
    up32 = tuple(u.float() for u in up)
    ref32 = match_grads(reference(), cap.ir, refs, m.beta.item(), up32, **kw)
    fast32 = match_grads(fast_soft_block_match, cap.ir, refs, m.beta.item(), up32, **kw)
    for name, r, f, e in zip(("ir", "refs", "beta"), ref32, fast32, exact, strict=True):
        own, err = rel_err(r.double(), e), rel_err(f.double(), e)
        assert err <= max(F32_GRAD_FACTOR * own, F32_GRAD_TOL), (name, own, err)


def test_gradients_are_the_same_from_call_to_call(kinect_frame):
    """Two threads share the tiles as they come; each accumulates its tiles' gradients (their halos overlap, and
    beta's is one sum), and those sums are added at the end. With the sums bound to runs of tiles rather than to
    threads, repeated calls give the same bits (they differed in the last bits of the image's and the references'
    gradients from call to call, and a diagnosis's IR fits with them at the 4th digit between two runs)."""
    pipe, cap, refs = kinect_frame
    m = pipe.matcher
    kw = dict(d_min=m.d_min, n_d=m.n_d, block=m.block, min_zncc=m.min_zncc, window_px=m.window_px, threads=2)
    up = upstream_grads(cap.ir.shape, torch.float32)
    first = match_grads(fast_soft_block_match, cap.ir, refs, m.beta.item(), up, **kw)
    for _ in range(4):
        again = match_grads(fast_soft_block_match, cap.ir, refs, m.beta.item(), up, **kw)
        assert all(torch.equal(a, b) for a, b in zip(first, again, strict=True))


def test_training_step_gradients_equal_the_references(kinect_frame):
    # A depth + peak loss through the whole pipeline, fused kernels against the torch reference: every parameter.
    pipe, cap, _ = kinect_frame
    pipe = DDSPipeline(pipe.cfg)
    scene = MitsubaScene(load_scene(ROOT / "configs/scenes/tabletop.yaml"))
    grads = {}
    for fast in (True, False):
        pipe.matcher.fast = fast
        res = pipe(scene, torch.eye(3), torch.zeros(3), generator=torch.Generator().manual_seed(3))
        both = res.valid & (cap.depth_clean > 0)
        loss = torch.nn.functional.huber_loss(res.depth[both], cap.depth_clean[both], delta=0.05) + res.peak.mean()
        pipe.zero_grad()
        loss.backward()
        grads[fast] = {n: p.grad.clone() for n, p in pipe.named_parameters() if p.grad is not None}
    assert grads[True].keys() == grads[False].keys() and "capture.pattern.image" in grads[True]
    for name, want in grads[False].items():
        assert rel_err(grads[True][name], want) <= F32_GRAD_TOL, name


def random_spans(shape, cand, seed=5):
    """(B, 1, H, W, 2) search spans (lo, hi px) drawn at random over the candidates: most a few candidates wide, some
    every candidate (a block without a surface: +-1e30), some holding none (every cost masked)."""
    g = torch.Generator().manual_seed(seed)
    lo_c, hi_c = float(cand.min()), float(cand.max())
    centre = lo_c + (hi_c - lo_c) * torch.rand(shape, generator=g, dtype=cand.dtype)
    half = 0.3 + 2.0 * torch.rand(shape, generator=g, dtype=cand.dtype)
    span = torch.stack((centre - half, centre + half), dim=-1)
    pick = torch.rand(shape, generator=g)
    span[pick < 0.1] = torch.tensor([-1e30, 1e30], dtype=cand.dtype)
    span[(pick >= 0.1) & (pick < 0.13)] = torch.tensor([hi_c + 1.0, hi_c + 2.0], dtype=cand.dtype)
    return span


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize(("block", "n_sub", "window_px", "first", "n"), [(5, 2, 2.0, 0, 9), (9, 4, 2.0, 2, 6),
                                                                          (7, 3, 0.0, 1, 8)])  # fmt: skip
def test_search_spans_equal_the_references(dtype, block, n_sub, window_px, first, n):
    # Each pixel's own span (matching_torch.candidate_spans' output): the kernel computes a tile's candidates within the
    # union of its pixels' spans only; the reference masks its whole volume. Peaks and validity bit for bit.
    ir, refs = noisy_pair(37, 75, 9, block, n_sub, dtype=dtype, shift=4)
    args = (ir, refs, 5, n, block, 15.0, 0.3)
    _, cand = candidates(ir, refs, 5, n, block, first)
    span = random_spans(ir.shape, cand)
    ref = soft_block_match(*args, band_rows=7, first_shift=first, window_px=window_px, span=span)
    for threads in (1, 2):
        fast = fast_soft_block_match(*args, first_shift=first, window_px=window_px, threads=threads, span=span)
        assert_same(ref, fast, F64_TOL_PX if dtype == torch.float64 else F32_MAX_TOL_PX)
    masked = span[..., 0] > float(cand.max())  # spans that hold no candidate
    assert (fast.peak[masked] == MASKED_COST).all() and not fast.valid[masked].any()
    unmasked = soft_block_match(*args, band_rows=7, first_shift=first, window_px=window_px)
    assert not torch.equal(unmasked.disparity, ref.disparity)  # the spans cut something


def test_search_span_gradients_float64_equal_the_references():
    ir, refs = noisy_pair(37, 75, 9, 9, 2, batch=2, shift=4)
    _, cand = candidates(ir, refs, 5, 7, 9, 1)
    span = random_spans(ir.shape, cand)
    up = upstream_grads(ir.shape, ir.dtype)
    kw = dict(d_min=5, n_d=7, block=9, min_zncc=-1.0, first_shift=1, window_px=2.0, span=span)
    want = match_grads(reference(), ir, refs, 12.0, up, **kw)
    got = match_grads(fast_soft_block_match, ir, refs, 12.0, up, threads=2, **kw)
    for g, w in zip(got, want, strict=True):
        assert rel_err(g, w) <= F64_GRAD_TOL
