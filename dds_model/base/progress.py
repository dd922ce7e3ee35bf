"""Progress on stderr: a redrawn bar on a terminal; plain lines otherwise (a log, CI, a pipe), for slow work only."""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Iterable, Iterator

PLAIN_AFTER_S = (
    5.0  # without a terminal, the first line appears once the work has run this long (quick commands stay silent)
)
PLAIN_EVERY_S = 10.0  # ... and the next ones at most this often


def progress(items: Iterable, label: str, total: int | None = None, stream=None, status=None) -> Iterator:
    """Yield from ``items`` while reporting ``label k/n  t s``: on a terminal as a bar redrawn in place; otherwise as
    one line per PLAIN_EVERY_S once PLAIN_AFTER_S have passed, and a last line at the end if any was written.
    ``status``: optional callable whose text (e.g. the current loss) follows each report.
    DDS_PROGRESS=1 forces the bar, DDS_PROGRESS=0 silences both."""
    stream = stream or sys.stderr
    items = list(items) if total is None and not hasattr(items, "__len__") else items
    n = total if total is not None else len(items)
    mode = os.environ.get("DDS_PROGRESS")
    bar = mode == "1" or (mode != "0" and stream.isatty())
    plain = not bar and mode != "0"
    start = time.monotonic()
    last_line = None
    for k, item in enumerate(items):
        yield item
        now = time.monotonic()
        extra = f"  {status()}" if status is not None else ""
        if bar:
            done = int(30 * (k + 1) / max(n, 1))
            stream.write(f"\r{label} [{'#' * done}{' ' * (30 - done)}] {k + 1}/{n}  {now - start:.1f} s{extra}")
            stream.flush()
        elif plain and now - start >= PLAIN_AFTER_S and (last_line is None or now - last_line >= PLAIN_EVERY_S):
            last_line = now
            if k + 1 < n:
                stream.write(f"{label}: {k + 1}/{n}  {now - start:.1f} s{extra}\n")
                stream.flush()
    if bar:
        stream.write("\n")
    elif last_line is not None:
        extra = f"  {status()}" if status is not None else ""
        stream.write(f"{label}: {n}/{n}  {time.monotonic() - start:.1f} s (done){extra}\n")
        stream.flush()


def note(message: str, stream=None) -> None:
    """One line on stderr for a phase of long work between progress loops (DDS_PROGRESS=0 silences it)."""
    if os.environ.get("DDS_PROGRESS") == "0":
        return
    stream = stream or sys.stderr
    stream.write(message + "\n")
    stream.flush()
