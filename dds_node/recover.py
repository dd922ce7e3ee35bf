"""Recover the messages of an MCAP recording that was never finalised (the node was SIGKILLed or lost power).

The node writes a chunk to disk at least every ``outputs.mcap.flush_period_s`` and its schemas and channels before
its first message, so a killed recording holds every message up to its last complete chunk, with no summary or
footer. This reads the file front to back, stops at the first truncated record, and writes the messages it found to a
new, complete MCAP (summary and index included)::

    dds recover killed.mcap recovered.mcap

The new file is written under a hidden temporary name beside the destination (``.NAME.recovering``) and renamed onto
it only when complete, so a garbage source or a killed run never leaves a partial file under the destination's name
nor touches an existing one; the next run on the same destination reuses (and removes) a killed run's temporary. The
destination may not be the source itself (the same path, a symlink or a hard link to it).

(The ``mcap`` Go CLI's ``mcap recover killed.mcap -o recovered.mcap`` does the same.)
"""

from __future__ import annotations

import fcntl
import os
import signal
from dataclasses import dataclass
from pathlib import Path

from mcap.exceptions import McapError
from mcap.records import Channel, Footer, Header, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import Writer

LIBRARY = "dds_node.recover"
EXIT_USAGE = 2


@dataclass(frozen=True)
class Recovery:
    """What ``recover_mcap`` found."""

    messages: int  # messages copied to the new file
    channels: int
    complete: bool  # the source already had its footer (it was closed cleanly)
    stopped_at: str  # why reading stopped: "footer" or the truncation error


class RecoverError(Exception):
    """The destination cannot be written (it is the source, or another recovery holds it). Defined here rather than
    taken from ``dds_model.base.errors`` so that recovering a file does not import torch."""


class Interrupted(BaseException):
    """SIGINT or SIGTERM arrived during a recovery (a BaseException, like KeyboardInterrupt, so no handler eats it)."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def temporary_path(dst: str | Path) -> Path:
    """The hidden file beside ``dst`` that a recovery into ``dst`` writes before renaming it (one name per
    destination, so the next run finds a killed run's file)."""
    dst = Path(dst)
    return dst.with_name(f".{dst.name}.recovering")


def check_not_source(src: Path, dst: Path) -> None:
    """Raise RecoverError when ``dst`` is ``src`` under another name (same path, symlink, hard link)."""
    same = src.resolve() == dst.resolve()
    if not same and dst.exists() and src.exists():
        same = os.path.samefile(src, dst)
    if same:
        raise RecoverError(f"{dst}: is the source file {src} itself; give another destination (the source is kept)")


def recover_mcap(src: str | Path, dst: str | Path) -> Recovery:
    """Copy every readable message of ``src`` into a new, finalised MCAP ``dst`` (written atomically).

    Raises:
        McapError: if ``src`` does not even start like an MCAP file (``dst`` is then left as it was).
        RecoverError: if ``dst`` is ``src`` itself, or another recovery is writing ``dst`` right now.
        OSError: if ``src`` cannot be read or ``dst``'s folder cannot be written.
    """
    src, dst = Path(src), Path(dst)
    check_not_source(src, dst)
    # Not base.atomic.atomic_write: a recovery's temporary has one fixed name per destination (the next run finds
    # and reuses a killed run's), a second recovery into the same file is refused rather than waited for, and the
    # file and its folder are fsynced (the source is what a power loss left; the copy must survive the next one).
    with open(src, "rb") as fin:
        tmp = temporary_path(dst)
        fd = os.open(tmp, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666)
        try:
            fout = os.fdopen(fd, "wb")
        except BaseException:
            os.close(fd)
            raise
        with fout:
            try:
                fcntl.flock(fout, fcntl.LOCK_EX | fcntl.LOCK_NB)  # released by the kernel when a run dies
            except BlockingIOError:
                raise RecoverError(f"{dst}: another recovery is writing it ({tmp})") from None
            try:
                os.ftruncate(fout.fileno(), 0)  # a killed run's leftovers
                os.fchmod(fout.fileno(), 0o666 & ~_umask())  # a reused file keeps its old mode otherwise
                result = _copy(fin, fout, src)
                fout.flush()
                os.fsync(fout.fileno())
                os.replace(tmp, dst)
            except BaseException:
                tmp.unlink(missing_ok=True)
                raise
    _fsync_dir(dst.parent)
    return result


def _copy(fin, fout, src: Path) -> Recovery:
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    count, complete, stopped = 0, False, "footer"
    reader = StreamReader(fin, validate_crcs=True)  # a chunk cut short fails its CRC instead of parsing
    writer = None
    records = reader.records
    while True:
        try:
            rec = next(records)
        except StopIteration:
            break
        except Exception as exc:  # noqa: BLE001 - any unreadable record (short read, bad CRC, cut zstd frame) ends it
            stopped = f"truncated: {type(exc).__name__}: {exc}".strip().rstrip(":")
            break
        if isinstance(rec, Header):
            writer = Writer(fout)
            writer.start(profile=rec.profile, library=LIBRARY)
        elif writer is None:
            raise McapError(f"{src}: no header record before {type(rec).__name__}")
        elif isinstance(rec, Schema) and rec.id not in schemas:
            schemas[rec.id] = writer.register_schema(rec.name, rec.encoding, rec.data)
        elif isinstance(rec, Channel) and rec.id not in channels:
            channels[rec.id] = writer.register_channel(
                rec.topic, rec.message_encoding, schemas.get(rec.schema_id, 0), rec.metadata
            )
        elif isinstance(rec, Message) and rec.channel_id in channels:
            writer.add_message(channels[rec.channel_id], rec.log_time, rec.data, rec.publish_time, rec.sequence)
            count += 1
        elif isinstance(rec, Footer):
            complete = True
    if writer is None:
        raise McapError(f"{src}: no MCAP header found")
    writer.finish()
    return Recovery(count, len(channels), complete, stopped)


def _umask() -> int:
    mask = os.umask(0o022)  # the only way to read it is to set it
    os.umask(mask)
    return mask


def _fsync_dir(folder: Path) -> None:
    # The rename itself reaches the disk only once the folder is synced.
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
