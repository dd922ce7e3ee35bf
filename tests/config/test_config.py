"""Sensor and scene files: presets load with the paper's values; bad files give ConfigError naming file and field."""

from __future__ import annotations

import pytest
import yaml

from dds_model.base.errors import ConfigError
from dds_model.config import load_scene, load_sensor, save_sensor
from dds_model.sim.scene import MitsubaScene
from tests.conftest import KINECT, KINECT_PAPER, PRO2, ROOT


def test_presets_hold_the_papers_values():
    k = load_sensor(KINECT_PAPER)  # the shipped kinect_v1.yaml is the device: tests/sim/test_kinect_preset.py
    assert (k.width_px, k.height_px, k.fx_px, k.baseline_m) == (640, 480, 572.41, 0.075)
    assert (k.z_min_m, k.z_max_m, k.block_size_px, k.eta_c, k.xi_m, k.beta, k.n_sub) == (
        0.4, 4.0, 9, 1.5e6, 0.005, 15.0, 2
    )  # fmt: skip
    assert k.disparity_range == (11, 107)  # 97 disparities, as docs/speed.md counts them
    p = load_sensor(PRO2)
    assert p.height_px / p.width_px == 5 / 4
    assert (p.fx_px, p.z_max_m, p.block_size_px, p.eta_c, p.xi_m, p.beta, p.n_sub) == (
        1075.43, 8.0, 11, 1.5e12, 0.001, 25.0, 4
    )  # fmt: skip


def test_sensor_round_trips_through_save(tmp_path):
    k = load_sensor(KINECT)
    save_sensor(k, tmp_path / "s.yaml")
    again = load_sensor(tmp_path / "s.yaml")
    assert again.replace(source="") == k.replace(source="")


@pytest.mark.parametrize("scene", ["wall", "tabletop", "mesh_part"])
def test_demo_scenes_load_and_build(scene):
    cfg = load_scene(ROOT / "configs" / "scenes" / f"{scene}.yaml")
    ms = MitsubaScene(cfg)
    assert len(ms.geometry.faces) > 0


def write_sensor(tmp_path, edit):
    data = yaml.safe_load(KINECT.read_text())
    edit(data)
    path = tmp_path / "sensor.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


BAD_SENSORS = [
    ("unknown key", lambda d: d.update(colour="red"), "colour", "unknown key"),
    ("missing field", lambda d: d.pop("baseline_m"), "baseline_m", "missing required field"),
    ("wrong type", lambda d: d.update(beta="high"), "beta", "expected a number"),
    ("even block", lambda d: d.update(block_size_px=8), "block_size_px", "must be odd"),
    ("even slope window", lambda d: d["matching"].update(slope_window_px=16), "matching.slope_window_px", "odd"),
    ("slope window <= block", lambda d: d["matching"].update(slope_window_px=9), "matching.slope_window_px", "larger"),
    ("z_min >= z_max", lambda d: d["depth_range_m"].update(min=12.0), "depth_range_m.min", "must be <"),
    ("negative baseline", lambda d: d.update(baseline_m=-0.075), "baseline_m", "must be >"),
    ("nested unknown", lambda d: d["noise"].update(sigma=1), "noise.sigma", "unknown key"),
    ("bad choice", lambda d: d["postprocess"].update(kind="magic"), "postprocess.kind", "must be one of"),
    (
        "negative lattice focal length",
        lambda d: d.update(extensions={"disparity_quantization": {"focal_px": -575.8}}),
        "extensions.disparity_quantization.focal_px",
        "must be >= 0",
    ),
    (
        "missing pattern",
        lambda d: d.update(pattern={"source": "image", "path": "nope.png"}),
        "pattern.path",
        "cannot read pattern image",
    ),
]


@pytest.mark.parametrize(("case", "edit", "field", "message"), BAD_SENSORS, ids=[b[0] for b in BAD_SENSORS])
def test_bad_sensor_files_name_file_and_field(tmp_path, case, edit, field, message):
    path = write_sensor(tmp_path, edit)
    with pytest.raises(ConfigError, match=message) as info:
        load_sensor(path)
    assert info.value.field == field
    assert str(path) in str(info.value)
    assert "\n" not in str(info.value)


def write_scene(tmp_path, objects):
    path = tmp_path / "scene.yaml"
    path.write_text(yaml.safe_dump({"objects": objects}))
    return path


def test_missing_mesh_file(tmp_path):
    path = write_scene(tmp_path, [{"name": "m", "mesh": "missing.ply"}])
    with pytest.raises(ConfigError, match="cannot read mesh") as info:
        load_scene(path)
    assert info.value.field == "objects[0].mesh"


def test_mesh_without_faces(tmp_path):
    (tmp_path / "points.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
        "element face 0\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n"
    )
    path = write_scene(tmp_path, [{"name": "p", "mesh": "points.ply"}])
    with pytest.raises(ConfigError, match="no faces") as info:
        MitsubaScene(load_scene(path))
    assert info.value.field == "objects[0].mesh"


def test_mesh_with_nan_vertices(tmp_path):
    (tmp_path / "nan.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
        "element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\nnan 0 0\n0 1 0\n3 0 1 2\n"
    )
    path = write_scene(tmp_path, [{"name": "n", "mesh": "nan.ply"}])
    with pytest.raises(ConfigError, match="non-finite") as info:
        MitsubaScene(load_scene(path))
    assert info.value.field == "objects[0].mesh"


@pytest.mark.parametrize(
    ("obj", "field", "message"),
    [
        ({"primitive": "box", "size": [1, 1]}, "objects[0].size", "list of 3"),
        ({"primitive": "cone", "size": [1]}, "objects[0].primitive", "must be one of"),
        ({"primitive": "sphere", "size": [-1]}, "objects[0].size", "> 0"),
        (
            {"primitive": "sphere", "size": [1], "material": {"reflectance": 2}},
            "objects[0].material.reflectance",
            "<= 1",
        ),
        (
            {"primitive": "plane", "size": [1, 1], "pose": {"rotation": [0, 0, 0]}},
            "objects[0].pose.rotation",
            "unknown",
        ),
        ({"size": [1]}, "objects[0].primitive", "exactly one"),
    ],
)
def test_bad_scene_objects(tmp_path, obj, field, message):
    path = write_scene(tmp_path, [obj])
    with pytest.raises(ConfigError, match=message) as info:
        load_scene(path)
    assert info.value.field == field


def test_not_yaml_and_missing_file(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_sensor(bad)
    with pytest.raises(ConfigError, match="file not found"):
        load_sensor(tmp_path / "absent.yaml")
