"""``temporal_drift``: the depth scale drifts with the time since the device started (thermal drift of the
projector and camera): z' = z (1 + rate_per_min * t / 60 s), t from the capture's first stamp.

Stage ``depth``; needs the frames' times (``StageContext.time_s``; 0 when a frame has none, e.g. the ONNX graph).
"""

from __future__ import annotations

import torch

from dds_model.sim.extensions.base import Extension, StageContext, register

SECONDS_PER_MINUTE = 60.0


@register
class TemporalDrift(Extension):
    name = "temporal_drift"
    stage = "depth"
    explains = ("time_s",)

    def forward(self, depth: torch.Tensor, valid: torch.Tensor, ctx: StageContext) -> torch.Tensor:
        """(B, 1, H, W) depth, m, of frames at ``ctx.time_s`` (B,) -> drifted depth."""
        if ctx.time_s is None:
            return depth
        t_min = ctx.time_s.to(depth.dtype).view(-1, 1, 1, 1) / SECONDS_PER_MINUTE
        return torch.where(valid, depth * (1.0 + self.value("rate_per_min") * t_min), depth)
