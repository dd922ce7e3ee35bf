"""Typed errors. User-facing ones name the file and the field so the CLI can print them in one line."""

from __future__ import annotations

import reprlib
from pathlib import Path
from typing import Any

BRIEF_CHARS = 40  # the most of a value an error message quotes

_REPR = reprlib.Repr()
_REPR.maxlevel = 3
_REPR.maxdict = _REPR.maxlist = _REPR.maxtuple = _REPR.maxset = 6
_REPR.maxstring = _REPR.maxlong = _REPR.maxother = BRIEF_CHARS


def brief(value: Any, limit: int = BRIEF_CHARS) -> str:
    """The repr of a value for an error message, cut to ``limit`` characters (ending in "..." when cut).

    Built with reprlib, which looks at a few items and levels only, so a huge value (a long string, a YAML alias
    expanded a billion times over) costs no more time or memory than a small one.
    """
    text = _REPR.repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


class DDSError(Exception):
    """Base of every error DDS raises on purpose (the CLI prints these in one line and exits 2)."""


class ConfigError(DDSError, ValueError):
    """A sensor, scene, launch file or capture folder is invalid.

    Args:
        source: the file (or folder) the bad value came from.
        field: dotted path of the offending field, e.g. ``objects[1].size``; empty when the whole file is at fault.
        message: what is wrong and, where there is a closed set, the allowed values.
    """

    def __init__(self, source: str | Path, field: str, message: str):
        self.source = str(source)
        self.field = field
        self.message = message
        where = f"{self.source}: {field}" if field else self.source
        super().__init__(f"{where}: {message}")

    def __reduce__(self):
        # Rebuilt from its three parts (the default passes the one formatted line): a Ray worker's error reaches the
        # driver as itself, not as an UnserializableException.
        return type(self), (self.source, self.field, self.message)


class ShapeError(DDSError, ValueError):
    """A tensor handed to a public entry point has the wrong shape or dtype."""


def check_image(name: str, x, *, channels: int | None = 1, dtype=None) -> None:
    """Raise ShapeError unless ``x`` is a (B, C, H, W) tensor with the given channel count and dtype.

    Args:
        name: argument name, for the message.
        x: the tensor.
        channels: required C, or None for any.
        dtype: required torch dtype, or None for any floating dtype.
    """
    import torch

    if not isinstance(x, torch.Tensor):
        raise ShapeError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    if x.dim() != 4:
        raise ShapeError(f"{name}: expected shape (B, C, H, W), got {tuple(x.shape)}")
    if channels is not None and x.shape[1] != channels:
        raise ShapeError(f"{name}: expected {channels} channel(s), got shape {tuple(x.shape)}")
    if dtype is not None and x.dtype != dtype:
        raise ShapeError(f"{name}: expected dtype {dtype}, got {x.dtype}")
    if dtype is None and not x.is_floating_point():
        raise ShapeError(f"{name}: expected a floating dtype, got {x.dtype}")
