"""What every ``dds`` subcommand shares: the one-line parser, the bounds of shared options, the error line, the
default data paths (the package's own data and presets, ``dds_model.resources``), a sensor option that takes a
preset's name, and turning parsed options into a library's options object.

Nothing here imports torch, nor does any subcommand module at the top: ``dds --help`` and ``dds SUB --help`` build
every parser without it (the work's imports are inside each ``run``; tests/cli/test_help.py checks it)."""

from __future__ import annotations

import argparse
import dataclasses
import signal
import sys
from pathlib import Path
from typing import Any, TypeVar

from dds_model import resources
from dds_model.base.errors import DDSError

EXIT_USAGE = 2
MAX_SEED = 2**63 - 1  # torch and numpy generators take 64-bit seeds
MAX_FRAMES = 100_000  # dds simulate --frames
MAX_TILE_PX = 4096  # dds diagnose --tile: no image is larger (config.MAX_IMAGE_SIDE_PX)
# What a failure can be besides a DDSError, in a command whose inputs were all checked: the file system (a folder made
# read-only or removed meanwhile, a full disk), undecodable text, a value no float or allocation holds.
EXPECTED_ERRORS = (OSError, UnicodeError, OverflowError, RecursionError, MemoryError)

ROOT = Path(__file__).resolve().parents[2]  # in a checkout, the repository (docs/: where dds bench puts its plot)
DOCS = ROOT / "docs"
# The presets (configs/sensors, configs/scenes) and the real data sets, as shipped in the package: the same files in a
# checkout and in an installed wheel (docs/data.md).
CONFIGS = resources.path(resources.PRESETS)
KINECT_PRESET = CONFIGS / "sensors" / "kinect_v1.yaml"
TABLETOP_SCENE = CONFIGS / "scenes" / "tabletop.yaml"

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


def sensor_file(value: str) -> str:
    """An argparse ``type`` for ``--sensor``: a sensor file, or the name of a shipped preset (``kinect_v1``,
    ``kinect_v1_paper``, ``matterport_pro2``) when no file of that name exists."""
    if value in resources.SENSOR_PRESETS and not Path(value).exists():
        return str(resources.sensor_preset(value))
    return value


SENSOR_HELP = f"sensor file, or a preset's name ({', '.join(resources.SENSOR_PRESETS)})"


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
