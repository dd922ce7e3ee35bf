"""Model extensions, the base: named, differentiable, off-by-default parts of the sensor model (DESIGN section 6).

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

import math
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from torch import nn

from dds_model.base.errors import ConfigError, brief

STAGES = ("ir", "disparity", "depth")
REGISTRY: dict[str, type[Extension]] = {}
LOG, LINEAR = "log", "linear"
MODULES = (
    "depth_scale",
    "disparity_offset",
    "lens_distortion",
    "disparity_quantization",
    "ir_noise",
    "pattern_blur",
    "ambient_ir",
    "temporal_drift",
    "depth_distortion_field",
)


@dataclass(frozen=True)
class StageContext:
    """What a stage may need besides its input."""

    time_s: torch.Tensor | None = None  # (B,) seconds since the capture started
    generator: torch.Generator | None = None  # noise of ``ir`` stage extensions


class Extension(nn.Module):
    """Base class. Subclasses set ``name``, ``stage``, ``defaults`` (parameter -> default value), ``fittable``
    (parameter -> (coordinate, unit)), ``fit_start`` (where a fit starts: the effect small but non-zero where a log
    coordinate needs it) and, for ``ir`` extensions, ``order`` (optics before light before sensor noise).
    """

    name: ClassVar[str]
    stage: ClassVar[str]
    defaults: ClassVar[dict[str, Any]]
    fittable: ClassVar[dict[str, tuple[str, float]]] = {}
    fit_start: ClassVar[dict[str, float]] = {}
    order: ClassVar[int] = 0
    positive: ClassVar[tuple[str, ...]] = ()  # parameters that must be > 0 in a sensor file
    prefitted: ClassVar[tuple[str, ...]] = ()  # parameters ``prefit_depths`` fits from measured values (no gradient)

    def __init__(self, params: dict[str, Any], sensor):
        super().__init__()
        self.params = dict(params)
        self.sensor = sensor
        self.coords = nn.ParameterDict(
            {k: nn.Parameter(torch.tensor(self._to_coord(k, float(params[k])))) for k in self.fittable}
        )

    def _to_coord(self, key: str, value: float) -> float:
        coordinate, unit = self.fittable[key]
        return math.log(max(value, 1e-12)) if coordinate == LOG else value / unit

    def value(self, key: str) -> torch.Tensor | Any:
        """A parameter's current value (a tensor for fittable parameters, a plain value otherwise)."""
        if key not in self.coords:
            return self.params[key]
        coordinate, unit = self.fittable[key]
        c = self.coords[key]
        return c.exp() if coordinate == LOG else c * unit

    def block(self) -> dict[str, Any]:
        """The parameters as a sensor-file block (current fitted values)."""
        out = dict(self.params)
        for k in self.coords:
            out[k] = float(self.value(k).detach())
        return out

    @classmethod
    def validate(cls, block: dict[str, Any], source: str, field: str) -> dict[str, Any]:
        """Check a sensor-file block; returns the parameters with defaults filled in. Raises ConfigError."""
        unknown = sorted(set(block) - set(cls.defaults))
        if unknown:
            raise ConfigError(source, f"{field}.{unknown[0]}", f"unknown key (allowed: {', '.join(cls.defaults)})")
        out = dict(cls.defaults)
        for key, value in block.items():
            default = cls.defaults[key]
            if isinstance(default, bool) or isinstance(default, str):
                if type(value) is not type(default):
                    raise ConfigError(
                        source, f"{field}.{key}", f"expected {type(default).__name__}, got {brief(value)}"
                    )
            elif isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
                raise ConfigError(source, f"{field}.{key}", f"expected a finite number, got {brief(value)}")
            elif key in cls.positive and value <= 0:
                raise ConfigError(source, f"{field}.{key}", f"must be > 0, got {brief(value)}")
            out[key] = value
        return out

    @classmethod
    def prefit_depths(cls, depth_m: torch.Tensor, focal_baseline: float) -> dict:
        """Parameters fitted from measured depths (1-D, m) alone, for those without a gradient; {} by default."""
        return {}

    def forward(self, x: torch.Tensor, valid: torch.Tensor | None, ctx: StageContext) -> torch.Tensor:
        raise NotImplementedError  # pragma: no cover - abstract


def register(cls: type[Extension]) -> type[Extension]:
    """Class decorator: add an extension to the registry."""
    if cls.stage not in STAGES:
        raise ValueError(f"{cls.__name__}: stage must be one of {STAGES}")
    REGISTRY[cls.name] = cls
    return cls


def registry() -> dict[str, type[Extension]]:
    """Every registered extension, by name, in MODULES order."""
    return {n: REGISTRY[n] for n in MODULES if n in REGISTRY}


def validate_block(name: str, block: dict[str, Any], source: str) -> dict[str, Any]:
    """Validate the sensor file's ``extensions.NAME`` block (name must be registered)."""
    if name not in REGISTRY:
        raise ConfigError(source, f"extensions.{name}", f"unknown extension (known: {', '.join(sorted(REGISTRY))})")
    return REGISTRY[name].validate(block, source, f"extensions.{name}")


def build(sensor) -> nn.ModuleDict:
    """The sensor's enabled extensions, in the order the sensor file lists them."""
    return nn.ModuleDict({n: REGISTRY[n](p, sensor) for n, p in sensor.extensions.items()})


def apply_stage(
    extensions: nn.ModuleDict, stage: str, x: torch.Tensor, valid: torch.Tensor | None, ctx: StageContext
) -> torch.Tensor:
    """Run every extension of ``stage`` on x (B, 1, H, W), ``ir`` ones in their physical order."""
    for ext in sorted((e for e in extensions.values() if e.stage == stage), key=lambda e: e.order):
        x = ext(x, valid, ctx)
    return x


def pixel_grid(sensor, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Normalised image coordinates ((u - cx) / fx, (v - cy) / fy), each (1, 1, H, W), of the sensor's pixels."""
    h, w = like.shape[-2:]
    u = torch.arange(w, dtype=like.dtype).view(1, 1, 1, w)
    v = torch.arange(h, dtype=like.dtype).view(1, 1, h, 1)
    return ((u - sensor.cx_px) / sensor.fx_px).expand(1, 1, h, w), ((v - sensor.cy_px) / sensor.fy_px).expand(
        1, 1, h, w
    )
