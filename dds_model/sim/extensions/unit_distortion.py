"""``unit_distortion``: one unit's smooth disparity error, d' = d + sigma_px F(u, v) (on in the Kinect preset).

Every PrimeSense / Kinect V1 unit reports a disparity off by a smooth, unit-specific pattern across the image (Smisek
et al. 2011, Herrera et al. 2012: a disparity-distortion image D(u, v); Redwood's table, Choi et al. 2015). In disparity
the pattern is one image whatever the depth, so the depth error it makes, z^2 / (f b) x the disparity error, grows
as z^2. Measured (``examples/unit_distortion.py``): Redwood's real unit, converted to disparity, is one pattern from 3
to 7 m (its slices correlate 0.95 .. 0.98; std 0.16 .. 0.19 px over the image, largest at the corners); the real NYU
frame's floor, refitted to a plane, holds a smooth part (its 31 x 31 px local mean) of 0.05 .. 0.09 px in every
0.25 m band from 2.25 to 4.25 m, whose autocorrelation falls to 0.5 at about 45 px in both directions.

F is a seeded draw of a smooth Gaussian-like random field: MODES cosines with wave vectors drawn from N(0, 1 /
length^2) (``length`` a share of the image width, the field's correlation length: exp(-r^2 / (2 length^2)) for many
modes) and uniform phases, at p = ((u - cx) / W, (v - cy) / W) (the pixel's offset from the principal point in image
widths, so a band of rows cropped with its principal point, or the image at another size, sees the same unit). The
sum is shifted and scaled to mean 0 and std 1 over the square |p| <= 1/2 (NORM_GRID x NORM_GRID cell centres), so
``sigma_px`` is the unit's std and its mean disparity (a factory calibration) is left to ``disparity_offset``. The
draw is ``numpy.random.default_rng(unit_seed)``: wave vectors ``standard_normal((MODES, 2)) / length`` (columns
u, v), then phases ``uniform(0, 2 pi, MODES)`` (``tests/diagnosis/indep`` draws it its own way from this description).

Stage ``disparity``, first (before the device's lattice: the chip quantises the disparity it measured). Not a
diagnosis candidate: a measured unit's own pattern is fitted by ``depth_distortion_field``.
"""

from __future__ import annotations

import functools

import numpy as np
import torch

from dds_model.sim.extensions.base import Extension, StageContext, register

MODES = 64
NORM_GRID = 64


def unit_field(seed: int, length: float, sensor) -> np.ndarray:
    """(height, width) float64: the unit's field F at the sensor's pixels, see the module doc (a copy of the one
    kept for these arguments: a 640 x 480 field costs 0.2 s, and the diagnosis builds pipelines by the dozen)."""
    key = (int(seed), float(length), sensor.width_px, sensor.height_px, float(sensor.cx_px), float(sensor.cy_px))
    return _field(*key).copy()


@functools.lru_cache(maxsize=8)
def _field(seed: int, length: float, width: int, height: int, cx: float, cy: float) -> np.ndarray:
    rng = np.random.default_rng(int(seed))
    omega = rng.standard_normal((MODES, 2)) / float(length)
    phase = rng.uniform(0.0, 2.0 * np.pi, MODES)

    def field(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        total = np.zeros((y.size, x.size))
        for (wx, wy), p in zip(omega, phase, strict=True):  # mode by mode: (H, W) temporaries, not (MODES, H, W)
            total += np.cos(wx * x[None, :] + wy * y[:, None] + p)
        return total

    grid = (np.arange(NORM_GRID) + 0.5) / NORM_GRID - 0.5
    norm = field(grid, grid)
    at = field((np.arange(width) - cx) / width, (np.arange(height) - cy) / width)
    out = (at - norm.mean()) / norm.std()
    out.flags.writeable = False
    return out


@register
class UnitDistortion(Extension):
    name = "unit_distortion"
    stage = "disparity"
    explains = ("row", "column", "radius")
    order = -1  # before the other disparity extensions (the lattice)

    def __init__(self, params, sensor):
        super().__init__(params, sensor)
        field = unit_field(self.params["unit_seed"], self.params["length"], sensor)
        self.register_buffer("field", torch.from_numpy(field).view(1, 1, *field.shape), persistent=False)

    def shift_px(self) -> torch.Tensor:
        """(1, 1, H, W) float64: the unit's disparity error at every pixel, px."""
        return float(self.params["sigma_px"]) * self.field

    def forward(self, disparity: torch.Tensor, valid: torch.Tensor, ctx: StageContext) -> torch.Tensor:
        """(B, 1, H, W) disparity, px -> the unit's disparity (invalid pixels untouched)."""
        shift = self.shift_px().to(disparity.dtype)
        if shift.shape[-2:] != disparity.shape[-2:]:
            raise ValueError(
                f"unit_distortion: field {tuple(shift.shape[-2:])} for disparity {tuple(disparity.shape[-2:])}"
            )
        return torch.where(valid, disparity + shift, disparity)
