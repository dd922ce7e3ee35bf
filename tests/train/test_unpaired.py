"""``dds train --unpaired``: fitting to real frames of unknown scenes against a discriminator (PixelDA).

The "real" frames come from sensors whose settings the fit is not told, in rooms and at views the synthetic side
never renders: the project's simulator with hidden settings (sigma_n x2, beta x0.6), and the independent simulator of
``tests.diagnosis.indep`` (its own pattern, optics, noise and matcher). What is checked is the issue's: on the first,
each hidden parameter moves most of the way from the nominal and ``dds realism`` between the real set and the
simulation of other views of the real rooms falls to about 0.5; on the second, the fitted noise rises as the
device's does. Then the command: outputs other commands take, a resumed run equal
to an uninterrupted one, and bad input.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch
import yaml

from dds_model.cli import main
from dds_model.config import load_scene, load_sensor, save_sensor
from dds_model.config.parameters import with_values
from dds_model.config.rescale import scaled_sensor
from dds_model.data.checkpoint import load_pipeline, read_checkpoint
from dds_model.dataset.viewpoints import ViewsConfig, sample_viewpoints
from dds_model.sim.pipeline import DDSPipeline
from dds_model.sim.scene import MitsubaScene
from dds_model.studies.realism import RealismOptions, realism
from dds_model.train import unpaired
from dds_model.train.patches import normalise, normalised_patches
from tests.conftest import KINECT, KINECT_PAPER, small_kinect

HIDDEN = {"beta": 9.0, "noise.sigma_n": 0.02}  # the nominal paper preset: beta 15, sigma_n 0.01
VIEWS = ViewsConfig(look_at_m=(0.0, 0.1, 1.6), distance_m=(1.0, 1.8), azimuth_deg=(-35.0, 35.0))
# Views of the independent simulator's rooms (walls at 2.3 and 2.7 m, objects from 0.9 m): from about where its own
# camera path stands.
INDEP_VIEWS = {"look_at_m": [0.0, 0.2, 2.0], "distance_m": [1.7, 2.1], "azimuth_deg": [-12.0, 12.0],
               "elevation_deg": [0.0, 10.0]}  # fmt: skip


def room(seed: int) -> dict:
    """A room of the scene format: a back wall, a floor and five boxes and balls placed by ``seed``."""
    rng = np.random.default_rng(seed)
    objects = [
        {"name": "wall", "primitive": "plane", "size": [8.0, 6.0], "pose": {"translation": [0.0, 0.0, 3.0]},
         "material": {"reflectance": float(rng.uniform(0.6, 0.9))}},
        {"name": "floor", "primitive": "plane", "size": [8.0, 8.0],
         "pose": {"translation": [0.0, 0.6, 1.5], "rotation_rpy_deg": [90.0, 0.0, 0.0]},
         "material": {"reflectance": float(rng.uniform(0.5, 0.8))}},
    ]  # fmt: skip
    for i in range(5):
        x, z, s = rng.uniform(-0.6, 0.6), rng.uniform(1.2, 2.4), rng.uniform(0.1, 0.3)
        pose = {"translation": [x, 0.6 - s / 2, z], "rotation_rpy_deg": [0.0, float(rng.uniform(0, 90)), 0.0]}
        obj = {"primitive": "sphere", "size": [s / 2]} if i % 2 else {"primitive": "box", "size": [s, s, s]}
        obj["pose"] = pose
        objects.append({"name": f"o{i}", **obj, "material": {"reflectance": float(rng.uniform(0.4, 0.9))}})
    return {"objects": objects}


def write_rooms(folder, seeds) -> list:
    folder.mkdir(parents=True, exist_ok=True)
    for s in seeds:
        (folder / f"room_{s}.yaml").write_text(yaml.safe_dump(room(s)))
    return sorted(folder.glob("*.yaml"))


def render_set(sensor, scene_files, folder, views_per_scene: int, seed: int) -> None:
    """Depth PNGs (uint16 mm) of views of each scene, as a device would write them."""
    folder.mkdir(parents=True, exist_ok=True)
    pipe = DDSPipeline(sensor).eval()
    with torch.no_grad():
        for path in scene_files:
            scene = MitsubaScene(load_scene(path))
            for i, vp in enumerate(sample_viewpoints(VIEWS, seed, path.stem, views_per_scene)):
                r = pipe(scene, torch.from_numpy(vp.rotation).float(), torch.from_numpy(vp.translation).float(),
                         generator=torch.Generator().manual_seed(vp.noise_seed))  # fmt: skip
                mm = np.rint(r.depth[0, 0].numpy() * 1000.0).astype(np.uint16)
                assert cv2.imwrite(str(folder / f"{path.stem}_{i:03d}.png"), mm)


@pytest.fixture(scope="module")
def bed(tmp_path_factory):
    """The paper preset at 160 x 120 (nominal), 48 "real" frames of two rooms with HIDDEN's settings, and two other
    rooms for the synthetic side."""
    tmp = tmp_path_factory.mktemp("unpaired")
    nominal = scaled_sensor(load_sensor(KINECT_PAPER), 4)
    save_sensor(nominal, tmp / "nominal.yaml")
    real_rooms = write_rooms(tmp / "real_rooms", (101, 102, 103, 104))
    render_set(with_values(nominal, HIDDEN), real_rooms, tmp / "real", 12, seed=7)
    write_rooms(tmp / "scenes", (201, 202, 203, 204))
    views = tmp / "views.yaml"
    views.write_text(yaml.safe_dump({"look_at_m": list(VIEWS.look_at_m), "distance_m": list(VIEWS.distance_m),
                                     "azimuth_deg": list(VIEWS.azimuth_deg)}))  # fmt: skip
    return {"tmp": tmp, "nominal": tmp / "nominal.yaml", "real": tmp / "real", "real_rooms": real_rooms,
            "scenes": tmp / "scenes", "views": views}  # fmt: skip


def fit(bed, out, *extra) -> int:
    return main(["train", "--unpaired", str(bed["real"]), "--scenes", str(bed["scenes"]),
                 "--views-config", str(bed["views"]),
                 "--sensor", str(bed["nominal"]), "--params", "beta,sigma_n", "--out", str(out), *extra])  # fmt: skip


def test_an_unpaired_fit_recovers_hidden_noise_and_softargmax_and_the_realism_score_falls_to_chance(bed):
    out = bed["tmp"] / "fit.pt"
    assert fit(bed, out, "--steps", "300", "--seed", "0") == 0
    fitted = load_sensor(out.with_name("fit.sensor.yaml"))
    nominal = load_sensor(bed["nominal"])
    way = {
        "beta": (fitted.beta - nominal.beta) / (HIDDEN["beta"] - nominal.beta),
        "sigma_n": (fitted.noise.sigma_n - nominal.noise.sigma_n) / (HIDDEN["noise.sigma_n"] - nominal.noise.sigma_n),
    }
    # Four fit seeds (0 .. 3) on this bed: beta 1.01 .. 1.18 of the way, sigma_n 0.84 .. 1.12, realism 0.49 .. 0.55.
    assert all(0.6 <= w <= 1.4 for w in way.values()), way
    # dds realism: the real set against other views of the real rooms, simulated with the nominal and the fit.
    scores = {}
    for name, sensor in (("nominal", nominal), ("fitted", fitted)):
        render_set(sensor, bed["real_rooms"], bed["tmp"] / f"sim_{name}", 12, seed=8)
        r = realism(RealismOptions(bed["real"], bed["tmp"] / f"sim_{name}", bed["tmp"] / f"realism_{name}"))
        scores[name] = r["accuracy"]
    assert scores["nominal"] >= 0.6 and abs(scores["fitted"] - 0.5) <= 0.05, scores


def test_an_extensions_parameter_is_fitted_too_the_shipped_presets_speckle_shape(bed, tmp_path):
    # The shipped preset (its speckle and read noise, lattice and unit) at 160 x 120, its speckle shape hidden at 3
    # (nominal 8: a relative speckle spread of 0.58 instead of 0.35), the same rooms as above. One run measured
    # with 300 steps: 2.95, dds realism 0.969 -> 0.513.
    nominal = small_kinect(load_sensor(KINECT), 4)
    save_sensor(nominal, tmp_path / "nominal.yaml")
    hidden = with_values(nominal, {"extensions.ir_noise.speckle_shape": 3.0})
    render_set(hidden, bed["real_rooms"], tmp_path / "real", 12, seed=7)
    assert main(["train", "--unpaired", str(tmp_path / "real"), "--scenes", str(bed["scenes"]),
                 "--views-config", str(bed["views"]), "--sensor", str(tmp_path / "nominal.yaml"),
                 "--params", "ir_noise.speckle_shape", "--out", str(tmp_path / "fit.pt"),
                 "--steps", "150"]) == 0  # fmt: skip
    k = load_sensor(tmp_path / "fit.sensor.yaml").extensions["ir_noise"]["speckle_shape"]
    assert 0.6 <= (8.0 - k) / (8.0 - 3.0) <= 1.4, k


def test_the_discriminator_sees_the_patches_dds_realism_scores():
    # The torch normalisation (the fit's, differentiable) against the numpy one (dds realism's), on patches with
    # holes, slopes, a depth edge and noise, drawn here.
    rng = np.random.default_rng(3)
    k, p = 6, 32
    v, u = np.mgrid[0:p, 0:p]
    depth = np.stack([1.0 + 0.5 * i + 0.01 * u + 0.02 * v + rng.normal(0, 0.003, (p, p)) for i in range(k)])
    depth[2, :, 20:] += 0.4  # an edge: clipped
    depth[rng.random(depth.shape) < 0.2] = 0.0  # holes
    want = np.stack([normalise(d) for d in depth])
    flat = torch.from_numpy(depth.reshape(k * p, p))  # the patches stacked as one frame
    valid = flat > 0
    got = normalised_patches(flat, valid, valid.double(), np.arange(k) * p, np.zeros(k, np.int64))
    assert np.abs(got.numpy() - want).max() < 1e-5


def test_the_generator_loss_reaches_the_sensor_parameters(bed):
    # One G step's gradient: finite and non-zero in both fitted coordinates (through the patches, the matcher and
    # the capture), so the fit is not moved by D's noise alone.
    sensor = load_sensor(bed["nominal"])
    pipe = DDSPipeline(sensor)
    fp = unpaired.FitParams(pipe, ["beta", "sigma_n"])
    scene = MitsubaScene(load_scene(sorted(bed["scenes"].glob("*.yaml"))[0]))
    vp = sample_viewpoints(VIEWS, 0, "g", 1)[0]
    torch.manual_seed(0)
    disc = unpaired.PatchClassifier()
    sim, _ = unpaired.simulated_patches(pipe, scene, unpaired.View(0, vp), 32, 5)
    torch.nn.functional.softplus(-disc(sim)).mean().backward()
    fp.pull_grads()
    grads = [c.grad for *_, c in fp.entries]
    assert all(g is not None and math.isfinite(float(g)) and float(g) != 0.0 for g in grads), grads


def test_the_outputs_load_as_a_model_and_a_sensor_file(bed, tmp_path):
    out = tmp_path / "short.pt"
    assert fit(bed, out, "--steps", "4", "--log-every", "2") == 0
    ck = read_checkpoint(out)
    assert ck["meta"]["kind"] == unpaired.META_KIND and [h["step"] for h in ck["meta"]["history"]] == [2, 4]
    pipe, _, _ = load_pipeline(out)
    assert isinstance(pipe, DDSPipeline)
    sensor = load_sensor(out.with_name("short.sensor.yaml"))
    assert sensor.width_px == 160 and sensor.noise.sigma_n > 0
    assert main(["export", str(out), "--out", str(tmp_path / "short.onnx")]) == 0  # what the node and datasets load
    assert (tmp_path / "short.onnx").stat().st_size > 0


def test_a_resumed_run_ends_where_an_uninterrupted_one_does(bed, tmp_path, monkeypatch):
    args = ("--steps", "6", "--log-every", "2", "--seed", "4")
    assert fit(bed, tmp_path / "whole.pt", *args) == 0
    step = unpaired._step

    def interrupted(*a, **k):
        if a[9]["step"] == 4:  # state["step"]: killed after the checkpoint of step 4
            raise KeyboardInterrupt
        return step(*a, **k)

    monkeypatch.setattr(unpaired, "_step", interrupted)
    assert fit(bed, tmp_path / "cut.pt", *args) != 0  # the command reports the interrupt and exits
    monkeypatch.setattr(unpaired, "_step", step)
    assert read_checkpoint(tmp_path / "cut.pt")["meta"]["train_state"]["step"] == 4
    assert fit(bed, tmp_path / "cut.pt", *args, "--resume") == 0
    whole, cut = (read_checkpoint(tmp_path / f"{n}.pt")["meta"] for n in ("whole", "cut"))
    assert cut["fitted"] == whole["fitted"] and cut["history"] == whole["history"]


def _png(path, image) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), image)


@pytest.mark.parametrize(
    "case", ["no_frames", "mixed_sizes", "not_depth", "no_scenes", "both", "no_scenes_option", "extension_off"]
)
def test_bad_input_is_one_line_exit_2_and_writes_nothing(bed, tmp_path, capsys, case):
    real, scenes = tmp_path / "real", bed["scenes"]
    real.mkdir()
    if case == "mixed_sizes":
        _png(real / "a.png", np.full((120, 160), 1500, np.uint16))
        _png(real / "b.png", np.full((60, 80), 1500, np.uint16))
    elif case == "not_depth":
        _png(real / "a.png", np.full((120, 160, 3), 100, np.uint8))
    elif case != "no_frames":
        real = bed["real"]
    if case == "no_scenes":
        scenes = tmp_path / "empty_scenes"
        scenes.mkdir()
    out = tmp_path / "o.pt"
    params = "pattern_blur.sigma_px" if case == "extension_off" else "sigma_n"  # the paper preset has no blur on
    argv = ["train", "--unpaired", str(real), "--sensor", str(bed["nominal"]), "--params", params, "--out", str(out)]
    argv += [] if case == "no_scenes_option" else ["--scenes", str(scenes)]
    argv += [str(bed["real"])] if case == "both" else []
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "error:" in err[0], err
    assert not out.exists() and not list(tmp_path.glob("o*"))


def test_on_the_independent_simulators_frames_the_fitted_noise_rises(tmp_path):
    # "Real" frames of a device the project did not write (tests.diagnosis.indep: its own dot pattern, optics,
    # speckle, shot and read noise, hard ZNCC matcher with parabola refinement) with 2.2 x its nominal read noise
    # (11.2 counts against 5), in room_a along its own camera path; the synthetic side renders room_b only. The
    # paper preset's sigma_n must rise well above its nominal (4 runs, frame and fit seeds 0 .. 3: x2.3 .. x4.2).
    # dds realism is not asserted: it stayed at 0.81 .. 0.88 before and after the fit in those runs (the
    # discriminator tells this device apart by what sigma_n cannot change; docs/realism.md).
    from tests.diagnosis.indep.device import Device
    from tests.diagnosis.indep.geometry import ROOMS, Room, camera_path
    from tests.diagnosis.indep_sim import nominal_sensor

    doc = nominal_sensor("kinect_v1_paper", 2)  # 320 x 240
    (tmp_path / "nominal.yaml").write_text(yaml.safe_dump(doc))
    nominal = load_sensor(tmp_path / "nominal.yaml")
    device = Device(doc, {"ir_noise": {"speckle_shape": 4.54, "read_sigma_counts": 10.0}})
    room, rng = Room(ROOMS["room_a"]()), np.random.default_rng(11)
    (tmp_path / "real").mkdir()
    for i, (rot, t) in enumerate(camera_path(24)):
        assert cv2.imwrite(str(tmp_path / "real" / f"{i:03d}.png"), device.frame(room, rot, t, 0.0, rng)["depth_mm"])
    (tmp_path / "rooms").mkdir()
    (tmp_path / "rooms" / "room_b.yaml").write_text(yaml.safe_dump(ROOMS["room_b"]()))
    views = tmp_path / "views.yaml"
    views.write_text(yaml.safe_dump(INDEP_VIEWS))
    assert main(["train", "--unpaired", str(tmp_path / "real"), "--scenes", str(tmp_path / "rooms"),
                 "--views-config", str(views), "--sensor", str(tmp_path / "nominal.yaml"), "--params", "sigma_n",
                 "--out", str(tmp_path / "fit.pt"), "--steps", "150", "--seed", "0"]) == 0  # fmt: skip
    fitted = load_sensor(tmp_path / "fit.sensor.yaml")
    assert fitted.noise.sigma_n >= 1.5 * nominal.noise.sigma_n, fitted.noise.sigma_n


def test_a_task_file_is_called_on_every_simulated_view_and_a_bad_one_is_one_line(bed, tmp_path, capsys):
    # PixelDA's task network as the user's own loss: called with each view's SimResult and Viewpoint.
    log = tmp_path / "calls.txt"
    task = tmp_path / "task.py"
    task.write_text(f"""
def task_loss(result, view):
    with open({str(log)!r}, "a") as f:
        f.write(f"{{tuple(result.depth.shape)}} {{view.rotation.shape}}\\n")
    return result.depth.mean() * 0.0
""")
    assert fit(bed, tmp_path / "t.pt", "--steps", "3", "--views-per-step", "2", "--task", str(task)) == 0
    assert log.read_text().splitlines() == ["(1, 1, 120, 160) (3, 3)"] * 6
    capsys.readouterr()
    (tmp_path / "no_loss.py").write_text("x = 1\n")
    for bad in (tmp_path / "missing.py", tmp_path / "no_loss.py"):
        assert fit(bed, tmp_path / "u.pt", "--steps", "1", "--task", str(bad)) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and ("--task" in err[0] or "task_loss" in err[0]), err
        assert not (tmp_path / "u.pt").exists()
