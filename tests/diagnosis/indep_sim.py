"""An independent structured-light depth simulator: the test bed ``dds diagnose`` is judged on.

It shares no code with ``dds_model`` (numpy, open3d, OpenCV and yaml only; the package ``tests.diagnosis.indep``
holds its parts): rooms ray-cast with open3d, its own Poisson dot pattern, a projector at the baseline with shadows,
Lambertian IR with speckle, shot and read noise, a reference recorded on a flat wall at 1.5 m, a hard ZNCC block
matcher with parabola refinement, and z = f b / d. ``make_capture`` writes a capture folder (DESIGN section 4) whose
sensor.yaml is the NOMINAL sensor (the preset file, rescaled), with one hidden effect or none.

Parameters are given at FULL size (640 x 480, ``HIDDEN``'s units); ``at_scale`` converts them to a capture's size and
``expected_fit`` to what the project's registered extension should fit (its units and sign conventions).
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import cv2
import numpy as np
import yaml

from tests.diagnosis.indep.device import PARAMS, Device
from tests.diagnosis.indep.geometry import ROOMS, Room, camera_path, quaternion_xyzw

__all__ = ["FRAME_PERIOD_NS", "HIDDEN", "OUTSIDE", "PRESETS", "at_scale", "expected_fit", "make_capture",
           "nominal_sensor", "simulate"]  # fmt: skip

PRESETS = Path(__file__).resolve().parents[2] / "configs" / "sensors"
FRAME_PERIOD_NS = 20_000_000_000  # 20 s between frames, so a drift shows
FRAMES_HEADER = "frame,stamp_ns,depth,tx,ty,tz,qx,qy,qz,qw"

# Realistic magnitudes at full size (640 x 480).
HIDDEN = {
    "depth_scale": {"scale": 1.02},
    "disparity_offset": {"offset_px": 0.5},
    "lens_distortion": {"k1": -0.015, "k2": 0.0},  # see expected_fit for the registry's sign
    "disparity_quantization": {"steps_per_px": 8, "offset_px": 0.05},
    "ir_noise": {"speckle_shape": 4.54, "read_sigma_counts": 10.4},  # Landau et al. 2016's unit
    "pattern_blur": {"sigma_px": 1.0},
    "ambient_ir": {"level": 1.0},
    "temporal_drift": {"rate_per_min": 0.015},
    "depth_distortion_field": dict(zip(PARAMS["depth_distortion_field"], [1.012, 0.998, 0.992, 1.006,
                                                                         1.004, 1.000, 0.996, 1.010,
                                                                         1.015, 1.002, 0.990, 1.008], strict=True)),
}  # fmt: skip
# Effects no registered extension models: (parameters at full size, the structure factor they correlate with, as
# dds_model.diagnosis.structure.FACTORS names it). Periods of a third of the image: resolved by 12 column bins, not
# followed by a 4-column knot field.
OUTSIDE = {
    "column_ripple": ({"amplitude": 0.01, "period_px": 640.0 / 3.0}, "column"),
    "incidence_bias": ({"bias_m": 0.005}, "incidence_deg"),  # 5 mm at 45 deg, 15 at 60, 38 at 70 (the cap)
}
PIXEL_PARAMS = {("disparity_offset", "offset_px"), ("pattern_blur", "sigma_px"), ("column_ripple", "period_px"),
                ("disparity_quantization", "offset_px")}  # fmt: skip


def at_scale(effect: str, params: dict, scale: int) -> dict:
    """Full-size parameters of ``effect`` at 1/``scale`` of the image: pixel lengths / scale, the quantisation's
    steps per px x scale (the same depth values); normalised or unitless ones unchanged."""
    out = dict(params)
    for key in params:
        if (effect, key) in PIXEL_PARAMS:
            out[key] = params[key] / scale
    if effect == "disparity_quantization":
        out["steps_per_px"] = int(params["steps_per_px"]) * scale
    return out


def expected_fit(effect: str, params: dict, scale: int) -> dict:
    """What the registered extension ``effect`` should fit on a capture with ``params`` (full size), in its units.

    lens_distortion: the registry models d' = d - du; with the emitter at +x (the preset's and the project's
    geometry: a nearer surface moves the pattern to +u) an uncorrected lens with an ideal reference gives d' = d + du,
    so the registry's k1, k2 are minus the lens's, to first order.
    """
    out = at_scale(effect, params, scale)
    if effect == "lens_distortion":
        out = {k: -v for k, v in out.items()}
    return out


def nominal_sensor(preset: str | Path, scale: int = 1) -> dict:
    """The preset file's mapping at 1/``scale`` size: size, focal lengths and the pattern's focal / scale, the
    principal point (c + 0.5) / scale - 0.5, a disparity lattice keeping its depth values (steps x scale)."""
    path = Path(preset)
    if path.suffix not in (".yaml", ".yml"):
        path = PRESETS / f"{preset}.yaml"
    data = yaml.safe_load(path.read_text())
    if scale == 1:
        return data
    if scale != 2:
        raise ValueError(f"scale must be 1 or 2, got {scale}")
    im, k = data["image"], data["intrinsics"]
    im["width_px"], im["height_px"] = im["width_px"] // scale, im["height_px"] // scale
    for f in ("fx_px", "fy_px"):
        k[f] = k[f] / scale
    for c in ("cx_px", "cy_px"):
        k[c] = (k[c] + 0.5) / scale - 0.5
    if "focal_px" in data.get("pattern", {}):
        data["pattern"]["focal_px"] = data["pattern"]["focal_px"] / scale
    q = (data.get("extensions") or {}).get("disparity_quantization")
    if q:
        q["steps_per_px"] = int(q["steps_per_px"]) * scale
        q["offset_px"] = q.get("offset_px", 0.0) / scale
        if q.get("focal_px"):  # the focal length the lattice is defined at
            q["focal_px"] = q["focal_px"] / scale
    unit = (data.get("extensions") or {}).get("unit_distortion")
    if unit:  # the same unit's disparity error, in px of this size (its field is drawn in image widths)
        unit["sigma_px"] = unit.get("sigma_px", 0.09) / scale
    return data


def _effects(effect, params, scale: int) -> dict:
    if effect is None:
        if params is not None:
            raise ValueError("params given without an effect")
        return {}
    if isinstance(effect, dict):  # several: {name: full-size params}
        return {n: at_scale(n, p, scale) for n, p in effect.items()}
    if params is None:
        params = HIDDEN[effect] if effect in HIDDEN else OUTSIDE[effect][0]
    return {effect: at_scale(effect, params, scale)}


def simulate(effect=None, params=None, *, preset, scene="room_a", seed=0, frames=8, scale=1) -> dict:
    """The frames of a capture without writing them: {"sensor": nominal mapping, "scene": scene mapping,
    "poses": [(R, t)], "stamps_ns": [...], "frames": [Device.frame dicts]}. Arguments as ``make_capture``."""
    sensor = nominal_sensor(preset, scale)
    scene_doc = ROOMS[scene]() if isinstance(scene, str) else scene
    device = Device(sensor, _effects(effect, params, scale))
    room = Room(scene_doc)
    rng = np.random.default_rng(seed)
    poses = camera_path(frames)
    stamps = [i * FRAME_PERIOD_NS for i in range(frames)]
    out = [device.frame(room, rot, t, s * 1e-9, rng) for (rot, t), s in zip(poses, stamps, strict=True)]
    return {"sensor": sensor, "scene": scene_doc, "poses": poses, "stamps_ns": stamps, "frames": out}


def make_capture(folder, effect=None, params=None, *, preset, scene="room_a", seed=0, frames=8, scale=1) -> Path:
    """Write a capture folder measured by the independent device with a hidden effect (or none).

    Args:
        folder: the folder to write (must not exist, or be empty); written beside it and renamed into place.
        effect: a name of ``HIDDEN`` or ``OUTSIDE``, a dict {name: full-size params} for several, or None.
        params: the effect's full-size parameters (default: ``HIDDEN``'s or ``OUTSIDE``'s).
        preset: a sensor file path, or a preset name (kinect_v1, kinect_v1_paper); sensor.yaml is its nominal copy.
        scene: "room_a", "room_b" or a scene mapping (the project's scene format).
        seed: the noise of every frame (the dot pattern is the device's and never changes).
        frames: number of frames, FRAME_PERIOD_NS apart from stamp 0.
        scale: 1 (640 x 480) or 2 (320 x 240).
    Returns:
        The folder.
    """
    folder = Path(folder)
    if folder.exists() and (not folder.is_dir() or any(folder.iterdir())):
        raise FileExistsError(f"{folder}: exists and is not an empty folder")
    sim = simulate(effect, params, preset=preset, scene=scene, seed=seed, frames=frames, scale=scale)
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", dir=folder.parent))
    moved = False
    try:
        _write_files(tmp, sim)
        if folder.exists():
            folder.rmdir()
        os.replace(tmp, folder)
        moved = True
    finally:
        if not moved:  # a failed or interrupted write leaves nothing behind
            shutil.rmtree(tmp, ignore_errors=True)
    return folder


def _write_files(tmp: Path, sim: dict) -> None:
    """The capture folder's files (docs/formats.md) of ``simulate``'s result, into ``tmp``."""
    (tmp / "depth").mkdir()
    (tmp / "sensor.yaml").write_text(yaml.safe_dump(sim["sensor"], sort_keys=False))
    (tmp / "scene.yaml").write_text(yaml.safe_dump(sim["scene"], sort_keys=False))
    lines = [FRAMES_HEADER]
    for i, (f, (rot, t), stamp) in enumerate(zip(sim["frames"], sim["poses"], sim["stamps_ns"], strict=True)):
        name = f"depth/{i:06d}.png"
        if not cv2.imwrite(str(tmp / name), f["depth_mm"]):
            raise OSError(f"{tmp / name}: could not write PNG")
        vals = [v + 0.0 for v in (*t, *quaternion_xyzw(rot))]  # + 0.0: no "-0" in the file
        lines.append(",".join([str(i), str(stamp), name, *(f"{v:.9g}" for v in vals)]))
    (tmp / "frames.csv").write_text("\n".join(lines) + "\n")
