"""The node's achievable frame rate: render + build and serialise every message of a frame, no transport, no pacing.

``measure_fps`` is what ``dds bench`` calls for its ``node_fps`` figures (the table of docs/node.md);
``dds bench-node`` prints it for the Kinect preset at 320 x 240 and 640 x 480 on the tabletop scene.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from dds_model.config import SceneConfig, SensorConfig
from dds_node.backend import make_renderer
from dds_node.messages import frame_messages


@dataclass(frozen=True)
class FpsMeasurement:
    """One measurement of the node's achievable rate."""

    fps: float  # timed frames / wall-clock seconds
    cpu_s_per_frame: float  # process CPU seconds (all threads) per frame: steadier than fps on a shared machine
    frames: int  # timed frames


def measure(
    sensor: SensorConfig,
    scene: SceneConfig,
    seconds: float,
    backend: str = "torch",
    *,
    warmup_frames: int = 1,
    min_frames: int = 2,
    ir: bool = True,
    pointcloud: bool = False,
) -> FpsMeasurement:
    """The rate the node can sustain for a sensor and scene (static camera at the world origin).

    Args:
        sensor, scene: what to render.
        seconds: how long to measure (at least ``min_frames`` frames are timed either way).
        backend: "torch" or "onnxruntime".
        warmup_frames: untimed frames first (JIT compilation, caches).
        min_frames: timed frames at least.
        ir, pointcloud: which optional messages to build, as in a launch file's outputs.
    Returns:
        Frames per second (wall clock) and CPU seconds per frame.
    """
    renderer = make_renderer(backend, sensor, scene, seed=0)
    rot, trans = np.eye(3), np.zeros(3)

    def one_frame(i: int) -> None:
        f = renderer.render(rot, trans)
        frame_messages(f.depth_mm, f.ir if ir else None, sensor, i, "/camera", pointcloud=pointcloud)

    for i in range(warmup_frames):
        one_frame(i)
    n, t0, c0 = 0, time.perf_counter(), time.process_time()
    while n < min_frames or time.perf_counter() - t0 < seconds:
        one_frame(n)
        n += 1
    return FpsMeasurement(n / (time.perf_counter() - t0), (time.process_time() - c0) / n, n)


def measure_fps(sensor: SensorConfig, scene: SceneConfig, seconds: float, backend: str = "torch", **options) -> float:
    """Frames per second the node can sustain (``measure(...).fps``); options as for ``measure``."""
    return measure(sensor, scene, seconds, backend, **options).fps
