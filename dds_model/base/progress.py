"""Progress on stderr: a redrawn bar on a terminal; plain lines otherwise (a log, CI, a pipe), for slow work only."""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable, Iterable, Iterator

PLAIN_AFTER_S = (
    5.0  # without a terminal, the first line appears once the work has run this long (quick commands stay silent)
)
PLAIN_EVERY_S = 10.0  # ... and the next ones at most this often
BAR_CELLS = 30


class Progress:
    """The progress of work counted by its caller: ``update(done)`` after each unit, ``line(text)`` for a line that
    stays (a summary between units), ``close()`` at the end (also on leaving a ``with`` block).

    Reports ``label done/total  t s`` on a terminal as a bar redrawn in place; otherwise as one line per
    PLAIN_EVERY_S once PLAIN_AFTER_S have passed, and a last line at the end if any was written. ``status``:
    optional callable whose text (e.g. the current loss) follows each report. DDS_PROGRESS=1 forces the bar,
    DDS_PROGRESS=0 silences both (not ``line``: what it writes is a result, not progress).
    """

    def __init__(self, label: str, total: int, stream=None, status: Callable[[], str] | None = None):
        self.label, self.total, self.status = label, total, status
        self.stream = stream or sys.stderr
        mode = os.environ.get("DDS_PROGRESS")
        self.bar = mode == "1" or (mode != "0" and self.stream.isatty())
        self.plain = not self.bar and mode != "0"
        self.start = time.monotonic()
        self.done = 0
        self.last_line: float | None = None  # when the last plain line was written
        self.drawn = 0  # characters of the bar now on screen (0: none)

    def _extra(self) -> str:
        return f"  {self.status()}" if self.status is not None else ""

    def update(self, done: int) -> None:
        """``done`` of ``total`` units are finished."""
        self.done = done
        now = time.monotonic()
        extra = self._extra()
        if self.bar:
            cells = min(BAR_CELLS, int(BAR_CELLS * done / max(self.total, 1)))
            text = (
                f"{self.label} [{'#' * cells}{' ' * (BAR_CELLS - cells)}] {done}/{self.total}  {now - self.start:.1f} s"
            )
            text += extra
            self.stream.write(f"\r{text}{' ' * max(0, self.drawn - len(text))}")
            self.stream.flush()
            self.drawn = len(text)
        elif (
            self.plain
            and now - self.start >= PLAIN_AFTER_S
            and (self.last_line is None or now - self.last_line >= PLAIN_EVERY_S)
        ):
            self.last_line = now
            if done < self.total:
                self.stream.write(f"{self.label}: {done}/{self.total}  {now - self.start:.1f} s{extra}\n")
                self.stream.flush()

    def line(self, text: str) -> None:
        """A line that stays, written over the bar (which the next ``update`` draws again below it)."""
        if self.drawn:
            text = "\r" + text.ljust(self.drawn)
            self.drawn = 0
        self.stream.write(text + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.drawn:
            self.stream.write("\n")
            self.drawn = 0
        elif self.last_line is not None:
            t = time.monotonic() - self.start
            self.stream.write(f"{self.label}: {self.done}/{self.total}  {t:.1f} s (done){self._extra()}\n")
            self.last_line = None
        self.stream.flush()

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def progress(items: Iterable, label: str, total: int | None = None, stream=None, status=None) -> Iterator:
    """Yield from ``items`` while reporting their progress as ``Progress`` does (``status`` likewise)."""
    items = list(items) if total is None and not hasattr(items, "__len__") else items
    report = Progress(label, total if total is not None else len(items), stream, status)
    for k, item in enumerate(items):
        yield item
        report.update(k + 1)
    report.close()


def note(message: str, stream=None) -> None:
    """One line on stderr for a phase of long work between progress loops (DDS_PROGRESS=0 silences it)."""
    if os.environ.get("DDS_PROGRESS") == "0":
        return
    stream = stream or sys.stderr
    stream.write(message + "\n")
    stream.flush()
