"""Model extensions: named, differentiable, off-by-default parts of the sensor model (DESIGN section 6).

Each extension lives in its own file, registers itself under its name, validates its block of the sensor file
(``extensions: {NAME: {param: value}}``) and acts at one stage of the pipeline:

- ``ir``: on the noise-free captured IR image (intensity units) before the sensor's own noise f_n;
- ``disparity``: on the soft disparity (px) before z = f b / d;
- ``depth``: on the depth (m) after it.

The parameters an extension can fit (``fittable``: name -> (coordinate, unit)) are held as torch parameters in the
coordinate Adam moves (``log``: log(value); ``linear``: value / unit), so ``dds diagnose`` fits any extension by
gradient descent without knowing which it is. Where an effect is not differentiable as such (rounding), ``forward``
applies the exact effect and passes gradients through a stated surrogate.
"""

from __future__ import annotations

from dds_model.config.coordinates import LINEAR, LOG

# The extensions register themselves when imported (one file per extension, DESIGN section 6): importing them here
# makes the registry complete whenever the package is imported. Each imports only ``base``.
from dds_model.sim.extensions import (
    ambient_ir,
    depth_distortion_field,
    depth_scale,
    disparity_offset,
    disparity_quantization,
    ir_noise,
    lens_distortion,
    pattern_blur,
    temporal_drift,
)
from dds_model.sim.extensions.base import (
    MODULES,
    REGISTRY,
    STAGES,
    Extension,
    StageContext,
    apply_stage,
    build,
    pixel_grid,
    register,
    registry,
    validate_block,
)

__all__ = [
    "LINEAR",
    "LOG",
    "MODULES",
    "REGISTRY",
    "STAGES",
    "Extension",
    "StageContext",
    "apply_stage",
    "build",
    "pixel_grid",
    "register",
    "registry",
    "validate_block",
]
MODULES_IMPORTED = (ambient_ir, depth_distortion_field, depth_scale, disparity_offset, disparity_quantization,
                    ir_noise, lens_distortion, pattern_blur, temporal_drift)  # fmt: skip
