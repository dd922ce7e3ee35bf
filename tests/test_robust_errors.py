"""Issue 27, item 6: errors carried whole and nothing lost silently: a worker's config error reaches the command
line as its one line; a tampered per-view manifest entry is found on rerun; one MCAP path is recorded by one node
at a time; training weights and rates are checked before any work."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import pytest
import yaml

from dds_model.base.errors import ConfigError
from dds_model.cli import main
from tests.conftest import write_small_kinect
from tests.test_robust import cli, message_count

SCENE = {"objects": [{"name": "wall", "primitive": "plane", "size": [20.0, 20.0], "pose": {"translation": [0, 0, 2]}},
                     {"name": "crate", "primitive": "box", "size": [0.4, 0.4, 0.2],
                      "pose": {"translation": [0, 0, 1.4]}}]}  # fmt: skip


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """An 80 x 60 sensor, one scene, 2 views in 2 shards, rendered once on local Ray (1 worker)."""
    root = tmp_path_factory.mktemp("ds")
    argv = render_dataset_argv(root, 2) + ["--shard-views", "1", "--out", str(root / "out")]
    assert main(argv) == 0
    return root, argv


def render_dataset_argv(root: Path, views: int) -> list[str]:
    """``dds render-dataset``'s arguments for the 80 x 60 sensor and one scene (SCENE) written into ``root``, one
    local Ray worker (no ``--out``)."""
    write_small_kinect(root)
    (root / "scenes").mkdir()
    (root / "scenes" / "box.yaml").write_text(yaml.safe_dump(SCENE))
    return ["render-dataset", "--sensor", str(root / "s80.yaml"), "--scenes", str(root / "scenes"), "--views",
            str(views), "--workers", "1"]  # fmt: skip


def test_a_config_error_survives_pickling():
    exc = pickle.loads(pickle.dumps(ConfigError("a/scene.yaml", "objects[0].mesh", "cannot be read")))
    assert isinstance(exc, ConfigError) and str(exc) == "a/scene.yaml: objects[0].mesh: cannot be read"


def test_a_tampered_per_view_entry_is_found_and_rendered_again(dataset, capsys):
    root, argv = dataset
    manifest_path = root / "out" / "manifest.json"
    good = json.loads(manifest_path.read_text())
    for edit in ("sha256", "view_id"):
        bad = json.loads(manifest_path.read_text())
        bad["shards"][1]["views"][0][edit] = "0" * 12
        manifest_path.write_text(json.dumps(bad))
        capsys.readouterr()
        assert main(argv) == 0
        out, err = capsys.readouterr()
        assert f"{good['shards'][1]['file']} is corrupt" in err, err
        assert "rendered 1 shard(s)" in out and "kept 1" in out, out
        assert json.loads(manifest_path.read_text())["shards"] == good["shards"]


def test_a_scene_failing_inside_a_worker_is_one_line_naming_the_file(dataset, tmp_path, capsys):
    root, argv = dataset
    mesh = tmp_path / "broken.ply"
    mesh.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\nnot numbers\n")
    (tmp_path / "scenes").mkdir()
    (tmp_path / "scenes" / "broken.yaml").write_text(yaml.safe_dump({"objects": [
        {"name": "thing", "mesh": str(mesh), "pose": {"translation": [0, 0, 1.5]}}]}))  # fmt: skip
    run = list(argv)
    run[run.index("--scenes") + 1] = str(tmp_path / "scenes")
    run[run.index("--out") + 1] = str(tmp_path / "out")
    line = cli(capsys, *run)
    assert "Unserializable" not in line and "broken" in line, line
    assert not (tmp_path / "out").exists()  # no empty shards/ that a rerun would refuse


def test_one_recording_per_mcap_path(tmp_path):
    from dds_node.launch import McapOutput
    from dds_node.sinks import McapSink

    path = tmp_path / "rec.mcap"
    cfg = McapOutput(enabled=True, path=str(path), overwrite=True)
    first = McapSink(cfg, "first.yaml")
    with pytest.raises(ConfigError, match=r"outputs\.mcap\.path: .* is being recorded by another process"):
        McapSink(cfg, "second.yaml")
    first.close()
    assert message_count(path) == 0  # complete (a summary) and not truncated by the second
    McapSink(cfg, "third.yaml").close()  # free again once the first closed


@pytest.mark.parametrize("flag, value", [("--w-grad", "-1"), ("--w-valid", "nan"), ("--w-grad", "inf"),
                                         ("--lr", "1e9"), ("--lr-physics", "inf"), ("--lr-decay", "2")])  # fmt: skip
def test_training_weights_and_rates_are_checked_first(tmp_path, capsys, small_sensor, flag, value):
    line = cli(capsys, "train", tmp_path / "no_capture", "--sensor", small_sensor, "--params", "xi",
               "--out", tmp_path / "fit.pt", flag, value)  # fmt: skip
    assert line.startswith(f"dds: error: {flag}:"), line
    assert list(tmp_path.iterdir()) == []
