"""The one reader of the YAML files people write by hand (sensor, scene and launch files), bounded before anything
reads the document.

A 332-byte file of nested aliases (the "billion laughs") composes into a few dozen nodes that stand for a billion; any
code that walks or prints the value (an error message's repr) then takes gigabytes. So the file is read only if it
is at most ``MAX_BYTES`` long and UTF-8, and composed with a ``yaml.SafeLoader`` that counts every node as often as
aliases repeat it (without expanding anything) and stops at ``MAX_NODES`` of them or ``MAX_DEPTH`` levels of nesting
(so a deeply nested file is an error, not a RecursionError); a key given twice in one mapping is an error too (the
last would win, silently). Every failure is a ConfigError naming the file.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import yaml
from yaml.composer import ComposerError
from yaml.constructor import ConstructorError

from dds_model.base.errors import ConfigError, brief

MAX_BYTES = 1 << 20  # the presets are a few kB
MAX_DEPTH = 64  # nesting levels of collections; the schemas use 4
MAX_NODES = 100_000  # nodes of the document with every alias expanded


class LimitError(ComposerError):
    """The document is over one of the bounds (a YAML error with its line, like the parser's own)."""


class BoundedLoader(yaml.SafeLoader):
    """yaml.SafeLoader with the bounds above, which also reads 1.5e6 (no dot, no exponent sign) as a float, as YAML
    1.2 and people do."""

    def __init__(self, stream: str):
        super().__init__(stream)
        self._open: list[int] = []  # expanded size so far of each collection being composed, outermost first
        self._anchored: dict[int, int] = {}  # id(anchored node) -> its expanded size, once composed

    def compose_node(self, parent, index):
        event = self.peek_event()
        if isinstance(event, yaml.AliasEvent):
            node = super().compose_node(parent, index)
            size = self._anchored.get(id(node))
            if size is None:
                raise LimitError(None, None, f"alias *{event.anchor} is inside its own anchor", event.start_mark)
        else:
            if len(self._open) >= MAX_DEPTH:
                raise LimitError(None, None, f"nested more than {MAX_DEPTH} levels deep", event.start_mark)
            self._open.append(1)
            node = super().compose_node(parent, index)
            size = self._open.pop()
            if event.anchor is not None:
                self._anchored[id(node)] = size
        if self._open:
            self._open[-1] += size
        if size > MAX_NODES or (self._open and self._open[-1] > MAX_NODES):
            raise LimitError(
                None, None, f"more than {MAX_NODES} values once its aliases are expanded", event.start_mark
            )
        return node

    def construct_mapping(self, node, deep=False):
        # Two equal keys in one mapping are a mistake (yaml.safe_load keeps the last, silently); a merge ("<<: *a")
        # overriding a merged key is not.
        if isinstance(node, yaml.MappingNode):
            seen: set = set()
            for key_node, _ in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge":
                    continue
                key = self.construct_object(key_node, deep=True)
                try:
                    duplicate = key in seen
                    seen.add(key)
                except TypeError:  # an unhashable key: the base class rejects it
                    continue
                if duplicate:
                    raise ConstructorError(None, None, f"duplicate key {brief(key)}", key_node.start_mark)
        return super().construct_mapping(node, deep)


BoundedLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(
        r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?|[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
        |\.[0-9_]+(?:[eE][-+]?[0-9]+)?|[-+]?\.(?:inf|Inf|INF)|\.(?:nan|NaN|NAN))$""",
        re.X,
    ),
    list("-+0123456789."),
)


def read_yaml(path: str | Path) -> Any:
    """The document of a YAML file, read within the bounds above.

    Raises:
        ConfigError: naming the file (and the line) when it is missing, unreadable, too large, not UTF-8, not YAML,
            nested too deep or expands to too many values.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(path, "", "file not found")
    try:
        with open(path, "rb") as fh:
            data = fh.read(MAX_BYTES + 1)
    except OSError as exc:
        raise ConfigError(path, "", f"cannot be read: {exc.strerror}") from None
    if len(data) > MAX_BYTES:
        raise ConfigError(path, "", f"larger than {MAX_BYTES} bytes (a sensor, scene or launch file is a few kB)")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(path, "", f"not UTF-8 text (byte {exc.start}); save it as UTF-8") from None
    if "\0" in text:
        raise ConfigError(path, "", "holds NUL characters (UTF-16 text?); save it as UTF-8")
    try:
        return yaml.load(text, Loader=BoundedLoader)  # noqa: S506 - a SafeLoader subclass
    except LimitError as exc:
        raise ConfigError(path, f"line {exc.problem_mark.line + 1}", f"rejected: {exc.problem}") from None
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        where = f"line {mark.line + 1}" if mark is not None else "(parse)"
        raise ConfigError(path, where, f"not valid YAML: {_one_line(exc.problem or exc.context)}") from None
    except (yaml.YAMLError, ValueError) as exc:  # ValueError: a timestamp like 2001-02-30, an int of 5000 digits
        raise ConfigError(path, "(parse)", f"not valid YAML: {_one_line(exc)}") from None


def _one_line(message: Any) -> str:
    return " ".join(str(message).split())[:200]
