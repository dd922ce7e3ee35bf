"""The node as a stock ROS 2 sees it: an independent Cyclone DDS subscriber (its own IDL structs, built in
``tests/node/ros2_idl.py`` from ROS 2's message definitions, with ROS 2's topic and type names; nothing imported from
dds_node's ROS 2 DDS writer) receives depth, camera_info and /tf from a running ``dds node``; a reliable,
transient-local reader that joins late still gets /tf_static; the MCAP offers /tf and /diagnostics reliable, holds a
z-up world and decodes with mcap-ros2-support's reader; a WebSocket client that asks for ``foxglove.websocket.v1``
(Foxglove's ws-protocol, Lichtblick) gets a depth message; and the node's sockets are on loopback.

Discovery stays on 127.0.0.1 (unicast, multicast off) on a random ROS domain, so that nothing here meets a ROS 2 graph
on the machine, or a test running beside this one.
"""

import base64
import json
import os
import random
import re
import select
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from cyclonedds.builtin import BuiltinDataReader, BuiltinTopicDcpsPublication
from cyclonedds.core import Policy, Qos
from cyclonedds.domain import Domain, DomainParticipant
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from cyclonedds.util import duration
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from dds_model.base.conventions import quaternion_xyzw_to_matrix
from dds_model.config import load_sensor, save_sensor
from dds_node import messages as m
from dds_node import wire as w
from tests.conftest import KINECT, ROOT, free_port, small_kinect
from tests.node import ros2_idl
from tests.node.ros2_idl import (
    CameraInfo,
    DiagnosticArray,
    Header,
    Image,
    ParticipantEntitiesInfo,
    PointCloud2,
    TFMessage,
)

DDS = Path(sys.executable).with_name("dds")
STARTUP_S = 90.0  # the node imports torch and Mitsuba and builds its renderer first; the machine is shared
WALL_M = 1.5
FPS = 4.0
DOMAIN_ID = random.Random(os.getpid()).randrange(100, 200)  # not 0: a ROS 2 on this machine is not disturbed
LOOPBACK_XML = f"""<CycloneDDS><Domain id="{DOMAIN_ID}"><General>
<Interfaces><NetworkInterface address="127.0.0.1"/></Interfaces><AllowMulticast>false</AllowMulticast></General>
<Discovery><ParticipantIndex>auto</ParticipantIndex><MaxAutoParticipantIndex>31</MaxAutoParticipantIndex>
<Peers><Peer address="127.0.0.1"/></Peers></Discovery></Domain></CycloneDDS>"""


SENSOR_QOS = Qos(Policy.Reliability.BestEffort, Policy.Durability.Volatile, Policy.History.KeepLast(5))
RELIABLE = Policy.Reliability.Reliable(duration(milliseconds=100))
RELIABLE_QOS = Qos(RELIABLE, Policy.History.KeepLast(100))  # what a tf2 TransformListener asks for
# rclcpp's default subscription (create_subscription(topic, 10, cb)), image_transport's and RViz2's: reliable,
# volatile, keep last 10. It matches only a reliable writer.
DEFAULT_QOS = Qos(RELIABLE, Policy.Durability.Volatile, Policy.History.KeepLast(10))
LATCHED_QOS = Qos(RELIABLE, Policy.Durability.TransientLocal, Policy.History.KeepLast(1))  # tf2's static listener


def stamp_ns(h: Header) -> int:
    return h.stamp.sec * 1_000_000_000 + h.stamp.nanosec


# --- a WebSocket client by hand (RFC 6455), offering only Foxglove's ws-protocol subprotocol -----------------------


class WsClient:
    def __init__(self, port: int, subprotocol: str, timeout_s: float = 20.0):
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=timeout_s)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall(
            (f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
             f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: {subprotocol}\r\n\r\n"
             ).encode()
        )  # fmt: skip
        self.buf = b""
        while b"\r\n\r\n" not in self.buf:
            chunk = self.sock.recv(4096)
            assert chunk, "closed during the handshake"
            self.buf += chunk
        head, self.buf = self.buf.split(b"\r\n\r\n", 1)
        self.status = head.split(b"\r\n")[0].decode()
        self.headers = {
            k.strip().lower(): v.strip() for k, _, v in (ln.decode().partition(":") for ln in head.split(b"\r\n")[1:])
        }

    def _read(self, n: int) -> bytes:
        while len(self.buf) < n:
            chunk = self.sock.recv(65536)
            assert chunk, "connection closed"
            self.buf += chunk
        out, self.buf = self.buf[:n], self.buf[n:]
        return out

    def recv(self) -> tuple[int, bytes]:
        """(opcode, payload) of the next frame (the server's frames are unmasked and, here, unfragmented)."""
        b0, b1 = self._read(2)
        n = b1 & 0x7F
        if n >= 126:
            n = int.from_bytes(self._read(2 if n == 126 else 8), "big")
        return b0 & 0x0F, self._read(n)

    def send_text(self, text: str) -> None:
        payload, mask = text.encode(), os.urandom(4)
        n = len(payload)
        head = bytes([0x81, 0x80 | n]) if n < 126 else bytes([0x81, 0x80 | 126]) + n.to_bytes(2, "big")
        self.sock.sendall(head + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload)))

    def close(self) -> None:
        self.sock.close()


# ------------------------------------------------------------------------------------------------------ fixtures


@pytest.fixture(scope="module")
def participant():
    """The test's own Cyclone DDS participant: the subscriber a stock ROS 2 would be."""
    domain = Domain(DOMAIN_ID, LOOPBACK_XML)
    dp = DomainParticipant(DOMAIN_ID)
    yield dp
    dp.__del__()
    domain.__del__()


@pytest.fixture(scope="module")
def run(tmp_path_factory, participant):
    """Start the readers, run a node (64 x 48 Kinect, a wall at 1.5 m, DDS + MCAP + Foxglove) and collect what a
    ROS 2 subscriber, a late /tf_static reader and a ws-protocol client see; then SIGTERM it."""
    d = tmp_path_factory.mktemp("ros2")
    save_sensor(small_kinect(load_sensor(KINECT), 10, z_min_m=1.0, z_max_m=3.0), d / "tiny.yaml")
    wall = {"objects": [{"name": "wall", "primitive": "plane", "size": [20.0, 20.0],
                         "pose": {"translation": [0.0, 0.0, WALL_M]}}]}  # fmt: skip
    (d / "wall.yaml").write_text(yaml.safe_dump(wall))
    fox_port = free_port()
    launch = {
        "sensor": str(d / "tiny.yaml"), "scene": str(d / "wall.yaml"), "fps": FPS, "status_period_s": 0.5,
        "trajectory": {"kind": "static", "translation": [0.1, -0.2, 0.0]},
        "outputs": {"ir": False, "pointcloud": True, "zenoh": {"enabled": False},
                    "ros2": {"domain_id": DOMAIN_ID, "peers": ["127.0.0.1"]},
                    "mcap": {"path": str(d / "rec.mcap")}, "foxglove": {"port": fox_port}},
    }  # fmt: skip
    (d / "launch.yaml").write_text(yaml.safe_dump(launch))

    topics: dict[str, Topic] = {}

    def reader(topic, idl, qos):
        # One Topic per name in a participant (Cyclone refuses a second with other QoS); each reader has its own.
        if topic not in topics:
            topics[topic] = Topic(participant, topic, idl, qos=qos)
        return DataReader(participant, topics[topic], qos=qos)

    readers = {
        "depth": reader("rt/camera/depth/image_rect_raw", Image, SENSOR_QOS),
        "info": reader("rt/camera/depth/camera_info", CameraInfo, SENSOR_QOS),
        "depth_reliable": reader("rt/camera/depth/image_rect_raw", Image, DEFAULT_QOS),
        "info_reliable": reader("rt/camera/depth/camera_info", CameraInfo, DEFAULT_QOS),
        "points": reader("rt/camera/depth/points", PointCloud2, SENSOR_QOS),
        "tf": reader("rt/tf", TFMessage, RELIABLE_QOS),
        "discovery": reader("ros_discovery_info", ParticipantEntitiesInfo, LATCHED_QOS),  # rmw_dds_common's graph
        "diagnostics": reader("rt/diagnostics", DiagnosticArray, RELIABLE_QOS),
    }
    got: dict[str, list] = {k: [] for k in readers}
    log = open(d / "node.log", "w")  # noqa: SIM115 - closed below
    node = subprocess.Popen([str(DDS), "node", "--launch", str(d / "launch.yaml")], cwd=ROOT, stdout=log,
                            stderr=subprocess.STDOUT, start_new_session=True)  # fmt: skip
    out = {"dir": d, "node": node}
    try:
        deadline = time.monotonic() + STARTUP_S
        while min(len(got[k]) for k in ("depth", "info", "depth_reliable", "info_reliable", "tf", "diagnostics")) < 4:
            assert node.poll() is None, (d / "node.log").read_text()
            assert time.monotonic() < deadline, ({k: len(v) for k, v in got.items()}, (d / "node.log").read_text())
            for k, r in readers.items():
                got[k] += [s for s in r.take(16) if not type(s).__name__ == "InvalidSample"]
            time.sleep(0.02)
        # Frames have been flowing for a while: a reader that joins now still gets /tf_static (transient local).
        late = reader("rt/tf_static", TFMessage, LATCHED_QOS)
        t0 = time.monotonic()
        while not (static := [s for s in late.take(4) if isinstance(s, TFMessage)]) and time.monotonic() - t0 < 20:
            time.sleep(0.02)
        out["tf_static"], out["tf_static_after_s"] = static, time.monotonic() - t0
        out["publications"] = [s for s in BuiltinDataReader(participant, BuiltinTopicDcpsPublication).take(N=500)
                               if type(s).__name__ == "DcpsEndpoint"]  # fmt: skip
        out["tree"] = process_tree(node.pid)
        out["ss"] = subprocess.run(["ss", "-uanp"], capture_output=True, text=True).stdout
        out["ss_tcp"] = subprocess.run(["ss", "-tlnp"], capture_output=True, text=True).stdout
        out["ws"] = foxglove_depth(fox_port)
    finally:
        if node.poll() is None:
            node.send_signal(signal.SIGTERM)
        out["rc"] = node.wait(60)
        log.close()
    out["got"], out["log"] = got, (d / "node.log").read_text()
    return out


def process_tree(pid: int) -> set[int]:
    """``pid`` and its descendants (from /proc's parent ids)."""
    parents = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            parents[int(stat.parent.name)] = int(stat.read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            continue
    tree, grew = {pid}, True
    while grew:
        more = {p for p, pp in parents.items() if pp in tree} - tree
        tree |= more
        grew = bool(more)
    return tree


def foxglove_depth(port: int) -> dict:
    """Connect with ``foxglove.websocket.v1`` only, subscribe to the depth channel, return what came back."""
    ws = WsClient(port, "foxglove.websocket.v1")
    out = {"status": ws.status, "protocol": ws.headers.get("sec-websocket-protocol")}
    if " 101 " not in ws.status + " ":
        ws.close()
        return out
    channels, deadline = {}, time.monotonic() + 20
    try:
        while time.monotonic() < deadline:
            op, payload = ws.recv()
            if op == 0x1:
                msg = json.loads(payload)
                if msg.get("op") == "advertise":
                    channels.update({c["topic"]: c for c in msg["channels"]})
                    if "/camera/depth/image_rect_raw" in channels and "subscribed" not in out:
                        ch = channels["/camera/depth/image_rect_raw"]
                        subscribe = {"op": "subscribe", "subscriptions": [{"id": 7, "channelId": ch["id"]}]}
                        ws.send_text(json.dumps(subscribe))
                        out["subscribed"], out["channel"] = True, ch
            elif op == 0x2 and payload[0] == 0x01:  # messageData: opcode, subscription id, log time, payload
                sub, log_time = struct.unpack_from("<IQ", payload, 1)
                out["message"] = (sub, log_time, payload[13:])
                break
    finally:
        ws.close()
    return out


# ------------------------------------------------------------------------------------------------------------ tests


def test_the_readers_idl_lays_out_plain_cdr_as_ros2_defines_it():
    """The test's IDL (from the .msg definitions) against bytes written out by hand: XCDR1 little endian (encapsulation
    0x0001), strings as a uint32 length with the NUL, 8-byte alignment for doubles, members in the .msg's order."""
    tf = ros2_idl.struct("geometry_msgs/TransformStamped")
    Time, Transform = ros2_idl.struct("builtin_interfaces/Time"), ros2_idl.struct("geometry_msgs/Transform")
    v3, q = ros2_idl.struct("geometry_msgs/Vector3"), ros2_idl.struct("geometry_msgs/Quaternion")
    msg = tf(
        header=Header(stamp=Time(sec=1, nanosec=2), frame_id="w"),
        child_frame_id="c",
        transform=Transform(translation=v3(x=0.5, y=-1.0, z=2.0), rotation=q(x=0.0, y=0.0, z=0.0, w=1.0)),
    )
    body = struct.pack("<iII2s2xI2s2x7d", 1, 2, 2, b"w", 2, b"c", 0.5, -1.0, 2.0, 0.0, 0.0, 0.0, 1.0)
    assert msg.serialize() == b"\x00\x01\x00\x00" + body
    assert Image.__idl_typename__ == "sensor_msgs::msg::dds_::Image_"
    assert (
        list(CameraInfo.__annotations__)[-1] == "roi"
        and "INT8" not in ros2_idl.struct("sensor_msgs/PointField").__annotations__
    )


def test_rosbags_cdr_is_what_cyclone_dds_writes_for_ros2_types():
    """The node's payloads (rosbags CDR) are byte for byte what Cyclone DDS serialises from ROS 2's IDL types, and
    Cyclone decodes them into the message's fields."""
    sensor = small_kinect(load_sensor(KINECT), 10)
    depth = (np.arange(48 * 64) % 4000).astype(np.uint16).reshape(48, 64)
    stamp = 1_700_000_000_123_456_789
    msgs = {
        Image: m.depth_image(depth, stamp),
        CameraInfo: m.camera_info(sensor, stamp),
        PointCloud2: m.point_cloud(depth, sensor, stamp),
        TFMessage: m.tf_static(stamp),
        DiagnosticArray: m.diagnostics(m.RateReport(30.0, 12.5, 40, 3), stamp),
    }
    for idl, msg in msgs.items():
        cdr = w.serialize(msg, msg.__msgtype__)
        back = idl.deserialize(cdr)
        assert back.serialize() == cdr, idl
    img = Image.deserialize(w.serialize(msgs[Image], w.IMAGE))
    assert (img.height, img.width, img.encoding, img.step, stamp_ns(img.header)) == (48, 64, "16UC1", 128, stamp)
    assert np.array_equal(np.frombuffer(bytes(img.data), "<u2").reshape(48, 64), depth)
    info = CameraInfo.deserialize(w.serialize(msgs[CameraInfo], w.CAMERA_INFO))
    assert np.allclose(info.k, msgs[CameraInfo].k) and info.distortion_model == "plumb_bob"
    diag = DiagnosticArray.deserialize(w.serialize(msgs[DiagnosticArray], w.DIAGNOSTIC_ARRAY))
    assert {kv.key: kv.value for kv in diag.status[0].values}["achieved_fps"] == "12.500"


def test_a_ros2_subscriber_gets_depth_camera_info_and_tf_with_equal_stamps(run):
    assert run["rc"] == 0, run["log"]
    got = run["got"]
    depth = {stamp_ns(s.header): s for s in got["depth"]}
    infos = {stamp_ns(s.header): s for s in got["info"]}
    tfs = {stamp_ns(s.transforms[0].header): s for s in got["tf"]}
    common = set(depth) & set(infos) & set(tfs)
    assert len(common) >= 2, (sorted(depth), sorted(infos), sorted(tfs))
    for st in common:
        img, info, tf = depth[st], infos[st], tfs[st].transforms[0]
        assert (img.width, img.height, img.encoding, img.step, img.is_bigendian) == (64, 48, "16UC1", 128, 0)
        assert img.header.frame_id == info.header.frame_id == "camera_depth_optical_frame"
        assert (info.width, info.height) == (64, 48) and info.k[0] > 0 and info.k[8] == 1.0
        arr = np.frombuffer(bytes(img.data), "<u2")  # at 64 x 48 the matching window leaves a wide invalid border
        valid = arr[arr > 0]
        assert valid.size > 0.6 * arr.size and abs(np.median(valid) / 1000 - WALL_M) < 0.02 * WALL_M
        # The camera pose in the scene's (y-down) frame, below the z-up world.
        assert (tf.header.frame_id, tf.child_frame_id) == ("scene", "camera_link")
        assert np.allclose([tf.transform.translation.x, tf.transform.translation.y], [0.1, -0.2])
    points = got["points"]
    assert points and (points[-1].height, points[-1].width, points[-1].point_step) == (48, 64, 12)
    assert got["diagnostics"][-1].status[0].name.startswith("dds_node")

    # What DDS delivered is what the MCAP recorded for the same stamp.
    with open(run["dir"] / "rec.mcap", "rb") as fh:
        recorded = {m.stamp_to_ns(msg.header.stamp): msg for msg in
                    (w.deserialize(r.data, s.name) for s, c, r in make_reader(fh).iter_messages(
                        topics=["/camera/depth/image_rect_raw"]))}  # fmt: skip
    for st in common:
        assert np.array_equal(np.frombuffer(bytes(depth[st].data), np.uint8), recorded[st].data)


def test_a_reliable_default_subscriber_gets_the_same_frames_as_a_best_effort_one(run):
    """rclcpp's default subscription (reliable) matches the camera's writers as a best-effort one does, and both
    get the same bytes for a stamp."""
    got = run["got"]
    best = {stamp_ns(s.header): bytes(s.data) for s in got["depth"]}
    reliable = {stamp_ns(s.header): bytes(s.data) for s in got["depth_reliable"]}
    infos = {stamp_ns(s.header) for s in got["info_reliable"]}
    common = set(best) & set(reliable) & infos
    assert len(common) >= 2, (sorted(best), sorted(reliable), sorted(infos))
    assert all(best[st] == reliable[st] for st in common)


def test_the_node_is_in_ros2s_graph_with_its_participant_and_writers(run):
    """ros_discovery_info (what `ros2 node list` and `ros2 node info` read): the node /camera/dds_node, its gid the
    participant's DDS GUID and its writer gids the GUIDs of the participant's rt/ writers (rmw_cyclonedds's
    convention: 16 GUID bytes, zero-padded to Humble's 24)."""
    (info,) = [s for s in run["got"]["discovery"] if isinstance(s, ParticipantEntitiesInfo)][-1:]
    (node,) = info.node_entities_info_seq
    assert (node.node_namespace, node.node_name) == ("/camera", "dds_node") and node.reader_gid_seq == []
    gid = bytes(info.gid.data)
    assert len(gid) == 24 and gid[16:] == bytes(8)
    ours = [p for p in run["publications"] if p.participant_key.bytes == gid[:16] and p.topic_name.startswith("rt/")]
    assert {p.topic_name for p in ours} >= {"rt/camera/depth/image_rect_raw", "rt/camera/depth/camera_info", "rt/tf"}
    assert {bytes(g.data)[:16] for g in node.writer_gid_seq} == {p.key.bytes for p in ours}


def test_a_late_reliable_transient_local_reader_gets_tf_static(run):
    (msg,) = run["tf_static"][-1:]
    frames = {(x.header.frame_id, x.child_frame_id): x.transform.rotation for x in msg.transforms}
    # realsense2_camera's tree for the frames it names (camera_link -> camera_depth_frame -> optical), world above.
    assert set(frames) == {("camera_link", "camera_depth_frame"), ("camera_depth_frame", "camera_depth_optical_frame"),
                           ("world", "scene")}  # fmt: skip
    # Delivered from the writer's history (transient local) at once, not at the next periodic re-send.
    assert run["tf_static_after_s"] < 5.0
    q = frames[("world", "scene")]
    r = quaternion_xyzw_to_matrix([q.x, q.y, q.z, q.w])
    assert np.allclose(r @ [0, -1, 0], [0, 0, 1])  # the scene's up (-y) is the world's z (REP 103)


def test_mcap_offers_tf_reliable_has_a_z_up_world_and_decodes_with_mcap_ros2(run):
    path = run["dir"] / "rec.mcap"
    with open(path, "rb") as fh:
        channels = {c.topic: c for c in make_reader(fh).get_summary().channels.values()}
    qos = {topic: yaml.safe_load(c.metadata["offered_qos_profiles"])[0] for topic, c in channels.items()}
    # rosbag2's enums: reliability 1 reliable / 2 best effort; durability 1 transient local / 2 volatile.
    assert qos["/tf"]["reliability"] == 1 and qos["/tf"]["durability"] == 2
    assert qos["/diagnostics"]["reliability"] == 1
    assert qos["/tf_static"]["reliability"] == 1 and qos["/tf_static"]["durability"] == 1
    assert qos["/tf_static"]["depth"] == 1
    # The camera's topics are offered reliable keep-last 5 (outputs.camera_qos's default, realsense2_camera's).
    for topic in ("/camera/depth/image_rect_raw", "/camera/depth/camera_info", "/camera/depth/points"):
        assert qos[topic]["reliability"] == 1 and qos[topic]["durability"] == 2 and qos[topic]["depth"] == 5, topic

    counts: dict[str, int] = {}
    static = None
    with open(path, "rb") as fh:  # mcap-ros2-support's decoder works from the recorded ros2msg schemas alone
        for _, channel, _, msg in make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic == "/tf_static":
                static = msg
            if channel.topic == "/camera/depth/image_rect_raw":
                assert msg.encoding == "16UC1" and len(msg.data) == 2 * 64 * 48
    assert set(counts) == set(channels) and all(n > 0 for n in counts.values()), counts
    world = next(x for x in static.transforms if x.header.frame_id == "world")
    q = world.transform.rotation
    r = quaternion_xyzw_to_matrix([q.x, q.y, q.z, q.w])
    assert world.child_frame_id == "scene" and np.allclose(r @ [0, -1, 0], [0, 0, 1])


def test_foxglove_ws_protocol_subprotocol_is_accepted_and_gets_depth(run):
    ws = run["ws"]
    assert " 101 " in ws["status"] + " " and ws["protocol"] == "foxglove.websocket.v1", ws
    assert ws["channel"]["schemaName"] == w.IMAGE and ws["channel"]["encoding"] == "cdr"
    sub, log_time, payload = ws["message"]
    img = w.deserialize(payload, w.IMAGE)
    assert sub == 7 and (img.width, img.height, img.encoding) == (64, 48, "16UC1")
    assert m.stamp_to_ns(img.header.stamp) == log_time


def test_the_node_listens_on_loopback_and_sends_from_loopback_only(run):
    pids = run["tree"]
    udp = [ln.split() for ln in run["ss"].splitlines() if any(f"pid={pid}," in ln for pid in pids)]
    tcp = [ln.split() for ln in run["ss_tcp"].splitlines() if any(f"pid={pid}," in ln for pid in pids)]
    assert udp and tcp
    local = [re.sub(r":\d+$", "", row[3]) for row in udp]
    # Cyclone DDS (in the node's child process, its binds to the wildcard address forced to 127.0.0.1 by the bind
    # shim) receives and sends on 127.0.0.1 only: no socket of the node's process tree takes UDP from other hosts.
    assert local.count("127.0.0.1") >= 3 and set(local) == {"127.0.0.1"}, run["ss"]
    assert all(row[4] in ("0.0.0.0:*", "*:*") or row[4].startswith("127.") for row in udp), run["ss"]
    assert {re.sub(r":\d+$", "", row[3]) for row in tcp} == {"127.0.0.1"}, run["ss_tcp"]  # Foxglove and its relay


STALLED_READER = """
import sys, time
from cyclonedds.domain import Domain, DomainParticipant
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
sys.path.insert(0, sys.argv[3])
from tests.node.ros2_idl import Image
from tests.node.test_node_ros2 import DEFAULT_QOS
domain = Domain(int(sys.argv[1]), sys.argv[2])
dp = DomainParticipant(int(sys.argv[1]))
r = DataReader(dp, Topic(dp, "rt/camera/depth/image_rect_raw", Image, qos=DEFAULT_QOS), qos=DEFAULT_QOS)
n = 0
while True:
    got = [s for s in r.take(8) if isinstance(s, Image)]
    if got:
        n += len(got)
        print(n, flush=True)
    time.sleep(0.005)
"""


def test_a_stalled_reliable_reader_never_blocks_the_cameras_writer():
    """The node's writer for the camera's topics (outputs.camera_qos's default) with a reliable reader whose process
    is stopped (SIGSTOP: it acknowledges nothing): 640 x 480 depth images are written without ever waiting out
    ros2dds.MAX_BLOCKING_MS (nothing dropped), and the reader gets frames again once it runs."""
    from dds_node.ros2dds import Ros2DdsWriter
    from dds_node.transport import CAMERA_RELIABLE

    domain_id = DOMAIN_ID - 60  # a domain of its own (DOMAIN_ID is 100 .. 199)
    xml = LOOPBACK_XML.replace(f'id="{DOMAIN_ID}"', f'id="{domain_id}"')
    writer = Ros2DdsWriter(domain_id, ("127.0.0.1",))
    reader = subprocess.Popen([sys.executable, "-c", STALLED_READER, str(domain_id), xml, str(ROOT)], cwd=ROOT,
                              stdout=subprocess.PIPE, text=True)  # fmt: skip
    try:
        writer.add_topic("/camera/depth/image_rect_raw", w.IMAGE, CAMERA_RELIABLE)
        cdr = w.serialize(m.depth_image(np.full((480, 640), 1500, np.uint16), 0), w.IMAGE)
        deadline = time.monotonic() + STARTUP_S
        first = None
        while first is None:  # until the reader has matched and received one
            assert time.monotonic() < deadline and reader.poll() is None
            writer.write("/camera/depth/image_rect_raw", cdr, time.time_ns())
            if select.select([reader.stdout], [], [], 0.05)[0]:
                first = int(reader.stdout.readline())
        os.kill(reader.pid, signal.SIGSTOP)
        for _ in range(100):
            writer.write("/camera/depth/image_rect_raw", cdr, time.time_ns())
        assert writer.dropped == 0  # no write waited out its max_blocking_time
        os.kill(reader.pid, signal.SIGCONT)
        later = first
        while later <= first + 1:
            assert time.monotonic() < deadline
            writer.write("/camera/depth/image_rect_raw", cdr, time.time_ns())
            while select.select([reader.stdout], [], [], 0.05)[0]:
                later = int(reader.stdout.readline())
    finally:
        reader.kill()
        reader.wait(30)
        writer.close()
