"""Finding cameras before streaming (pyrealsense2's ``rs.context``, ``rs.pipeline_wrapper`` and ``config.resolve``):
the opening lines of librealsense's examples, ``ctx.query_devices()`` and ``config.resolve(rs.pipeline_wrapper(p))``.

A device here is a node's namespace at a Zenoh endpoint: a camera is present when its ``depth/camera_info`` arrives
within the context's timeout (the node publishes it with every frame).
"""

from __future__ import annotations

import json
import threading
import time

from dds_node.client.rs_device import device, pipeline_profile
from dds_node.client.rs_node import NodeState
from dds_node.client.rs_types import camera_info, stream
from dds_node.wire import CAMERA_INFO_TOPIC, DEFAULT_ENDPOINT, peer_config, topic_key

DISCOVERY_TIMEOUT_MS = 1000  # a node publishes camera_info with every frame: a second sees a camera at 1 fps
# A lost or refused connection is retried with this backoff (ms): quick enough for a node restart in a test.
CONNECT_RETRY = {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}


def client_config(endpoint: str):
    """Zenoh peer config that connects to the node at ``endpoint`` and keeps retrying (so a client that starts first,
    or outlives a node restart, gets frames again); it listens nowhere."""
    c = peer_config()
    c.insert_json5("listen/endpoints", "[]")
    c.insert_json5("connect/endpoints", json.dumps([endpoint]))
    c.insert_json5("connect/exit_on_failure", "false")
    c.insert_json5("connect/retry", json.dumps(CONNECT_RETRY))
    return c


def subscribe(session, key: str, callback):
    """A subscriber of ``session`` on the Zenoh key ``key``, ``callback`` run on Zenoh's own thread: the callbacks
    only store bytes under a lock ("indirect" would start a non-daemon Python thread per subscriber, which keeps the
    interpreter from exiting while one is declared)."""
    import zenoh

    return session.declare_subscriber(key, zenoh.handlers.Callback(callback, indirect=False))


def _listen(endpoint: str, key: str, timeout_ms: int, enough) -> dict[str, bytes]:
    """camera_info payloads by Zenoh key on ``key`` (may hold wildcards), until ``enough(found)`` or the timeout."""
    import zenoh

    found: dict[str, bytes] = {}
    cond = threading.Condition()

    def on_sample(sample) -> None:
        with cond:
            found.setdefault(str(sample.key_expr), sample.payload.to_bytes())
            cond.notify_all()

    session = zenoh.open(client_config(endpoint))
    try:
        sub = subscribe(session, key, on_sample)
        deadline = time.monotonic() + timeout_ms / 1000.0
        with cond:
            while not enough(found) and (left := deadline - time.monotonic()) > 0:
                cond.wait(left)
            out = dict(found)
        sub.undeclare()
    finally:
        session.close()
    return out


class device_list:  # noqa: N801 - pyrealsense2's spelling
    """What ``query_devices`` returns: a sequence of devices (``len``, indexing, iteration, ``size``, ``front``,
    ``back``, ``contains``)."""

    def __init__(self, devices: list[device]):
        self._devices = list(devices)

    def __len__(self) -> int:
        return len(self._devices)

    def __getitem__(self, index: int) -> device:
        if not -len(self._devices) <= index < len(self._devices):
            raise IndexError("device_list index out of range")
        return self._devices[index]

    def __iter__(self):
        return iter(list(self._devices))

    def size(self) -> int:
        return len(self._devices)

    def front(self) -> device:
        return self[0]

    def back(self) -> device:
        return self[-1]

    def contains(self, dev: device) -> bool:
        serial = dev.get_info(camera_info.serial_number)
        return any(d.get_info(camera_info.serial_number) == serial for d in self._devices)


class context:  # noqa: N801
    """The cameras reachable at a node's Zenoh endpoint (pyrealsense2's ``rs.context``).

    Args:
        endpoint: the node's Zenoh endpoint (``outputs.zenoh.endpoint`` of its launch file).
        timeout_ms: how long ``query_devices`` listens for cameras.
    """

    def __init__(self, endpoint: str = DEFAULT_ENDPOINT, timeout_ms: int = DISCOVERY_TIMEOUT_MS):
        if timeout_ms <= 0:
            raise ValueError(f"context: timeout_ms must be > 0, got {timeout_ms}")
        self.endpoint, self.timeout_ms = endpoint, int(timeout_ms)

    def query_devices(self, product_line: int | None = None) -> device_list:
        """Every camera whose camera_info arrives within the timeout, one per namespace, sorted by serial number
        (the namespace); ``product_line`` is accepted for pyrealsense2's signature and filters nothing (every
        device here is the DDS line). An empty list when no node answers, as with no camera plugged in."""
        suffix = topic_key(CAMERA_INFO_TOPIC)
        got = _listen(self.endpoint, f"**/{suffix}", self.timeout_ms, lambda found: False)
        namespaces = sorted("/" + key[: -len(suffix)].strip("/") for key in got if key.endswith(suffix))
        return device_list([device(ns, self.endpoint) for ns in namespaces])

    @property
    def devices(self) -> device_list:
        return self.query_devices()

    def __repr__(self) -> str:
        return f"<dds_node.client.context endpoint={self.endpoint!r}>"


class pipeline_wrapper:  # noqa: N801
    """A pipeline as ``config.resolve`` and ``config.can_resolve`` take it (pyrealsense2's ``rs.pipeline_wrapper``)."""

    def __init__(self, pipe):
        if not hasattr(pipe, "resolve_streams"):  # an rs.pipeline (rs_pipeline imports this module, not the reverse)
            raise TypeError(f"pipeline_wrapper(): expected an rs.pipeline, got {type(pipe).__name__}")
        self.pipeline = pipe


def resolve(config, wrapper: pipeline_wrapper, timeout_ms: int) -> pipeline_profile:
    """The profile ``config`` would get from the wrapped pipeline's camera, without starting it (``config.resolve``):
    its calibration, tf tree and rate, listened for on a session of its own.

    Raises:
        RuntimeError: "No device connected" when the camera does not answer, or the request cannot be met.
    """
    import zenoh

    if not isinstance(wrapper, pipeline_wrapper):
        raise TypeError(f"resolve(): expected an rs.pipeline_wrapper, got {type(wrapper).__name__}")
    pipe = wrapper.pipeline
    node = NodeState(pipe.namespace, pipe.layout)
    session = zenoh.open(client_config(pipe.endpoint))
    try:
        subs = [subscribe(session, topic_key(topic), callback) for topic, callback in node.topics()]
        try:
            node.wait(pipe.endpoint, timeout_ms, stream.color in config.requests)
        finally:
            for sub in subs:
                sub.undeclare()
    finally:
        session.close()
    streams = list(pipe.resolve_streams(config, node).values())
    return pipeline_profile(streams, device(pipe.namespace, pipe.endpoint, streams, node.has_color))
