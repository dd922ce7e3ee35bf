"""``dds node --launch F``: the virtual depth camera (docs/node.md).

Loads the launch file, builds the renderer (a sensor, scene or backend that fails to build leaves no file behind), opens
its sinks (a port in use fails here, before anything renders), then renders and publishes frames on the trajectory's
schedule until SIGINT / SIGTERM, ``max_frames`` or the end of a poses file; every sink is closed on the way out (the
MCAP file gets its summary and index).
"""

from __future__ import annotations

import gc
import signal
import sys
import threading
import time
from contextlib import contextmanager

from dds_model.base.extras import require
from dds_node.backend import make_renderer
from dds_node.launch import LaunchConfig, load_launch
from dds_node.messages import RateReport, diagnostics, frame_messages, pose_parent_frame, tf_static
from dds_node.overlap import CAPTURE_THREADS, CaptureAhead, can_overlap
from dds_node.pacing import Pacer, RateMeter
from dds_node.sinks import FoxgloveSink, McapSink, Ros2DdsSink, Sink, ZenohSink
from dds_node.trajectory import Schedule
from dds_node.transport import CAMERA_QOS, LATCHED, RELIABLE, TopicQos, new_run_id
from dds_node.wire import (
    CAMERA_INFO,
    DIAGNOSTIC_ARRAY,
    DIAGNOSTICS_TOPIC,
    IMAGE,
    POINT_CLOUD2,
    TF_MESSAGE,
    TF_STATIC_TOPIC,
    TF_TOPIC,
    TOPIC_LAYOUTS,
    SampleInfo,
    resolve_topic,
    serialize,
)

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def log(message: str) -> None:
    print(f"dds node: {message}", flush=True)


def topics(cfg: LaunchConfig) -> list[tuple[str, str, TopicQos]]:
    """(topic, type, QoS profile) of everything this launch file publishes: ``outputs.camera_qos`` for the camera's
    topics (by default reliable keep-last, what realsense2_camera offers), ROS 2's reliable default for /tf and
    /diagnostics, reliable + transient local for /tf_static (what tf2's broadcasters offer and its listener asks
    for)."""
    ns, out = cfg.namespace, cfg.outputs
    camera = CAMERA_QOS[out.camera_qos]
    layout = TOPIC_LAYOUTS[cfg.topic_profile]
    items = [
        (resolve_topic(ns, layout.depth_info), CAMERA_INFO, camera),
        (resolve_topic(ns, layout.depth), IMAGE, camera),
        (TF_STATIC_TOPIC, TF_MESSAGE, LATCHED),
        (DIAGNOSTICS_TOPIC, DIAGNOSTIC_ARRAY, RELIABLE),
    ]
    if out.ir:
        items.append((resolve_topic(ns, layout.ir_info), CAMERA_INFO, camera))
        items.append((resolve_topic(ns, layout.ir), IMAGE, camera))
    if out.color:
        for info, image in ((layout.color_info, layout.color), (layout.registered_info, layout.registered)):
            items.append((resolve_topic(ns, info), CAMERA_INFO, camera))
            items.append((resolve_topic(ns, image), IMAGE, camera))
    if out.pointcloud:
        items.append((resolve_topic(ns, layout.points), POINT_CLOUD2, camera))
    if out.tf:
        items.append((TF_TOPIC, TF_MESSAGE, RELIABLE))
    return items


def open_sinks(cfg: LaunchConfig) -> list[Sink]:
    """Open the enabled sinks, network ones first (they are the ones that fail on a busy port), so that a failure
    leaves no file behind. On failure the sinks already open are closed again."""
    sinks: list[Sink] = []
    out = cfg.outputs
    try:
        if out.zenoh.enabled:
            sinks.append(ZenohSink(out.zenoh, cfg.source))
        if out.ros2.enabled:
            sinks.append(Ros2DdsSink(out.ros2, cfg.source, cfg.namespace))
        if out.foxglove.enabled:
            sinks.append(FoxgloveSink(out.foxglove, cfg.source))
        if out.mcap.enabled:
            sinks.append(McapSink(out.mcap, cfg.source))
    except BaseException:
        close_all(sinks)
        raise
    return sinks


def close_all(sinks: list[Sink]) -> None:
    """Close every sink (the MCAP last, so it holds everything that was published)."""
    errors = []
    for sink in sinks:
        try:
            sink.close()
        except Exception as exc:  # noqa: BLE001 - close the others, then report the first failure
            errors.append(exc)
    if errors:
        raise errors[0]


@contextmanager
def stop_on_signals(stop: threading.Event):
    """SIGINT and SIGTERM set ``stop`` (the frame being rendered is finished and published) instead of raising."""
    previous = {s: signal.getsignal(s) for s in STOP_SIGNALS}
    for s in STOP_SIGNALS:
        signal.signal(s, lambda signum, frame: stop.set())
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


class Publisher:
    """Sends one message to every sink, with the frame's attachment."""

    def __init__(self, sinks: list[Sink], run_id: int):
        self.sinks, self.run_id = sinks, run_id

    def send(self, topic: str, data: bytes, stamp_ns: int, frame_number: int, *, live_only: bool = False) -> None:
        info = SampleInfo(frame_number, stamp_ns, self.run_id)
        for sink in self.sinks:
            if not sink.done and (sink.live or not live_only):
                sink.publish(topic, data, stamp_ns, info)

    def finished(self) -> bool:
        """Every sink takes no more (the only output was a recording that reached its limit)."""
        return all(sink.done for sink in self.sinks)


def _describe(cfg: LaunchConfig) -> str:
    out = cfg.outputs
    parts = []
    if out.zenoh.enabled:
        parts.append(f"zenoh {out.zenoh.endpoint}")
    if out.ros2.enabled:
        parts.append(f"ROS 2 DDS domain {out.ros2.domain_id} (peers {', '.join(out.ros2.peers)})")
    if out.mcap.enabled:
        parts.append(f"mcap {out.mcap.path}")
    if out.foxglove.enabled:
        parts.append(f"foxglove ws://{out.foxglove.host}:{out.foxglove.port}")
    rate = "at the poses file's stamps" if cfg.fps is None else f"at {cfg.fps:g} fps"
    s = cfg.sensor
    model = "" if cfg.model is None else f", model {cfg.model.path}"
    color = f" + colour {s.color.width_px}x{s.color.height_px}" if cfg.outputs.color else ""
    return (f"{s.name} {s.width_px}x{s.height_px}{color} ({cfg.backend}{model}) on {cfg.namespace} {rate}; "
            + ", ".join(parts))  # fmt: skip


def freeze_setup_heap() -> None:
    """Move what the set-up made (torch, Mitsuba, the scene, the sinks: ~260k objects) out of the cyclic garbage
    collector's reach (``gc.freeze``): a full collection walked them all, a pause of ~150 ms (a late frame) every
    few hundred frames, and the younger collections 1 .. 2 ms a frame."""
    gc.collect()
    gc.freeze()


def run_frames(
    cfg: LaunchConfig,
    schedule: Schedule,
    renderer,
    publisher: Publisher,
    stop: threading.Event,
    capture_threads: int | None = CAPTURE_THREADS,
) -> tuple[int, float, int]:
    """The frame loop (``capture_threads``: torch threads of the capture worker, with ``overlap_capture``). Returns
    (frames published, seconds, late frames)."""
    pacer = Pacer(schedule, stop)
    meter = RateMeter()
    layout = TOPIC_LAYOUTS[cfg.topic_profile]
    color = cfg.sensor.color if cfg.outputs.color else None
    tf_static_cdr = serialize(tf_static(pacer.wall0_ns, cfg.outputs.world_z_up, layout, color), TF_MESSAGE)
    pose_parent = pose_parent_frame(cfg.outputs.world_z_up)
    publisher.send(TF_STATIC_TOPIC, tf_static_cdr, pacer.wall0_ns, 0)
    with rendered_frames(cfg, pacer, renderer, capture_threads) as rendered:
        frames = publish_frames(cfg, pacer, rendered, publisher, meter, tf_static_cdr, pose_parent)
    return frames, time.monotonic() - pacer.t0, pacer.late_frames


@contextmanager
def rendered_frames(cfg: LaunchConfig, pacer: Pacer, renderer, capture_threads: int | None = CAPTURE_THREADS):
    """(tick, rotation, translation, frame) of every frame in order: with ``overlap_capture`` (and a renderer that
    splits, ``dds_node.overlap``) the next frame's capture runs on a worker thread while this one is matched."""
    if cfg.overlap_capture and can_overlap(renderer):
        with CaptureAhead(pacer, renderer, cfg.max_frames, capture_threads) as ahead:
            yield ((tick, rot, trans, renderer.finish(cap, tick.t_s)) for tick, rot, trans, cap in ahead)
        return

    def one_by_one():
        n = 0
        while cfg.max_frames is None or n < cfg.max_frames:
            tick = pacer.next()
            if tick is None:
                return
            rot, trans = pacer.schedule.pose(tick.index, tick.t_s)
            yield tick, rot, trans, renderer.render(rot, trans, tick.t_s)  # time since start: extensions drift
            n += 1

    yield one_by_one()


def publish_frames(cfg: LaunchConfig, pacer: Pacer, rendered, publisher: Publisher, meter: RateMeter,
                   tf_static_cdr: bytes, pose_parent: str) -> int:  # fmt: skip
    """Publish every rendered frame, with /diagnostics (and /tf_static again) every ``status_period_s``. Returns the
    frames published."""
    frames = 0
    for tick, rot, trans, frame in rendered:
        msgs = frame_messages(
            frame.depth_mm,
            frame.ir if cfg.outputs.ir else None,
            cfg.sensor,
            tick.stamp_ns,
            cfg.namespace,
            pointcloud=cfg.outputs.pointcloud,
            pose=(rot, trans) if cfg.outputs.tf else None,
            pose_parent=pose_parent,
            layout=TOPIC_LAYOUTS[cfg.topic_profile],
            rgb=frame.rgb if cfg.outputs.color else None,
            registered_mm=frame.registered_mm if cfg.outputs.color else None,
        )
        for m in msgs:
            publisher.send(m.topic, m.data, tick.stamp_ns, tick.index)
        frames += 1
        meter.add(tick.t_s)
        if publisher.finished():
            break
        if meter.elapsed_s() >= cfg.status_period_s:
            report = RateReport(cfg.fps, meter.take(), frames, pacer.late_frames)
            publisher.send(DIAGNOSTICS_TOPIC, serialize(diagnostics(report, tick.stamp_ns), DIAGNOSTIC_ARRAY),
                           tick.stamp_ns, tick.index)  # fmt: skip
            # Late joiners (a viewer, a client that reconnects) need the static transform too.
            publisher.send(TF_STATIC_TOPIC, tf_static_cdr, tick.stamp_ns, tick.index, live_only=True)
            target = "" if cfg.fps is None else f" (target {cfg.fps:g})"
            log(f"frame {tick.index}: {report.achieved_fps:.2f} fps{target}, {pacer.late_frames} late")
    return frames


def run_node(launch_path: str) -> int:
    """Run the virtual camera of a launch file until SIGINT / SIGTERM (or max_frames). Returns the exit code.

    Raises:
        ConfigError: for a bad launch, sensor, scene or poses file, a busy port, an unavailable backend.
    """
    stop = threading.Event()
    with stop_on_signals(stop):
        cfg = load_launch(launch_path)
        if cfg.outputs.ros2.enabled:  # Cyclone DDS: the [ros] extra, checked before anything starts
            require("ros", f"{launch_path}: outputs.ros2")
        schedule = Schedule(cfg.trajectory, cfg.fps, cfg.source)  # reads a poses file before any port is opened
        # The renderer (and a model's graph) before any output opens.
        if cfg.torch_threads is not None:
            import torch

            torch.set_num_threads(cfg.torch_threads)
        renderer = make_renderer(cfg.backend, cfg.sensor, cfg.scene, cfg.seed, cfg.source, cfg.model)
        sinks = open_sinks(cfg)
        try:
            publisher = Publisher(sinks, new_run_id())
            for sink in sinks:
                for topic, typename, qos in topics(cfg):
                    sink.add_topic(topic, typename, qos)
            log(_describe(cfg))
            freeze_setup_heap()
            frames, seconds, late = run_frames(cfg, schedule, renderer, publisher, stop)
        finally:
            close_all(sinks)
    rate = frames / seconds if seconds > 0 else 0.0
    target = "" if cfg.fps is None else f", target {cfg.fps:g}"
    log(f"stopped after {frames} frames in {seconds:.1f} s ({rate:.2f} fps achieved{target}; {late} late)")
    sys.stdout.flush()
    return 0
