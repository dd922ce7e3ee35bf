"""pose-from-scan cases: scans made by ``dds simulate`` (the shipped Kinect preset at 1 / scale of 640 x 480, its own
noise seed; the test uses 320 x 240), starts 8 .. 10 cm and 15 .. 20 deg off, and open3d's point-to-plane ICP from the
same start for comparison.

``python -m tests.inverse.scan_cases [--scale 2 --max-pixels 76800] [--scan-seed 8]`` prints the table (DDS against
ICP, cm / deg per case, and the fit's CPU seconds).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d
import yaml

SCAN_SEED = 7  # dds simulate's noise seed for the scans (the optimiser draws its own, seed 0 and 1)
WALL = {"name": "wall", "primitive": "plane", "size": [6.0, 6.0], "pose": {"translation": [0.0, 0.0, 1.3]}}
TABLE_SIZE = (1.2, 0.04, 0.7)
TABLE_TOP_Y = 0.35  # the table's top face (y down), before the tilt
# The table scenes are seen from a camera looking down: the whole scene (table, wall, object) turned about the
# camera's x axis (as a camera pitched down by this angle sees it), so the table's top faces the camera.
TABLE_TILT_DEG = 20.0
BOX_SIZE = (0.3, 0.25, 0.2)


def rpy_matrix(rpy_deg) -> np.ndarray:
    """Rz(yaw) Ry(pitch) Rx(roll), written here (not the project's conventions module)."""
    r, p, y = np.radians(rpy_deg)
    rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
    ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    return rz @ ry @ rx


def matrix_rpy(r: np.ndarray) -> list[float]:
    pitch = math.asin(max(-1.0, min(1.0, -r[2, 0])))
    return [math.degrees(math.atan2(r[2, 1], r[2, 2])), math.degrees(pitch), math.degrees(math.atan2(r[1, 0], r[0, 0]))]


def axis_angle(axis, degrees) -> np.ndarray:
    k = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    a = math.radians(degrees)
    return np.eye(3) + math.sin(a) * kx + (1 - math.cos(a)) * kx @ kx


def bracket_mesh() -> o3d.geometry.TriangleMesh:
    """An asymmetric mesh (no turn maps it onto itself): an L of two slabs with a block on one side, 0.28 m."""
    parts = [((0.28, 0.05, 0.2), (0.0, 0.0, 0.0)), ((0.28, 0.2, 0.05), (0.0, -0.2, 0.15)),
             ((0.08, 0.08, 0.08), (0.2, -0.08, 0.0))]  # fmt: skip
    mesh = o3d.geometry.TriangleMesh()
    for size, corner in parts:
        mesh += o3d.geometry.TriangleMesh.create_box(*size).translate(corner)
    return mesh.translate(-mesh.get_axis_aligned_bounding_box().get_center())


@dataclass(frozen=True)
class Case:
    name: str
    obj: str  # "box" or "bracket"
    support: str  # "wall" or "table"
    rpy: tuple[float, float, float]  # true rotation
    xz: tuple[float, float]  # true x and z (y from the support)
    start_seed: int  # draws the start's direction
    offset_m: float
    turn_deg: float
    turn_axis: tuple[float, float, float] | None = None  # the object's own axis to turn the start about; None: random


CASES = (
    Case("box-wall-1", "box", "wall", (10.0, 30.0, 5.0), (0.05, 0.85), 1, 0.09, 17.0),
    Case("box-table-1", "box", "table", (0.0, 35.0, 0.0), (-0.05, 0.9), 2, 0.08, 15.0),
    Case("box-table-2", "box", "table", (0.0, -25.0, 0.0), (0.08, 0.9), 3, 0.10, 20.0),
    Case("bracket-wall-1", "bracket", "wall", (15.0, -30.0, 10.0), (-0.05, 0.85), 4, 0.09, 18.0),
    Case("bracket-wall-2", "bracket", "wall", (-20.0, 25.0, -5.0), (0.06, 0.8), 5, 0.10, 16.0),
    Case("bracket-table-1", "bracket", "table", (0.0, 30.0, 0.0), (0.0, 0.9), 6, 0.085, 19.0),
)


def _object(case: Case, mesh_path: Path, rotation: np.ndarray, translation) -> dict:
    pose = {"translation": [float(v) for v in translation], "rotation_rpy_deg": matrix_rpy(rotation)}
    if case.obj == "box":
        return {"name": "object", "primitive": "box", "size": list(BOX_SIZE), "pose": pose}
    return {"name": "object", "mesh": mesh_path.name, "pose": pose, "material": {"reflectance": 0.7}}


def true_pose(case: Case) -> tuple[np.ndarray, np.ndarray]:
    r = rpy_matrix(case.rpy)
    if case.support == "wall":
        return r, np.array([case.xz[0], -0.02, case.xz[1]])
    # Resting on the table: the lowest vertex (largest y) on its top face; then the scene's tilt.
    v = (np.asarray(model_mesh(case).vertices) @ r.T)[:, 1].max()
    t = tilt(case)
    return t @ r, t @ np.array([case.xz[0], TABLE_TOP_Y - v, case.xz[1]])


def model_mesh(case: Case) -> o3d.geometry.TriangleMesh:
    if case.obj == "box":
        return o3d.geometry.TriangleMesh.create_box(*BOX_SIZE).translate(-np.asarray(BOX_SIZE) / 2)
    return bracket_mesh()


def start_pose(case: Case) -> tuple[np.ndarray, np.ndarray]:
    r, t = true_pose(case)
    rng = np.random.default_rng(case.start_seed)
    d, axis = rng.normal(size=3), rng.normal(size=3)
    if case.turn_axis is not None:
        axis = r @ np.asarray(case.turn_axis, dtype=np.float64)
    return axis_angle(axis, case.turn_deg) @ r, t + case.offset_m * d / np.linalg.norm(d)


def tilt(case: Case) -> np.ndarray:
    return rpy_matrix((TABLE_TILT_DEG if case.support == "table" else 0.0, 0.0, 0.0))


def scene_dict(case: Case, mesh_path: Path, rotation, translation) -> dict:
    objects = [WALL]
    if case.support == "table":
        t = tilt(case)
        table = {"name": "table", "primitive": "box", "size": list(TABLE_SIZE), "material": {"reflectance": 0.6},
                 "pose": {"translation": (t @ [0.0, TABLE_TOP_Y + TABLE_SIZE[1] / 2, 0.95]).tolist(),
                          "rotation_rpy_deg": matrix_rpy(t)}}  # fmt: skip
        objects.append(table)
    return {"objects": [*objects, _object(case, mesh_path, rotation, translation)]}


def build(case: Case, root: Path, sensor_path: Path, scan_seed: int = SCAN_SEED) -> Path:
    """``root``: the mesh, truth.yaml, start.yaml and cap/ (dds simulate of the truth, noise seed ``scan_seed``)."""
    from dds_model.cli import main

    root.mkdir(parents=True, exist_ok=True)
    mesh_path = root / "bracket.ply"
    if case.obj == "bracket":
        o3d.io.write_triangle_mesh(str(mesh_path), bracket_mesh())
    (root / "truth.yaml").write_text(yaml.safe_dump(scene_dict(case, mesh_path, *true_pose(case))))
    (root / "start.yaml").write_text(yaml.safe_dump(scene_dict(case, mesh_path, *start_pose(case))))
    assert main(["simulate", "--sensor", str(sensor_path), "--scene", str(root / "truth.yaml"),
                 "--out", str(root / "cap"), "--seed", str(scan_seed)]) == 0  # fmt: skip
    return root


def pose_errors(case: Case, rotation, translation) -> tuple[float, float]:
    """(translation error cm, rotation error deg) against the truth."""
    r, t = true_pose(case)
    c = (np.trace(r.T @ rotation) - 1) / 2
    return float(np.linalg.norm(np.asarray(translation) - t) * 100), math.degrees(math.acos(max(-1.0, min(1.0, c))))


def scan_points(cap: Path, case: Case | None = None) -> np.ndarray:
    """The capture's frame 0 as points (camera at the origin, optical frame = world), metres, nearer than 2 m and
    (given the case) more than 5 cm in front of its wall (the wall's plane, so that ICP cannot slide the object's
    back face along it)."""
    from dds_model.data.io import read_capture

    c = read_capture(cap)
    z = c.depth_mm(0).astype(np.float64) / 1000.0
    s = c.sensor
    v, u = np.mgrid[0 : z.shape[0], 0 : z.shape[1]].astype(np.float64)
    pts = np.stack([(u - s.cx_px) / s.fx_px * z, (v - s.cy_px) / s.fy_px * z, z], -1).reshape(-1, 3)
    keep = (pts[:, 2] > 0) & (pts[:, 2] < 2.0)
    if case is not None:
        normal = tilt(case) @ np.array([0.0, 0.0, 1.0])
        keep &= pts @ normal < normal @ (tilt(case) @ np.asarray(WALL["pose"]["translation"])) - 0.05
    return pts[keep]


def icp(case: Case, root: Path) -> tuple[np.ndarray, np.ndarray]:
    """open3d point-to-plane ICP from the start: the scan's points nearer than 2 m and off the wall against the
    whole object model (5000 points sampled on it, its faces' normals), 10 cm correspondences, 60 iterations.
    (The model against the scan, with the scan's estimated normals, ran away by metres in these cases.)"""
    r0, t0 = start_pose(case)
    model = model_mesh(case).rotate(r0, center=(0, 0, 0)).translate(t0)
    o3d.utility.random.seed(0)
    target = model.sample_points_uniformly(5000, use_triangle_normal=True)
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scan_points(root / "cap", case)))
    reg = o3d.pipelines.registration
    res = reg.registration_icp(source, target, 0.1, np.eye(4), reg.TransformationEstimationPointToPlane(),
                               reg.ICPConvergenceCriteria(max_iteration=60))  # fmt: skip
    t = np.linalg.inv(np.asarray(res.transformation))  # scan -> model, inverted: moves the model onto the scan
    return t[:3, :3] @ r0, t[:3, :3] @ t0 + t[:3, 3]


def fitted_pose(out: Path) -> tuple[np.ndarray, np.ndarray]:
    obj = next(o for o in yaml.safe_load((out / "scene.yaml").read_text())["objects"] if o["name"] == "object")
    return rpy_matrix(obj["pose"]["rotation_rpy_deg"]), np.asarray(obj["pose"]["translation"])


def run_case(case: Case, root: Path, sensor_path: Path, extra=(), scan_seed: int = SCAN_SEED) -> dict:
    """Build the case, fit it with dds optimize and with ICP; the errors of both, the result.json and the fit's
    CPU seconds (this process's, user + system)."""
    import resource

    from dds_model.cli import main

    build(case, root, sensor_path, scan_seed)
    before = resource.getrusage(resource.RUSAGE_SELF)
    out = root / "fit"
    rc = main(["optimize", "--sensor", str(sensor_path), "--scene", str(root / "start.yaml"), "--task",
               "pose-from-scan", "--capture", str(root / "cap"), "--object", "object", "--out", str(out),
               *extra])  # fmt: skip
    after = resource.getrusage(resource.RUSAGE_SELF)
    assert rc == 0
    cpu = after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime
    return {"case": case.name, "start": pose_errors(case, *start_pose(case)),
            "dds": pose_errors(case, *fitted_pose(out)), "icp": pose_errors(case, *icp(case, root)),
            "result": json.loads((out / "result.json").read_text()), "cpu_s": cpu}  # fmt: skip


def small_sensor_file(path: Path, scale: int = 4) -> Path:
    """The shipped kinect_v1 preset at 1 / ``scale`` of its 640 x 480 (4: 160 x 120), its lattice's depths kept,
    without its unit's distortion (the fit models the sensor's expected response, ``SensorConfig.expected_response``;
    the cases' scans are of that sensor, so the bounds measure the pose fit, not a unit's pattern)."""
    from dds_model.config import load_sensor, save_sensor
    from dds_model.config.rescale import scaled_sensor

    preset = load_sensor(Path(__file__).resolve().parents[2] / "configs" / "sensors" / "kinect_v1.yaml")
    save_sensor(scaled_sensor(preset.expected_response(), scale, scale_lattice=True), path)
    return path


if __name__ == "__main__":
    import argparse
    import tempfile

    ap = argparse.ArgumentParser(description="the pose-from-scan cases against open3d's ICP, as a table")
    ap.add_argument("cases", nargs="*", help="case names (default: all)")
    ap.add_argument("--scale", type=int, default=4, help="1 / scale of the preset's 640 x 480 (4: 160 x 120)")
    ap.add_argument("--scan-seed", type=int, default=SCAN_SEED, help="dds simulate's noise seed for the scans")
    ap.add_argument("--max-pixels", help="dds optimize's --max-pixels (76800: a 320 x 240 frame whole)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        sensor = small_sensor_file(Path(tmp) / "small.yaml", args.scale)
        print("| case | start cm / deg | DDS cm / deg | ICP cm / deg | converged | CPU s |")
        print("|---|---|---|---|---|---|")
        for case in CASES:
            if args.cases and case.name not in args.cases:
                continue
            extra = ["--max-pixels", args.max_pixels] if args.max_pixels else []
            r = run_case(case, Path(tmp) / case.name, sensor, extra, scan_seed=args.scan_seed)
            f = "{0:.2f} / {1:.2f}".format
            print(f"| {r['case']} | {f(*r['start'])} | {f(*r['dds'])} | {f(*r['icp'])} | {r['result']['converged']} "
                  f"| {r['cpu_s']:.1f} |", flush=True)  # fmt: skip
