"""Stage checks for the scene (dds_model/sim/scene.py): the merged geometry, Mitsuba's camera and shadow rays against
closed-form ray casting written here, the gradient of a hit point in an object's translation, bad input."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dds_model.base.errors import ConfigError
from dds_model.config import parse_scene
from dds_model.sim.scene import MitsubaScene, scene_geometry

BASELINE = 0.075


def scene(*objects):
    return parse_scene({"objects": list(objects)}, "test-scene.yaml")


def plane(name, z, size=(4.0, 4.0), x=0.0):
    return {"name": name, "primitive": "plane", "size": list(size), "pose": {"translation": [x, 0.0, z]}}


def test_geometry_merges_objects_with_their_poses_and_indices():
    g = scene_geometry(scene(
        {"name": "crate", "primitive": "box", "size": [0.2, 0.4, 0.6], "material": {"reflectance": 0.5},
         "pose": {"translation": [1.0, -2.0, 3.0]}},
        plane("floor", 5.0),
    ))  # fmt: skip
    box = g.vertices[g.vertex_object == 0]
    np.testing.assert_allclose(box.min(0), [0.9, -2.2, 2.7], atol=1e-6)
    np.testing.assert_allclose(box.max(0), [1.1, -1.8, 3.3], atol=1e-6)
    assert (g.face_object == 0).sum() == 12 and (g.face_object == 1).sum() == 2  # a box's and a plane's triangles
    assert g.faces.max() < len(g.vertices) and g.names == ("crate", "floor")
    np.testing.assert_allclose(g.reflectance, [0.5, 0.8])  # the file's default albedo is 0.8


def test_a_mesh_that_cannot_be_read_names_the_object_field(tmp_path):
    bad = tmp_path / "empty.ply"
    bad.write_text("ply\nformat ascii 1.0\nelement vertex 0\nend_header\n")
    cfg = parse_scene({"objects": [{"name": "thing", "mesh": "empty.ply"}]}, tmp_path / "scene.yaml")
    with pytest.raises(ConfigError, match=r"scene.yaml: objects\[0\].mesh: mesh has no faces"):
        scene_geometry(cfg)


def rays_to(points_xy_at_z: list[tuple[float, float]], z: float) -> torch.Tensor:
    """Camera rays (optical frame, camera at the origin) through the given (x, y) of the plane at depth z."""
    return torch.tensor([[x / z, y / z, 1.0] for x, y in points_xy_at_z], dtype=torch.float32)


def test_camera_rays_hit_a_plane_where_closed_form_ray_casting_does():
    ms = MitsubaScene(scene(plane("wall", 2.0)))
    rays = torch.tensor([[0.0, 0.0, 1.0], [0.3, -0.2, 1.0], [-0.5, 0.4, 2.0], [5.0, 0.0, 1.0]])
    hits = ms.trace_camera(rays, torch.eye(3), torch.zeros(3), BASELINE)
    expected = rays[:3] * (2.0 / rays[:3, 2:3])  # V = ray * z / ray_z
    torch.testing.assert_close(hits.points[:3], expected, atol=1e-5, rtol=0)
    assert hits.hit.tolist() == [True, True, True, False]  # the last ray passes the 4 m plane at x = 10 m
    assert torch.allclose(hits.normals[:3].abs(), torch.tensor([0.0, 0.0, 1.0]).expand(3, 3))
    torch.testing.assert_close(hits.reflectance, torch.tensor([0.8, 0.8, 0.8, 0.0]))
    # Nothing stands between the emitter and the wall: the first surface on each emitter ray is V itself.
    torch.testing.assert_close(hits.occluder_z[:3], expected[:, 2], atol=1e-4, rtol=0)


def test_shadow_rays_find_the_occluder_the_emitter_sees():
    # A 0.2 m plate at z = 1 m in front of a wall at 2 m; the emitter sits at x = b. By similar triangles, the plate
    # shadows the wall points with x in [-0.2 - b, 0.2 - b]; the camera sees the wall only where |x| >= 0.2.
    ms = MitsubaScene(scene(plane("wall", 2.0), plane("plate", 1.0, size=(0.2, 0.2))))
    rays = rays_to([(-0.24, 0.0), (0.3, 0.0), (0.0, 0.0), (0.16, 0.0)], 2.0)
    hits = ms.trace_camera(rays, torch.eye(3), torch.zeros(3), BASELINE)
    z = hits.points[:, 2]
    # The ray to the wall's x = 0.16 crosses z = 1 at x = 0.08, on the plate: the camera sees the plate there.
    torch.testing.assert_close(z, torch.tensor([2.0, 2.0, 1.0, 1.0]), atol=1e-4, rtol=0)
    # in the plate's shadow (wall at x = -0.24), lit (x = 0.3), on the plate (lit by the emitter)
    assert float(hits.occluder_z[0]) == pytest.approx(1.0, abs=1e-4)
    assert float(hits.occluder_z[1]) == pytest.approx(2.0, abs=1e-4)
    assert float(hits.occluder_z[2]) == pytest.approx(1.0, abs=1e-4)


def test_a_hit_point_moves_with_the_object_along_its_ray():
    # d V / d t_z for a plane moved by t_z along z: V = ray * (z0 + t_z) / ray_z, so dV / dt_z = ray / ray_z.
    ms = MitsubaScene(scene(plane("wall", 2.0)))
    rays = torch.tensor([[0.0, 0.0, 1.0], [0.25, -0.1, 1.0]])
    for i in range(2):
        for axis in range(3):
            # One trace per gradient: Dr.Jit releases its AD graph after a backward pass.
            offsets = torch.zeros(1, 3, requires_grad=True)
            hits = ms.trace_camera(rays, torch.eye(3), torch.zeros(3), BASELINE, offsets)
            (g,) = torch.autograd.grad(hits.points[i, axis], offsets)
            assert float(g[0, 2]) == pytest.approx(float(rays[i, axis] / rays[i, 2]), abs=1e-4), (i, axis)
            assert float(g[0, 0].abs() + g[0, 1].abs()) < 1e-4  # sliding a plane within itself moves no hit


def test_a_sphere_is_hit_where_the_ray_meets_it_within_its_tessellation():
    r, zc = 0.5, 3.0
    ms = MitsubaScene(scene({"name": "ball", "primitive": "sphere", "size": [r], "pose": {"translation": [0, 0, zc]}}))
    d = torch.tensor([[0.0, 0.0, 1.0], [0.08, 0.05, 1.0], [0.2, 0.0, 1.0]])
    hits = ms.trace_camera(d, torch.eye(3), torch.zeros(3), BASELINE)
    u = d / d.norm(dim=1, keepdim=True)
    c = torch.tensor([0.0, 0.0, zc])
    b = u @ c  # |t u - c|^2 = r^2: t = b - sqrt(b^2 - |c|^2 + r^2)
    disc = b**2 - c.dot(c) + r**2
    assert hits.hit.tolist() == (disc > 0).tolist() == [True, True, False]
    t = b[:2] - disc[:2].sqrt()
    # open3d's 64-step sphere: chords sag by r (1 - cos(pi / 64)) = 0.6 mm; 1 mm covers it.
    torch.testing.assert_close(hits.points[:2], t[:, None] * u[:2], atol=1e-3, rtol=0)
