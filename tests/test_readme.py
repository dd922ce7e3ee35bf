"""The README stays true: its generated parts match what generates them, and its examples run.

Every fenced ``python``, ``sh`` or ``bash`` block of the README carries a marker on the line before it:
``<!-- example -->`` (run here, in a subprocess, from an empty temporary folder that links ``configs/`` and
``launch/`` of the repository, with ``dds`` on the PATH) or ``<!-- not run: REASON -->`` (installs, ``make test``
itself, a node that runs until stopped, a failure shown on purpose). A block without a marker fails the test, so no
example is left out silently. The examples run at small size (160 x 120 sensors, one or two frames).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from dds_model.config import sensor_key_table
from tests.conftest import ROOT

BEGIN, END = "<!-- sensor-keys:", "<!-- sensor-keys: end -->"
REGENERATE = "python -c 'from dds_model.config import sensor_key_table; print(*sensor_key_table(), sep=chr(10))'"
RUN, NOT_RUN = "<!-- example -->", re.compile(r"<!-- not run: \S.* -->")
FENCE = re.compile(r"^```(\w*)\n(.*?)^```$", re.M | re.S)
CODE = ("python", "sh", "bash")
LINKED = ("configs", "launch")  # what the examples name by relative path, as from a checkout's root
EXAMPLE_TIMEOUT_S = 600


def readme() -> str:
    return (ROOT / "README.md").read_text()


def code_blocks(text: str) -> list[tuple[int, str, str, str]]:
    """(line number, language, marker line, code) of every fenced python / sh / bash block."""
    out = []
    for m in FENCE.finditer(text):
        if m.group(1) not in CODE:
            continue
        before = text[: m.start()].rstrip("\n").rsplit("\n", 1)[-1].strip()
        out.append((text.count("\n", 0, m.start()) + 1, m.group(1), before, m.group(2)))
    return out


def examples() -> list[tuple[int, str, str]]:
    return [(line, lang, code) for line, lang, marker, code in code_blocks(readme()) if marker == RUN]


EXAMPLES = examples()
# Examples that start a node (a fixed loopback port, a frame rate) or a Ray cluster run in `make test`'s serial part
# (tests/conftest.py); the others, compute only, on its two workers.
SERIAL_EXAMPLE = re.compile(r"dds\W+node|render_dataset|render-dataset")


def example_params() -> list:
    marks = lambda code: [pytest.mark.serial] if SERIAL_EXAMPLE.search(code) else []  # noqa: E731
    return [pytest.param(line, lang, code, marks=marks(code), id=f"line{line}-{lang}") for line, lang, code in EXAMPLES]


def test_the_readme_sensor_key_table_is_the_schema_s():
    text = readme()
    start = text.index(BEGIN)
    body = text[text.index("\n", start) + 1 : text.index(END)].strip().splitlines()
    assert body == sensor_key_table(), f"README's sensor key table is out of date; regenerate it with {REGENERATE}"


def test_every_code_block_is_marked_run_or_not_run_with_a_reason():
    blocks = code_blocks(readme())
    unmarked = [line for line, _, marker, _ in blocks if marker != RUN and not NOT_RUN.fullmatch(marker)]
    assert not unmarked, f"README code blocks at lines {unmarked} need {RUN!r} or '<!-- not run: REASON -->'"
    assert sum(marker == RUN for _, _, marker, _ in blocks) >= 8  # the start and one per feature


def test_the_block_parser_sees_markers_and_languages():
    text = "\n".join(
        [
            "a",
            "",
            RUN,
            "```python",
            "print(1)",
            "```",
            "",
            "<!-- not run: slow -->",
            "```sh",
            "make test",
            "```",
            "```yaml",
            "x: 1",
            "```",
            "```sh",
            "ls",
            "```",
            "",
        ]
    )
    got = [(lang, marker, code) for _, lang, marker, code in code_blocks(text)]
    # the last block's line before is the yaml block's closing fence: unmarked
    assert got == [
        ("python", RUN, "print(1)\n"),
        ("sh", "<!-- not run: slow -->", "make test\n"),
        ("sh", "```", "ls\n"),
    ]


@pytest.fixture
def example_folder(tmp_path: Path) -> tuple[Path, dict[str, str]]:
    """An empty working folder with the repository's configs/ and launch/ linked in, and an environment whose PATH
    has a ``dds`` that runs this checkout's CLI with this interpreter."""
    work = tmp_path / "work"
    work.mkdir()
    for name in LINKED:
        (work / name).symlink_to(ROOT / name, target_is_directory=True)
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    dds = bin_dir / "dds"
    dds.write_text(f'#!/bin/sh\nexec "{sys.executable}" -m dds_model.cli "$@"\n')
    dds.chmod(0o755)
    env = dict(os.environ)
    env["PATH"] = f"{bin_dir}{os.pathsep}{env.get('PATH', '')}"
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    return work, env


@pytest.mark.parametrize(("line", "lang", "code"), example_params())
def test_the_readme_example_runs(line, lang, code, example_folder):
    work, env = example_folder
    if lang == "python":
        (work / "example.py").write_text(code)
        cmd = [sys.executable, "example.py"]
    else:
        cmd = ["bash", "-euo", "pipefail", "-c", code]
    r = subprocess.run(cmd, cwd=work, env=env, capture_output=True, text=True, timeout=EXAMPLE_TIMEOUT_S)
    assert r.returncode == 0, f"README example at line {line} ({lang}) failed:\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
