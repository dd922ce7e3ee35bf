"""Second matching pass: re-centre each block's disparity on the local disparity slope (paper 4.1's "block skewing").

A block matcher with a fronto-parallel window measures, on a slanted surface, the disparity of the block's texture
centroid rather than of its centre: to first order the ZNCC peak of a block whose true disparity varies as
d(q) = d(p) + g . (q - p) sits at sum_q w(q) d(q) / sum_q w(q), with w(q) the squared x gradient of the image (the
Lucas-Kanade weights of a shift along the epipolar lines). That is d(p) + g . c(p), c(p) the block's weighted centroid
offset. With a few dots per block, |c| is about 0.8 px at random, so a wall tilted by 60 deg at 1.5 m gets about 4 mm
of extra spread that a fronto-parallel wall does not have (the paper's "noise slightly over-induced w.r.t. tilt
angle"; Nguyen 2012's device stays flat to about 60 deg).

The pass removes it as the multi-pass matchers the paper cites do: estimate the first pass's disparity slope over a
``window`` x ``window`` neighbourhood (the mean of its central differences between valid neighbours), and subtract
g . c(p). Where the neighbourhood holds a depth edge (its differences spread by more than ``EDGE_SPREAD``), is mostly
holes, or is steeper than ``MAX_SLOPE`` (than any surface the chip keeps), nothing is changed (smoothly: see
local_slope). Every operation is a window mean (the matcher's ``box_mean``) or elementwise, so the pass is
differentiable and exports to ONNX with the matcher.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from dds_model.sim.matching_kernels import fast_local_plane, kernels_apply, window_means_with_grad
from dds_model.sim.matching_torch import box_mean

# A neighbourhood whose central differences spread by more than this (RMS, px / px) about their mean holds a depth
# edge: a step of more than about 1.2 px (on a wall the disparity noise makes them spread by 0.02 .. 0.05).
EDGE_SPREAD = 0.15
# |slope| above this (px of disparity per px) is left alone: at 1.5 m and b = 7.5 cm, 0.2 is a surface at 76 deg.
MAX_SLOPE = 0.2
# The gates are smooth: a sigmoid whose width is this share of its threshold (EDGE_SPREAD^2, MAX_SLOPE).
GATE_SOFTNESS = (0.1, 0.05)
# Share of a window's pixels that must be valid: none trusted below the first, fully from the second.
FILLED = (0.4, 0.6)
# Added to a block's mean gradient energy (in units of the image's variance): a textureless block has no centroid shift.
_TINY = 1e-6


def _window_means(x: torch.Tensor, size: int) -> torch.Tensor:
    """Means over the size x size window centred on each pixel (zero outside), (B, C, H, W): the matcher's box_mean
    of the zero-padded image. The pass only takes ratios of sums over one window, so means serve as well. On CPU the
    C++ kernel computes them (matching_kernels.fast_window_means: the same to float rounding), with gradients through
    matching_kernels.window_means_with_grad."""
    if kernels_apply(x):  # the kernel, forward and (the mean is its own adjoint) backward
        return window_means_with_grad(x, size)
    r = size // 2
    return box_mean(F.pad(x, (r, r, r, r)), size)


def uses_kernels(*tensors: torch.Tensor) -> bool:
    """Whether the passes run their C++ kernels on these inputs (forward only): nothing needs gradients, and
    matching_kernels.kernels_apply (not exporting, CPU float32 / float64, the kernels build here)."""
    if torch.is_grad_enabled() and any(t.requires_grad for t in tensors):
        return False
    return kernels_apply(*tensors)


def block_centroid(ir: torch.Tensor, block: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(c_x, c_y): each block's centroid offset (px) under the weights w = (dI/dx)^2, (B, 1, H, W) each.

    sum w u = sum w j - j_c sum w (j the column index, j_c the block's): the cancellation costs about log2(image
    width / block) bits of float32, far below the offsets' resolution."""
    ir = ir / ir.detach().std().clamp_min(1e-12)  # scale-free: the weights' units cancel, _TINY is relative
    gx = F.pad(ir[..., :, 2:] - ir[..., :, :-2], (1, 1)) * 0.5
    w = gx * gx
    h, width = w.shape[-2:]
    j = torch.arange(width, dtype=w.dtype, device=w.device).view(1, 1, 1, width)
    i = torch.arange(h, dtype=w.dtype, device=w.device).view(1, 1, h, 1)
    total, sj, si = _window_means(torch.cat([w, w * j, w * i], dim=1), block).split(1, dim=1)
    return (sj - j * total) / (total + _TINY), (si - i * total) / (total + _TINY)


def local_plane(disparity: torch.Tensor, valid: torch.Tensor, window: int, centre: bool = True, lag: int = 1):
    """The plane of each window's valid disparities: (g_x, g_y, d_c, filled, spread), each (B, 1, H, W).

    g_x, g_y: the slopes, px / px, the means of the differences (d(q + lag) - d(q - lag)) / (2 lag) between valid
    pixels ``lag`` on either side (central differences for lag 1); d_c: the plane's disparity at the window's centre
    (the valid pixels' mean moved along the slopes from their centroid); filled: the share of valid pixels; spread:
    the larger of the two differences' variances about their means (a depth edge makes a few large ones). d_c is None
    with ``centre`` False (three window sums fewer). Without gradients on CPU the C++ kernel computes it
    (matching_kernels.fast_local_plane: the same to float rounding).
    """
    if uses_kernels(disparity):
        return fast_local_plane(disparity, valid, window, centre, lag)
    m = valid.to(disparity.dtype)
    d = torch.where(valid, disparity, torch.zeros_like(disparity))
    pairs, diffs = [], []
    for dim in (3, 2):  # x then y
        n, k = d.shape[dim], lag
        both = m.narrow(dim, 0, n - 2 * k) * m.narrow(dim, 2 * k, n - 2 * k)
        diff = (d.narrow(dim, 2 * k, n - 2 * k) - d.narrow(dim, 0, n - 2 * k)) * (0.5 / k) * both
        pad = (k, k, 0, 0) if dim == 3 else (0, 0, k, k)
        pairs.append(F.pad(both, pad))
        diffs.append(F.pad(diff, pad))
    h, width = d.shape[-2:]
    # Indices from the image's centre: the centroid offsets below are differences of them, kept small for float32.
    j = (torch.arange(width, dtype=d.dtype, device=d.device) - (width - 1) / 2).view(1, 1, 1, width)
    i = (torch.arange(h, dtype=d.dtype, device=d.device) - (h - 1) / 2).view(1, 1, h, 1)
    stacked = [m, *pairs, *diffs, diffs[0] * diffs[0], diffs[1] * diffs[1]]
    if centre:
        stacked += [d, m * j, m * i]
    means = _window_means(torch.cat(stacked, dim=1), window).split(1, dim=1)
    filled, nx, ny, sx, sy, qx, qy = means[:7]
    at_least_one = 1.0 / (window * window)  # a window's mean of a count of one
    nx, ny = nx.clamp_min(at_least_one), ny.clamp_min(at_least_one)
    gx, gy = sx / nx, sy / ny
    spread = torch.maximum(qx / nx - gx * gx, qy / ny - gy * gy)
    d_c = None
    if centre:
        sd, sj, si = means[7:]
        n = filled.clamp_min(at_least_one)
        d_c = sd / n + gx * (j - sj / n) + gy * (i - si / n)
    return gx, gy, d_c, filled, spread


def local_slope(disparity: torch.Tensor, valid: torch.Tensor, window: int):
    """The disparity's slope over each window: the mean of its central differences between valid neighbours.

    Returns (g_x, g_y, trust): slopes (px / px) and how far they are trusted, 0 .. 1: enough valid pixels, one plane
    (the differences' RMS spread about their mean within EDGE_SPREAD: a depth edge makes a few large ones), not
    steeper than MAX_SLOPE. ``trust`` is smooth in the disparities, so a float rounding difference (another runtime,
    another thread count) moves the output by as little.
    """
    gx, gy, _, filled, spread = local_plane(disparity, valid, window, centre=False)
    trust = torch.clamp((filled - FILLED[0]) / (FILLED[1] - FILLED[0]), 0.0, 1.0)
    trust = trust * torch.sigmoid((EDGE_SPREAD**2 - spread) / (GATE_SOFTNESS[0] * EDGE_SPREAD**2))
    steep = torch.maximum(gx.abs(), gy.abs())
    return gx, gy, trust * torch.sigmoid((MAX_SLOPE - steep) / (GATE_SOFTNESS[1] * MAX_SLOPE))


def recentre_on_slope(ir: torch.Tensor, disparity: torch.Tensor, valid: torch.Tensor, block: int, window: int):
    """The first pass's disparity (px, (B, 1, H, W)) re-centred on the local slope: d - trust g . c.

    Args:
        ir: the captured IR image the blocks were matched on, (B, 1, H, W).
        disparity: the first pass's disparity, px; valid: bool, where it matched.
        block: the matching window w (odd); window: the slope fit's window (odd, > block).
    """
    cx, cy = block_centroid(ir, block)
    gx, gy, trust = local_slope(disparity, valid, window)
    shift = torch.where(valid, trust * (gx * cx + gy * cy), torch.zeros_like(disparity))
    return disparity - shift
