"""The soft block matcher as a module: holds beta and runs the fused kernels (matching_kernels) where they apply, the
torch reference (matching) otherwise. Its own file so that the two implementations do not import each other.
"""

from __future__ import annotations

import torch
from torch import nn

from dds_model.config import MatchingConfig
from dds_model.sim.matching_kernels import fast_soft_block_match, kernels_apply
from dds_model.sim.matching_torch import MatchResult, soft_block_match


class SoftBlockMatcher(nn.Module):
    """Holds beta (the softargmax inverse temperature) as a parameter and calls soft_block_match.

    On CPU and outside an ONNX export it runs the fused kernels of matching_kernels instead: the same result (peak and
    validity exactly, the disparity to float rounding) and, with gradients, the same gradients (to rounding), many
    times faster and without storing the cost volume; where the kernels cannot be built (no C++ compiler) it warns
    once and falls back. ``fast = False`` (attribute) always runs the torch reference.

    Args:
        d_min: smallest disparity, px. n_d: shifts. block: w. beta: initial beta. min_zncc, eps, band_rows,
        window_px: see soft_block_match.
    """

    def __init__(
        self,
        d_min: int,
        n_d: int,
        block: int,
        beta: float,
        min_zncc=0.6,
        eps=1e-10,
        band_rows=48,
        window_px=MatchingConfig.window_px,
    ):
        super().__init__()
        self.d_min, self.n_d, self.block, self.window_px = d_min, n_d, block, window_px
        self.min_zncc, self.eps, self.band_rows = min_zncc, eps, band_rows
        self.beta = nn.Parameter(torch.tensor(float(beta)))
        self.fast = True

    def uses_fast_path(self, ir: torch.Tensor, refs: torch.Tensor) -> bool:
        """Whether forward would run the fused kernels for these inputs (CPU, float32 / float64, not exporting)."""
        return self.fast and kernels_apply(ir)

    def forward(self, ir: torch.Tensor, refs: torch.Tensor, window=None, span=None) -> MatchResult:
        """Match ``ir`` (B, 1, H, W) against ``refs``; ``window`` = (first shift, shifts) restricts the search, and
        ``span`` (B, 1, H, W, 2) px (matching_torch.candidate_spans) each pixel's within it.

        ``window`` as a (2,) int64 tensor (an exported graph's input) runs the torch reference with the window's size
        read at run time (see soft_block_match's ``search``).
        """
        if isinstance(window, torch.Tensor):
            return soft_block_match(ir, refs, self.d_min, self.n_d, self.block, self.beta, self.min_zncc, self.eps,
                                    self.band_rows, 0, self.window_px, search=window, span=span)  # fmt: skip
        first, n = window if window is not None else (0, self.n_d)
        head = (ir, refs, self.d_min, n, self.block, self.beta, self.min_zncc, self.eps)
        if isinstance(ir, torch.Tensor) and isinstance(refs, torch.Tensor) and self.uses_fast_path(ir, refs):
            return fast_soft_block_match(*head, first, self.window_px, span=span)
        return soft_block_match(*head, self.band_rows, first, self.window_px, span=span)
