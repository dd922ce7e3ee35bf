"""The examples (examples/README.md) stay runnable: each one's docstring says what it shows and how to run it, and
its ``--help`` answers (its imports and defaults resolve: the packaged data and presets it reads exist)."""

from __future__ import annotations

import ast
import subprocess
import sys

from tests.conftest import ROOT

EXAMPLES = sorted((ROOT / "examples").glob("*.py"))
# Loads every example in one interpreter (torch once) and runs its main(["--help"]).
HELP_ALL = """
import contextlib, io, runpy, sys
for path in sys.argv[1:]:
    main = runpy.run_path(path, run_name="example")["main"]
    out = io.StringIO()
    try:
        with contextlib.redirect_stdout(out):
            main(["--help"])
    except SystemExit as exc:
        assert exc.code == 0, (path, exc.code)
    assert out.getvalue().startswith("usage:"), (path, out.getvalue()[:200])
    print("ok", path)
"""


def test_every_example_is_listed_in_the_examples_readme():
    readme = (ROOT / "examples" / "README.md").read_text()
    assert len(EXAMPLES) == 9 and all(f"`{p.name}" in readme for p in EXAMPLES)


def test_each_example_says_how_to_run_it_and_answers_help():
    for example in EXAMPLES:
        doc = ast.get_docstring(ast.parse(example.read_text()))
        assert doc and f"examples/{example.name}" in doc, f"{example.name}: no docstring with its command line"
    r = subprocess.run([sys.executable, "-c", HELP_ALL, *map(str, EXAMPLES)], capture_output=True, text=True, cwd=ROOT,
                       timeout=300)  # fmt: skip
    assert r.returncode == 0 and r.stdout.count("ok ") == len(EXAMPLES), r.stderr[-2000:]
