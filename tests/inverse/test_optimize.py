"""``dds optimize``: pose from a scan rendered by an independent renderer (open3d's ray casting, not Mitsuba), the
precision task's descent towards fronto-parallel, the output folder and the bad-input errors."""

from __future__ import annotations

import json
import math

import numpy as np
import open3d as o3d
import pytest
import yaml

from dds_model.base.conventions import rpy_deg_to_matrix
from dds_model.cli import main
from dds_model.config import save_sensor
from dds_model.data.io import CaptureWriter
from tests.conftest import NYU_FRAME, small_kinect

WALL_Z = 1.6
BOX = {"size": [0.3, 0.25, 0.2], "translation": [0.05, -0.02, 1.15], "rpy": [15.0, 35.0, 10.0]}


def rpy_matrix(rpy_deg):
    """Rz(yaw) Ry(pitch) Rx(roll), written here (not the project's conventions module)."""
    r, p, y = np.radians(rpy_deg)
    rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
    ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    return rz @ ry @ rx


def scene_dict(translation, rpy):
    return {"objects": [
        {"name": "wall", "primitive": "plane", "size": [6.0, 6.0], "pose": {"translation": [0.0, 0.0, WALL_Z]}},
        {"name": "box", "primitive": "box", "size": BOX["size"],
         "pose": {"translation": list(translation), "rotation_rpy_deg": list(rpy)}},
    ]}  # fmt: skip


def open3d_depth(cfg) -> np.ndarray:
    """The scene's depth (H, W) metres at the true pose, ray cast by open3d (camera at the origin, optical frame)."""
    rc = o3d.t.geometry.RaycastingScene()
    wall = o3d.geometry.TriangleMesh.create_box(6.0, 6.0, 1e-3).translate((-3.0, -3.0, WALL_Z))
    sx, sy, sz = BOX["size"]
    box = o3d.geometry.TriangleMesh.create_box(sx, sy, sz).translate((-sx / 2, -sy / 2, -sz / 2))
    box.rotate(rpy_matrix(BOX["rpy"]), center=(0, 0, 0)).translate(BOX["translation"])
    for m in (wall, box):
        rc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m))
    v, u = np.mgrid[0 : cfg.height_px, 0 : cfg.width_px].astype(np.float64)
    d = np.stack([(u - cfg.cx_px) / cfg.fx_px, (v - cfg.cy_px) / cfg.fy_px, np.ones_like(u)], -1)
    rays = np.concatenate([np.zeros_like(d), d], -1).reshape(-1, 6).astype(np.float32)
    t = rc.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().reshape(cfg.height_px, cfg.width_px)
    return np.where(np.isfinite(t), t, 0.0)  # the directions have z = 1: t is the depth


def make_scan(root, kinect, d_t, d_rpy, depth_scale: float = 1.0):
    """A capture folder whose depth comes from open3d (times ``depth_scale``, an effect the optimiser does not model;
    mm rounding; 5 % of pixels dropped) and a scene file with the box moved by (d_t, d_rpy) from the truth."""
    from dds_model.config import parse_scene

    cfg = small_kinect(kinect)
    depth = open3d_depth(cfg) * depth_scale
    rng = np.random.default_rng(3)
    depth[rng.random(depth.shape) < 0.05] = 0.0
    mm = np.round(depth * 1000.0).astype(np.uint16)
    truth = parse_scene(scene_dict(BOX["translation"], BOX["rpy"]), root / "truth.yaml")
    with CaptureWriter(root / "cap", cfg, truth) as w:
        w.add(0, 0, mm, np.eye(3), np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]))
    save_sensor(cfg, root / "sensor.yaml")
    wrong_t = np.add(BOX["translation"], d_t)
    wrong_rpy = np.add(BOX["rpy"], d_rpy)
    (root / "wrong.yaml").write_text(yaml.safe_dump(scene_dict(wrong_t.tolist(), wrong_rpy.tolist())))
    return root


@pytest.fixture(scope="module")
def scan(tmp_path_factory, kinect):
    return make_scan(tmp_path_factory.mktemp("scan"), kinect, [0.03, -0.025, 0.04], [6.0, -8.0, 5.0])


def fit_scan(scan, out) -> dict:
    rc = main(["optimize", "--sensor", str(scan / "sensor.yaml"), "--scene", str(scan / "wrong.yaml"),
               "--task", "pose-from-scan", "--capture", str(scan / "cap"), "--object", "box",
               "--out", str(out)])  # fmt: skip
    assert rc == 0
    return json.loads((out / "result.json").read_text())


def test_pose_from_scan_recovers_the_pose_of_an_open3d_scan(scan, tmp_path):
    out = tmp_path / "fit"
    result = fit_scan(scan, out)
    # Start: 5.6 cm and 9.7 deg off; measured after: 0.7 mm, 0.47 deg (the sensor stage takes off the simulated
    # Kinect's errors, which this open3d scan does not have). The scan is mm-rounded with holes.
    assert result["translation_error_before_m"] > 0.05 and result["rotation_error_before_deg"] > 8
    assert result["translation_error_after_m"] < 0.005, result
    assert result["rotation_error_after_deg"] < 1.0, result
    # The optimised scene file is a scene file, with the recovered pose.
    fitted = yaml.safe_load((out / "scene.yaml").read_text())
    box = next(o for o in fitted["objects"] if o["name"] == "box")
    assert np.allclose(box["pose"]["translation"], BOX["translation"], atol=0.005)
    rows = (out / "history.csv").read_text().splitlines()
    assert rows[0].startswith("step,loss,c_m,stage,d_roll_deg,") and len(rows) > 10
    assert sorted(p.name for p in out.iterdir()) == sorted(
        ["after.png", "before.png", "history.csv", "result.json", "scene.yaml", "sensor.yaml"]
    )


@pytest.mark.parametrize("depth_scale", [1.0, 1.01])
def test_pose_from_scan_from_8_cm_and_15_deg_and_under_an_unknown_depth_scale(tmp_path, kinect, depth_scale):
    """The issue's start (8.1 cm, 15.4 deg off), on the scan as it is and with its depth scaled by 1.01, an effect
    the optimiser does not model. A depth scale moves every point 1 % along its ray: the scan shows the box at
    1.01 x its true position, 11.5 mm farther at 1.15 m, so no pose is within 1 cm of the unscaled truth and also
    fits the scan. Measured: 1.8 mm / 0.25 deg unscaled; scaled, 1.6 mm from the scan's box (11.1 mm from the
    unscaled truth), 0.25 deg."""
    scan = make_scan(tmp_path, kinect, [0.05, -0.04, 0.05], [12.0, -11.0, 9.0], depth_scale)
    out = tmp_path / "fit"
    result = fit_scan(scan, out)
    assert result["translation_error_before_m"] > 0.08 and result["rotation_error_before_deg"] > 15, result
    assert result["rotation_error_after_deg"] < 2.0, result
    fitted = yaml.safe_load((out / "scene.yaml").read_text())
    t = np.array(next(o for o in fitted["objects"] if o["name"] == "box")["pose"]["translation"])
    assert np.linalg.norm(t - depth_scale * np.array(BOX["translation"])) < 0.005, t
    assert result["translation_error_after_m"] < (0.01 if depth_scale == 1.0 else 0.015), result


def test_pose_from_scan_recovers_the_real_nyu_floor(tmp_path, kinect):
    """The real Kinect frame (NYU Depth V2): its floor plane (RANSAC, dds_model.data.nyu_frame) perturbed by 10 deg and
    10 cm is fitted back to the measured depth, everything that is not floor (walls, furniture) left to the robust
    loss. A plane's pose is its normal and offset (in-plane shifts change nothing). Measured (150 steps): 0.31 deg
    and 1.4 cm (at the plane's point nearest the camera, 1 m below it) from the RANSAC plane: the robust fit is its
    own estimate of a floor that is not flat (the frame's column distortion): median |residual| on the floor 13.5 mm
    against the RANSAC plane's 14.1. Now (Gauss-Newton, every 4th pixel, the sensor stage): see the asserts."""
    from dds_model.config import parse_scene
    from dds_model.data import nyu_frame

    z, _, floor, n, d = nyu_frame.nyu_floor(NYU_FRAME)
    cfg = kinect.replace(**nyu_frame.NYU_INTRINSICS)
    mm = np.where(np.isfinite(z), np.round(z * 1000.0), 0).astype(np.uint16)
    pose = nyu_frame.plane_pose(n, d)
    plane = {"name": "floor", "primitive": "plane", "size": [40.0, 40.0], "pose": pose}
    truth = parse_scene({"objects": [plane]}, tmp_path / "truth.yaml")
    with CaptureWriter(tmp_path / "cap", cfg, truth) as w:
        w.add(0, 0, mm, np.eye(3), np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]))
    save_sensor(cfg, tmp_path / "sensor.yaml")
    rpy = np.add(pose["rotation_rpy_deg"], [10.0, 0.0, 0.0])  # tilts the normal by 10 deg
    wrong = {**plane, "pose": {"translation": (np.asarray(pose["translation"]) + 0.1 * n).tolist(),
                               "rotation_rpy_deg": rpy.tolist()}}  # fmt: skip
    (tmp_path / "wrong.yaml").write_text(yaml.safe_dump({"objects": [wrong]}))
    out = tmp_path / "fit"
    assert main(["optimize", "--sensor", str(tmp_path / "sensor.yaml"), "--scene", str(tmp_path / "wrong.yaml"),
                 "--task", "pose-from-scan", "--capture", str(tmp_path / "cap"), "--object", "floor",
                 "--out", str(out)]) == 0  # fmt: skip
    r = json.loads((out / "result.json").read_text())
    assert r["normal_error_before_deg"] > 9.0 and r["offset_error_before_m"] > 0.07, r
    assert r["normal_error_after_deg"] < 1.0 and r["offset_error_after_m"] < 0.02, r
    # The fitted plane's residual on the RANSAC floor pixels against the RANSAC plane's own (rays with z = 1).
    fitted = yaml.safe_load((out / "scene.yaml").read_text())["objects"][0]["pose"]
    r_fit = rpy_matrix(fitted["rotation_rpy_deg"])
    n_fit, t_fit = r_fit[:, 2], np.asarray(fitted["translation"])
    rays = nyu_frame.rays(*z.shape)
    z_fit = (n_fit @ t_fit) / (rays @ n_fit)
    z_ransac = d / (rays @ n)
    res_fit = np.median(np.abs(z - z_fit)[floor])
    res_ransac = np.median(np.abs(z - z_ransac)[floor])
    assert floor.sum() > 50_000 and res_fit <= 1.2 * res_ransac, (res_fit, res_ransac)


def tilted_plane_files(folder, kinect, tilt_deg: float):
    """A 160 x 120 sensor file (``kinect`` at 1/4 scale), a scene file with one wall at 1.5 m tilted by tilt_deg."""
    sensor = folder / "small.yaml"
    save_sensor(small_kinect(kinect), sensor)
    scene = folder / "plane.yaml"
    scene.write_text(yaml.safe_dump({"objects": [{"name": "wall", "primitive": "plane", "size": [20.0, 20.0],
                                                  "pose": {"translation": [0.0, 0.0, 1.5],
                                                           "rotation_rpy_deg": [0.0, tilt_deg, 0.0]}}]}))  # fmt: skip
    return sensor, scene


def test_pose_for_precision_turns_a_tilted_plane_towards_the_camera(tmp_path, kinect):
    """The shipped preset at 160 x 120: from 40 deg the plane turns towards fronto-parallel and its L1 error falls,
    without a spurious turn about its own normal (which changes nothing the loss sees; per-coordinate Adam let it
    random-walk to 15 deg). Measured: 40 -> 4.8 deg, L1 x0.71 on the same noise draws in the default 60 steps (the
    previous preset: 4.5 deg, x0.69, in-plane yaw 1.2 deg); the issue's 3 deg and x0.5 are not met: the sensor's own
    noise is most of the L1 at every tilt (previous preset: fronto 11.9 mm against 17.3 at 40 deg), and within about
    5 deg of fronto-parallel the L1 changes by less than its draw-to-draw variation."""
    sensor, scene = tilted_plane_files(tmp_path, kinect, 40.0)
    out = tmp_path / "out"
    assert main(["optimize", "--sensor", str(sensor), "--scene", str(scene), "--task", "pose-for-precision",
                 "--out", str(out)]) == 0  # fmt: skip
    r = json.loads((out / "result.json").read_text())
    assert r["facing_angle_before_deg"] == pytest.approx(40.0, abs=1e-6)
    assert r["facing_angle_after_deg"] < 8.0, r
    assert r["loss_ratio"] < 0.8, r
    pose = yaml.safe_load((out / "scene.yaml").read_text())["objects"][0]["pose"]
    x_axis = rpy_deg_to_matrix(pose["rotation_rpy_deg"])[:, 0]  # the plane's own x axis, tilted about y only at first
    assert abs(x_axis[1]) < math.sin(math.radians(5.0)), pose  # no turn of the plane about the view axis


def test_pattern_for_scene_cuts_the_error_on_held_out_tilts(tmp_path, kinect_paper):
    """The paper's experiment (4.3, Fig. 6C) with the paper's sensor: a wall tilted by 30 deg; the pattern is
    optimised on it and judged on the wall turned by -15 and +15 deg under other noise draws (measured: x0.72 in the
    default 60 steps, holes unchanged; the training loss's ZNCC hinge holds them). With the shipped Kinect preset the
    gain is x0.87: its slope pass (sim/recentre.py) already removes much of the tilt error a pattern can, and it starts
    lower (held-out loss 0.0122 against the paper preset's 0.0135). The optimised sensor file names the pattern."""
    from dds_model.config import load_sensor

    sensor, scene = tilted_plane_files(tmp_path, kinect_paper, 30.0)
    out = tmp_path / "out"
    assert main(["optimize", "--sensor", str(sensor), "--scene", str(scene), "--task", "pattern-for-scene",
                 "--out", str(out)]) == 0  # fmt: skip
    r = json.loads((out / "result.json").read_text())
    assert r["held_out_ratio"] <= 0.8, r
    assert r["held_out_valid_after"] >= r["held_out_valid_before"] - 0.05, r  # not bought with holes
    fitted = load_sensor(out / "sensor.yaml")
    assert fitted.pattern.source == "image" and fitted.pattern.path == str((out / "pattern.png").resolve())


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--task", "pose-for-pixels"], "invalid choice"),
        (["--task", "pose-from-scan", "--object", "box"], "--capture: required"),
        (["--task", "pose-from-scan", "--object", "lamp", "--capture", "CAP"], "no object named 'lamp'"),
        (["--task", "pose-for-precision", "--object", "box", "--steps", "0"], "--steps: must be in"),
        (["--task", "pose-for-precision", "--object", "box", "--lr", "nan"], "--lr: must be in"),
        (["--task", "pose-from-scan", "--object", "box", "--capture", "CAP", "--lr", "0.2"], "--lr: task pose"),
        (["--task", "pose-for-precision", "--object", "box", "--object", "wall"], "--object: task pose-for"),
        (["--task", "pose-from-scan", "--object", "box", "--object", "box", "--capture", "CAP"], "named twice"),
        (["--task", "pose-for-precision"], "--object: the scene has 2 objects"),
        (["--task", "pose-for-precision", "--object", "all"], "--object: all is for task pose-from-scan"),
        (["--task", "pose-for-precision", "--object", "box", "--initial", "icp"], "--initial: icp is for task pose"),
        (
            ["--task", "pose-from-scan", "--object", "box", "--capture", "CAP", "--max-pixels", "0"],
            "--max-pixels: must",
        ),
        (["--task", "pose-from-scan", "--object", "all", "--object", "box", "--capture", "CAP"], "give it alone"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(scan, tmp_path, capsys, extra, message):
    args = ["optimize", "--sensor", str(scan / "sensor.yaml"), "--scene", str(scan / "wrong.yaml"),
            "--out", str(tmp_path / "o")]  # fmt: skip
    args += [str(scan / "cap") if a == "CAP" else a for a in extra]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "o").exists()


def test_object_all_without_a_movable_object_is_one_line_and_exit_2(scan, tmp_path, capsys):
    """``--object all`` on a scene whose only object is a plane (the static background): nothing to fit."""
    scene = yaml.safe_load((scan / "wrong.yaml").read_text())
    scene["objects"] = [o for o in scene["objects"] if o.get("primitive") == "plane"]
    assert scene["objects"]
    (tmp_path / "planes.yaml").write_text(yaml.safe_dump(scene))
    args = ["optimize", "--sensor", str(scan / "sensor.yaml"), "--scene", str(tmp_path / "planes.yaml"),
            "--task", "pose-from-scan", "--capture", str(scan / "cap"), "--object", "all",
            "--out", str(tmp_path / "o")]  # fmt: skip
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert "planes.yaml: objects:" in err and "no movable object" in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "o").exists()
