"""Scores of simulated depth against measured depth that training and the diagnosis both use: the two-sample
kernel score (a proper score of a simulated distribution) and the soft validity of a match (so that a loss has a
gradient where the hard validity rule flips). Below both ``train`` and ``diagnosis``, beside the stages they score.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from dds_model.base.errors import check_image

__all__ = ["soft_validity", "two_sample_score"]


def two_sample_score(x1: torch.Tensor, x2: torch.Tensor, y: torch.Tensor, rho: Callable) -> torch.Tensor:
    """Per-element kernel score 0.5 (rho(x1 - y) + rho(x2 - y)) - 0.5 rho(x1 - x2) of two independent samples x1, x2
    of a distribution against the observation y (Gneiting and Raftery 2007): an unbiased estimate of
    E rho(X - y) - 0.5 E rho(X - X'), proper for a conditionally negative definite rho (|e| gives the CRPS).
    Shapes broadcast; the result has their common shape."""
    return 0.5 * (rho(x1 - y) + rho(x2 - y)) - 0.5 * rho(x1 - x2)


def soft_validity(peak: torch.Tensor, shadow: torch.Tensor, min_zncc: float, temperature: float, inside):
    """Differentiable validity p = sigmoid((peak - min_zncc) / t) * (1 - shadow) * inside, (B, 1, H, W) in 0..1.

    It is 0.5 where the hard rule flips (peak = min_zncc, or shadow = 0.5), so it follows ``SimResult.valid``.
    """
    check_image("peak", peak)
    return torch.sigmoid((peak - min_zncc) / temperature) * (1.0 - shadow) * inside.to(peak.dtype)
