"""Scenes: open3d meshes and primitives (scene file objects) merged into one Mitsuba 3 mesh for ray tracing.

All objects go into a single Mitsuba mesh; the face index of a hit tells the object (``face_object``), which gives its
reflectance. Object translations can be torch tensors with gradients: the vertex positions are then moved inside a
``dr.wrap``-ed function so Mitsuba's AD carries d(hit point)/d(translation) back into torch (DESIGN section 11).
"""

from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np
import open3d as o3d
import torch

from dds_model.config import SceneConfig, SceneObject
from dds_model.conventions import rpy_deg_to_matrix
from dds_model.errors import ConfigError

MITSUBA_VARIANT = "llvm_ad_rgb"
SPHERE_RESOLUTION = 64  # open3d sphere resolution: facets subtend < 3 degrees, depth error < 0.1 % of r
CYLINDER_RESOLUTION = 96


def ensure_variant() -> None:
    """Select the Mitsuba variant once (``llvm_ad_rgb`` on CPU)."""
    if mi.variant() != MITSUBA_VARIANT:
        mi.set_variant(MITSUBA_VARIANT)


def _box_mesh(sx: float, sy: float, sz: float) -> o3d.geometry.TriangleMesh:
    # open3d's create_box puts a corner at the origin; ours is centred, as the scene contract says.
    m = o3d.geometry.TriangleMesh.create_box(sx, sy, sz)
    m.translate((-sx / 2, -sy / 2, -sz / 2))
    return m


def _plane_mesh(w: float, h: float) -> o3d.geometry.TriangleMesh:
    v = np.array([[-w / 2, -h / 2, 0], [w / 2, -h / 2, 0], [w / 2, h / 2, 0], [-w / 2, h / 2, 0]], dtype=np.float64)
    f = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32)
    return o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(f))


def object_mesh(obj: SceneObject, source: str, index: int) -> o3d.geometry.TriangleMesh:
    """The open3d mesh of one scene object, in the world frame.

    Raises:
        ConfigError: ``objects[index].mesh`` when the mesh cannot be read, has no faces or non-finite vertices.
    """
    field = f"objects[{index}].mesh"
    if obj.primitive == "plane":
        mesh = _plane_mesh(*obj.size)
    elif obj.primitive == "box":
        mesh = _box_mesh(*obj.size)
    elif obj.primitive == "sphere":
        mesh = o3d.geometry.TriangleMesh.create_sphere(obj.size[0], resolution=SPHERE_RESOLUTION)
    elif obj.primitive == "cylinder":
        # open3d's cylinder runs along z from -h/2 to h/2, as the scene contract wants.
        mesh = o3d.geometry.TriangleMesh.create_cylinder(obj.size[0], obj.size[1], resolution=CYLINDER_RESOLUTION)
    else:
        mesh = o3d.io.read_triangle_mesh(obj.mesh)
        if len(mesh.triangles) == 0:
            raise ConfigError(source, field, f"mesh has no faces: {obj.mesh}")
        mesh.scale(obj.scale, center=(0.0, 0.0, 0.0))
    v = np.asarray(mesh.vertices)
    if not np.all(np.isfinite(v)):
        raise ConfigError(source, field, f"mesh has non-finite (NaN or inf) vertices: {obj.mesh}")
    f = np.asarray(mesh.triangles)
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ConfigError(source, field, f"mesh faces index missing vertices: {obj.mesh}")
    r = rpy_deg_to_matrix(obj.pose.rotation_rpy_deg)
    mesh.rotate(r, center=(0.0, 0.0, 0.0))
    mesh.translate(obj.pose.translation)
    return mesh


@dataclass(frozen=True)
class SceneGeometry:
    """All objects' triangles merged, world frame (float32 vertices, metres)."""

    vertices: np.ndarray  # (V, 3) float32
    faces: np.ndarray  # (F, 3) uint32
    face_object: np.ndarray  # (F,) int64 object index of each face
    vertex_object: np.ndarray  # (V,) int64 object index of each vertex
    reflectance: np.ndarray  # (N_obj,) float32 IR albedo
    names: tuple[str, ...]


def scene_geometry(scene: SceneConfig) -> SceneGeometry:
    """Merge the scene's objects into one triangle soup."""
    verts, faces, fobj, vobj = [], [], [], []
    offset = 0
    for i, obj in enumerate(scene.objects):
        m = object_mesh(obj, scene.source, i)
        v = np.asarray(m.vertices, dtype=np.float32)
        f = np.asarray(m.triangles, dtype=np.int64) + offset
        verts.append(v)
        faces.append(f)
        fobj.append(np.full(len(f), i, dtype=np.int64))
        vobj.append(np.full(len(v), i, dtype=np.int64))
        offset += len(v)
    return SceneGeometry(
        vertices=np.concatenate(verts),
        faces=np.concatenate(faces).astype(np.uint32),
        face_object=np.concatenate(fobj),
        vertex_object=np.concatenate(vobj),
        reflectance=np.array([o.reflectance for o in scene.objects], dtype=np.float32),
        names=tuple(o.name for o in scene.objects),
    )


@dataclass(frozen=True)
class RayHits:
    """Primary hits and emitter-side occluder distances, world frame, flat over rays (N,)."""

    points: torch.Tensor  # (N, 3) hit points V (0 where no hit)
    normals: torch.Tensor  # (N, 3) geometric normals
    hit: torch.Tensor  # (N,) bool
    face: torch.Tensor  # (N,) int64 face index (0 where no hit)
    occluder_t: torch.Tensor  # (N,) distance from the emitter to the first surface towards V
    emitter_dist: torch.Tensor  # (N,) distance from the emitter to V


class MitsubaScene:
    """A scene file turned into a Mitsuba 3 scene, traced from the IR camera and from the emitter."""

    KEY = "dds_scene.vertex_positions"

    def __init__(self, scene: SceneConfig):
        ensure_variant()
        self.config = scene
        self.geometry = g = scene_geometry(scene)
        mesh = mi.Mesh("dds_scene", len(g.vertices), len(g.faces), has_vertex_normals=False)
        mp = mi.traverse(mesh)
        mp["vertex_positions"] = mi.Float(g.vertices.ravel())
        mp["faces"] = mi.UInt32(g.faces.ravel())
        mp.update()
        self.scene = mi.load_dict({"type": "scene", "dds_scene": mesh})
        self.params = mi.traverse(self.scene)
        self.base_vertices = torch.from_numpy(g.vertices)
        self.vertex_object = torch.from_numpy(g.vertex_object)
        self.face_object = torch.from_numpy(g.face_object)
        self.reflectance = torch.from_numpy(g.reflectance)
        self._moved = False

    @property
    def num_objects(self) -> int:
        return len(self.geometry.names)

    def trace(self, origin: torch.Tensor, dirs: torch.Tensor, emitter: torch.Tensor, offsets=None) -> RayHits:
        """Trace primary rays and the emitter's shadow rays.

        Args:
            origin: (3,) camera centre, world frame, metres.
            dirs: (N, 3) ray directions, world frame (any length).
            emitter: (3,) emitter centre, world frame.
            offsets: optional (N_obj, 3) translations added to each object's vertices (world frame, metres); when it
                requires grad, the returned points carry gradients through Mitsuba's AD.
        Returns:
            RayHits.
        """
        # Rebuilding Mitsuba's BVH costs more than the trace: only touch the vertices when they move (or move back).
        verts = None
        if offsets is not None:
            verts = (self.base_vertices + offsets.to(torch.float32)[self.vertex_object]).reshape(-1).contiguous()
            self._moved = True
        elif self._moved:
            verts = self.base_vertices.reshape(-1).contiguous()
            self._moved = False
        o = origin.to(torch.float32).reshape(3)
        e = emitter.to(torch.float32).reshape(3)
        d = dirs.to(torch.float32).reshape(-1).contiguous()
        px, py, pz, nx, ny, nz, valid, face, t2, dist = _trace_wrapped(self, verts, o, d, e)
        # Misses were already zeroed (emitter_dist set to 1) inside Dr.Jit.
        return RayHits(
            points=torch.stack([px, py, pz], -1),
            normals=torch.stack([nx, ny, nz], -1),
            hit=valid > 0.5,
            face=face.to(torch.int64),
            occluder_t=t2,
            emitter_dist=dist,
        )


@dr.wrap(source="torch", target="drjit")
def _trace_wrapped(ms: MitsubaScene, verts, origin, dirs, emitter):
    # Inside Dr.Jit: move the vertices (so AD reaches them), trace camera rays, then rays from the emitter towards V.
    if verts is not None:
        ms.params[MitsubaScene.KEY] = verts.array
        ms.params.update()
    n = dr.width(dirs.array) // 3
    idx = dr.arange(mi.UInt32, n)
    dv = mi.Vector3f(
        dr.gather(mi.Float, dirs.array, idx * 3),
        dr.gather(mi.Float, dirs.array, idx * 3 + 1),
        dr.gather(mi.Float, dirs.array, idx * 3 + 2),
    )
    o = mi.Point3f(*(dr.gather(mi.Float, origin.array, mi.UInt32(k)) for k in range(3)))
    e = mi.Point3f(*(dr.gather(mi.Float, emitter.array, mi.UInt32(k)) for k in range(3)))
    si = ms.scene.ray_intersect(mi.Ray3f(o, dr.normalize(dv)), ray_flags=mi.RayFlags.Minimal, coherent=True)
    valid = si.is_valid()
    p = dr.select(valid, si.p, mi.Point3f(0.0))
    to_p = p - e
    dist = dr.norm(to_p)
    dist = dr.select(valid & (dist > 0), dist, 1.0)
    si2 = ms.scene.ray_intersect(mi.Ray3f(e, to_p / dist), ray_flags=mi.RayFlags.Minimal, coherent=False)
    # A shadow ray that misses (grazing numerical miss) means nothing occludes V: its occluder is V itself.
    t2 = dr.select(valid, dr.select(si2.is_valid(), si2.t, dr.detach(dist)), 0.0)
    n = dr.select(valid, si.n, mi.Vector3f(0.0))
    face = dr.select(valid, si.prim_index, 0)
    out = p.x, p.y, p.z, n.x, n.y, n.z, mi.Float(valid), face, t2, dist
    # One kernel for all outputs: handed back to torch one by one, each would otherwise be its own kernel, tracing
    # every ray again (ten traces per frame, 35 ms instead of 6 ms at 640 x 480 on 2 cores).
    dr.eval(*out)
    return out
