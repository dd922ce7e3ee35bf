"""Issue 27, item 2: no command writes onto, or replaces the folder of, any file it reads: the sensor file and its
pattern image, the scene file and its meshes, a capture folder, the launch file's inputs; resolved through symlinks
(``base.atomic.check_outputs`` with ``config.inputs.read_files``)."""

from __future__ import annotations

import shutil
import subprocess
import sys

import pytest
import yaml

from tests.conftest import REAL_PATTERN, ROOT
from tests.test_robust import WALL_SCENE, capture, cli, one_error_line  # noqa: F401 - capture is a fixture

MESH = ROOT / "configs" / "scenes" / "meshes" / "torus.ply"


def snapshot(folder) -> dict:
    return {p.relative_to(folder): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def image_sensor(folder, small_sensor):
    """``folder``/sensor.yaml naming ``folder``/pattern.png (the real pattern), as ``dds optimize`` writes them."""
    folder.mkdir(parents=True, exist_ok=True)
    shutil.copy(REAL_PATTERN, folder / "pattern.png")
    data = yaml.safe_load(small_sensor.read_text())
    data["pattern"] = {"source": "image", "path": "pattern.png", "focal_px": 115.0}
    (folder / "sensor.yaml").write_text(yaml.safe_dump(data))
    return folder / "sensor.yaml"


def test_optimize_never_replaces_the_folder_of_its_sensor_file(tmp_path, small_sensor):
    """The issue's case, as a command: exit 2, one line, the sensor file and its pattern image as they were."""
    d = tmp_path / "D"
    sensor = image_sensor(d, small_sensor)
    before = snapshot(d)
    argv = ["--task", "pattern-for-scene", "--scene", str(WALL_SCENE), "--out", str(d), "--overwrite", "--steps", "1"]
    r = subprocess.run([sys.executable, "-m", "dds_model.cli", "optimize", "--sensor", str(sensor), *argv],
                       capture_output=True, text=True, cwd=ROOT, timeout=300)  # fmt: skip
    line = one_error_line(r)
    assert "holds the input" in line and "sensor.yaml" in line, line
    assert snapshot(d) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["D"]


def test_inputs_are_compared_through_symlinks(tmp_path, capsys, small_sensor):
    d = tmp_path / "D"
    image_sensor(d, small_sensor)
    (tmp_path / "link").symlink_to(d)
    before = snapshot(d)
    line = cli(capsys, "optimize", "--task", "pattern-for-scene", "--sensor", tmp_path / "link" / "sensor.yaml",
               "--scene", WALL_SCENE, "--out", d, "--overwrite")  # fmt: skip
    assert "holds the input" in line, line
    # The pattern image alone in the output folder (a sensor file elsewhere names it) is protected too.
    other = tmp_path / "other.yaml"
    data = yaml.safe_load((d / "sensor.yaml").read_text())
    data["pattern"]["path"] = str(tmp_path / "link" / "pattern.png")
    other.write_text(yaml.safe_dump(data))
    (d / "sensor.yaml").unlink()
    before.pop(next(k for k in before if k.name == "sensor.yaml"))
    line = cli(capsys, "optimize", "--task", "pattern-for-scene", "--sensor", other, "--scene", WALL_SCENE, "--out", d,
               "--overwrite")  # fmt: skip
    assert "holds the input" in line and "pattern.png" in line, line
    assert snapshot(d) == before


def test_a_scenes_mesh_is_an_input(tmp_path, capsys, small_sensor):
    out = tmp_path / "out"
    (out / "meshes").mkdir(parents=True)
    shutil.copy(MESH, out / "meshes" / "torus.ply")  # the folder a capture writes its meshes to
    scene = tmp_path / "scene.yaml"
    scene.write_text(yaml.safe_dump({"objects": [{"name": "torus", "mesh": str(out / "meshes" / "torus.ply"),
                                                  "pose": {"translation": [0, 0, 1.2]}}]}))  # fmt: skip
    before = snapshot(out)
    for argv in (["simulate", "--sensor", small_sensor], ["optimize", "--task", "pose-for-precision", "--sensor",
                                                           small_sensor]):  # fmt: skip
        line = cli(capsys, *argv, "--scene", scene, "--out", out, "--overwrite")
        assert "holds the input" in line and "torus.ply" in line, line
    assert snapshot(out) == before


def test_nothing_is_written_inside_a_capture_folder(tmp_path, capsys, capture, small_sensor):  # noqa: F811
    cap = tmp_path / "cap"
    shutil.copytree(capture, cap)
    before = snapshot(cap)
    line = cli(capsys, "train", cap, "--sensor", small_sensor, "--params", "xi", "--out", cap / "fit.pt")
    assert "inside the input folder" in line, line
    line = cli(capsys, "diagnose", cap, "--out", cap / "report")
    assert "inside the input folder" in line, line
    line = cli(capsys, "optimize", "--task", "pose-from-scan", "--sensor", small_sensor, "--scene", WALL_SCENE,
               "--capture", cap, "--out", cap / "opt")  # fmt: skip
    assert "inside the input folder" in line, line
    assert snapshot(cap) == before
    assert sorted(p.name for p in cap.iterdir()) == sorted({p.parts[0] for p in before})


def test_the_nodes_recording_never_replaces_an_input(tmp_path, capsys, small_sensor):
    from dds_model.base.errors import ConfigError
    from dds_node.launch import load_launch

    scene = tmp_path / "scene.yaml"
    shutil.copy(WALL_SCENE, scene)
    before = scene.read_bytes()
    launch = tmp_path / "launch.yaml"
    for target in (scene, launch, small_sensor):
        launch.write_text(yaml.safe_dump({"sensor": str(small_sensor), "scene": str(scene), "fps": 5,
                                          "trajectory": {"kind": "static"},
                                          "outputs": {"mcap": {"path": str(target), "overwrite": True}}}))  # fmt: skip
        with pytest.raises(ConfigError, match=r"outputs\.mcap\.path: is the input"):
            load_launch(launch)
    assert scene.read_bytes() == before
