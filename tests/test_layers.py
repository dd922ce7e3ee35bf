"""The dependency rule (docs/architecture.md), checked from the source's import statements.

Every module belongs to one layer; an import (at module level or inside a function) may go to the module's own layer
or a lower one, never up; modules do not import each other in a circle; nothing is imported by string; the library
never imports ``tests`` or ``examples``. Inside ``dds_node`` the client (``dds_node.client``, pyrealsense2's API) and
the server (the node) are two programs: the client reaches nothing of the server, directly or through any chain of
imports, and what they share (``dds_node.wire``) reaches neither.
"""

from __future__ import annotations

import ast
import tomllib
from collections.abc import Callable
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("dds_model", "dds_node", "dds_export")
FOLDERS = {"dds_export": "export"}  # import package -> its folder where they differ (pyproject's package-dir)

# Lowest first. A module's layer is that of the longest prefix listed here.
LAYERS = (
    ("dds_model.base", "dds_model.resources"),  # resources: the package's data files, imports nothing
    ("dds_model.config",),
    ("dds_model.sim", "dds_model"),  # dds_model/__init__ re-exports config and the pipeline (lazily)
    ("dds_model.data",),
    ("dds_model.train", "dds_model.inverse", "dds_model.diagnosis", "dds_export"),
    ("dds_node", "dds_model.dataset", "dds_model.train.unpaired"),  # unpaired: renders with the dataset's views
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
    parts[0] = {folder: pkg for pkg, folder in FOLDERS.items()}.get(parts[0], parts[0])
    return ".".join(parts)


def project_modules() -> dict[str, Path]:
    return {module_name(p): p for pkg in PACKAGES for p in sorted((ROOT / FOLDERS.get(pkg, pkg)).rglob("*.py"))}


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


# --------------------------------------------------------------------------- dds_node: the client apart from the server
CLIENT = "dds_node.client"
SHARED = ("dds_node", "dds_node.wire")  # the package's __init__ (the extra's check) and what both ends agree on


def is_client(module: str) -> bool:
    return module == CLIENT or module.startswith(CLIENT + ".")


def is_server(module: str) -> bool:
    return module.startswith("dds_node.") and module not in SHARED and not is_client(module)


def project_imports(module: str) -> set[str]:
    """The project modules one module's import statements load: each target and the packages above it (importing
    ``a.b.c`` runs ``a`` and ``a.b`` first)."""
    out = set()
    for _, target in imports_of(MODULES[module], module, MODULES):
        parts = target.split(".")
        out |= {m for i in range(1, len(parts) + 1) if (m := ".".join(parts[:i])) in MODULES}
    return out


def reached(start: str, imports: Callable[[str], set[str]] = project_imports) -> dict[str, list[str]]:
    """Every module ``start`` loads, directly or through others, with the chain of imports that reaches it."""
    chains, todo = {start: [start]}, [start]
    while todo:
        m = todo.pop()
        for t in sorted(imports(m)):
            if t not in chains:
                chains[t] = chains[m] + [t]
                todo.append(t)
    return chains


def test_the_client_imports_nothing_of_the_server():
    client = [m for m in MODULES if is_client(m)]
    assert "dds_node.client.rs_pipeline" in client and "dds_node.client.frames" in client  # the check sees them
    bad = [" -> ".join(c) for m in client for t, c in reached(m).items() if is_server(t)]
    assert not bad, "the client reaches the server: " + "; ".join(bad)


def test_what_the_client_and_the_server_share_imports_neither():
    bad = [" -> ".join(c) for t, c in reached("dds_node.wire").items() if is_server(t) or is_client(t)]
    assert not bad, "dds_node.wire reaches a side: " + "; ".join(bad)


def test_the_client_check_catches_a_server_import_through_a_chain(tmp_path):
    # A client module importing the CLI's node command reaches the node (dds_model.cli.node -> dds_node.node) although
    # it names no server module itself.
    fake = tmp_path / "dds_node" / "client" / "bad.py"
    fake.parent.mkdir(parents=True)
    fake.write_text("from dds_node.client import frames\nfrom dds_model.cli.node import run\n")
    direct = {t for _, t in imports_of(fake, "dds_node.client.bad", MODULES)}
    assert not any(is_server(t) for t in direct)

    def imports(m):
        return direct if m == "dds_node.client.bad" else project_imports(m)

    chains = reached("dds_node.client.bad", imports)
    assert "dds_node.node" in chains and chains["dds_node.node"][-2:] == ["dds_model.cli.node", "dds_node.node"]


# The frame's stages (DDSPipeline, sim/pipeline.py): their order is written once, in that module.
STAGES = ("capture_stage", "sense_stage", "match_stage", "depth_stage", "post_stage")
# Where a function may still call two of them: the stage timer times each stage alone (a measurement, not a second
# order). The diagnosis's cached simulation is ``DDSPipeline.run(..., cache=)``.
STAGE_CALLERS_ALLOWED = {"dds_model.studies.stage_times"}


def stage_sequences(path: Path) -> list[tuple[int, str, list[str]]]:
    """(line, function, the stages it calls) for every function of the file that calls two or more of them."""
    out = []
    for fn in ast.walk(ast.parse(path.read_text(), str(path))):
        if not isinstance(fn, ast.FunctionDef | ast.AsyncFunctionDef):
            continue
        called = {
            n.func.attr
            for n in ast.walk(fn)
            if isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute) and n.func.attr in STAGES
        }
        if len(called) >= 2:
            out.append((fn.lineno, fn.name, sorted(called, key=STAGES.index)))
    return out


def test_no_module_but_the_pipeline_calls_two_stages_in_sequence():
    found = [
        f"{m}:{line} {name} calls {', '.join(stages)}"
        for m, path in MODULES.items()
        if m != "dds_model.sim.pipeline" and m not in STAGE_CALLERS_ALLOWED
        for line, name, stages in stage_sequences(path)
    ]
    assert not found, "the stage order belongs in sim/pipeline.py:\n" + "\n".join(found)


def test_the_stage_check_catches_a_second_order(tmp_path):
    (tmp_path / "m.py").write_text("def frame(p, c):\n    return p.depth_stage(p.match_stage(c))\n")
    assert stage_sequences(tmp_path / "m.py") == [(1, "frame", ["match_stage", "depth_stage"])]
    assert all(stage_sequences(MODULES[m]) for m in STAGE_CALLERS_ALLOWED)  # the allowance is still needed


def test_the_install_lists_every_package_under_its_import_name():
    """pyproject.toml names every package (a folder with ``__init__.py``: a wheel holds only those listed) and maps
    the ONNX export's folder to ``dds_export``; nothing imports the folder's name, which only the source tree's root
    on sys.path would resolve (an installed ``export`` would be anyone's)."""
    setup = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    folders = {m for m, p in MODULES.items() if p.name == "__init__.py"}
    assert set(setup["packages"]) == folders
    assert setup["package-dir"] == FOLDERS
    found = []
    for path in sorted(
        p for d in (*FOLDERS.values(), *PACKAGES, "tests", "examples") for p in (ROOT / d).rglob("*.py")
    ):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
            names += [node.module] if isinstance(node, ast.ImportFrom) and node.module and not node.level else []
            found += [
                f"{path.relative_to(ROOT)}:{node.lineno} {n}" for n in names if n.split(".")[0] in FOLDERS.values()
            ]
    assert not found, "import the installed name (dds_export):\n" + "\n".join(found)
