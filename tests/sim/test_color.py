"""The colour camera (dds_model/sim/color.py) against closed-form ray casting written here: colours where the geometry
puts them, Lambert's cosine, a shadow, a texture and a mesh's vertex colours; the registered depth of a plane; the
scene and sensor files' colour keys and their bad values; ``dds simulate --color``'s folder."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import open3d as o3d
import pytest

from dds_model.base.errors import ConfigError
from dds_model.config import ColorConfig, load_sensor, parse_scene, parse_sensor, scene_to_dict, sensor_to_dict
from dds_model.config.rescale import scaled_sensor
from dds_model.sim.color import ColorCamera, register_depth
from dds_model.sim.scene import MitsubaScene
from tests.conftest import KINECT

# A small colour camera away from the IR camera, off-centre, so that a wrong offset or principal point shows.
CAM = ColorConfig(enabled=True, width_px=80, height_px=60, fx_px=70.0, fy_px=72.0, cx_px=41.3, cy_px=28.6,
                  translation_m=(0.025, 0.004, 0.0))  # fmt: skip
RED, BLUE = (0.9, 0.1, 0.1), (0.1, 0.2, 0.8)


def scene(objects, lighting=None, source="test-scene.yaml"):
    data = {"objects": objects}
    if lighting is not None:
        data["lighting"] = lighting
    return parse_scene(data, source)


def plane(name, x, z, size, color=None, texture=None):
    material = {}
    if color is not None:
        material["color"] = list(color)
    if texture is not None:
        material["texture"] = texture
    return {"name": name, "primitive": "plane", "size": list(size), "pose": {"translation": [x, 0.0, z]},
            "material": material}  # fmt: skip


def pixel_rays(cam: ColorConfig):
    """Unit rays through each pixel centre (H, W, 3) and the camera centre, with the IR camera at the origin (the
    camera's rotation written out here: pitch about y, then roll about x, as the scene files' rpy)."""
    v, u = np.mgrid[0 : cam.height_px, 0 : cam.width_px].astype(np.float64)
    d = np.stack([(u - cam.cx_px) / cam.fx_px, (v - cam.cy_px) / cam.fy_px, np.ones_like(u)], axis=-1)
    roll, pitch, yaw = np.radians(cam.rotation_rpy_deg)
    assert yaw == 0.0
    ry = np.array([[np.cos(pitch), 0, np.sin(pitch)], [0, 1, 0], [-np.sin(pitch), 0, np.cos(pitch)]])
    rx = np.array([[1, 0, 0], [0, np.cos(roll), -np.sin(roll)], [0, np.sin(roll), np.cos(roll)]])
    d = d @ (ry @ rx).T
    return d / np.linalg.norm(d, axis=-1, keepdims=True), np.asarray(cam.translation_m)


def test_two_coloured_planes_appear_where_the_rays_hit_them_with_lamberts_cosine():
    z, ambient = 1.5, 0.3
    sc = scene([plane("left", -0.5, z, (1.0, 3.0), RED), plane("right", 0.5, z, (1.0, 3.0), BLUE)],
               lighting={"ambient": ambient})  # fmt: skip
    image = ColorCamera(MitsubaScene(sc), CAM).render(np.eye(3), np.zeros(3)).astype(np.float64)
    d, c = pixel_rays(CAM)
    t = (z - c[2]) / d[..., 2]  # the planes' z = 1.5, seen from the colour camera's centre
    x, y = c[0] + t * d[..., 0], c[1] + t * d[..., 1]
    cos = d[..., 2]  # the headlight: the light comes from the camera, the normal is -z
    inside = (np.abs(y) < 1.45) & (np.abs(np.abs(x) - 0.5) < 0.48)  # clear of the seams and the planes' edges
    for sign, albedo in ((-1, RED), (1, BLUE)):
        at = inside & (np.sign(x) == sign)
        want = np.asarray(albedo)[None, :] * (ambient + (1 - ambient) * cos[at])[:, None] * 255
        assert at.sum() > 500
        assert np.abs(image[at] - want).max() <= 1.0  # 8-bit rounding
    assert (image[np.abs(y) > 1.55] == 0).all()  # above and below the planes nothing is hit: black


def test_a_point_light_casts_the_shadow_of_a_box_where_the_light_ray_is_blocked():
    z, ambient, light = 2.0, 0.25, np.array([0.0, -1.0, 0.0])
    box = {"name": "box", "primitive": "box", "size": [0.3, 0.3, 0.3], "pose": {"translation": [0.0, -0.2, 1.0]},
           "material": {"color": list(BLUE)}}  # fmt: skip
    sc = scene([plane("wall", 0.0, z, (6.0, 6.0), RED), box], {"ambient": ambient, "light_position_m": light.tolist()})
    image = ColorCamera(MitsubaScene(sc), CAM).render(np.eye(3), np.zeros(3)).astype(np.float64)
    d, c = pixel_rays(CAM)
    p = c + d * ((z - c[2]) / d[..., 2])[..., None]  # where each ray meets the wall
    # The segment p -> light against the box (slab test), and whether the camera's own ray meets the box first.
    lo, hi = np.array([-0.15, -0.35, 0.85]), np.array([0.15, -0.05, 1.15])

    def meets(origin, direction, length):
        with np.errstate(divide="ignore", invalid="ignore"):
            a, b = (lo - origin) / direction, (hi - origin) / direction
        near = np.nanmax(np.minimum(a, b), axis=-1)
        far = np.nanmin(np.maximum(a, b), axis=-1)
        return (near <= far) & (far > 0) & (near < length)

    to_l = light - p
    dist = np.linalg.norm(to_l, axis=-1)
    shadow = meets(p, to_l / dist[..., None], dist)
    hidden = meets(np.broadcast_to(c, d.shape), d, np.inf)
    lit_cos = np.einsum("...k,...k->...", -np.array([0, 0, 1.0]), to_l / dist[..., None])
    wall = ~hidden
    # Away from the shadow's and the box's edges (one pixel of slack either way), the wall is as predicted.
    edge = cv2.dilate((shadow | hidden).astype(np.uint8), np.ones((3, 3))) != cv2.erode(
        (shadow | hidden).astype(np.uint8), np.ones((3, 3)))  # fmt: skip
    dark = wall & shadow & ~edge
    bright = wall & ~shadow & ~edge
    assert dark.sum() > 30 and bright.sum() > 500
    np.testing.assert_allclose(image[dark], np.broadcast_to(np.asarray(RED) * ambient * 255, (dark.sum(), 3)), atol=1)
    want = np.asarray(RED)[None] * (ambient + (1 - ambient) * np.maximum(lit_cos[bright], 0))[:, None] * 255
    assert np.abs(image[bright] - want).max() <= 1.0


def test_a_texture_is_mapped_upright_on_a_plane_facing_the_camera(tmp_path):
    quads = np.zeros((40, 40, 3), dtype=np.uint8)  # RGB: top-left red, top-right green, bottom-left blue, white
    quads[:20, :20], quads[:20, 20:], quads[20:, :20], quads[20:, 20:] = (255, 0, 0), (0, 255, 0), (0, 0, 255), 255
    cv2.imwrite(str(tmp_path / "quads.png"), quads[:, :, ::-1])
    z = 1.0
    sc = parse_scene({"objects": [plane("poster", 0.025, z, (0.8, 0.6), RED, "quads.png")],
                      "lighting": {"ambient": 1.0}}, tmp_path / "scene.yaml")  # fmt: skip
    image = ColorCamera(MitsubaScene(sc), CAM).render(np.eye(3), np.zeros(3))
    d, c = pixel_rays(CAM)
    p = c + d * ((z - c[2]) / d[..., 2])[..., None]
    u, v = (p[..., 0] - 0.025) / 0.8 + 0.5, p[..., 1] / 0.6 + 0.5  # the plane's texture coordinates, (0, 0) top-left
    for (uq, vq), rgb in (((0.25, 0.25), (255, 0, 0)), ((0.75, 0.25), (0, 255, 0)), ((0.25, 0.75), (0, 0, 255)),
                          ((0.75, 0.75), (255, 255, 255))):  # fmt: skip
        at = (np.abs(u - uq) < 0.2) & (np.abs(v - vq) < 0.2)  # clear of the quadrants' bilinear seams
        assert at.sum() > 20
        assert (image[at] == rgb).all()  # ambient 1: the texture's own values, the material's colour overridden


def test_a_mesh_files_vertex_colours_are_its_albedo(tmp_path):
    m = o3d.geometry.TriangleMesh.create_box(1.0, 1.0, 0.01)
    m.translate((-0.5, -0.5, 0.0))
    m.vertex_colors = o3d.utility.Vector3dVector(np.tile([[0.2, 0.7, 0.4]], (len(m.vertices), 1)))
    o3d.io.write_triangle_mesh(str(tmp_path / "tile.ply"), m)
    sc = parse_scene({"objects": [{"name": "tile", "mesh": "tile.ply", "pose": {"translation": [0.0, 0.0, 1.0]}}],
                      "lighting": {"ambient": 1.0}}, tmp_path / "scene.yaml")  # fmt: skip
    image = ColorCamera(MitsubaScene(sc), CAM).render(np.eye(3), np.zeros(3))
    centre = image[25:35, 35:45].reshape(-1, 3)
    assert (np.abs(centre.astype(int) - np.rint(np.array([0.2, 0.7, 0.4]) * 255)) <= 1).all()


@pytest.mark.parametrize("cam", [CAM, dataclasses.replace(CAM, rotation_rpy_deg=(2.0, -4.0, 0.0))])
def test_the_registered_depth_of_a_plane_keeps_its_value_where_the_depth_camera_sees_it(cam):
    z_mm, w, h, fx, fy, cx, cy = 1500, 64, 48, 58.0, 58.0, 31.5, 23.5
    depth = np.full((h, w), z_mm, dtype=np.uint16)
    depth[:, :3] = 0  # a hole in the depth: no colour pixel may get depth from there
    out = register_depth(depth, fx, fy, cx, cy, cam)
    assert out.shape == (cam.height_px, cam.width_px)
    # Where does each colour pixel's ray meet the plane, and which depth pixel sees that point?
    d, c = pixel_rays(cam)
    p = c + d * ((z_mm / 1000 - c[2]) / d[..., 2])[..., None]
    u, v = fx * p[..., 0] / p[..., 2] + cx, fy * p[..., 1] / p[..., 2] + cy
    seen = (u > 3.5 + 1) & (u < w - 1.5) & (v > 1) & (v < h - 1.5)  # a pixel inside the valid depth, with margin
    unseen = (u < 2.5 - 1) | (u > w + 1) | (v < -1.5) | (v > h + 1)
    assert seen.sum() > 1000 and unseen.sum() > 100
    assert (out[seen] == z_mm).all() and (out[unseen] == 0).all()


def test_the_colour_keys_read_back_and_bad_values_name_their_field(tmp_path):
    sc = scene([plane("a", 0.0, 1.0, (1.0, 1.0), RED)], {"ambient": 0.5, "light_position_m": [0.0, -1.0, 0.0]})
    again = parse_scene(scene_to_dict(sc), "test-scene.yaml")
    assert again == sc and again.objects[0].color == RED and again.lighting.light_position_m == (0.0, -1.0, 0.0)
    bad = [({"objects": [plane("a", 0, 1, (1, 1), (1.2, 0, 0))]}, "objects[0].material.color"),
           ({"objects": [plane("a", 0, 1, (1, 1), texture="missing.png")]}, "objects[0].material.texture"),
           ({"objects": [plane("a", 0, 1, (1, 1))], "lighting": {"ambient": 2.0}}, "lighting.ambient"),
           ({"objects": [plane("a", 0, 1, (1, 1))], "lighting": {"lamp": 1}}, "lighting.lamp")]  # fmt: skip
    for data, field in bad:
        with pytest.raises(ConfigError, match=f"test-scene.yaml: {field.replace('[', '.').replace(']', '.')}"):
            parse_scene(data, "test-scene.yaml")
    (tmp_path / "t.png").write_bytes(b"not an image")
    (tmp_path / "t.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                                    "property float z\nelement face 1\nproperty list uchar int vertex_indices\n"
                                    "end_header\n0 0 1\n1 0 1\n0 1 1\n3 0 1 2\n")  # fmt: skip
    cases = [({"name": "a", "mesh": "t.ply", "material": {"texture": "t.png"}}, "no texture coordinates"),
             (plane("a", 0, 1, (1, 1), texture="t.png"), "not an image file")]  # fmt: skip
    for obj, words in cases:
        with pytest.raises(ConfigError, match=f"objects\\[0\\].material.texture: .*{words}"):
            ColorCamera(MitsubaScene(parse_scene({"objects": [obj]}, tmp_path / "s.yaml")), CAM)
    base = sensor_to_dict(load_sensor(KINECT))
    with pytest.raises(ConfigError, match="color.intrinsics.fx_px"):
        parse_sensor({**base, "color": {"intrinsics": {"fx_px": -1}}}, "s.yaml", KINECT.parent)
    on = parse_sensor({**base, "color": {"enabled": True}}, "s.yaml", KINECT.parent)
    assert on.color == ColorConfig(enabled=True) and parse_sensor(sensor_to_dict(on), "s.yaml", KINECT.parent) == on


def test_a_scaled_sensor_keeps_the_colour_cameras_field_of_view():
    s = load_sensor(KINECT).replace(color=ColorConfig(enabled=True))
    half = scaled_sensor(s, 2).color
    assert (half.width_px, half.height_px) == (320, 240)
    for full, part, size, size2 in ((s.color.fx_px, half.fx_px, 640, 320), (s.color.cx_px, half.cx_px, 640, 320)):
        if full == s.color.cx_px:  # the principal point keeps its place in the image: (cx + 0.5) / W
            assert (part + 0.5) / size2 == pytest.approx((full + 0.5) / size)
        else:
            assert part == pytest.approx(full / 2)


def test_an_obj_files_texture_is_read_the_way_up_open3d_writes_it(tmp_path):
    # A square written by open3d as OBJ + MTL + PNG, its texture coordinates OBJ's (v up): the image's top-left
    # quadrant must show at the square's top-left (the scene's y is down).
    v = np.array([[-0.4, -0.4, 0], [0.4, -0.4, 0], [0.4, 0.4, 0], [-0.4, 0.4, 0]], dtype=np.float64)
    f = np.array([[0, 2, 1], [0, 3, 2]])
    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(f))
    uv = np.stack([(v[:, 0] + 0.4) / 0.8, 1.0 - (v[:, 1] + 0.4) / 0.8], axis=1)
    m.triangle_uvs = o3d.utility.Vector2dVector(uv[f.reshape(-1)])
    image = np.zeros((40, 40, 3), dtype=np.uint8)  # as seen upright: top-left red, the rest blue
    image[:, :] = (0, 0, 255)
    image[:20, :20] = (255, 0, 0)
    m.textures = [o3d.geometry.Image(np.ascontiguousarray(image[::-1]))]  # open3d holds textures upside down
    m.triangle_material_ids = o3d.utility.IntVector([0, 0])
    o3d.io.write_triangle_mesh(str(tmp_path / "sq.obj"), m)
    written = cv2.imread(str(tmp_path / "sq_0.png"))[:, :, ::-1]  # the PNG open3d wrote: upright again
    assert (written[5, 5] == (255, 0, 0)).all() and (written[35, 35] == (0, 0, 255)).all()
    sc = parse_scene({"objects": [{"name": "sq", "mesh": "sq.obj", "pose": {"translation": [0.025, 0.0, 1.0]}}],
                      "lighting": {"ambient": 1.0}}, tmp_path / "scene.yaml")  # fmt: skip
    out = ColorCamera(MitsubaScene(sc), CAM).render(np.eye(3), np.zeros(3))
    d, c = pixel_rays(CAM)
    p = c + d * ((1.0 - c[2]) / d[..., 2])[..., None]
    x, y = p[..., 0] - 0.025, p[..., 1]
    top_left = (x > -0.35) & (x < -0.05) & (y > -0.35) & (y < -0.05)
    bottom_right = (x > 0.05) & (x < 0.35) & (y > 0.05) & (y < 0.35)
    assert top_left.sum() > 20 and (out[top_left] == (255, 0, 0)).all()
    assert bottom_right.sum() > 20 and (out[bottom_right] == (0, 0, 255)).all()
