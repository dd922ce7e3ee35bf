"""``depth_scale``: the device's f * b is miscalibrated, so every depth is off by the same factor: z' = scale * z.

Stage ``depth``. The error grows like z (a disparity offset's grows like z^2, see ``disparity_offset``).
"""

from __future__ import annotations

import torch

from dds_model.sim.extensions.base import Extension, StageContext, register


@register
class DepthScale(Extension):
    name = "depth_scale"
    stage = "depth"
    explains = ("depth_m", "mean")

    def forward(self, depth: torch.Tensor, valid: torch.Tensor, ctx: StageContext) -> torch.Tensor:
        """(B, 1, H, W) depth, m -> scale * depth (invalid pixels untouched)."""
        return torch.where(valid, depth * self.value("scale"), depth)
