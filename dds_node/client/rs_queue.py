"""pyrealsense2's ``rs.frame_queue``: a bounded, thread-safe queue of frames that a pipeline started with it (or any
callback) fills and the application drains. When full, the oldest frame is dropped (librealsense's behaviour: the
newest frame wins)."""

from __future__ import annotations

import threading
import time
from collections import deque

from dds_node.client.frames import frame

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
