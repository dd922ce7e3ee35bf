"""``ir_noise``: Landau et al.'s Kinect IR noise: speckle ~ Gamma(shape, scale) times the image, plus read noise
N(read_mean, read_sigma) in 10-bit counts (Landau et al. 2016: Gamma(4.54, 0.196), N(-0.126, 10.4); docs/formats.md).

``counts_per_unit`` maps DDS's intensity units to counts (a lit spot of a wall at 1.5 m is ~0.7 units, ~350 counts).
Gamma samples use the Wilson-Hilferty transform of a standard normal, G = shape (1 - 1/(9 shape) +
z / sqrt(9 shape))^3 (accurate to ~1e-3 in its quantiles for shape >= 1), so they come from the pipeline's seeded
generator and are differentiable in ``shape`` (a reparameterised sample), which torch's Gamma sampler is not with a
generator. The speckle's mean (shape * scale) is a gain ZNCC ignores; what the depth sees is its relative spread
1 / sqrt(shape), which, unlike ``ambient_ir``, scales with the pattern itself.

Stage ``ir``, last (sensor noise, before the sensor's own f_n).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from dds_model.sim.extensions.base import Extension, StageContext, register

SATURATION_SHARPNESS = 5.0  # per count: the soft clip is within ln(2) / 5 = 0.14 counts of min(x, full scale)


@register
class IRNoise(Extension):
    name = "ir_noise"
    stage = "ir"
    explains = ("holes", "spread")
    order = 2

    def forward(self, ir: torch.Tensor, valid, ctx: StageContext) -> torch.Tensor:
        """(B, 1, H, W) noise-free IR -> IR with speckle and read noise (intensity units)."""
        k = self.value("speckle_shape").to(ir.dtype)
        z = torch.randn(ir.shape, generator=ctx.generator, dtype=ir.dtype)
        gamma = k * (1.0 - 1.0 / (9.0 * k) + z / torch.sqrt(9.0 * k)).clamp_min(0.0) ** 3
        speckle = gamma * float(self.params["speckle_scale"])
        n = torch.randn(ir.shape, generator=ctx.generator, dtype=ir.dtype)
        per_unit = float(self.params["counts_per_unit"])
        read = (float(self.params["read_mean_counts"]) + n * self.value("read_sigma_counts").to(ir.dtype)) / per_unit
        out = ir * speckle + read
        full = float(self.params["full_scale_counts"]) / per_unit
        if full > 0:  # the ADC clips at its full scale: a smooth min(out, full), within 1 % of a count of it
            out = full - F.softplus(full - out, beta=SATURATION_SHARPNESS * per_unit)
        return out
