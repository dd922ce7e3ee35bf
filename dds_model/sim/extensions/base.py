"""Model extensions, the base: named, differentiable, off-by-default parts of the sensor model (docs/formats.md).

Each extension lives in its own file, registers itself under its name, validates its block of the sensor file
(``extensions: {NAME: {param: value}}``) and acts at one stage of the pipeline:

- ``ir``: on the noise-free captured IR image (intensity units) before the sensor's own noise f_n;
- ``disparity``: on the soft disparity (px) before z = f b / d;
- ``depth``: on the depth (m) after it.

The declarative parts of each extension (``defaults``, ``fittable``: name -> (coordinate, unit), ``fit_start``,
``positive``, ``prefitted``) come from the config layer's table (``dds_model.config.extensions``, read by
``register``), which also validates a sensor file's blocks without torch. The fittable parameters are held as torch
parameters in the coordinate Adam moves (``dds_model.config.coordinates``: ``log``: log(value); ``linear``:
value / unit), so ``dds diagnose`` fits any extension by gradient descent without knowing which it is. Where an
effect is not differentiable as such (rounding), ``forward`` applies the exact effect and passes gradients through a
stated surrogate.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from torch import nn

from dds_model.config import extensions as table
from dds_model.config.parameters import Parameter, of_extension

STAGES = ("ir", "disparity", "depth")
REGISTRY: dict[str, type[Extension]] = {}
MODULES = tuple(table.EXTENSIONS)  # the registry's order


@dataclass(frozen=True)
class StageContext:
    """What a stage may need besides its input."""

    time_s: torch.Tensor | None = None  # (B,) seconds since the capture started
    generator: torch.Generator | None = None  # noise of ``ir`` stage extensions


class Extension(nn.Module):
    """Base class. Subclasses set ``name``, ``stage`` and, for ``ir`` extensions, ``order`` (optics before light
    before sensor noise); ``register`` fills ``defaults`` (parameter -> default value), ``fittable`` (parameter ->
    (coordinate, unit)), ``fit_start`` (where a fit starts: the effect small but non-zero where a log coordinate
    needs it), ``positive`` and ``prefitted`` from the config layer's table.
    """

    name: ClassVar[str]
    stage: ClassVar[str]
    defaults: ClassVar[dict[str, Any]]
    fittable: ClassVar[dict[str, tuple[str, float]]] = {}
    fit_start: ClassVar[dict[str, float]] = {}
    order: ClassVar[int] = 0
    positive: ClassVar[tuple[str, ...]] = ()  # parameters that must be > 0 in a sensor file
    prefitted: ClassVar[tuple[str, ...]] = ()  # parameters ``prefit_depths`` fits from measured values (no gradient)
    # The structures of the residual this effect makes (``dds_model.diagnosis.explain``: a factor of
    # ``diagnosis.structure.FACTORS``, or "ties", "holes", "spread"): a diagnosis names it only where it removes them.
    explains: ClassVar[tuple[str, ...]] = ()
    rows: ClassVar[dict[str, Parameter]] = {}  # the parameter table's rows of the fittable parameters
    candidate: ClassVar[bool] = True  # tried by ``dds diagnose`` by default (the config table's ``candidate``)

    def __init__(self, params: dict[str, Any], sensor):
        super().__init__()
        self.params = dict(params)
        self.sensor = sensor
        self.coords = nn.ParameterDict(
            {k: nn.Parameter(torch.tensor(row.start(float(params[k])))) for k, row in self.rows.items()}
        )

    def value(self, key: str) -> torch.Tensor | Any:
        """A parameter's current value (a tensor for fittable parameters, a plain value otherwise)."""
        if key not in self.coords:
            return self.params[key]
        return self.rows[key].from_coordinate(self.coords[key])

    def block(self) -> dict[str, Any]:
        """The parameters as a sensor-file block (current fitted values)."""
        out = dict(self.params)
        for k in self.coords:
            out[k] = float(self.value(k).detach())
        return out

    @classmethod
    def prefit_depths(cls, depth_m: torch.Tensor, focal_baseline: float) -> dict:
        """Parameters fitted from measured depths (1-D, m) alone, for those without a gradient; {} by default."""
        return {}

    @classmethod
    def prefit_focal_baseline(cls, block: dict, sensor) -> float:
        """The f b (px m) ``prefit_depths`` is given for the block ``block`` in ``sensor``: the sensor's."""
        return sensor.focal_baseline

    def forward(self, x: torch.Tensor, valid: torch.Tensor | None, ctx: StageContext) -> torch.Tensor:
        raise NotImplementedError  # pragma: no cover - abstract


def register(cls: type[Extension]) -> type[Extension]:
    """Class decorator: add an extension to the registry, its declarative parts from the config layer's table."""
    if cls.stage not in STAGES:
        raise ValueError(f"{cls.__name__}: stage must be one of {STAGES}")
    if cls.name not in table.EXTENSIONS:
        raise ValueError(f"{cls.__name__}: no block {cls.name!r} in dds_model.config.extensions.EXTENSIONS")
    params = table.EXTENSIONS[cls.name].params
    cls.defaults = table.EXTENSIONS[cls.name].defaults
    cls.rows = of_extension(cls.name)
    cls.fittable = {k: (row.coordinate, row.unit) for k, row in cls.rows.items()}
    cls.fit_start = {k: row.fit_start for k, row in cls.rows.items()}
    cls.positive = tuple(p.key for p in params if p.positive)
    cls.prefitted = tuple(p.key for p in params if p.prefitted)
    cls.candidate = table.EXTENSIONS[cls.name].candidate
    REGISTRY[cls.name] = cls
    return cls


def registry() -> dict[str, type[Extension]]:
    """Every registered extension, by name, in MODULES order."""
    return {n: REGISTRY[n] for n in MODULES if n in REGISTRY}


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
