"""Checked reading of one YAML mapping of a launch file: every error names the file and the dotted field, and keys that
were never read are rejected by name (the same rules as the sensor and scene files, docs/formats.md)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from dds_model.base.errors import ConfigError, brief
from dds_model.config import schema

REQUIRED = ...  # marks a field without a default (the schema reader's marker)


class Fields(schema.Fields):
    """The sensor and scene files' reader (``dds_model.config.schema.Fields``, the same number rules) with the launch
    file's rules: a null value counts as absent, nested mappings are optional unless asked for, and paths are relative
    to the launch file.

    Args:
        data: the mapping as YAML gave it.
        source: the file, for messages.
        prefix: dotted path of this mapping in the file ("" at the top).
    """

    def __init__(self, data: Any, source: Path | str, prefix: str = ""):
        if not isinstance(data, dict):
            raise ConfigError(source, prefix or "(top level)", f"expected a mapping, got {brief(data)}")
        super().__init__(data, str(source), prefix)

    def raw(self, key: str, default: Any = REQUIRED, *, required: bool = True) -> Any:
        self.used.add(key)
        if key not in self.data or self.data[key] is None:
            if default is REQUIRED:
                raise self.error(key, "missing required field")
            return default
        return self.data[key]

    def path_value(self, key: str, base_dir: Path, default: Any = REQUIRED, *, must_exist: str | None = None) -> Any:
        """A path relative to ``base_dir`` (the launch file's folder), resolved; checked to exist as "file" or "dir"."""
        rel = self.string(key, default)
        if rel is default and default is not REQUIRED:
            return rel
        return self.resolve(key, rel, base_dir, must_exist=must_exist)

    def resolve(self, key: str, rel: str, base_dir: Path, *, must_exist: str | None = None) -> Path:
        """``rel`` (the string read at ``key``) relative to ``base_dir``, resolved; checked as for ``path_value``."""
        try:
            p = Path(rel).expanduser()
            p = (p if p.is_absolute() else base_dir / p).resolve()
            if must_exist == "file" and not p.is_file():
                raise self.error(key, f"file not found: {p}")
            if must_exist == "dir" and not p.is_dir():
                raise self.error(key, f"folder not found: {p}")
        except (OSError, RuntimeError) as exc:  # a name too long, a symlink loop, a user ~name that does not exist
            raise self.error(
                key, f"not a usable path: {brief(rel)} ({type(exc).__name__}: {getattr(exc, 'strerror', None) or exc})"
            ) from None
        return p

    def sub(self, key: str, *, required: bool = False) -> Fields | None:
        """The nested mapping at ``key`` (None when absent and not required)."""
        v = self.raw(key, REQUIRED if required else None)
        return None if v is None else Fields(v, self.source, self.path(key))
