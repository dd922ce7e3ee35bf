"""The C boundary of the kernels (``csrc/``): every entry's parameters by name and type, in its C declaration's order.

``matching_kernels`` calls an entry with keyword arguments named as in C (``entry(so, "window_means", dtype)(x=...,
out=..., n=..., h=..., w=..., size=..., threads=...)``): a missing, extra or misspelt name raises ``TypeError``
before the call, and each value is converted to the C type the table gives (a tensor to its data pointer). The table
is checked against the sources' ``extern "C"`` declarations (tests/sim/test_kernel_abi.py): the same names, in the
same order, of the same kinds (pointer, int64_t, double, int).
"""

from __future__ import annotations

import ctypes
from dataclasses import dataclass

import torch

PTR, I64, F64, INT = "ptr", "int64_t", "double", "int"
CTYPES = {PTR: ctypes.c_void_p, I64: ctypes.c_int64, F64: ctypes.c_double, INT: ctypes.c_int}
DTYPE_SUFFIX = {torch.float32: "f32", torch.float64: "f64"}


def _params(spec: str) -> tuple[tuple[str, str], ...]:
    """``"ptr a b; int64_t n"`` -> ``(("a", "ptr"), ("b", "ptr"), ("n", "int64_t"))``."""
    out = []
    for group in spec.split(";"):
        kind, *names = group.split()
        out += [(name, kind) for name in names]
    return tuple(out)


_SIZES = "int64_t batch h w n_sub ref_w first_col n_d block; double eps inv_area beta locate_beta gauss; int threads"
_SLANTED = "int64_t n batch h width length block n_sub pad n_cand; double d_min eps"
# family -> (the C name, {t}: the dtype's suffix; the parameters). Pointer parameters take a tensor (its data), None
# (NULL) or a ctypes array.
SIGNATURES: dict[str, tuple[str, tuple[tuple[str, str], ...]]] = {
    "soft_match": ("dds_soft_match_{t}", _params(f"ptr ir refp mo vo cand span disp peak; {_SIZES}")),
    "soft_match_prepared": ("dds_soft_match_{t}_prepared", _params(
        f"ptr irp mc vc refp mo vo cand span disp peak; {_SIZES}")),
    "soft_match_backward": ("dds_soft_match_backward_{t}", _params(
        f"ptr irp refp mc vc mo vo cand span g_disp g_peak g_irp g_refp g_mc g_vc g_mo g_vo g_beta; {_SIZES}")),
    "window_means": ("dds_window_means_{t}", _params("ptr x out; int64_t n h w size; int threads")),
    "local_plane": ("dds_local_plane_{t}", _params("ptr d m out; int64_t batch h w size lag; int centre threads")),
    "slant_pass": ("dds_slant_pass_{t}", _params(
        "ptr ir fine gx gy dc filled spread before valid disp peak; int64_t batch h width length block n_sub pad "
        "n_cand; ptr consts; int threads")),
    "slanted_costs": ("dds_slanted_costs_{t}", _params(
        f"ptr ir fine bs ys xs dc gx gy; {_SLANTED}; ptr cost inside; int threads")),
    "shade": ("dds_shade_{t}", _params(
        "ptr points normals hit refl occ_z pattern intensity shadow depth; int64_t n he we; "
        "double focal_e baseline eta_c xi tau ambient unit; int threads")),
    "slanted_costs_backward": ("dds_slanted_costs_backward_{t}", _params(
        f"ptr ir fine bs ys xs dc gx gy g_cost; {_SLANTED}; ptr g_ir g_fine g_dc g_gx g_gy; int threads")),
}  # fmt: skip


def declare(so: ctypes.CDLL) -> None:
    """Set every entry's ``restype`` (int: 0 or an error code) and ``argtypes`` from SIGNATURES."""
    for template, params in SIGNATURES.values():
        for suffix in DTYPE_SUFFIX.values():
            fn = getattr(so, template.format(t=suffix))
            fn.restype = ctypes.c_int
            fn.argtypes = [CTYPES[kind] for _, kind in params]


@dataclass(frozen=True)
class Entry:
    """One C entry called by its parameters' names (``SIGNATURES``); returns the C function's int."""

    name: str
    params: tuple[tuple[str, str], ...]
    fn: object

    def __call__(self, **args) -> int:
        names = [n for n, _ in self.params]
        if set(args) != set(names):
            missing, extra = sorted(set(names) - set(args)), sorted(set(args) - set(names))
            raise TypeError(f"{self.name}: missing {missing}, unexpected {extra}")
        return self.fn(*(_c_value(args[n], kind) for n, kind in self.params))


def entry(so: ctypes.CDLL, family: str, dtype: torch.dtype) -> Entry:
    """The entry of ``family`` (a key of SIGNATURES) for tensors of ``dtype`` (float32 or float64)."""
    template, params = SIGNATURES[family]
    name = template.format(t=DTYPE_SUFFIX[dtype])
    return Entry(name, params, getattr(so, name))


def _c_value(value, kind: str):
    if kind == PTR:
        return value.data_ptr() if isinstance(value, torch.Tensor) else value
    return float(value) if kind == F64 else int(value)
