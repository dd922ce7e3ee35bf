"""Rooms, camera paths and ray casting of the independent simulator (no dds_model code).

World frame as the project's scene files have it: the first camera's optical frame (x right, y down, z forward), so
"up" is -y. Poses are object (or camera) to world, R = Rz(yaw) Ry(pitch) Rx(roll) from ``rotation_rpy_deg``.
"""

from __future__ import annotations

import math

import numpy as np
import open3d as o3d

SPHERE_RESOLUTION = 64  # facets of ~3 deg: the faceting error of a 0.2 m ball is below 0.1 mm
CYLINDER_RESOLUTION = 96


def _obj(name, primitive, size, translation, rpy=(0.0, 0.0, 0.0), reflectance=0.7) -> dict:
    pose = {"translation": [float(v) for v in translation]}
    if any(rpy):
        pose["rotation_rpy_deg"] = [float(v) for v in rpy]
    return {"name": name, "primitive": primitive, "size": [float(v) for v in size], "pose": pose,
            "material": {"reflectance": float(reflectance)}}  # fmt: skip


def room_a() -> dict:
    """A wall at 2.3 m, a floor 0.4 m below the camera, a box turned 25 deg and a ball, both standing on the floor."""
    return {"objects": [
        _obj("wall", "plane", [8.0, 6.0], [0.0, 0.0, 2.3], reflectance=0.8),
        _obj("floor", "plane", [8.0, 8.0], [0.0, 0.4, 1.6], rpy=[90.0, 0.0, 0.0], reflectance=0.55),
        _obj("box", "box", [0.45, 0.35, 0.4], [-0.4, 0.225, 1.1], rpy=[0.0, 25.0, 0.0], reflectance=0.7),
        _obj("ball", "sphere", [0.2], [0.45, 0.2, 1.6], reflectance=0.85),
    ]}  # fmt: skip


def room_b() -> dict:
    """A wall turned 15 deg, a floor 0.5 m below, a standing cylinder and two boxes, objects at 0.9 to 1.9 m."""
    return {"objects": [
        _obj("wall", "plane", [8.0, 6.0], [0.3, 0.0, 2.7], rpy=[0.0, 15.0, 0.0], reflectance=0.75),
        _obj("floor", "plane", [8.0, 8.0], [0.0, 0.5, 1.8], rpy=[90.0, 0.0, 0.0], reflectance=0.5),
        _obj("pillar", "cylinder", [0.12, 1.0], [0.5, 0.0, 1.9], rpy=[90.0, 0.0, 0.0], reflectance=0.8),
        _obj("crate", "box", [0.5, 0.3, 0.35], [-0.35, 0.35, 1.25], rpy=[0.0, -20.0, 0.0], reflectance=0.65),
        _obj("cube", "box", [0.22, 0.22, 0.22], [0.05, 0.39, 0.9], reflectance=0.85),
    ]}  # fmt: skip


def wall_scene(z_m: float, reflectance: float = 0.8) -> dict:
    """A lone fronto-parallel wall at ``z_m`` (the known-answer scene of the tests)."""
    return {"objects": [_obj("wall", "plane", [12.0, 9.0], [0.0, 0.0, z_m], reflectance=reflectance)]}


ROOMS = {"room_a": room_a, "room_b": room_b}


def axis_rotation(axis, deg: float) -> np.ndarray:
    """The rotation by ``deg`` degrees about ``axis`` (Rodrigues: I + sin a K + (1 - cos a) K^2, K the cross-product
    matrix of the unit axis)."""
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    cross = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    a = math.radians(deg)
    return np.eye(3) + math.sin(a) * cross + (1.0 - math.cos(a)) * cross @ cross


def rotation_rpy(rpy_deg) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll) of (roll, pitch, yaw) in degrees, composed from three axis rotations."""
    roll, pitch, yaw = rpy_deg
    return axis_rotation((0, 0, 1), yaw) @ axis_rotation((0, 1, 0), pitch) @ axis_rotation((1, 0, 0), roll)


def quaternion_xyzw(rot: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w), w >= 0, of a rotation matrix (Shepperd's method)."""
    m = np.asarray(rot, float)
    tr = np.trace(m)
    if tr > 0:
        s = 2.0 * math.sqrt(1.0 + tr)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k])
        q = [0.0] * 4
        q[i], q[j], q[k] = 0.25 * s, (m[j, i] + m[i, j]) / s, (m[k, i] + m[i, k]) / s
        q[3] = (m[k, j] - m[j, k]) / s
    q = np.array(q) / np.linalg.norm(q)
    return -q if q[3] < 0 else q


def camera_path(frames: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """(rotation, translation) camera-to-world of each frame: a pan from -5 to +5 deg with a slight nod, and steps of
    a few cm sideways and back and forth."""
    out = []
    for i in range(frames):
        a = i / max(frames - 1, 1)
        rot = rotation_rpy([1.5 * math.sin(1.3 * i), -5.0 + 10.0 * a, 0.0])
        out.append((rot, np.array([0.25 * (a - 0.5), 0.01 * (i % 2), -0.04 * (i % 3)])))
    return out


def primitive_mesh(obj: dict) -> o3d.geometry.TriangleMesh:
    """The object's primitive as a triangle mesh in world coordinates, centred on its pose (DESIGN 4's geometry)."""
    kind, size = obj["primitive"], obj["size"]
    if kind == "plane":
        w, h = size
        mesh = o3d.geometry.TriangleMesh()
        mesh.vertices = o3d.utility.Vector3dVector([[-w / 2, -h / 2, 0], [w / 2, -h / 2, 0], [w / 2, h / 2, 0],
                                                    [-w / 2, h / 2, 0]])  # fmt: skip
        mesh.triangles = o3d.utility.Vector3iVector([[0, 1, 2], [0, 2, 3]])
    elif kind == "box":
        mesh = o3d.geometry.TriangleMesh.create_box(*size)
        mesh.translate(-np.asarray(size, float) / 2)
    elif kind == "sphere":
        mesh = o3d.geometry.TriangleMesh.create_sphere(size[0], SPHERE_RESOLUTION)
    elif kind == "cylinder":  # open3d's: axis along z, centred
        mesh = o3d.geometry.TriangleMesh.create_cylinder(size[0], size[1], CYLINDER_RESOLUTION, 1)
    else:
        raise ValueError(f"unknown primitive {kind!r}")
    pose = obj.get("pose", {})
    mesh.rotate(rotation_rpy(pose.get("rotation_rpy_deg", [0.0, 0.0, 0.0])), center=(0.0, 0.0, 0.0))
    mesh.translate(np.asarray(pose.get("translation", [0.0, 0.0, 0.0]), float))
    return mesh


class Room:
    """A scene dict put into an open3d RaycastingScene, with each geometry's IR albedo."""

    def __init__(self, scene: dict):
        self.raycaster = o3d.t.geometry.RaycastingScene()
        albedo = []
        for obj in scene["objects"]:
            gid = self.raycaster.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(primitive_mesh(obj)))
            assert gid == len(albedo)
            albedo.append(obj["material"]["reflectance"])
        self.albedo = np.array(albedo + [0.0], np.float32)  # last entry: no hit

    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> dict[str, np.ndarray]:
        """First hits of rays (N, 3) world; ``t`` in units of |dir| (inf: none), world ``normal``, ``albedo``."""
        rays = np.concatenate([np.broadcast_to(origins, dirs.shape), dirs], axis=1).astype(np.float32)
        ans = self.raycaster.cast_rays(o3d.core.Tensor(rays))
        t = ans["t_hit"].numpy()
        gid = ans["geometry_ids"].numpy().astype(np.int64)
        gid = np.where(np.isfinite(t), gid, len(self.albedo) - 1)
        return {"t": t, "normal": ans["primitive_normals"].numpy(), "albedo": self.albedo[gid]}
