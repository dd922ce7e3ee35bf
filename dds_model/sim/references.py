"""Sub-pixel refinement (paper 3.1.1): the n_sub reference images I_o,i, shifted by i / n_sub px.

I_o,i is the capture of a single flat surface parallel to the focal planes at z_i = f b / (d_min + i / n_sub), so it
shows the pattern at a global disparity of i / n_sub px relative to I_o,0. The references extend to the left of the
image by the largest shift plus half a block, so every candidate of every pixel has reference data.
"""

from __future__ import annotations

import torch
from torch import nn

from dds_model.config import SensorConfig
from dds_model.sim.capture import Capture, wall_intensity
from dds_model.sim.matching_torch import reference_padding


def check_search(d_min: int, n_d: int) -> None:
    """Raise ValueError unless the disparity search starts at >= 1 px (a reference at d = 0 lies at infinity) and
    has at least one shift."""
    if isinstance(d_min, bool) or not isinstance(d_min, int) or d_min < 1:
        raise ValueError(f"d_min: expected an int >= 1 (px), got {d_min!r}")
    if isinstance(n_d, bool) or not isinstance(n_d, int) or n_d < 1:
        raise ValueError(f"n_d: expected an int >= 1 (shifts), got {n_d!r}")


def reference_depths(cfg: SensorConfig, d_min: int) -> list[float]:
    """z_i = f b / (d_min + i / n_sub), i = 0 .. n_sub - 1, metres.

    Raises:
        ValueError: d_min < 1.
    """
    check_search(d_min, 1)
    return [cfg.focal_baseline / (d_min + i / cfg.n_sub) for i in range(cfg.n_sub)]


def render_references(cfg: SensorConfig, capture: Capture, d_min: int, n_d: int) -> torch.Tensor:
    """The n_sub references, noise-free, scaled to unit mean: (n_sub, H, W + P), P = reference_padding(n_d, w).

    Differentiable in the pattern (and eta_c, xi, although ZNCC does not see a global intensity scale).

    Raises:
        ValueError: d_min < 1 or n_d < 1.
    """
    check_search(d_min, n_d)
    pad = reference_padding(n_d, cfg.block_size_px)
    pattern = capture.pattern()
    refs = [
        wall_intensity(cfg, pattern, capture.pattern.focal_px, z, -pad, cfg.width_px + pad, capture.eta_c, capture.xi)
        for z in reference_depths(cfg, d_min)
    ]
    refs = torch.stack(refs)
    # ZNCC ignores a global scale; unit mean keeps the variance product well above the matcher's eps.
    return refs / refs.mean()


class References(nn.Module):
    """Renders the references once and caches them until a capture parameter changes (or gradients are needed)."""

    def __init__(self, cfg: SensorConfig, d_min: int, n_d: int):
        super().__init__()
        check_search(d_min, n_d)
        self.cfg, self.d_min, self.n_d = cfg, d_min, n_d
        self._cache: tuple | None = None

    def forward(self, capture: Capture) -> torch.Tensor:
        params = (capture.pattern.image, capture.eta_c, capture.xi)
        if torch.is_grad_enabled() and any(p.requires_grad for p in params):
            return render_references(self.cfg, capture, self.d_min, self.n_d)
        key = tuple((p.data_ptr(), p._version) for p in params)
        if self._cache is None or self._cache[0] != key:
            with torch.no_grad():
                self._cache = (key, render_references(self.cfg, capture, self.d_min, self.n_d))
        return self._cache[1]
