"""What every ``dds`` subcommand shares: the one-line parser, the bounds of shared options, the error line, the
default data paths, and turning parsed options into a library's options object."""

from __future__ import annotations

import argparse
import dataclasses
import signal
import sys
from pathlib import Path
from typing import Any, TypeVar

from dds_model.base.errors import DDSError

EXIT_USAGE = 2
MAX_SEED = 2**63 - 1  # torch and numpy generators take 64-bit seeds
MAX_FRAMES = 100_000  # dds simulate --frames
MAX_TILE_PX = 4096  # dds diagnose --tile: no image is larger (config.MAX_IMAGE_SIDE_PX)
# What a failure can be besides a DDSError, in a command whose inputs were all checked: the file system (a folder made
# read-only or removed meanwhile, a full disk), undecodable text, a value no float or allocation holds.
EXPECTED_ERRORS = (OSError, UnicodeError, OverflowError, RecursionError, MemoryError)

ROOT = Path(__file__).resolve().parents[2]  # the repository: configs/ and docs/ are the commands' defaults
CONFIGS = ROOT / "configs"
DOCS = ROOT / "docs"
DATA = ROOT.parent / "shared" / "data"  # the real data sets, read in place (docs/data.md)

Options = TypeVar("Options")


class Interrupted(KeyboardInterrupt):
    """SIGTERM (or SIGINT) during a command: raised where the work is, so every cleanup on the way out runs."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def raise_interrupted(signum, frame) -> None:
    raise Interrupted(signum)


class OneLineParser(argparse.ArgumentParser):
    """argparse with its errors in one line (``dds simulate: error: ...``) and exit 2, like every other error."""

    def error(self, message: str):
        print(f"{self.prog}: error: {' '.join(message.split())} (see {self.prog} --help)", file=sys.stderr)
        raise SystemExit(EXIT_USAGE)


def check_bounds(args: argparse.Namespace) -> None:
    """Option values every command shares, bounded before any work (a seed of 10^23 or 10^9 frames)."""
    bounds = (
        ("seed", "--seed", 0, MAX_SEED),
        ("frames", "--frames", 1, MAX_FRAMES),
        ("tile", "--tile", 4, MAX_TILE_PX),
    )
    for dest, flag, lo, hi in bounds:
        value = getattr(args, dest, None)
        if isinstance(value, int) and not lo <= value <= hi:
            raise DDSError(f"{flag}: must be in {lo}..{hi}, got {value}")


def error_line(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.strerror:
        where = exc.filename if exc.filename is not None else "a file"
        return f"{where}: {exc.strerror}"
    if isinstance(exc, UnicodeError):
        return f"a file is not UTF-8 text ({exc})"
    if isinstance(exc, MemoryError | OverflowError | RecursionError):
        return f"a value is too large to work with ({type(exc).__name__}: {exc})"
    return str(exc)


def options(cls: type[Options], args: argparse.Namespace, **given: Any) -> Options:
    """``cls`` (a library's frozen options dataclass) from the parsed options of the same names, ``given`` first.
    An option the parser does not define keeps the dataclass's default."""
    values = {f.name: getattr(args, f.name) for f in dataclasses.fields(cls) if hasattr(args, f.name)}
    return cls(**{**values, **given})
