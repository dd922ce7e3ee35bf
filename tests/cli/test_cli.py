"""``dds simulate`` end to end: the capture folder contract, determinism, and bad input (exit 2, one line)."""

from __future__ import annotations

import csv
import subprocess
import sys

import cv2
import numpy as np
import pytest
import yaml

from dds_model.data.io import read_capture
from tests.conftest import KINECT, ROOT


def dds(*args, cwd=ROOT):
    return subprocess.run([sys.executable, "-m", "dds_model.cli", *args], capture_output=True, text=True, cwd=cwd)


def test_simulate_writes_a_capture_folder(tmp_path, small_sensor):
    out = tmp_path / "cap"
    r = dds("simulate", "--sensor", str(small_sensor), "--scene", "configs/scenes/mesh_part.yaml", "--out", str(out),
            "--frames", "2", "--seed", "7")  # fmt: skip
    assert r.returncode == 0, r.stderr
    for name in ("sensor.yaml", "scene.yaml", "frames.csv", "preview.png", "depth/000000.png", "depth/000001.png",
                 "ir/000000.png", "gt_depth/000001.png", "meshes/ring.ply"):  # fmt: skip
        assert (out / name).is_file(), name
    with open(out / "frames.csv") as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["frame", "stamp_ns", "depth", "tx", "ty", "tz", "qx", "qy", "qz", "qw"]
    assert len(rows) == 3 and int(rows[2][1]) > int(rows[1][1])
    depth = cv2.imread(str(out / "depth/000000.png"), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.uint16 and depth.shape == (120, 160)
    # The wall at 1.8 m is measured in millimetres around the ring.
    assert abs(np.median(depth[depth > 1700]) - 1800) < 15
    preview = cv2.imread(str(out / "preview.png"))
    assert preview.shape == (120, 320, 3)
    # What simulate writes, the reader accepts (the capture folder is the contract between commands).
    cap = read_capture(out)
    assert len(cap.frames) == 2 and cap.depth_mm(1).shape == (120, 160)
    assert cap.scene.objects[1].mesh.endswith("meshes/ring.ply")


def test_simulate_is_deterministic_for_a_seed(tmp_path, small_sensor):
    outs = []
    for name, seed in (("a", "3"), ("b", "3"), ("c", "4")):
        r = dds("simulate", "--sensor", str(small_sensor), "--scene", "configs/scenes/tabletop.yaml",
                "--out", str(tmp_path / name), "--seed", seed)  # fmt: skip
        assert r.returncode == 0, r.stderr
        outs.append((tmp_path / name / "ir" / "000000.png").read_bytes())
    assert outs[0] == outs[1] and outs[0] != outs[2]


def bad_sensor(tmp_path, edit):
    data = yaml.safe_load(KINECT.read_text())
    edit(data)
    path = tmp_path / "bad_sensor.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.mark.parametrize(
    ("edit", "needle"),
    [
        (lambda d: d.update(speed=1), "speed: unknown key"),
        (lambda d: d.pop("xi_m"), "xi_m: missing required field"),
        (lambda d: d.update(n_sub="two"), "n_sub: expected an integer"),
        (lambda d: d.update(block_size_px=10), "block_size_px: must be odd"),
        (lambda d: d["depth_range_m"].update(min=4.0), "depth_range_m.min: must be <"),
        (lambda d: d.update(baseline_m=-1), "baseline_m: must be >"),
    ],
)
def test_bad_sensor_exits_2_with_one_line_and_no_output(tmp_path, edit, needle):
    path = bad_sensor(tmp_path, edit)
    out = tmp_path / "never"
    r = dds("simulate", "--sensor", str(path), "--scene", "configs/scenes/wall.yaml", "--out", str(out))
    assert r.returncode == 2
    assert needle in r.stderr and str(path) in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    assert not out.exists()
    assert not any(p.name.startswith(".never") for p in tmp_path.iterdir())


@pytest.mark.parametrize(
    ("scene_text", "mesh_text", "needle"),
    [
        ("objects:\n  - {name: m, mesh: gone.ply}\n", None, "objects[0].mesh: cannot read mesh"),
        (
            "objects:\n  - {name: m, mesh: m.ply}\n",
            "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n"
            "property float y\nproperty float z\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n"
            "0 0 0\n",
            "objects[0].mesh: mesh has no faces",
        ),  # fmt: skip
        (
            "objects:\n  - {name: m, mesh: m.ply}\n",
            "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n"
            "property float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
            "0 0 1\nnan 0 1\n0 1 1\n3 0 1 2\n",
            "objects[0].mesh: mesh has non-finite",
        ),  # fmt: skip
    ],
)
def test_bad_scene_exits_2_with_no_half_written_folder(tmp_path, small_sensor, scene_text, mesh_text, needle):
    scene = tmp_path / "scene.yaml"
    scene.write_text(scene_text)
    if mesh_text is not None:
        (tmp_path / "m.ply").write_text(mesh_text)
    out = tmp_path / "out"
    r = dds("simulate", "--sensor", str(small_sensor), "--scene", str(scene), "--out", str(out))
    assert r.returncode == 2, r.stderr
    assert needle in r.stderr and len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    assert not out.exists() and not any(p.name.startswith(".out") for p in tmp_path.iterdir())


def test_existing_output_folder_is_refused_and_kept(tmp_path, small_sensor):
    out = tmp_path / "keep"
    out.mkdir()
    (out / "precious.txt").write_text("mine")
    r = dds("simulate", "--sensor", str(small_sensor), "--scene", "configs/scenes/wall.yaml", "--out", str(out))
    assert r.returncode == 2 and "already exists" in r.stderr
    assert (out / "precious.txt").read_text() == "mine"
