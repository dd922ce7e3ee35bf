"""dds render-dataset: shards on local Ray (2 workers) equal the single-process render, resume, labels, the loader,
bad inputs. One Ray start per CLI run (about 5 s each on 2 cores): the module renders one dataset and reuses it."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tarfile
import time

import numpy as np
import pytest
import torch
import yaml

from dds_model.cli import main
from dds_model.config import load_scene, load_sensor
from dds_model.data.simulator import Simulator
from dds_model.dataset.loader import ShardDataset
from dds_model.dataset.render import ShardRenderer, ViewJob, render_view, view_members
from dds_model.dataset.shards import sha256_file
from dds_model.dataset.viewpoints import Viewpoint, ViewsConfig, sample_viewpoints
from tests.conftest import KINECT, box_scene, write_small_kinect

VIEWS, SHARD_VIEWS = 6, 3


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("dataset")
    sensor = write_small_kinect(root)
    data = yaml.safe_load(sensor.read_text())  # with the Kinect's colour camera at the same 1/8 (--color below)
    data["color"] = {"image": {"width_px": 80, "height_px": 60},
                     "intrinsics": {"fx_px": 64.857, "fy_px": 64.934, "cx_px": 40.26, "cy_px": 31.28}}  # fmt: skip
    sensor.write_text(yaml.safe_dump(data))
    scenes = root / "scenes"
    scenes.mkdir()
    (scenes / "box.yaml").write_text(yaml.safe_dump({"objects": [
        {"name": "wall", "primitive": "plane", "size": [20.0, 20.0], "pose": {"translation": [0.0, 0.0, 2.0]}},
        {"name": "crate", "primitive": "box", "size": [0.4, 0.4, 0.2], "pose": {"translation": [0.0, 0.0, 1.4]}},
    ]}))  # fmt: skip
    shutil.copy(KINECT.parents[2] / "configs" / "scenes" / "tabletop.yaml", scenes / "tabletop.yaml")
    views = root / "views.yaml"
    views.write_text(yaml.safe_dump({"sampler": "hemisphere", "look_at_m": [0.0, 0.0, 1.5], "distance_m": [1.0, 1.6],
                                     "azimuth_deg": [-25.0, 25.0], "elevation_deg": [0.0, 20.0]}))  # fmt: skip
    out = root / "out"
    argv = [
        "render-dataset",
        "--sensor",
        str(sensor),
        "--scenes",
        str(scenes),
        "--views",
        str(VIEWS),
        "--out",
        str(out),
        "--workers",
        "2",
        "--seed",
        "3",
        "--shard-views",
        str(SHARD_VIEWS),
        "--views-config",
        str(views),
        "--color",
    ]
    assert main(argv) == 0
    return {"root": root, "sensor": sensor, "scenes": scenes, "views": views, "out": out, "argv": argv}


def _members(path):
    with tarfile.open(path) as tar:
        return {m.name: tar.extractfile(m).read() for m in tar.getmembers()}


def test_every_view_once_and_equal_to_the_single_process_render(setup):
    out = setup["out"]
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["complete"] and manifest["seed"] == 3 and len(manifest["shards"]) == 4
    ids = [v["view_id"] for s in manifest["shards"] for v in s["views"]]
    assert sorted(ids) == sorted(f"{k}/{i:06d}" for k in ("box", "tabletop") for i in range(VIEWS))
    sensor = load_sensor(setup["sensor"])
    sensor = sensor.with_color()  # what --color asked for
    views_cfg = ViewsConfig(look_at_m=(0.0, 0.0, 1.5), distance_m=(1.0, 1.6), azimuth_deg=(-25.0, 25.0),
                            elevation_deg=(0.0, 20.0))  # fmt: skip
    class_ids = {c: i for i, c in enumerate(manifest["classes"])}
    for key in ("box", "tabletop"):
        sim = Simulator(sensor, load_scene(setup["scenes"] / f"{key}.yaml"))  # one process, the views in reverse
        vps = sample_viewpoints(views_cfg, 3, key, VIEWS)
        got = {}
        for shard in (s for s in manifest["shards"] if s["scene"] == key):
            assert sha256_file(out / shard["file"]) == shard["sha256"]
            got.update(_members(out / shard["file"]))
        for i in reversed(range(VIEWS)):
            for name, data in view_members(render_view(sim, ViewJob(key, i, vps[i]), class_ids)):
                assert got[name] == data, name


def test_labels_of_a_box_in_front_of_a_wall():
    sensor = load_sensor(KINECT)
    from tests.conftest import small_kinect

    sensor = small_kinect(sensor, 8)
    renderer = ShardRenderer(sensor, {"box": box_scene(z_wall=1.5, z_front=1.0, half=0.15)},
                             {"background": 0, "box": 1, "plane": 2})  # fmt: skip
    v = render_view(renderer.simulator("box"), ViewJob("box", 0, Viewpoint(np.eye(3), np.zeros(3), 1)),
                    renderer.class_ids)  # fmt: skip
    u = (np.arange(sensor.width_px) - sensor.cx_px) / sensor.fx_px  # x / z of each pixel centre's ray
    w = (np.arange(sensor.height_px) - sensor.cy_px) / sensor.fy_px
    # The box's front face (z = 1.0, |x|, |y| < 0.15) covers the pixels whose ray reaches it; a one-pixel margin
    # for the rim, where the ray meets the box's sides instead.
    inside = (np.abs(w)[:, None] < 0.15 - 1.5 / sensor.fx_px) & (np.abs(u)[None, :] < 0.15 - 1.5 / sensor.fx_px)
    outside = (np.abs(w)[:, None] > 0.15 + 1.5 / sensor.fx_px) | (np.abs(u)[None, :] > 0.15 + 1.5 / sensor.fx_px)
    assert inside.sum() > 200
    assert np.all(v.instance[inside] == 2) and np.all(v.label[inside] == 1)  # objects[1], class box
    assert np.all(v.instance[outside] == 1) and np.all(v.label[outside] == 2)  # the wall, class plane
    gt = v.frame.gt_depth_mm.astype(int)
    # Every pixel labelled box sees the box (its front face at 1.0 m, its back at 1.1), every wall pixel the wall.
    assert gt[v.instance == 2].min() >= 999 and gt[v.instance == 2].max() <= 1101
    assert np.abs(gt[v.instance == 1] - 1500).max() <= 1
    assert v.meta["instances"] == {"1": "wall", "2": "box"}


def test_labels_in_the_dataset_follow_the_geometry(setup):
    ds = ShardDataset(setup["out"])
    for i in range(len(ds)):
        item = ds[i]
        if not item["view_id"].startswith("box/"):
            continue
        crate, wall = item["instance"] == 2, item["instance"] == 1
        assert crate.any() and wall.any()
        # The crate's surfaces lie 1.3 .. 1.5 m from the world origin's plane, the wall at 2.0: seen from 1.0 .. 1.6 m
        # off the look-at point, every crate pixel is nearer than every wall pixel of the same view.
        gt = item["gt_depth"][0]
        assert gt[crate].max() < gt[wall].min()


def test_loader_batches(setup):
    ds = ShardDataset(setup["out"])
    assert len(ds) == 2 * VIEWS
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=4, num_workers=2)))
    assert batch["depth"].shape == (4, 1, 60, 80) and batch["depth"].dtype == torch.float32
    assert batch["label"].shape == (4, 60, 80) and batch["label"].dtype == torch.int64
    assert batch["pose"].shape == (4, 4, 4) and batch["K"].shape == (4, 3, 3)
    assert torch.allclose(batch["pose"][:, 3], torch.tensor([0.0, 0.0, 0.0, 1.0]))
    assert torch.allclose(batch["pose"][:, :3, :3] @ batch["pose"][:, :3, :3].transpose(1, 2), torch.eye(3), atol=1e-5)
    valid = ~torch.isnan(batch["depth"])
    assert valid.any() and (batch["depth"][valid] > 0.4).all()
    assert len(batch["view_id"]) == 4
    assert batch["rgb"].shape == (4, 3, 60, 80) and batch["rgb"].dtype == torch.uint8
    assert batch["depth_registered"].shape == (4, 1, 60, 80) and batch["K_color"].shape == (4, 3, 3)
    registered = batch["depth_registered"][~torch.isnan(batch["depth_registered"])]
    # The registered depth keeps the scan's values: every one of them is one of the scans' own depths.
    assert registered.numel() > 0 and torch.isin(registered, batch["depth"][valid]).all()


def test_resume_renders_only_the_missing_and_the_corrupt_shard(setup, capsys):
    out = setup["out"]
    manifest = json.loads((out / "manifest.json").read_text())
    files = [out / s["file"] for s in manifest["shards"]]
    before = {f: f.read_bytes() for f in files}
    past = 1_000_000_000
    for f in files:
        os.utime(f, (past, past))
    files[0].unlink()
    corrupt = bytearray(before[files[2]])
    corrupt[700] ^= 0xFF
    files[2].write_bytes(bytes(corrupt))
    os.utime(files[2], (past, past))
    capsys.readouterr()
    argv = list(setup["argv"])
    argv[argv.index("--workers") + 1] = "1"  # another worker count: the same bytes
    assert main(argv) == 0
    err = capsys.readouterr()
    assert f"{manifest['shards'][2]['file']} is corrupt" in err.err
    assert "rendered 2 shard(s)" in err.out and "kept 2" in err.out
    for f in files:
        assert f.read_bytes() == before[f]
    assert [f.stat().st_mtime == past for f in files] == [False, True, False, True]
    assert json.loads((out / "manifest.json").read_text())["shards"] == manifest["shards"]


@pytest.mark.parametrize("case", ["seed", "sensor", "missing_scenes", "unwritable", "foreign_folder", "views"])
def test_bad_inputs_exit_2_in_one_line(setup, case, tmp_path, capsys):
    argv = list(setup["argv"])
    if case == "seed":
        argv[argv.index("--seed") + 1] = "4"
        expect = "another --seed"
    elif case == "sensor":
        data = yaml.safe_load(setup["sensor"].read_text())
        data["baseline_m"] = 0.08
        other = tmp_path / "other.yaml"
        other.write_text(yaml.safe_dump(data))
        argv[argv.index("--sensor") + 1] = str(other)
        expect = "another sensor"
    elif case == "missing_scenes":
        argv[argv.index("--scenes") + 1] = str(tmp_path / "nothing")
        expect = "no such folder or list file"
    elif case == "unwritable":
        locked = tmp_path / "locked"
        locked.mkdir()
        locked.chmod(0o500)
        argv[argv.index("--out") + 1] = str(locked / "out")
        expect = "cannot be written"
        if os.access(locked, os.W_OK):  # root writes anywhere: a path under a file cannot be written by anyone
            (tmp_path / "file").write_text("x")
            argv[argv.index("--out") + 1] = str(tmp_path / "file" / "out")
            expect = "which is a file"
    elif case == "foreign_folder":
        (tmp_path / "notes.txt").write_text("mine")
        argv[argv.index("--out") + 1] = str(tmp_path)
        expect = "does not write"
    else:
        argv[argv.index("--views") + 1] = "7"
        expect = "another --views"
    before = sha256_file(setup["out"] / "manifest.json")
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and expect in err, err
    assert sha256_file(setup["out"] / "manifest.json") == before


def alive_in_group(pgid: int, within_s: float) -> list[str]:
    """Processes of group ``pgid`` still running (zombies, already dead, not counted) once ``within_s`` has passed or
    none is left."""
    deadline = time.monotonic() + within_s
    while True:
        ps = subprocess.run(["ps", "-o", "pid=,stat=", "-g", str(pgid)], capture_output=True, text=True).stdout
        alive = [line.split()[0] for line in ps.splitlines() if line.split() and not line.split()[1].startswith("Z")]
        if not alive or time.monotonic() > deadline:
            return alive
        time.sleep(0.2)


def test_sigkill_then_rerun_finishes_with_what_an_uninterrupted_run_renders(setup, tmp_path):
    out = tmp_path / "killed"
    argv = list(setup["argv"])
    argv[argv.index("--out") + 1] = str(out)
    argv[argv.index("--workers") + 1] = "1"
    argv[argv.index("--shard-views") + 1] = "1"  # 12 shards: the kill lands between two of them
    # Its own process group: the kill takes the command and Ray's processes under it (Ray's agents outlive a killed
    # driver by a minute or more otherwise, holding their loopback ports).
    proc = subprocess.Popen([sys.executable, "-m", "dds_model.cli", *argv], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, env={**os.environ, "DDS_PROGRESS": "0"},
                            start_new_session=True)  # fmt: skip
    deadline, killed_at = time.monotonic() + 60, None
    while proc.poll() is None and time.monotonic() < deadline:
        try:
            shards = json.loads((out / "manifest.json").read_text())["shards"]
        except (OSError, ValueError):
            shards = []
        if len(shards) >= 2:
            os.killpg(proc.pid, signal.SIGKILL)
            killed_at = len(shards)
            break
        time.sleep(0.02)
    proc.wait(timeout=30)
    assert killed_at is not None and proc.returncode == -signal.SIGKILL
    assert not alive_in_group(proc.pid, within_s=20.0), "processes of the killed run still alive"
    kept = json.loads((out / "manifest.json").read_text())["shards"]
    assert 2 <= len(kept) < 2 * VIEWS
    assert main(argv) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["complete"] and len(manifest["shards"]) == 2 * VIEWS
    assert manifest["shards"][: len(kept)] == kept or all(s in manifest["shards"] for s in kept)
    assert not [p for p in out.rglob("*") if ".dds-tmp" in p.name]
    ours, theirs = {}, {}
    for s in manifest["shards"]:
        ours.update(_members(out / s["file"]))
    for s in json.loads((setup["out"] / "manifest.json").read_text())["shards"]:
        theirs.update(_members(setup["out"] / s["file"]))
    assert ours == theirs


def test_a_model_renders_the_dataset_and_its_hash_is_in_the_manifest(setup, tmp_path):
    """--model: a checkpoint whose beta differs from the sensor file's renders the views (equal to a one-process render
    with the checkpoint's pipeline, and not to the plain sensor's), and the manifest carries its parameter hash."""
    from dds_export.onnx_export import parameter_hash
    from dds_model.data.checkpoint import load_pipeline, save_checkpoint
    from dds_model.sim.pipeline import DDSPipeline

    sensor = load_sensor(setup["sensor"])
    pipe = DDSPipeline(sensor)
    with torch.no_grad():
        pipe.matcher.beta.fill_(40.0)
    ckpt = save_checkpoint(tmp_path / "ckpt.pt", pipe)
    scenes = tmp_path / "scenes"
    scenes.mkdir()
    shutil.copy(setup["scenes"] / "box.yaml", scenes / "box.yaml")
    out = tmp_path / "out"
    argv = ["render-dataset", "--model", str(ckpt), "--scenes", str(scenes), "--views", "2", "--out", str(out),
            "--workers", "1", "--seed", "3", "--shard-views", "2", "--views-config", str(setup["views"])]  # fmt: skip
    assert main(argv) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    loaded, _, _ = load_pipeline(ckpt)
    assert manifest["model_hash"] == parameter_hash(loaded)
    got = _members(out / manifest["shards"][0]["file"])
    views_cfg = ViewsConfig(look_at_m=(0.0, 0.0, 1.5), distance_m=(1.0, 1.6), azimuth_deg=(-25.0, 25.0),
                            elevation_deg=(0.0, 20.0))  # fmt: skip
    vps = sample_viewpoints(views_cfg, 3, "box", 2)
    class_ids = {c: i for i, c in enumerate(manifest["classes"])}
    box = load_scene(scenes / "box.yaml")
    with_model = dict(view_members(render_view(Simulator(sensor, box, pipeline=loaded), ViewJob("box", 0, vps[0]),
                                               class_ids)))  # fmt: skip
    plain = dict(view_members(render_view(Simulator(sensor, box), ViewJob("box", 0, vps[0]), class_ids)))
    depth = next(n for n in with_model if n.endswith("depth.png") and "gt" not in n)
    assert got[depth] == with_model[depth]
    assert got[depth] != plain[depth]
