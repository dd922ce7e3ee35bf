"""The schema machinery of the files people write (sensor, scene and launch files: docs/formats.md, docs/node.md).

A config dataclass field says once what its file key holds: ``number``, ``integer``, ``string``, ``boolean``,
``strings``, ``vector`` and ``section`` return a ``dataclasses.field`` with its default, unit, range or allowed values
and one line of doc. That one description drives reading a file (``read_settings``, through ``Fields``), writing one
(``settings_to_dict``) and the documentation (``key_rows``). Rules across fields (a block size smaller than the
image) stay with the parser of their file, beside the messages they give.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dds_model.base.errors import ConfigError, brief

REQUIRED = ...  # the default of a field the file must give
SETTING = "dds.setting"  # the metadata key of a field's Setting
KINDS = ("number", "integer", "string", "boolean", "vector", "strings", "section")


def finite(x: int | float) -> bool:
    """A finite number that a float holds (an int of 400 digits is not one)."""
    try:
        return math.isfinite(x)
    except OverflowError:
        return False


@dataclass(frozen=True)
class Setting:
    """What one field of a config dataclass holds, as its file gives it."""

    kind: str  # one of KINDS
    doc: str  # one line: what the value means
    unit: str = ""  # "m", "px", ... ("" for unitless)
    key: str = ""  # the file key, dotted inside the dataclass's mapping ("image.width_px"); "" is the field's name
    lo: float | None = None  # numbers: the least value (excluded with lo_open)
    hi: float | None = None  # numbers: the largest value
    lo_open: bool = False
    choices: tuple[str, ...] | None = None  # strings: the allowed values
    length: int = 0  # vectors: the number of entries
    positive: bool = False  # vectors: every entry > 0
    bound: float | None = None  # vectors: the largest magnitude of an entry
    integer: bool = False  # vectors: integer entries
    derive: Callable[[dict[str, Any]], Any] | None = None  # a default computed from the fields read before it
    save_if: Callable[[Any], bool] | None = None  # written only where this holds of the dataclass instance


def _field(kind: str, default: Any, doc: str, **kw) -> Any:
    """A dataclass field carrying its Setting; ``default`` REQUIRED leaves the dataclass field without one."""
    meta = {SETTING: Setting(kind, doc, **kw)}
    if default is REQUIRED:
        return dataclasses.field(metadata=meta)
    if isinstance(default, type):  # a section: its class (a config dataclass, or dict), built empty
        return dataclasses.field(default_factory=default, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def number(doc: str, default: Any = REQUIRED, *, unit="", key="", lo=None, hi=None, lo_open=False, derive=None,
           save_if=None):  # fmt: skip
    """A finite number in [lo, hi] (lo excluded with ``lo_open``), read as a float."""
    return _field("number", default, doc, unit=unit, key=key, lo=lo, hi=hi, lo_open=lo_open, derive=derive,
                  save_if=save_if)  # fmt: skip


def integer(doc: str, default: Any = REQUIRED, *, unit="", key="", lo=None, hi=None, save_if=None):
    """An integer in [lo, hi]."""
    return _field("integer", default, doc, unit=unit, key=key, lo=lo, hi=hi, save_if=save_if)


def string(doc: str, default: Any = REQUIRED, *, choices=None, key="", save_if=None):
    """A string, one of ``choices`` when given."""
    return _field("string", default, doc, key=key, choices=choices, save_if=save_if)


def boolean(doc: str, default: Any = REQUIRED, *, key="", save_if=None):
    """true or false."""
    return _field("boolean", default, doc, key=key, save_if=save_if)


def vector(doc: str, length: int, default: Any = REQUIRED, *, unit="", key="", positive=False, bound=None,
           integer=False, save_if=None):  # fmt: skip
    """A list of ``length`` finite numbers, read as a tuple."""
    return _field("vector", default, doc, unit=unit, key=key, length=length, positive=positive, bound=bound,
                  integer=integer, save_if=save_if)  # fmt: skip


def strings(doc: str, default: Any = REQUIRED, *, key="", save_if=None):
    """A list of strings whose entries its file's parser checks (hosts, names): described here, read there."""
    return _field("strings", default, doc, key=key, save_if=save_if)


def section(doc: str, default: Any, *, save_if=None):
    """A nested mapping: a config dataclass (``default`` is its class) or a mapping its parser reads."""
    return _field("section", default, doc, save_if=save_if)


def settings(cls) -> list[tuple[dataclasses.Field, Setting]]:
    """(field, setting) of every field of ``cls`` that a file gives, in the dataclass's order."""
    return [(f, f.metadata[SETTING]) for f in dataclasses.fields(cls) if SETTING in f.metadata]


def file_key(f: dataclasses.Field, s: Setting) -> str:
    return s.key or f.name


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return REQUIRED


class Fields:
    """Reads one YAML mapping, tracking which keys were used so the rest can be rejected by name (also the launch
    files' reader, ``dds_node.fields``). ``...`` as a default marks a required field."""

    def __init__(self, data: Any, source: Path | str, prefix: str):
        self.source, self.prefix = source, prefix
        if not isinstance(data, dict):
            raise ConfigError(source, prefix or "(top level)", f"expected a mapping, got {type(data).__name__}")
        self.data, self.used = data, set()

    def path(self, key: str) -> str:
        return f"{self.prefix}.{key}" if self.prefix else key

    def error(self, key: str, message: str) -> ConfigError:
        return ConfigError(self.source, self.path(key), message)

    def has(self, key: str) -> bool:
        return key in self.data

    def raw(self, key: str, default: Any = ..., *, required: bool = True) -> Any:
        self.used.add(key)
        if key not in self.data:
            if default is ... and required:
                raise self.error(key, "missing required field")
            return None if default is ... else default
        return self.data[key]

    def number(self, key: str, default: Any = ..., *, lo=None, hi=None, lo_open=False, integer=False) -> Any:
        v = self.raw(key, default)
        if v is default and default is not ...:
            return v
        if isinstance(v, bool) or not isinstance(v, int | float) or (integer and not isinstance(v, int)):
            kind = "an integer" if integer else "a number"
            raise self.error(key, f"expected {kind}, got {brief(v)}")
        if not finite(v):
            raise self.error(key, f"must be finite, got {brief(v)}")
        if lo is not None and (v < lo or (lo_open and v == lo)):
            raise self.error(key, f"must be {'>' if lo_open else '>='} {lo}, got {brief(v)}")
        if hi is not None and v > hi:
            raise self.error(key, f"must be <= {hi}, got {brief(v)}")
        return int(v) if integer else float(v)

    def string(self, key: str, default: Any = ..., choices: tuple[str, ...] | None = None) -> Any:
        v = self.raw(key, default)
        if v is default and default is not ...:
            return v
        if not isinstance(v, str):
            raise self.error(key, f"expected a string, got {brief(v)}")
        if choices is not None and v not in choices:
            raise self.error(key, f"must be one of {', '.join(choices)}; got {brief(v)}")
        return v

    def boolean(self, key: str, default: Any = ...) -> Any:
        v = self.raw(key, default)
        if not isinstance(v, bool):
            raise self.error(key, f"expected true or false, got {brief(v)}")
        return v

    def vector(self, key: str, length: int, default: Any = ..., *, positive=False, bound=None, integer=False) -> Any:
        """A list of ``length`` finite numbers (> 0 with ``positive``; at most ``bound`` in magnitude; integers
        with ``integer``), as a tuple of floats (ints with ``integer``)."""
        v = self.raw(key, default)
        if v is default and default is not ...:
            return v
        kind = int if integer else int | float
        bad = not isinstance(v, list | tuple) or len(v) != length
        bad = bad or any(isinstance(x, bool) or not isinstance(x, kind) or not finite(x) for x in v)
        if bad:
            what = "integers" if integer else "finite numbers"
            raise self.error(key, f"expected a list of {length} {what}, got {brief(v)}")
        if positive and any(x <= 0 for x in v):
            raise self.error(key, f"every entry must be > 0, got {brief(v)}")
        if bound is not None and any(abs(x) > bound for x in v):
            raise self.error(key, f"every entry must be at most {bound:g} in magnitude, got {brief(v)}")
        return tuple(int(x) if integer else float(x) for x in v)

    def sub(self, key: str, *, required: bool = True) -> Fields | None:
        v = self.raw(key, None if not required else ..., required=required)
        if v is None:
            return None
        return type(self)(v, self.source, self.path(key))

    def done(self) -> None:
        unknown = sorted(set(map(str, self.data)) - self.used)
        if unknown:
            raise self.error(unknown[0], f"unknown key (allowed: {', '.join(sorted(self.used))})")

    def setting(self, key: str, s: Setting, default: Any) -> Any:
        """The value at ``key`` as ``s`` describes it (``default`` where absent; REQUIRED: it must be given)."""
        if s.kind in ("number", "integer"):
            return self.number(key, default, lo=s.lo, hi=s.hi, lo_open=s.lo_open, integer=s.kind == "integer")
        if s.kind == "string":
            return self.string(key, default, s.choices)
        if s.kind == "boolean":
            return self.boolean(key, default)
        if s.kind == "vector":
            return self.vector(key, s.length, default, positive=s.positive, bound=s.bound, integer=s.integer)
        raise ValueError(f"{key}: a {s.kind} setting is read by its parser")  # pragma: no cover - schema bug


SectionParser = Callable[[Fields], Any]


def read_settings(cls, f: Fields, parsers: dict[str, SectionParser] | None = None) -> dict[str, Any]:
    """Every field of dataclass ``cls`` from the mapping ``f``, by its Setting; then any key not read is rejected.

    Dotted keys ("image.width_px") are read from their nested mapping, which is required when one of its fields is.
    A section is read by ``parsers[field name]`` or, for a config dataclass, by this same function; an absent
    section is its default.

    Returns:
        field name -> value, for ``cls(**values)`` (after the file's own rules across fields).
    Raises:
        ConfigError: naming the file and the dotted field.
    """
    parsers = parsers or {}
    pairs = settings(cls)
    required_groups = {
        file_key(fl, s).rpartition(".")[0] for fl, s in pairs if _default(fl) is REQUIRED and s.derive is None
    }
    values: dict[str, Any] = {}
    group: tuple[str, Fields] | None = None
    for fl, s in pairs:
        name, _, key = file_key(fl, s).rpartition(".")
        if group is not None and group[0] != name:
            if group[1] is not None:
                group[1].done()
            group = None
        if name and group is None:
            group = (name, f.sub(name, required=name in required_groups))
        target = f if not name else group[1]
        default = s.derive(values) if s.derive is not None else _default(fl)
        if target is None:  # an optional nested mapping that is not there
            values[fl.name] = default
        elif s.kind == "section":
            sub = target.sub(key, required=False)
            parse = parsers.get(fl.name) or (lambda sf, c=fl.default_factory: read_section(c, sf))
            values[fl.name] = default if sub is None else parse(sub)
        else:
            values[fl.name] = target.setting(key, s, default)
    if group is not None and group[1] is not None:
        group[1].done()
    f.done()
    return values


def read_section(cls, f: Fields) -> Any:
    """A config dataclass that has no rules across its fields, read from ``f``."""
    return cls(**read_settings(cls, f))


def settings_to_dict(obj) -> dict[str, Any]:
    """The mapping a file holds for config dataclass ``obj``: ``read_settings``'s inverse."""
    out: dict[str, Any] = {}
    for fl, s in settings(type(obj)):
        if s.save_if is not None and not s.save_if(obj):
            continue
        v = getattr(obj, fl.name)
        if dataclasses.is_dataclass(v):
            v = settings_to_dict(v)
        elif isinstance(v, tuple):
            v = list(v)
        elif isinstance(v, dict):
            v = {k: dict(b) if isinstance(b, dict) else b for k, b in v.items()}
        name, _, key = file_key(fl, s).rpartition(".")
        (out.setdefault(name, {}) if name else out)[key] = v
    return out


def key_rows(cls, prefix: str = "") -> list[tuple[str, str, str, str]]:
    """(file key, default, unit, meaning) of every key of ``cls``'s files, sections expanded, in file order."""
    rows = []
    for fl, s in settings(cls):
        key = f"{prefix}{file_key(fl, s)}"
        if s.kind == "section":
            if dataclasses.is_dataclass(fl.default_factory):
                rows += key_rows(fl.default_factory, key + ".")
            continue  # else a mapping its parser reads: its keys are listed by whoever owns them
        rows.append((key, describe_default(fl, s), s.unit, s.doc + describe_range(s)))
    return rows


def describe_default(fl: dataclasses.Field, s: Setting) -> str:
    if s.derive is not None:
        return "(derived)"
    d = _default(fl)
    if d is REQUIRED:
        return "(required)"
    if isinstance(d, tuple):
        return "[" + ", ".join(f"{x:g}" if isinstance(x, float) else str(x) for x in d) + "]"
    if isinstance(d, bool):
        return str(d).lower()
    if isinstance(d, float):
        return f"{d:g}"
    return "null" if d is None else str(d)


def describe_range(s: Setting) -> str:
    if s.choices is not None:
        return f" (one of {', '.join(s.choices)})"
    parts = []
    if s.lo is not None:
        parts.append(f"{'>' if s.lo_open else '>='} {s.lo:g}")
    if s.hi is not None:
        parts.append(f"<= {s.hi:g}")
    return f" ({', '.join(parts)})" if parts else ""


def setting_of(cls, name: str) -> tuple[str, Setting, Any]:
    """(file key, setting, default) of field ``name`` of ``cls``, for a parser that reads it by hand."""
    fl = next(f for f in dataclasses.fields(cls) if f.name == name)
    s = fl.metadata[SETTING]
    return file_key(fl, s), s, _default(fl)


def read_field(f: Fields, cls, name: str, default: Any = REQUIRED) -> Any:
    """Field ``name`` of ``cls`` from ``f`` by its setting (``default``, where given, replaces the dataclass's)."""
    key, s, own = setting_of(cls, name)
    return f.setting(key.rpartition(".")[2], s, own if default is REQUIRED else default)


def value_at(obj, key: str) -> Any:
    """The value at dotted file key ``key`` of config dataclass ``obj`` ("noise.sigma_n", "extensions.NAME.param").

    Raises:
        KeyError: no such key (or no such block in a mapping section).
    """
    for fl, s in settings(type(obj)):
        k, v = file_key(fl, s), getattr(obj, fl.name)
        if key == k:
            return v
        if s.kind == "section" and key.startswith(k + "."):
            rest = key[len(k) + 1 :]
            if dataclasses.is_dataclass(v):
                return value_at(v, rest)
            block, _, param = rest.partition(".")
            return v[block][param]
    raise KeyError(key)


def with_value(obj, key: str, value: Any) -> Any:
    """A copy of config dataclass ``obj`` with ``value`` at dotted file key ``key`` (everything else kept exactly).

    Raises:
        KeyError: no such key (or no such block in a mapping section).
    """
    for fl, s in settings(type(obj)):
        k, v = file_key(fl, s), getattr(obj, fl.name)
        if key == k:
            return dataclasses.replace(obj, **{fl.name: value})
        if s.kind == "section" and key.startswith(k + "."):
            rest = key[len(k) + 1 :]
            if dataclasses.is_dataclass(v):
                return dataclasses.replace(obj, **{fl.name: with_value(v, rest, value)})
            block, _, param = rest.partition(".")
            if block not in v or param not in v[block]:
                raise KeyError(key)
            return dataclasses.replace(obj, **{fl.name: {**v, block: {**v[block], param: value}}})
    raise KeyError(key)
