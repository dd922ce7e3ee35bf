"""The parameter table (Mitsuba's ``traverse`` is the model): every parameter a fit moves, with its name, where it
lives in the pipeline, where it lives in the sensor file, its unit and its fitting coordinate.

| name               | module path (DDSPipeline)            | file key                      | coordinate        |
|--------------------|--------------------------------------|-------------------------------|-------------------|
| xi                 | capture.xi                           | xi_m                          | xi / 10 mm        |
| eta_c              | capture.eta_c                        | eta_c                         | log(eta_c)        |
| beta               | matcher.beta                         | beta                          | log(beta)         |
| mu_n               | capture.mu_n                         | noise.mu_n                    | mu_n / 0.1        |
| sigma_n            | capture.sigma_n                      | noise.sigma_n                 | log(sigma_n)      |
| sigma_m            | post.sigma_m (kind normal)           | postprocess.sigma_m           | log(sigma_m)      |
| pattern            | capture.pattern.image                | (a PNG beside the checkpoint) | the image, 0..1   |
| conv               | post.conv1.*, post.conv2.* (A.1)     | (the checkpoint)              | the weights       |
| NAME.KEY           | extensions.NAME.coords.KEY           | extensions.NAME.KEY           | the block's       |

The first eight are what ``dds train --params`` takes; the extensions' (``NAME.KEY``, one per fitted parameter of
``config/extensions.py``) are what ``dds diagnose`` fits. A pipeline holds a core parameter's value, an extension's
coordinate (``holds``). ``with_values`` writes fitted values back into a sensor by file key, which
``DDSPipeline.to_sensor`` and ``dds train``'s fitted sensor file both use. Torch-free.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from dds_model.config.coordinates import LINEAR, LOG, from_coordinate, to_coordinate
from dds_model.config.extensions import EXTENSIONS
from dds_model.config.schema import key_rows, value_at, with_value
from dds_model.config.sensor import SensorConfig

VALUE, COORDINATE = "value", "coordinate"  # what the pipeline's tensor holds
# A log coordinate needs a positive start: a parameter at 0 in the sensor file (no noise) starts here instead.
NOISE_LOG_START = 1e-4
# An extension block built in code (files refuse a non-positive value for these) may hold 0; its log coordinate
# starts at this instead of failing.
EXTENSION_LOG_START = 1e-12


@dataclass(frozen=True)
class Parameter:
    """One row of the table."""

    name: str  # as ``dds train --params`` takes it, or NAME.KEY for an extension's
    module: tuple[str, ...]  # the tensor(s) in ``DDSPipeline.named_parameters()``
    file_key: str | None  # the dotted sensor-file key; None for tensors only a checkpoint holds
    coordinate: str  # LOG or LINEAR (config/coordinates.py)
    unit: float = 1.0  # linear coordinate = value / unit
    value_unit: str = ""  # the value's unit ("m", "px"; "" for unitless)
    doc: str = ""
    holds: str = VALUE  # what the module tensor holds: the value, or (extensions) its coordinate
    extension: str | None = None  # the extension it belongs to
    group: str = "physics"  # "physics" (a scalar, lr_physics) or "network" (an image or weights, lr)
    needs_postprocess: str | None = None  # the post-process kind the parameter belongs to
    clamp: tuple[float, float] | None = None  # projected back into this range after each step
    start_floor: float = 0.0  # a log coordinate starts at max(value, start_floor)
    fit_start: float | None = None  # where ``dds diagnose`` starts an extension's fit

    @property
    def targets(self) -> tuple[str, ...]:
        return self.module

    def start(self, value: float) -> float:
        """The coordinate a fit starts from at ``value`` (floored to ``start_floor`` in a log coordinate)."""
        return self.to_coordinate(max(value, self.start_floor) if self.coordinate == LOG else value)

    def to_coordinate(self, value: Any) -> Any:
        return to_coordinate(self.coordinate, self.unit, value)

    def from_coordinate(self, coordinate: Any) -> Any:
        return from_coordinate(self.coordinate, self.unit, coordinate)


def _core(name: str, module: str, file_key: str, coordinate: str, unit: float = 1.0, **kw) -> Parameter:
    """A sensor-file parameter: its unit and doc come from the sensor schema."""
    row = next(r for r in key_rows(SensorConfig) if r[0] == file_key)
    return Parameter(name, (module,), file_key, coordinate, unit, value_unit=row[2], doc=row[3], **kw)


def _extension_rows() -> list[Parameter]:
    rows = []
    for e in EXTENSIONS.values():
        for p in e.params:
            if p.fit is not None:
                rows.append(Parameter(
                    f"{e.name}.{p.key}", (f"extensions.{e.name}.coords.{p.key}",), f"extensions.{e.name}.{p.key}",
                    p.fit[0], p.fit[1], value_unit=p.unit, doc=p.doc, holds=COORDINATE, extension=e.name,
                    start_floor=EXTENSION_LOG_START, fit_start=p.fit_start,
                ))  # fmt: skip
    return rows


PARAMETERS: dict[str, Parameter] = {
    p.name: p
    for p in (
        _core("xi", "capture.xi", "xi_m", LINEAR, 1e-2),
        _core("eta_c", "capture.eta_c", "eta_c", LOG),
        _core("beta", "matcher.beta", "beta", LOG),
        _core("mu_n", "capture.mu_n", "noise.mu_n", LINEAR, 0.1),
        _core("sigma_n", "capture.sigma_n", "noise.sigma_n", LOG, start_floor=NOISE_LOG_START),
        _core(
            "sigma_m",
            "post.sigma_m",
            "postprocess.sigma_m",
            LOG,
            needs_postprocess="normal",
            start_floor=NOISE_LOG_START,
        ),  # fmt: skip
        Parameter(
            "pattern",
            ("capture.pattern.image",),
            None,
            LINEAR,
            doc="the pattern image itself, kept in 0..1",
            group="network",
            clamp=(0.0, 1.0),
        ),  # fmt: skip
        Parameter(
            "conv",
            ("post.conv1.weight", "post.conv1.bias", "post.conv2.weight", "post.conv2.bias"),
            None,
            LINEAR,
            doc="the conv post-process's weights (A.1)",
            group="network",
            needs_postprocess="conv",
        ),
        *_extension_rows(),
    )
}
# What ``dds train --params`` takes (the extensions' are fitted by ``dds diagnose``).
TRAIN_PARAMETERS = {n: p for n, p in PARAMETERS.items() if p.extension is None}


def of_extension(name: str) -> dict[str, Parameter]:
    """The fitted parameters of extension ``name``, by their key in its block."""
    return {p.file_key.rpartition(".")[2]: p for p in PARAMETERS.values() if p.extension == name}


def by_file_key(key: str) -> Parameter:
    """The row whose sensor-file key is ``key``. Raises KeyError."""
    for p in PARAMETERS.values():
        if p.file_key == key:
            return p
    raise KeyError(key)


def by_module(path: str) -> Parameter:
    """The row holding pipeline tensor ``path``. Raises KeyError."""
    for p in PARAMETERS.values():
        if path in p.module:
            return p
    raise KeyError(path)


def value_of(sensor: SensorConfig, key: str) -> Any:
    """The sensor's value at file key ``key``. Raises KeyError (no such key, or the extension is not enabled)."""
    return value_at(sensor, key)


def with_values(sensor: SensorConfig, values: dict[str, float]) -> SensorConfig:
    """``sensor`` with ``values`` (file key -> value) written in; every other field keeps its exact value.

    Raises:
        KeyError: a key the sensor has not (an extension it does not enable).
    """
    for key, v in values.items():
        sensor = with_value(sensor, key, v)
    return sensor
