"""ROS 2 DDS (RTPS, through Cyclone DDS), without a ROS install: what a stock ROS 2 (rmw_cyclonedds or
rmw_fastrtps) subscribes to.

ROS 2's DDS mapping (rmw): topic ``/camera/depth/image_rect_raw`` is the ROS 2 DDS topic
``rt/camera/depth/image_rect_raw``, ``sensor_msgs/msg/Image`` is the ROS 2 DDS type ``sensor_msgs::msg::dds_::Image_``,
and the payload is XCDR1 (plain CDR, little endian, 4-byte encapsulation header): byte for byte the ROS 2 CDR the node
already builds with rosbags (``wire.serialize``). The IDL structs below declare the types to Cyclone DDS (names,
members, XTypes type information); the node writes its CDR bytes through them unchanged rather than rebuilding each
message as IDL objects only to serialise it again (a 640 x 480 depth image would be a 614 400-element Python list per
frame). That the bytes are what Cyclone DDS itself produces from these structs is tested (tests/node/test_node_ros2.py).

Discovery is loopback-only unless the launch file widens it: the loopback interface, multicast off, SPDP sent by
unicast to the peers (127.0.0.1 by default) on the ports of participant indices 0 .. ``MAX_PARTICIPANT_INDEX``.
Cyclone DDS binds its two receive sockets to the wildcard address (hard-wired in its UDP transport), so the node runs
this writer in a child process whose binds a shim forces to 127.0.0.1 (``ros2dds_child``, ``bind_shim``); everything
it sends goes to 127.0.0.0/8 only, and it advertises 127.0.0.1 locators only.
(No ``from __future__ import annotations`` here: cyclonedds reads the IDL structs' annotations as objects.)
"""

from dataclasses import dataclass
from xml.sax.saxutils import quoteattr

import cyclonedds.idl.types as t
from cyclonedds.core import DDSException, Policy, Qos
from cyclonedds.domain import Domain, DomainParticipant
from cyclonedds.idl import IdlStruct
from cyclonedds.idl.annotations import final
from cyclonedds.pub import DataWriter
from cyclonedds.topic import Topic
from cyclonedds.util import duration

from dds_node.transport import TopicQos
from dds_node.wire import CAMERA_INFO, DIAGNOSTIC_ARRAY, IMAGE, POINT_CLOUD2, TF_MESSAGE

ROS_TOPIC_PREFIX = "rt"  # rmw's prefix of ROS topics (services use rq / rr)
MAX_PARTICIPANT_INDEX = 31  # unicast discovery reaches participants 0 .. 31 per peer (Cyclone's default is 9)
# A reliable writer whose readers do not acknowledge (a stalled subscriber) blocks write() at most this long, then
# the sample is dropped: a stalled /tf reader never holds up the camera.
MAX_BLOCKING_MS = 5
# What `ros2 node list` reads (rmw_dds_common's graph): one ParticipantEntitiesInfo per participant on this ROS 2 DDS
# topic (no rt/ prefix), reliable, transient local, keep last 1, naming the participant's nodes and their writers' gids.
DISCOVERY_TOPIC = "ros_discovery_info"
NODE_NAME = "dds_node"
GID_SIZE = 24  # Humble's RMW_GID_STORAGE_SIZE: the 16-byte DDS GUID, then zeros (rmw_cyclonedds's convention)


# --- ROS 2 message types as ROS 2 DDS sees them (rosidl's IDL: same member names, order and types) -------------------


@final
@dataclass
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: t.int32
    nanosec: t.uint32


@final
@dataclass
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time
    frame_id: str


@final
@dataclass
class Image(IdlStruct, typename="sensor_msgs::msg::dds_::Image_"):
    header: Header
    height: t.uint32
    width: t.uint32
    encoding: str
    is_bigendian: t.uint8
    step: t.uint32
    data: t.sequence[t.uint8]


@final
@dataclass
class RegionOfInterest(IdlStruct, typename="sensor_msgs::msg::dds_::RegionOfInterest_"):
    x_offset: t.uint32
    y_offset: t.uint32
    height: t.uint32
    width: t.uint32
    do_rectify: bool


@final
@dataclass
class CameraInfo(IdlStruct, typename="sensor_msgs::msg::dds_::CameraInfo_"):
    header: Header
    height: t.uint32
    width: t.uint32
    distortion_model: str
    d: t.sequence[t.float64]
    k: t.array[t.float64, 9]
    r: t.array[t.float64, 9]
    p: t.array[t.float64, 12]
    binning_x: t.uint32
    binning_y: t.uint32
    roi: RegionOfInterest


@final
@dataclass
class PointField(IdlStruct, typename="sensor_msgs::msg::dds_::PointField_"):
    name: str
    offset: t.uint32
    datatype: t.uint8
    count: t.uint32


@final
@dataclass
class PointCloud2(IdlStruct, typename="sensor_msgs::msg::dds_::PointCloud2_"):
    header: Header
    height: t.uint32
    width: t.uint32
    fields: t.sequence[PointField]
    is_bigendian: bool
    point_step: t.uint32
    row_step: t.uint32
    data: t.sequence[t.uint8]
    is_dense: bool


@final
@dataclass
class Vector3(IdlStruct, typename="geometry_msgs::msg::dds_::Vector3_"):
    x: t.float64
    y: t.float64
    z: t.float64


@final
@dataclass
class Quaternion(IdlStruct, typename="geometry_msgs::msg::dds_::Quaternion_"):
    x: t.float64
    y: t.float64
    z: t.float64
    w: t.float64


@final
@dataclass
class Transform(IdlStruct, typename="geometry_msgs::msg::dds_::Transform_"):
    translation: Vector3
    rotation: Quaternion


@final
@dataclass
class TransformStamped(IdlStruct, typename="geometry_msgs::msg::dds_::TransformStamped_"):
    header: Header
    child_frame_id: str
    transform: Transform


@final
@dataclass
class TFMessage(IdlStruct, typename="tf2_msgs::msg::dds_::TFMessage_"):
    transforms: t.sequence[TransformStamped]


@final
@dataclass
class KeyValue(IdlStruct, typename="diagnostic_msgs::msg::dds_::KeyValue_"):
    key: str
    value: str


@final
@dataclass
class DiagnosticStatus(IdlStruct, typename="diagnostic_msgs::msg::dds_::DiagnosticStatus_"):
    level: t.byte  # ROS 2 "byte" is IDL octet
    name: str
    message: str
    hardware_id: str
    values: t.sequence[KeyValue]


@final
@dataclass
class DiagnosticArray(IdlStruct, typename="diagnostic_msgs::msg::dds_::DiagnosticArray_"):
    header: Header
    status: t.sequence[DiagnosticStatus]


@final
@dataclass
class Gid(IdlStruct, typename="rmw_dds_common::msg::dds_::Gid_"):
    data: t.array[t.uint8, GID_SIZE]  # ROS 2 char[24]


@final
@dataclass
class NodeEntitiesInfo(IdlStruct, typename="rmw_dds_common::msg::dds_::NodeEntitiesInfo_"):
    node_namespace: t.bounded_str[256]
    node_name: t.bounded_str[256]
    reader_gid_seq: t.sequence[Gid]
    writer_gid_seq: t.sequence[Gid]


@final
@dataclass
class ParticipantEntitiesInfo(IdlStruct, typename="rmw_dds_common::msg::dds_::ParticipantEntitiesInfo_"):
    gid: Gid
    node_entities_info_seq: t.sequence[NodeEntitiesInfo]


def gid(entity) -> Gid:
    """The ROS 2 gid of a Cyclone DDS entity: its GUID's 16 bytes, zero-padded (rmw_cyclonedds)."""
    return Gid(list(entity.guid.bytes.ljust(GID_SIZE, b"\0")))


IDL_TYPES: dict[str, type[IdlStruct]] = {
    IMAGE: Image,
    CAMERA_INFO: CameraInfo,
    POINT_CLOUD2: PointCloud2,
    TF_MESSAGE: TFMessage,
    DIAGNOSTIC_ARRAY: DiagnosticArray,
}


def dds_topic(topic: str) -> str:
    """ROS 2 DDS topic of a ROS 2 topic: ``/camera/depth/image_rect_raw`` -> ``rt/camera/depth/image_rect_raw``."""
    return f"{ROS_TOPIC_PREFIX}/{topic.lstrip('/')}"


def dds_typename(typename: str) -> str:
    """ROS 2 DDS type of a ROS 2 type: ``sensor_msgs/msg/Image`` -> ``sensor_msgs::msg::dds_::Image_``."""
    package, kind, name = typename.split("/")
    return f"{package}::{kind}::dds_::{name}_"


def writer_qos(qos: TopicQos) -> Qos:
    """Cyclone DDS QoS of a topic's profile, with the XCDR1 representation ROS 2 exchanges."""
    reliability = (
        Policy.Reliability.Reliable(max_blocking_time=duration(milliseconds=MAX_BLOCKING_MS))
        if qos.reliable
        else Policy.Reliability.BestEffort
    )
    durability = Policy.Durability.TransientLocal if qos.transient_local else Policy.Durability.Volatile
    return Qos(
        reliability,
        durability,
        Policy.History.KeepLast(qos.depth),
        Policy.DataRepresentation(use_cdrv0_representation=True),
    )


def domain_config(domain_id: int, peers: tuple[str, ...], *, loopback: bool = True) -> str:
    """Cyclone DDS XML for the node's domain: unicast discovery to ``peers``, multicast off.

    Args:
        domain_id: the ROS_DOMAIN_ID (0 .. 232).
        peers: hosts the SPDP announcements go to (each on the ports of participant indices 0 ..
            ``MAX_PARTICIPANT_INDEX``).
        loopback: use the loopback interface only; False lets Cyclone pick its usual interface (allow_remote).
    """
    interface = '<Interfaces><NetworkInterface address="127.0.0.1"/></Interfaces>' if loopback else ""
    peer_xml = "".join(f"<Peer address={quoteattr(p)}/>" for p in peers)
    return (
        f'<CycloneDDS><Domain id="{int(domain_id)}">'
        f"<General>{interface}<AllowMulticast>false</AllowMulticast></General>"
        "<Discovery><ParticipantIndex>auto</ParticipantIndex>"
        f"<MaxAutoParticipantIndex>{MAX_PARTICIPANT_INDEX}</MaxAutoParticipantIndex>"
        f"<Peers>{peer_xml}</Peers></Discovery>"
        "</Domain></CycloneDDS>"
    )


class Ros2DdsWriter:
    """One Cyclone DDS participant with a writer per ROS 2 topic, writing ROS 2 CDR bytes as they are.

    Raises:
        DDSException: when Cyclone refuses the configuration or cannot create its sockets.
    """

    def __init__(self, domain_id: int, peers: tuple[str, ...], *, loopback: bool = True, node_namespace: str = "/",
                 node_name: str = NODE_NAME):  # fmt: skip
        self.domain = Domain(domain_id, domain_config(domain_id, peers, loopback=loopback))
        self.participant = DomainParticipant(domain_id)
        self.writers: dict[str, DataWriter] = {}
        self.dropped = 0  # reliable samples given up after MAX_BLOCKING_MS (a stalled reader)
        self.node_namespace, self.node_name = node_namespace, node_name
        latched = Qos(Policy.Reliability.Reliable(max_blocking_time=duration(milliseconds=MAX_BLOCKING_MS)),
                      Policy.Durability.TransientLocal, Policy.History.KeepLast(1),
                      Policy.DataRepresentation(use_cdrv0_representation=True))  # fmt: skip
        topic = Topic(self.participant, DISCOVERY_TOPIC, ParticipantEntitiesInfo, qos=latched)
        self.discovery = DataWriter(self.participant, topic, qos=latched)
        self.announce()

    def announce(self) -> None:
        """Publish this participant's node and its writers on ``ros_discovery_info`` (so `ros2 node list` shows the
        node and `ros2 node info` its publishers); the newest replaces the last for late readers."""
        node = NodeEntitiesInfo(self.node_namespace, self.node_name, [], [gid(w) for w in self.writers.values()])
        self.discovery.write(ParticipantEntitiesInfo(gid(self.participant), [node]))

    def add_topic(self, topic: str, typename: str, qos: TopicQos) -> None:
        cqos = writer_qos(qos)
        dds = Topic(self.participant, dds_topic(topic), IDL_TYPES[typename], qos=cqos)
        self.writers[topic] = DataWriter(self.participant, dds, qos=cqos)
        self.announce()

    def write(self, topic: str, cdr: bytes, stamp_ns: int) -> None:
        """Send one ROS 2 CDR message, source-stamped with the message's stamp."""
        from cyclonedds._clayer import ddspy_write_ts  # what DataWriter.write calls once it has serialised

        data = cdr.ljust((len(cdr) + 3) & ~3, b"\0")  # DataWriter.write pads to 4 bytes too
        ret = ddspy_write_ts(self.writers[topic]._ref, data, stamp_ns)
        if ret < 0:
            if ret == DDSException.DDS_RETCODE_TIMEOUT:
                self.dropped += 1
                return
            raise DDSException(ret, f"writing {topic}")

    def close(self) -> None:
        """Delete the participant (and with it every writer: readers see them go) and the domain (idempotent)."""
        if self.domain is None:
            return
        self.writers.clear()
        self.discovery = None
        # cyclonedds-python deletes an entity in __del__ (dds_delete, recursive): call it now, not at collection.
        self.participant.__del__()
        self.domain.__del__()
        self.participant = self.domain = None
