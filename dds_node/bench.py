"""The node's achievable frame rate: render + build and serialise every message of a frame, no transport, no pacing.

``node_loop_fps`` (the node's own loop, the next frame's capture overlapped as the node does by default) is what
``dds bench`` calls for its ``node_fps`` figures; ``measure_fps`` (frames one after another) is what ``dds bench-node``
prints for the Kinect preset at 320 x 240 and 640 x 480 on the tabletop scene.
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


class _Discard:
    """A publisher that keeps nothing (the node loop without transport)."""

    def send(self, *args, **kwargs) -> None:
        pass

    def finished(self) -> bool:
        return False


def node_loop_fps(
    sensor: SensorConfig,
    scene: SceneConfig,
    frames: int | None,
    overlap: bool,
    capture_threads: int | None = 1,
    *,
    seconds: float | None = None,
    min_frames: int = 2,
    **options,
) -> FpsMeasurement:
    """The node's own frame loop (``dds_node.node.run_frames``: pacing at 1000 fps, i.e. as fast as it renders,
    every message built, none sent), with or without the next frame's capture overlapping this one's matching.

    Args:
        sensor, scene: what to render (a static camera at the world origin).
        frames: frames to run (the first, which warms up, is not timed); None: until ``seconds``.
        overlap: ``overlap_capture``; capture_threads: the capture worker's torch threads (``CaptureAhead``).
        seconds: stop once this long has been timed and ``min_frames`` frames were (with ``frames`` None).
        options: renderer options as for ``measure`` (``backend``).
    Returns:
        Frames per second from the first frame's end to the last one's, CPU seconds per frame.
    """
    if frames is None and seconds is None:
        raise ValueError("node_loop_fps: give frames or seconds")
    import threading

    from dds_node import node
    from dds_node.launch import LaunchConfig, Outputs, StaticTrajectory
    from dds_node.trajectory import Schedule

    renderer = make_renderer(options.get("backend", "torch"), sensor, scene, seed=0)
    cfg = LaunchConfig(sensor=sensor, scene=scene, fps=1000.0, trajectory=StaticTrajectory(), outputs=Outputs(),
                       max_frames=frames, overlap_capture=overlap, status_period_s=3600.0)  # fmt: skip
    starts: list[float] = []
    inner = renderer.finish if overlap else renderer.render
    stop = threading.Event()

    def timed(*args):  # the first frame's end starts the clock (warm-up excluded)
        out = inner(*args)
        starts.append(time.perf_counter())
        if seconds is not None and len(starts) > min_frames and starts[-1] - starts[0] >= seconds:
            stop.set()  # the loop ends after this frame
        return out

    setattr(renderer, "finish" if overlap else "render", timed)
    node.freeze_setup_heap()  # as run_node does before its loop
    c0 = time.process_time()
    node.run_frames(cfg, Schedule(cfg.trajectory, cfg.fps), renderer, _Discard(), stop,
                    capture_threads=capture_threads)  # fmt: skip
    cpu = time.process_time() - c0
    n = len(starts) - 1
    return FpsMeasurement(n / (starts[-1] - starts[0]), cpu / len(starts), n)
