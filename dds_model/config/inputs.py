"""What a command reads, for ``base.atomic.check_outputs``: a loaded sensor is its file and its pattern image, a
loaded scene its file and its meshes, so that no caller has to remember the files a config names."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from dds_model.config.scene import SceneConfig
from dds_model.config.sensor import SensorConfig


def read_files(*items) -> list[Path]:
    """Every file (or folder) behind ``items``, in order, without repeats.

    Args:
        items: each a ``SensorConfig`` (its file and pattern image), a ``SceneConfig`` (its file and mesh files), a
            path (a file, or a folder read whole such as a capture folder), None or "" (skipped), or an iterable of
            these.
    Returns:
        The paths, as given (``check_outputs`` resolves them through symlinks).
    """
    out: list[Path] = []

    def add(item) -> None:
        if item is None or item == "":
            return
        if isinstance(item, SensorConfig):
            add(item.source)
            add(item.pattern.path)
        elif isinstance(item, SceneConfig):
            add(item.source)
            for o in item.objects:
                add(o.mesh)
                add(o.texture)
        elif isinstance(item, str | Path):
            if Path(item) not in out:
                out.append(Path(item))
        elif isinstance(item, Iterable):
            for i in item:
                add(i)
        else:
            raise TypeError(f"read_files: cannot tell the files of a {type(item).__name__}")

    for item in items:
        add(item)
    return out
