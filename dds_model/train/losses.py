"""Training losses (paper A.1): Huber + Sobel-gradient loss on depth, and a differentiable validity term.

Comparing a noisy simulation with a noisy measurement pixel by pixel rewards a simulation with *less* noise than the
device: E|x - y| over independent noise grows with the simulation's noise, so a plain Huber loss drives sigma_n to 0.
The depth and gradient terms are therefore written as *kernel scores* (Gneiting and Raftery 2007): with two simulated
samples x1, x2 of the same frame (independent noise),

    S = 0.5 * (rho(x1 - y) + rho(x2 - y)) - 0.5 * rho(x1 - x2),

whose expectation is smallest when the simulation's per-pixel distribution equals the device's, not when its noise is
zero. rho is the pseudo-Huber function delta^2 (sqrt(1 + (e / delta)^2) - 1): quadratic below delta, linear above (the
Huber loss the paper uses, in the smooth form that keeps the score proper). With one sample the terms fall back to the
paper's plain Huber and gradient losses.

Validity: the hard mask (best ZNCC >= min_zncc, not shadowed, inside the border) has no gradient. Its soft form is
p = sigmoid((peak - min_zncc) / t) * (1 - shadow) per pixel, and the term compares the share of valid pixels per
``tile`` x ``tile`` tile with the measured share V: with two samples, (P1 - V)(P2 - V), an unbiased estimate of
(E[P] - V)^2 (the squared error minus the simulation's own variance), so holes are matched in number and place
without rewarding a noise-free simulation either. p enters straight-through: its value is the hard mask (the share
the device's rule gives), its gradient the soft mask's, because the soft share alone reads low and a fit would make
up the difference with a wrong parameter.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F

from dds_model.sim.matching_torch import border_mask
from dds_model.sim.scores import soft_validity, two_sample_score

# Sobel kernels scaled by 1/8, so they give the depth difference per pixel (m / px) on a plane.
SOBEL_X = torch.tensor([[-1.0, 0.0, 1.0], [-2.0, 0.0, 2.0], [-1.0, 0.0, 1.0]]) / 8.0
# Added to a variance (m^2) under the square root so a band of equal values has a finite gradient (1e-6 mm std).
BAND_STD_EPS = 1e-18


@dataclass(frozen=True)
class LossConfig:
    """Weights and scales of the training loss (stored in a checkpoint's meta)."""

    huber_delta_m: float = 0.02  # pseudo-Huber delta of the depth term, metres (quadratic below, linear above)
    grad_delta_m: float = 0.01  # pseudo-Huber delta of the Sobel-gradient term, metres per pixel
    w_depth: float = 1.0  # weight of the depth term (dimensionless: rho / delta^2)
    w_grad: float = 1.0  # weight of the Sobel-gradient term
    w_valid: float = 10.0  # weight of the validity term (squared shares are small: 0.01 for a 10 % mismatch)
    valid_temperature: float = 0.05  # t of sigmoid((peak - min_zncc) / t), ZNCC units
    valid_tile_px: int = 4  # the validity share is compared per tile x tile pixels

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class LossTerms:
    """One evaluation of the loss. Tensors are 0-d; ``total`` carries the gradient."""

    total: torch.Tensor
    depth: torch.Tensor
    grad: torch.Tensor
    valid: torch.Tensor
    rmse_m: float  # RMS depth difference, first sample vs measured, on pixels valid in both (NaN if none)
    valid_share_sim: float  # share of valid pixels, simulated (hard mask, first sample)
    valid_share_meas: float  # share of valid pixels, measured

    def as_floats(self) -> dict[str, float]:
        return {
            "loss": float(self.total.detach()),
            "depth": float(self.depth),
            "grad": float(self.grad),
            "valid": float(self.valid),
            "rmse_mm": self.rmse_m * 1000.0,
            "valid_sim": self.valid_share_sim,
            "valid_meas": self.valid_share_meas,
        }


def pseudo_huber(e: torch.Tensor, delta: float) -> torch.Tensor:
    """rho(e) / delta^2 = sqrt(1 + (e / delta)^2) - 1: e^2 / (2 delta^2) for small e, |e| / delta for large e."""
    return torch.sqrt(1.0 + (e / delta) ** 2) - 1.0


def sobel(depth: torch.Tensor) -> torch.Tensor:
    """Sobel pseudo-gradients of (B, 1, H, W) depth: (B, 2, H, W) (d/du, d/dv), metres per pixel; edges replicated."""
    kx = SOBEL_X.to(depth.dtype)
    k = torch.stack([kx, kx.T])[:, None]
    return F.conv2d(F.pad(depth, (1, 1, 1, 1), mode="replicate"), k)


def erode(mask: torch.Tensor) -> torch.Tensor:
    """Pixels whose whole 3 x 3 neighbourhood is in ``mask`` ((B, 1, H, W) bool), so Sobel never reads a hole."""
    return -F.max_pool2d(-mask.to(torch.float32), 3, stride=1, padding=1) > 0.5


def _masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of x over mask per frame (dims 1..), then over frames that have any pixel; 0 when none has."""
    m = mask.to(x.dtype).expand_as(x)
    count = m.flatten(1).sum(1)
    per = (x * m).flatten(1).sum(1) / count.clamp_min(1.0)
    has = count > 0
    return per[has].mean() if bool(has.any()) else x.sum() * 0.0


def kernel_score(x1, x2, y, mask, delta: float) -> torch.Tensor:
    """Pseudo-Huber kernel score of samples x1 (and x2, or None) against y over ``mask``; all (B, C, H, W)."""
    if x2 is None:
        return _masked_mean(pseudo_huber(x1 - y, delta), mask)
    return _masked_mean(two_sample_score(x1, x2, y, lambda e: pseudo_huber(e, delta)), mask)


def validity_term(p1, p2, measured_valid: torch.Tensor, tile: int) -> torch.Tensor:
    """Squared error of the valid share per tile: (P1 - V)(P2 - V), or (P1 - V)^2 with one sample (p2 None)."""
    pool = lambda x: F.avg_pool2d(x, tile, stride=tile, ceil_mode=True)  # noqa: E731
    v = pool(measured_valid.to(p1.dtype))
    a = pool(p1) - v
    b = a if p2 is None else pool(p2) - v
    return (a * b).mean()


def frame_losses(
    depth: torch.Tensor,
    valid: torch.Tensor,
    peak: torch.Tensor,
    shadow: torch.Tensor,
    measured: torch.Tensor,
    samples: int,
    min_zncc: float,
    block: int,
    cfg: LossConfig,
) -> LossTerms:
    """The training loss of a batch of frames.

    Args:
        depth: (S * F, 1, H, W) simulated depth, metres, 0 invalid; sample s of frame f at index s * F + f.
        valid: (S * F, 1, H, W) bool, the simulation's hard validity.
        peak: (S * F, 1, H, W) best ZNCC.
        shadow: (S * F, 1, H, W) soft shadow probability.
        measured: (F, 1, H, W) measured depth, metres, 0 invalid.
        samples: S, 1 or 2 simulated samples per frame.
        min_zncc: the matcher's validity threshold.
        block: the block width w (border of the valid region).
        cfg: weights and scales.
    Returns:
        LossTerms.
    """
    n = measured.shape[0]
    if depth.shape[0] != samples * n or samples not in (1, 2):
        raise ValueError(f"expected {samples} x {n} simulated frames, got {depth.shape[0]}")
    y_valid = measured > 0
    x1, v1 = depth[:n], valid[:n]
    x2, v2 = (depth[n:], valid[n:]) if samples == 2 else (None, v1)
    both = y_valid & v1 & v2
    d_term = kernel_score(x1, x2, measured, both, cfg.huber_delta_m)
    g1, gy = sobel(x1), sobel(measured)
    g2 = sobel(x2) if x2 is not None else None
    g_term = kernel_score(g1, g2, gy, erode(both), cfg.grad_delta_m)
    inside = border_mask(depth.shape, block)
    soft = soft_validity(peak, shadow, min_zncc, cfg.valid_temperature, inside)
    # Straight-through: the value is the hard mask (so the share compared is the device's rule, unbiased), the
    # gradient is the soft mask's. The soft share alone runs below the hard one (a peak of 0.7 counts 0.88, not 1),
    # and a fit would buy the difference back with a wrong parameter (xi too large, the SNR too high).
    p = valid.to(soft.dtype) + soft - soft.detach()
    # The simulation is never valid within block // 2 of the edge; a device may be, so the border is left out.
    v_term = validity_term(p[:n], p[n:] if samples == 2 else None, y_valid & inside, cfg.valid_tile_px)
    total = cfg.w_depth * d_term + cfg.w_grad * g_term + cfg.w_valid * v_term
    with torch.no_grad():
        first = y_valid & v1
        diff = (x1 - measured)[first]
        rmse = float(diff.pow(2).mean().sqrt()) if diff.numel() else math.nan
        share_sim = float(v1[inside.expand_as(v1)].float().mean())
        share_meas = float(y_valid[inside.expand_as(y_valid)].float().mean())
    return LossTerms(total, d_term.detach(), g_term.detach(), v_term.detach(), rmse, share_sim, share_meas)


def band_std(residual: torch.Tensor, band: torch.Tensor, n_bands: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Standard deviation of ``residual`` per band, differentiable; entries whose band is outside 0 .. n_bands - 1
    are ignored.

    Args:
        residual: (N,) values (e.g. depth - plane depth, metres).
        band: (N,) int64 band index of each value.
        n_bands: number of bands.
    Returns:
        (std, count), each (n_bands,); std is 0 where a band has fewer than 2 values.
    """
    keep = (band >= 0) & (band < n_bands)
    r, b = residual[keep], band[keep]
    count = torch.zeros(n_bands, dtype=r.dtype).index_add(0, b, torch.ones_like(r))
    s1 = torch.zeros(n_bands, dtype=r.dtype).index_add(0, b, r)
    mean = s1 / count.clamp_min(1.0)
    # Two passes (centred squares) so that float32 loses nothing on a large mean.
    s2 = torch.zeros(n_bands, dtype=r.dtype).index_add(0, b, (r - mean[b]) ** 2)
    var = s2 / (count - 1.0).clamp_min(1.0)
    std = torch.where(count >= 2, torch.sqrt(var + BAND_STD_EPS), torch.zeros_like(var))
    return std, count.to(torch.int64)
