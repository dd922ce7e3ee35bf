"""6-DoF scene gradients: object rotation, translation and scale through Mitsuba's AD (ObjectMotion), checked
against finite differences of re-rendered scenes and against the scene files' own poses (independent of the motion
code: the file's pose is applied by open3d)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dds_model.base.conventions import matrix_to_rpy_deg, rpy_deg_to_matrix, rpy_deg_to_matrix_torch
from dds_model.config import parse_scene
from dds_model.sim.capture import Capture
from dds_model.sim.scene import MitsubaScene, ObjectMotion
from tests.conftest import small_kinect, wall_scene


def depth(cap, scene, motion=None):
    return cap(scene, torch.eye(3), torch.zeros(3), motion, noise=False).depth_clean


def central(d, cfg, half: int = 30):
    """The central pixels (the tilted wall fills them at every pose tried)."""
    cy, cx = cfg.height_px // 2, cfg.width_px // 2
    return d[..., cy - half // 2 : cy + half // 2, cx - half : cx + half]


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_rotation_gradient_of_a_tilted_plane_matches_finite_differences(kinect, axis):
    """d(mean depth)/d(angle) for roll, pitch and yaw of a wall tilted by 30 deg about y; central differences of
    +-0.5 deg (the depth is smooth in the angle; 2e-3 relative covers float32 hit points)."""
    cfg = small_kinect(kinect)
    cap = Capture(cfg)
    scene = MitsubaScene(wall_scene(1.5, rpy=(10.0, 30.0, 0.0)))
    rpy = torch.zeros(1, 3, requires_grad=True)
    central(depth(cap, scene, ObjectMotion(rotation_rpy_deg=rpy)), cfg).mean().backward()
    analytic = rpy.grad[0, axis].item()
    h = 0.5
    with torch.no_grad():
        step = torch.zeros(1, 3)
        step[0, axis] = h
        up = central(depth(cap, scene, ObjectMotion(rotation_rpy_deg=step)), cfg).mean().item()
        down = central(depth(cap, scene, ObjectMotion(rotation_rpy_deg=-step)), cfg).mean().item()
    fd = (up - down) / (2 * h)
    assert abs(analytic - fd) <= 2e-3 * max(abs(fd), 1e-4) + 2e-6, (analytic, fd)
    if axis == 1:  # turning further about y moves the centre's depth: a real gradient, not a zero one
        assert abs(fd) > 1e-4


def test_a_motion_equals_the_scene_file_with_the_moved_pose(kinect):
    """Rotating and translating by ObjectMotion renders what a scene file with the composed pose renders (open3d
    applies the file's pose; the motion is applied in torch)."""
    cfg = small_kinect(kinect)
    cap = Capture(cfg)
    base_rpy, d_rpy, d_t = (0.0, 20.0, 0.0), (5.0, -10.0, 15.0), (0.05, -0.02, 0.1)
    moved = MitsubaScene(wall_scene(1.5, rpy=base_rpy))
    motion = ObjectMotion(translation=torch.tensor([d_t]), rotation_rpy_deg=torch.tensor([d_rpy]))
    r_new = rpy_deg_to_matrix(d_rpy) @ rpy_deg_to_matrix(base_rpy)
    with torch.no_grad():
        a = depth(cap, moved, motion)
    composed = MitsubaScene(
        parse_scene(
            {
                "objects": [
                    {
                        "name": "wall",
                        "primitive": "plane",
                        "size": [20.0, 20.0],
                        "pose": {
                            "translation": [d_t[0], d_t[1], 1.5 + d_t[2]],
                            "rotation_rpy_deg": [float(v) for v in matrix_to_rpy_deg(r_new)],
                        },
                    }
                ]
            },
            "composed",
        )  # fmt: skip
    )
    with torch.no_grad():
        b = depth(cap, composed)
    hit = (a > 0) & (b > 0)
    assert hit.float().mean() > 0.9
    assert torch.allclose(a[hit], b[hit], atol=1e-4)


def test_scale_gradient_of_a_sphere(kinect):
    """A sphere of radius r at distance c: the nearest point's depth is c - s r, so d(depth)/d(scale) = -r there."""
    cfg = small_kinect(kinect)
    cap = Capture(cfg)
    r, c = 0.3, 1.5
    scene = MitsubaScene(
        parse_scene(
            {"objects": [{"name": "ball", "primitive": "sphere", "size": [r], "pose": {"translation": [0, 0, c]}}]},
            "sphere",
        )
    )
    scale = torch.ones(1, requires_grad=True)
    d = depth(cap, scene, ObjectMotion(scale=scale))
    cy, cx = cfg.height_px // 2, cfg.width_px // 2
    d[0, 0, cy, cx].backward()
    # The pixel's ray is within half a pixel of the axis: the depth there is c - r to < 0.1 mm (the sphere's facets
    # are < 3 deg, so the tessellated surface lies within r (1 - cos 1.5 deg) = 0.1 mm of the sphere).
    assert d[0, 0, cy, cx].item() == pytest.approx(c - r, abs=1e-3)
    assert scale.grad.item() == pytest.approx(-r, rel=0.02)


def test_torch_rotation_matrix_matches_the_numpy_convention():
    rng = np.random.default_rng(5)
    for rpy in rng.uniform(-170, 170, size=(20, 3)):
        expect = rpy_deg_to_matrix(rpy)
        got = rpy_deg_to_matrix_torch(torch.tensor(rpy, dtype=torch.float64)).numpy()
        assert np.allclose(got, expect, atol=1e-12)
        back = rpy_deg_to_matrix(matrix_to_rpy_deg(expect))
        assert np.allclose(back, expect, atol=1e-9)
