"""The scene file (docs/formats.md): objects in the world frame, each a primitive or a mesh file, with a pose and
an IR reflectance. Each field is described once (schema.py); the rules across fields stay with ``parse_scene``."""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dds_model.base.errors import brief
from dds_model.base.yaml_reader import read_yaml
from dds_model.config.schema import (
    Fields,
    number,
    read_field,
    read_section,
    section,
    settings_to_dict,
    string,
    vector,
)
from dds_model.config.sensor import MAX_ANGLE_DEG, MAX_EXTENT_M

PRIMITIVES = ("plane", "box", "sphere", "cylinder")
PRIMITIVE_SIZE_LEN = {"plane": 2, "box": 3, "sphere": 1, "cylinder": 2}
# An object's name becomes a file name in a capture folder (meshes/NAME.ply): a plain name, never a path.
OBJECT_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")


def _is_primitive(o: SceneObject) -> bool:
    return o.primitive is not None


def _is_mesh(o: SceneObject) -> bool:
    return o.primitive is None


@dataclass(frozen=True)
class Pose:
    """Object-to-world (or camera-to-world) rigid transform."""

    translation: tuple[float, float, float] = vector("translation", 3, (0.0, 0.0, 0.0), unit="m", bound=MAX_EXTENT_M)
    rotation_rpy_deg: tuple[float, float, float] = vector("roll, pitch, yaw; R = Rz(yaw) Ry(pitch) Rx(roll)", 3,
                                                          (0.0, 0.0, 0.0), unit="deg", bound=MAX_ANGLE_DEG)  # fmt: skip


@dataclass(frozen=True)
class SceneObject:
    """One object of a scene file: a primitive or a mesh file."""

    name: str = string("unique; names the object's files in a capture folder (default object_INDEX)")
    primitive: str | None = string("give exactly one of primitive or mesh", choices=PRIMITIVES, save_if=_is_primitive)
    size: tuple[float, ...] = vector("plane [w, h]; box [x, y, z]; sphere [r]; cylinder [r, h]", 0, unit="m",
                                     positive=True, bound=MAX_EXTENT_M, save_if=_is_primitive)  # fmt: skip
    mesh: str | None = string("a mesh file open3d reads (relative to the scene file)", save_if=_is_mesh)
    scale: float = number("multiplies the mesh's vertices before the pose", 1.0, lo=0.0, lo_open=True,
                          hi=MAX_EXTENT_M, save_if=_is_mesh)  # fmt: skip
    pose: Pose = section("object to world", Pose)
    reflectance: float = number("IR albedo", 0.8, key="material.reflectance", lo=0.0, hi=1.0)
    color: tuple[float, float, float] | None = vector(
        "RGB albedo in 0..1 (display values); default: the mesh's own texture or vertex colours, else grey 0.8", 3,
        None, key="material.color", save_if=lambda o: o.color is not None)  # fmt: skip
    texture: str | None = string("an image file mapped by the object's texture coordinates (relative to the scene "
                                 "file); wins over color", None, key="material.texture",
                                 save_if=lambda o: o.texture is not None)  # fmt: skip

    @property
    def is_plane(self) -> bool:
        """A plane primitive: the static background of a scene (a wall, a floor; the format has no flag for it). Its
        shift in its own plane and turn about its normal change nothing, so fits treat it apart."""
        return self.primitive == "plane"


@dataclass(frozen=True)
class Lighting:
    """How the RGB camera's view is lit (docs/formats.md, "Colour"): an ambient share plus one point light."""

    ambient: float = number("share of the light that is ambient (the rest: the point light, Lambertian)", 0.3,
                            lo=0.0, hi=1.0)  # fmt: skip
    light_position_m: tuple[float, float, float] | None = vector(
        "the point light, world frame; default: at the colour camera (a headlight, no visible shadows)", 3, None,
        unit="m", bound=MAX_EXTENT_M, save_if=lambda li: li.light_position_m is not None)  # fmt: skip


@dataclass(frozen=True)
class SceneConfig:
    """A scene file: objects in the world frame."""

    objects: tuple[SceneObject, ...]
    source: str = ""
    lighting: Lighting = Lighting()


def object_name_problem(name: str) -> str | None:
    """Why ``name`` cannot name an object (its files in a capture folder are named after it); None when it can."""
    if OBJECT_NAME.fullmatch(name) and ".." not in name:
        return None
    return (
        "must be 1 to 64 letters, digits, '_', '.' or '-', starting with a letter or digit and without '..' "
        f"(it names the object's files in a capture folder); got {brief(name)}"
    )


def _existing_file(f: Fields, key: str, value: str, base_dir: Path, what: str) -> str:
    """``value`` (relative to ``base_dir`` unless absolute) resolved, when it is a file; else the error of ``key``.
    The same words whatever the reason: a scene file must not tell whether some path exists."""
    p = Path(value)
    p = p if p.is_absolute() else base_dir / p
    if not p.is_file():
        raise f.error(key, f"cannot read {what} {p.resolve()} (no such file, or not a file)")
    return str(p.resolve())


def _parse_object(f: Fields, i: int, seen: dict[str, int], base_dir: Path) -> SceneObject:
    name = read_field(f, SceneObject, "name", f"object_{i}")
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
        prim = read_field(f, SceneObject, "primitive")
        size = f.vector("size", PRIMITIVE_SIZE_LEN[prim], positive=True, bound=MAX_EXTENT_M)
    else:
        mesh = _existing_file(f, "mesh", read_field(f, SceneObject, "mesh"), base_dir, "mesh")
        scale = read_field(f, SceneObject, "scale")
    pf = f.sub("pose", required=False)
    pose = Pose() if pf is None else read_section(Pose, pf)
    reflectance, color, texture = 0.8, None, None
    if (mf := f.sub("material", required=False)) is not None:
        reflectance = read_field(mf, SceneObject, "reflectance")
        if mf.has("color"):
            color = mf.vector("color", 3)
            if any(c < 0.0 or c > 1.0 for c in color):
                raise mf.error("color", f"each of r, g, b must be in 0..1, got {list(color)}")
        if mf.has("texture"):
            texture = _existing_file(mf, "texture", mf.string("texture"), base_dir, "texture")
        mf.done()
    f.done()
    return SceneObject(name, prim, size, mesh, scale, pose, reflectance, color, texture)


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
    lf = top.sub("lighting", required=False)
    lighting = Lighting() if lf is None else read_section(Lighting, lf)
    top.done()
    seen: dict[str, int] = {}
    objects = tuple(_parse_object(Fields(item, source, f"objects[{i}]"), i, seen, base_dir) for i, item in
                    enumerate(items))  # fmt: skip
    return SceneConfig(objects=objects, source=str(source), lighting=lighting)


def load_scene(path: str | Path) -> SceneConfig:
    """Load and validate a scene file (docs/formats.md). Raises ConfigError naming the file and field."""
    path = Path(path)
    return parse_scene(read_yaml(path), path, path.parent)


def scene_to_dict(scene: SceneConfig, mesh_paths: dict[str, str] | None = None,
                  texture_paths: dict[str, str] | None = None) -> dict[str, Any]:  # fmt: skip
    """A plain mapping for a scene file; ``mesh_paths`` (``texture_paths``) maps an object's name to the mesh (texture)
    path to write."""
    objs = []
    for o in scene.objects:
        d = settings_to_dict(o)
        if o.primitive is None:
            d["mesh"] = (mesh_paths or {}).get(o.name, o.mesh)
        if o.texture is not None:
            d["material"]["texture"] = (texture_paths or {}).get(o.name, o.texture)
        objs.append(d)
    out: dict[str, Any] = {"objects": objs}
    if scene.lighting != Lighting():
        out["lighting"] = settings_to_dict(scene.lighting)
    return out
