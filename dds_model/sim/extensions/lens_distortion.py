"""``lens_distortion``: uncorrected radial distortion (k1, k2) of the IR camera.

The camera sees a scene point at the distorted position u + du, du = (u - cx) (k1 r^2 + k2 r^4), r^2 = x_n^2 + y_n^2
(normalised coordinates), while the device's reference pattern was recorded through the same optics on a flat wall
and its depth is computed for the undistorted pixel. To first order the horizontal displacement becomes a disparity
error: the spot seen at pixel u belongs to the reference at (u - du) + d, so d' = d - du. (The vertical displacement
only lowers the block correlation slightly and is not modelled.) The error is odd in the column and grows with the
radius, unlike a depth scale or a disparity offset.

Stage ``disparity``.
"""

from __future__ import annotations

import torch

from dds_model.sim.extensions.base import Extension, StageContext, pixel_grid, register


@register
class LensDistortion(Extension):
    name = "lens_distortion"
    stage = "disparity"
    explains = ("radius", "column")

    def shift_px(self, like: torch.Tensor) -> torch.Tensor:
        """(1, 1, H, W) horizontal displacement du of every pixel, px."""
        x, y = pixel_grid(self.sensor, like)
        r2 = x * x + y * y
        return x * self.sensor.fx_px * (self.value("k1") * r2 + self.value("k2") * r2 * r2)

    def forward(self, disparity: torch.Tensor, valid: torch.Tensor, ctx: StageContext) -> torch.Tensor:
        """(B, 1, H, W) disparity, px -> d - du on valid pixels."""
        return torch.where(valid, disparity - self.shift_px(disparity), disparity)
