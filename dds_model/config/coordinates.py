"""The coordinates a fitted parameter is moved in (``dds train``'s Adam and ``dds diagnose``'s extension fits).

Adam's step is about its learning rate in whatever coordinate it sees, whatever the gradient's size, so each
parameter is optimised in a coordinate where a step of 0.01 means something:

- ``log``: c = log(value): keeps a positive parameter positive, and a step is a relative change (eta_c = 1.5e6
  moves by the same share as beta = 15);
- ``linear``: c = value / unit: a step of 1 is ``unit`` of the value (xi in steps of 10 mm).

One implementation for plain floats and torch tensors alike (a tensor brings its own ``log`` and ``exp``), so the
config layer stays free of torch.
"""

from __future__ import annotations

import math
from typing import Any

LOG, LINEAR = "log", "linear"
COORDINATES = (LOG, LINEAR)


def _is_number(x: Any) -> bool:
    return isinstance(x, int | float)


def to_coordinate(kind: str, unit: float, value: Any) -> Any:
    """value -> coordinate (a float for a float, a tensor for a tensor). ``log`` needs value > 0."""
    if kind == LOG:
        return math.log(value) if _is_number(value) else value.log()
    return value / unit


def from_coordinate(kind: str, unit: float, coordinate: Any) -> Any:
    """coordinate -> value, the inverse of ``to_coordinate``."""
    if kind == LOG:
        return math.exp(coordinate) if _is_number(coordinate) else coordinate.exp()
    return coordinate * unit


def slope(kind: str, unit: float, value: Any) -> Any:
    """d value / d coordinate at ``value`` (the chain rule from a value's gradient to its coordinate's)."""
    return value if kind == LOG else unit
