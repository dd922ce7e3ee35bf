"""Where the node's messages go: Zenoh and ROS 2 DDS (live), MCAP (recording) and Foxglove WebSocket (viewing),
behind one interface.

Each sink takes already serialised ROS 2 CDR messages; none of them queues without bound, and none waits for a consumer.
ROS 2 DDS writers keep the last few samples of their topic's ROS 2 QoS (best effort for sensor data; a reliable writer
gives up a sample after ``ros2dds.MAX_BLOCKING_MS`` rather than wait for a stalled reader). Every Zenoh publisher drops
under congestion (the newest frame wins; /tf_static too: the node re-sends it every ``status_period_s``, so a late or a
dropping subscriber still gets it), Foxglove keeps ``backlog_messages`` per viewer, and MCAP holds at most one chunk in
memory, written out when it reaches ``chunk_size_bytes`` or ``flush_period_s``, whichever comes first; with
``max_bytes`` / ``max_duration_s`` the file is finished before it passes either.
"""

from __future__ import annotations

import fcntl
import os
import re
import time
from abc import ABC, abstractmethod
from pathlib import Path

import yaml

from dds_model.base.errors import ConfigError
from dds_node.launch import FoxgloveOutput, McapOutput, Ros2Output, ZenohOutput
from dds_node.messages import schema_text
from dds_node.transport import ROS2_ZENOH_ROUTER_PORT, TopicQos, cdr_encoding, node_config
from dds_node.wire import SampleInfo, pack_attachment, topic_key

MCAP_PROFILE = "ros2"
SCHEMA_ENCODING = "ros2msg"
MESSAGE_ENCODING = "cdr"
LIBRARY = "dds_node"
UINT32_MOD = 2**32  # MCAP sequence numbers are uint32
RECORD_OVERHEAD = 64  # bytes a message record and its index entries add to its data (opcode, lengths, times, offset)
# Kept free under outputs.mcap.max_bytes for what close() writes: the last chunk's records, schemas, channels,
# statistics and footer, plus one chunk index per chunk.
SUMMARY_RESERVE = 32 * 1024
CHUNK_INDEX_RESERVE = 256
# rosbag2 (Humble) QoS profile fields, integer enums: KEEP_LAST = 1, RELIABLE = 1, BEST_EFFORT = 2,
# TRANSIENT_LOCAL = 1, VOLATILE = 2, AUTOMATIC liveliness = 1; the "infinite" duration is (2^31 - 1 s, 2^32 - 1 ns).
_INFINITE = {"sec": 2147483647, "nsec": 4294967295}


def _qos_yaml(qos: TopicQos) -> str:
    """offered_qos_profiles as rosbag2 writes them, from the topic's profile (sensor data best effort / volatile, /tf
    and /diagnostics reliable, /tf_static reliable / transient local), so ``ros2 bag play`` re-offers them the way a
    driver does and a tf2 listener (reliable) matches."""
    profile = {
        "history": 1,
        "depth": qos.depth,
        "reliability": 1 if qos.reliable else 2,
        "durability": 1 if qos.transient_local else 2,
        "deadline": _INFINITE,
        "lifespan": _INFINITE,
        "liveliness": 1,
        "liveliness_lease_duration": _INFINITE,
        "avoid_ros_namespace_conventions": False,
    }
    return yaml.safe_dump([profile], sort_keys=False).strip()


def _short(exc: BaseException) -> str:
    """One line from a library error (Zenoh's carry source paths of their own build)."""
    text = " ".join(str(exc).split())
    return re.sub(r" at /\S+", "", text)


class Sink(ABC):
    """One destination of the node's messages."""

    live: bool = True  # a live sink gets latched messages again periodically (late subscribers need them)
    done: bool = False  # takes no more messages (a recording that reached its limit)

    @abstractmethod
    def add_topic(self, topic: str, typename: str, qos: TopicQos) -> None:
        """Declare a topic, with its ROS 2 QoS profile, before its first message."""

    @abstractmethod
    def publish(self, topic: str, data: bytes, stamp_ns: int, info: SampleInfo) -> None:
        """Send one CDR message of a declared topic."""

    @abstractmethod
    def close(self) -> None:
        """Flush and release everything (idempotent)."""


def _listen_error(endpoint: str, exc: BaseException) -> str:
    """What went wrong binding a Zenoh endpoint, in a line that names the port."""
    text = _short(exc)
    port = int(endpoint.rsplit(":", 1)[1])
    if "Address already in use" not in text:
        return f"cannot listen on {endpoint}: {text}"
    hint = (
        f" ({ROS2_ZENOH_ROUTER_PORT} is the ROS 2 Zenoh router's default port: is rmw_zenohd running?)"
        if port == ROS2_ZENOH_ROUTER_PORT
        else ""
    )
    return f"cannot listen on {endpoint}: port {port} is already in use{hint}; choose another endpoint"


class ZenohSink(Sink):
    """Zenoh publishers, one key per topic, on a session that listens on the launch file's endpoint.

    Raises:
        ConfigError: naming ``outputs.zenoh.endpoint`` when the endpoint cannot be bound (port in use, bad host).
    """

    def __init__(self, cfg: ZenohOutput, source: str):
        import zenoh

        self._zenoh = zenoh
        try:
            self.session = zenoh.open(node_config(cfg.endpoint))
        except zenoh.ZError as exc:
            raise ConfigError(source, "outputs.zenoh.endpoint", _listen_error(cfg.endpoint, exc)) from None
        self.publishers: dict[str, object] = {}

    def add_topic(self, topic: str, typename: str, qos: TopicQos) -> None:
        z = self._zenoh
        # DROP everywhere: BLOCK would let one stalled subscriber stop the camera for every client. Latched
        # messages (/tf_static) are re-sent periodically instead (node.run_frames), which late joiners need anyway.
        self.publishers[topic] = self.session.declare_publisher(
            topic_key(topic), encoding=z.Encoding(cdr_encoding(typename)), congestion_control=z.CongestionControl.DROP
        )

    def publish(self, topic: str, data: bytes, stamp_ns: int, info: SampleInfo) -> None:
        self.publishers[topic].put(data, attachment=pack_attachment(info))

    def close(self) -> None:
        if self.session is None:
            return
        for pub in self.publishers.values():
            pub.undeclare()
        self.publishers.clear()
        self.session.close()
        self.session = None


def open_locked(path: Path, overwrite: bool, source: str):
    """``path`` opened for writing, held by this process alone: an exclusive ``flock`` taken before the file is
    truncated, so a second node recording to the same path (``overwrite: true``) is refused and the first's recording
    kept; the kernel drops the lock when the file is closed or the process dies. Without ``overwrite`` a file that
    appeared after the launch file was checked is refused (O_EXCL).

    Raises:
        ConfigError: naming ``outputs.mcap.path``: the file cannot be created, or another process records to it.
    """
    flags = os.O_RDWR | os.O_CREAT | os.O_CLOEXEC | (0 if overwrite else os.O_EXCL)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, flags, 0o666)
    except OSError as exc:
        raise ConfigError(source, "outputs.mcap.path", f"cannot create {path}: {exc.strerror}") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise ConfigError(source, "outputs.mcap.path", f"{path} is being recorded by another process (one node per "
                          "file); give another path") from None  # fmt: skip
    os.ftruncate(fd, 0)
    return os.fdopen(fd, "wb")


class McapSink(Sink):
    """One MCAP file, ``ros2`` profile: ros2msg schemas, CDR messages, chunked and indexed, finalised on close.

    Raises:
        ConfigError: naming ``outputs.mcap.path`` when the file cannot be created.
    """

    live = False

    def __init__(self, cfg: McapOutput, source: str):
        from mcap.writer import CompressionType, Writer

        compression = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        self.path = Path(cfg.path)
        self.file = open_locked(self.path, cfg.overwrite, source)
        self.writer = Writer(self.file, chunk_size=cfg.chunk_size_bytes, compression=compression[cfg.compression])
        self.writer.start(profile=MCAP_PROFILE, library=LIBRARY)
        self.max_bytes, self.max_duration_s = cfg.max_bytes, cfg.max_duration_s
        self.pending_bytes = 0  # message bytes added since the file last grew (the chunk in memory, uncompressed)
        self.file_bytes = 0
        self.chunks = 0
        self.first_stamp_ns: int | None = None
        self.stopped_because: str | None = None
        self.flush_period_s = cfg.flush_period_s
        self.last_flush = time.monotonic()
        self.schemas: dict[str, int] = {}
        self.channels: dict[str, int] = {}
        self.started = False

    def add_topic(self, topic: str, typename: str, qos: TopicQos) -> None:
        if typename not in self.schemas:
            data = schema_text(typename).encode()
            self.schemas[typename] = self.writer.register_schema(name=typename, encoding=SCHEMA_ENCODING, data=data)
        self.channels[topic] = self.writer.register_channel(
            topic=topic,
            message_encoding=MESSAGE_ENCODING,
            schema_id=self.schemas[typename],
            metadata={"offered_qos_profiles": _qos_yaml(qos)},
        )

    def over_limit(self, size: int, stamp_ns: int) -> str | None:
        """Why a message of ``size`` bytes stamped ``stamp_ns`` would take the file past a limit, or None."""
        if (
            self.max_bytes is not None
            and self.file_bytes + self.pending_bytes + size + RECORD_OVERHEAD > self.max_bytes
        ):
            return f"max_bytes {self.max_bytes}"
        first = stamp_ns if self.first_stamp_ns is None else self.first_stamp_ns
        if self.max_duration_s is not None and (stamp_ns - first) * 1e-9 > self.max_duration_s:
            return f"max_duration_s {self.max_duration_s:g}"
        return None

    def publish(self, topic: str, data: bytes, stamp_ns: int, info: SampleInfo) -> None:
        if self.done:
            return
        if not self.started:
            self.writer.flush()  # schemas and channels reach the disk first: every later chunk can be recovered
            self.file_bytes = self.file.tell()
            self.started = True
        if (why := self.over_limit(len(data), stamp_ns)) is not None:
            self.stopped_because = why
            self.close()  # a complete file (summary, index) that stays within the limit
            self.done = True
            print(f"dds node: mcap: {self.path} reached {why}; finished the file, recording stopped", flush=True)
            return
        if self.first_stamp_ns is None:
            self.first_stamp_ns = stamp_ns
        self.writer.add_message(
            self.channels[topic], log_time=stamp_ns, data=data, publish_time=stamp_ns,
            sequence=info.frame_number % UINT32_MOD,
        )  # fmt: skip
        self.pending_bytes += len(data) + RECORD_OVERHEAD
        now = time.monotonic()
        if now - self.last_flush >= self.flush_period_s:
            self.writer.flush()  # closes the chunk in progress and flushes the file: what a SIGKILL cannot take
            self.last_flush = now
        else:
            self.file.flush()  # a chunk the writer completed on its own goes to disk now, not at the next flush
        if self.file.tell() != self.file_bytes:  # a chunk went out: what is pending is at most this message
            self.file_bytes, self.pending_bytes = self.file.tell(), 0
            self.chunks += 1

    def close(self) -> None:
        if self.file.closed:
            return
        self.writer.finish()  # the last chunk, the summary (schemas, channels, statistics, chunk indexes), the footer
        self.file.close()


class Ros2DdsSink(Sink):
    """ROS 2 DDS: one Cyclone DDS participant, a writer per topic (``rt/<topic>``, ROS 2 type names and QoS), in
    a child process (``ros2dds_child``) so that its sockets can be held to loopback.

    Raises:
        ConfigError: naming ``outputs.ros2`` when Cyclone DDS refuses the domain or cannot open its sockets.
    """

    def __init__(self, cfg: Ros2Output, source: str, namespace: str = "/"):
        from dds_model.base.errors import DDSError
        from dds_node.ros2dds_child import Ros2DdsProcess

        try:  # in a child process whose sockets are all bound to loopback unless allow_remote (bind_shim)
            self.writer = Ros2DdsProcess(cfg.domain_id, cfg.peers, loopback=not cfg.allow_remote,
                                         node_namespace=namespace)  # fmt: skip
        except DDSError as exc:
            raise ConfigError(source, "outputs.ros2", _short(exc)) from None

    def add_topic(self, topic: str, typename: str, qos: TopicQos) -> None:
        self.writer.add_topic(topic, typename, qos)

    def publish(self, topic: str, data: bytes, stamp_ns: int, info: SampleInfo) -> None:
        self.writer.write(topic, data, stamp_ns)

    def close(self) -> None:
        self.writer.close()


class FoxgloveSink(Sink):
    """A Foxglove WebSocket server with one channel per topic (ros2msg schema, CDR), on its own context.

    The SDK's server listens on a private loopback port; viewers connect to ``host:port`` through a relay that also
    admits clients asking for ``foxglove.websocket.v1`` (``ws_subprotocol``: the SDK accepts only
    ``foxglove.sdk.v1``).

    Raises:
        ConfigError: naming ``outputs.foxglove.port`` when the server cannot bind.
    """

    def __init__(self, cfg: FoxgloveOutput, source: str):
        import foxglove

        from dds_node.ws_subprotocol import SubprotocolRelay

        self._foxglove = foxglove
        self.context = foxglove.Context()
        try:
            self.server = foxglove.start_server(
                name=LIBRARY, host="127.0.0.1", port=0, context=self.context,
                message_backlog_size=cfg.backlog_messages,
            )  # fmt: skip
        except Exception as exc:  # noqa: BLE001 - the SDK raises its own RuntimeError subclasses
            raise ConfigError(source, "outputs.foxglove", f"cannot start the Foxglove server: {_short(exc)}") from None
        try:
            self.relay = SubprotocolRelay(cfg.host, cfg.port, self.server.port)
        except OSError as exc:
            self.server.stop()
            raise ConfigError(
                source, "outputs.foxglove.port", f"cannot serve on {cfg.host}:{cfg.port}: {exc.strerror}"
            ) from None
        self.channels: dict[str, object] = {}

    def add_topic(self, topic: str, typename: str, qos: TopicQos) -> None:
        fg = self._foxglove
        schema = fg.Schema(name=typename, encoding=SCHEMA_ENCODING, data=schema_text(typename).encode())
        self.channels[topic] = fg.Channel(topic, schema=schema, message_encoding=MESSAGE_ENCODING, context=self.context)

    def publish(self, topic: str, data: bytes, stamp_ns: int, info: SampleInfo) -> None:
        self.channels[topic].log(data, log_time=stamp_ns)

    def close(self) -> None:
        if self.server is None:
            return
        self.relay.close()
        for ch in self.channels.values():
            ch.close()
        self.server.stop()
        self.server = None
