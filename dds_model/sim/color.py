"""The RGB camera beside the IR camera (docs/formats.md, "Colour"): Mitsuba 3 traces its view of the scene, a simple
shading model colours it, and the depth is registered to it.

Shading (no gradients, no noise): a surface of RGB albedo a seen at a point p is a x (ambient + (1 - ambient) x
max(0, n . l) x visible), where n is the face's normal turned towards the camera, l the unit vector from p to the
scene's point light and ``visible`` whether the light reaches p (a shadow ray; with the default headlight at the
colour camera every point the camera sees is lit). The albedo is the object's colour, its vertex colours
interpolated over the face, or its texture sampled bilinearly at the interpolated texture coordinates. Values are
display values (no gamma), written as 8-bit RGB; pixels that see nothing are black.

Registration (``register_depth``): every valid depth pixel's footprint is deprojected with its depth, moved into the
colour camera's frame and projected; the colour pixels whose centres it covers take its value (the device's lattice;
the nearest depth wins), pixels no depth lands on are 0 (holes), as OpenNI's and librealsense's registration keep
the depth values.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from dds_model.base.conventions import MM_PER_M, pixel_rays_optical, rpy_deg_to_matrix
from dds_model.config import ColorConfig
from dds_model.sim.scene import FaceColors, MitsubaScene, face_colors

SHADOW_OFFSET_M = 1e-4  # a shadow ray starts this far towards the light, off the surface it leaves
U8_MAX = 255
# Neighbouring depth pixels at slightly different depths shift by different parallaxes, leaving slivers between their
# footprints (f_c t (1/z1 - 1/z2): 0.0375 px for one 1/8 px step of the Kinect's lattice, at any depth); each footprint
# grows by this much, so that a jump of up to two or three lattice steps (noise) leaves no crack and a depth step of
# about 1.7 cm at 1.5 m (0.1 px z^2 / (f_c t)) or more leaves an occlusion hole.
FOOTPRINT_MARGIN_PX = 0.1


def color_pose(color: ColorConfig, rotation: np.ndarray, translation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The colour camera's pose (optical frame to world: (3, 3), (3,)) from the IR camera's."""
    r_ir, t_ir = np.asarray(rotation, dtype=np.float64), np.asarray(translation, dtype=np.float64)
    r_c = rpy_deg_to_matrix(color.rotation_rpy_deg)
    return r_ir @ r_c, r_ir @ np.asarray(color.translation_m, dtype=np.float64) + t_ir


def color_rays(color: ColorConfig) -> np.ndarray:
    """(H x W, 3) float64 ray directions through the colour pixels' centres, its optical frame (z = 1)."""
    c = color
    return pixel_rays_optical(c.width_px, c.height_px, c.fx_px, c.fy_px, c.cx_px, c.cy_px).reshape(-1, 3).numpy()


def _trace(ms: MitsubaScene, origin: np.ndarray, dirs: np.ndarray, light: np.ndarray | None):
    """(t, face index, barycentrics b1 b2, lit) of rays from ``origin``; ``lit`` from shadow rays towards ``light``
    (None: every hit lit)."""
    d = mi.Vector3f(*(mi.Float(np.ascontiguousarray(dirs[:, k], dtype=np.float32)) for k in range(3)))
    o = mi.Point3f(*(float(x) for x in origin))
    pi = ms.scene.ray_intersect_preliminary(mi.Ray3f(o, dr.normalize(d)), coherent=True)
    valid = pi.is_valid()
    lit = mi.Bool(valid)
    if light is not None:
        p = o + dr.normalize(d) * pi.t
        to_l = mi.Point3f(*(float(x) for x in light)) - p
        dist = dr.norm(to_l)
        # dr.select, not dr.maximum: LLVM's x86 back end cannot select the fmaximum Dr.Jit emits for it.
        w = to_l / dr.select(dist > 1e-12, dist, 1e-12)
        reach = dist - 2 * SHADOW_OFFSET_M
        shadow = mi.Ray3f(p + w * SHADOW_OFFSET_M, w, dr.select(reach > 0, reach, 0.0))
        lit = valid & ~ms.scene.ray_test(shadow, valid)
    dr.eval(pi.t, pi.prim_index, pi.prim_uv, valid, lit)
    ok = np.asarray(valid, dtype=bool)
    t = np.where(ok, np.asarray(pi.t), np.inf)
    uv = np.stack([np.asarray(pi.prim_uv.x), np.asarray(pi.prim_uv.y)], axis=-1)
    return t, np.asarray(pi.prim_index, dtype=np.int64), uv, ok, np.asarray(lit, dtype=bool)


def _bilinear(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(N, 3) samples of an (H, W, 3) image at texture coordinates (N, 2): (u W, v H) in the array's rows and columns
    (``FaceColors.textures`` are stored upside down, so this is OBJ's v up), repeating."""
    h, w = image.shape[:2]
    x = np.mod(uv[:, 0], 1.0) * w - 0.5
    y = np.mod(uv[:, 1], 1.0) * h - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    x0, y0 = x0.astype(np.int64), y0.astype(np.int64)
    xs, ys = np.mod([x0, x0 + 1], w), np.mod([y0, y0 + 1], h)
    top = image[ys[0], xs[0]] * (1 - fx) + image[ys[0], xs[1]] * fx
    bottom = image[ys[1], xs[0]] * (1 - fx) + image[ys[1], xs[1]] * fx
    return top * (1 - fy) + bottom * fy


def albedo_at(colors: FaceColors, face: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """(N, 3) RGB albedo at hits on ``face`` (N,) with barycentrics (b1, b2): p = (1 - b1 - b2) p0 + b1 p1 + b2 p2."""
    corners = colors.corner_color
    out = corners[:, 0][face]  # one colour per face: a gather (most objects)
    varies = (np.abs(corners - corners[:, :1]).max(axis=(1, 2)) > 0)[face]
    tex = colors.face_texture[face]
    if varies.any() or (tex >= 0).any():
        w = np.stack([1.0 - bary[:, 0] - bary[:, 1], bary[:, 0], bary[:, 1]], axis=-1)[:, :, None]  # (N, 3, 1)
        if varies.any():
            out[varies] = (corners[face[varies]] * w[varies]).sum(axis=1)
        for k, image in enumerate(colors.textures):
            at = tex == k
            if at.any():
                uv = (colors.corner_uv[face[at]] * w[at]).sum(axis=1)
                out[at] = _bilinear(image, uv)
    return out


class ColorCamera:
    """Renders the RGB camera's image of a scene (module docstring's shading model).

    Args:
        ms: the scene, as the IR camera traces it (its faces' colours are read once, here).
        color: the sensor's colour camera.
    """

    def __init__(self, ms: MitsubaScene, color: ColorConfig):
        self.ms, self.color = ms, color
        self.colors = face_colors(ms.config)
        g = ms.geometry
        tri = g.vertices[g.faces.astype(np.int64)].astype(np.float64)  # (F, 3, 3)
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        self.normals = (n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)).astype(np.float32)
        rays = color_rays(color)
        self.rays = (rays / np.linalg.norm(rays, axis=1, keepdims=True)).astype(np.float32)
        self.lighting = ms.config.lighting

    def render(self, rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 RGB seen from the colour camera of an IR camera at this pose (optical frame to world)."""
        r, t = color_pose(self.color, rotation, translation)
        d = self.rays @ r.T.astype(np.float32)  # unit directions, world frame
        light = None if self.lighting.light_position_m is None else np.asarray(self.lighting.light_position_m)
        dist, face, bary, valid, lit = _trace(self.ms, t, d, light)
        face = np.where(valid, face, 0)
        n = self.normals[face]
        cos_view = np.einsum("ij,ij->i", n, d)
        if light is None:  # the light at the camera: l = -d, on the side the camera sees
            diffuse = np.abs(cos_view)
        else:
            to_l = (light - t).astype(np.float32) - d * np.where(valid, dist, 0.0).astype(np.float32)[:, None]
            to_l /= np.maximum(np.linalg.norm(to_l, axis=1, keepdims=True), np.float32(1e-12))
            # n turned towards the camera (against d), then Lambert's cosine where the light is seen.
            diffuse = np.maximum(-np.sign(cos_view) * np.einsum("ij,ij->i", n, to_l), 0.0) * lit
        a = np.float32(self.lighting.ambient)
        shade = np.where(valid, (a + (1 - a) * diffuse) * np.float32(U8_MAX), np.float32(0.0))  # black: no hit
        rgb = albedo_at(self.colors, face, bary) * shade[:, None]
        np.clip(rgb, 0.0, U8_MAX, out=rgb)
        rgb += 0.5  # then truncation rounds (the values are >= 0)
        return rgb.astype(np.uint8).reshape(self.color.height_px, self.color.width_px, 3)


def _to_color(u, v, z, fx, fy, cx, cy, color: ColorConfig, r_c) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Colour-image coordinates (x, y) and depth of IR pixel coordinates (u, v) at depth z (metres)."""
    t = color.translation_m
    q = ((u - cx) * (z / fx) - t[0], (v - cy) * (z / fy) - t[1], z - t[2])  # p_ir - t, by components
    # R^T (p - t): component j is sum_i R_ij q_i (skipped for the identity, the calibration's rotation).
    p = q if np.array_equal(r_c, np.eye(3)) else [r_c[0, j] * q[0] + r_c[1, j] * q[1] + r_c[2, j] * q[2]
                                                  for j in range(3)]  # fmt: skip
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / p[2]
        return p[0] * inv * color.fx_px + color.cx_px, p[1] * inv * color.fy_px + color.cy_px, p[2]


def register_depth(depth_mm: np.ndarray, fx: float, fy: float, cx: float, cy: float, color: ColorConfig) -> np.ndarray:
    """The depth image (H, W) uint16 mm of the IR camera (intrinsics fx, fy, cx, cy) registered to the colour camera:
    (H_c, W_c) uint16 mm, the values kept, 0 where no depth lands.

    Each depth pixel covers the colour pixels whose centres fall inside its footprint (its corners (u -+ 0.5,
    v -+ 0.5) projected with its depth): neighbouring footprints tile the colour image, so a surface seen by both
    cameras has no holes whatever the two focal lengths (each grown by ``FOOTPRINT_MARGIN_PX``, so that the lattice's
    depth steps leave none either); the nearest depth wins.
    """
    h, w = depth_mm.shape
    v, u = np.indices((h, w), dtype=np.float64)
    ok = depth_mm > 0
    u, v, values = u[ok], v[ok], depth_mm[ok].astype(np.int64)
    z = values / MM_PER_M
    r_c = rpy_deg_to_matrix(color.rotation_rpy_deg)
    # Two opposite corners bound the footprint unless the colour camera is rotated (then all four).
    corners = ((-0.5, -0.5), (0.5, 0.5)) if np.array_equal(r_c, np.eye(3)) else \
        ((-0.5, -0.5), (0.5, 0.5), (-0.5, 0.5), (0.5, -0.5))  # fmt: skip
    xs, ys, zs = zip(*(_to_color(u + a, v + b, z, fx, fy, cx, cy, color, r_c) for a, b in corners), strict=True)
    front = np.logical_and.reduce([zc > 0 for zc in zs])
    m = FOOTPRINT_MARGIN_PX
    w_c, h_c = color.width_px, color.height_px
    # The colour pixels each footprint covers, clipped to the image: columns x0 .. x0 + nx - 1, rows y0 .. y0 + ny - 1.
    x0 = np.maximum(np.ceil(np.minimum.reduce(xs)[front] - m), 0).astype(np.int64)
    x1 = np.minimum(np.floor(np.maximum.reduce(xs)[front] + m), w_c - 1).astype(np.int64)
    y0 = np.maximum(np.ceil(np.minimum.reduce(ys)[front] - m), 0).astype(np.int64)
    y1 = np.minimum(np.floor(np.maximum.reduce(ys)[front] + m), h_c - 1).astype(np.int64)
    values = values[front]
    nx, ny = np.maximum(x1 - x0 + 1, 0), np.maximum(y1 - y0 + 1, 0)
    start = y0 * w_c + x0
    targets, depths = [], []
    for dy in range(int(ny.max(initial=0))):
        for dx in range(int(nx.max(initial=0))):
            at = np.flatnonzero((nx > dx) & (ny > dy))  # most footprints cover one pixel: later passes are small
            targets.append(start[at] + (dy * w_c + dx))
            depths.append(values[at])
    idx, val = np.concatenate(targets or [np.zeros(0, np.int64)]), np.concatenate(depths or [np.zeros(0, np.int64)])
    empty = np.iinfo(np.uint16).max + 1
    out = np.full(h_c * w_c, empty, dtype=np.int64)
    # The nearest depth per colour pixel: assign, then again wherever a nearer one lost (a repeated index keeps one
    # of its writes), until none did: a few passes, where np.minimum.at takes several times as long.
    todo = np.ones(len(idx), dtype=bool)
    while todo.any():
        out[idx[todo]] = val[todo]
        todo = val < out[idx]
    out[out == empty] = 0
    return out.reshape(h_c, w_c).astype(np.uint16)
