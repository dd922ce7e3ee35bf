"""``disparity_quantization``: the device reports disparity on a lattice of 1 / n px (Kinect V1: n = 8).

The lattice is d_k = offset_px + k / steps_per_px. With ``depth_rounding: floor`` the depth is then floored to whole
millimetres as the PrimeSense table does, so the simulated Kinect emits exactly the real one's depth values:
z_mm = floor(f b / d_k) (``resources/kinect_depth_levels``: z_mm = floor(1 / (1/1200 - k 0.1042/36000)), which is
this lattice for f b = 43,186 px mm, i.e. f = 575.8 px, and offset_px = 0.1135).

Rounding has no useful derivative: forward applies it exactly, backward passes the gradient straight through
(d d_k / d d = 1, the straight-through estimator), so the parameters upstream still train. The lattice itself is
fitted to measured disparities by ``fit_lattice``: the steps from the lattice's concentration and the offset by
gradient descent on a smooth surrogate of the distance to the lattice, 1 - cos(2 pi n (d - offset)).
"""

from __future__ import annotations

import math

import torch

from dds_model.sim.extensions.base import Extension, StageContext, register

STEP_CHOICES = (1, 2, 4, 8, 16, 32, 64)
CONCENTRATION_MIN = 0.5  # mean resultant length above which the values are taken to sit on a 1 / n lattice
SURROGATE_STEPS = 200
MIN_PERIODS = 4.0  # the values must span this many lattice periods for the lattice to be tested


def phase_terms(z_mm: torch.Tensor, focal_baseline: float, steps: int):
    """(w, w cos, w sin) of the lattice phases 2 pi steps f b / z of whole-mm depths ``z_mm`` (> 0, float64), each
    weighted by how sharply a whole mm pins its disparity (z^2 / f b, capped): what a lattice's resultant sums."""
    fb_mm = focal_baseline * 1000.0
    w = (z_mm**2 / fb_mm).clamp_max(1e6)
    phase = 2 * math.pi * steps * (fb_mm / z_mm)
    return w, w * phase.cos(), w * phase.sin()


@register
class DisparityQuantization(Extension):
    name = "disparity_quantization"
    stage = "disparity"
    explains = ("ties", "lattice")
    # The device's last disparity step: its chip writes the lattice after everything else in disparity (a reference
    # misplaced by 0.5 px moves the matches before they are rounded; the unit's error, order -1, too).
    order = 1
    concentration_min = CONCENTRATION_MIN

    def forward(self, disparity: torch.Tensor, valid: torch.Tensor, ctx: StageContext) -> torch.Tensor:
        """(B, 1, H, W) disparity, px -> the nearest lattice value (straight-through gradient). With ``focal_px``
        the lattice is the device's disparity at that f (d f_lattice / fx), so the depth values do not move with fx."""
        n = float(self.params["steps_per_px"])
        off = float(self.params["offset_px"])
        fb = self.sensor.focal_baseline
        scale = self.lattice_focal_baseline(self.params, self.sensor) / fb  # the device's px per the sensor's
        lattice = torch.round((disparity * scale - off) * n) / n + off
        if self.params["depth_rounding"] == "floor":
            # Pick the disparity whose z = f b / d is the floored millimetre value, so z = f b / d is on the lattice.
            fb_mm = fb * scale * 1000.0
            safe = torch.where(lattice > 0, lattice, torch.ones_like(lattice))
            z_mm = torch.floor(fb_mm / safe)
            lattice = torch.where(lattice > 0, fb_mm / z_mm.clamp_min(1.0), lattice)
        lattice = lattice / scale
        return torch.where(valid, disparity + (lattice - disparity).detach(), disparity)

    @classmethod
    def lattice_focal_baseline(cls, block: dict, sensor) -> float:
        """f b (px m) of the lattice of ``block`` in ``sensor``: ``focal_px`` x the baseline, or the sensor's."""
        focal = float(block.get("focal_px", 0.0) or 0.0)
        return focal * sensor.baseline_m if focal > 0 else sensor.focal_baseline

    @classmethod
    def prefit_focal_baseline(cls, block: dict, sensor) -> float:
        """The lattice's own f b: its steps and offset are fitted in the device's disparity."""
        return cls.lattice_focal_baseline(block, sensor)

    @classmethod
    def prefit_depths(cls, depth_m: torch.Tensor, focal_baseline: float) -> dict:
        """``prefit`` on the distinct whole-mm values of measured depths (1-D, m): the lattice is in the values. A
        depth stored in whole mm pins its disparity to within f b / z^2 x 0.5 mm: each is weighted by that sharpness."""
        z_mm = torch.unique(torch.round(depth_m.double() * 1000.0))
        fb_mm = focal_baseline * 1000.0
        return cls.prefit(fb_mm / z_mm, (z_mm**2 / fb_mm).clamp_max(1e6))

    @classmethod
    def concentration_of_depths(cls, depth_m: torch.Tensor, focal_baseline: float, steps: int) -> float:
        """How closely depths (1-D, m) sit on a 1 / ``steps`` px disparity lattice: the weighted mean resultant
        length of 2 pi steps d over their distinct whole-mm values, weighted as ``prefit_depths`` (1: all on it; a
        continuous spread of values: a few %)."""
        return abs(cls.resultant_of_depths(depth_m, focal_baseline, steps))

    @classmethod
    def resultant_of_depths(cls, depth_m: torch.Tensor, focal_baseline: float, steps: int) -> complex:
        """The weighted mean resultant of ``concentration_of_depths`` as a complex number: its length says how
        closely the values sit on a lattice of those steps, its angle 2 pi steps offset_px where (0: no value)."""
        z_mm = torch.unique(torch.round(depth_m.double() * 1000.0))
        z_mm = z_mm[z_mm > 0]
        if z_mm.numel() == 0:
            return 0j
        w, c, s = phase_terms(z_mm, focal_baseline, steps)
        return complex(float(c.sum()), float(s.sum())) / float(w.sum())

    @classmethod
    def prefit(cls, disparity: torch.Tensor, weight: torch.Tensor) -> dict:
        """Fit the lattice to measured disparities (1-D, px) with weights (how sharply each is known).

        The steps are the smallest n whose phases 2 pi n d concentrate (mean resultant length >= CONCENTRATION_MIN;
        multiples of the true n concentrate too, divisors do not) among the n the values span MIN_PERIODS periods of
        (else the most concentrated); the offset is then found by Adam on the surrogate
        mean(w (1 - cos(2 pi n (d - offset)))), started at the circular mean. Returns the block's parameters and the
        concentration of every n tried (``{"steps_per_px", "offset_px", "concentration"}``).
        """
        d = disparity.double()
        w = weight.double() / weight.double().sum().clamp_min(1e-12)
        # Values that span less than a few periods concentrate on any coarse lattice: only lattices they span count.
        span = float(torch.quantile(d, 0.95) - torch.quantile(d, 0.05)) if d.numel() > 1 else 0.0
        conc = {}
        for n in STEP_CHOICES:
            if n * span < MIN_PERIODS:
                continue
            phase = 2 * math.pi * n * d
            conc[n] = float(torch.hypot((w * phase.cos()).sum(), (w * phase.sin()).sum()))
        if not conc:
            conc[STEP_CHOICES[-1]] = 0.0
        steps = next((n for n in conc if conc[n] >= CONCENTRATION_MIN), max(conc, key=conc.get))
        phase = 2 * math.pi * steps * d
        start = math.atan2(float((w * phase.sin()).sum()), float((w * phase.cos()).sum())) / (2 * math.pi * steps)
        offset = torch.tensor(start, dtype=torch.float64, requires_grad=True)
        opt = torch.optim.Adam([offset], lr=0.02 / steps)
        for _ in range(SURROGATE_STEPS):
            opt.zero_grad()
            loss = (w * (1 - torch.cos(2 * math.pi * steps * (d - offset)))).sum()
            loss.backward()
            opt.step()
        off = float(offset.detach()) % (1.0 / steps)
        return {"steps_per_px": steps, "offset_px": off, "concentration": conc}
