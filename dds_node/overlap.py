"""The node's two-stage frame pipeline: a worker thread captures the next frame (ray tracing and shading,
``Simulator.capture``) while the node matches, publishes and reports this one (``Simulator.finish``).

At most one capture runs ahead: the worker takes the next frame's tick from the pacer only once the node has taken the
frame before it, so the stamps stay those of when each frame's work started, frames come out in order and a frame
that waits for the node is counted late by the pacer, as without the overlap. The noise is drawn in ``finish``, on the
node's thread, frame after frame: the same seed gives the same frames with or without the overlap.

Threads: the worker runs torch with ``capture_threads`` intra-op threads (torch's OpenMP thread count is per calling
thread), so on 2 cores the capture's shading does not double the matcher's threads.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterator

import torch

from dds_node.pacing import Pacer, Tick

_END = object()
POLL_S = 0.05  # how often a blocked hand-over looks at the halt flag
CAPTURE_THREADS = 1  # the worker's torch threads (measured against torch's default: docs/node.md)


def can_overlap(renderer) -> bool:
    """Whether a renderer splits into a capture and the rest (``dds_model.data.simulator.Simulator`` does)."""
    return callable(getattr(renderer, "capture", None)) and callable(getattr(renderer, "finish", None))


class CaptureAhead:
    """Iterate (tick, rotation, translation, captured) with the next frame's capture running on a worker thread.

    Args:
        pacer: hands out the ticks (only the worker calls ``next``).
        renderer: has ``capture(rotation, translation)``.
        limit: frames at most (None: until the pacer ends).
        capture_threads: torch intra-op threads of the worker (None: torch's default).
    Use as a context manager: leaving it stops the worker (a capture in progress is finished and dropped).
    """

    def __init__(self, pacer: Pacer, renderer, limit: int | None = None, capture_threads: int | None = CAPTURE_THREADS):
        self.pacer, self.renderer, self.limit, self.capture_threads = pacer, renderer, limit, capture_threads
        self._items: queue.Queue = queue.Queue(maxsize=1)
        self._slot = threading.Semaphore(1)  # one capture ahead of the node
        self._halt = threading.Event()
        self._thread = threading.Thread(target=self._work, name="dds-capture", daemon=True)

    def __enter__(self) -> CaptureAhead:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._halt.set()
        self._slot.release()  # a worker waiting for its slot sees the halt
        self._thread.join()

    def _put(self, item) -> bool:
        while not self._halt.is_set():
            try:
                self._items.put(item, timeout=POLL_S)
                return True
            except queue.Full:
                continue
        return False

    def _work(self) -> None:
        if self.capture_threads is not None:
            torch.set_num_threads(self.capture_threads)
        try:
            n = 0
            while self.limit is None or n < self.limit:
                self._slot.acquire()
                if self._halt.is_set():
                    return
                tick = self.pacer.next()
                if tick is None:
                    break
                rot, trans = self.pacer.schedule.pose(tick.index, tick.t_s)
                if not self._put((tick, rot, trans, self.renderer.capture(rot, trans))):
                    return
                n += 1
        except BaseException as exc:  # noqa: BLE001 - handed to the node's thread, which raises it
            self._put(exc)
            return
        self._put(_END)

    def __iter__(self) -> Iterator[tuple[Tick, object, object, object]]:
        while True:
            item = self._items.get()
            if item is _END:
                return
            if isinstance(item, BaseException):
                raise item
            self._slot.release()  # the worker may start the next frame's capture
            yield item
