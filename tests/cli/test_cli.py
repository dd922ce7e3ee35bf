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
    # Its colour map spans the frame's depths (the ring and the wall behind it, 1.8 m), not the sensor's 0.4 .. 10 m:
    # the wall's pixels take the map's far end (turbo's dark red), the nearest ones its near end (dark blue).
    wall = preview[:, 160:][depth > 1700].astype(int)
    assert np.median(wall[:, 2]) > 100 and np.median(wall[:, 0]) < 60, np.median(wall, axis=0)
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
        (lambda d: d["depth_range_m"].update(min=10.0), "depth_range_m.min: must be <"),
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


def test_simulate_with_colour_writes_the_rgb_image_and_the_registered_depth(tmp_path, small_sensor):
    poster = np.zeros((8, 400, 3), dtype=np.uint8)  # a texel 1 cm wide on the wall: bilinear blending < 1 px
    poster[:, :200] = (0, 0, 255)  # BGR: the left half red
    poster[:, 200:] = (255, 0, 0)  # the right half blue
    cv2.imwrite(str(tmp_path / "poster.png"), poster)
    wall = {"name": "wall", "primitive": "plane", "size": [4.0, 3.0], "pose": {"translation": [0, 0, 1.5]},
            "material": {"texture": "poster.png"}}  # fmt: skip
    scene = {"objects": [wall], "lighting": {"ambient": 1.0}}
    (tmp_path / "scene.yaml").write_text(yaml.safe_dump(scene))
    sensor = yaml.safe_load(small_sensor.read_text())  # with a colour camera of its size: the Kinect's at 1/4
    sensor["color"] = {"image": {"width_px": 160, "height_px": 120},
                       "intrinsics": {"fx_px": 129.71, "fy_px": 129.87, "cx_px": 81.27, "cy_px": 63.31}}  # fmt: skip
    (tmp_path / "sensor.yaml").write_text(yaml.safe_dump(sensor))
    out = tmp_path / "cap"
    r = dds("simulate", "--sensor", str(tmp_path / "sensor.yaml"), "--scene", str(tmp_path / "scene.yaml"), "--out",
            str(out), "--color")  # fmt: skip
    assert r.returncode == 0, r.stderr
    rgb = cv2.imread(str(out / "rgb/000000.png"))[:, :, ::-1]
    registered = cv2.imread(str(out / "depth_registered/000000.png"), cv2.IMREAD_UNCHANGED)
    assert rgb.shape == (120, 160, 3) and registered.shape == (120, 160) and registered.dtype == np.uint16
    # The poster's halves: the wall's centre (x = 0) is seen by the colour camera 25.03 mm right of the IR
    # camera at column cx - f 0.02503 / 1.5.
    seam = 81.27 - 129.71 * 0.02503 / 1.5
    assert (rgb[:, : int(seam) - 2] == (255, 0, 0)).all() and (rgb[:, int(seam) + 3 :] == (0, 0, 255)).all()
    valid = registered > 0
    # The colour camera sees wider than the depth (f 129.7 against 143.1 px): its border has no depth, and in its
    # middle a colour pixel has none only where the depth pixel that sees its point of the wall has none.
    assert not valid[:, :3].any() and not valid[:, -3:].any()
    depth = cv2.imread(str(out / "depth/000000.png"), cv2.IMREAD_UNCHANGED)
    rows, cols = np.nonzero(~valid[25:95, 30:130])
    u = np.rint(((cols + 30 - 81.27) / 129.71 * 1.5 + 0.02503) / 1.5 * 143.1 + 79.5).astype(int)
    v = np.rint((rows + 25 - 63.31) / 129.87 * 143.1 + 59.5).astype(int)
    assert valid[25:95, 30:130].mean() > 0.9 and (depth[v, u] == 0).all()
    # The depth's own values are kept (its lattice: at 160 x 120 steps of 26 mm at 1.5 m), none made up.
    assert set(np.unique(registered[valid])) <= set(np.unique(depth[depth > 0]))
    assert abs(np.median(registered[valid]) - 1500) < 30
    assert (out / "textures/wall.png").is_file()
    assert yaml.safe_load((out / "scene.yaml").read_text())["objects"][0]["material"]["texture"] == "textures/wall.png"
    assert read_capture(out).scene.objects[0].texture == str((out / "textures/wall.png").resolve())


def test_the_preview_colour_map_spans_the_frames_depths():
    from dds_model.data.io import preview_range

    depth = np.zeros((10, 101), dtype=np.uint16)
    assert preview_range(depth, (0.4, 10.0)) == (0.4, 10.0)  # nothing valid: the sensor's range
    depth[:, :] = np.arange(1000, 2010, 10)[None, :]  # 1.00 .. 2.00 m
    lo, hi = preview_range(depth, (0.4, 10.0))
    assert abs(lo - 1.01) < 1e-6 and abs(hi - 1.99) < 1e-6
    assert preview_range(depth, (1.2, 1.5)) == (1.2, 1.5)  # within the sensor's range
    flat = np.full((4, 4), 1500, dtype=np.uint16)
    lo, hi = preview_range(flat, (0.4, 10.0))
    assert abs(lo - 1.495) < 1e-9 and abs(hi - 1.505) < 1e-9  # a flat frame: 1 cm about its depth
