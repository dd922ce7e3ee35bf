"""Launch files, trajectories, pacing and the MCAP sink, in process (no node subprocess, no rendering)."""

from __future__ import annotations

import re
import threading

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader

from dds_model.base.conventions import is_rotation
from dds_model.base.errors import ConfigError
from dds_node import messages as m
from dds_node import wire as w
from dds_node.launch import (
    McapOutput,
    OrbitTrajectory,
    PosesFileTrajectory,
    StaticTrajectory,
    is_loopback,
    launch_key_table,
    load_launch,
)
from dds_node.pacing import Pacer, RateMeter
from dds_node.recover import recover_mcap
from dds_node.sinks import McapSink
from dds_node.trajectory import Schedule, orbit_pose, read_poses_file
from dds_node.transport import LATCHED, SENSOR_DATA
from dds_node.wire import SampleInfo, pack_attachment, topic_key, unpack_attachment
from tests.conftest import KINECT, ROOT

WALL = ROOT / "configs" / "scenes" / "wall.yaml"


def write_launch(tmp_path, **changes):
    data = {"sensor": str(KINECT), "scene": str(WALL), "fps": 10, "trajectory": {"kind": "static"}}
    for key, value in changes.items():
        if value is None:
            data.pop(key, None)
        else:
            data[key] = value
    path = tmp_path / "launch.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.mark.parametrize("name", ["kinect_v1_demo.yaml", "kinect_v1_30fps.yaml", "replay_capture.yaml"])
def test_shipped_launch_files_load(name):
    cfg = load_launch(ROOT / "launch" / name)
    assert cfg.sensor.name == "kinect_v1" and len(cfg.scene.objects) == 6
    assert cfg.outputs.zenoh.enabled and is_loopback(cfg.outputs.zenoh.endpoint.split("/")[1].rsplit(":", 1)[0])
    assert not cfg.outputs.foxglove.enabled
    if name == "kinect_v1_demo.yaml":
        assert isinstance(cfg.trajectory, OrbitTrajectory) and cfg.fps == 5.0
    elif name == "kinect_v1_30fps.yaml":
        assert isinstance(cfg.trajectory, OrbitTrajectory) and cfg.fps == 30.0 and cfg.overlap_capture
    else:
        assert isinstance(cfg.trajectory, PosesFileTrajectory) and cfg.fps is None
        assert len(read_poses_file(cfg.trajectory.path).stamps_ns) == 60


def test_launch_numbers_follow_the_sensor_files_rules(tmp_path):
    # One reader for sensor, scene and launch files: 1e1 (no dot, no exponent sign) is a number, as YAML 1.2 has it.
    path = write_launch(tmp_path)
    path.write_text(path.read_text().replace("fps: 10", "fps: 1e1"))
    assert load_launch(path).fps == 10.0


def test_defaults_and_relative_paths(tmp_path):
    (tmp_path / "scenes").mkdir()
    (tmp_path / "scenes" / "w.yaml").write_text(WALL.read_text())
    path = write_launch(tmp_path, scene="scenes/w.yaml", outputs={"mcap": {"path": "rec/out.mcap"}})
    cfg = load_launch(path)
    assert cfg.scene.source == str(tmp_path / "scenes" / "w.yaml")
    assert cfg.namespace == "/camera" and cfg.backend == "torch" and cfg.max_frames is None and cfg.seed == 0
    assert cfg.outputs.zenoh.endpoint == "tcp/127.0.0.1:7448"  # not 7447, the ROS 2 Zenoh router's default
    assert not cfg.outputs.ros2.enabled and cfg.outputs.world_z_up
    assert cfg.outputs.mcap.enabled and cfg.outputs.mcap.path == str(tmp_path / "rec" / "out.mcap")
    assert cfg.outputs.mcap.flush_period_s == McapOutput.flush_period_s
    assert cfg.outputs.ir and not cfg.outputs.pointcloud and not cfg.outputs.foxglove.enabled
    assert cfg.trajectory == StaticTrajectory()
    assert cfg.overlap_capture and cfg.torch_threads is None


def test_docs_node_md_launch_key_table_is_the_schema_s():
    begin, end = "<!-- launch-keys:", "<!-- launch-keys: end -->"
    text = (ROOT / "docs" / "node.md").read_text()
    start = text.index(begin)
    body = text[text.index("\n", start) + 1 : text.index(end)].strip().splitlines()
    regenerate = "python -c 'from dds_node.launch import launch_key_table; print(*launch_key_table(), sep=chr(10))'"
    assert body == launch_key_table(), f"docs/node.md: launch key table out of date; regenerate it with {regenerate}"


def test_the_launch_key_table_lists_every_key_of_the_shipped_launch_files():
    rows = launch_key_table()
    listed = [row.split("|")[1].strip().strip("`") for row in rows[2:]]
    assert len(listed) == len(set(listed)) and all(row.split("|")[4].strip() for row in rows[2:])

    def flat(mapping, prefix=""):
        return {k for key, v in mapping.items() for k in (flat(v, f"{prefix}{key}.") if isinstance(v, dict) else
                                                          [f"{prefix}{key}"])}  # fmt: skip

    for path in sorted((ROOT / "launch").glob("*.yaml")):
        assert flat(yaml.safe_load(path.read_text())) <= set(listed), path


@pytest.mark.parametrize(
    ("changes", "needle"),
    [
        ({"speed": 3}, "launch.yaml: speed: unknown key (allowed:"),
        ({"outputs": {"zenoh": {"endpont": "tcp/127.0.0.1:1"}}}, "outputs.zenoh.endpont: unknown key"),
        ({"trajectory": {"kind": "static", "radius_m": 1.0}}, "trajectory.radius_m: unknown key"),
        ({"scene": "nowhere.yaml"}, "scene: file not found:"),
        ({"sensor": "x" * 5000}, "sensor: not a usable path: 'xxx"),  # too long a name for the file system (fuzzed)
        ({"sensor": None}, "sensor: missing required field"),
        ({"fps": 0}, "fps: must be >= 0.001, got 0"),
        ({"fps": -5}, "fps: must be >= 0.001, got -5"),
        ({"fps": "fast"}, "fps: expected a number"),
        ({"fps": None}, "fps: missing required field"),
        ({"backend": "tensorrt"}, "backend: must be one of torch, onnxruntime"),
        ({"namespace": "camera"}, "namespace: expected an absolute ROS name"),
        ({"max_frames": 0}, "max_frames: must be >= 1"),
        ({"torch_threads": 0}, "torch_threads: must be >= 1"),
        ({"trajectory": {"kind": "spiral"}}, "trajectory.kind: must be one of static, orbit, poses_file"),
        ({"trajectory": {"kind": "orbit", "centre_m": [0, 0, 1], "radius_m": 1}}, "trajectory.period_s: missing"),
        ({"outputs": {"zenoh": {"endpoint": "tcp/10.1.2.3:7447"}}}, "not a loopback address; set allow_remote"),
        ({"outputs": {"zenoh": {"endpoint": "tcp/127.0.0.1"}}}, "expected PROTO/HOST:PORT"),
        ({"outputs": {"zenoh": {"endpoint": "tcp/127.0.0.1:70000"}}}, "a port in 1..65535"),
        ({"outputs": {"foxglove": {"host": "0.0.0.0"}}}, "outputs.foxglove.host: 0.0.0.0 is not a loopback"),
        ({"outputs": {"foxglove": {"port": 0}}}, "outputs.foxglove.port: must be >= 1"),
        ({"outputs": {"mcap": {"enabled": True}}}, "outputs.mcap.path: missing required field"),
        ({"outputs": {"mcap": {"path": "x.mcap", "compression": "gzip"}}}, "compression: must be one of zstd"),
        ({"outputs": {"zenoh": {"enabled": False}}}, "outputs: every output is disabled"),
        ({"outputs": {"ros2": {"peers": ["10.1.2.3"]}}}, "outputs.ros2.peers[0]: 10.1.2.3 is not a loopback address"),
        ({"outputs": {"ros2": {"peers": ["127.0.0.1", "a b"]}}}, "outputs.ros2.peers[1]: expected an IP address"),
        ({"outputs": {"ros2": {"peers": []}}}, "outputs.ros2.peers: expected a list of 1 to 64 hosts"),
        ({"outputs": {"ros2": {"domain_id": 233}}}, "outputs.ros2.domain_id: must be <= 232"),
        ({"outputs": {"ros2": {"multicast": True}}}, "outputs.ros2.multicast: unknown key"),
        ({"outputs": {"world_z_up": "yes"}}, "outputs.world_z_up: expected"),
        ({"outputs": {"color": "yes"}}, "outputs.color: expected"),
    ],
)
def test_bad_launch_files_name_the_file_and_field(tmp_path, changes, needle):
    with pytest.raises(ConfigError, match=re.escape(needle)) as info:
        load_launch(write_launch(tmp_path, **changes))
    assert str(info.value).startswith(f"{tmp_path / 'launch.yaml'}: ") and "\n" not in str(info.value)


def test_outputs_color_renders_the_sensors_colour_camera_also_for_a_model(tmp_path):
    """The colour camera is drawn only when the launch file asks: ``outputs.color`` switches the sensor's (the
    model's, with ``model:``) colour camera on, its calibration unchanged; the demo launch file has it on."""
    import torch

    from dds_model.config import load_sensor
    from dds_model.data.checkpoint import save_checkpoint
    from dds_model.sim.pipeline import DDSPipeline
    from dds_node.backend import make_renderer

    assert not load_launch(write_launch(tmp_path)).sensor.color.enabled
    on = load_launch(write_launch(tmp_path, outputs={"color": True}))
    assert on.outputs.color and on.sensor.color.enabled
    assert on.sensor.color.fx_px == load_sensor(KINECT).color.fx_px
    assert load_launch(ROOT / "launch" / "kinect_v1_demo.yaml").sensor.color.enabled
    with torch.no_grad():
        ckpt = save_checkpoint(tmp_path / "model.pt", DDSPipeline(load_sensor(KINECT)), {"kind": "dds-train-1"})
    cfg = load_launch(write_launch(tmp_path, sensor=None, model=str(ckpt), outputs={"color": True}))
    assert cfg.model is not None and cfg.sensor.color.enabled and not cfg.model.sensor.color.enabled
    renderer = make_renderer(cfg.backend, cfg.sensor, cfg.scene, cfg.seed, cfg.source, cfg.model)
    assert renderer.color is not None and renderer.pipeline is cfg.model.pipeline


def test_remote_endpoint_needs_allow_remote(tmp_path):
    path = write_launch(tmp_path, outputs={"zenoh": {"endpoint": "tcp/10.1.2.3:7447", "allow_remote": True}})
    assert load_launch(path).outputs.zenoh.endpoint == "tcp/10.1.2.3:7447"
    assert is_loopback("127.0.0.5") and is_loopback("[::1]") and is_loopback("localhost") and not is_loopback("::")


def test_existing_mcap_is_refused_unless_overwrite(tmp_path):
    (tmp_path / "old.mcap").write_bytes(b"x")
    with pytest.raises(ConfigError, match="outputs.mcap.path: .*already exists"):
        load_launch(write_launch(tmp_path, outputs={"mcap": {"path": "old.mcap"}}))
    assert load_launch(write_launch(tmp_path, outputs={"mcap": {"path": "old.mcap", "overwrite": True}}))


def test_poses_file_trajectory_rejects_fps_and_bad_rows(tmp_path):
    csv_path = tmp_path / "frames.csv"
    header = "frame,stamp_ns,depth,tx,ty,tz,qx,qy,qz,qw\n"
    csv_path.write_text(header + "0,0,d.png,0,0,0,0,0,0,1\n1,100,d.png,0,0,0.1,0,0,0,1\n")
    traj = {"kind": "poses_file", "path": "frames.csv"}
    with pytest.raises(ConfigError, match="fps: not used with a poses_file trajectory"):
        load_launch(write_launch(tmp_path, trajectory=traj))
    cfg = load_launch(write_launch(tmp_path, trajectory=traj, fps=None))
    assert cfg.fps is None and cfg.trajectory.path == str(csv_path)
    # A capture folder works as well as its frames.csv.
    assert load_launch(write_launch(tmp_path, trajectory={**traj, "path": "."}, fps=None)).trajectory == cfg.trajectory
    csv_path.write_text(header + "0,50,d.png,0,0,0,0,0,0,1\n1,50,d.png,0,0,0,0,0,0,1\n")
    with pytest.raises(ConfigError, match=r"frames.csv: line 3: .*both must increase"):
        Schedule(cfg.trajectory, None)
    csv_path.write_text(header + "0,0,d.png,0,0,0,0,0,0,2\n")
    with pytest.raises(ConfigError, match=r"line 2.qx..qw: pose is not a rotation"):
        Schedule(cfg.trajectory, None)


def test_poses_file_schedule_plays_its_stamps_and_loops(tmp_path):
    csv_path = tmp_path / "frames.csv"
    rows = ["frame,stamp_ns,depth,tx,ty,tz,qx,qy,qz,qw"]
    rows += [f"{i},{5_000_000_000 + i * 100_000_000},d.png,{i * 0.1},0,0,0,0,0,1" for i in range(3)]
    csv_path.write_text("\n".join(rows) + "\n")
    loop = Schedule(PosesFileTrajectory(str(csv_path), speed=2.0, loop=True), None)
    assert loop.length is None
    # Stamps 0, 0.1, 0.2 s at double speed; the next loop starts one median period after the last pose.
    assert [round(loop.due_s(i), 9) for i in range(5)] == [0.0, 0.05, 0.1, 0.15, 0.2]
    assert np.allclose(loop.pose(4, 0.0)[1], [0.1, 0, 0])
    once = Schedule(PosesFileTrajectory(str(csv_path), loop=False), None)
    assert once.length == 3


def test_orbit_keeps_looking_at_the_centre():
    traj = OrbitTrajectory(centre_m=(0.0, 0.3, 1.4), radius_m=1.4, height_m=0.3, period_s=20.0)
    rot, eye = orbit_pose(traj, 0.0)
    assert np.allclose(eye, [0, 0, 0])
    for t in (0.0, 3.0, 7.5, 12.0):
        rot, eye = orbit_pose(traj, t)
        assert is_rotation(rot)
        to_centre = np.array(traj.centre_m) - eye
        assert np.allclose(rot[:, 2], to_centre / np.linalg.norm(to_centre))  # optical z looks at the centre
        assert abs(rot[1, 0]) < 1e-9  # optical x stays horizontal (no roll)
        assert np.isclose(np.hypot(eye[0], eye[2] - 1.4), 1.4)
    quarter = orbit_pose(traj, 5.0)[1]
    assert np.allclose(quarter, [1.4, 0.0, 1.4])
    swing = OrbitTrajectory(centre_m=(0.0, 0.0, 1.0), radius_m=1.0, height_m=0.0, period_s=4.0, arc_deg=60.0)
    angle = np.degrees(np.arctan2(orbit_pose(swing, 1.0)[1][0], 1.0 - orbit_pose(swing, 1.0)[1][2]))
    assert np.isclose(angle, 30.0)  # at a quarter period the swing is at its extreme, +arc/2


class FakeClock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


class FakeStop(threading.Event):
    """A stop event whose wait advances the fake clock instead of sleeping."""

    def __init__(self, clock):
        super().__init__()
        self.clock = clock

    def wait(self, timeout=None):
        self.clock.t += timeout
        return self.is_set()


def test_pacer_is_steady_when_rendering_keeps_up_and_slips_without_bursting():
    clock = FakeClock()
    pacer = Pacer(Schedule(StaticTrajectory(), 10.0), FakeStop(clock), clock=clock, wall_ns=lambda: 10**18)
    ticks = []
    for render_s in [0.02, 0.02, 0.02, 0.35, 0.02, 0.02]:
        tick = pacer.next()
        ticks.append(tick)
        clock.t += render_s
    starts = [round(t.t_s, 6) for t in ticks]
    # 0, 0.1, 0.2, 0.3; the frame at 0.3 took 0.35 s, so the next starts late at 0.65, and the schedule resumes
    # 0.1 s after it (0.75), instead of rushing out the frames that were due at 0.4, 0.5 and 0.6.
    assert starts == [0.0, 0.1, 0.2, 0.3, 0.65, 0.75]
    assert [t.late for t in ticks] == [False, False, False, False, True, False] and pacer.late_frames == 1
    assert [t.index for t in ticks] == list(range(6))
    stamps = [t.stamp_ns for t in ticks]
    assert stamps[0] == 10**18 and all(b > a for a, b in zip(stamps, stamps[1:], strict=False))
    assert stamps[1] - stamps[0] == 100_000_000


def test_pacer_stops_on_the_event_and_at_the_end_of_a_poses_file(tmp_path):
    clock = FakeClock()
    stop = FakeStop(clock)
    pacer = Pacer(Schedule(StaticTrajectory(), 10.0), stop, clock=clock)
    assert pacer.next() is not None
    stop.set()
    assert pacer.next() is None
    csv_path = tmp_path / "frames.csv"
    csv_path.write_text("frame,stamp_ns,depth,tx,ty,tz,qx,qy,qz,qw\n0,0,d,0,0,0,0,0,0,1\n1,9,d,0,0,0,0,0,0,1\n")
    once = Pacer(Schedule(PosesFileTrajectory(str(csv_path), loop=False), None), FakeStop(clock), clock=clock)
    assert once.next() is not None and once.next() is not None and once.next() is None


def test_rate_meter_reads_the_frame_rate_from_start_times():
    meter = RateMeter()
    for i in range(11):
        meter.add(i * 0.2)
    assert np.isclose(meter.elapsed_s(), 2.0) and np.isclose(meter.take(), 5.0)
    meter.add(2.0 + 1.0)  # one frame a second later: the window starts at the last reported frame
    assert np.isclose(meter.take(), 1.0)


def test_attachment_and_keys():
    info = SampleInfo(frame_number=12, stamp_ns=STAMP_NS, run_id=2**64 - 1)
    assert unpack_attachment(pack_attachment(info)) == info
    assert unpack_attachment(b"short") is None and unpack_attachment(None) is None
    assert topic_key("/camera/depth/image_rect_raw") == "camera/depth/image_rect_raw"


STAMP_NS = 1_700_000_000_000_000_000


def _write_recording(path, frames, flush_period_s=1e-6):
    sink = McapSink(McapOutput(enabled=True, path=str(path), flush_period_s=flush_period_s), "test")
    sink.add_topic("/camera/depth/image_rect_raw", w.IMAGE, SENSOR_DATA)
    sink.add_topic("/tf_static", w.TF_MESSAGE, LATCHED)
    sink.publish("/tf_static", w.serialize(m.tf_static(STAMP_NS), w.TF_MESSAGE), STAMP_NS, SampleInfo(0, STAMP_NS, 1))
    images = []
    for i in range(frames):
        d = np.full((12, 16), 1000 + i, np.uint16)
        stamp = STAMP_NS + i * 10**8
        sink.publish("/camera/depth/image_rect_raw", w.serialize(m.depth_image(d, stamp), w.IMAGE), stamp,
                     SampleInfo(i, stamp, 1))  # fmt: skip
        images.append(d)
    return sink, images


def test_mcap_sink_writes_a_ros2_profile_file_with_summary(tmp_path):
    sink, images = _write_recording(tmp_path / "a.mcap", 5)
    sink.close()
    sink.close()  # idempotent
    with open(tmp_path / "a.mcap", "rb") as fh:
        reader = make_reader(fh)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        assert summary.statistics.message_count == 6 and summary.chunk_indexes
        schemas = {s.name: s for s in summary.schemas.values()}
        assert set(schemas) == {w.IMAGE, w.TF_MESSAGE} and schemas[w.IMAGE].encoding == "ros2msg"
        assert schemas[w.IMAGE].data.decode() == m.schema_text(w.IMAGE)
        chans = {c.topic: c for c in summary.channels.values()}
        assert chans["/tf_static"].message_encoding == "cdr"
        assert "durability: 1" in chans["/tf_static"].metadata["offered_qos_profiles"]
        depth = [w.image_to_array(w.deserialize(msg.data, w.IMAGE)) for _, ch, msg in reader.iter_messages()
                 if ch.topic.endswith("image_rect_raw")]  # fmt: skip
    assert all(np.array_equal(a, b) for a, b in zip(depth, images, strict=True))


def test_an_unfinished_mcap_is_recovered_up_to_its_last_chunk(tmp_path):
    src = tmp_path / "killed.mcap"
    sink, images = _write_recording(src, 8)  # every publish closes a chunk (flush period ~0)
    sink.file.flush()
    whole = src.read_bytes()  # what a SIGKILL leaves: chunks on disk, no summary, no footer
    with open(src, "rb") as fh:
        with pytest.raises(Exception):  # noqa: B017 - the reader's own error type for a missing footer varies
            make_reader(fh).get_summary()
    # Every chunk that reached the disk comes back...
    r = recover_mcap(src, tmp_path / "all.mcap")
    assert (r.messages, r.channels, r.complete) == (9, 2, False) and r.stopped_at.startswith("truncated")
    assert same_arrays(_depth_messages(tmp_path / "all.mcap"), images)
    # ... and a file cut in the middle of a chunk keeps the chunks before the cut, in order.
    src.write_bytes(whole[: len(whole) * 6 // 10])
    r = recover_mcap(src, tmp_path / "cut.mcap")
    got = _depth_messages(tmp_path / "cut.mcap")
    assert 2 <= len(got) < 8 and same_arrays(got, images[: len(got)]) and r.messages == len(got) + 1
    sink.file.close()


def _depth_messages(path):
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        count = reader.get_summary().statistics.message_count  # a complete file: summary present
        out = [w.image_to_array(w.deserialize(msg.data, w.IMAGE)) for _, ch, msg in reader.iter_messages()
               if ch.topic.endswith("image_rect_raw")]  # fmt: skip
    assert count == len(out) + 1  # plus /tf_static
    return out


def same_arrays(a, b):
    return len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))


def test_an_unknown_backend_is_refused_in_one_line():
    # Both backends ship with the package (export is part of this distribution): only an unknown name is refused.
    from dds_node.backend import make_renderer

    with pytest.raises(ConfigError, match="backend: must be one of torch, onnxruntime"):
        make_renderer("tensorrt", None, None, 0, "launch.yaml")


@pytest.mark.parametrize("backend", ["torch", "onnxruntime"])
def test_both_backends_render_the_wall_through_the_same_interface(backend):
    from dds_model.config import load_sensor
    from dds_node.backend import make_renderer
    from tests.conftest import small_kinect, wall_scene

    sensor = small_kinect(load_sensor(KINECT), 10, z_min_m=1.0, z_max_m=3.0)
    frame = make_renderer(backend, sensor, wall_scene(1.5), 0).render(np.eye(3), np.zeros(3))
    assert frame.depth_mm.dtype == np.uint16 and frame.depth_mm.shape == (48, 64)
    assert abs(np.median(frame.depth_mm[frame.depth_mm > 0]) - 1500) < 0.03 * 1500  # 64 x 48: coarse disparities


def test_busy_ports_are_config_errors_naming_the_field():
    import socket

    from dds_node.launch import FoxgloveOutput, ZenohOutput
    from dds_node.sinks import FoxgloveSink, ZenohSink

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        with pytest.raises(ConfigError, match=f"x.yaml: outputs.foxglove.port: cannot serve on 127.0.0.1:{port}"):
            FoxgloveSink(FoxgloveOutput(enabled=True, port=port), "x.yaml")
        with pytest.raises(ConfigError, match=f"outputs.zenoh.endpoint: cannot listen on tcp/127.0.0.1:{port}: "
                                              f"port {port} is already in use; choose another endpoint$"):  # fmt: skip
            ZenohSink(ZenohOutput(endpoint=f"tcp/127.0.0.1:{port}"), "x.yaml")


def test_zenoh_on_the_ros2_zenoh_routers_port_says_so():
    import errno
    import socket

    from dds_node.launch import ZenohOutput
    from dds_node.sinks import ZenohSink

    router = socket.socket()
    try:
        router.bind(("127.0.0.1", 7447))  # stands in for rmw_zenohd (if one runs here, the port is busy anyway)
        router.listen()
    except OSError as exc:
        assert exc.errno == errno.EADDRINUSE
    try:
        with pytest.raises(ConfigError, match="port 7447 is already in use .7447 is the ROS 2 Zenoh router's default"):
            ZenohSink(ZenohOutput(endpoint="tcp/127.0.0.1:7447"), "x.yaml")
    finally:
        router.close()
