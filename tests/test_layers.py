"""The dependency rule (docs/architecture.md), checked from the source's import statements.

Every module belongs to one layer; an import (at module level or inside a function) may go to the module's own layer
or a lower one, never up; modules do not import each other in a circle; nothing is imported by string; the library
never imports ``tests`` or ``examples``.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("dds_model", "dds_node", "export")

# Lowest first. A module's layer is that of the longest prefix listed here.
LAYERS = (
    ("dds_model.base", "dds_model.resources"),  # resources: the package's data files, imports nothing
    ("dds_model.config",),
    ("dds_model.sim", "dds_model"),  # dds_model/__init__ re-exports config and the pipeline (lazily)
    ("dds_model.data",),
    ("dds_model.train", "dds_model.inverse", "dds_model.diagnosis", "export"),
    ("dds_node", "dds_model.dataset"),
    ("dds_model.studies",),
    ("dds_model.cli",),
)


def layer_of(module: str) -> int:
    best, rank = "", None
    for i, prefixes in enumerate(LAYERS):
        for prefix in prefixes:
            if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > len(best):
                best, rank = prefix, i
    if rank is None:
        raise AssertionError(f"{module}: in no layer of tests/test_layers.py")
    return rank


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def project_modules() -> dict[str, Path]:
    return {module_name(p): p for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))}


def imports_of(path: Path, module: str, known: dict[str, Path]) -> list[tuple[int, str]]:
    """(line, imported project module) for every import statement in the file, relative ones resolved."""
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(parts + ([node.module] if node.module else []))
            for a in node.names:  # `from pkg import submodule` imports the submodule
                sub = f"{base}.{a.name}"
                out.append((node.lineno, sub if sub in known else base))
    return [(line, m) for line, m in out if m.split(".")[0] in PACKAGES + ("tests", "examples")]


MODULES = project_modules()


@pytest.mark.parametrize("module", sorted(MODULES))
def test_imports_go_down_the_layers(module):
    path = MODULES[module]
    mine = layer_of(module)
    for line, target in imports_of(path, module, MODULES):
        assert target.split(".")[0] not in ("tests", "examples"), f"{path}:{line}: the library imports {target}"
        assert layer_of(target) <= mine, (
            f"{path}:{line}: {module} (layer {mine}) imports {target} (layer {layer_of(target)}), an upper layer"
        )


def test_no_module_imports_itself_in_a_circle():
    graph = {m: {t for _, t in imports_of(p, m, MODULES) if t in MODULES and t != m} for m, p in MODULES.items()}
    # A package's __init__ importing its own submodules (re-exports) is not a circle unless they import it back.
    seen, stack, cycles = {}, [], []

    def visit(m):
        seen[m] = "open"
        stack.append(m)
        for t in sorted(graph[m]):
            if seen.get(t) == "open":
                cycles.append(" -> ".join(stack[stack.index(t) :] + [t]))
            elif t not in seen:
                visit(t)
        stack.pop()
        seen[m] = "done"

    for m in sorted(graph):
        if m not in seen:
            visit(m)
    assert not cycles, "import cycles: " + "; ".join(cycles)


def test_nothing_is_imported_by_string():
    for path in MODULES.values():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Call):
                f = node.func
                name = f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", "")
                assert name not in ("import_module", "__import__"), f"{path}:{node.lineno}: import by string"


def test_the_rule_catches_an_upward_import(tmp_path):
    # The checker itself can fail: a config module importing the simulator is an upward import.
    fake = tmp_path / "dds_model" / "config" / "bad.py"
    fake.parent.mkdir(parents=True)
    fake.write_text("from dds_model.sim.pipeline import DDSPipeline\n")
    found = [t for _, t in imports_of(fake, "dds_model.config.bad", MODULES)]
    assert found == ["dds_model.sim.pipeline"] and layer_of(found[0]) > layer_of("dds_model.config.bad")
