"""The client's pipeline and config (pyrealsense2's ``rs.pipeline``, ``rs.config``): a Zenoh peer that connects to
the node, assembles depth, IR and colour of one stamp into a frameset and hands the newest ones out
(``dds_node.client``).
"""

from __future__ import annotations

import atexit
import sys
import threading
import time
from collections import OrderedDict, deque

import numpy as np

from dds_node.client.frames import (
    FrameSet,
    composite_frame,
    depth_frame,
    intrinsics_from_camera_info,
    video_frame,
    video_stream_profile,
)
from dds_node.client.rs_context import client_config, resolve, subscribe
from dds_node.client.rs_device import (
    device,
    pipeline_profile,
)
from dds_node.client.rs_node import NodeState
from dds_node.client.rs_types import (
    camera_info,
    check_enum,
    format,
    frame_metadata_value,
    stream,
)
from dds_node.wire import (
    CAMERA_INFO,
    DEFAULT_ENDPOINT,
    IMAGE,
    MONO8_ENCODING,
    TOPIC_LAYOUTS,
    SampleInfo,
    deserialize,
    image_to_array,
    ir_to_y8,
    resolve_topic,
    topic_key,
    unpack_attachment,
)

DEFAULT_TIMEOUT_MS = 5000
PENDING_STAMPS = 8  # framesets being assembled (depth waiting for its IR and colour) kept at most
IR_INDEX = 1  # the IR stream's index, as a D400's left imager (index 0 in a request means "any")
COLOR_INDEX = 0  # a D400's colour stream's
# The formats each stream is offered in; the first is the default. IR y8 is the intensity I (mono16 = I x 1000)
# scaled to 0..255 for I in 0..1 and clamped; colour bgr8 is the rgb8 image with its channels swapped.
STREAM_FORMATS = {stream.depth: (format.z16,), stream.infrared: (format.y16, format.y8),
                  stream.color: (format.rgb8, format.bgr8)}  # fmt: skip
# The realsense layout sends infra1 as mono8: y8 only (its 8 bits cannot give the y16 of I x 1000 back).
MONO8_FORMATS = {**STREAM_FORMATS, stream.infrared: (format.y8,)}
OWN_INDEX = {stream.depth: 0, stream.infrared: IR_INDEX, stream.color: COLOR_INDEX}
ALL_STREAMS = (0, 0, 0, None, 0, "all")  # enable_all_streams' request: a colour stream only if the camera has one


def _start_args(args: tuple, timeout_ms: int) -> tuple[Config | None, object, int]:
    """(config, callback or frame_queue, timeout) of ``Pipeline.start``'s arguments."""
    rest = list(args)
    config = rest.pop(0) if rest and (rest[0] is None or isinstance(rest[0], Config)) else None
    sink = rest.pop(0) if rest and callable(rest[0]) else None
    if rest and isinstance(rest[0], int | np.integer) and not isinstance(rest[0], bool):
        timeout_ms = int(rest.pop(0))
    if rest:
        raise TypeError(f"start(): incompatible arguments {[type(a).__name__ for a in args]}; takes (config), "
                        "(callback or queue), (config, callback or queue), then a timeout in ms")  # fmt: skip
    return config, sink, timeout_ms


def _requests(config: Config | None) -> dict:
    """The streams ``config`` enables (depth alone when none), checked against what this camera has."""
    if config is not None and not isinstance(config, Config):
        raise TypeError(f"start(): expected an rs.config, got {type(config).__name__}")
    requests = dict(config.requests) if config is not None and config.requests else {}
    requests = requests or {stream.depth: (0, 0, 0, None, 0)}
    if stream.depth not in requests:
        raise RuntimeError("this camera needs the depth stream enabled (frames are keyed by their depth image)")
    for s in requests:
        if s not in STREAM_FORMATS:
            raise RuntimeError(f"Couldn't resolve requests: this camera has no {s.name} stream")
    return requests


class Config:
    """Which streams to receive (pyrealsense2's ``rs.config``)."""

    def __init__(self):
        self.requests: dict[stream, tuple[int, int, int, format | None, int]] = {}
        self.serial: str | None = None

    def enable_stream(self, stream_type: stream, *args, **kwargs) -> None:
        """Ask for a stream, with pyrealsense2's overloads: ``(s)``, ``(s, index)``, ``(s, format, fps)``,
        ``(s, width, height, format, fps)``, ``(s, index, format, fps)``, ``(s, index, width, height, format, fps)``
        (or keywords stream_index, width, height, format, framerate). 0 means any; the frame rate is the node's,
        this is a hint; the size and format are checked in ``start``.

        Raises:
            TypeError: for arguments no overload takes.
        """
        stream_type = check_enum(stream_type, stream, "enable_stream")
        names = {0: (), 1: ("stream_index",), 2: ("format", "framerate"), 3: ("stream_index", "format", "framerate"),
                 4: ("width", "height", "format", "framerate"),
                 5: ("stream_index", "width", "height", "format", "framerate")}  # fmt: skip
        if len(args) not in names:
            raise TypeError(f"enable_stream(): incompatible function arguments: {len(args) + 1} positional")
        given = dict(zip(names[len(args)], args, strict=True))
        if overlap := set(given) & set(kwargs):
            raise TypeError(f"enable_stream(): {sorted(overlap)} given twice")
        given.update(kwargs)
        allowed = {"stream_index", "width", "height", "format", "framerate"}
        if unknown := set(given) - allowed:
            raise TypeError(f"enable_stream(): unexpected arguments {sorted(unknown)}; allowed: {sorted(allowed)}")
        fmt = given.get("format")
        fmt = None if fmt is None else check_enum(fmt, format, "enable_stream format")
        ints = {}
        for k in ("stream_index", "width", "height", "framerate"):
            v = given.get(k, 0)
            if not isinstance(v, int | np.integer) or isinstance(v, bool):
                raise TypeError(f"enable_stream(): {k} must be an int, got {type(v).__name__}")
            ints[k] = int(v)
        self.requests[stream_type] = (ints["stream_index"], ints["width"], ints["height"], fmt, ints["framerate"])

    def disable_stream(self, stream_type: stream, index: int = -1) -> None:
        self.requests.pop(check_enum(stream_type, stream, "disable_stream"), None)

    def enable_all_streams(self) -> None:
        """Every stream the camera has (colour only when its node publishes it)."""
        for s in STREAM_FORMATS:
            self.requests.setdefault(s, ALL_STREAMS)

    def disable_all_streams(self) -> None:
        self.requests.clear()

    def enable_device(self, serial: str) -> None:
        """Only a camera whose serial number (its namespace without slashes, e.g. "camera") is ``serial``."""
        self.serial = str(serial)

    def resolve(self, p, timeout_ms: int = DEFAULT_TIMEOUT_MS) -> pipeline_profile:
        """The profile the wrapped pipeline would start with, from its camera's calibration, without starting it.

        Raises:
            RuntimeError: "No device connected" when the camera does not answer within ``timeout_ms``, or
                "Couldn't resolve requests" when it cannot stream what is enabled.
        """
        return resolve(self, p, timeout_ms)

    def can_resolve(self, p, timeout_ms: int = DEFAULT_TIMEOUT_MS) -> bool:
        """Whether ``resolve`` would succeed (False, not an error, when no camera answers)."""
        try:
            self.resolve(p, timeout_ms)
        except RuntimeError:
            return False
        return True


class Pipeline:
    """Receives framesets from one virtual camera (pyrealsense2's ``rs.pipeline``).

    Args:
        endpoint: the node's Zenoh endpoint (``outputs.zenoh.endpoint`` of its launch file).
        namespace: the node's namespace.
        queue_size: framesets kept for the consumer; the oldest is overwritten (and counted as dropped).
        topics: the node's ``topic_profile`` (``openni``, its default, or ``realsense``).
    """

    def __init__(self, endpoint: str = DEFAULT_ENDPOINT, namespace: str = "/camera", queue_size: int = 1,
                 topics: str = "openni"):  # fmt: skip
        if queue_size < 1:
            raise ValueError(f"queue_size must be >= 1, got {queue_size}")
        if topics not in TOPIC_LAYOUTS:
            raise ValueError(f"topics must be one of {', '.join(TOPIC_LAYOUTS)}, got {topics!r}")
        self.endpoint, self.namespace, self.queue_size = endpoint, namespace, queue_size
        self.layout = layout = TOPIC_LAYOUTS[topics]
        self._topics = {stream.depth: layout.depth, stream.infrared: layout.ir, stream.color: layout.color}
        self._formats = MONO8_FORMATS if layout.ir_encoding == MONO8_ENCODING else STREAM_FORMATS
        self._cond = threading.Condition()
        self._session = None
        self._subs: list = []
        self._ready: deque = deque(maxlen=queue_size)
        self._pending: OrderedDict[int, dict] = OrderedDict()
        self._node: NodeState | None = None  # camera_info, /tf_static and rates (rs_node), from start() on
        self._last: SampleInfo | None = None
        self._dropped = 0
        self._restarts = 0
        self._streams: dict[stream, video_stream_profile] = {}
        self._device: device | None = None
        self._sink = None  # the callback (or frame_queue) of start(..., callback)
        self._deliverer: threading.Thread | None = None

    # ------------------------------------------------------------------------------------------------ callbacks
    def _on_image(self, kind: stream, sample) -> None:
        info = unpack_attachment(_attachment(sample))
        if info is None:
            return
        data = sample.payload.to_bytes()
        with self._cond:
            entry = self._pending.setdefault(info.stamp_ns, {"info": info, "arrival_ms": time.time() * 1000.0})
            entry[kind] = data
            while len(self._pending) > PENDING_STAMPS:
                self._pending.popitem(last=False)
            if all(s in entry for s in self._streams):
                del self._pending[info.stamp_ns]
                self._ready.append(entry)  # a full deque drops its oldest: the newest frame wins
                self._cond.notify_all()

    # ------------------------------------------------------------------------------------------------ public API
    def start(self, *args, timeout_ms: int = DEFAULT_TIMEOUT_MS) -> pipeline_profile:
        """Connect and wait (up to ``timeout_ms``) for the camera's calibration; returns the active profile.

        pyrealsense2's overloads: ``start()``, ``start(config)``, ``start(callback)``, ``start(config, callback)``,
        ``start(queue)``, ``start(config, queue)`` (an ``rs.frame_queue``, or an ``rs.syncer``), and this package's
        timeout after them (``start(config, 60000)``). With a callback or a queue every frameset goes there, from a
        thread of the pipeline's own, and ``wait_for_frames`` / ``poll_for_frames`` refuse. The camera is up once
        its calibration (depth and, when asked for, colour camera_info), /tf_static and /diagnostics (its rate)
        have arrived: within a status period of the node's, or a frame.

        Raises:
            RuntimeError: if no camera answers in time, if it is already started, or if an enabled stream's index,
                size or format is not what the camera streams ("Couldn't resolve requests").
            TypeError: for arguments no overload takes.
        """
        config, sink, timeout_ms = _start_args(args, timeout_ms)
        import zenoh

        if self._session is not None:
            raise RuntimeError("start() cannot be called before stop()")
        requests = _requests(config)  # a request this camera can never serve fails before anything is opened
        self._session = zenoh.open(client_config(self.endpoint))
        # A Zenoh session still open at interpreter exit keeps the process alive: close it on the way out.
        atexit.register(self.stop)
        ns = self.namespace
        self._node = node = NodeState(ns, self.layout)
        self._subs = [self._subscribe(topic, callback) for topic, callback in node.topics()]
        try:
            node.wait(self.endpoint, timeout_ms, stream.color in requests)
            self._streams = self.resolve_streams(config, node)
            self._device = device(ns, self.endpoint, list(self._streams.values()), node.has_color)
        except RuntimeError:
            self.stop()
            raise
        for s in self._streams:
            topic = resolve_topic(ns, self._topics[s])
            self._subs.append(self._subscribe(topic, lambda smp, s=s: self._on_image(s, smp)))
        if sink is not None:
            self._sink = sink
            self._deliverer = threading.Thread(target=self._deliver, name="dds-client-callback", daemon=True)
            self._deliverer.start()
        return self.get_active_profile()

    def resolve_streams(self, config: Config | None, node: NodeState) -> dict[stream, video_stream_profile]:
        """The profiles ``config`` asks for, checked against this camera's calibration, tf tree and rate ``node``
        (what ``start`` and ``config.resolve`` share). RuntimeError "Couldn't resolve requests" when the camera
        cannot meet them."""
        requests, serial = _requests(config), config.serial if config is not None else None
        own_serial = device(self.namespace).get_info(camera_info.serial_number)
        if serial is not None and serial != own_serial:
            raise RuntimeError(f"Couldn't resolve requests: no device with serial number {serial!r} (this one is "
                               f"{own_serial!r})")  # fmt: skip
        if stream.color in requests and not node.has_color:
            if requests[stream.color] != ALL_STREAMS:
                raise RuntimeError("Couldn't resolve requests: this camera has no color stream (its node publishes "
                                   "none: the launch file's outputs.color is off)")  # fmt: skip
            del requests[stream.color]
        infos = {s: node.newest_info(stream.color if s is stream.color else stream.depth) for s in requests}
        frames = {stream.depth: infos[stream.depth].header.frame_id, stream.infrared: self.layout.ir_frame,
                  stream.color: self.layout.color_frame}  # fmt: skip
        out = {}
        for uid, (s, (index, w, h, fmt, _hint, *_)) in enumerate(requests.items()):
            intr = intrinsics_from_camera_info(infos[s])
            own_index = OWN_INDEX[s]
            what = f"{s.name} {index} {w}x{h} {fmt.name if fmt else 'any'}"
            if index not in (0, -1, own_index):
                raise RuntimeError(f"Couldn't resolve requests: {what}: the {s.name} stream's index is {own_index}")
            if (w and w != intr.width) or (h and h != intr.height):
                raise RuntimeError(f"Couldn't resolve requests: {what}: the camera streams "
                                   f"{intr.width}x{intr.height}")  # fmt: skip
            if fmt not in (None, format.any) and fmt not in self._formats[s]:
                raise RuntimeError(f"Couldn't resolve requests: {what}: {s.name} comes as "
                                   f"{' or '.join(f.name for f in self._formats[s])}")  # fmt: skip
            fmt = self._formats[s][0] if fmt in (None, format.any) else fmt
            # The rate is the node's (its launch file's fps), not the request's: a device streams its mode's rate.
            out[s] = video_stream_profile(s, fmt, node.target_fps, intr, own_index, uid, infos[s], frame_id=frames[s],
                                          tree=node.tree)  # fmt: skip
        return out

    def _subscribe(self, topic: str, callback):
        return subscribe(self._session, topic_key(topic), callback)

    def _take(self) -> tuple[dict, int, dict]:
        """Pop the oldest ready frameset and account for what was dropped before it (call with the lock held)."""
        entry = self._ready.popleft()
        info: SampleInfo = entry["info"]
        dropped = 0
        last = self._last
        if last is not None and last.run_id == info.run_id:
            dropped = max(info.frame_number - last.frame_number - 1, 0)
        elif last is not None:
            self._restarts += 1  # a new node run: its numbers start again, nothing was dropped
        self._dropped += dropped
        self._last = info
        with self._node.cond:  # the camera_info sent with this frame (its stamp's)
            cams = {s: self._node.info_at(s, info.stamp_ns) for s in (stream.depth, stream.color)}
        return entry, dropped, cams

    def _decode(self, entry: dict, dropped: int, cam_bytes: dict) -> composite_frame:
        """Deserialise a frameset (outside the lock, so the Zenoh callbacks never wait on it)."""
        info: SampleInfo = entry["info"]
        cams = {s: None if b is None else deserialize(b, CAMERA_INFO) for s, b in cam_bytes.items()}
        md = {frame_metadata_value.time_of_arrival: int(entry["arrival_ms"])}
        frames = []
        for s, profile in self._streams.items():
            data = image_to_array(deserialize(entry[s], IMAGE))
            cam = cams[stream.color if s is stream.color else stream.depth] or profile.camera_info
            if s is stream.depth:
                frames.append(depth_frame(data, info, profile, cam, None, md))
                continue
            if profile.format() is format.y8 and data.dtype == np.uint16:
                data = ir_to_y8(data)
            elif profile.format() is format.bgr8:
                data = np.ascontiguousarray(data[..., ::-1])  # the node sends rgb8
            frames.append(video_frame(data, info, profile, cam, None, md))
        return composite_frame(frames, dropped)

    def _deliver(self) -> None:
        """The callback thread: every frameset to the sink, in order, until ``stop``. An exception in the callback
        is reported on stderr once and the stream goes on (librealsense logs it and goes on too)."""
        reported = False
        while True:
            with self._cond:
                while not self._ready and self._sink is not None:
                    self._cond.wait(0.1)
                sink = self._sink
                if sink is None:
                    return
                taken = self._take()
            try:
                sink(self._decode(*taken))
            except Exception as exc:  # noqa: BLE001 - the user's callback: report, do not end the stream
                if not reported:
                    print(f"dds_node.client: the frame callback raised {type(exc).__name__}: {exc}", file=sys.stderr)
                    reported = True

    def _check_polling(self, what: str) -> None:
        if self._session is None:
            raise RuntimeError(f"{what} cannot be called before start()")
        if self._sink is not None:
            raise RuntimeError(f"{what} cannot be called: the pipeline was started with a callback or a frame_queue, "
                               "which receives the frames")  # fmt: skip

    def wait_for_frames(self, timeout_ms: int = DEFAULT_TIMEOUT_MS) -> FrameSet:
        """The next frameset (the newest when the consumer is slow).

        Raises:
            RuntimeError: "Frame didn't arrive within T" after ``timeout_ms``, or when the pipeline is not started.
        """
        ok, frames = self.try_wait_for_frames(timeout_ms)
        if not ok:
            raise RuntimeError(f"Frame didn't arrive within {timeout_ms}")
        return frames

    def try_wait_for_frames(self, timeout_ms: int = DEFAULT_TIMEOUT_MS) -> tuple[bool, FrameSet]:
        """(True, frameset), or (False, an empty frameset) after ``timeout_ms``."""
        self._check_polling("wait_for_frames")
        deadline = time.monotonic() + timeout_ms / 1000.0
        with self._cond:
            while not self._ready:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False, composite_frame()
                self._cond.wait(left)
            taken = self._take()
        return True, self._decode(*taken)

    def poll_for_frames(self) -> FrameSet:
        """The next frameset if one is waiting, else an empty (falsy) one; never blocks."""
        self._check_polling("poll_for_frames")
        with self._cond:
            if not self._ready:
                return composite_frame()
            taken = self._take()
        return self._decode(*taken)

    def get_dropped_frames(self) -> int:
        """Frames of the current and earlier node runs that this consumer never received."""
        return self._dropped

    def get_restarts(self) -> int:
        """How many times frames started coming from a new node run (a node restart)."""
        return self._restarts

    def get_achieved_fps(self) -> float | None:
        """The node's own measurement of its frame rate (from /diagnostics), None until the first report; the rate
        it is configured for is the profiles' ``fps()``."""
        return None if self._node is None else self._node.achieved_fps

    def get_active_profile(self) -> pipeline_profile:
        if self._session is None or self._device is None:
            raise RuntimeError("get_active_profile() can only be called between a start() and a following stop()")
        return pipeline_profile(list(self._streams.values()), self._device)

    def stop(self) -> None:
        """Disconnect (idempotent)."""
        if self._session is None:
            return
        atexit.unregister(self.stop)
        with self._cond:
            self._sink = None
            self._cond.notify_all()
        if self._deliverer is not None and self._deliverer is not threading.current_thread():
            self._deliverer.join(5.0)
        self._deliverer = None
        for sub in self._subs:
            sub.undeclare()
        self._subs = []
        self._session.close()
        self._session = None
        self._streams, self._device = {}, None
        with self._cond:
            self._ready.clear()
            self._pending.clear()

    def __enter__(self) -> Pipeline:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def _attachment(sample) -> bytes | None:
    att = sample.attachment
    return None if att is None else att.to_bytes()
