"""``ambient_ir``: ambient infrared (sunlight, lamps) adds light the pattern does not carry; the camera's exposure
keeps the total in range, so the pattern's contrast against the sensor's fixed noise falls:
I' = (I + level * mean(I)) / (1 + level), mean over the frame. ZNCC ignores the offset, so what the depth sees is a
signal-to-noise ratio lower by 1 + level: more holes and noise where the pattern is dim (far, dark, grazing), unlike
``ir_noise``'s speckle, which scales with the pattern itself.

Stage ``ir``, after the optics (``pattern_blur``) and before the sensor noise.
"""

from __future__ import annotations

import torch

from dds_model.sim.extensions.base import Extension, StageContext, register


@register
class AmbientIR(Extension):
    name = "ambient_ir"
    stage = "ir"
    explains = ("holes", "spread")
    order = 1

    def forward(self, ir: torch.Tensor, valid, ctx: StageContext) -> torch.Tensor:
        """(B, 1, H, W) noise-free IR -> the same image with ambient light, exposure-normalised."""
        level = self.value("level").to(ir.dtype)
        mean = ir.mean(dim=(-2, -1), keepdim=True)
        return (ir + level * mean) / (1.0 + level)
