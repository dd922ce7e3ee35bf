"""Rendering a dataset's views: one view to its images and labels, a shard of views to tar bytes.

``ShardRenderer`` is what a worker holds: the sensor (or a trained pipeline) and, built once per scene and kept while
the scene's shards come, the Simulator. Nothing here knows about Ray: the same object renders in one process (tests,
``render_view``) and inside a Ray actor, which is why the bytes are the same either way.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from dds_model.base.conventions import MM_PER_M, matrix_to_quaternion_xyzw
from dds_model.config import SceneConfig, SceneObject, SensorConfig
from dds_model.data.io import ir_to_u16
from dds_model.data.simulator import Frame, Simulator
from dds_model.dataset.shards import encode_png_rgb, encode_png_u16, sha256_bytes, tar_bytes
from dds_model.dataset.viewpoints import Viewpoint
from dds_model.sim.scene import trace_object_index

KEY_CHARS = re.compile(r"[^A-Za-z0-9_-]")  # a WebDataset key splits at its first '.': no dots in a scene key
MAX_KEY_CHARS = 64


def scene_key(path: str | Path) -> str:
    """The stable key of a scene file: its stem, with anything but letters, digits, '_' and '-' as '_'."""
    return KEY_CHARS.sub("_", Path(path).stem)[:MAX_KEY_CHARS] or "scene"


def view_key(key: str, index: int) -> str:
    """The view_id (and WebDataset key) of view ``index`` of scene ``key``: stable across runs and worker counts."""
    return f"{key}/{index:06d}"


def object_class(obj: SceneObject) -> str:
    """An object's class label: its primitive (plane, box, sphere, cylinder) or its mesh file's stem."""
    return obj.primitive if obj.primitive is not None else KEY_CHARS.sub("_", Path(obj.mesh).stem)


@dataclass(frozen=True)
class ViewJob:
    """One view to render."""

    scene: str  # scene key
    index: int  # view index within the scene
    viewpoint: Viewpoint


@dataclass(frozen=True)
class RenderedView:
    """One view as numpy arrays (H, W) plus what the shard's JSON says about it."""

    frame: Frame
    instance: np.ndarray  # uint16, 1 + object index, 0 = no hit
    label: np.ndarray  # uint16 class id, 0 = background
    meta: dict


def _pinhole(width: int, height: int, fx: float, fy: float, cx: float, cy: float) -> dict:
    """A pinhole camera as ROS CameraInfo's ``k`` (row-major 3 x 3) plus the fields it comes from."""
    k = [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0]
    return {"width": width, "height": height, "fx": fx, "fy": fy, "cx": cx, "cy": cy, "k": k}


def intrinsics(sensor: SensorConfig) -> dict:
    """The camera's intrinsics as ROS CameraInfo's ``k`` (row-major 3 x 3) plus the fields they come from."""
    s = sensor
    return {**_pinhole(s.width_px, s.height_px, s.fx_px, s.fy_px, s.cx_px, s.cy_px), "baseline_m": s.baseline_m}


def color_calibration(sensor: SensorConfig) -> dict:
    """The colour camera's intrinsics (as ``intrinsics``) and its place in the IR camera's optical frame."""
    c = sensor.color
    return {**_pinhole(c.width_px, c.height_px, c.fx_px, c.fy_px, c.cx_px, c.cy_px),
            "translation_m": list(c.translation_m), "rotation_rpy_deg": list(c.rotation_rpy_deg),
            "frame": "colour optical frame in the IR camera's: p_ir = R p_color + t"}  # fmt: skip


def render_view(sim: Simulator, job: ViewJob, class_ids: dict[str, int]) -> RenderedView:
    """Render one view: the simulator's generator reseeded with the view's own noise seed first, so the result does
    not depend on what the simulator rendered before.

    Args:
        sim: the scene's simulator.
        job: the view.
        class_ids: class label -> id (the manifest's ``classes``; 0 is background).
    """
    vp = job.viewpoint
    sim.generator.manual_seed(vp.noise_seed)
    frame = sim.render(vp.rotation, vp.translation)
    s = sim.sensor
    rays = sim.pipeline.capture.rays_optical.reshape(-1, 3)
    obj = trace_object_index(sim.scene, rays, vp.rotation, vp.translation).reshape(s.height_px, s.width_px)
    objects = sim.scene.config.objects
    lut = np.array([0] + [class_ids[object_class(o)] for o in objects], dtype=np.uint16)
    instance = (obj + 1).astype(np.uint16)
    meta = {
        "view_id": view_key(job.scene, job.index),
        "scene": job.scene,
        "view_index": job.index,
        "noise_seed": vp.noise_seed,
        "pose": {
            "rotation": np.asarray(vp.rotation, float).tolist(),
            "translation_m": np.asarray(vp.translation, float).tolist(),
            "quaternion_xyzw": matrix_to_quaternion_xyzw(np.asarray(vp.rotation, float)).tolist(),
            "frame": "camera optical frame to world",
        },  # fmt: skip
        "intrinsics": intrinsics(s),
        **({"color": color_calibration(s)} if frame.rgb is not None else {}),
        "depth_scale_m": 1.0 / MM_PER_M,
        "instances": {str(i + 1): o.name for i, o in enumerate(objects)},
        "instance_classes": {str(i + 1): object_class(o) for i, o in enumerate(objects)},
    }
    return RenderedView(frame, instance, lut[instance], meta)


def view_members(view: RenderedView) -> list[tuple[str, bytes]]:
    """The tar members of one view, in the shard's fixed order."""
    key = view.meta["view_id"]
    f = view.frame
    images = {"depth": f.depth_mm, "gt_depth": f.gt_depth_mm, "ir": ir_to_u16(f.ir), "instance": view.instance,
              "class": view.label}  # fmt: skip
    if f.registered_mm is not None:
        images["depth_registered"] = f.registered_mm
    members = [(f"{key}.{name}.png", encode_png_u16(img)) for name, img in images.items()]
    if f.rgb is not None:
        members.append((f"{key}.rgb.png", encode_png_rgb(f.rgb)))
    members.append((f"{key}.json", (json.dumps(view.meta, sort_keys=True) + "\n").encode()))
    return members


class ShardRenderer:
    """Renders shards of views; builds a scene's Simulator once and keeps it while that scene's shards come.

    Args:
        sensor: the sensor.
        scenes: scene key -> scene.
        class_ids: class label -> id.
        pipeline: a trained pipeline to render with (``--model``; default: the sensor's nominal one).
        threads: torch intra-op threads (None: leave torch's setting; a Ray worker has 1).
    """

    def __init__(self, sensor: SensorConfig, scenes: dict[str, SceneConfig], class_ids: dict[str, int],
                 pipeline=None, threads: int | None = None):  # fmt: skip
        if threads is not None:
            torch.set_num_threads(threads)
        self.sensor, self.scenes, self.class_ids, self.pipeline = sensor, scenes, class_ids, pipeline
        self._key, self._sim = None, None

    def simulator(self, key: str) -> Simulator:
        if key != self._key:
            self._sim = None  # free the previous scene's Mitsuba scene first
            self._sim = Simulator(self.sensor, self.scenes[key], 0, self.pipeline)
            self._key = key
        return self._sim

    def render_shard(self, jobs: list[ViewJob]) -> tuple[bytes, list[dict]]:
        """The tar bytes of a shard and, per view, ``{"view_id", "sha256"}`` (of its depth PNG)."""
        members, views = [], []
        for job in jobs:
            m = view_members(render_view(self.simulator(job.scene), job, self.class_ids))
            members += m
            views.append({"view_id": m[0][0].rsplit(".depth.png", 1)[0], "sha256": sha256_bytes(m[0][1])})
        return tar_bytes(members), views
