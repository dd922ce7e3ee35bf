"""Scenes: open3d meshes and primitives (scene file objects) merged into one Mitsuba 3 mesh for ray tracing.

All objects go into a single Mitsuba mesh; the face index of a hit tells the object (``face_object``), whose
reflectance the trace kernel gathers per hit. Objects can be moved by torch tensors with gradients (``ObjectMotion``:
a translation, a rotation about the object's origin and a scale, per object; or a plain (N_obj, 3) translation): the
vertex positions are then computed in torch and set inside a ``dr.wrap``-ed function, so Mitsuba's AD carries
d(hit point)/d(vertex) back into torch and on to the motion's parameters (docs/inverse.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import drjit as dr
import mitsuba as mi
import numpy as np
import open3d as o3d
import torch

from dds_model.base.conventions import rpy_deg_to_matrix, rpy_deg_to_matrix_torch
from dds_model.base.errors import ConfigError
from dds_model.config import SceneConfig, SceneObject

MITSUBA_VARIANT = "llvm_ad_rgb"
# Who traces a frame's rays: "mitsuba" (the reference, the only one with gradients, the default), "open3d" (Embree
# through open3d's RaycastingScene: the same hits, no gradients) or "auto": open3d wherever nothing the trace reads
# requires grad (no object motion, and grad mode off or no pose tensor that requires grad), Mitsuba otherwise.
# Mitsuba stays the default: its one fused kernel (both rays, the camera-frame outputs) takes about as long as open3d's
# two casts alone on 2 cores (docs/bench.md), so open3d buys no time here.
TRACERS = ("auto", "mitsuba", "open3d")
SPHERE_RESOLUTION = 64  # open3d sphere resolution: facets subtend < 3 degrees, depth error < 0.1 % of r
CYLINDER_RESOLUTION = 96
MESH_SUFFIXES = (".ply", ".obj", ".stl", ".off", ".gltf", ".glb")  # what open3d reads


def ensure_variant() -> None:
    """Select the Mitsuba variant once (``llvm_ad_rgb`` on CPU)."""
    if mi.variant() != MITSUBA_VARIANT:
        mi.set_variant(MITSUBA_VARIANT)


def _box_mesh(sx: float, sy: float, sz: float) -> o3d.geometry.TriangleMesh:
    # open3d's create_box puts a corner at the origin; ours is centred, as the scene contract says.
    m = o3d.geometry.TriangleMesh.create_box(sx, sy, sz, create_uv_map=True)
    m.translate((-sx / 2, -sy / 2, -sz / 2))
    return m


def _plane_mesh(w: float, h: float) -> o3d.geometry.TriangleMesh:
    v = np.array([[-w / 2, -h / 2, 0], [w / 2, -h / 2, 0], [w / 2, h / 2, 0], [-w / 2, h / 2, 0]], dtype=np.float64)
    f = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32)
    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(f))
    # Texture coordinates as OBJ files and open3d hold them ((0, 0) the image's bottom-left corner, v up): u along
    # the plane's x, v against its y (y is down in the scene frame), so an image on a wall facing the camera stands
    # upright.
    uv = np.stack([(v[:, 0] + w / 2) / w, 1.0 - (v[:, 1] + h / 2) / h], axis=1)
    m.triangle_uvs = o3d.utility.Vector2dVector(uv[f.reshape(-1)])
    return m


def _under(path: str, folder: Path) -> bool:
    try:
        Path(path).resolve().relative_to(folder.resolve())
        return True
    except ValueError:
        return False


def object_mesh(obj: SceneObject, source: str, index: int) -> o3d.geometry.TriangleMesh:
    """The open3d mesh of one scene object, in the world frame.

    Raises:
        ConfigError: ``objects[index].mesh`` when the mesh cannot be read, has no faces or non-finite vertices.
    """
    field = f"objects[{index}].mesh"

    def fail(problem: str) -> ConfigError:
        # A mesh outside the scene file's folder may be any file on the machine: its error says no more than a
        # missing file's would (parse_scene's), so a scene file cannot probe what exists elsewhere.
        if obj.mesh is not None and not _under(obj.mesh, Path(source).parent):
            return ConfigError(source, field, f"cannot read mesh {obj.mesh} (no such file, or not a file)")
        return ConfigError(source, field, f"{problem}: {obj.mesh}")

    if obj.primitive == "plane":
        mesh = _plane_mesh(*obj.size)
    elif obj.primitive == "box":
        mesh = _box_mesh(*obj.size)
    elif obj.primitive == "sphere":
        mesh = o3d.geometry.TriangleMesh.create_sphere(obj.size[0], resolution=SPHERE_RESOLUTION, create_uv_map=True)
    elif obj.primitive == "cylinder":
        # open3d's cylinder runs along z from -h/2 to h/2, as the scene contract wants.
        mesh = o3d.geometry.TriangleMesh.create_cylinder(
            obj.size[0], obj.size[1], resolution=CYLINDER_RESOLUTION, create_uv_map=True
        )
    else:
        if Path(obj.mesh).suffix.lower() not in MESH_SUFFIXES:
            raise fail(f"not a mesh file ({', '.join(MESH_SUFFIXES)})")
        mesh = o3d.io.read_triangle_mesh(obj.mesh)
        if len(mesh.triangles) == 0:
            raise fail("mesh has no faces")
        mesh.scale(obj.scale, center=(0.0, 0.0, 0.0))
    v = np.asarray(mesh.vertices)
    if not np.all(np.isfinite(v)):
        raise fail("mesh has non-finite (NaN or inf) vertices")
    f = np.asarray(mesh.triangles)
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise fail("mesh faces index missing vertices")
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


@dataclass(frozen=True)
class FaceColors:
    """The RGB albedo of every face of a SceneGeometry (docs/formats.md, "Colour"): per corner, or from a texture."""

    corner_color: np.ndarray  # (F, 3, 3) float32 RGB in 0..1 at each corner (used where face_texture is -1)
    corner_uv: np.ndarray  # (F, 3, 2) float32 texture coordinates as OBJ files hold them: (0, 0) bottom-left, v up
    face_texture: np.ndarray  # (F,) int64 index into textures, -1: none
    # (H, W, 3) float32 RGB in 0..1, stored upside down as open3d's TriangleMesh.textures are (its OBJ reader flips
    # each image), so that row v H of the array is texture coordinate v.
    textures: tuple[np.ndarray, ...]


DEFAULT_COLOR = (0.8, 0.8, 0.8)  # an object with no colour of its own: light grey


def _read_texture(path: str, source: str, field: str) -> np.ndarray:
    image = cv2.imread(path, cv2.IMREAD_COLOR)
    if image is None:
        raise ConfigError(source, field, f"cannot read texture {path} (not an image file)")
    return np.ascontiguousarray(image[::-1, :, ::-1], dtype=np.float32) / 255.0  # RGB, flipped as open3d's


def _object_colors(obj: SceneObject, mesh: o3d.geometry.TriangleMesh, source: str, index: int, textures: list):
    """(corner colours (F, 3, 3), corner uvs (F, 3, 2), face texture (F,)) of one object, appending to ``textures``:
    the scene file's texture, else its colour, else the mesh's own textures, else its vertex colours, else grey."""
    faces = np.asarray(mesh.triangles, dtype=np.int64)
    n = len(faces)
    has_uv = mesh.has_triangle_uvs() and len(mesh.triangle_uvs) == 3 * n
    uv = np.zeros((n, 3, 2), dtype=np.float32)
    if has_uv:
        uv = np.asarray(mesh.triangle_uvs, dtype=np.float32).reshape(n, 3, 2)
    color = np.broadcast_to(np.float32(obj.color or DEFAULT_COLOR), (n, 3, 3)).copy()
    tex = np.full(n, -1, dtype=np.int64)
    if obj.texture is not None:
        field = f"objects[{index}].material.texture"
        if not has_uv:
            raise ConfigError(source, field, "the mesh has no texture coordinates to map the texture with")
        textures.append(_read_texture(obj.texture, source, field))
        tex[:] = len(textures) - 1
    elif obj.color is not None:
        pass
    elif has_uv and any(np.asarray(t).ndim >= 2 for t in mesh.textures):  # (has_textures(): False if one is empty)
        own = [np.asarray(t) for t in mesh.textures]
        ids = np.asarray(mesh.triangle_material_ids, dtype=np.int64) if mesh.has_triangle_material_ids() else \
            np.zeros(n, dtype=np.int64)  # fmt: skip
        for k, t in enumerate(own):
            if t.ndim >= 2:  # open3d's OBJ reader puts an empty image first for the material without a texture
                rgb = t[:, :, :3] if t.ndim == 3 else np.repeat(t[:, :, None], 3, axis=2)
                textures.append(np.ascontiguousarray(rgb, dtype=np.float32) / 255.0)
                tex[ids == k] = len(textures) - 1
    elif mesh.has_vertex_colors():
        color = np.asarray(mesh.vertex_colors, dtype=np.float32)[faces]
    return color, uv, tex


def face_colors(scene: SceneConfig) -> FaceColors:
    """The RGB albedo of the merged geometry's faces, in ``scene_geometry``'s face order.

    Raises:
        ConfigError: ``objects[i].material.texture`` when the texture cannot be read or the mesh has no texture
            coordinates.
    """
    colors, uvs, texs, textures = [], [], [], []
    for i, obj in enumerate(scene.objects):
        c, uv, t = _object_colors(obj, object_mesh(obj, scene.source, i), scene.source, i, textures)
        colors.append(c)
        uvs.append(uv)
        texs.append(t)
    return FaceColors(np.concatenate(colors), np.concatenate(uvs), np.concatenate(texs), tuple(textures))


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
class ObjectMotion:
    """A motion of each object relative to its scene-file pose, as torch tensors (any may require grad).

    Vertex v of object i, at its file pose with origin o_i (the pose's translation), moves to
    o_i + translation_i + scale_i R(rotation_rpy_deg_i) (v - o_i): a rotation about the object's own origin in world
    axes, applied after the file's rotation, and a scale about the origin. The object's new pose is then
    (R(rotation) R_file, o + translation), its size (or mesh scale) times ``scale``.

    Fields (None: no such motion): translation (N_obj, 3) metres, world frame; rotation_rpy_deg (N_obj, 3) degrees
    (rpy_deg_to_matrix's convention); scale (N_obj,) > 0.
    """

    translation: torch.Tensor | None = None
    rotation_rpy_deg: torch.Tensor | None = None
    scale: torch.Tensor | None = None

    def vertices(self, base: torch.Tensor, origin: torch.Tensor, vertex_object: torch.Tensor) -> torch.Tensor:
        """Moved (V, 3) float32 vertices from the file pose's ``base`` (V, 3), per-object ``origin`` (N_obj, 3)."""
        o = origin[vertex_object]
        v = base - o
        if self.rotation_rpy_deg is not None:
            r = rpy_deg_to_matrix_torch(self.rotation_rpy_deg.to(torch.float32))[vertex_object]  # (V, 3, 3)
            v = (r @ v[:, :, None])[:, :, 0]
        if self.scale is not None:
            v = v * self.scale.to(torch.float32)[vertex_object][:, None]
        v = v + o
        if self.translation is not None:
            v = v + self.translation.to(torch.float32)[vertex_object]
        return v


@dataclass(frozen=True)
class CameraHits:
    """What the camera's rays and the emitter's shadow rays hit, in the camera optical frame, flat over pixels (N,)."""

    points: torch.Tensor  # (N, 3) hit points V, metres (0 where no hit)
    normals: torch.Tensor  # (N, 3) geometric normals (0 where no hit)
    hit: torch.Tensor  # (N,) bool
    reflectance: torch.Tensor  # (N,) IR albedo of the surface hit (0 where no hit)
    occluder_z: torch.Tensor  # (N,) z_hat: camera-frame depth of the first surface on the emitter's ray to V (0: none)


class MitsubaScene:
    """A scene file turned into a Mitsuba 3 scene, traced from the IR camera and from the emitter.

    Args:
        scene: the scene file.
        tracer: one of ``TRACERS``: who traces frames (``trace_camera``; "auto": open3d where no gradient is needed).
    """

    KEY = "dds_scene.vertex_positions"

    def __init__(self, scene: SceneConfig, tracer: str = "mitsuba"):
        if tracer not in TRACERS:
            raise ValueError(f"tracer: must be one of {', '.join(TRACERS)}; got {tracer!r}")
        ensure_variant()
        self.tracer = tracer
        self._raycasting = None  # open3d's scene, built on the first trace that uses it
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
        self.origins = torch.tensor([o.pose.translation for o in scene.objects], dtype=torch.float32).reshape(-1, 3)
        self.face_reflectance = mi.Float(g.reflectance[g.face_object])  # per face, gathered at each hit
        self._moved = False

    @property
    def num_objects(self) -> int:
        return len(self.geometry.names)

    def uses_open3d(self, rotation, translation, offsets=None) -> bool:
        """Whether ``trace_camera`` traces these arguments with open3d (``tracer``; "auto": when no gradient can
        flow through the trace: no object motion, and grad mode off or no pose tensor requiring grad)."""
        if self.tracer != "auto":
            if self.tracer == "open3d" and offsets is not None:
                raise ValueError("tracer open3d: moves no objects (offsets); use tracer mitsuba or auto")
            return self.tracer == "open3d"
        if offsets is not None:
            return False
        poses = (t for t in (rotation, translation) if isinstance(t, torch.Tensor))
        return not (torch.is_grad_enabled() and any(t.requires_grad for t in poses))

    def raycasting_scene(self) -> o3d.t.geometry.RaycastingScene:
        """open3d's Embree scene of the file pose's triangles (built once)."""
        if self._raycasting is None:
            rs = o3d.t.geometry.RaycastingScene()
            rs.add_triangles(o3d.core.Tensor(self.geometry.vertices), o3d.core.Tensor(self.geometry.faces))
            self._raycasting = rs
        return self._raycasting

    def trace_camera(self, rays: torch.Tensor, rotation, translation, baseline_m: float, offsets=None) -> CameraHits:
        """Trace the camera's rays and the emitter's shadow rays (one Dr.Jit kernel), results in the camera frame.

        Args:
            rays: (N, 3) ray directions in the camera optical frame (any length).
            rotation: (3, 3) camera optical frame to world. translation: (3,) camera centre, world frame, metres.
            baseline_m: the emitter's offset along the camera's +x (it shares the camera's orientation).
            offsets: optional ObjectMotion, or (N_obj, 3) translations added to each object's vertices (world frame,
                metres); when its tensors require grad, the returned points carry gradients through Mitsuba's AD.
        Returns:
            CameraHits.
        """
        if self.uses_open3d(rotation, translation, offsets):
            return trace_open3d(self.raycasting_scene(), self.geometry, rays, rotation, translation, baseline_m)
        # Rebuilding Mitsuba's BVH costs more than the trace: only touch the vertices when they move (or move back).
        verts = None
        if offsets is not None:
            motion = offsets if isinstance(offsets, ObjectMotion) else ObjectMotion(translation=offsets)
            verts = motion.vertices(self.base_vertices, self.origins, self.vertex_object).reshape(-1).contiguous()
            self._moved = True
        elif self._moved:
            verts = self.base_vertices.reshape(-1).contiguous()
            self._moved = False
        pose = torch.cat([rotation.to(torch.float32).reshape(9), translation.to(torch.float32).reshape(3)])
        d = rays.to(torch.float32).reshape(-1).contiguous()
        points, normals, valid, refl, occ_z = _trace_wrapped(self, verts, d, pose, float(baseline_m))
        return CameraHits(points.view(-1, 3), normals.view(-1, 3), valid > 0.5, refl, occ_z)


def _components(flat, idx):
    return tuple(dr.gather(mi.Float, flat, idx * 3 + k) for k in range(3))


def _interleave(x, y, z, n: int):
    """(x0, y0, z0, x1, ...) from three evaluated arrays of width n: a cheap kernel of width 3n."""
    i = dr.arange(mi.UInt32, 3 * n)
    ray, comp = i // 3, i % 3
    return dr.select(comp == 0, dr.gather(mi.Float, x, ray), dr.select(comp == 1, dr.gather(mi.Float, y, ray),
                                                                      dr.gather(mi.Float, z, ray)))  # fmt: skip


@dr.wrap(source="torch", target="drjit")
def _trace_wrapped(ms: MitsubaScene, verts, rays, pose, baseline_m):
    # Inside Dr.Jit: move the vertices (so AD reaches them), rotate the rays to the world, trace camera rays, then
    # rays from the emitter towards V, and express V, its normal and z_hat in the camera frame: one kernel.
    if verts is not None:
        ms.params[MitsubaScene.KEY] = verts.array
        ms.params.update()
    n_rays = dr.width(rays.array) // 3
    ro = _components(rays.array, dr.arange(mi.UInt32, n_rays))
    rot = [[dr.gather(mi.Float, pose.array, mi.UInt32(3 * i + j)) for j in range(3)] for i in range(3)]
    t = mi.Point3f(*(dr.gather(mi.Float, pose.array, mi.UInt32(9 + i)) for i in range(3)))
    dw = mi.Vector3f(*(rot[i][0] * ro[0] + rot[i][1] * ro[1] + rot[i][2] * ro[2] for i in range(3)))
    e = mi.Point3f(*(t[i] + rot[i][0] * baseline_m for i in range(3)))
    si = ms.scene.ray_intersect(mi.Ray3f(t, dr.normalize(dw)), ray_flags=mi.RayFlags.Minimal, coherent=True)
    valid = si.is_valid()
    p = dr.select(valid, si.p, mi.Point3f(0.0))
    to_p = p - e
    dist = dr.norm(to_p)
    dist = dr.select(valid & (dist > 0), dist, 1.0)
    si2 = ms.scene.ray_intersect(mi.Ray3f(e, to_p / dist), ray_flags=mi.RayFlags.Minimal, coherent=False)
    # A shadow ray that misses (grazing numerical miss) means nothing occludes V: its occluder is V itself.
    t2 = dr.select(si2.is_valid(), si2.t, dr.detach(dist))
    n = dr.select(valid, si.n, mi.Vector3f(0.0))
    # World -> camera: x_cam_j = sum_i R_ij (x - t)_i.
    pc = [dr.select(valid, sum(rot[i][j] * (p[i] - t[i]) for i in range(3)), 0.0) for j in range(3)]
    nc = [sum(rot[i][j] * n[i] for i in range(3)) for j in range(3)]
    # The emitter shares the camera's orientation: z_hat (its ray's first hit, camera z) is z * t2 / |V - e|.
    occ_z = dr.select(valid, t2 / dist * pc[2], 0.0)
    refl = dr.select(valid, dr.gather(mi.Float, ms.face_reflectance, si.prim_index, valid), 0.0)
    hit = mi.Float(valid)
    # One kernel for all: handed back to torch one by one, each output would otherwise be its own kernel, tracing
    # every ray again (ten traces per frame: 35 ms instead of 6 at 640 x 480 on 2 cores).
    dr.eval(*pc, *nc, hit, refl, occ_z)
    points, normals = _interleave(*pc, n_rays), _interleave(*nc, n_rays)
    dr.eval(points, normals)
    return points, normals, hit, refl, occ_z


def _cast(rs: o3d.t.geometry.RaycastingScene, origin: np.ndarray, directions: np.ndarray) -> dict:
    rays = np.empty((len(directions), 6), dtype=np.float32)
    rays[:, :3], rays[:, 3:] = origin, directions
    return rs.cast_rays(o3d.core.Tensor.from_numpy(rays))


def _rotate(x: np.ndarray, rot: np.ndarray, transpose: bool) -> np.ndarray:
    # (N, 3) rows times rot (x @ rot) or rot's transpose, by components: no BLAS call, whose threads, waking on a
    # loaded 2-core machine, cost more than the product.
    r = rot if transpose else rot.T  # out_j = sum_i x_i r[j, i]
    return np.stack([x[:, 0] * r[j, 0] + x[:, 1] * r[j, 1] + x[:, 2] * r[j, 2] for j in range(3)], axis=1)


def trace_open3d(rs, geometry: SceneGeometry, rays: torch.Tensor, rotation, translation, baseline_m) -> CameraHits:
    """``MitsubaScene.trace_camera``'s rays traced by open3d's Embree scene (no gradients): the same computation in
    float32 (world rays normalised, the emitter's ray towards V, a shadow ray that misses occluded by V itself).

    The arithmetic runs in numpy, one thread: torch's thread pool would wake after each trace, which on a shared
    2-core machine costs tens of ms per operation.

    Args:
        rs: the scene's ``raycasting_scene()``; geometry: its triangles (per-face reflectance).
        rays, rotation, translation, baseline_m: as for ``trace_camera``.
    """
    rot = torch.as_tensor(rotation).detach().to(torch.float32).reshape(3, 3).numpy()
    t = torch.as_tensor(translation).detach().to(torch.float32).reshape(3).numpy()
    dw = _rotate(rays.detach().to(torch.float32).reshape(-1, 3).numpy(), rot, transpose=True)
    dw /= np.sqrt(np.einsum("ij,ij->i", dw, dw))[:, None]
    first = _cast(rs, t, dw)
    t_hit = first["t_hit"].numpy()
    valid = np.isfinite(t_hit)
    p = np.where(valid[:, None], t + dw * np.where(valid, t_hit, np.float32(0))[:, None], np.float32(0))
    e = t + rot[:, 0] * np.float32(baseline_m)
    to_p = p - e
    dist = np.sqrt(np.einsum("ij,ij->i", to_p, to_p))
    dist = np.where(valid & (dist > 0), dist, np.float32(1))
    t2 = _cast(rs, e, to_p / dist[:, None])["t_hit"].numpy()
    t2 = np.where(np.isfinite(t2), t2, dist)
    pc = np.where(valid[:, None], _rotate(p - t, rot, transpose=False), np.float32(0))  # x_cam_j = sum_i R_ij x_i
    nc = _rotate(np.where(valid[:, None], first["primitive_normals"].numpy(), np.float32(0)), rot, transpose=False)
    occ_z = np.where(valid, t2 / dist * pc[:, 2], np.float32(0))
    prim = np.where(valid, first["primitive_ids"].numpy(), 0)
    refl = np.where(valid, geometry.reflectance[geometry.face_object[prim]], np.float32(0))
    f32 = [torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32)) for x in (pc, nc, refl, occ_z)]
    return CameraHits(f32[0], f32[1], torch.from_numpy(valid), f32[2], f32[3])


def trace_object_index(ms: MitsubaScene, rays: torch.Tensor, rotation, translation) -> np.ndarray:
    """The object each camera ray hits first: the per-pixel instance map of a frame (no gradients).

    The rays are traced exactly as ``MitsubaScene.trace_camera`` traces them (same rotation to the world in Dr.Jit,
    same normalisation, same ``coherent`` flag), so a pixel has an object here exactly where it has a hit there.

    Args:
        ms: the scene (its vertices as the last trace left them).
        rays: (N, 3) ray directions in the camera optical frame (any length).
        rotation: (3, 3) camera optical frame to world. translation: (3,) camera centre, world frame, metres.
    Returns:
        (N,) int64: the index of the object (``ms.config.objects``) hit, -1 where the ray hits nothing.
    """
    pose = torch.cat([torch.as_tensor(rotation, dtype=torch.float32).reshape(9),
                      torch.as_tensor(translation, dtype=torch.float32).reshape(3)])  # fmt: skip
    d = mi.Float(rays.detach().to(torch.float32).reshape(-1).contiguous().numpy())
    p = mi.Float(pose.numpy())
    n_rays = dr.width(d) // 3
    ro = _components(d, dr.arange(mi.UInt32, n_rays))
    rot = [[dr.gather(mi.Float, p, mi.UInt32(3 * i + j)) for j in range(3)] for i in range(3)]
    t = mi.Point3f(*(dr.gather(mi.Float, p, mi.UInt32(9 + i)) for i in range(3)))
    dw = mi.Vector3f(*(rot[i][0] * ro[0] + rot[i][1] * ro[1] + rot[i][2] * ro[2] for i in range(3)))
    si = ms.scene.ray_intersect(mi.Ray3f(t, dr.normalize(dw)), ray_flags=mi.RayFlags.Minimal, coherent=True)
    valid = np.asarray(si.is_valid(), dtype=bool)
    prim = np.asarray(si.prim_index, dtype=np.int64)
    out = np.full(n_rays, -1, dtype=np.int64)
    out[valid] = ms.geometry.face_object[prim[valid]]
    return out
