"""The sensor file's ``extensions:`` blocks (docs/formats.md): every model extension's parameters, each with its
default, unit, allowed values, one line of doc and, where it is fitted, its fitting coordinate.

The simulator's extension classes (``dds_model.sim.extensions``) take their declarative parts (``defaults``,
``fittable``, ``fit_start``, ``positive``, ``prefitted``) from here, and a sensor file's blocks are validated here,
so reading a sensor file needs no torch.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from dds_model.base.errors import ConfigError, brief
from dds_model.config.coordinates import LINEAR, LOG
from dds_model.config.schema import finite

GRID_ROWS, GRID_COLS = 3, 4  # knots of depth_distortion_field's grid (the column structure needs more columns)
KNOTS = tuple(f"m_{r}_{c}" for r in range(GRID_ROWS) for c in range(GRID_COLS))


@dataclass(frozen=True)
class ExtensionParam:
    """One parameter of an extension's block."""

    key: str  # the key inside ``extensions.NAME``
    default: float | int | str
    doc: str  # one line: what it means
    unit: str = ""
    positive: bool = False  # must be > 0 in a sensor file
    nonnegative: bool = False  # must be >= 0 in a sensor file
    least_integer: int | None = None  # an integer of at least this (a number of steps)
    choices: tuple[str, ...] | None = None  # the allowed strings
    fit: tuple[str, float] | None = None  # (coordinate, unit) that ``dds diagnose`` moves it in (coordinates.py)
    fit_start: float | None = None  # where a fit starts: the effect small but non-zero where a log coordinate needs it
    prefitted: bool = False  # fitted from measured values without a gradient (``Extension.prefit_depths``)


@dataclass(frozen=True)
class ExtensionSchema:
    """An extension's block: its name (the key under ``extensions:``), what it models, its parameters."""

    name: str
    doc: str
    params: tuple[ExtensionParam, ...]
    # Whether ``dds diagnose`` tries it as a cause by default (a seeded draw of one unit's pattern is not: a
    # measured unit's own pattern is fitted by ``depth_distortion_field``).
    candidate: bool = True

    def param(self, key: str) -> ExtensionParam:
        return next(p for p in self.params if p.key == key)

    @property
    def defaults(self) -> dict[str, Any]:
        return {p.key: p.default for p in self.params}


def _knots() -> tuple[ExtensionParam, ...]:
    return tuple(
        ExtensionParam(
            k,
            1.0,
            f"depth multiplier at knot (row {k[2]}, column {k[4]}) of the {GRID_ROWS} x {GRID_COLS} "
            "grid spanning the image",
            positive=True,
            fit=(LINEAR, 0.01),
            fit_start=1.0,
        )  # fmt: skip
        for k in KNOTS
    )


# In the registry's order (diagnosis tries them in this order).
EXTENSIONS: dict[str, ExtensionSchema] = {
    e.name: e
    for e in (
        ExtensionSchema(
            "depth_scale",
            "f*b miscalibrated: z' = scale z",
            (
                ExtensionParam(
                    "scale",
                    1.0,
                    "depth multiplier (a coordinate step of 0.01 is 0.01 % of depth)",
                    positive=True,
                    fit=(LINEAR, 0.01),
                    fit_start=1.0,
                ),
            ),
        ),  # fmt: skip
        ExtensionSchema(
            "disparity_offset",
            "reference recorded at a wrong distance: d' = d + offset_px",
            (
                ExtensionParam(
                    "offset_px",
                    0.0,
                    "disparity added to every pixel (the depth error grows like z^2)",
                    unit="px",
                    fit=(LINEAR, 0.1),
                    fit_start=0.0,
                ),
            ),
        ),  # fmt: skip
        ExtensionSchema(
            "lens_distortion",
            "radial distortion of the IR camera, uncorrected",
            (
                ExtensionParam("k1", 0.0, "radial coefficient k1 of normalised r^2", fit=(LINEAR, 0.05), fit_start=0.0),
                ExtensionParam("k2", 0.0, "radial coefficient k2 of normalised r^4", fit=(LINEAR, 0.05), fit_start=0.0),
            ),
        ),  # fmt: skip
        ExtensionSchema(
            "disparity_quantization",
            "the device reports disparity on a 1 / n px lattice",
            (
                ExtensionParam(
                    "steps_per_px", 8, "lattice steps per px, n (Kinect V1: 8)", least_integer=1, prefitted=True
                ),
                ExtensionParam(
                    "offset_px", 0.0, "lattice phase: d_k = offset_px + k / steps_per_px", unit="px", prefitted=True
                ),
                ExtensionParam(
                    "depth_rounding",
                    "none",
                    "floor: depth floored to whole mm, as PrimeSense's table",
                    choices=("none", "floor"),
                ),
                ExtensionParam(
                    "focal_px",
                    0.0,
                    "the focal length the lattice is defined at (the device's own: its depth values stay the "
                    "device's when the sensor's fx is recalibrated); 0: the sensor's fx",
                    unit="px",
                    nonnegative=True,
                ),
            ),
        ),  # fmt: skip
        ExtensionSchema(
            "ir_noise",
            "speckle Gamma(shape, scale) x image plus read noise, in 10-bit counts",
            (
                ExtensionParam(
                    "speckle_shape",
                    4.54,
                    "speckle Gamma shape (relative spread 1 / sqrt(shape))",
                    positive=True,
                    fit=(LOG, 1.0),
                    fit_start=20.0,
                ),
                ExtensionParam("speckle_scale", 0.196, "speckle Gamma scale", positive=True),
                ExtensionParam("read_mean_counts", -0.126, "read noise mean", unit="counts"),
                ExtensionParam(
                    "read_sigma_counts",
                    10.4,
                    "read noise std",
                    unit="counts",
                    positive=True,
                    fit=(LOG, 1.0),
                    fit_start=2.0,
                ),
                ExtensionParam(
                    "counts_per_unit", 500.0, "exposure: counts per intensity unit", unit="counts", positive=True
                ),
                ExtensionParam("full_scale_counts", 0.0, "ADC full scale (a soft clip); 0: no clipping", unit="counts"),
            ),
        ),  # fmt: skip
        ExtensionSchema(
            "pattern_blur",
            "defocus of the projected pattern",
            (
                ExtensionParam(
                    "sigma_px",
                    0.5,
                    "Gaussian blur std of the IR image",
                    unit="px",
                    positive=True,
                    fit=(LOG, 1.0),
                    fit_start=0.5,
                ),
            ),
        ),  # fmt: skip
        ExtensionSchema(
            "ambient_ir",
            "contrast loss: I' = (I + level mean(I)) / (1 + level)",
            (
                ExtensionParam(
                    "level",
                    0.5,
                    "ambient IR as a share of the frame's mean",
                    positive=True,
                    fit=(LOG, 1.0),
                    fit_start=0.1,
                ),
            ),
        ),  # fmt: skip
        ExtensionSchema(
            "temporal_drift",
            "depth scale drifting with time: z' = z (1 + rate_per_min t)",
            (
                ExtensionParam(
                    "rate_per_min",
                    0.0,
                    "relative depth change per minute since the capture started",
                    unit="1/min",
                    fit=(LINEAR, 0.001),
                    fit_start=0.0,
                ),
            ),
        ),  # fmt: skip
        ExtensionSchema("depth_distortion_field", "smooth per-pixel depth multiplier z' = m(u, v) z", _knots()),
        ExtensionSchema(
            "unit_distortion",
            "one unit's smooth disparity error: d' = d + sigma_px F(u, v), F a seeded smooth field",
            (
                ExtensionParam("unit_seed", 0, "which unit: the seed of its field's draw", least_integer=0),
                ExtensionParam("sigma_px", 0.09, "the field's std over the image", unit="px"),
                ExtensionParam(
                    "length", 0.065, "the field's correlation length, a share of the image width", positive=True
                ),
            ),
            candidate=False,
        ),  # fmt: skip
    )
}


def validate_block(name: str, block: dict[str, Any], source: str) -> dict[str, Any]:
    """Check the sensor file's ``extensions.NAME`` block; returns its parameters with defaults filled in.

    Values keep the type the file gave them (an int stays an int), so a file reads back to an equal config.

    Raises:
        ConfigError: naming ``source`` and ``extensions.NAME.KEY``.
    """
    field = f"extensions.{name}"
    if name not in EXTENSIONS:
        raise ConfigError(source, field, f"unknown extension (known: {', '.join(sorted(EXTENSIONS))})")
    schema = EXTENSIONS[name]
    defaults = schema.defaults
    unknown = sorted(set(block) - set(defaults))
    if unknown:
        raise ConfigError(source, f"{field}.{unknown[0]}", f"unknown key (allowed: {', '.join(defaults)})")
    out = dict(defaults)
    for key, value in block.items():
        default, at = defaults[key], f"{field}.{key}"
        if isinstance(default, bool | str):
            if type(value) is not type(default):
                raise ConfigError(source, at, f"expected {type(default).__name__}, got {brief(value)}")
        elif isinstance(value, bool) or not isinstance(value, int | float) or not finite(value):
            raise ConfigError(source, at, f"expected a finite number, got {brief(value)}")
        elif schema.param(key).positive and value <= 0:
            raise ConfigError(source, at, f"must be > 0, got {brief(value)}")
        elif schema.param(key).nonnegative and value < 0:
            raise ConfigError(source, at, f"must be >= 0, got {brief(value)}")
        out[key] = value
    for p in schema.params:
        value, at = out[p.key], f"{field}.{p.key}"
        if p.least_integer is not None and (not isinstance(value, int) or value < p.least_integer):
            raise ConfigError(source, at, f"must be an integer >= {p.least_integer}, got {value!r}")
        if p.choices is not None and value not in p.choices:
            raise ConfigError(source, at, f"must be one of {', '.join(p.choices)}")
    return out


def extension_key_rows() -> list[tuple[str, str, str, str]]:
    """(file key, default, unit, meaning) of every extension parameter, ``extensions.NAME.KEY``."""
    rows = []
    for e in EXTENSIONS.values():
        for p in e.params:
            default = f"{p.default:g}" if isinstance(p.default, float) else str(p.default)
            extra = f" (one of {', '.join(p.choices)})" if p.choices else (" (> 0)" if p.positive else "")
            rows.append((f"extensions.{e.name}.{p.key}", default, p.unit, f"{e.name}: {p.doc}{extra}"))
    return rows
