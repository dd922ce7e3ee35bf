"""What the node (the server) and its client agree on over the wire; the one module both import, importing neither.

- Messages: ROS 2 types (``sensor_msgs/msg/Image`` ...) in ROS 2 CDR (little endian, with the 4-byte encapsulation
  header), encoded and decoded with one rosbags type store; 16-bit images are ``16UC1`` depth (millimetres, 0 =
  invalid, REP 118) or ``mono16`` IR (round(I x 1000)); the colour image is ``rgb8`` (step 3 W).
- Topics (docs/node.md, "Topics"): relative names resolve under the namespace, absolute ones stay as they are.
- Zenoh: a ROS topic maps to the key without its leading slash (``/camera/depth/image_rect_raw`` ->
  ``camera/depth/image_rect_raw``); both ends are peers with multicast and gossip scouting off, so nothing is
  discovered or announced beyond the configured endpoint (the node listens on it, the client connects to it).
- Every sample carries a 24-byte little-endian attachment: frame number (uint64), stamp in ns (int64) and the node run's
  id (uint64, random per start), so a client counts gaps and tells a restart from a drop without decoding the payload.

The node's side (message builders, QoS, sinks) is in ``messages``, ``transport`` and ``sinks``; the client's
(pyrealsense2's API) in ``dds_node.client``.
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass

import numpy as np
from rosbags.typesys import Stores, get_typestore

TYPESTORE = get_typestore(Stores.ROS2_HUMBLE)

IMAGE = "sensor_msgs/msg/Image"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
POINT_CLOUD2 = "sensor_msgs/msg/PointCloud2"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
DIAGNOSTIC_ARRAY = "diagnostic_msgs/msg/DiagnosticArray"

DEPTH_ENCODING = "16UC1"  # REP 118: uint16 millimetres, 0 = invalid
IR_ENCODING = "mono16"  # IR as uint16 round(I * IR_PNG_SCALE), the capture folder's IR format
MONO8_ENCODING = "mono8"  # IR as uint8 round(I * Y8_PER_INTENSITY), clamped (the realsense layout's infra1)
COLOR_ENCODING = "rgb8"  # the colour camera: 3 bytes a pixel, R G B
BYTES_PER_U16 = 2
BYTES_PER_RGB = 3

DEPTH_TOPIC = "depth/image_rect_raw"
CAMERA_INFO_TOPIC = "depth/camera_info"
IR_TOPIC = "ir/image_raw"
IR_CAMERA_INFO_TOPIC = "ir/camera_info"  # image_pipeline expects one camera_info beside each image topic
POINTS_TOPIC = "depth/points"

Y8_MAX = 255
# The 8-bit IR image is what the Kinect's own 8-bit view of its IR camera shows: its 10-bit counts / 4, at the shipped
# preset's exposure (ir_noise.counts_per_unit 8000: I x 8000 counts, / 4 = I x 2000), clamped. The brightest spots
# saturate as on the device (5 % of the tabletop frame's pixels; its mean is 48 of 255, its median, between the
# spots, 8). round(I x 255) left that frame at a mean of 7: nearly black.
Y8_PER_INTENSITY = 2000.0


def ir_to_y8(ir_u16: np.ndarray) -> np.ndarray:
    """IR mono16 (round(I x IR_PNG_SCALE)) to 8 bits: round(I x Y8_PER_INTENSITY), clamped to 0..255 (the client's
    y8 and the ``realsense`` layout's mono8 infra1 image are the same bytes)."""
    from dds_model.base.conventions import IR_PNG_SCALE

    scale = Y8_PER_INTENSITY / IR_PNG_SCALE
    return np.clip(np.rint(ir_u16.astype(np.float32) * scale), 0, Y8_MAX).astype(np.uint8)


@dataclass(frozen=True)
class TopicLayout:
    """The camera's topic names (relative to the namespace), the IR image's encoding and its frame, the colour
    camera's frame: a launch file's ``topic_profile``."""

    depth: str
    depth_info: str
    ir: str
    ir_info: str
    points: str
    ir_encoding: str  # mono16 (round(I x 1000), the capture folder's IR) or mono8 (``ir_to_y8``)
    ir_frame: str  # the IR image's frame_id
    color: str  # the colour image (rgb8)
    color_info: str
    registered: str  # the depth registered to the colour camera (16UC1, the colour camera's pixels)
    registered_info: str  # its camera_info: the colour camera's calibration
    color_frame: str  # the colour camera's optical frame (the colour image's and the registered depth's frame_id)


def body_frame(optical_frame: str) -> str:
    """The body frame (x forward, z up) above a camera's optical frame: ``camera_X_optical_frame`` ->
    ``camera_X_frame`` (realsense2_camera's and openni_launch's naming)."""
    return optical_frame.replace("_optical_frame", "_frame")


# openni: the layout the node always had (the Kinect's own ROS driver's names; openni_launch's rgb/ and
# depth_registered/ in camera_rgb_optical_frame). realsense: realsense2_camera 4.x with camera_name "camera" below the
# namespace (/camera/camera/depth/image_rect_raw, infra1 mono8 in its own frame, color/ and aligned_depth_to_color/ in
# camera_color_optical_frame).
TOPIC_LAYOUTS = {
    "openni": TopicLayout(DEPTH_TOPIC, CAMERA_INFO_TOPIC, IR_TOPIC, IR_CAMERA_INFO_TOPIC, POINTS_TOPIC, IR_ENCODING,
                          "camera_depth_optical_frame", "rgb/image_raw", "rgb/camera_info",
                          "depth_registered/image_raw", "depth_registered/camera_info", "camera_rgb_optical_frame"),
    "realsense": TopicLayout("camera/depth/image_rect_raw", "camera/depth/camera_info", "camera/infra1/image_rect_raw",
                             "camera/infra1/camera_info", "camera/depth/color/points", MONO8_ENCODING,
                             "camera_infra1_optical_frame", "camera/color/image_raw", "camera/color/camera_info",
                             "camera/aligned_depth_to_color/image_raw", "camera/aligned_depth_to_color/camera_info",
                             "camera_color_optical_frame"),
}  # fmt: skip
TF_STATIC_TOPIC = "/tf_static"
TF_TOPIC = "/tf"
DIAGNOSTICS_TOPIC = "/diagnostics"

# Not Zenoh's own default (7447): that is the ROS 2 Zenoh router's (rmw_zenohd) port, and a node there would refuse to
# start on a machine running ROS 2 with rmw_zenoh.
DEFAULT_ZENOH_PORT = 7448
DEFAULT_ENDPOINT = f"tcp/127.0.0.1:{DEFAULT_ZENOH_PORT}"
ATTACHMENT = struct.Struct("<QqQ")


def serialize(msg, typename: str) -> bytes:
    """ROS 2 CDR bytes (little endian, with the encapsulation header) of a message."""
    return bytes(TYPESTORE.serialize_cdr(msg, typename))


def deserialize(data: bytes | memoryview, typename: str):
    """The message object back from ROS 2 CDR bytes."""
    return TYPESTORE.deserialize_cdr(bytes(data), typename)


def image_to_array(msg) -> np.ndarray:
    """(H, W) uint16 array from a 16-bit single-channel sensor_msgs/Image (either byte order), (H, W) uint8 from a
    ``mono8`` one, or (H, W, 3) uint8 R G B from an ``rgb8`` one.

    Raises:
        ValueError: for other encodings or a step that does not match.
    """
    if msg.encoding == COLOR_ENCODING:
        if msg.step != msg.width * BYTES_PER_RGB:
            raise ValueError(f"step {msg.step} does not match width {msg.width} x {BYTES_PER_RGB} bytes")
        return np.asarray(msg.data, dtype=np.uint8).reshape(msg.height, msg.width, BYTES_PER_RGB).copy()
    if msg.encoding == MONO8_ENCODING:
        if msg.step != msg.width:
            raise ValueError(f"step {msg.step} does not match width {msg.width} x 1 byte")
        return np.asarray(msg.data, dtype=np.uint8).reshape(msg.height, msg.width).copy()
    if msg.encoding not in (DEPTH_ENCODING, IR_ENCODING):
        raise ValueError(f"expected encoding {DEPTH_ENCODING}, {IR_ENCODING}, {MONO8_ENCODING} or {COLOR_ENCODING}, "
                         f"got {msg.encoding!r}")  # fmt: skip
    if msg.step != msg.width * BYTES_PER_U16:
        raise ValueError(f"step {msg.step} does not match width {msg.width} x {BYTES_PER_U16} bytes")
    dtype = ">u2" if msg.is_bigendian else "<u2"
    arr = np.frombuffer(np.asarray(msg.data, dtype=np.uint8).tobytes(), dtype=dtype)
    return arr.reshape(msg.height, msg.width).astype(np.uint16)


def resolve_topic(namespace: str, name: str) -> str:
    """Full topic name: ``name`` if absolute, else ``namespace/name`` (namespace "/" gives "/name")."""
    if name.startswith("/"):
        return name
    return f"{namespace.rstrip('/')}/{name}"


def topic_key(topic: str) -> str:
    """Zenoh key of a ROS topic name."""
    return topic.strip("/")


@dataclass(frozen=True)
class SampleInfo:
    """The attachment of one sample."""

    frame_number: int  # 0-based, consecutive for one node run
    stamp_ns: int  # the frame's stamp (same as its header)
    run_id: int  # random per node start


def pack_attachment(info: SampleInfo) -> bytes:
    return ATTACHMENT.pack(info.frame_number, info.stamp_ns, info.run_id)


def unpack_attachment(data: bytes | None) -> SampleInfo | None:
    """The attachment back, or None when a sample has none (or not ours)."""
    if data is None or len(data) != ATTACHMENT.size:
        return None
    return SampleInfo(*ATTACHMENT.unpack(data))


def peer_config():
    """Zenoh peer config with multicast and gossip scouting off; each end adds where it listens or connects."""
    import zenoh

    c = zenoh.Config()
    c.insert_json5("mode", json.dumps("peer"))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    return c
