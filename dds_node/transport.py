"""The node's side of Zenoh and of the ROS 2 QoS: its session config, the topics' QoS profiles, run ids.

The node is a Zenoh peer that *listens* on one endpoint (loopback by default); clients are peers that *connect* to it
and keep retrying (``dds_node.client.rs_context.client_config``), so a client that starts first, or outlives a node
restart, gets frames again. Payloads are ROS 2 CDR, with the encoding ``application/cdr;<type>``. The keys, the
attachment and the default endpoint both ends share are in ``dds_node.wire``.
"""

from __future__ import annotations

import json
import secrets
from dataclasses import dataclass

from dds_node.wire import peer_config

ROS2_ZENOH_ROUTER_PORT = 7447


@dataclass(frozen=True)
class TopicQos:
    """A topic's ROS 2 QoS profile (what the ROS 2 DDS output offers live and what the MCAP records as
    ``offered_qos_profiles``)."""

    reliable: bool  # RELIABLE, else BEST_EFFORT
    transient_local: bool  # TRANSIENT_LOCAL (latched: a late reader gets the last sample), else VOLATILE
    depth: int  # KEEP_LAST depth


SENSOR_DATA = TopicQos(reliable=False, transient_local=False, depth=5)  # rclcpp's SensorDataQoS
# The camera's topics (images, camera_info, points) by default: realsense2_camera's reliable keep-last writers, which
# rclcpp's default (reliable) subscribers, image_transport and RViz2 match as well as best-effort ones. A keep-last
# writer never waits for a reader: Cyclone DDS drops the oldest sample for one that stalls (measured: a SIGSTOPped
# reliable reader made a 640 x 480 depth write take 0.5 ms instead of 0.14, none blocked or dropped in 150).
CAMERA_RELIABLE = TopicQos(reliable=True, transient_local=False, depth=5)
CAMERA_QOS = {"reliable": CAMERA_RELIABLE, "sensor_data": SENSOR_DATA}  # outputs.camera_qos
RELIABLE = TopicQos(reliable=True, transient_local=False, depth=10)  # ROS 2's default profile: /tf, /diagnostics
LATCHED = TopicQos(reliable=True, transient_local=True, depth=1)  # tf2's StaticTransformBroadcaster: /tf_static


def new_run_id() -> int:
    return secrets.randbits(64)


def cdr_encoding(typename: str) -> str:
    return f"application/cdr;{typename}"


def node_config(endpoint: str):
    """Peer config that listens on ``endpoint`` only and fails (rather than retries) when it cannot bind."""
    c = peer_config()
    c.insert_json5("listen/endpoints", json.dumps([endpoint]))
    c.insert_json5("listen/exit_on_failure", "true")
    c.insert_json5("connect/endpoints", "[]")
    return c
