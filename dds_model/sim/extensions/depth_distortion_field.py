"""``depth_distortion_field``: a smooth per-pixel depth multiplier, z' = m(u, v) z, as a PrimeSense device shows.

A real PrimeSense / Kinect V1 depth image is off by a factor that varies smoothly across the image (a few tenths of a
per cent at the centre, percents towards the corners): Teichman et al. (CLAMS) and Choi, Zhou and Koltun calibrated
it per 8 x 6 px cell (Redwood's table, Choi et al. 2015; undistort with z_u = z / f). Here the multiplier is held
on a coarse grid of ``GRID_ROWS`` x ``GRID_COLS`` knots spanning the image, corner knots on the corner pixels, and
bilinearly upsampled to every pixel, so it is smooth, has few parameters and a fit cannot follow the noise. (The
table also varies with depth; a single field is its value at the depths of one capture.)

The knots are the block's parameters ``m_R_C`` (row R, column C, 1.0 = no change), each fitted in a linear
coordinate of 1 % per unit. Stage ``depth``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from dds_model.config.extensions import GRID_COLS, GRID_ROWS, KNOTS
from dds_model.sim.extensions.base import Extension, StageContext, register

__all__ = ["GRID_COLS", "GRID_ROWS", "KNOTS", "DepthDistortionField"]


@register
class DepthDistortionField(Extension):
    name = "depth_distortion_field"
    stage = "depth"
    explains = ("row", "column", "radius")
    whole_image = True  # the knots span the image: ``dds diagnose`` fits it on whole frames, not on bands of rows

    def grid(self) -> torch.Tensor:
        """(1, 1, GRID_ROWS, GRID_COLS) the multiplier at the knots."""
        return torch.stack([self.value(k) for k in KNOTS]).view(1, 1, GRID_ROWS, GRID_COLS)

    def field(self, like: torch.Tensor) -> torch.Tensor:
        """(1, 1, H, W) the multiplier at every pixel (bilinear between knots; corner knots on corner pixels)."""
        grid = self.grid().to(like.dtype)
        return F.interpolate(grid, size=like.shape[-2:], mode="bilinear", align_corners=True)

    def forward(self, depth: torch.Tensor, valid: torch.Tensor, ctx: StageContext) -> torch.Tensor:
        """(B, 1, H, W) depth, m -> m(u, v) x depth (invalid pixels untouched)."""
        return torch.where(valid, depth * self.field(depth), depth)
