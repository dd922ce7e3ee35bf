"""What the node and its clients agree on over Zenoh: session configs, topic keys and the per-sample attachment.

- The node is a Zenoh peer that *listens* on one endpoint (loopback by default); clients are peers that *connect* to it
  and keep retrying, so a client that starts first, or outlives a node restart, gets frames again. Multicast and gossip
  scouting are off: nothing is discovered or announced beyond the configured endpoint.
- A ROS topic maps to the key without its leading slash (``/camera/depth/image_rect_raw`` ->
  ``camera/depth/image_rect_raw``); payloads are ROS 2 CDR, with the encoding ``application/cdr;<type>``.
- Every sample carries a 24-byte little-endian attachment: frame number (uint64), stamp in ns (int64) and the node run's
  id (uint64, random per start), so a client counts gaps and tells a restart from a drop without decoding the payload.
"""

from __future__ import annotations

import json
import secrets
import struct
from dataclasses import dataclass

# Not Zenoh's own default (7447): that is the ROS 2 Zenoh router's (rmw_zenohd) port, and a node there would refuse to
# start on a machine running ROS 2 with rmw_zenoh.
DEFAULT_ZENOH_PORT = 7448
DEFAULT_ENDPOINT = f"tcp/127.0.0.1:{DEFAULT_ZENOH_PORT}"
ROS2_ZENOH_ROUTER_PORT = 7447
ATTACHMENT = struct.Struct("<QqQ")
# Clients retry a lost or refused connection with this backoff (ms): quick enough for a node restart in a test.
CONNECT_RETRY = {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}


@dataclass(frozen=True)
class TopicQos:
    """A topic's ROS 2 QoS profile (what DDS offers live and what the MCAP records as ``offered_qos_profiles``)."""

    reliable: bool  # RELIABLE, else BEST_EFFORT
    transient_local: bool  # TRANSIENT_LOCAL (latched: a late reader gets the last sample), else VOLATILE
    depth: int  # KEEP_LAST depth


SENSOR_DATA = TopicQos(reliable=False, transient_local=False, depth=5)  # rclcpp's SensorDataQoS: images, points
RELIABLE = TopicQos(reliable=True, transient_local=False, depth=10)  # ROS 2's default profile: /tf, /diagnostics
LATCHED = TopicQos(reliable=True, transient_local=True, depth=1)  # tf2's StaticTransformBroadcaster: /tf_static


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


def new_run_id() -> int:
    return secrets.randbits(64)


def topic_key(topic: str) -> str:
    """Zenoh key of a ROS topic name."""
    return topic.strip("/")


def cdr_encoding(typename: str) -> str:
    return f"application/cdr;{typename}"


def _base_config():
    import zenoh

    c = zenoh.Config()
    c.insert_json5("mode", json.dumps("peer"))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    return c


def node_config(endpoint: str):
    """Peer config that listens on ``endpoint`` only and fails (rather than retries) when it cannot bind."""
    c = _base_config()
    c.insert_json5("listen/endpoints", json.dumps([endpoint]))
    c.insert_json5("listen/exit_on_failure", "true")
    c.insert_json5("connect/endpoints", "[]")
    return c


def client_config(endpoint: str):
    """Peer config that connects to the node at ``endpoint`` and keeps retrying; it listens nowhere."""
    c = _base_config()
    c.insert_json5("listen/endpoints", "[]")
    c.insert_json5("connect/endpoints", json.dumps([endpoint]))
    c.insert_json5("connect/exit_on_failure", "false")
    c.insert_json5("connect/retry", json.dumps(CONNECT_RETRY))
    return c
