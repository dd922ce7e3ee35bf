"""Soft block matching (paper 3.1.1, eq. 5) with sub-pixel candidates and row bands (A.2).

The cost is the zero-mean normalised cross-correlation (ZNCC) of w x w blocks of the captured image I_c and of each
reference I_o,i (i = 0 .. n_sub - 1, pre-rendered at disparity d_min + i / n_sub), shifted by delta = 0 .. N_d - 1 px
along the row. The n_sub cost volumes are interlaced, so candidate k = delta * n_sub + i stands for the disparity
d_k = d_min + delta + i / n_sub, and reduced at once: d = sum_k softmax_k(beta * C_k) d_k.

Only the product term of the ZNCC depends on both images: block means and variances are computed once per image and
sliced per shift. Rows are processed in bands (band_rows rows plus a w - 1 halo, the paper's overlap), so the volume in
memory is bounded by band_rows x W x N_d x n_sub; with gradients on, each band is recomputed in backward
(activation checkpointing) instead of being stored.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch.utils.checkpoint import checkpoint

from dds_model.base.errors import ShapeError, check_image
from dds_model.config import MatchingConfig


@dataclass(frozen=True)
class MatchResult:
    """Output of soft block matching. All (B, 1, H, W)."""

    disparity: torch.Tensor  # soft disparity, px (0 where invalid)
    peak: torch.Tensor  # best ZNCC over the candidates, -1 .. 1
    valid: torch.Tensor  # bool: inside the border and peak >= min_zncc


def window_sum(x: torch.Tensor, w: int, dim: int) -> torch.Tensor:
    """Sums of w consecutive entries along ``dim`` ('valid' length n - w + 1), by binary doubling.

    Partial sums of 1, 2, 4, ... entries are built by adding a copy of the previous one shifted by its own length;
    the binary digits of w pick which to add: log2(w) + popcount(w) - 1 additions per entry (4 for w = 9) instead of
    w - 1. Each output is a sum of its own window's entries only (no running or cumulative sum), so a dark block beside
    bright spots keeps its small sums exactly in float32. Slices and adds only: exported to ONNX as they are.
    """
    n = x.shape[dim]
    out_len = n - w + 1
    acc, part, size, offset, rem = None, x, 1, 0, w
    while True:
        if rem & 1:
            piece = part.narrow(dim, offset, out_len)
            acc = piece if acc is None else acc + piece
            offset += size
        rem >>= 1
        if not rem:
            return acc
        m = part.shape[dim] - size
        part = part.narrow(dim, 0, m) + part.narrow(dim, size, m)
        size *= 2


def box_mean(x: torch.Tensor, w: int) -> torch.Tensor:
    """Mean over w x w blocks, 'valid' region only: (..., H, W) -> (..., H - w + 1, W - w + 1).

    Separable window sums by doubling (see window_sum): about 8 additions per entry for w = 9, where
    ``avg_pool2d`` re-reads every window (several times slower on CPU; kept as ``box_mean_reference``).
    """
    if torch.onnx.is_in_onnx_export() and x.dim() == 4:
        # onnxruntime runs two AveragePools faster than the doubling's Slices and Adds (whole exported matcher at
        # 320 x 240: 0.58 s against 0.79 s); each window is still summed on its own.
        return box_mean_reference(x, w)
    return window_sum(window_sum(x, w, -1), w, -2) * (1.0 / (w * w))


def block_stats(x: torch.Tensor, w: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Block mean and variance E[x^2] - E[x]^2 (clamped at 0), each (..., H - w + 1, W - w + 1), contiguous."""
    mean = box_mean(x, w)
    var = (box_mean(x * x, w) - mean * mean).clamp_min(0)
    return mean.contiguous(), var.contiguous()


def box_mean_reference(x: torch.Tensor, w: int) -> torch.Tensor:
    """box_mean by ``avg_pool2d`` (the reference the fast path is tested against); x is (N, C, H, W)."""
    return F.avg_pool2d(F.avg_pool2d(x, (1, w), stride=1), (w, 1), stride=1)


def shift_windows(x: torch.Tensor, first: int, count: int, width: int) -> torch.Tensor:
    """Windows ``x[..., s : s + width]`` for s = first .. first + count - 1, stacked on a new axis -2.

    (A, R, C) -> (A, R, count, width). A strided view (no copy) in torch; one Gather when exporting to ONNX, which has
    no strided views, or when ``first`` / ``count`` are tensors (an exported graph's window input).
    """
    if torch.onnx.is_in_onnx_export() or x.dim() != 3 or isinstance(count, torch.Tensor):
        cols = first + torch.arange(count)[:, None] + torch.arange(width)
        return x[:, :, cols]
    a, rows, _ = x.shape
    s0, s1, s2 = x.stride()
    return x.as_strided((a, rows, count, width), (s0, s1, s2, s2), x.storage_offset() + first * s2)


def _standardise(x: torch.Tensor, dims) -> torch.Tensor:
    """(x - mean) / std over ``dims`` (which end with the last), the mean and std detached and computed in float64 by
    fixed_sum: the same values for any batch size and thread count, and in onnxruntime as in torch."""
    xd = x.detach().double()
    n = 1
    for d in dims:
        n *= int(x.shape[d])
    mean = fixed_sum(xd, dims) / n
    std = (fixed_sum((xd - mean) ** 2, dims) / max(n - 1, 1)).sqrt()
    return (x - mean.to(x.dtype)) / std.to(x.dtype).clamp_min(torch.finfo(x.dtype).tiny)


def fixed_sum(x: torch.Tensor, dims) -> torch.Tensor:
    """Sum over ``dims`` (keepdim; they must include the last): along the last dim first, then over the rest.

    A plain ``x.sum(dims)`` adds in an order that depends on the batch: with one output (a batch of one) torch splits
    the sum between its threads and adds their partial sums (a 224 x 168 frame's mean moved by 1 ulp against the same
    frame in a batch of two, 2 threads); with several it gives each output a thread. Here every output is the sum of
    its rows' sums, each row summed by one thread, whatever the batch.
    """
    last = x.dim() - 1
    rest = tuple(d % x.dim() for d in dims if d % x.dim() != last)
    if len(rest) == len(tuple(dims)):
        raise ValueError(f"fixed_sum: dims {dims} must include the last")
    rows = x.sum(dim=-1, keepdim=True)
    return rows.sum(dim=rest, keepdim=True) if rest else rows


def reference_padding(n_d: int, block: int) -> int:
    """Columns the references must extend to the left of the image: the largest shift plus the block's half width."""
    return n_d - 1 + block // 2


def _band_cost(ir_band, refs_band, mc, vc, mo_band, vo_band, first_col, n_d, block, eps):
    """ZNCC volume for one band: (B, n_d * n_sub, hb, W), candidates in descending disparity (see soft_block_match).

    mo_band, vo_band: (n_sub, hb, W + P - r) the references' block statistics of the band's rows, sliced per shift
    here (a band's copy, recomputed in backward, rather than one (K, H, W) copy of each held for the whole frame).
    """
    r = block // 2
    width = int(ir_band.shape[-1]) - 2 * r  # python ints: an ONNX export fixes them (the batch and window stay dynamic)
    rows = int(mo_band.shape[1])
    # n_d may be a 0-d tensor (an exported graph's window): shapes then follow it (-1 and flatten, no n_d * n_sub).
    mo_sh = shift_windows(mo_band, first_col, n_d, width).permute(2, 0, 1, 3).reshape(1, -1, rows, width)
    vo_sh = shift_windows(vo_band, first_col, n_d, width).permute(2, 0, 1, 3).reshape(1, -1, rows, width)
    shifted = shift_windows(refs_band, first_col, n_d, width + 2 * r)  # (n_sub, hb + 2r, n_d, W + 2r)
    prod = ir_band[:, :, None] * shifted.permute(2, 0, 1, 3)[None]  # (B, n_d, n_sub, hb + 2r, W + 2r)
    prod = prod.contiguous().flatten(1, 2)
    cross = box_mean(prod, block)
    cov = cross - mc * mo_sh
    return cov * torch.rsqrt(vc * vo_sh + eps)


# Inverse temperature of the locating softmax (per unit of ZNCC): far above beta, so the located peak is the best
# candidate wherever one stands out by more than ~0.02, yet moves continuously when two are nearly tied.
LOCATE_BETA = 100.0


def soft_argmax(cost: torch.Tensor, cand: torch.Tensor, beta, window_px: float = 0.0, peak=None) -> torch.Tensor:
    """Soft-argmax of (B, K, H, W) costs over dim 1 with candidate disparities ``cand`` (K,), px.

    ``window_px`` = 0: the paper's d = sum_k softmax_k(beta C_k) d_k. Over the full range, the many poor candidates'
    small weights add up and pull every estimate towards the middle of the range (-0.6 % in depth at 3 m for the
    Kinect preset). ``window_px`` > 0: a local soft-argmax, continuous everywhere: first the peak is located,
    d_hat = sum_k softmax_k(LOCATE_BETA C_k) d_k, then d = sum_k softmax_k(beta C_k - (d_k - d_hat)^2 / (2 window^2))
    d_k, a Gaussian window of ``window_px`` around it. Unlike a window around the argmax, nothing jumps when two
    candidates swap places by a rounding error (so torch and onnxruntime agree), and gradients exist everywhere.
    ``peak``: cost.amax(dim=1, keepdim=True) if the caller has it (the locating softmax's largest logit is
    LOCATE_BETA x peak exactly, as rounding is monotonic: one pass over the volume fewer).
    """
    c = cand.view(1, -1, 1, 1)
    logits = beta * cost
    if window_px > 0:
        top = None if peak is None else LOCATE_BETA * peak
        located = _softmax_mean(LOCATE_BETA * cost, c, top)
        logits = logits - (c - located) ** 2 * (0.5 / window_px**2)
    return _softmax_mean(logits, c)


def _softmax_mean(logits: torch.Tensor, c: torch.Tensor, top=None) -> torch.Tensor:
    """sum_k softmax_k(logits) c_k over dim 1. Exported as exp(x - max) sums: onnxruntime's Softmax on a non-last axis
    transposes the volume there and back (two thirds of the exported matcher's time); torch keeps its softmax.
    ``top``: the logits' largest over dim 1 if known (the export then skips computing it)."""
    if torch.onnx.is_in_onnx_export():
        e = torch.exp(logits - (logits.amax(dim=1, keepdim=True) if top is None else top))
        return (e * c).sum(dim=1, keepdim=True) / e.sum(dim=1, keepdim=True)
    return (torch.softmax(logits, dim=1) * c).sum(dim=1, keepdim=True)


# The cost of a candidate outside a pixel's search span (candidate_spans): below any ZNCC (-1 .. 1), so never the
# peak, and it weighs < e^-30 of the peak in the softmaxes at beta >= 15 (the kernels skip it; here it is e^-60 or
# less). Shared with the kernels (csrc/soft_match.h, MASKED).
MASKED_COST = -3.0
# A span's end where a block sees no surface (every disparity), and the disparity a miss stands for in the maxima.
UNBOUNDED_PX = 1e30


def candidate_spans(depth_clean: torch.Tensor, focal_baseline: float, block: int, margin_px: float) -> torch.Tensor:
    """Each pixel's search span from the noise-free depth: (B, 1, H, W, 2) [lo, hi] px, the z-buffer range of
    disparities f b / z over the pixel's block (block x block, misses left out) widened by ``margin_px`` on both
    sides; where the block sees no surface, every disparity. The matchers search candidate d_k at a pixel only where
    lo <= d_k <= hi (``matching.zbuffer_local_px``; a finer cut of the frame's z-buffer window, paper 3.1.1).
    """
    z = depth_clean.detach()
    surface = z > 0
    d = focal_baseline / torch.where(surface, z, torch.ones_like(z))
    far = torch.full_like(d, UNBOUNDED_PX)
    h, w = int(z.shape[-2]), int(z.shape[-1])
    # The largest d and the largest -d over each block, along rows then down columns (exact; on CPU x10 faster than
    # max_pool2d, which took 17 ms at 640 x 480).
    m = torch.cat((torch.where(surface, d, -far), torch.where(surface, -d, -far)), dim=1)
    for dim, size in ((-1, w), (-2, h)):
        padded = F.pad(m, (block // 2,) * 2 if dim == -1 else (0, 0, block // 2, block // 2), value=-UNBOUNDED_PX)
        m = _window_max(padded, dim, size, block)
    hi, lo = m[:, :1], -m[:, 1:]
    seen = hi > 0  # a surface's disparity f b / z is positive; a block of misses keeps -UNBOUNDED_PX
    hi = torch.where(seen, hi + margin_px, far)
    lo = torch.where(seen, lo - margin_px, -far)
    return torch.stack((lo, hi), dim=-1)


def _window_max(x: torch.Tensor, dim: int, size: int, width: int) -> torch.Tensor:
    """out[i] = max(x[i], .., x[i + width - 1]) along ``dim`` for i < size, by doubling: the maxima of runs of 1, 2,
    4, .. entries, the runs of width's set bits combined (block 9: 4 passes instead of 8)."""
    out, runs, run, offset, rem = None, x, 1, 0, width
    while True:
        if rem & 1:
            piece = runs.narrow(dim, offset, size)
            out = piece if out is None else torch.maximum(out, piece)
            offset += run
        rem >>= 1
        if not rem:
            return out
        n = runs.shape[dim] - run
        runs = torch.maximum(runs.narrow(dim, 0, n), runs.narrow(dim, run, n))
        run *= 2


def _masked(cost: torch.Tensor, cand: torch.Tensor, span: torch.Tensor | None) -> torch.Tensor:
    """(B, K, rows, W) costs with MASKED_COST where candidate k lies outside the pixel's span (B, 1, rows, W, 2)."""
    if span is None:
        return cost
    d = cand.view(1, -1, 1, 1)
    outside = (d < span[..., 0]) | (d > span[..., 1])
    return torch.where(outside, torch.full_like(cost, MASKED_COST), cost)


def _band_reduce(ir_band, refs_band, mc, vc, mo_band, vo_band, cand, beta, first_col, n_d, block, eps, window_px,
                 span=None):  # fmt: skip
    cost = _masked(_band_cost(ir_band, refs_band, mc, vc, mo_band, vo_band, first_col, n_d, block, eps), cand, span)
    peak = cost.amax(dim=1, keepdim=True)
    return soft_argmax(cost, cand, beta, window_px, peak), peak


@dataclass(frozen=True)
class MatchInputs:
    """The standardised, padded images, their block statistics and the candidates (see soft_block_match).

    ir_p (B, 1, H + 2r, W + 2r); refs_p (n_sub, H + 2r, W + P + r), references flipped (i' = n_sub - 1 - i); mc, vc
    (B, 1, H, W) block mean / variance of I_c; mo, vo (n_sub, H, W + P - r) those of the references at every column;
    first_col: the column of refs_p where the first candidate's window starts; cand (K,) candidate disparities, px,
    descending.
    """

    ir_p: torch.Tensor
    refs_p: torch.Tensor
    mc: torch.Tensor
    vc: torch.Tensor
    mo: torch.Tensor
    vo: torch.Tensor
    first_col: int
    cand: torch.Tensor


def prepare_refs(refs: torch.Tensor, dtype: torch.dtype, block: int):
    """The references' part of prepare_match: refs_p (n_sub, H + 2r, W + P + r) flipped, standardised and padded,
    and its block mean and variance mo, vo (n_sub, H, W + P - r) at every column."""
    r = block // 2
    refs = _standardise(refs.to(dtype).flip(0), dims=(0, 1, 2))
    refs_p = F.pad(refs[None], (0, r, r, r))[0].contiguous()  # rows padded both sides, columns only on the right
    mo, vo = block_stats(refs_p, block)
    return refs_p, mo, vo


def check_span(span, ir) -> None:
    """Raise ShapeError unless ``span`` is None or a (B, 1, H, W, 2) floating tensor for ``ir`` (B, 1, H, W)."""
    if span is None:
        return
    want = (*ir.shape, 2)
    if not isinstance(span, torch.Tensor) or tuple(span.shape) != want or not span.is_floating_point():
        got = tuple(span.shape) if isinstance(span, torch.Tensor) else type(span).__name__
        raise ShapeError(f"span: expected a floating tensor of shape {want} (lo, hi px per pixel), got {got}")


def check_match_inputs(ir, refs, n_d: int, block: int, first_shift: int = 0) -> None:
    """Raise ShapeError unless soft_block_match can take these inputs (see its Args)."""
    check_image("ir", ir)
    if block % 2 == 0:
        raise ShapeError(f"block must be odd, got {block}")
    if not isinstance(refs, torch.Tensor) or refs.dim() != 3:
        raise ShapeError(f"refs: expected (n_sub, H, W + P), got {getattr(refs, 'shape', type(refs).__name__)}")
    if n_d < 1 or first_shift < 0:
        raise ShapeError(f"expected n_d >= 1 and first_shift >= 0, got {n_d} and {first_shift}")
    h, w = int(ir.shape[2]), int(ir.shape[3])
    need = reference_padding(first_shift + n_d, block)
    if refs.shape[1] != h or int(refs.shape[-1]) - w < need:
        raise ShapeError(f"refs: expected (n_sub, {h}, >= {w + need}), got {tuple(refs.shape)}")


def candidates(ir, refs, d_min: float, n_d: int, block: int, first_shift: int = 0) -> tuple[int, torch.Tensor]:
    """(first_col, cand): the column of prepare_refs's refs_p where the first candidate's window starts, and the
    (K,) candidate disparities, px, descending.

    Candidate layout: the window for shift delta starts at column pad_left - r - delta of the padded reference, so
    ascending window starts are descending shifts; with the references flipped (i' = n_sub - 1 - i), candidate
    k = j * n_sub + i' (j = window) has disparity d_min + first_shift + (K - 1 - k) / n_sub: strictly descending,
    and a window's neighbours in k are its neighbours in disparity. Strided views then need no copy.
    """
    n_sub, pad_left = int(refs.shape[0]), int(refs.shape[-1]) - int(ir.shape[3])
    first_col = pad_left - block // 2 - first_shift - (n_d - 1)
    k_total = n_d * n_sub
    return first_col, d_min + first_shift + (k_total - 1 - torch.arange(k_total, dtype=ir.dtype)) / n_sub


def standardise_image(ir: torch.Tensor) -> torch.Tensor:
    """I_c standardised per image (detached mean and std), (B, 1, H, W).

    ZNCC ignores offsets and scales: standardising both images (detached constants) keeps the covariance's
    difference of products accurate in float32 whatever the intensity units (the Pro2's eta_c makes its IR values
    ~1e5), and makes eps relative to unit variance.
    """
    return _standardise(ir, dims=(1, 2, 3))


def prepare_match(ir, refs, d_min: float, n_d: int, block: int, first_shift: int = 0) -> MatchInputs:
    """Check the inputs of soft_block_match and compute everything that does not depend on the shift.

    Raises:
        ShapeError: on bad shapes, dtypes or an even block.
    """
    check_match_inputs(ir, refs, n_d, block, first_shift)
    r = block // 2
    ir_p = F.pad(standardise_image(ir), (r, r, r, r))
    mc, vc = block_stats(ir_p, block)
    refs_p, mo, vo = prepare_refs(refs, ir.dtype, block)
    first_col, cand = candidates(ir, refs, d_min, n_d, block, first_shift)
    return MatchInputs(ir_p, refs_p, mc, vc, mo, vo, first_col, cand)


def border_mask(shape, block: int, device: torch.device | str | None = None) -> torch.Tensor:
    """(1, 1, H, W) bool for an image of ``shape`` (..., H, W): the pixels at least block // 2 from every edge, where
    a whole block fits in the image (the matcher's border rule; nothing outside it is ever valid)."""
    h, w = int(shape[-2]), int(shape[-1])
    r = block // 2
    inside = torch.zeros(1, 1, h, w, dtype=torch.bool, device=device)
    inside[..., r : h - r, r : w - r] = True
    return inside


def finish_match(disp: torch.Tensor, peak: torch.Tensor, block: int, min_zncc: float) -> MatchResult:
    """Validity (inside the border, peak >= min_zncc) and the masked disparity from (B, 1, H, W) disparity / peak."""
    valid = border_mask(disp.shape, block, peak.device) & (peak >= min_zncc)
    return MatchResult(disparity=torch.where(valid, disp, torch.zeros_like(disp)), peak=peak, valid=valid)


def soft_block_match(
    ir: torch.Tensor,
    refs: torch.Tensor,
    d_min: float,
    n_d: int,
    block: int,
    beta: torch.Tensor | float,
    min_zncc: float = 0.6,
    eps: float = 1e-10,
    band_rows: int = 48,
    first_shift: int = 0,
    window_px: float = MatchingConfig.window_px,
    search: torch.Tensor | None = None,
    span: torch.Tensor | None = None,
) -> MatchResult:
    """Soft block matching of I_c against n_sub interlaced references.

    Args:
        ir: (B, 1, H, W) captured image I_c.
        refs: (n_sub, H, W + P) references I_o,i; column P + u holds camera column u, P = reference_padding(n_d, block).
            Reference i is rendered at disparity d_min + i / n_sub.
        d_min: smallest disparity, px.
        n_d: integer shifts searched (d_max - d_min + 1).
        block: odd block width w.
        beta: softargmax inverse temperature.
        min_zncc: validity threshold on the best ZNCC.
        eps: added to the variance product under the square root (flat blocks get cost 0, not NaN).
        band_rows: rows per band.
        window_px: width (std) of the local soft-argmax's Gaussian window around the located peak, px; 0 = all
            candidates alike (the paper's eq. as written). See soft_argmax. Default: the sensor file's.
        first_shift: search shifts first_shift .. first_shift + n_d - 1 (a z-buffer-restricted window, paper 3.1.1).
        search: optional (2,) int64 tensor (first shift, shifts) within 0 .. n_d - 1, in place of first_shift and
            n_d: an exported graph's window input (the volume's size then follows it at run time).
        span: optional (B, 1, H, W, 2) search span per pixel (candidate_spans): candidates outside it cost
            MASKED_COST there.
    Returns:
        MatchResult with (B, 1, H, W) disparity (px), peak ZNCC and validity.
    Raises:
        ShapeError: on bad shapes.
    """
    prep = prepare_match(ir, refs, d_min, n_d, block, first_shift)
    check_span(span, ir)
    ir_p, refs_p, mc, vc, first_col, cand = prep.ir_p, prep.refs_p, prep.mc, prep.vc, prep.first_col, prep.cand
    if search is not None:  # first_shift = 0 above: first_col is the full range's; move it to the window's
        n_full, n_sub = n_d, int(refs.shape[0])
        first_shift, n_d = search[0], search[1]
        first_col = first_col + n_full - first_shift - n_d  # see candidates: pad_left - r - first - (n_d - 1)
        k = torch.arange(n_d * n_sub, dtype=ir.dtype)
        cand = d_min + first_shift.to(ir.dtype) + (n_d * n_sub - 1 - k) / n_sub
    h, r = int(ir.shape[2]), block // 2
    beta_t = torch.as_tensor(beta, dtype=ir.dtype)

    disps, peaks = [], []
    for y0 in range(0, h, band_rows):
        y1 = min(h, y0 + band_rows)
        args = (
            ir_p[:, :, y0 : y1 + 2 * r],
            refs_p[:, y0 : y1 + 2 * r],
            mc[:, :, y0:y1],
            vc[:, :, y0:y1],
            prep.mo[:, y0:y1],
            prep.vo[:, y0:y1],
            cand,
            beta_t,
        )
        band_span = None if span is None else span[:, :, y0:y1]
        if torch.is_grad_enabled() and any(a.requires_grad for a in args):
            # Recompute the band's volume in backward instead of keeping it (memory stays at one band).
            d, p = checkpoint(_band_reduce, *args, first_col, n_d, block, eps, window_px, band_span,
                              use_reentrant=False)  # fmt: skip
        else:
            d, p = _band_reduce(*args, first_col, n_d, block, eps, window_px, band_span)
        disps.append(d)
        peaks.append(p)
    return finish_match(torch.cat(disps, dim=2), torch.cat(peaks, dim=2), block, min_zncc)
