"""``sim.kernel_abi``: the Python table of the kernels' C entries against the C sources' own declarations, and the
named call refusing a wrong name before anything reaches C.

The declarations are read from ``csrc/*.cpp`` by a small parser written here (macro bodies expanded for each of
their instantiations), not from the table: the names, order and kinds must agree entry by entry.
"""

from __future__ import annotations

import re

import pytest
import torch

from dds_model.sim import kernel_abi, matching_kernels

DECL = re.compile(r'extern\s+"C"\s+int\s+([\w#]+)\s*\(([^)]*)\)\s*\{')


def _kind(param: str) -> tuple[str, str]:
    """``"const void *ir"`` -> ``("ir", "ptr")``; ``"int64_t batch"`` -> ``("batch", "int64_t")``."""
    words = param.replace("*", " * ").split()
    name = words[-1]
    return name, kernel_abi.PTR if "*" in words else words[-2]


def c_declarations() -> dict[str, tuple[tuple[str, str], ...]]:
    """Every ``extern "C"`` entry of the sources: name -> ((parameter, kind), ...)."""
    out: dict[str, tuple[tuple[str, str], ...]] = {}
    for src in matching_kernels.SOURCES:
        text = src.read_text().replace("\\\n", " ")
        macros: dict[str, tuple[str, str]] = {}  # macro -> (its first parameter, body)
        plain = []
        for line in text.splitlines():
            m = re.match(r"\s*#define\s+(\w+)\((\w+)\s*,\s*\w+\)(.*)", line)
            if m:
                macros[m.group(1)] = (m.group(2), m.group(3))
            else:
                plain.append(line)
        bodies = ["\n".join(plain)]
        for macro, (param, body) in macros.items():
            for arg in re.findall(rf"^\s*{macro}\((\w+)\s*,\s*\w+\)\s*$", "\n".join(plain), flags=re.M):
                bodies.append(re.sub(rf"\b{param}\b", arg, body))
        for body in bodies:
            for name, params in DECL.findall(body):
                out[name.replace("##", "")] = tuple(_kind(p) for p in params.split(","))
    return out


def test_every_entry_of_the_table_is_declared_so_in_c():
    declared = c_declarations()
    expected = {}
    for template, params in kernel_abi.SIGNATURES.values():
        for suffix in kernel_abi.DTYPE_SUFFIX.values():
            expected[template.format(t=suffix)] = params
    assert set(expected) == set(declared), sorted(set(expected) ^ set(declared))
    for name, params in expected.items():
        assert declared[name] == params, (name, declared[name], params)


def test_the_parser_reads_what_the_sources_hold():
    """The parser finds every entry (float32 and float64 of nine families) with its full parameter list."""
    declared = c_declarations()
    assert len(declared) == 18
    assert declared["dds_window_means_f64"] == (("x", "ptr"), ("out", "ptr"), ("n", "int64_t"), ("h", "int64_t"),
                                                ("w", "int64_t"), ("size", "int64_t"), ("threads", "int"))  # fmt: skip
    assert declared["dds_slant_pass_f32"][-2:] == (("consts", "ptr"), ("threads", "int"))


def test_a_named_call_runs_the_kernel_and_refuses_a_wrong_name():
    x = torch.arange(2 * 5 * 7, dtype=torch.float64).reshape(2, 5, 7)
    out = torch.empty_like(x)
    window_means = kernel_abi.entry(matching_kernels.load_kernel(), "window_means", torch.float64)
    assert window_means(x=x, out=out, n=2, h=5, w=7, size=1, threads=1) == 0
    assert torch.equal(out, x)  # a 1 x 1 window: the image itself
    with pytest.raises(TypeError, match=r"missing \['threads'\], unexpected \['thread'\]"):
        window_means(x=x, out=out, n=2, h=5, w=7, size=1, thread=1)
    with pytest.raises(TypeError, match=r"missing \['size'\]"):
        window_means(x=x, out=out, n=2, h=5, w=7, threads=1)
