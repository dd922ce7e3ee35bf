"""Sensor and scene files (DESIGN section 4) loaded into typed, validated, frozen dataclasses.

YAML is read with a bounded ``yaml.SafeLoader`` (``dds_model.base.yaml_reader``); unknown keys are rejected by
name; every error names the file and the field, quoting at most a few dozen characters of a value.
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from dds_model.base.errors import ConfigError, brief
from dds_model.base.yaml_reader import read_yaml

PRIMITIVES = ("plane", "box", "sphere", "cylinder")
PRIMITIVE_SIZE_LEN = {"plane": 2, "box": 3, "sphere": 1, "cylinder": 2}
POSTPROCESS_KINDS = ("none", "normal", "conv")
PATTERN_SOURCES = ("generate", "image")
# An object's name becomes a file name in a capture folder (meshes/NAME.ply): a plain name, never a path.
OBJECT_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
# Upper bounds, checked on load before anything is allocated (a width of 1e9 would ask for gigabytes first).
MAX_IMAGE_SIDE_PX = 16384  # a camera image's or a pattern's width or height
MAX_IMAGE_PIXELS = 4096 * 4096  # width x height of either; the presets are 640 x 480 and 1024 x 1280
MAX_HIDDEN = 1024  # filters of the conv post-process's hidden layer (A.1 uses 32)
MAX_WINDOW_PX = 1024.0  # the local soft-argmax window's std: beyond the image it is the full soft-argmax anyway
MAX_BETA = 1e6  # softargmax inverse temperature (the presets use 15 and 25): beta * ZNCC must stay a float32
MAX_EXTENT_M = 1e4  # any length, size or coordinate of a scene, pose or trajectory, metres
MAX_ANGLE_DEG = 1e4  # any angle of a pose


def _finite(x: int | float) -> bool:
    """A finite number that a float holds (an int of 400 digits is not one)."""
    try:
        return math.isfinite(x)
    except OverflowError:
        return False


class Fields:
    """Reads one YAML mapping, tracking which keys were used so the rest can be rejected by name (also the launch
    files' reader, ``dds_node.fields``). ``...`` as a default marks a required field."""

    def __init__(self, data: Any, source: Path | str, prefix: str):
        self.source, self.prefix = source, prefix
        if not isinstance(data, dict):
            raise ConfigError(source, prefix or "(top level)", f"expected a mapping, got {type(data).__name__}")
        self.data, self.used = data, set()

    def path(self, key: str) -> str:
        return f"{self.prefix}.{key}" if self.prefix else key

    def error(self, key: str, message: str) -> ConfigError:
        return ConfigError(self.source, self.path(key), message)

    def has(self, key: str) -> bool:
        return key in self.data

    def raw(self, key: str, default: Any = ..., *, required: bool = True) -> Any:
        self.used.add(key)
        if key not in self.data:
            if default is ... and required:
                raise self.error(key, "missing required field")
            return None if default is ... else default
        return self.data[key]

    def number(self, key: str, default: Any = ..., *, lo=None, hi=None, lo_open=False, integer=False) -> Any:
        v = self.raw(key, default)
        if v is default and default is not ...:
            return v
        if isinstance(v, bool) or not isinstance(v, int | float) or (integer and not isinstance(v, int)):
            kind = "an integer" if integer else "a number"
            raise self.error(key, f"expected {kind}, got {brief(v)}")
        if not _finite(v):
            raise self.error(key, f"must be finite, got {brief(v)}")
        if lo is not None and (v < lo or (lo_open and v == lo)):
            raise self.error(key, f"must be {'>' if lo_open else '>='} {lo}, got {brief(v)}")
        if hi is not None and v > hi:
            raise self.error(key, f"must be <= {hi}, got {brief(v)}")
        return int(v) if integer else float(v)

    def string(self, key: str, default: Any = ..., choices: tuple[str, ...] | None = None) -> Any:
        v = self.raw(key, default)
        if v is default and default is not ...:
            return v
        if not isinstance(v, str):
            raise self.error(key, f"expected a string, got {brief(v)}")
        if choices is not None and v not in choices:
            raise self.error(key, f"must be one of {', '.join(choices)}; got {brief(v)}")
        return v

    def boolean(self, key: str, default: Any = ...) -> Any:
        v = self.raw(key, default)
        if not isinstance(v, bool):
            raise self.error(key, f"expected true or false, got {brief(v)}")
        return v

    def vector(self, key: str, length: int, default: Any = ..., *, positive=False, bound=None, integer=False) -> Any:
        """A list of ``length`` finite numbers (> 0 with ``positive``; at most ``bound`` in magnitude; integers
        with ``integer``), as a tuple of floats (ints with ``integer``)."""
        v = self.raw(key, default)
        if v is default and default is not ...:
            return v
        kind = int if integer else int | float
        bad = not isinstance(v, list | tuple) or len(v) != length
        bad = bad or any(isinstance(x, bool) or not isinstance(x, kind) or not _finite(x) for x in v)
        if bad:
            what = "integers" if integer else "finite numbers"
            raise self.error(key, f"expected a list of {length} {what}, got {brief(v)}")
        if positive and any(x <= 0 for x in v):
            raise self.error(key, f"every entry must be > 0, got {brief(v)}")
        if bound is not None and any(abs(x) > bound for x in v):
            raise self.error(key, f"every entry must be at most {bound:g} in magnitude, got {brief(v)}")
        return tuple(int(x) if integer else float(x) for x in v)

    def sub(self, key: str, *, required: bool = True) -> Fields | None:
        v = self.raw(key, None if not required else ..., required=required)
        if v is None:
            return None
        return type(self)(v, self.source, self.path(key))

    def done(self) -> None:
        unknown = sorted(set(map(str, self.data)) - self.used)
        if unknown:
            raise self.error(unknown[0], f"unknown key (allowed: {', '.join(sorted(self.used))})")


# ----------------------------------------------------------------------------------------------------------- sensor


@dataclass(frozen=True)
class PatternConfig:
    """The emitter's dot pattern and projection."""

    source: str = "generate"  # "generate" (Kinect-like statistics) or "image" (a file, e.g. the real Kinect pattern)
    path: str | None = None  # image file for source "image" (absolute, or relative to the sensor file when loaded)
    width_px: int = 633  # pattern resolution, one pixel per spot cell (generated patterns)
    height_px: int = 495
    tiles: tuple[int, int] = (3, 3)  # (rows, cols) of identical tiles (generated patterns)
    fill: float = 0.11  # share of bright spot cells, 0..1 (generated patterns)
    min_gap_cells: int = 0  # dark cells kept between any two spots (generated; the real Kinect pattern has 1)
    seed: int = 0  # generator seed
    focal_px: float = 460.0  # emitter focal length in pattern pixels: sets its field of view (wider than the camera's)


@dataclass(frozen=True)
class NoiseConfig:
    """Reparameterised IR noise f_n(I) = I + eps * sigma_n + mu_n (paper 3.1), in IR intensity units."""

    mu_n: float = 0.0
    sigma_n: float = 0.0


@dataclass(frozen=True)
class PostprocessConfig:
    """Post-processing of the depth map (paper 3.1.1, A.1)."""

    kind: str = "none"  # none | normal (z + eps * sigma_m) | conv (two-layer residual conv net of A.1)
    sigma_m: float = 0.0  # std of the normal depth noise, metres (kind "normal")
    hidden: int = 32  # conv filters of the 5x5 layer (kind "conv")


@dataclass(frozen=True)
class MatchingConfig:
    """Soft block matching settings beyond the paper's w, beta, n_sub."""

    window_px: float = 2.0  # local soft-argmax: Gaussian window (std, px) around the peak; 0 = paper's full softargmax
    min_zncc: float = 0.6  # a pixel is valid only if its best ZNCC reaches this, -1..1 (rejects shadow, no texture)
    band_rows: int = 48  # rows per matching band (A.2); bounds memory to band_rows x W x N_d x n_sub floats
    zbuffer_range: bool = False  # restrict the disparity search to the scene's z-buffer range (paper 3.1.1)
    eps: float = 1e-10  # added to the ZNCC variance product; both images are standardised first, so unitless


@dataclass(frozen=True)
class SensorConfig:
    """A structured-light depth sensor (DESIGN section 2 and 4). Lengths in metres, pixels in px."""

    name: str
    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    baseline_m: float  # emitter at +baseline along the camera's x axis
    z_min_m: float
    z_max_m: float
    block_size_px: int  # odd block width w
    eta_c: float  # emitter intensity factor; falloff eta_c / z_e^2 with z_e in mm (paper A.3)
    xi_m: float  # shadow bias xi (eq. 4)
    beta: float  # softargmax inverse temperature
    n_sub: int  # sub-pixel refinement level: candidates every 1 / n_sub px
    shadow_softness_m: float = 0.001  # tau in sigmoid((z_e - z_hat - xi) / tau)
    ambient: float = 0.0  # ambient IR added to every pixel, intensity units
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    pattern: PatternConfig = field(default_factory=PatternConfig)
    matching: MatchingConfig = field(default_factory=MatchingConfig)
    postprocess: PostprocessConfig = field(default_factory=PostprocessConfig)
    extensions: dict[str, dict[str, Any]] = field(default_factory=dict)  # enabled model extensions (extensions/)
    source: str = ""  # the file this came from (for messages)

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


MAX_PATTERN_GAP_CELLS = 8


def _parse_pattern(f: Fields, base_dir: Path) -> PatternConfig:
    src = f.string("source", "generate", PATTERN_SOURCES)
    path = f.string("path", None)
    if src == "image":
        if path is None:
            raise f.error("path", "missing required field (pattern source is image)")
        p = Path(path)
        p = p if p.is_absolute() else (base_dir / p)
        if not p.is_file():
            raise f.error("path", "cannot read pattern image (no such file, or not a file)")
        path = str(p.resolve())
    tiles = f.vector("tiles", 2, (3, 3), positive=True, integer=True)
    width = f.number("width_px", 633, lo=8, hi=MAX_IMAGE_SIDE_PX, integer=True)
    height = f.number("height_px", 495, lo=8, hi=MAX_IMAGE_SIDE_PX, integer=True)
    if width * height > MAX_IMAGE_PIXELS:
        raise f.error("width_px", f"width_px x height_px must be at most {MAX_IMAGE_PIXELS}, got {width} x {height}")
    if tiles[0] > height or tiles[1] > width:
        raise f.error("tiles", f"(rows, cols) must be at most the pattern's {height} x {width} cells, got {tiles}")
    cfg = PatternConfig(
        source=src,
        path=path,
        width_px=width,
        height_px=height,
        tiles=tiles,
        fill=f.number("fill", 0.11, lo=0.0, hi=1.0, lo_open=True),
        min_gap_cells=f.number("min_gap_cells", 0, lo=0, hi=MAX_PATTERN_GAP_CELLS, integer=True),
        seed=f.number("seed", 0, lo=0, integer=True),
        focal_px=f.number("focal_px", 460.0, lo=0.0, lo_open=True, hi=1e6),
    )
    # Random sequential addition with a gap g jams near 0.7 / (g + 1)^2 of the cells; 0.6 / (g + 1)^2 is always reached.
    most = 0.6 / (cfg.min_gap_cells + 1) ** 2
    if cfg.source == "generate" and cfg.min_gap_cells and cfg.fill > most:
        raise f.error("fill", f"at most {most:.3g} with min_gap_cells {cfg.min_gap_cells}, got {cfg.fill}")
    f.done()
    return cfg


def parse_sensor(data: Any, source: Path | str, base_dir: Path | None = None) -> SensorConfig:
    """Validate a sensor mapping (as read from YAML) into a SensorConfig.

    Raises:
        ConfigError: naming ``source`` and the offending field.
    """
    base_dir = base_dir or Path(source).parent
    f = Fields(data, source, "")
    name = f.string("name")
    img = f.sub("image")
    width = img.number("width_px", lo=16, hi=MAX_IMAGE_SIDE_PX, integer=True)
    height = img.number("height_px", lo=16, hi=MAX_IMAGE_SIDE_PX, integer=True)
    if width * height > MAX_IMAGE_PIXELS:
        raise img.error("width_px", f"width_px x height_px must be at most {MAX_IMAGE_PIXELS}, got {width} x {height}")
    img.done()
    k = f.sub("intrinsics")
    fx = k.number("fx_px", lo=0.0, lo_open=True, hi=1e6)
    fy = k.number("fy_px", lo=0.0, lo_open=True, hi=1e6)
    cx = k.number("cx_px", (width - 1) / 2.0)
    cy = k.number("cy_px", (height - 1) / 2.0)
    k.done()
    baseline = f.number("baseline_m", lo=0.0, lo_open=True, hi=MAX_EXTENT_M)
    rng = f.sub("depth_range_m")
    z_min = rng.number("min", lo=0.0, lo_open=True, hi=MAX_EXTENT_M)
    z_max = rng.number("max", lo=0.0, lo_open=True, hi=MAX_EXTENT_M)
    if z_min >= z_max:
        raise rng.error("min", f"must be < depth_range_m.max ({z_max}), got {z_min}")
    rng.done()
    w = f.number("block_size_px", lo=3, hi=255, integer=True)
    if w % 2 == 0:
        raise f.error("block_size_px", f"must be odd (the block is centred on its pixel), got {w}")
    eta_c = f.number("eta_c", lo=0.0, lo_open=True)
    xi = f.number("xi_m")
    beta = f.number("beta", lo=0.0, lo_open=True, hi=MAX_BETA)
    n_sub = f.number("n_sub", lo=1, hi=16, integer=True)
    tau = f.number("shadow_softness_m", 0.001, lo=0.0, lo_open=True)
    ambient = f.number("ambient", 0.0, lo=0.0)

    noise = NoiseConfig()
    if (nf := f.sub("noise", required=False)) is not None:
        noise = NoiseConfig(mu_n=nf.number("mu_n", 0.0), sigma_n=nf.number("sigma_n", 0.0, lo=0.0))
        nf.done()
    pattern = PatternConfig()
    if (pf := f.sub("pattern", required=False)) is not None:
        pattern = _parse_pattern(pf, base_dir)
    matching = MatchingConfig()
    if (mf := f.sub("matching", required=False)) is not None:
        matching = MatchingConfig(
            window_px=mf.number("window_px", 2.0, lo=0.0, hi=MAX_WINDOW_PX),
            min_zncc=mf.number("min_zncc", 0.6, lo=-1.0, hi=1.0),
            band_rows=mf.number("band_rows", 48, lo=1, hi=MAX_IMAGE_SIDE_PX, integer=True),
            zbuffer_range=mf.boolean("zbuffer_range", False),
            eps=mf.number("eps", 1e-10, lo=0.0, lo_open=True),
        )
        mf.done()
    post = PostprocessConfig()
    if (qf := f.sub("postprocess", required=False)) is not None:
        post = PostprocessConfig(
            kind=qf.string("kind", "none", POSTPROCESS_KINDS),
            sigma_m=qf.number("sigma_m", 0.0, lo=0.0),
            hidden=qf.number("hidden", 32, lo=1, hi=MAX_HIDDEN, integer=True),
        )
        qf.done()
    extensions = {}
    if (ef := f.sub("extensions", required=False)) is not None:
        from dds_model.sim.extensions import validate_block

        for key in ef.data:
            block = ef.raw(key)
            if not isinstance(block, dict):
                raise ef.error(key, f"expected a mapping of parameters, got {brief(block)}")
            extensions[str(key)] = validate_block(str(key), block, str(source))
        ef.done()
    f.done()
    cfg = SensorConfig(
        name=name,
        width_px=width,
        height_px=height,
        fx_px=fx,
        fy_px=fy,
        cx_px=cx,
        cy_px=cy,
        baseline_m=baseline,
        z_min_m=z_min,
        z_max_m=z_max,
        block_size_px=w,
        eta_c=eta_c,
        xi_m=xi,
        beta=beta,
        n_sub=n_sub,
        shadow_softness_m=tau,
        ambient=ambient,
        noise=noise,
        pattern=pattern,
        matching=matching,
        postprocess=post,
        extensions=extensions,
        source=str(source),
    )
    fb = cfg.focal_baseline
    if fb / z_min > width:  # checked before disparity_range rounds it (1e-30 m would overflow)
        raise ConfigError(source, "depth_range_m.min", f"gives disparities beyond the image's {width} px (f*b/z_min = "
                          f"{fb / z_min:.4g}); the nearest depth must be at least {fb / width:.4g} m")  # fmt: skip
    d_min, d_max = cfg.disparity_range
    if d_min < 1:
        raise ConfigError(source, "depth_range_m.max", f"gives a disparity below 1 px (f*b/z_max = {d_min})")
    if w >= min(width, height):
        raise ConfigError(source, "block_size_px", f"must be smaller than the image ({width} x {height}), got {w}")
    return cfg


def load_sensor(path: str | Path) -> SensorConfig:
    """Load and validate a sensor file (DESIGN section 4). Raises ConfigError naming the file and field."""
    path = Path(path)
    return parse_sensor(read_yaml(path), path, path.parent)


def sensor_to_dict(cfg: SensorConfig) -> dict[str, Any]:
    """The inverse of parse_sensor: a plain mapping that ``parse_sensor`` reads back to an equal config."""
    p = cfg.pattern
    pattern: dict[str, Any] = {"source": p.source, "focal_px": p.focal_px}
    if p.source == "image":
        pattern["path"] = p.path
    else:
        pattern.update(width_px=p.width_px, height_px=p.height_px, tiles=list(p.tiles), fill=p.fill, seed=p.seed)
        if p.min_gap_cells:
            pattern["min_gap_cells"] = p.min_gap_cells
    out = {
        "name": cfg.name,
        "image": {"width_px": cfg.width_px, "height_px": cfg.height_px},
        "intrinsics": {"fx_px": cfg.fx_px, "fy_px": cfg.fy_px, "cx_px": cfg.cx_px, "cy_px": cfg.cy_px},
        "baseline_m": cfg.baseline_m,
        "depth_range_m": {"min": cfg.z_min_m, "max": cfg.z_max_m},
        "block_size_px": cfg.block_size_px,
        "eta_c": cfg.eta_c,
        "xi_m": cfg.xi_m,
        "beta": cfg.beta,
        "n_sub": cfg.n_sub,
        "shadow_softness_m": cfg.shadow_softness_m,
        "ambient": cfg.ambient,
        "noise": dataclasses.asdict(cfg.noise),
        "pattern": pattern,
        "matching": dataclasses.asdict(cfg.matching),
        "postprocess": dataclasses.asdict(cfg.postprocess),
    }
    if cfg.extensions:
        out["extensions"] = {k: dict(v) for k, v in cfg.extensions.items()}
    return out


def save_sensor(cfg: SensorConfig, path: str | Path) -> None:
    """Write ``cfg`` as a sensor file that load_sensor reads back unchanged (atomically: no half-written file)."""
    from dds_model.base.atomic import atomic_write

    text = yaml.safe_dump(sensor_to_dict(cfg), sort_keys=False)
    atomic_write(path, lambda tmp: tmp.write_text(text))


# ------------------------------------------------------------------------------------------------------------ scene


@dataclass(frozen=True)
class Pose:
    """Object-to-world (or camera-to-world) rigid transform."""

    translation: tuple[float, float, float] = (0.0, 0.0, 0.0)  # metres
    rotation_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)  # roll, pitch, yaw; R = Rz Ry Rx


@dataclass(frozen=True)
class SceneObject:
    """One object of a scene file: a primitive or a mesh file."""

    name: str
    primitive: str | None  # plane | box | sphere | cylinder, or None for a mesh
    size: tuple[float, ...]  # plane [w, h]; box [x, y, z]; sphere [r]; cylinder [r, h], metres
    mesh: str | None  # absolute path of the mesh file (resolved against the scene file's folder)
    scale: float  # multiplies mesh vertices before the pose
    pose: Pose
    reflectance: float  # IR albedo, 0..1


@dataclass(frozen=True)
class SceneConfig:
    """A scene file: objects in the world frame."""

    objects: tuple[SceneObject, ...]
    source: str = ""


def _parse_pose(f: Fields | None) -> Pose:
    if f is None:
        return Pose()
    pose = Pose(
        translation=f.vector("translation", 3, (0.0, 0.0, 0.0), bound=MAX_EXTENT_M),
        rotation_rpy_deg=f.vector("rotation_rpy_deg", 3, (0.0, 0.0, 0.0), bound=MAX_ANGLE_DEG),
    )
    f.done()
    return pose


def object_name_problem(name: str) -> str | None:
    """Why ``name`` cannot name an object (its files in a capture folder are named after it); None when it can."""
    if OBJECT_NAME.fullmatch(name) and ".." not in name:
        return None
    return (
        "must be 1 to 64 letters, digits, '_', '.' or '-', starting with a letter or digit and without '..' "
        f"(it names the object's files in a capture folder); got {brief(name)}"
    )


def parse_scene(data: Any, source: Path | str, base_dir: Path | None = None) -> SceneConfig:
    """Validate a scene mapping into a SceneConfig (mesh paths resolved; the files are checked to exist).

    Raises:
        ConfigError: naming ``source`` and the offending field (e.g. ``objects[2].mesh``).
    """
    base_dir = base_dir or Path(source).parent
    top = Fields(data, source, "")
    items = top.raw("objects")
    if not isinstance(items, list) or not items:
        raise top.error("objects", "expected a non-empty list of objects")
    top.done()
    objects = []
    seen: dict[str, int] = {}
    for i, item in enumerate(items):
        f = Fields(item, source, f"objects[{i}]")
        name = f.string("name", f"object_{i}")
        if (problem := object_name_problem(name)) is not None:
            raise f.error("name", problem)
        if name in seen:
            raise f.error("name", f"duplicate name {brief(name)} (objects[{seen[name]}] has it); names must be unique")
        seen[name] = i
        has_mesh, has_prim = f.has("mesh"), f.has("primitive")
        if has_mesh == has_prim:
            raise f.error("primitive", "give exactly one of primitive or mesh")
        prim, size, mesh, scale = None, (), None, 1.0
        if has_prim:
            prim = f.string("primitive", choices=PRIMITIVES)
            size = f.vector("size", PRIMITIVE_SIZE_LEN[prim], positive=True, bound=MAX_EXTENT_M)
        else:
            rel = f.string("mesh")
            p = Path(rel)
            p = p if p.is_absolute() else base_dir / p
            if not p.is_file():
                # The same words whatever the reason: a scene file must not tell whether some path exists.
                raise f.error("mesh", f"cannot read mesh {p.resolve()} (no such file, or not a file)")
            mesh = str(p.resolve())
            scale = f.number("scale", 1.0, lo=0.0, lo_open=True, hi=MAX_EXTENT_M)
        pose = _parse_pose(f.sub("pose", required=False))
        reflectance = 0.8
        if (mf := f.sub("material", required=False)) is not None:
            reflectance = mf.number("reflectance", 0.8, lo=0.0, hi=1.0)
            mf.done()
        f.done()
        objects.append(SceneObject(name, prim, size, mesh, scale, pose, reflectance))
    return SceneConfig(objects=tuple(objects), source=str(source))


def load_scene(path: str | Path) -> SceneConfig:
    """Load and validate a scene file (DESIGN section 4). Raises ConfigError naming the file and field."""
    path = Path(path)
    return parse_scene(read_yaml(path), path, path.parent)


def scene_to_dict(scene: SceneConfig, mesh_paths: dict[str, str] | None = None) -> dict[str, Any]:
    """A plain mapping for a scene file; ``mesh_paths`` maps an object's name to the mesh path to write."""
    objs = []
    for o in scene.objects:
        d: dict[str, Any] = {"name": o.name}
        if o.primitive is not None:
            d.update(primitive=o.primitive, size=list(o.size))
        else:
            d.update(mesh=(mesh_paths or {}).get(o.name, o.mesh), scale=o.scale)
        d["pose"] = {"translation": list(o.pose.translation), "rotation_rpy_deg": list(o.pose.rotation_rpy_deg)}
        d["material"] = {"reflectance": o.reflectance}
        objs.append(d)
    return {"objects": objs}
