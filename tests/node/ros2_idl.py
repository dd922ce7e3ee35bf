"""ROS 2's message types as a stock ROS 2 puts them on DDS, built here from the message definitions: the test's own
IDL, written from ROS 2's interface packages (Humble), nothing taken from the node.

``DEFINITIONS`` holds each message's fields in ROS 2's ``.msg`` syntax: ``type name [default]`` a line; a line whose
name holds ``=`` is a constant (no member). rosidl turns a message ``pkg/Name`` into the IDL struct
``pkg::msg::dds_::Name_`` (rmw_cyclonedds's DDS type name) with the members in the order written and these types
(rosidl's IDL mapping): ``bool`` boolean, ``byte`` octet, ``char`` uint8, ``float32``/``float64`` float/double,
``intN``/``uintN`` as named, ``string`` string, ``string<=N`` a bounded string; ``T[]`` sequence<T>, ``T[<=N]``
sequence<T, N>, ``T[N]`` T[N]; any other type is a message, of the same package when its name has no ``pkg/``. ROS 2
messages are final structs (plain CDR, no member headers).

(No ``from __future__ import annotations``: cyclonedds reads the structs' annotations as objects.)
"""

import re
import types
from dataclasses import dataclass

import cyclonedds.idl.types as t
from cyclonedds.idl import IdlStruct
from cyclonedds.idl.annotations import final

DEFINITIONS = {
    "builtin_interfaces/Time": """
        int32 sec
        uint32 nanosec
    """,
    "std_msgs/Header": """
        builtin_interfaces/Time stamp
        string frame_id
    """,
    "sensor_msgs/Image": """
        std_msgs/Header header
        uint32 height
        uint32 width
        string encoding
        uint8 is_bigendian
        uint32 step
        uint8[] data
    """,
    "sensor_msgs/RegionOfInterest": """
        uint32 x_offset
        uint32 y_offset
        uint32 height
        uint32 width
        bool do_rectify
    """,
    "sensor_msgs/CameraInfo": """
        std_msgs/Header header
        uint32 height
        uint32 width
        string distortion_model
        float64[] d
        float64[9] k
        float64[9] r
        float64[12] p
        uint32 binning_x
        uint32 binning_y
        RegionOfInterest roi
    """,
    "sensor_msgs/PointField": """
        uint8 INT8    = 1
        uint8 UINT8   = 2
        uint8 INT16   = 3
        uint8 UINT16  = 4
        uint8 INT32   = 5
        uint8 UINT32  = 6
        uint8 FLOAT32 = 7
        uint8 FLOAT64 = 8
        string name
        uint32 offset
        uint8  datatype
        uint32 count
    """,
    "sensor_msgs/PointCloud2": """
        std_msgs/Header header
        uint32 height
        uint32 width
        PointField[] fields
        bool    is_bigendian
        uint32  point_step
        uint32  row_step
        uint8[] data
        bool is_dense
    """,
    "geometry_msgs/Vector3": """
        float64 x
        float64 y
        float64 z
    """,
    "geometry_msgs/Quaternion": """
        float64 x 0
        float64 y 0
        float64 z 0
        float64 w 1
    """,
    "geometry_msgs/Transform": """
        Vector3 translation
        Quaternion rotation
    """,
    "geometry_msgs/TransformStamped": """
        std_msgs/Header header
        string child_frame_id
        Transform transform
    """,
    "tf2_msgs/TFMessage": """
        geometry_msgs/TransformStamped[] transforms
    """,
    # rmw_dds_common (Humble): the graph `ros2 node list` reads from the DDS topic ros_discovery_info.
    "rmw_dds_common/Gid": """
        char[24] data
    """,
    "rmw_dds_common/NodeEntitiesInfo": """
        string<=256 node_namespace
        string<=256 node_name
        Gid[] reader_gid_seq
        Gid[] writer_gid_seq
    """,
    "rmw_dds_common/ParticipantEntitiesInfo": """
        Gid gid
        NodeEntitiesInfo[] node_entities_info_seq
    """,
    "diagnostic_msgs/KeyValue": """
        string key
        string value
    """,
    "diagnostic_msgs/DiagnosticStatus": """
        byte OK=0
        byte WARN=1
        byte ERROR=2
        byte STALE=3
        byte level
        string name
        string message
        string hardware_id
        KeyValue[] values
    """,
    "diagnostic_msgs/DiagnosticArray": """
        std_msgs/Header header
        DiagnosticStatus[] status
    """,
}

PRIMITIVES = {
    "bool": bool,
    "byte": t.byte,
    "char": t.uint8,
    "float32": t.float32,
    "float64": t.float64,
    "int8": t.int8,
    "uint8": t.uint8,
    "int16": t.int16,
    "uint16": t.uint16,
    "int32": t.int32,
    "uint32": t.uint32,
    "int64": t.int64,
    "uint64": t.uint64,
    "string": str,
}
FIELD = re.compile(r"^(?P<base>[\w/]+?)(?:<=(?P<strmax>\d+))?(?:\[(?P<bound><=)?(?P<size>\d*)\])?$")


def dds_typename(message: str) -> str:
    """``sensor_msgs/Image`` -> ``sensor_msgs::msg::dds_::Image_``."""
    package, name = message.split("/")
    return f"{package}::msg::dds_::{name}_"


def members(message: str) -> list[tuple[str, str]]:
    """(type, name) of each member of a message, in order; constants and comments left out."""
    out = []
    for line in DEFINITIONS[message].splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        kind, rest = line.split(None, 1)
        if "=" not in rest:  # a constant is "type NAME=value" (the type itself may hold "<=": string<=256)
            out.append((kind, rest.split()[0]))
    return out


_BUILT: dict[str, type] = {}


def struct(message: str) -> type:
    """The cyclonedds IdlStruct of a message (and, first, of the messages it holds)."""
    if message in _BUILT:
        return _BUILT[message]
    package = message.split("/")[0]
    annotations = {}
    for kind, name in members(message):
        parts = FIELD.match(kind)
        if parts is None:
            raise ValueError(f"{message}: cannot read the type {kind!r} of {name}")
        base = parts["base"]
        if base in PRIMITIVES:
            member = t.bounded_str[int(parts["strmax"])] if parts["strmax"] else PRIMITIVES[base]
        else:
            member = struct(base if "/" in base else f"{package}/{base}")
        if parts["size"] is None:
            pass
        elif parts["bound"]:
            member = t.sequence[member, int(parts["size"])]
        elif parts["size"]:
            member = t.array[member, int(parts["size"])]
        else:
            member = t.sequence[member]
        annotations[name] = member

    def body(namespace):
        namespace["__annotations__"] = annotations
        namespace["__module__"] = __name__

    cls = types.new_class(message.split("/")[1], (IdlStruct,), {"typename": dds_typename(message)}, body)
    _BUILT[message] = final(dataclass(cls))
    return _BUILT[message]


Time = struct("builtin_interfaces/Time")
Header = struct("std_msgs/Header")
Image = struct("sensor_msgs/Image")
CameraInfo = struct("sensor_msgs/CameraInfo")
PointCloud2 = struct("sensor_msgs/PointCloud2")
TFMessage = struct("tf2_msgs/TFMessage")
DiagnosticArray = struct("diagnostic_msgs/DiagnosticArray")
ParticipantEntitiesInfo = struct("rmw_dds_common/ParticipantEntitiesInfo")
