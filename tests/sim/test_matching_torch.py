"""Soft block matching: known shifts, bands, gradients (gradcheck in float64), bad input."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dds_model.base.errors import ShapeError
from dds_model.sim.matching_torch import (
    box_mean,
    candidate_spans,
    reference_padding,
    soft_argmax,
    soft_block_match,
    standardise_image,
)


def shifted_pair(h=24, w=40, n_d=6, block=5, shift=3, n_sub=1, seed=0, dtype=torch.float64):
    """A random texture as reference (extended to the left) and the same texture shifted right by ``shift`` px.

    Reference i is the texture shifted by i / n_sub px (linear interpolation), as the sub-pixel references are.
    """
    g = torch.Generator().manual_seed(seed)
    pad = reference_padding(n_d, block)
    base = torch.rand(h, w + pad + 8, generator=g, dtype=dtype)
    view = base[:, 8 : 8 + w + pad]
    left = base[:, 7 : 7 + w + pad]
    refs = torch.stack([(1 - i / n_sub) * view + (i / n_sub) * left for i in range(n_sub)])
    ir = base[:, 8 + pad - shift : 8 + pad - shift + w][None, None].clone()
    return ir, refs[:, :, :], pad


def test_box_mean_matches_direct_average():
    x = torch.rand(1, 2, 9, 11, dtype=torch.float64)
    out = box_mean(x, 3)
    assert out.shape == (1, 2, 7, 9)
    assert torch.allclose(out[0, 1, 2, 4], x[0, 1, 2:5, 4:7].mean())


@pytest.mark.parametrize("shift", [0, 2, 5])
def test_known_integer_shift_is_found(shift):
    ir, refs, _ = shifted_pair(shift=shift)
    m = soft_block_match(ir, refs[:1], d_min=10, n_d=6, block=5, beta=50.0, min_zncc=0.5)
    r = 2
    inner = m.disparity[0, 0, r:-r, r:-r]
    assert m.valid[0, 0, r:-r, r:-r].all()
    assert torch.allclose(inner, torch.full_like(inner, 10.0 + shift), atol=1e-3)
    assert (m.peak[0, 0, r:-r, r:-r] > 0.999).all()
    # The border (half a block) is invalid and carries 0.
    assert not m.valid[0, 0, 0].any() and (m.disparity[0, 0, 0] == 0).all()


@pytest.mark.parametrize("window_px", [0.0, 1.0])
def test_bands_give_the_same_result_as_one_band(window_px):
    ir, refs, _ = shifted_pair(h=30, shift=3, n_sub=2, seed=1)
    ir = ir + 0.3 * torch.rand(ir.shape, generator=torch.Generator().manual_seed(2), dtype=ir.dtype)
    one = soft_block_match(ir, refs, 5, 6, 5, 12.0, -1.0, band_rows=1000, window_px=window_px)
    many = soft_block_match(ir, refs, 5, 6, 5, 12.0, -1.0, band_rows=7, window_px=window_px)
    # Cumulative sums over different extents round differently: equal to 1e-9 px in float64.
    assert torch.allclose(one.disparity, many.disparity, atol=1e-9)
    assert torch.equal(one.valid, many.valid)


def test_soft_argmax_is_the_paper_formula_and_the_local_form_is_windowed():
    cost = torch.randn(2, 7, 3, 4, dtype=torch.float64)
    cand = torch.linspace(3, 6, 7, dtype=torch.float64)
    beta = 4.0
    p = torch.exp(beta * cost) / torch.exp(beta * cost).sum(1, keepdim=True)
    expect = (p * cand.view(1, -1, 1, 1)).sum(1, keepdim=True)
    assert torch.allclose(soft_argmax(cost, cand, beta, 0.0), expect)
    # Local form: a clear peak far from the middle of the range is found without the full form's pull to the middle.
    cost = torch.full((1, 41, 1, 1), 0.3, dtype=torch.float64)
    cost[0, 5:8, 0, 0] = torch.tensor([0.8, 1.0, 0.8], dtype=torch.float64)
    cand = torch.arange(41, dtype=torch.float64) * 0.5
    full = soft_argmax(cost, cand, 15.0, 0.0).item()
    local = soft_argmax(cost, cand, 15.0, 1.0).item()
    assert abs(local - 3.0) < 1e-3 < abs(full - 3.0)
    # It is continuous: two far-apart candidates swapping places by 1e-9 moves the estimate by far less than 1 px.
    cost[0, 30, 0, 0] = 1.0 + 1e-9
    a = soft_argmax(cost, cand, 15.0, 1.0).item()
    cost[0, 30, 0, 0] = 1.0 - 1e-9
    b = soft_argmax(cost, cand, 15.0, 1.0).item()
    assert abs(a - b) < 1e-5


@pytest.mark.parametrize("window_px", [0.0, 1.0])
def test_gradcheck_float64(window_px):
    ir, refs, _ = shifted_pair(h=7, w=9, n_d=3, block=3, shift=1, n_sub=2, seed=3)
    ir = (ir + 0.2 * torch.rand(ir.shape, generator=torch.Generator().manual_seed(4), dtype=ir.dtype)).requires_grad_()
    # Independent references: shifted copies would tie candidates exactly, where the local window's argmax jumps.
    refs = torch.rand(refs.shape, generator=torch.Generator().manual_seed(5), dtype=refs.dtype).requires_grad_()
    beta = torch.tensor(6.0, dtype=torch.float64, requires_grad=True)

    def f(ir_, refs_, beta_):
        return soft_block_match(ir_, refs_, 4, 3, 3, beta_, -1.0, band_rows=3, window_px=window_px).disparity

    assert torch.autograd.gradcheck(f, (ir, refs, beta), eps=1e-6, atol=1e-5)


def test_bad_input_raises_shape_error():
    ir, refs, _ = shifted_pair()
    with pytest.raises(ShapeError, match="ir: expected shape"):
        soft_block_match(ir[0], refs, 10, 6, 5, 10.0)
    with pytest.raises(ShapeError, match="refs: expected"):
        soft_block_match(ir, refs[:, :, :20], 10, 6, 5, 10.0)
    with pytest.raises(ShapeError, match="block must be odd"):
        soft_block_match(ir, refs, 10, 6, 4, 10.0)
    with pytest.raises(ShapeError, match="floating dtype"):
        soft_block_match(ir.long(), refs, 10, 6, 5, 10.0)


@pytest.mark.parametrize("threads", [1, 2, 3])
def test_standardisation_is_the_same_for_any_batch_and_thread_count(threads):
    """A frame is standardised alike alone and in a batch, on any thread count, with numpy's float64 mean and std.
    168 x 224 (more than torch's 32,768-entry grain: torch splits a one-output float32 sum between its threads) of
    values up to 1e5 (the Pro2's IR) and up to 1. (With float32 means and stds, 2 of these 6 frames were standardised
    differently alone and in the batch at 2 and 3 threads, and 2 differed from numpy's at any thread count.)"""
    g = torch.Generator().manual_seed(0)
    frames = torch.cat([1e5 * torch.rand(3, 1, 168, 224, generator=g) ** 4, torch.rand(3, 1, 168, 224, generator=g)])
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        batch = standardise_image(frames)
        alone = [standardise_image(frames[i : i + 1]) for i in range(len(frames))]
    finally:
        torch.set_num_threads(before)
    for i in range(len(frames)):
        assert torch.equal(batch[i : i + 1], alone[i])
        x = frames[i].numpy().astype(np.float64)
        mean, std = np.float32(x.mean()), np.float32(x.std(ddof=1))
        expect = (frames[i].numpy() - mean) / std  # float32 arithmetic, as the matcher's
        assert np.array_equal(alone[i][0].numpy(), expect)


def test_candidate_spans_are_each_blocks_z_buffer_range():
    # Known answer, computed here pixel by pixel: a wall at 2 m with a box at 1 m on it and a hole (a miss, 0).
    fb, block, margin = 40.0, 5, 1.5
    z = torch.full((1, 1, 20, 30), 2.0, dtype=torch.float64)
    z[..., 5:12, 8:16] = 1.0
    z[..., 14:17, 20:24] = 0.0
    z[..., 0:6, 25:30] = 0.0
    span = candidate_spans(z, fb, block, margin)
    assert span.shape == (1, 1, 20, 30, 2)
    r = block // 2
    for y in range(20):
        for x in range(30):
            nb = z[0, 0, max(0, y - r) : y + r + 1, max(0, x - r) : x + r + 1]
            d = fb / nb[nb > 0]
            lo, hi = span[0, 0, y, x].tolist()
            if d.numel() == 0:
                assert lo <= -1e29 and hi >= 1e29
            else:
                assert (lo, hi) == (d.min().item() - margin, d.max().item() + margin), (y, x)
    assert span[0, 0, 2, 2].tolist() == [20.0 - margin, 20.0 + margin]  # the wall alone
    assert span[0, 0, 8, 7].tolist() == [20.0 - margin, 40.0 + margin]  # the box's edge: both surfaces


@pytest.mark.parametrize("width", [1, 2, 3, 5, 8, 9, 11, 15])
def test_window_max_by_doubling_is_the_running_max(width):
    from dds_model.sim.matching_torch import _window_max

    x = torch.randn(2, 3, 40, generator=torch.Generator().manual_seed(width))
    size = 40 - width + 1
    want = torch.stack([x[..., i : i + width].amax(-1) for i in range(size)], dim=-1)
    assert torch.equal(_window_max(x, -1, size, width), want)
    assert torch.equal(_window_max(x.transpose(-1, -2), -2, size, width), want.transpose(-1, -2))
