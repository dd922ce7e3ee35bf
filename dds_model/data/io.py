"""Capture folders (docs/formats.md): written by ``dds simulate``, read by ``dds train`` / ``dds diagnose``.

```
DIR/sensor.yaml      the sensor as the data's owner believes it to be
DIR/scene.yaml       the scene (world frame); mesh files are copied to DIR/meshes/
DIR/frames.csv       frame,stamp_ns,depth,tx,ty,tz,qx,qy,qz,qw   (pose: camera optical frame to world)
DIR/depth/NNNNNN.png uint16 mm, 0 = invalid
DIR/ir/, DIR/gt_depth/  optional: IR as uint16 round(I * IR_PNG_SCALE); noise-free depth as uint16 mm
```

A folder is written under a temporary name beside its destination and renamed into place only when complete, so a
failed or interrupted run leaves nothing half-written.
"""

from __future__ import annotations

import contextlib
import csv
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml

from dds_model.base.atomic import atomic_folder, check_folder_destination
from dds_model.base.conventions import IR_PNG_SCALE, UINT16_MAX, is_rotation, quaternion_xyzw_to_matrix
from dds_model.base.errors import ConfigError
from dds_model.config import (
    MAX_EXTENT_M,
    MAX_IMAGE_PIXELS,
    MAX_IMAGE_SIDE_PX,
    SceneConfig,
    SensorConfig,
    load_scene,
    load_sensor,
    object_name_problem,
    scene_to_dict,
    sensor_to_dict,
)
from dds_model.config.inputs import read_files

FRAMES_HEADER = ["frame", "stamp_ns", "depth", "tx", "ty", "tz", "qx", "qy", "qz", "qw"]
# What a capture folder holds: the only names --overwrite replaces (a folder with anything else is left alone).
CAPTURE_ENTRIES = ("sensor.yaml", "scene.yaml", "frames.csv", "depth", "ir", "gt_depth", "meshes", "preview.png", "rgb",
                   "depth_registered", "textures", "preview_color.png")  # fmt: skip
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
MAX_STAMP_NS = 2**63 - 1  # stamps are int64 ns (ROS 2 builtin_interfaces/Time)


@dataclass(frozen=True)
class FrameRecord:
    """One row of frames.csv, with the pose as a rotation matrix."""

    frame: int
    stamp_ns: int
    depth_path: str  # relative to the folder
    translation: np.ndarray  # (3,) metres
    rotation: np.ndarray  # (3, 3) camera optical frame to world
    quaternion: np.ndarray  # (4,) x, y, z, w


def write_png_u16(path: Path, image: np.ndarray) -> None:
    """Write a (H, W) uint16 PNG; raises OSError if cv2 cannot."""
    if image.dtype != np.uint16 or image.ndim != 2:
        raise ValueError(f"{path}: expected a (H, W) uint16 image, got {image.dtype} {image.shape}")
    if not cv2.imwrite(str(path), image):
        raise OSError(f"{path}: could not write PNG")


def png_size(path: Path) -> tuple[int, int] | None:
    """(width, height) from a PNG's IHDR chunk (its first 24 bytes), or None when the file does not start like a
    PNG. Read before decoding: a 20000 x 20000 PNG is a few kB on disk and 800 MB once decoded."""
    with open(path, "rb") as fh:
        head = fh.read(24)
    if len(head) < 24 or head[:8] != PNG_SIGNATURE or head[12:16] != b"IHDR":
        return None
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


def read_png_u16(path: Path, source: Path, field: str, expect: tuple[int, int] | None = None) -> np.ndarray:
    """Read a (H, W) uint16 PNG, its size checked from its header first: ``expect`` (height, width) when given,
    else at most MAX_IMAGE_PIXELS. Raises ConfigError naming ``source`` and ``field`` otherwise."""
    if not path.is_file():
        raise ConfigError(source, field, f"file not found: {path}")
    size = png_size(path)
    if size is None:
        raise ConfigError(source, field, f"not a PNG file: {path}")
    w, h = size
    if (
        (expect is not None and (h, w) != tuple(expect))
        or w * h > MAX_IMAGE_PIXELS
        or w > MAX_IMAGE_SIDE_PX
        or (h > MAX_IMAGE_SIDE_PX)
    ):
        want = f"{expect[1]} x {expect[0]}" if expect is not None else f"at most {MAX_IMAGE_PIXELS} pixels"
        raise ConfigError(path, "size", f"is {w} x {h} (PNG header), expected {want} (not decoded)")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ConfigError(source, field, f"not a readable image: {path}")
    if img.dtype != np.uint16 or img.ndim != 2:
        raise ConfigError(source, field, f"expected a single-channel uint16 PNG (mm), got {img.dtype} {img.shape}")
    return img


def ir_to_u16(ir: np.ndarray) -> np.ndarray:
    """IR intensity (H, W) float to uint16 round(I * IR_PNG_SCALE), clamped."""
    return np.clip(np.rint(ir * IR_PNG_SCALE), 0, UINT16_MAX).astype(np.uint16)


PREVIEW_PERCENTILES = (1.0, 99.0)  # preview_range: the colour map's ends, percentiles of the frame's valid depth


def preview_range(depth_mm: np.ndarray, z_range_m: tuple[float, float]) -> tuple[float, float]:
    """The depth span (m) a preview's colour map covers: the frame's valid depths from their 1st to their 99th
    percentile, within the sensor's range ``z_range_m`` (the whole range when nothing is valid). The sensor's own
    range (the Kinect's 0.4 .. 10 m) would put a tabletop at 1 m in one colour."""
    valid = depth_mm[depth_mm > 0].astype(np.float64) / 1000.0
    if valid.size == 0:
        return z_range_m
    lo, hi = (float(v) for v in np.percentile(valid, PREVIEW_PERCENTILES))
    lo, hi = max(z_range_m[0], lo), min(z_range_m[1], hi)
    return (lo, hi) if hi - lo >= 0.01 else (max(z_range_m[0], lo - 0.005), min(z_range_m[1], lo + 0.005))


def preview_image(ir: np.ndarray, depth_mm: np.ndarray, z_range_m: tuple[float, float]) -> np.ndarray:
    """IR (grey, 99th-percentile stretch) and depth (turbo colour map over ``z_range_m``, invalid black) side by
    side, as a (H, 2W, 3) uint8 BGR image."""
    hi = float(np.percentile(ir, 99)) or 1.0
    grey = (np.clip(ir / hi, 0, 1) * 255).astype(np.uint8)
    return np.concatenate([cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR), depth_colours(depth_mm, z_range_m)], axis=1)


def depth_colours(depth_mm: np.ndarray, z_range_m: tuple[float, float]) -> np.ndarray:
    """(H, W, 3) uint8 BGR: the turbo colour map over ``z_range_m`` (m), invalid (0) black."""
    lo_mm, hi_mm = z_range_m[0] * 1000, z_range_m[1] * 1000
    norm = np.clip((depth_mm.astype(np.float32) - lo_mm) / (hi_mm - lo_mm), 0, 1)
    colour = cv2.applyColorMap((norm * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    colour[depth_mm == 0] = 0
    return colour


def color_preview_image(rgb: np.ndarray, registered_mm: np.ndarray, z_range_m: tuple[float, float]) -> np.ndarray:
    """The colour camera's image and the depth registered to it (``depth_colours``) side by side, (H, 2W, 3) BGR."""
    return np.concatenate([np.ascontiguousarray(rgb[:, :, ::-1]), depth_colours(registered_mm, z_range_m)], axis=1)


class CaptureWriter:
    """Writes a capture folder atomically. Use as a context manager; the folder appears only if the block succeeds
    (``atomic.atomic_folder``: written beside it, renamed into place, modes from the umask; a killed run's
    temporary folder is removed by the next capture into the same destination).

    Args:
        out: destination folder (must not exist, or be empty, unless ``overwrite``).
        sensor, scene: written as sensor.yaml and scene.yaml (mesh files copied into meshes/).
        overwrite: replace an existing capture folder.
    """

    def __init__(self, out: str | Path, sensor: SensorConfig, scene: SceneConfig, *, overwrite: bool = False):
        self.out = Path(out)
        check_folder_destination(self.out, overwrite, CAPTURE_ENTRIES)
        self.mesh_files = _mesh_files(scene)
        self.sensor, self.scene, self.overwrite = sensor, scene, overwrite
        self.rows: list[list] = []
        self._stack = contextlib.ExitStack()

    def __enter__(self) -> CaptureWriter:
        self.tmp = self._stack.enter_context(atomic_folder(self.out, overwrite=self.overwrite, owned=CAPTURE_ENTRIES))
        try:
            for sub in ("depth", "ir", "gt_depth"):
                (self.tmp / sub).mkdir()
            (self.tmp / "sensor.yaml").write_text(yaml.safe_dump(sensor_to_dict(self.sensor), sort_keys=False))
            mesh_paths, texture_paths = {}, {}
            for obj in self.scene.objects:
                if obj.mesh is not None:
                    (self.tmp / "meshes").mkdir(exist_ok=True)
                    shutil.copyfile(obj.mesh, self.tmp / "meshes" / self.mesh_files[obj.name])
                    mesh_paths[obj.name] = f"meshes/{self.mesh_files[obj.name]}"
                if obj.texture is not None:  # the folder holds what its scene.yaml needs
                    (self.tmp / "textures").mkdir(exist_ok=True)
                    name = f"{obj.name}{Path(obj.texture).suffix}"
                    shutil.copyfile(obj.texture, self.tmp / "textures" / name)
                    texture_paths[obj.name] = f"textures/{name}"
            text = yaml.safe_dump(scene_to_dict(self.scene, mesh_paths, texture_paths), sort_keys=False)
            (self.tmp / "scene.yaml").write_text(text)
        except BaseException:
            self._stack.__exit__(*sys.exc_info())  # __exit__ is not called when __enter__ fails
            raise
        return self

    def add(self, frame: int, stamp_ns: int, depth_mm, rotation, translation, quaternion, ir=None, gt_mm=None,
            rgb=None, registered_mm=None) -> None:  # fmt: skip
        """Add one frame: depth (H, W) uint16 mm, pose (camera optical frame to world), optional IR and GT depth, and
        the colour camera's (H_c, W_c, 3) uint8 RGB image and the depth registered to it."""
        name = f"{frame:06d}.png"
        write_png_u16(self.tmp / "depth" / name, depth_mm)
        if rgb is not None:
            (self.tmp / "rgb").mkdir(exist_ok=True)
            if not cv2.imwrite(str(self.tmp / "rgb" / name), np.ascontiguousarray(rgb[:, :, ::-1])):
                raise OSError(f"{self.tmp / 'rgb' / name}: could not write PNG")
        if registered_mm is not None:
            (self.tmp / "depth_registered").mkdir(exist_ok=True)
            write_png_u16(self.tmp / "depth_registered" / name, registered_mm)
        if ir is not None:
            write_png_u16(self.tmp / "ir" / name, ir_to_u16(ir))
        if gt_mm is not None:
            write_png_u16(self.tmp / "gt_depth" / name, gt_mm)
        t, q = np.asarray(translation, float), np.asarray(quaternion, float)
        self.rows.append([frame, int(stamp_ns), f"depth/{name}", *(f"{v:.9g}" for v in (*t, *q))])

    def write_file(self, name: str, data: bytes) -> None:
        """Add an extra file (e.g. preview.png) to the folder."""
        (self.tmp / name).write_bytes(data)

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            try:
                with open(self.tmp / "frames.csv", "w", newline="") as fh:
                    w = csv.writer(fh)
                    w.writerow(FRAMES_HEADER)
                    w.writerows(self.rows)
            except BaseException:
                self._stack.__exit__(*sys.exc_info())
                raise
        self._stack.__exit__(exc_type, exc, tb)


def _mesh_files(scene: SceneConfig) -> dict[str, str]:
    """Object name -> the file name its mesh gets in DIR/meshes/, checked to be a plain name and unique (a scene
    built in code skips parse_scene's checks; a name must never make a path outside the folder)."""
    files: dict[str, str] = {}
    for i, obj in enumerate(scene.objects):
        if obj.mesh is None:
            continue
        if (problem := object_name_problem(obj.name)) is not None:
            raise ConfigError(scene.source, f"objects[{i}].name", problem)
        if obj.name in files:
            raise ConfigError(scene.source, f"objects[{i}].name", "duplicate name; names must be unique")
        files[obj.name] = f"{obj.name}{Path(obj.mesh).suffix}"
    return files


@dataclass(frozen=True)
class CaptureFolder:
    """A capture folder read back and validated."""

    root: Path
    sensor: SensorConfig
    scene: SceneConfig
    frames: tuple[FrameRecord, ...]

    def depth_mm(self, i: int) -> np.ndarray:
        """Depth of frame index i as (H, W) uint16 mm, checked against the sensor's image size."""
        rec = self.frames[i]
        want = (self.sensor.height_px, self.sensor.width_px)
        return read_png_u16(self.root / rec.depth_path, self.root / "frames.csv", f"frame {rec.frame}.depth", want)


def read_frames_csv(csv_path: Path) -> list[tuple[int, FrameRecord]]:
    """The rows of a frames.csv as (line number, FrameRecord), checked: UTF-8, header, column count, numbers, frame
    numbers and stamps that increase, bounded translations, unit quaternions that are rotations. The depth files are
    not looked at.

    Raises:
        ConfigError: naming the file and the line (and column) at fault.
    """
    try:
        return _read_frames_csv(csv_path)
    except UnicodeDecodeError as exc:
        raise ConfigError(csv_path, "", f"not UTF-8 text (byte {exc.start}); save it as UTF-8") from None
    except csv.Error as exc:
        raise ConfigError(csv_path, "", f"not a CSV file: {exc}") from None


def _read_frames_csv(csv_path: Path) -> list[tuple[int, FrameRecord]]:
    rows: list[tuple[int, FrameRecord]] = []
    with open(csv_path, newline="", encoding="utf-8") as fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if header != FRAMES_HEADER:
            raise ConfigError(csv_path, "header", f"expected {','.join(FRAMES_HEADER)}, got {header}")
        for line_no, row in enumerate(reader, start=2):
            if not row:
                continue
            if len(row) != len(FRAMES_HEADER):
                raise ConfigError(csv_path, f"line {line_no}", f"expected {len(FRAMES_HEADER)} columns, got {len(row)}")
            try:
                frame, stamp = int(row[0]), int(row[1])
                vals = np.array([float(v) for v in row[3:]])
            except ValueError as exc:
                raise ConfigError(csv_path, f"line {line_no}", f"not a number: {exc}") from None
            if not np.all(np.isfinite(vals)):
                raise ConfigError(csv_path, f"line {line_no}", "pose has non-finite values")
            if np.any(np.abs(vals[:3]) > MAX_EXTENT_M):
                raise ConfigError(csv_path, f"line {line_no}.tx..tz", f"translation beyond {MAX_EXTENT_M:g} m")
            if not 0 <= stamp <= MAX_STAMP_NS or frame < 0:
                raise ConfigError(csv_path, f"line {line_no}", f"frame and stamp_ns must be in 0..{MAX_STAMP_NS}")
            if rows and (frame <= rows[-1][1].frame or stamp <= rows[-1][1].stamp_ns):
                prev = rows[-1][1]
                raise ConfigError(csv_path, f"line {line_no}", f"frame {frame} stamp_ns {stamp} does not follow frame "
                                  f"{prev.frame} stamp_ns {prev.stamp_ns}: both must increase")  # fmt: skip
            try:
                rot = quaternion_xyzw_to_matrix(vals[3:])
            except ValueError as exc:
                raise ConfigError(csv_path, f"line {line_no}.qx..qw", f"pose is not a rotation: {exc}") from None
            if not is_rotation(rot):
                raise ConfigError(csv_path, f"line {line_no}.qx..qw", "pose is not a rotation")
            rec = FrameRecord(frame, stamp, row[2], vals[:3], rot, vals[3:] / np.linalg.norm(vals[3:]))
            rows.append((line_no, rec))
    return rows


def read_capture(root: str | Path) -> CaptureFolder:
    """Read and validate a capture folder (every frame's depth file must exist; poses must be rotations).

    Raises:
        ConfigError: naming the file and the field at fault.
    """
    root = Path(root)
    if not root.is_dir():
        raise ConfigError(root, "", "capture folder not found")
    sensor = load_sensor(root / "sensor.yaml")
    scene = load_scene(root / "scene.yaml")
    csv_path = root / "frames.csv"
    if not csv_path.is_file():
        raise ConfigError(csv_path, "", "file not found")
    frames = []
    for line_no, rec in read_frames_csv(csv_path):
        if not (root / rec.depth_path).is_file():
            raise ConfigError(csv_path, f"line {line_no}.depth", f"file not found: {root / rec.depth_path}")
        frames.append(rec)
    if not frames:
        raise ConfigError(csv_path, "", "no frames")
    return CaptureFolder(root, sensor, scene, tuple(frames))


def input_files(capture: CaptureFolder) -> list[Path]:
    """Every file a command reads from a capture folder, the folder itself first (none of them may be one of its
    outputs, and no output may lie inside the folder)."""
    files = [capture.root] + [capture.root / n for n in ("sensor.yaml", "scene.yaml", "frames.csv")]
    files += [capture.root / f.depth_path for f in capture.frames]
    return read_files(files, capture.sensor, capture.scene)


def check_valid_depth(capture: CaptureFolder, depth_m: np.ndarray, sensor: SensorConfig) -> None:
    """Raise ConfigError unless some measured pixel has a depth in the sensor's range (a capture of zeros, or of
    65535 mm everywhere, leaves nothing to fit or compare with). ``depth_m``: the frames' depth, metres."""
    valid = (depth_m >= sensor.z_min_m) & (depth_m <= sensor.z_max_m)
    if not np.any(valid):
        raise ConfigError(capture.root / "frames.csv", "depth", f"no pixel of any frame has a depth in the sensor's "
                          f"range ({sensor.z_min_m:g} to {sensor.z_max_m:g} m): nothing to compare with")  # fmt: skip
