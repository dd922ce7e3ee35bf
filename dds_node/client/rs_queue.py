"""pyrealsense2's ``rs.frame_queue``: a bounded, thread-safe queue of frames that a pipeline started with it (or any
callback) fills and the application drains. When full, the oldest frame is dropped (librealsense's behaviour: the
newest frame wins)."""

from __future__ import annotations

import threading
import time
from collections import deque

from dds_node.client.frames import composite_frame, frame

DEFAULT_WAIT_MS = 5000  # pyrealsense2's default timeout of wait_for_frame


class frame_queue:  # noqa: N801 - pyrealsense2's spelling
    """Frames in arrival order, at most ``capacity`` of them.

    Args:
        capacity: frames kept (>= 1); an enqueue into a full queue drops the oldest.
        keep_frames: librealsense's flag to keep frames alive beyond its pool; frames here are plain Python objects,
            so it is recorded (``keep_frames()``) and changes nothing.
    """

    def __init__(self, capacity: int = 1, keep_frames: bool = False):
        if not isinstance(capacity, int) or isinstance(capacity, bool) or capacity < 1:
            raise ValueError(f"frame_queue: capacity must be an int >= 1, got {capacity!r}")
        self._capacity, self._keep = capacity, bool(keep_frames)
        self._frames: deque[frame] = deque(maxlen=capacity)
        self._cond = threading.Condition()

    def enqueue(self, f: frame) -> None:
        if not isinstance(f, frame):
            raise TypeError(f"frame_queue.enqueue(): expected a frame, got {type(f).__name__}")
        with self._cond:
            self._frames.append(f)
            self._cond.notify_all()

    def __call__(self, f: frame) -> None:
        """A queue is a frame callback (``pipeline.start(config, queue)``, ``sensor.start(queue)``)."""
        self.enqueue(f)

    def try_wait_for_frame(self, timeout_ms: int = DEFAULT_WAIT_MS) -> tuple[bool, frame]:
        """(True, the oldest frame), or (False, an empty frame) after ``timeout_ms``."""
        deadline = time.monotonic() + timeout_ms / 1000.0
        with self._cond:
            while not self._frames:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False, frame()
                self._cond.wait(left)
            return True, self._frames.popleft()

    def wait_for_frame(self, timeout_ms: int = DEFAULT_WAIT_MS) -> frame:
        """The oldest frame; RuntimeError "Frame didn't arrive within T" after ``timeout_ms``."""
        ok, f = self.try_wait_for_frame(timeout_ms)
        if not ok:
            raise RuntimeError(f"Frame didn't arrive within {timeout_ms}")
        return f

    def poll_for_frame(self) -> frame:
        """The oldest frame if one is waiting, else an empty (falsy) frame; never blocks."""
        with self._cond:
            return self._frames.popleft() if self._frames else frame()

    def capacity(self) -> int:
        return self._capacity

    def size(self) -> int:
        with self._cond:
            return len(self._frames)

    def keep_frames(self) -> bool:
        return self._keep


SYNCER_TIMEOUT_MESSAGE = "Frame did not arrive in time!"  # pyrealsense2's syncer's


class syncer:  # noqa: N801 - pyrealsense2's spelling
    """pyrealsense2's ``rs.syncer``: frames in, coherent framesets (the frames of one stamp) out, at most
    ``queue_size`` framesets kept (the oldest dropped for the newest).

    A frame sink: ``pipeline.start(config, syncer)`` delivers each frameset to it (the pipeline's framesets are
    already one stamp's frames, so they pass through whole); frames given one at a time (``syncer(frame)``) are
    grouped by stamp, and a stamp's frameset is released when a frame of a later stamp arrives (the node publishes
    stamp after stamp: nothing more of the earlier one can come). pyrealsense2 feeds a syncer from ``sensor.start``,
    which the virtual camera's sensor does not have.

    Args:
        queue_size: framesets kept (>= 1).
    """

    def __init__(self, queue_size: int = 1):
        if not isinstance(queue_size, int) or isinstance(queue_size, bool) or queue_size < 1:
            raise ValueError(f"syncer: queue_size must be an int >= 1, got {queue_size!r}")
        self._ready = frame_queue(queue_size)
        self._stamp: int | None = None  # the stamp being grouped
        self._group: list[frame] = []
        self._lock = threading.Lock()

    def __call__(self, f: frame) -> None:
        if not isinstance(f, frame):
            raise TypeError(f"syncer: expected a frame, got {type(f).__name__}")
        if not f:
            return
        if isinstance(f, composite_frame):
            self._ready.enqueue(f)
            return
        with self._lock:
            stamp = f.get_stamp_ns()
            if self._group and stamp != self._stamp:
                self._ready.enqueue(composite_frame(self._group))
                self._group = []
            self._stamp = stamp
            self._group = [g for g in self._group if g.get_profile() != f.get_profile()] + [f]

    def try_wait_for_frames(self, timeout_ms: int = DEFAULT_WAIT_MS) -> tuple[bool, composite_frame]:
        """(True, the oldest frameset), or (False, an empty frameset) after ``timeout_ms``."""
        ok, f = self._ready.try_wait_for_frame(timeout_ms)
        return ok, f if ok else composite_frame()

    def wait_for_frames(self, timeout_ms: int = DEFAULT_WAIT_MS) -> composite_frame:
        """The oldest frameset; RuntimeError "Frame did not arrive in time!" after ``timeout_ms``."""
        ok, f = self.try_wait_for_frames(timeout_ms)
        if not ok:
            raise RuntimeError(SYNCER_TIMEOUT_MESSAGE)
        return f

    def poll_for_frames(self) -> composite_frame:
        """The oldest frameset if one is waiting, else an empty (falsy) one; never blocks."""
        f = self._ready.poll_for_frame()
        return f if f else composite_frame()

    # pyrealsense2 has both spellings.
    wait_for_frame = wait_for_frames
    poll_for_frame = poll_for_frames
    try_wait_for_frame = try_wait_for_frames
