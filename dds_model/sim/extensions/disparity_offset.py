"""``disparity_offset``: the reference pattern was recorded at a wrong distance, so every disparity is off by a
constant: d' = d + offset_px, and z' = f b / (f b / z + offset_px) ~ z - offset_px z^2 / (f b): the depth error grows
like z^2.

Stage ``disparity``.
"""

from __future__ import annotations

import torch

from dds_model.sim.extensions.base import Extension, StageContext, register


@register
class DisparityOffset(Extension):
    name = "disparity_offset"
    stage = "disparity"
    explains = ("depth_m", "mean")

    def forward(self, disparity: torch.Tensor, valid: torch.Tensor, ctx: StageContext) -> torch.Tensor:
        """(B, 1, H, W) disparity, px -> disparity + offset_px on valid pixels."""
        return torch.where(valid, disparity + self.value("offset_px"), disparity)
