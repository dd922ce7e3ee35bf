"""The sensor file (docs/formats.md): ``SensorConfig`` and its parts, each field described once (schema.py),
and the rules across fields with their messages. Lengths in metres, pixels in px."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from dds_model.base.errors import ConfigError, brief
from dds_model.base.yaml_reader import read_yaml
from dds_model.config.extensions import extension_key_rows, validate_block
from dds_model.config.schema import (
    Fields,
    boolean,
    integer,
    key_rows,
    number,
    read_settings,
    section,
    settings_to_dict,
    string,
    vector,
)

POSTPROCESS_KINDS = ("none", "normal", "conv")
PATTERN_SOURCES = ("generate", "image")
# Upper bounds, checked on load before anything is allocated (a width of 1e9 would ask for gigabytes first).
MAX_IMAGE_SIDE_PX = 16384  # a camera image's or a pattern's width or height
MAX_IMAGE_PIXELS = 4096 * 4096  # width x height of either; the presets are 640 x 480 and 1024 x 1280
MAX_HIDDEN = 1024  # filters of the conv post-process's hidden layer (A.1 uses 32)
MAX_WINDOW_PX = 1024.0  # the local soft-argmax window's std: beyond the image it is the full soft-argmax anyway
MAX_BETA = 1e6  # softargmax inverse temperature (the presets use 15 and 25): beta * ZNCC must stay a float32
MAX_EXTENT_M = 1e4  # any length, size or coordinate of a scene, pose or trajectory, metres
MAX_ANGLE_DEG = 1e4  # any angle of a pose
MAX_PATTERN_GAP_CELLS = 8


def _generated(p: PatternConfig) -> bool:
    return p.source == "generate"


@dataclass(frozen=True)
class PatternConfig:
    """The emitter's dot pattern and projection."""

    source: str = string("generate: Kinect-like statistics; image: a file (e.g. the real Kinect pattern)", "generate",
                         choices=PATTERN_SOURCES)  # fmt: skip
    path: str | None = string("the image file for source image (relative to the sensor file)", None,
                              save_if=lambda p: p.source == "image")  # fmt: skip
    width_px: int = integer("pattern width, one pixel per spot cell (generated)", 633, unit="px", lo=8,
                            hi=MAX_IMAGE_SIDE_PX, save_if=_generated)  # fmt: skip
    height_px: int = integer("pattern height (generated)", 495, unit="px", lo=8, hi=MAX_IMAGE_SIDE_PX,
                             save_if=_generated)  # fmt: skip
    tiles: tuple[int, int] = vector("(rows, cols) of identical tiles (generated)", 2, (3, 3), positive=True,
                                    integer=True, save_if=_generated)  # fmt: skip
    fill: float = number("share of bright spot cells, in (0, 1] (generated)", 0.11, lo=0.0, hi=1.0, lo_open=True,
                         save_if=_generated)  # fmt: skip
    min_gap_cells: int = integer("dark cells kept between any two spots (generated; the real Kinect pattern has 1)", 0,
                                 lo=0, hi=MAX_PATTERN_GAP_CELLS,
                                 save_if=lambda p: _generated(p) and p.min_gap_cells != 0)  # fmt: skip
    seed: int = integer("generator seed", 0, lo=0, save_if=_generated)
    focal_px: float = number("emitter focal length in pattern pixels: its field of view (wider than the camera's)",
                             460.0, unit="px", lo=0.0, lo_open=True, hi=1e6)  # fmt: skip


@dataclass(frozen=True)
class NoiseConfig:
    """Reparameterised IR noise f_n(I) = I + eps * sigma_n + mu_n (paper 3.1), in IR intensity units."""

    mu_n: float = number("mean of the IR noise f_n", 0.0, unit="intensity")
    sigma_n: float = number("std of the IR noise f_n", 0.0, unit="intensity", lo=0.0)


@dataclass(frozen=True)
class PostprocessConfig:
    """Post-processing of the depth map (paper 3.1.1, A.1)."""

    kind: str = string("none; normal: z + eps * sigma_m; conv: the two-layer residual conv net of A.1", "none",
                       choices=POSTPROCESS_KINDS)  # fmt: skip
    sigma_m: float = number("std of the normal depth noise (kind normal)", 0.0, unit="m", lo=0.0)
    hidden: int = integer("conv filters of the 5x5 layer (kind conv)", 32, lo=1, hi=MAX_HIDDEN)


@dataclass(frozen=True)
class MatchingConfig:
    """Soft block matching settings beyond the paper's w, beta, n_sub."""

    window_px: float = number("local soft-argmax: Gaussian window std around the peak; 0: the paper's full one", 2.0,
                              unit="px", lo=0.0, hi=MAX_WINDOW_PX)  # fmt: skip
    min_zncc: float = number("a pixel is valid only if its best ZNCC reaches this (rejects shadow, no texture)", 0.6,
                             lo=-1.0, hi=1.0)  # fmt: skip
    band_rows: int = integer("rows per matching band (A.2): memory is band_rows x W x N_d x n_sub floats", 48, lo=1,
                             hi=MAX_IMAGE_SIDE_PX)  # fmt: skip
    zbuffer_range: bool = boolean("search only the scene's z-buffer range of disparities (paper 3.1.1)", False)
    zbuffer_local_px: float = number("with zbuffer_range: each pixel searches only the z-buffer range of its own "
                                     "block, widened by this much on both sides (matching_torch.candidate_spans); 0: "
                                     "the frame's range for every pixel", 0.0, unit="px", lo=0.0, hi=MAX_WINDOW_PX,
                                     save_if=lambda m: m.zbuffer_local_px != 0)  # fmt: skip
    eps: float = number("added to the ZNCC variance product (both images standardised first)", 1e-10, lo=0.0,
                        lo_open=True)  # fmt: skip
    slope_window_px: int = integer("later passes' odd window: re-centre each block's disparity on the disparity slope "
                                   "fitted over it (sim/recentre.py), or with slanted_rematch re-match along the "
                                   "plane; 0: off", 0, unit="px", lo=0, hi=255,
                                   save_if=lambda m: m.slope_window_px != 0)  # fmt: skip
    slanted_rematch: bool = boolean("re-match steep surfaces with blocks slanted along the disparity plane fitted over "
                                    "slope_window_px, in place of the re-centring (sim/slanted_rematch.py)", False,
                                    save_if=lambda m: m.slanted_rematch)  # fmt: skip


@dataclass(frozen=True)
class ColorConfig:
    """The RGB camera beside the IR camera (docs/formats.md, "Colour"). The defaults are a Kinect V1's: NYU Depth
    V2's published calibration of its RGB camera (RGBDemo; 640 x 480), 25.03 mm from the IR camera towards the
    projector."""

    enabled: bool = boolean("render the RGB camera (rgb/ in a capture folder, the node's colour stream)", False)
    width_px: int = integer("colour image width", 640, key="image.width_px", unit="px", lo=16, hi=MAX_IMAGE_SIDE_PX)
    height_px: int = integer("colour image height", 480, key="image.height_px", unit="px", lo=16,
                             hi=MAX_IMAGE_SIDE_PX)  # fmt: skip
    fx_px: float = number("colour focal length along x", 518.8579, key="intrinsics.fx_px", unit="px", lo=0.0,
                          lo_open=True, hi=1e6)  # fmt: skip
    fy_px: float = number("colour focal length along y", 519.4696, key="intrinsics.fy_px", unit="px", lo=0.0,
                          lo_open=True, hi=1e6)  # fmt: skip
    cx_px: float = number("colour principal point x", 325.5824, key="intrinsics.cx_px", unit="px")
    cy_px: float = number("colour principal point y", 253.7362, key="intrinsics.cy_px", unit="px")
    translation_m: tuple[float, float, float] = vector(
        "the colour camera's centre in the IR camera's optical frame (x right, y down, z forward)", 3,
        (0.02503, 0.0, 0.0), unit="m", bound=1.0)  # fmt: skip
    rotation_rpy_deg: tuple[float, float, float] = vector(
        "the colour optical frame's rotation in the IR camera's (p_ir = R p_color + t; rpy as scene poses)", 3,
        (0.0, 0.0, 0.0), unit="deg", bound=180.0)  # fmt: skip


@dataclass(frozen=True)
class SensorConfig:
    """A structured-light depth sensor (docs/formats.md). Lengths in metres, pixels in px."""

    name: str = string("the sensor's name")
    width_px: int = integer("image width", key="image.width_px", unit="px", lo=16, hi=MAX_IMAGE_SIDE_PX)
    height_px: int = integer("image height", key="image.height_px", unit="px", lo=16, hi=MAX_IMAGE_SIDE_PX)
    fx_px: float = number("focal length along x", key="intrinsics.fx_px", unit="px", lo=0.0, lo_open=True, hi=1e6)
    fy_px: float = number("focal length along y", key="intrinsics.fy_px", unit="px", lo=0.0, lo_open=True, hi=1e6)
    cx_px: float = number("principal point x (default: the image centre)", key="intrinsics.cx_px", unit="px",
                          derive=lambda v: (v["width_px"] - 1) / 2.0)  # fmt: skip
    cy_px: float = number("principal point y (default: the image centre)", key="intrinsics.cy_px", unit="px",
                          derive=lambda v: (v["height_px"] - 1) / 2.0)  # fmt: skip
    baseline_m: float = number("emitter at +baseline along the camera's x axis", unit="m", lo=0.0, lo_open=True,
                               hi=MAX_EXTENT_M)  # fmt: skip
    z_min_m: float = number("nearest depth", key="depth_range_m.min", unit="m", lo=0.0, lo_open=True, hi=MAX_EXTENT_M)
    z_max_m: float = number("farthest depth", key="depth_range_m.max", unit="m", lo=0.0, lo_open=True,
                            hi=MAX_EXTENT_M)  # fmt: skip
    block_size_px: int = integer("block width w, odd", unit="px", lo=3, hi=255)
    eta_c: float = number("emitter intensity factor: falloff eta_c / z_e^2 with z_e in mm (paper A.3)", lo=0.0,
                          lo_open=True)  # fmt: skip
    xi_m: float = number("shadow bias xi (eq. 4)", unit="m")
    beta: float = number("softargmax inverse temperature", lo=0.0, lo_open=True, hi=MAX_BETA)
    n_sub: int = integer("sub-pixel refinement level: candidates every 1 / n_sub px", lo=1, hi=16)
    shadow_softness_m: float = number("tau in sigmoid((z_e - z_hat - xi) / tau)", 0.001, unit="m", lo=0.0,
                                      lo_open=True)  # fmt: skip
    ambient: float = number("ambient IR added to every pixel", 0.0, unit="intensity", lo=0.0)
    noise: NoiseConfig = section("IR noise f_n", NoiseConfig)
    pattern: PatternConfig = section("the emitter's pattern", PatternConfig)
    matching: MatchingConfig = section("soft block matching", MatchingConfig)
    postprocess: PostprocessConfig = section("depth post-processing", PostprocessConfig)
    color: ColorConfig = section("the RGB camera", ColorConfig, save_if=lambda c: c.color != ColorConfig())
    extensions: dict[str, dict[str, Any]] = section("enabled model extensions, NAME: {param: value}", dict,
                                                    save_if=lambda c: bool(c.extensions))  # fmt: skip
    source: str = ""  # the file this came from (for messages); not a file key

    @property
    def focal_baseline(self) -> float:
        """f * b in px * m."""
        return self.fx_px * self.baseline_m

    @property
    def disparity_range(self) -> tuple[int, int]:
        """(d_min, d_max) in px: [round(f b / z_max), round(f b / z_min)]."""
        fb = self.focal_baseline
        return int(round(fb / self.z_max_m)), int(round(fb / self.z_min_m))

    def replace(self, **changes) -> SensorConfig:
        return dataclasses.replace(self, **changes)

    def expected_response(self) -> SensorConfig:
        """This sensor without its unit's seeded static pattern (``unit_distortion``): the response units have on
        average, which a scan of another unit is fitted against (the inverse tasks)."""
        return self.replace(extensions={k: v for k, v in self.extensions.items() if k != "unit_distortion"})

    def with_color(self) -> SensorConfig:
        """This sensor with its colour camera switched on (``--color``, a launch file's ``outputs.color``)."""
        return self.replace(color=dataclasses.replace(self.color, enabled=True))


def _parse_pattern(f: Fields, base_dir: Path) -> PatternConfig:
    v = read_settings(PatternConfig, f)
    if v["source"] == "image":
        if v["path"] is None:
            raise f.error("path", "missing required field (pattern source is image)")
        p = Path(v["path"])
        p = p if p.is_absolute() else (base_dir / p)
        if not p.is_file():
            raise f.error("path", "cannot read pattern image (no such file, or not a file)")
        v["path"] = str(p.resolve())
    width, height, tiles = v["width_px"], v["height_px"], v["tiles"]
    if width * height > MAX_IMAGE_PIXELS:
        raise f.error("width_px", f"width_px x height_px must be at most {MAX_IMAGE_PIXELS}, got {width} x {height}")
    if tiles[0] > height or tiles[1] > width:
        raise f.error("tiles", f"(rows, cols) must be at most the pattern's {height} x {width} cells, got {tiles}")
    cfg = PatternConfig(**v)
    # Random sequential addition with a gap g jams near 0.7 / (g + 1)^2 of the cells; 0.6 / (g + 1)^2 is always reached.
    most = 0.6 / (cfg.min_gap_cells + 1) ** 2
    if cfg.source == "generate" and cfg.min_gap_cells and cfg.fill > most:
        raise f.error("fill", f"at most {most:.3g} with min_gap_cells {cfg.min_gap_cells}, got {cfg.fill}")
    return cfg


def _parse_extensions(f: Fields) -> dict[str, dict[str, Any]]:
    out = {}
    for key in f.data:
        block = f.raw(key)
        if not isinstance(block, dict):
            raise f.error(key, f"expected a mapping of parameters, got {brief(block)}")
        out[str(key)] = validate_block(str(key), block, str(f.source))
    f.done()
    return out


def parse_sensor(data: Any, source: Path | str, base_dir: Path | None = None) -> SensorConfig:
    """Validate a sensor mapping (as read from YAML) into a SensorConfig.

    Raises:
        ConfigError: naming ``source`` and the offending field.
    """
    base_dir = base_dir or Path(source).parent
    parsers = {"pattern": lambda pf: _parse_pattern(pf, base_dir), "extensions": _parse_extensions}
    v = read_settings(SensorConfig, Fields(data, source, ""), parsers)
    width, height = v["width_px"], v["height_px"]
    if width * height > MAX_IMAGE_PIXELS:
        raise ConfigError(source, "image.width_px", f"width_px x height_px must be at most {MAX_IMAGE_PIXELS}, got "
                          f"{width} x {height}")  # fmt: skip
    z_min, z_max = v["z_min_m"], v["z_max_m"]
    if z_min >= z_max:
        raise ConfigError(source, "depth_range_m.min", f"must be < depth_range_m.max ({z_max}), got {z_min}")
    w = v["block_size_px"]
    if w % 2 == 0:
        raise ConfigError(source, "block_size_px", f"must be odd (the block is centred on its pixel), got {w}")
    cfg = SensorConfig(**v, source=str(source))
    fb = cfg.focal_baseline
    if fb / z_min > width:  # checked before disparity_range rounds it (1e-30 m would overflow)
        raise ConfigError(source, "depth_range_m.min", f"gives disparities beyond the image's {width} px (f*b/z_min = "
                          f"{fb / z_min:.4g}); the nearest depth must be at least {fb / width:.4g} m")  # fmt: skip
    d_min, d_max = cfg.disparity_range
    if d_min < 1:
        raise ConfigError(source, "depth_range_m.max", f"gives a disparity below 1 px (f*b/z_max = {d_min})")
    sw = cfg.matching.slope_window_px
    if sw and (sw % 2 == 0 or sw <= w):
        raise ConfigError(source, "matching.slope_window_px", f"must be 0 or odd and larger than block_size_px ({w}), "
                          f"got {sw}")  # fmt: skip
    if cfg.matching.slanted_rematch and not sw:
        raise ConfigError(source, "matching.slanted_rematch", "needs matching.slope_window_px (the window its planes "
                          "are fitted over), which is 0")  # fmt: skip
    c = cfg.color
    if c.width_px * c.height_px > MAX_IMAGE_PIXELS:
        raise ConfigError(source, "color.image.width_px", f"width_px x height_px must be at most {MAX_IMAGE_PIXELS}, "
                          f"got {c.width_px} x {c.height_px}")  # fmt: skip
    if w >= min(width, height):
        raise ConfigError(source, "block_size_px", f"must be smaller than the image ({width} x {height}), got {w}")
    return cfg


def load_sensor(path: str | Path) -> SensorConfig:
    """Load and validate a sensor file (docs/formats.md). Raises ConfigError naming the file and field."""
    path = Path(path)
    return parse_sensor(read_yaml(path), path, path.parent)


def sensor_to_dict(cfg: SensorConfig) -> dict[str, Any]:
    """The inverse of parse_sensor: a plain mapping that ``parse_sensor`` reads back to an equal config."""
    return settings_to_dict(cfg)


def save_sensor(cfg: SensorConfig, path: str | Path) -> None:
    """Write ``cfg`` as a sensor file that load_sensor reads back unchanged (atomically: no half-written file)."""
    from dds_model.base.atomic import atomic_write

    text = yaml.safe_dump(sensor_to_dict(cfg), sort_keys=False)
    atomic_write(path, lambda tmp: tmp.write_text(text))


def sensor_key_table() -> list[str]:
    """The sensor file's keys as markdown table rows, ``| key | default | unit | meaning |`` (header first)."""
    rows = key_rows(SensorConfig) + extension_key_rows()
    return ["| key | default | unit | meaning |", "|---|---|---|---|"] + [
        "| `{}` | {} | {} | {} |".format(*row) for row in rows
    ]
