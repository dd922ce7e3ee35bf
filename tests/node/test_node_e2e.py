"""``dds node`` as a separate process: a client receives frames of a known wall over Zenoh, the MCAP it wrote is read
back, a killed node's recording is recovered, a restarted node is picked up again, a slow consumer gets the newest frame
with drops counted while the node's memory stays flat, and bad launch files fail in one line, leaving nothing behind.

Everything runs on loopback ports picked free at test time, with small sensors so frames render in a fraction of a
second on 2 cores.
"""

from __future__ import annotations

import base64
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from rosbags.rosbag2.storage_mcap import McapReader

from dds_model.config import load_sensor, save_sensor
from dds_node import client as rs
from dds_node import messages as m
from dds_node import wire as w
from dds_node.recover import recover_mcap
from tests.conftest import KINECT, ROOT, free_port, small_kinect

WALL_M = 1.5
PERIOD_NS = 500_000_000  # 2 fps for the wall stream: a 160 x 120 frame renders well within it, even on a busy machine
STARTUP_MS = 90_000  # a node imports torch and Mitsuba and builds its renderer first; the machine is shared
FRAME_MS = 20_000
EXIT_S = 60


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A 160 x 120 and a 64 x 48 Kinect (depth range narrowed to what the wall needs, to render fast) and a wall."""
    d = tmp_path_factory.mktemp("node_inputs")
    kinect = load_sensor(KINECT)
    save_sensor(small_kinect(kinect, 4, z_min_m=1.0, z_max_m=2.5), d / "small.yaml")
    save_sensor(small_kinect(kinect, 10, z_min_m=1.0, z_max_m=3.0), d / "tiny.yaml")
    wall = {"objects": [{"name": "wall", "primitive": "plane", "size": [20.0, 20.0],
                         "pose": {"translation": [0.0, 0.0, WALL_M]}}]}  # fmt: skip
    (d / "wall.yaml").write_text(yaml.safe_dump(wall))
    return d


def write_launch(path: Path, files: Path, sensor: str, **extra) -> Path:
    data = {"sensor": str(files / sensor), "scene": str(files / "wall.yaml"), "trajectory": {"kind": "static"}}
    data.update(extra)
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


class Node:
    """``dds node --launch F`` in its own process group, its output in a log file."""

    def __init__(self, launch: Path, log: Path):
        self.log_path = log
        self.log = open(log, "w")  # noqa: SIM115 - closed in wait()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "dds_model.cli", "node", "--launch", str(launch)],
            cwd=ROOT, stdout=self.log, stderr=subprocess.STDOUT, start_new_session=True,
        )  # fmt: skip

    def signal(self, sig: int) -> None:
        self.proc.send_signal(sig)

    def wait(self, timeout: float = EXIT_S) -> int:
        rc = self.proc.wait(timeout)
        self.log.close()
        return rc

    def output(self) -> str:
        return self.log_path.read_text()

    def stop(self) -> None:
        """Make sure nothing is left running, whatever the test did."""
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(EXIT_S)
        if not self.log.closed:
            self.log.close()
        assert_group_gone(self.proc.pid)


def assert_group_gone(pgid: int) -> None:
    with pytest.raises(ProcessLookupError):
        os.killpg(pgid, 0)


@contextmanager
def running(launch: Path, log: Path):
    node = Node(launch, log)
    try:
        yield node
    finally:
        node.stop()


def rss_kb(pid: int) -> int | None:
    """The process's resident memory, kB; None once it has exited (a zombie's status has no VmRSS)."""
    try:
        lines = Path(f"/proc/{pid}/status").read_text().splitlines()
    except FileNotFoundError:
        return None
    return next((int(line.split()[1]) for line in lines if line.startswith("VmRSS:")), None)


def frames_published(log: str) -> int:
    line = [ln for ln in log.splitlines() if "stopped after" in ln][-1]
    return int(line.split("stopped after ")[1].split()[0])


def read_mcap(path: Path):
    """(summary, {topic: [(log_time, message object)]}) of a finished MCAP, through the mcap library."""
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        by_topic: dict[str, list] = {}
        for schema, channel, msg in reader.iter_messages():
            by_topic.setdefault(channel.topic, []).append((msg.log_time, w.deserialize(msg.data, schema.name)))
    return summary, by_topic


def foxglove_channels(port: int, timeout_s: float = 10.0) -> dict[str, dict]:
    """Open a WebSocket to the Foxglove server by hand and return the channels it advertises, by topic."""
    sock = socket.create_connection(("127.0.0.1", port), timeout=timeout_s)
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall(
        (f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
         f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
         "Sec-WebSocket-Protocol: foxglove.sdk.v1, foxglove.websocket.v1\r\n\r\n").encode()
    )  # fmt: skip
    buf = b""
    while b"\r\n\r\n" not in buf:
        buf += sock.recv(4096)
    head, buf = buf.split(b"\r\n\r\n", 1)
    assert b" 101 " in head.split(b"\r\n")[0], head

    def read(n):
        nonlocal buf
        while len(buf) < n:
            chunk = sock.recv(65536)
            assert chunk, "connection closed"
            buf += chunk
        out, buf = buf[:n], buf[n:]
        return out

    channels: dict[str, dict] = {}
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not any(t.endswith("image_rect_raw") for t in channels):
        b0, b1 = read(2)
        n = b1 & 0x7F
        n = int.from_bytes(read(2 if n == 126 else 8), "big") if n >= 126 else n
        payload = read(n)
        if b0 & 0x0F == 0x1:  # text frame: a JSON op
            op = json.loads(payload)
            if op.get("op") == "advertise":
                channels.update({c["topic"]: c for c in op["channels"]})
    sock.close()
    return channels


# ------------------------------------------------------------------------------------------------------------ tests


def test_wall_stream_camera_info_and_a_complete_mcap_after_sigterm(tmp_path, files):
    port, fox_port = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    rec = tmp_path / "rec.mcap"
    launch = write_launch(
        tmp_path / "wall.yaml", files, "small.yaml", fps=1e9 / PERIOD_NS,
        outputs={"pointcloud": True, "zenoh": {"endpoint": endpoint},
                 "mcap": {"path": str(rec), "flush_period_s": 0.5},
                 "foxglove": {"enabled": True, "port": fox_port}},
    )  # fmt: skip
    sensor = load_sensor(files / "small.yaml")
    with running(launch, tmp_path / "node.log") as node:
        pipe = rs.Pipeline(endpoint=endpoint, namespace="/camera")
        cfg = rs.Config()
        cfg.enable_stream(rs.stream.depth, 160, 120, rs.format.z16, 2)
        cfg.enable_stream(rs.stream.infrared)
        profile = pipe.start(cfg, timeout_ms=STARTUP_MS)
        channels = foxglove_channels(fox_port)
        sets = [pipe.wait_for_frames(FRAME_MS) for _ in range(10)]
        dropped = pipe.get_dropped_frames()
        pipe.stop()
        node.signal(signal.SIGTERM)
        assert node.wait() == 0, node.output()
    log = node.output()

    # The profile and the depth frames, as a pyrealsense2 user sees them.
    assert profile.get_device().first_depth_sensor().get_depth_scale() == 0.001
    intr = profile.get_stream(rs.stream.depth).as_video_stream_profile().get_intrinsics()
    assert (intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy) == (
        160, 120, sensor.fx_px, sensor.fy_px, sensor.cx_px, sensor.cy_px)  # fmt: skip
    depth = [s.get_depth_frame() for s in sets]
    for f in depth:
        img = f.get_data()
        assert img.dtype == np.uint16 and img.shape == (120, 160)
        valid = img[img > 0]
        assert valid.size > 0.8 * img.size
        assert abs(np.median(valid) / 1000.0 - WALL_M) <= 0.01 * WALL_M  # the known wall, within 1 %
        # One pixel: the device's noise at 1.5 m is 3.5 mm (Nguyen) at 640 x 480, four times that at a quarter of
        # the focal length: within 3 % (3 sigma).
        assert abs(f.get_distance(80, 60) - WALL_M) <= 0.03 * WALL_M
        # camera_info of the same stamp and frame, matching the image and the sensor
        info = f.camera_info
        assert m.stamp_to_ns(info.header.stamp) == f.get_stamp_ns() and info.header.frame_id == m.DEPTH_FRAME_ID
        assert (info.width, info.height) == (f.get_width(), f.get_height())
        assert np.allclose(info.k, [sensor.fx_px, 0, sensor.cx_px, 0, sensor.fy_px, sensor.cy_px, 0, 0, 1])
    ir = [s.get_infrared_frame() for s in sets]
    assert all(i.get_stamp_ns() == d.get_stamp_ns() and i.get_data().max() > 0 for i, d in zip(ir, depth, strict=True))
    numbers = [f.get_frame_number() for f in depth]
    stamps = [f.get_stamp_ns() for f in depth]
    assert np.all(np.diff(numbers) == 1) and dropped == 0 and all(s.dropped_before == 0 for s in sets[1:])
    assert np.all(np.diff(stamps) > 0)
    # Paced at 2 fps: a frame that started on schedule is exactly 500 ms after the previous one, a late one later
    # (its rendering took longer), never earlier (no burst to catch up). How many are late depends on the load.
    gaps = np.diff(stamps)
    assert np.all(gaps >= PERIOD_NS - 1000) and np.sum(np.abs(gaps - PERIOD_NS) <= 1000) >= 1, gaps
    assert np.isclose(depth[1].get_timestamp() - depth[0].get_timestamp(), (stamps[1] - stamps[0]) / 1e6)

    # Foxglove advertised the topics with their ROS 2 schemas.
    img_ch = channels["/camera/depth/image_rect_raw"]
    assert img_ch["encoding"] == "cdr" and img_ch["schemaName"] == w.IMAGE and img_ch["schemaEncoding"] == "ros2msg"
    assert channels["/camera/depth/camera_info"]["schemaName"] == w.CAMERA_INFO

    # SIGTERM finalised the MCAP: summary, statistics and chunk index, ros2msg schemas, CDR messages.
    n = frames_published(log)
    assert n >= 10
    summary, by_topic = read_mcap(rec)
    assert summary is not None and summary.chunk_indexes and summary.statistics.message_count > 3 * n
    schemas = {s.name: s.encoding for s in summary.schemas.values()}
    assert schemas[w.IMAGE] == "ros2msg" and schemas[w.CAMERA_INFO] == "ros2msg"
    assert {c.message_encoding for c in summary.channels.values()} == {"cdr"}
    counts = Counter({t: len(v) for t, v in by_topic.items()})
    for topic in ("/camera/depth/image_rect_raw", "/camera/depth/camera_info", "/camera/ir/image_raw",
                  "/camera/depth/points", "/tf"):  # fmt: skip
        assert counts[topic] == n, (topic, counts)
    assert counts["/tf_static"] == 1
    images = {m.stamp_to_ns(msg.header.stamp): msg for _, msg in by_topic["/camera/depth/image_rect_raw"]}
    infos = {m.stamp_to_ns(msg.header.stamp) for _, msg in by_topic["/camera/depth/camera_info"]}
    assert set(images) == infos
    for f in depth:
        msg = images[f.get_stamp_ns()]
        assert msg.encoding == "16UC1" and msg.step == 2 * msg.width
        assert np.array_equal(w.image_to_array(msg), f.get_data())  # what was recorded is what the client got

    # The rosbags reader agrees on topics, types, counts and content.
    reader = McapReader(rec)
    reader.open()
    try:
        types = {c.topic: c.msgtype for c in reader.connections}
        assert types["/camera/depth/image_rect_raw"] == w.IMAGE and types["/camera/depth/camera_info"] == w.CAMERA_INFO
        got = {}
        for conn, _, data in reader.messages(reader.connections):
            if conn.topic == "/camera/depth/image_rect_raw":
                msg = w.TYPESTORE.deserialize_cdr(data, conn.msgtype)
                got[m.stamp_to_ns(msg.header.stamp)] = w.image_to_array(msg)
    finally:
        reader.close()
    assert len(got) == n and all(np.array_equal(got[f.get_stamp_ns()], f.get_data()) for f in depth)


def test_client_waits_for_a_late_node_survives_sigkill_and_resumes_after_restart(tmp_path, files):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    outputs = {"zenoh": {"endpoint": endpoint}, "mcap": {"path": str(tmp_path / "a.mcap"), "flush_period_s": 0.3}}
    launch_a = write_launch(tmp_path / "a.yaml", files, "tiny.yaml", fps=10.0, outputs=outputs)
    outputs_b = {"zenoh": {"endpoint": endpoint}, "mcap": {"path": str(tmp_path / "b.mcap")}}
    launch_b = write_launch(tmp_path / "b.yaml", files, "tiny.yaml", fps=10.0, outputs=outputs_b)

    pipe = rs.Pipeline(endpoint=endpoint)
    started = {}
    # The client is up before the node exists: start() waits for it.
    waiter = threading.Thread(target=lambda: started.update(profile=pipe.start(timeout_ms=STARTUP_MS)))
    waiter.start()
    time.sleep(1.0)
    try:
        with running(launch_a, tmp_path / "a.log") as node_a:
            waiter.join(STARTUP_MS / 1000)
            assert "profile" in started, node_a.output()
            received = {}
            while len(received) < 15:
                f = pipe.wait_for_frames(FRAME_MS).get_depth_frame()
                received[f.get_stamp_ns()] = f.get_data()
            # A chunk closes at the first publish a flush period after the previous one: once a frame stamped a
            # second after the last one kept has arrived, everything kept is on disk.
            while pipe.wait_for_frames(FRAME_MS).get_depth_frame().get_stamp_ns() < max(received) + 1_000_000_000:
                pass
            node_a.signal(signal.SIGKILL)
            assert node_a.wait() == -signal.SIGKILL
        while pipe.poll_for_frames():
            pass
        with pytest.raises(RuntimeError, match="Frame didn't arrive within 1500"):
            pipe.wait_for_frames(1500)

        # The killed recording has no summary, but its chunks come back.
        with open(tmp_path / "a.mcap", "rb") as fh, pytest.raises(Exception):  # noqa: B017 - mcap's own error
            make_reader(fh).get_summary()
        r = recover_mcap(tmp_path / "a.mcap", tmp_path / "a_fixed.mcap")
        assert not r.complete
        summary, by_topic = read_mcap(tmp_path / "a_fixed.mcap")
        assert summary.statistics.message_count == r.messages
        images = {m.stamp_to_ns(msg.header.stamp): w.image_to_array(msg)
                  for _, msg in by_topic["/camera/depth/image_rect_raw"]}  # fmt: skip
        assert set(received) <= set(images)  # everything received up to a second before the kill
        assert all(np.array_equal(images[s], received[s]) for s in received)

        # A new node on the same endpoint: the same client gets frames again, numbered from the new run.
        drops_before = pipe.get_dropped_frames()
        with running(launch_b, tmp_path / "b.log") as node_b:
            f = pipe.wait_for_frames(STARTUP_MS).get_depth_frame()
            assert pipe.get_restarts() == 1 and pipe.get_dropped_frames() == drops_before
            assert f.get_stamp_ns() > max(received) and f.get_data().shape == (48, 64)
            node_b.signal(signal.SIGINT)
            assert node_b.wait() == 0, node_b.output()
    finally:
        pipe.stop()
        waiter.join(1)


def test_slow_consumer_gets_the_newest_frame_with_drops_counted_and_memory_stays_flat(tmp_path, files):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    total = 420
    launch = write_launch(tmp_path / "slow.yaml", files, "tiny.yaml", fps=60.0, max_frames=total,
                          outputs={"pointcloud": True, "zenoh": {"endpoint": endpoint}})  # fmt: skip
    with running(launch, tmp_path / "slow.log") as node:
        pipe = rs.Pipeline(endpoint=endpoint, queue_size=1)
        pipe.start(timeout_ms=STARTUP_MS)
        reads, rss = [], []
        while node.proc.poll() is None:
            time.sleep(0.25)  # a consumer much slower than the node
            ok, fs = pipe.try_wait_for_frames(2000)
            if not ok:
                continue
            age_s = (time.time_ns() - fs.get_depth_frame().get_stamp_ns()) / 1e9
            reads.append((fs.get_frame_number(), fs.dropped_before, age_s))
            kb = rss_kb(node.proc.pid)
            if kb is None:  # the node finished between the poll and here
                break
            rss.append((fs.get_frame_number(), kb))
        dropped = pipe.get_dropped_frames()
        pipe.stop()
        assert node.wait() == 0, node.output()
    assert frames_published(node.output()) == total  # max_frames stops the node by itself

    numbers = [r[0] for r in reads]
    assert len(reads) >= 10 and np.all(np.diff(numbers) > 0)
    # Drops are counted exactly: every frame between the first and the last read that was not read.
    assert dropped == sum(r[1] for r in reads[1:]) == numbers[-1] - numbers[0] + 1 - len(reads)
    assert dropped > len(reads)
    # Newest frame wins: the frame read after each sleep is fresh, never one queued since long ago.
    assert max(r[2] for r in reads) < 2.0, reads  # a FIFO would fall seconds behind within this run
    # The node's memory stays flat once warm (a queue that grew per frame would add ~50 kB a frame here), up to its
    # last frames: samples near max_frames moved by 15 MB at once in some runs (down as the node stopped, here; up
    # in one CI run), which says nothing of a per-frame growth.
    warm = [kb for n, kb in rss if 100 <= n <= total - 30]
    assert len(warm) >= 5 and numbers[-1] >= 350
    assert warm[-1] - warm[0] < 8 * 1024, rss


@pytest.fixture(scope="module")
def bad_runs(files, tmp_path_factory):
    """Four bad launch files, run concurrently (each node pays the torch import); returns name -> (run, details)."""
    d = tmp_path_factory.mktemp("bad_launch")
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen()
    busy_port = busy.getsockname()[1]
    cases = {
        "unknown_key": ({"fps": 5.0, "sped": 2}, "sped: unknown key"),
        "missing_scene": ({"fps": 5.0, "scene": str(d / "no_scene.yaml")}, "scene: file not found"),
        "port_in_use": ({"fps": 5.0, "outputs": {"zenoh": {"endpoint": f"tcp/127.0.0.1:{busy_port}"},
                                                 "mcap": {"path": str(d / "port_in_use.mcap")}}},
                        f"outputs.zenoh.endpoint: cannot listen on tcp/127.0.0.1:{busy_port}"),
        "fps_zero": ({"fps": 0}, "fps: must be >= 0.001"),
    }  # fmt: skip
    procs = {}
    for name, (extra, _) in cases.items():
        extra = {"outputs": {"zenoh": {"endpoint": f"tcp/127.0.0.1:{free_port()}"}}, **extra}
        launch = write_launch(d / f"{name}.yaml", files, "tiny.yaml", **extra)
        procs[name] = (launch, subprocess.Popen(
            [sys.executable, "-m", "dds_model.cli", "node", "--launch", str(launch)],
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
        ))  # fmt: skip
    out = {}
    try:
        for name, (launch, proc) in procs.items():
            stdout, stderr = proc.communicate(timeout=180)
            out[name] = (launch, proc, stdout, stderr, cases[name][1], d)
    finally:
        for _, proc in procs.values():
            if proc.poll() is None:
                proc.kill()
        busy.close()
    return out


@pytest.mark.parametrize("name", ["unknown_key", "missing_scene", "port_in_use", "fps_zero"])
def test_bad_launch_file_fails_in_one_line_and_leaves_nothing_running(bad_runs, name):
    launch, proc, stdout, stderr, needle, d = bad_runs[name]
    assert proc.returncode == 2
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    assert lines[0].startswith(f"dds: error: {launch}: ") and needle in lines[0], lines[0]
    assert "Traceback" not in stderr and "frame" not in stdout
    assert_group_gone(proc.pid)
    assert not (d / "port_in_use.mcap").exists()  # the port is checked before the recording is created


def test_client_without_a_node_times_out_with_runtime_error():
    pipe = rs.Pipeline(endpoint=f"tcp/127.0.0.1:{free_port()}")
    with pytest.raises(RuntimeError, match="before start"):
        pipe.wait_for_frames(10)
    t0 = time.monotonic()
    with pytest.raises(RuntimeError, match="No device connected"):
        pipe.start(timeout_ms=800)
    assert time.monotonic() - t0 < 10
    pipe.stop()
