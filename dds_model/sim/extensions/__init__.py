"""Model extensions: named, differentiable, off-by-default parts of the sensor model (docs/formats.md).

One file per extension; what an extension is, its stages and its fitting coordinates are in ``base``. Importing this
package registers every extension and re-exports the registry's functions.
"""

from __future__ import annotations

from dds_model.config.coordinates import LINEAR, LOG

# The extensions register themselves when imported (one file per extension, docs/formats.md): importing them here
# makes the registry complete whenever the package is imported. Each imports only ``base``.
from dds_model.sim.extensions import (  # noqa: F401 - imported to register
    ambient_ir,
    depth_distortion_field,
    depth_scale,
    disparity_offset,
    disparity_quantization,
    ir_noise,
    lens_distortion,
    pattern_blur,
    temporal_drift,
    unit_distortion,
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
]
