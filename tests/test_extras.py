"""The core without the optional groups (pyproject's extras): a command that needs a missing group says which in one
line and exits 2 (``dds_model.base.extras``); the core commands run without them.

A group is made missing by a meta-path finder that refuses its modules in a fresh interpreter (as if they were not
installed): ``import zenoh`` and ``importlib.util.find_spec("zenoh")`` both fail there.
"""

from __future__ import annotations

import subprocess
import sys

import pytest

from dds_model.base.extras import EXTRAS
from tests.conftest import ROOT

BLOCKER = """
import sys
BLOCKED = set(sys.argv[1].split(","))

class Blocker:
    @staticmethod
    def find_spec(name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return None

sys.meta_path.insert(0, Blocker)
del sys.argv[1]
"""
RUN_DDS = BLOCKER + "from dds_model.cli import main\nsys.exit(main(sys.argv[1:]))\n"
NODE_AND_DATASET = ",".join(EXTRAS["node"] + EXTRAS["dataset"])


def dds_without(blocked: str, *args, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", RUN_DDS, blocked, *args], capture_output=True, text=True, cwd=ROOT,
                          timeout=timeout)  # fmt: skip


def refusal(r: subprocess.CompletedProcess, extra: str) -> str:
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert f"[{extra}]" in lines[0] and f"pip install 'dds[{extra}]'" in lines[0], lines[0]
    return lines[0]


@pytest.mark.parametrize(
    "args, extra",
    [
        (("node", "--launch", "launch/kinect_v1_demo.yaml"), "node"),
        (("recover", "a.mcap", "b.mcap"), "node"),
        (("bench-node", "--seconds", "1"), "node"),
        (
            ("render-dataset", "--sensor", "kinect_v1", "--scenes", "configs/scenes", "--views", "1", "--out", "X"),
            "dataset",
        ),  # fmt: skip
        (
            ("bench-dataset", "--sensor", "kinect_v1", "--scenes", "configs/scenes", "--views", "1", "--out", "X.png"),
            "dataset",
        ),  # fmt: skip
    ],
)
def test_a_command_of_a_missing_extra_refuses_in_one_line(tmp_path, args, extra):
    args = tuple(str(tmp_path / a) if a in ("a.mcap", "b.mcap", "X", "X.png") else a for a in args)
    line = refusal(dds_without(NODE_AND_DATASET, *args), extra)
    assert line.startswith("dds: error: dds ")
    assert list(tmp_path.iterdir()) == []  # refused before any work


def test_the_ros2_output_without_cyclonedds_names_the_ros_extra():
    # The node's own group is there; only the ROS 2 transport's binding is missing (the demo launch file enables it).
    line = refusal(dds_without("cyclonedds", "node", "--launch", "launch/kinect_v1_demo.yaml"), "ros")
    assert "kinect_v1_demo.yaml: outputs.ros2" in line


def test_importing_dds_node_without_its_extra_names_it():
    code = BLOCKER + "import dds_node\n"
    r = subprocess.run([sys.executable, "-c", code, "zenoh"], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 1 and "MissingExtra" in r.stderr and "pip install 'dds[node]'" in r.stderr, r.stderr


def test_the_core_runs_without_the_node_and_dataset_extras(tmp_path, small_sensor):
    for command in ("simulate", "train", "export", "diagnose", "optimize", "noise-study", "stereo-eval", "bench"):
        r = dds_without(NODE_AND_DATASET, command, "--help")
        assert r.returncode == 0 and f"usage: dds {command}" in r.stdout, r.stderr[-2000:]
    scene = tmp_path / "wall.yaml"
    scene.write_text("objects:\n  - {name: wall, primitive: plane, size: [8, 8], pose: {translation: [0, 0, 1.5]}}\n")
    out = tmp_path / "cap"
    r = dds_without(NODE_AND_DATASET, "simulate", "--sensor", str(small_sensor), "--scene", str(scene), "--out",
                    str(out), "--frames", "1", timeout=300)  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    assert (out / "preview.png").is_file() and (out / "sensor.yaml").is_file()


def test_the_blocker_blocks():
    # The refusals above can fail: with nothing blocked, the same recover gets past the check (and fails on the file).
    r = dds_without("none", "recover", "/nonexistent/a.mcap", "/nonexistent/b.mcap")
    assert r.returncode == 2 and "pip install" not in r.stderr and "a.mcap" in r.stderr, r.stderr
