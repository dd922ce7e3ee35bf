"""``pattern_blur``: the IR camera is out of focus: the captured pattern is blurred by a Gaussian of ``sigma_px``
before the sensor's noise (the device's reference was recorded in focus). Blur lowers the block correlation: more
holes and more depth noise, at every depth alike.

Stage ``ir``, first (optics).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from dds_model.sim.extensions.base import Extension, StageContext, register

KERNEL_RADIUS_PX = 4  # fixed support, so sigma stays differentiable; covers sigma up to ~1.3 px to 3 sigma


@register
class PatternBlur(Extension):
    name = "pattern_blur"
    stage = "ir"
    explains = ("holes", "spread")
    order = 0

    def kernel(self, dtype: torch.dtype) -> torch.Tensor:
        """(2R+1,) normalised Gaussian taps."""
        x = torch.arange(-KERNEL_RADIUS_PX, KERNEL_RADIUS_PX + 1, dtype=dtype)
        g = torch.exp(-0.5 * (x / self.value("sigma_px").to(dtype)) ** 2)
        return g / g.sum()

    def forward(self, ir: torch.Tensor, valid, ctx: StageContext) -> torch.Tensor:
        """(B, 1, H, W) noise-free IR -> blurred IR (separable, replicated border)."""
        g = self.kernel(ir.dtype)
        r = KERNEL_RADIUS_PX
        x = F.pad(ir, (r, r, r, r), mode="replicate")
        x = F.conv2d(x, g.view(1, 1, 1, -1))
        return F.conv2d(x, g.view(1, 1, -1, 1))
