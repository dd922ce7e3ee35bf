"""The node's two-stage frame pipeline (dds_node/overlap.py): with the next frame's capture on a worker thread, the
node publishes the same frames (depth and IR, byte for byte, for a fixed seed) in the same order with monotonic
stamps as one frame after another; late frames are counted; a failing capture reaches the node's thread; the worker
stops when the node does. A real renderer (a 64 x 48 Kinect), in process, with a recording publisher."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import yaml

from dds_model.config import load_sensor, save_sensor
from dds_node import node
from dds_node.backend import make_renderer
from dds_node.launch import MAX_FPS, load_launch
from dds_node.overlap import CaptureAhead, can_overlap
from dds_node.pacing import Pacer
from dds_node.trajectory import Schedule
from dds_node.wire import DEPTH_TOPIC, IR_TOPIC
from tests.conftest import KINECT, ROOT, small_kinect

FRAMES = 5


class Recorder:
    """A Publisher that keeps what it is sent."""

    def __init__(self):
        self.sent: list[tuple[str, bytes, int, int]] = []

    def send(self, topic, data, stamp_ns, frame_number, *, live_only=False):
        self.sent.append((topic, data, stamp_ns, frame_number))

    def finished(self):
        return False


@pytest.fixture(scope="module")
def launch_file(tmp_path_factory):
    d = tmp_path_factory.mktemp("overlap")
    save_sensor(small_kinect(load_sensor(KINECT), 10, z_min_m=0.8, z_max_m=3.0), d / "tiny.yaml")
    data = {"sensor": str(d / "tiny.yaml"), "scene": str(ROOT / "configs/scenes/tabletop.yaml"), "fps": MAX_FPS,
            "seed": 7, "max_frames": FRAMES, "status_period_s": 0.01,
            "trajectory": {"kind": "static"},  # an orbit's poses follow the (run-dependent) start times
            "outputs": {"mcap": {"enabled": True, "path": str(d / "unused.mcap")}}}  # fmt: skip
    (d / "node.yaml").write_text(yaml.safe_dump(data))
    return d / "node.yaml"


def run(launch_file, overlap: bool):
    cfg = load_launch(launch_file)
    cfg = type(cfg)(**{**cfg.__dict__, "overlap_capture": overlap})
    renderer = make_renderer(cfg.backend, cfg.sensor, cfg.scene, cfg.seed, cfg.source)
    assert can_overlap(renderer)
    rec = Recorder()
    frames, _, late = node.run_frames(cfg, Schedule(cfg.trajectory, cfg.fps, cfg.source), renderer, rec,
                                      threading.Event())  # fmt: skip
    return frames, late, rec.sent


def test_overlapped_frames_are_the_frames_one_after_another_in_order(launch_file):
    results = {overlap: run(launch_file, overlap) for overlap in (False, True)}
    for overlap, (frames, late, sent) in results.items():
        assert frames == FRAMES
        # At MAX_FPS (1 ms a frame) every frame after the first starts late (and is counted): even this small
        # frame takes several ms (at 200 fps, 1 of 4 came in time once the matcher ran x2 faster on AVX2).
        assert late >= FRAMES - 1
        depth = [(stamp, n) for topic, _, stamp, n in sent if topic.endswith(DEPTH_TOPIC)]
        assert [n for _, n in depth] == list(range(FRAMES)), overlap
        stamps = [s for s, _ in depth]
        assert all(b > a for a, b in zip(stamps, stamps[1:], strict=False)), overlap
        assert any(topic == "/diagnostics" for topic, *_ in sent)

    def images(sent, suffix):
        return [data for topic, data, *_ in sent if topic.endswith(suffix)]

    plain, ahead = results[False][2], results[True][2]
    for suffix in (DEPTH_TOPIC, IR_TOPIC):
        a, b = images(plain, suffix), images(ahead, suffix)
        assert len(a) == len(b) == FRAMES
        # Stamps differ between runs (the header's first bytes); the image data after the header is the frame.
        for x, y in zip(a, b, strict=True):
            assert x[-4000:] == y[-4000:]
        assert len({x[-4000:] for x in a}) == FRAMES  # every frame draws its own noise: frames differ


class Failing:
    def __init__(self, fail_at: int):
        self.fail_at, self.captured = fail_at, 0

    def capture(self, rot, trans):
        if self.captured == self.fail_at:
            raise RuntimeError("capture failed")
        self.captured += 1
        return np.zeros(1)

    def finish(self, cap, time_s):
        return cap


def pacer(fps=1000.0):
    from dds_node.trajectory import StaticTrajectory

    return Pacer(Schedule(StaticTrajectory(), fps), threading.Event())


def test_a_failing_capture_is_raised_on_the_nodes_thread_after_the_frames_before_it():
    got = []
    with pytest.raises(RuntimeError, match="capture failed"), CaptureAhead(pacer(), Failing(3)) as ahead:
        for tick, *_ in ahead:
            got.append(tick.index)
    assert got == [0, 1, 2]


def test_the_worker_stays_one_frame_ahead_and_stops_with_the_node():
    renderer = Failing(10**9)
    with CaptureAhead(pacer(), renderer) as ahead:
        for tick, *_ in ahead:
            if tick.index == 3:
                break
    assert not ahead._thread.is_alive()
    assert renderer.captured <= 5  # frames 0 .. 3 taken, at most frame 4 captured ahead (and dropped)


@pytest.mark.parametrize("post", ["none", "normal"])
def test_the_ir_noise_drawn_in_capture_gives_the_pipelines_frames(post):
    """Simulator.capture draws the IR stage's noise (the node's worker runs it ahead) where the post-process draws
    none; either way a seed's frames are DDSPipeline.run's, frame after frame from one generator."""
    import dataclasses

    import torch

    from dds_model.config import load_scene
    from dds_model.data.simulator import Simulator

    sensor = small_kinect(load_sensor(KINECT), 10, z_min_m=0.8, z_max_m=3.0)
    sensor = sensor.replace(postprocess=dataclasses.replace(sensor.postprocess, kind=post, sigma_m=0.01))
    sim = Simulator(sensor, load_scene(ROOT / "configs/scenes/tabletop.yaml"), seed=3)
    rot, trans = np.eye(3), np.array([0.02, 0.0, 0.0])
    caps = [sim.capture(rot, trans * i) for i in range(3)]
    assert all((c.sensed is None) == (post == "normal") for c in caps)
    frames = [sim.finish(c, 0.1 * i) for i, c in enumerate(caps)]
    pipe, generator = sim.pipeline, torch.Generator().manual_seed(3)
    with torch.no_grad():
        for i, frame in enumerate(frames):
            geometry = pipe.capture_stage(sim.scene, torch.eye(3), torch.tensor(trans * i, dtype=torch.float32))
            res = pipe.run(geometry, torch.tensor([0.1 * i]), generator)
            assert np.array_equal(frame.ir, res.ir[0, 0].numpy()), i
            assert np.array_equal(frame.depth_m, np.where(res.valid[0, 0], res.depth[0, 0], np.nan), equal_nan=True)


def test_the_benchmarks_node_loop_stops_after_its_seconds():
    """dds bench's node_fps runs the node's loop until a time (not a frame count) has been timed."""
    from dds_model.config import load_scene
    from dds_node.bench import node_loop_fps

    sensor = small_kinect(load_sensor(KINECT), 10, z_min_m=0.8, z_max_m=3.0)
    scene = load_scene(ROOT / "configs/scenes/tabletop.yaml")
    r = node_loop_fps(sensor, scene, None, True, seconds=0.3, min_frames=3)
    assert r.frames >= 3 and r.fps > 0 and r.frames / r.fps >= 0.3
    with pytest.raises(ValueError, match="frames or seconds"):
        node_loop_fps(sensor, scene, None, True)
