"""A pyrealsense2-style script (tests/node/rs_script.py) runs unchanged, but for its import and endpoint, against a
running node: a 64 x 48 Kinect with its RGB camera looking at a wall 1.5 m away, at 2 fps, over Zenoh on a loopback
port picked at test time; so do librealsense's colour examples (opencv_viewer_example.py, align-depth2color.py), and
their depth aligned to colour is the node's own registered depth. The same node also answers the client's request
checks (stream index, size, format, serial), its profiles report its rate, and an ``rs.syncer`` takes its framesets."""

from __future__ import annotations

import ast
import contextlib
import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml

import dds_node.client as rs
from dds_model.config import load_sensor, save_sensor
from dds_node import wire as w
from dds_node.client.rs_context import client_config
from tests.conftest import KINECT, ROOT, free_port, small_kinect

WALL_M = 1.5
STARTUP_MS = 90_000  # the node imports torch and Mitsuba first; the machine is shared
SCRIPT = ROOT / "tests" / "node" / "rs_script.py"
SCRIPT_TIMEOUT_S = 120
MIN_CALLS = 80
NOT_RS = {"np", "json", "sys"}  # calls on these are the script's own, not the camera API


@contextlib.contextmanager
def running_node(d, color: bool = False, **launch):
    """A node (64 x 48 Kinect, a wall, 2 fps, Zenoh on a free loopback port; ``color``: its RGB camera too) with
    ``launch``'s extra keys, up once a client got a frameset; yields its endpoint, and stops it with SIGTERM (exit 0)
    on the way out."""
    save_sensor(small_kinect(load_sensor(KINECT), 10, z_min_m=1.0, z_max_m=3.0), d / "tiny.yaml")
    wall = {"name": "wall", "primitive": "plane", "size": [20.0, 20.0], "pose": {"translation": [0.0, 0.0, WALL_M]}}
    (d / "wall.yaml").write_text(yaml.safe_dump({"objects": [wall]}))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    (d / "node.yaml").write_text(yaml.safe_dump({"sensor": str(d / "tiny.yaml"), "scene": str(d / "wall.yaml"),
                                                 "fps": 2.0, "trajectory": {"kind": "static"},
                                                 "outputs": {"ir": True, "color": color,
                                                             "zenoh": {"endpoint": endpoint}},
                                                 **launch}))  # fmt: skip
    log = open(d / "node.log", "w")  # noqa: SIM115 - closed below
    proc = subprocess.Popen([sys.executable, "-m", "dds_model.cli", "node", "--launch", str(d / "node.yaml")],
                            cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)  # fmt: skip
    try:
        pipe = rs.pipeline(endpoint=endpoint, topics=launch.get("topic_profile", "openni"))
        pipe.start(timeout_ms=STARTUP_MS)  # the camera is up once its calibration arrives
        pipe.wait_for_frames(STARTUP_MS)
        pipe.stop()
        yield endpoint
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            assert proc.wait(60) == 0, (d / "node.log").read_text()
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(60)
            log.close()


@pytest.fixture(scope="module")
def node(tmp_path_factory):
    """A running node with a colour stream; yields its endpoint."""
    with running_node(tmp_path_factory.mktemp("rs_node"), color=True) as endpoint:
        yield endpoint


def count_api_calls(path) -> int:
    """Calls in the script that go to the camera API (method calls and rs.* constructors)."""
    calls = 0
    for n in ast.walk(ast.parse(path.read_text())):
        if isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute):
            root = n.func
            while isinstance(root, ast.Attribute):
                root = root.value
            calls += not (isinstance(root, ast.Name) and root.id in NOT_RS)
    return calls


def test_the_script_has_enough_typical_calls():
    assert count_api_calls(SCRIPT) >= MIN_CALLS


def test_pyrealsense2_script_runs_against_the_node(node):
    run = subprocess.run([sys.executable, str(SCRIPT), node, str(WALL_M)], cwd=ROOT, capture_output=True, text=True,
                         timeout=SCRIPT_TIMEOUT_S)  # fmt: skip
    assert run.returncode == 0, run.stderr
    out = json.loads(run.stdout.strip().splitlines()[-1])
    assert out["streams"] == ["Depth", "Infrared 1"] and out["size"] == [64, 48]
    assert out["devices"] == ["camera"] and out["product_line"] == "DDS"
    assert abs(out["centre_m"] - WALL_M) < 0.05 * WALL_M and abs(out["filtered_m"] - WALL_M) < 0.1 * WALL_M
    # Hole filling only adds valid pixels (the Kinect's invalid band at the image border has no left neighbour).
    assert out["filtered_valid"] >= out["depth_valid"] > 0.5 and out["colored_max"] > 0


@pytest.mark.parametrize(
    ("args", "needle"),
    [((rs.stream.infrared, 2, 0, 0, rs.format.y8, 2), "index is 1"),
     ((rs.stream.depth, 640, 480, rs.format.z16, 30), "the camera streams 64x48"),
     ((rs.stream.depth, 0, 0, rs.format.y8, 30), "depth comes as z16"),
     ((rs.stream.color, 0, 0, rs.format.y16, 30), "color comes as rgb8 or bgr8"),
     ((rs.stream.color, 1), "color stream's index is 0")],
)  # fmt: skip
def test_requests_the_camera_cannot_serve_are_refused(node, args, needle):
    cfg = rs.config()
    cfg.enable_stream(rs.stream.depth)
    cfg.enable_stream(*args)
    pipe = rs.pipeline(endpoint=node)
    with pytest.raises(RuntimeError, match="Couldn't resolve requests") as err:
        pipe.start(cfg, timeout_ms=STARTUP_MS)
    assert needle in str(err.value)
    with pytest.raises(RuntimeError, match="between a start"):
        pipe.get_active_profile()
    # config.resolve refuses the same requests without starting anything, and can_resolve says so.
    wrapper = rs.pipeline_wrapper(pipe)
    with pytest.raises(RuntimeError, match="Couldn't resolve requests") as err:
        cfg.resolve(wrapper, timeout_ms=STARTUP_MS)
    assert needle in str(err.value)
    assert not cfg.can_resolve(wrapper, timeout_ms=STARTUP_MS)


def test_no_camera_at_an_endpoint_is_an_empty_device_list_and_no_device_connected():
    endpoint = f"tcp/127.0.0.1:{free_port()}"  # nothing listens there
    assert len(rs.context(endpoint, timeout_ms=200).query_devices()) == 0
    cfg = rs.config()
    with pytest.raises(RuntimeError, match="No device connected"):
        cfg.resolve(rs.pipeline_wrapper(rs.pipeline(endpoint=endpoint)), timeout_ms=200)
    assert not cfg.can_resolve(rs.pipeline_wrapper(rs.pipeline(endpoint=endpoint)), timeout_ms=200)
    with pytest.raises(TypeError, match="pipeline_wrapper"):
        rs.pipeline_wrapper("not a pipeline")


def test_enable_device_checks_the_serial(node):
    cfg = rs.config()
    cfg.enable_device("not-this-one")
    with pytest.raises(RuntimeError, match="serial number 'not-this-one'"):
        rs.pipeline(endpoint=node).start(cfg, timeout_ms=STARTUP_MS)
    cfg.enable_device("camera")
    pipe = rs.pipeline(endpoint=node)
    assert pipe.start(cfg, timeout_ms=STARTUP_MS).get_device().get_info(rs.camera_info.serial_number) == "camera"
    pipe.stop()


def test_a_pipeline_started_with_a_queue_or_a_callback_delivers_framesets_there(node):
    cfg = rs.config()
    cfg.enable_stream(rs.stream.depth)
    queue = rs.frame_queue(2)
    pipe = rs.pipeline(endpoint=node)
    pipe.start(cfg, queue, STARTUP_MS)
    try:
        first = queue.wait_for_frame(STARTUP_MS).as_frameset()
        second = queue.wait_for_frame(STARTUP_MS).as_frameset()
        assert first.get_depth_frame() and second.get_frame_number() > first.get_frame_number()
        with pytest.raises(RuntimeError, match="started with a callback or a frame_queue"):
            pipe.wait_for_frames(100)
    finally:
        pipe.stop()
    got = []
    pipe = rs.pipeline(endpoint=node)
    pipe.start(lambda f: got.append(f.as_frameset().get_depth_frame().get_frame_number()), timeout_ms=STARTUP_MS)
    try:
        deadline = time.monotonic() + STARTUP_MS / 1000
        while len(got) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert len(got) >= 2 and got == sorted(got), got
    finally:
        pipe.stop()
    with pytest.raises(TypeError, match="incompatible arguments"):
        rs.pipeline(endpoint=node).start(cfg, "not a callback")


def test_the_realsense_topic_profile_serves_depth_and_mono8_infra1(tmp_path):
    """A node with ``topic_profile: realsense`` (realsense2_camera's names): a client asking for the same layout
    gets depth and the y8 infrared (the mono8 image as sent, the same bytes as the openni layout's y8); y16 is
    refused (8 bits cannot give I x 1000 back); a client on the openni names finds no camera there."""
    with running_node(tmp_path, topic_profile="realsense") as endpoint:
        cfg = rs.config()
        cfg.enable_stream(rs.stream.depth)
        cfg.enable_stream(rs.stream.infrared, 1, 0, 0, rs.format.y8, 2)
        pipe = rs.pipeline(endpoint=endpoint, topics="realsense")
        pipe.start(cfg, timeout_ms=STARTUP_MS)
        try:
            frames = pipe.wait_for_frames(STARTUP_MS)
            depth, ir = frames.get_depth_frame(), frames.get_infrared_frame(1)
            ir_image = np.asanyarray(ir.get_data())
            assert ir_image.dtype == np.uint8 and ir_image.shape == (48, 64) and ir_image.max() > 0
            assert abs(depth.get_distance(32, 24) - WALL_M) < 0.1 * WALL_M
        finally:
            pipe.stop()
        y16 = rs.config()
        y16.enable_stream(rs.stream.depth)
        y16.enable_stream(rs.stream.infrared, 1, 0, 0, rs.format.y16, 2)
        with pytest.raises(RuntimeError, match="infrared comes as y8"):
            rs.pipeline(endpoint=endpoint, topics="realsense").start(y16, timeout_ms=STARTUP_MS)
        with pytest.raises(RuntimeError, match="No device connected: no /camera/depth/camera_info"):
            rs.pipeline(endpoint=endpoint).start(timeout_ms=1500)
        # This node has no colour stream (outputs.color off): asking for one is refused, as a camera without one.
        color = rs.config()
        color.enable_stream(rs.stream.depth)
        color.enable_stream(rs.stream.color)
        with pytest.raises(RuntimeError, match="Couldn't resolve requests: this camera has no color stream"):
            rs.pipeline(endpoint=endpoint, topics="realsense").start(color, timeout_ms=STARTUP_MS)
        everything = rs.config()
        everything.enable_all_streams()  # every stream it has: no colour here
        pipe = rs.pipeline(endpoint=endpoint, topics="realsense")
        got = {p.stream_type() for p in pipe.start(everything, timeout_ms=STARTUP_MS).get_streams()}
        pipe.stop()
        assert got == {rs.stream.depth, rs.stream.infrared}
    with pytest.raises(ValueError, match="topics must be one of openni, realsense"):
        rs.pipeline(topics="kinect")


def test_librealsense_colour_examples_run_and_align_to_colour_is_the_nodes_registered_depth(node, tmp_path):
    """opencv_viewer_example.py and align-depth2color.py (tests/node/rs_script.py color) run against the node; the
    depth they align to colour (rs.align through the extrinsics from /tf_static) is the node's depth_registered image
    of the same stamp: the same values, at most a pixel away (the node splats each depth pixel over its footprint,
    align projects its centre)."""
    import zenoh

    registered: dict[int, np.ndarray] = {}

    def on_sample(sample):
        info = w.unpack_attachment(sample.attachment.to_bytes())
        registered[info.stamp_ns] = w.image_to_array(w.deserialize(sample.payload.to_bytes(), w.IMAGE))

    session = zenoh.open(client_config(node))
    sub = session.declare_subscriber(
        "camera/depth_registered/image_raw", zenoh.handlers.Callback(on_sample, indirect=False)
    )
    try:
        out_path = tmp_path / "aligned.npz"
        run = subprocess.run([sys.executable, str(SCRIPT), node, str(WALL_M), "color", str(out_path)], cwd=ROOT,
                             capture_output=True, text=True, timeout=SCRIPT_TIMEOUT_S)  # fmt: skip
        assert run.returncode == 0, run.stderr
        time.sleep(1.0)  # the last frame's registered image may still be on its way
    finally:
        sub.undeclare()
        session.close()
    out = json.loads(run.stdout.strip().splitlines()[-1])
    assert out["viewer"] == [48, 128, 3] and out["viewer_color"] == [48, 64, 3] and out["product_line"] == "DDS"
    assert out["aligned"] == [48, 64] and out["images"] == [48, 128, 3] and out["color_fps"] == 2
    got = np.load(out_path)
    # The extrinsics are the colour camera's offset: depth point p is p - t in the colour camera (t = 25 mm right).
    assert np.allclose(got["rotation"], np.eye(3).reshape(-1)) and np.allclose(got["translation"], [-0.02503, 0, 0])
    node_reg = registered[int(got["stamp_ns"])].astype(np.int64)
    aligned = got["aligned"].astype(np.int64)
    assert aligned.shape == node_reg.shape and (aligned > 0).mean() > 0.5
    # Aligned pixels hold the values the node put within one pixel of them: not all, since a depth pixel here is
    # 0.89 colour pixels wide, and one whose footprint holds no colour pixel's centre is in none of the node's pixels
    # while align, projecting its centre, keeps it (measured: 85 % match).
    pad = np.pad(node_reg, 1)
    h, w_ = aligned.shape
    around = np.stack([pad[1 + dv : 1 + dv + h, 1 + du : 1 + du + w_] for dv in (-1, 0, 1) for du in (-1, 0, 1)])
    valid = aligned > 0
    assert (around == aligned[None]).any(axis=0)[valid].mean() > 0.8
    assert abs(np.median(aligned[valid]) - np.median(node_reg[node_reg > 0])) <= 7  # a lattice step at 1.5 m: 6 mm
    interior = (around > 0).all(axis=0)
    assert valid[interior].mean() > 0.95, valid[interior].mean()
    # bgr8 is the rgb8 image with its channels swapped: the grey wall is grey either way, and lit.
    color = got["color"]
    assert color.shape == (48, 64, 3) and color.max() > 0


def test_profiles_report_the_nodes_rate_and_the_achieved_one_is_measured(node):
    """fps() is the launch file's 2 fps whatever the request asked (30 here), as a device reports its mode's rate;
    get_achieved_fps() is the node's measurement from /diagnostics."""
    cfg = rs.config()
    cfg.enable_stream(rs.stream.depth, 0, 0, rs.format.z16, 30)
    cfg.enable_stream(rs.stream.color, 0, 0, rs.format.rgb8, 15)
    pipe = rs.pipeline(endpoint=node)
    profile = pipe.start(cfg, timeout_ms=STARTUP_MS)
    try:
        assert [p.fps() for p in profile.get_streams()] == [2, 2]
        assert isinstance(profile.get_stream(rs.stream.depth).fps(), int)
        pipe.wait_for_frames(STARTUP_MS)
        assert pipe.get_achieved_fps() is not None and 0 < pipe.get_achieved_fps() <= 2.2
        resolved = cfg.resolve(rs.pipeline_wrapper(rs.pipeline(endpoint=node)), STARTUP_MS)
        assert resolved.get_stream(rs.stream.color).fps() == 2
        assert [s.get_info(rs.camera_info.name) for s in resolved.get_device().sensors] == [
            "Stereo Module",
            "RGB Camera",
        ]
    finally:
        pipe.stop()


def test_a_syncer_gets_coherent_framesets_from_the_pipeline_and_groups_single_frames_by_stamp(node):
    """pyrealsense2's rs.syncer: empty polls and a timeout before anything came; a pipeline started into it delivers
    depth + colour framesets of one stamp each; frames given one by one come out grouped by stamp."""
    sync = rs.syncer(queue_size=2)
    assert not sync.poll_for_frames() and sync.try_wait_for_frames(50)[0] is False
    with pytest.raises(RuntimeError, match="Frame did not arrive in time!"):
        sync.wait_for_frames(50)
    cfg = rs.config()
    cfg.enable_stream(rs.stream.depth)
    cfg.enable_stream(rs.stream.color)
    pipe = rs.pipeline(endpoint=node)
    pipe.start(cfg, sync, STARTUP_MS)
    try:
        first = sync.wait_for_frames(STARTUP_MS)
        ok, second = sync.try_wait_for_frame(STARTUP_MS)
    finally:
        pipe.stop()
    assert ok and second.get_frame_number() > first.get_frame_number()
    for fs in (first, second):
        depth, color = fs.get_depth_frame(), fs.get_color_frame()
        assert depth and color and depth.get_timestamp() == color.get_timestamp() and len(fs) == 2
        assert np.asanyarray(color.get_data()).shape == (48, 64, 3)
    single = rs.syncer()
    for f in (first.get_depth_frame(), first.get_color_frame(), second.get_depth_frame()):
        single(f)  # the first stamp is complete once a frame of the next arrives
    grouped = single.poll_for_frames()
    assert len(grouped) == 2 and grouped.get_frame_number() == first.get_frame_number()
    assert not single.poll_for_frame()
    with pytest.raises(ValueError, match="queue_size"):
        rs.syncer(0)
