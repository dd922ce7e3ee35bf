"""The package as a user gets it: the wheel built from this tree, installed into a fresh virtual environment with no
repository beside it, runs ``dds simulate``, ``dds noise-study --quick`` and ``dds stereo-eval`` from another folder on
the data and presets it ships (``dds_model.resources``).

The fresh environment sees the dependencies (torch, Mitsuba, ...) of the environment running the tests through one
``.pth`` line naming that environment's site-packages: a ``.pth`` line only adds its directory to ``sys.path``, it does
not run that directory's own ``.pth`` files, so an editable install of the repository there is not picked up (checked:
``dds_model`` resolves to the installed wheel). Nothing is installed into, or removed from, the test's environment.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from email.parser import Parser
from pathlib import Path

import pytest

from tests.conftest import ROOT

NOT_SOURCES = (".git", ".venv", "out", "build", "dist", "__pycache__", "*.egg-info", ".ruff_cache", ".pytest_cache")
DATA_SETS = ("kinect_pattern", "kinect_depth_levels", "real_kinect_frames", "middlebury")
TIMEOUT_S = 300


def run(*args, cwd: Path, env: dict, timeout: float = TIMEOUT_S) -> subprocess.CompletedProcess:
    r = subprocess.run([str(a) for a in args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, f"{args}: {r.returncode}\n{r.stdout[-2000:]}\n{r.stderr[-3000:]}"
    return r


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(wheel, venv, work folder, environment): the wheel of a copy of this tree, installed into a fresh venv."""
    tmp = tmp_path_factory.mktemp("wheel")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "PYTHONSTARTUP")}
    src = tmp / "src"  # a copy: the build's build/ and *.egg-info stay out of the repository
    shutil.copytree(ROOT, src, symlinks=True, ignore=shutil.ignore_patterns(*NOT_SOURCES))
    run(sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", tmp / "dist", src,
        cwd=tmp, env=env)  # fmt: skip
    (wheel,) = (tmp / "dist").glob("dds-*.whl")
    venv = tmp / "venv"
    run(sys.executable, "-m", "venv", "--without-pip", venv, cwd=tmp, env=env)
    python = venv / "bin" / "python"
    run(sys.executable, "-m", "pip", "--python", python, "install", "--no-deps", "--no-index", "-q", wheel,
        cwd=tmp, env=env)  # fmt: skip
    site = Path(run(python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])", cwd=tmp,
                    env=env).stdout.strip())  # fmt: skip
    (site / "test_dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    work = tmp / "work"
    work.mkdir()
    return wheel, venv, work, env


def test_the_wheel_holds_the_data_its_notices_and_licences(installed):
    wheel = installed[0]
    names = set(zipfile.ZipFile(wheel).namelist())
    for data in DATA_SETS:
        assert f"dds_model/resources/{data}/NOTICE.md" in names
    for licence in ("kinect_pattern/LICENSE-KinectSimulator.txt", "real_kinect_frames/LICENSE-Open3D.txt",
                    "kinect_depth_levels/LICENSE-kinect-v1-depth-levels.txt"):  # fmt: skip
        assert f"dds_model/resources/{licence}" in names
    for preset in ("kinect_v1", "kinect_v1_paper", "matterport_pro2"):
        assert f"dds_model/resources/configs/sensors/{preset}.yaml" in names
    assert "dds_model/resources/real_kinect_frames/NYU_depth.pgm" in names
    assert "dds_model/sim/csrc/soft_match.h" in names
    assert {n.split("/")[0] for n in names} == {"dds_model", "dds_node", "dds_export", "dds-0.2.0.dist-info"}
    meta = Parser().parsestr(zipfile.ZipFile(wheel).read("dds-0.2.0.dist-info/METADATA").decode())
    assert meta["Version"] == "0.2.0" and meta["License-Expression"] == "MIT"
    assert {"node", "ros", "dataset", "dev"} <= set(meta.get_all("Provides-Extra"))
    assert "dds-0.2.0.dist-info/licenses/LICENSE" in names


def test_the_installed_package_is_the_wheel_not_the_repository(installed):
    _, venv, work, env = installed
    probe = "import sys, dds_model, importlib.metadata as m; print(dds_model.__file__); print(m.version('dds'))"
    where, version = run(venv / "bin" / "python", "-c", probe, cwd=work, env=env).stdout.split()
    assert Path(where).is_relative_to(venv) and version == "0.2.0", (where, version)
    assert not Path(where).is_relative_to(ROOT)


def test_the_installed_dds_simulates_a_preset_by_name(installed):
    _, venv, work, env = installed
    scene = work / "wall.yaml"
    scene.write_text("objects:\n  - {name: wall, primitive: plane, size: [8, 8], pose: {translation: [0, 0, 1.5]}}\n")
    run(venv / "bin" / "dds", "simulate", "--sensor", "kinect_v1", "--scene", scene, "--out", work / "cap", "--frames",
        "1", cwd=work, env=env)  # fmt: skip
    assert (work / "cap" / "preview.png").is_file() and "kinect_v1" in (work / "cap" / "sensor.yaml").read_text()


def test_the_installed_noise_study_reads_the_packaged_real_data(installed):
    _, venv, work, env = installed
    run(venv / "bin" / "dds", "noise-study", "--sensor", "kinect_v1", "--quick", "--out", work / "noise", cwd=work,
        env=env)  # fmt: skip
    summary = json.loads((work / "noise" / "summary.json").read_text())
    assert summary["quantized_on_lattice_min"] == 1.0  # on the lattice of the packaged real depth levels
    floor = summary["sensors"]["kinect_v1"]["nyu_floor_local_ratio"]  # the packaged NYU frame's floor, per band
    assert len(floor) >= 5 and all(0.5 < r < 2.0 for r in floor.values()), floor
    assert (work / "noise" / "real_kinect_steps.csv").read_text().count("\n") > 100


def test_the_installed_stereo_eval_reads_the_packaged_middlebury_pair(installed):
    _, venv, work, env = installed
    run(venv / "bin" / "dds", "stereo-eval", "--pairs", "tsukuba", "--repeats", "1", "--out", work / "stereo",
        cwd=work, env=env)  # fmt: skip
    result = json.loads((work / "stereo" / "stereo_eval.json").read_text())
    assert Path(result["setup"]["data"]).is_relative_to(venv)  # the installed copy, not the repository's
    pair = result["results"]["tsukuba"]
    assert pair["size"] == [384, 288] and pair["gt_range_px"] == [5.0, 14.0]  # its NOTICE.md's table
    assert 0.0 < pair["methods"]["stereobm"]["bad_1"] < 0.5
