"""Slanted re-match: the pixels of steep surfaces matched again with blocks slanted along their local disparity plane.

A fronto-parallel w x w block compares the captured image with a reference block of one disparity. On a surface whose
disparity changes by g px per px, the block's two ends are g (w - 1) px of disparity apart (1.1 px for a wall at
1.5 m turned by 70 deg): the dots at its ends no longer line up, the ZNCC peak falls below the validity threshold on
most of such a wall, and where it stays above, the dots' layout pulls its position about (the paper's 4.1: the noise
"over-induced w.r.t. tilt", block skewing). The slope pass (recentre.py) removes the first-order pull; this pass removes
the cause, as the multi-pass matchers the paper points to do: each pixel of a steep neighbourhood is matched again
with the reference sampled along the neighbourhood's plane, d(u, v) = d_c + delta + g_x u + g_y v over the block's
offsets (u, v), for K candidates delta every 1 / n_sub px within CANDIDATE_RADIUS_PX of the plane's value d_c at the
pixel, then the first pass's local soft-argmax. The plane (d_c, g_x, g_y) is fitted to the valid neighbours over the
sensor's ``matching.slope_window_px`` (slope.local_plane, with differences between pixels a block apart: the first
pass's neighbouring blocks share most of their dots, which flattens the disparity between them and made central
differences 20 % short of a 60 deg plate's slope), so a steep wall's holes are matched too. With it the slope pass is
not run (on the gentle slopes it alone would touch, it changes the noise by 3 % at most).

PASSES passes: each later one refits the planes on the one before and re-matches where a window has gained valid
pixels (REFILLED): near the edge of a turned plate the first planes rest on few pixels; on a 60 deg plate the edge's
spread over rows is x2.7 .. 2.8 of Nguyen after one pass and x1.4 .. 1.5 after two (two noise seeds).

The references are the n_sub sub-pixel references interleaved into one row signal sampled every 1 / n_sub px of
disparity (``fine_reference``); a slanted sample lies between two of its samples and is interpolated linearly. All
candidates of one block offset share the interpolation weight (they are one sample apart), so a pixel's K costs cost
about as much as one.

Where it applies: a weight (``slant_weight``) that is 0 on gentle slopes (below ``STEEP[0]`` px / px nothing is
re-matched: the cost is paid on steep surfaces only) and rises to 1 at ``STEEP[1]``, times the plane's trust (enough
valid neighbours, one plane, not steeper than MAX_SLOPE). A pixel takes the slanted result in proportion to the weight
and where the slanted block correlates better than the one before; a hole takes it where its slanted peak passes the
validity threshold.

Two implementations of a pass: in torch (differentiable in the image, the references, beta and, through the plane,
the earlier disparities; what an ONNX export records, as one graph for any batch and any selection) and the C++
kernels of matching_kernels (fast_local_plane, fast_slant_pass: no gradients, the same result to float rounding), which
run when nothing needs gradients. With gradients on CPU, the torch pass takes its slanted costs from
matching_kernels.fused_slanted_costs (C++ forward and backward, equal to slanted_costs and its autograd to float
rounding), so autograd does not go through the costs' gathers.
"""

from __future__ import annotations

import torch

from dds_model.sim.matching_kernels import fast_slant_pass, fused_slanted_costs, kernels_apply
from dds_model.sim.matching_torch import LOCATE_BETA, border_mask, soft_argmax, standardise_image
from dds_model.sim.recentre import EDGE_SPREAD, GATE_SOFTNESS, MAX_SLOPE, local_plane, uses_kernels

# Candidates delta = -R .. R around the plane's disparity, every 1 / n_sub px.
CANDIDATE_RADIUS_PX = 1.0
# Re-matched where the steeper slope |g| exceeds STEEP[0] px / px (at 1.5 m and b = 7.5 cm: 31 deg), fully from
# STEEP[1] (50 deg); below, a fronto-parallel block is about as good (a wall at 1.5 m and 30 deg: x1.08 of Nguyen
# either way; from 0.02 the tabletop scene re-matches a sixth more pixels).
STEEP = (0.03, 0.06)
# Share of the plane's window that must be valid: none trusted below the first, fully from the second (a steep wall
# keeps a third of its pixels in the first pass).
FILLED = (0.15, 0.3)
# A pixel prefers the slanted match by sigmoid((slanted peak - fronto peak) / PREFER_SOFTNESS).
PREFER_SOFTNESS = 0.01
# Passes (see the module doc: a turned plate's edge needs the second).
PASSES = 2
# A later pass re-matches a pixel whose window's valid share has grown by more than REFILLED[0] since the pass before,
# fully from REFILLED[1]: near a turned plate's edge and on a 70 deg wall the first pass fills most of the holes, on
# the tabletop scene's gentler slopes a few scattered ones (from 0.02 the second pass costs about twice as much there).
REFILLED = (0.1, 0.2)


def fine_reference(refs: torch.Tensor) -> torch.Tensor:
    """The n_sub references (n_sub, H, W + P), reference i at disparity d_min + i / n_sub, as one signal per row
    sampled every 1 / n_sub px of disparity: (H, n_sub (W + P)), entry n_sub c + n_sub - 1 - i = refs[i, :, c].

    Column c of reference i shows the pattern of camera column c - P at disparity d_min + delta + i / n_sub when read
    at c = P + x - delta, so the entry's index falls by one per 1 / n_sub px of disparity (see ``slanted_costs``).
    """
    n_sub, h, w = refs.shape
    return refs.flip(0).permute(1, 2, 0).reshape(h, n_sub * w)


def candidate_offsets(n_sub: int, dtype=torch.float32) -> torch.Tensor:
    """(K,) the candidates' disparity offsets from the plane's value, px, descending (as the matcher's)."""
    k = round(CANDIDATE_RADIUS_PX * n_sub)
    return torch.arange(k, -k - 1, -1, dtype=dtype) / n_sub


def slant_weight(gx, gy, filled, spread):
    """How far each pixel is re-matched, 0 .. 1: steep enough, and a plane to slant along (see the module doc)."""
    steep = torch.maximum(gx.abs(), gy.abs())
    ramp = torch.clamp((steep - STEEP[0]) / (STEEP[1] - STEEP[0]), 0.0, 1.0)
    fill = torch.clamp((filled - FILLED[0]) / (FILLED[1] - FILLED[0]), 0.0, 1.0)
    one_plane = torch.sigmoid((EDGE_SPREAD**2 - spread) / (GATE_SOFTNESS[0] * EDGE_SPREAD**2))
    not_too_steep = torch.sigmoid((MAX_SLOPE - steep) / (GATE_SOFTNESS[1] * MAX_SLOPE))
    return ramp * fill * one_plane * not_too_steep


def slanted_costs(ir_s, fine, bs, ys, xs, d_c, gx, gy, block: int, n_sub: int, pad: int, d_min: float, eps: float):
    """ZNCC of each selected pixel's slanted block for every candidate: (N, K), candidates as candidate_offsets.

    Args:
        ir_s: (B, H, W) the standardised captured images; fine: (H, L) fine_reference's signal.
        bs, ys, xs: (N,) int64 image, row and column of each pixel, at least block // 2 from the image's edges.
        d_c, gx, gy: (N,) the plane at each pixel: disparity (px) and slopes (px / px).
        block: w; n_sub: references per px; pad: P, the references' left padding; d_min: reference 0's disparity.
    Returns:
        (costs (N, K), inside (N,) bool: every sample of every candidate lies within the references).
    """
    r = block // 2
    k_half = round(CANDIDATE_RADIUS_PX * n_sub)
    n_cand = 2 * k_half + 1
    length = int(fine.shape[-1])
    height, width = int(ir_s.shape[-2]), int(ir_s.shape[-1])
    flat, ir_flat = fine.reshape(-1), ir_s.reshape(-1)
    taps = torch.arange(n_cand + 1, device=fine.device)
    u = torch.arange(-r, r + 1, device=fine.device)  # a block row's offsets at once (one row's samples per step)
    s = ss = cross = si = sii = inside = None  # sums over the block, started by its first row
    for v in range(-r, r + 1):
        row = (ys + v)[:, None]
        # Fine index of the highest candidate (delta = +R): n (P + x + u - d(u, v) + d_min) + n - 1 - k_half.
        x = xs[:, None] + u
        pos = n_sub * (pad + x.to(ir_s.dtype) - d_c[:, None] - gx[:, None] * u - gy[:, None] * v + d_min)
        pos = pos + (n_sub - 1 - k_half)
        lo = torch.floor(pos.detach())
        frac = (pos - lo)[..., None]
        lo = lo.long()
        ok = ((lo >= 0) & (lo + n_cand < length)).all(dim=1)
        vals = flat[(row * length + lo.clamp(0, length - n_cand - 1))[..., None] + taps]  # (N, w, K + 1)
        sample = vals[..., :-1] * (1.0 - frac) + vals[..., 1:] * frac
        a = ir_flat[(bs[:, None] * height + row) * width + x]  # (N, w)
        parts = (sample.sum(1), (sample * sample).sum(1), (a[..., None] * sample).sum(1), a.sum(1), (a * a).sum(1))
        if s is None:
            (s, ss, cross, si, sii), inside = parts, ok
        else:
            s, ss, cross, si, sii = (t + p for t, p in zip((s, ss, cross, si, sii), parts, strict=True))
            inside = inside & ok
    norm = 1.0 / (block * block)
    mean_i, mean_r = (si * norm)[:, None], s * norm
    var_i = (sii * norm)[:, None] - mean_i * mean_i
    var_r = ss * norm - mean_r * mean_r
    cov = cross * norm - mean_i * mean_r
    return cov * torch.rsqrt(var_i.clamp_min(0) * var_r.clamp_min(0) + eps), inside


def rematch_slanted(ir, refs, disparity, valid, peak, d_min: float, block: int, window: int, beta, window_px: float,
                    min_zncc: float, eps: float):  # fmt: skip
    """The slanted re-match (see the module doc), PASSES passes: (disparity, peak), (B, 1, H, W) each, disparity 0
    where the result is below ``min_zncc``.

    Args:
        ir: (B, 1, H, W) captured image; refs: (n_sub, H, W + P) the references.
        disparity, valid, peak: the earlier passes' disparity (px, 0 where invalid), validity and best ZNCC.
        d_min: reference 0's disparity; block: w; window: the plane's window (odd); beta, window_px, min_zncc, eps:
            the matcher's.
    """
    fine = _fine(refs, ir.dtype)
    ir_s = standardise_image(ir)
    filled = None
    for _ in range(PASSES):
        disparity, peak, filled = _one_pass(ir_s, fine, refs.shape, disparity, valid, peak, d_min, block, window,
                                            beta, window_px, min_zncc, eps, filled)  # fmt: skip
        valid = peak >= min_zncc
    return disparity, peak


def _fine(refs: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """fine_reference of ``refs`` in ``dtype``; without gradients, the last one is kept (a pipeline passes the same
    cached references every frame; keyed by identity and version, the entry holds the tensor so its id is not
    reused)."""
    if torch.is_grad_enabled() and refs.requires_grad:
        return fine_reference(refs.to(dtype))
    key = (id(refs), refs._version, dtype)
    if _FINE_CACHE.get("key") != key:
        with torch.no_grad():
            _FINE_CACHE.update(key=key, refs=refs, fine=fine_reference(refs.detach().to(dtype)).contiguous())
    return _FINE_CACHE["fine"]


_FINE_CACHE: dict = {}


def pass_constants(d_min, eps, beta, window_px, min_zncc) -> list[float]:
    """The constants of one pass, in the order the C++ kernel reads them (csrc/passes.cpp, slant_pass)."""
    gauss = 0.5 / window_px**2 if window_px > 0 else 0.0
    return [float(d_min), float(eps), float(beta), gauss, LOCATE_BETA, float(min_zncc), *STEEP, *FILLED,
            EDGE_SPREAD**2, GATE_SOFTNESS[0], MAX_SLOPE, GATE_SOFTNESS[1], PREFER_SOFTNESS, *REFILLED]  # fmt: skip


def _candidates(gx, gy, filled, filled_before=None) -> torch.Tensor:
    """Where slant_weight (and a later pass's REFILLED ramp) can be non-zero: the only pixels a pass may change."""
    maybe = (torch.maximum(gx.abs(), gy.abs()) > STEEP[0]) & (filled > FILLED[0])
    if filled_before is not None:
        maybe = maybe & (filled - filled_before > REFILLED[0])
    return maybe


def _one_pass(ir_s, fine, refs_shape, disparity, valid, peak, d_min, block, window, beta, window_px, min_zncc, eps,
              filled_before=None):  # fmt: skip
    """One pass: (disparity, peak, the planes' filled share). With ``filled_before`` (the previous pass's), only the
    pixels whose window has gained valid pixels since are re-matched (REFILLED): elsewhere the plane is what it was.
    The C++ kernel (matching_kernels.fast_slant_pass) where nothing needs gradients; torch otherwise, over the whole
    batch at once (no Python branch on the data: what an ONNX export records runs any batch and any selection)."""
    n_sub = int(refs_shape[0])
    h, w = int(ir_s.shape[-2]), int(ir_s.shape[-1])
    pad = int(refs_shape[-1]) - w
    plane = local_plane(disparity, valid, window, lag=block // 2 + 1)
    gx, gy, d_c, filled, spread = plane
    n_cand = 2 * round(CANDIDATE_RADIUS_PX * n_sub) + 1
    grad_beta = torch.is_tensor(beta) and beta.requires_grad and torch.is_grad_enabled()
    if uses_kernels(ir_s, fine, disparity, peak, *plane) and not grad_beta:
        if not bool(_candidates(gx, gy, filled, filled_before).any()):  # nothing steep: the pass would change nothing
            return disparity, peak, filled
        consts = pass_constants(d_min, eps, beta, window_px, min_zncc)
        d_new, p_new = fast_slant_pass(ir_s, fine, plane, filled_before, disparity, valid, peak, block, n_sub, pad,
                                       n_cand, consts)  # fmt: skip
        return d_new, p_new, filled
    maybe = _candidates(gx, gy, filled, filled_before) & border_mask(gx.shape, block, gx.device)
    at = torch.nonzero(maybe.reshape(-1)).reshape(-1)  # flat (B, 1, H, W) indices
    pick = lambda t: t.reshape(-1)[at]  # noqa: E731
    bs, ys, xs = at // (h * w), (at // w) % h, at % w
    weight = slant_weight(pick(gx), pick(gy), pick(filled), pick(spread))
    if filled_before is not None:
        gained = pick(filled) - pick(filled_before)
        weight = weight * torch.clamp((gained - REFILLED[0]) / (REFILLED[1] - REFILLED[0]), 0.0, 1.0)
    plane_at = (pick(d_c), pick(gx), pick(gy))
    if kernels_apply(ir_s, fine):  # the costs' forward and backward in C++ (no (N, w, w, K) gathers in autograd)
        cost, inside = fused_slanted_costs(ir_s[:, 0], fine, bs, ys, xs, *plane_at, block, n_sub, pad, d_min, eps,
                                           n_cand)  # fmt: skip
    else:
        cost, inside = slanted_costs(ir_s[:, 0], fine, bs, ys, xs, *plane_at, block, n_sub, pad, d_min, eps)
    cost = torch.where(inside[:, None], cost, torch.full_like(cost, -1.0))
    top = cost.amax(dim=1)
    offsets = candidate_offsets(n_sub, ir_s.dtype)
    found = soft_argmax(cost.t()[None, :, None], offsets, beta, window_px, top.view(1, 1, 1, -1)).reshape(-1)
    found = found + pick(d_c)
    p_old, d_old, was_valid = pick(peak), pick(disparity), pick(valid)
    take = weight * torch.sigmoid((top - p_old) / PREFER_SOFTNESS)
    d_new = torch.where(was_valid, d_old + take * (found - d_old), found)
    p_new = p_old + take * (top - p_old)
    d_new = torch.where(p_new >= min_zncc, d_new, torch.zeros_like(d_new))
    d_out = disparity.reshape(-1).index_put((at,), d_new).view_as(disparity)
    p_out = peak.reshape(-1).index_put((at,), p_new).view_as(peak)
    return d_out, p_out, filled
