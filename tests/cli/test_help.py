"""``dds --help`` and every ``dds SUB --help`` answer without importing torch (docs/cli.md): the parsers are built
from modules that import the library's heavy parts inside ``run`` only. The defaults the parsers repeat to stay light
are the library's own."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import pytest

from dds_model import resources
from dds_model.cli import build_parser
from dds_model.cli.common import sensor_file
from tests.conftest import ROOT

# Loading any of these is what made a --help take seconds (torch and what imports it), or needs an extra.
HEAVY = ("torch", "mitsuba", "drjit", "open3d", "onnx", "onnxruntime", "cv2", "matplotlib", "zenoh", "ray", "mcap")
COMMANDS = ("simulate", "train", "node", "export", "bench", "noise-study", "stereo-eval", "diagnose", "optimize",
            "render-dataset", "realism", "recover", "bench-node", "bench-dataset")  # fmt: skip

# Runs ``dds ARGS`` in this process (a fresh interpreter) and prints the heavy modules it loaded, as JSON, on stderr.
PROBE = f"""
import json, sys
from dds_model.cli import main
code = main(sys.argv[1:])
print(json.dumps({{"code": code, "loaded": [m for m in {HEAVY!r} if m in sys.modules]}}), file=sys.stderr)
"""


def help_of(*args: str) -> tuple[str, dict]:
    r = subprocess.run([sys.executable, "-c", PROBE, *args], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 0, r.stderr[-2000:]
    return r.stdout, json.loads(r.stderr.strip().splitlines()[-1])


def test_dds_help_lists_every_command_and_loads_no_torch():
    out, probe = help_of("--help")
    assert probe == {"code": 0, "loaded": []}, probe
    for command in COMMANDS:
        assert command in out


@pytest.mark.parametrize("command", COMMANDS)
def test_each_subcommand_help_loads_no_torch(command):
    out, probe = help_of(command, "--help")
    assert probe == {"code": 0, "loaded": []}, probe
    assert f"usage: dds {command}" in out


def test_the_parser_has_exactly_these_commands():
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    assert tuple(sub.choices) == COMMANDS


def test_the_probe_would_see_torch():
    # The check above can fail: the same probe after a real run that imports torch lists it.
    r = subprocess.run([sys.executable, "-c", "import torch\n" + PROBE, "--help"], capture_output=True, text=True,
                       cwd=ROOT, timeout=120)  # fmt: skip
    assert "torch" in json.loads(r.stderr.strip().splitlines()[-1])["loaded"]


def _defaults(command: str) -> dict:
    sub = next(a for a in build_parser()._actions if a.dest == "command").choices[command]
    return {a.dest: a.default for a in sub._actions if a.dest != "help"}


@pytest.mark.parametrize(
    "command, options",
    [
        ("train", "dds_model.train.loop.TrainOptions"),
        ("train", "dds_model.train.unpaired.UnpairedOptions"),
        ("diagnose", "dds_model.diagnosis.diagnose.DiagnoseOptions"),
        ("optimize", "dds_model.inverse.optimize.OptimizeOptions"),
        ("stereo-eval", "dds_model.studies.stereo_eval.StereoEvalOptions"),
        ("export", "dds_export.onnx_export.ExportOptions"),
    ],
)
def test_the_parsers_defaults_are_the_librarys(command, options):
    module, _, name = options.rpartition(".")
    cls = getattr(__import__(module, fromlist=[name]), name)
    given = _defaults(command)
    compared = 0
    for f in dataclasses.fields(cls):
        if f.name in given and f.default is not dataclasses.MISSING:
            value = tuple(given[f.name]) if isinstance(given[f.name], list) else given[f.name]
            assert value == f.default, f"dds {command} --{f.name.replace('_', '-')}: {value!r} != {f.default!r}"
            compared += 1
    assert compared >= 2


def test_the_parsers_choices_are_the_librarys():
    from dds_model.cli import optimize, stereo_eval, train
    from dds_model.inverse.optimize import INITIALS, TASKS
    from dds_model.studies.stereo_eval import PAIRS
    from dds_model.train.fitting import PARAMS

    assert optimize.TASKS == TASKS and stereo_eval.PAIRS == tuple(PAIRS) and train.PARAMS is PARAMS
    assert optimize.INITIALS == INITIALS


def test_a_presets_name_is_its_packaged_file(tmp_path, monkeypatch):
    assert sensor_file("kinect_v1") == str(resources.sensor_preset("kinect_v1"))
    assert resources.sensor_preset("kinect_v1").read_bytes() == (ROOT / "configs/sensors/kinect_v1.yaml").read_bytes()
    assert sensor_file("my.yaml") == "my.yaml"
    monkeypatch.chdir(tmp_path)
    (tmp_path / "kinect_v1").write_text("a file of that name wins")
    assert sensor_file("kinect_v1") == "kinect_v1"
