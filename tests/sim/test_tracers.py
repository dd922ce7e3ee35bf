"""The open3d tracer (dds_model/sim/scene.py ``trace_open3d``) against Mitsuba, the reference: the same hits, depths,
normals, reflectances and shadow-ray occluders on the shipped scenes and a box / sphere / cylinder scene, from two
poses; a whole frame's depth through both; and which tracer ``auto`` picks."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from dds_model.config import load_scene, load_sensor, parse_scene
from dds_model.config.rescale import scaled_sensor
from dds_model.sim.capture import Capture
from dds_model.sim.pipeline import DDSPipeline
from dds_model.sim.scene import MitsubaScene

ROOT = Path(__file__).resolve().parents[2]
SENSOR = scaled_sensor(load_sensor(ROOT / "configs/sensors/kinect_v1.yaml"), 2)  # 320 x 240: every pixel's ray
# float32 ray-triangle differences measured at 640 x 480 on these scenes: depth <= 1.1e-6 m, occluder <= 1.6e-5 m.
DEPTH_ATOL_M, OCCLUDER_ATOL_M = 1e-5, 1e-4
MAX_DISAGREEING_SHARE = 2e-4  # pixels whose first hit differs (another triangle, at a silhouette): 0 .. 1 in 307,200
EDGE_STEP_M = 0.01  # a disagreeing pixel must sit at a depth step of at least this to a 3 x 3 neighbour
TURN = torch.tensor([[0.980067, 0.0, 0.198669], [0.0, 1.0, 0.0], [-0.198669, 0.0, 0.980067]])  # 11.5 deg about y
POSES = [(torch.eye(3), torch.zeros(3)), (TURN, torch.tensor([0.1, 0.05, 0.0]))]


def primitives_scene():
    def obj(name, primitive, size, t, rpy=(0.0, 0.0, 0.0), refl=0.8):
        return {"name": name, "primitive": primitive, "size": size, "material": {"reflectance": refl},
                "pose": {"translation": t, "rotation_rpy_deg": list(rpy)}}  # fmt: skip

    return parse_scene({"objects": [
        obj("wall", "plane", [5.0, 4.0], [0.0, 0.0, 2.5], refl=0.6),
        obj("box", "box", [0.3, 0.3, 0.3], [-0.3, 0.1, 1.4], (10.0, 30.0, 0.0), 0.5),
        obj("ball", "sphere", [0.15], [0.25, -0.1, 1.2], refl=0.9),
        obj("can", "cylinder", [0.08, 0.4], [0.0, 0.2, 1.0], (90.0, 0.0, 0.0), 0.7),
    ]}, "primitives.yaml")  # fmt: skip


SCENES = {name: (lambda name=name: load_scene(ROOT / f"configs/scenes/{name}.yaml"))
          for name in ("tabletop", "wall", "mesh_part")}  # fmt: skip
SCENES["primitives"] = primitives_scene


def at_depth_step(depth: torch.Tensor, where: torch.Tensor) -> torch.Tensor:
    """Per pixel of ``where`` (H, W): does any 3 x 3 neighbour's depth differ by more than EDGE_STEP_M (misses: 0)."""
    d = torch.nn.functional.pad(depth[None, None], (1, 1, 1, 1), mode="replicate")
    windows = d.unfold(2, 3, 1).unfold(3, 3, 1)[0, 0]  # (H, W, 3, 3)
    step = (windows - depth[:, :, None, None]).abs().amax(dim=(-1, -2))
    return step[where] > EDGE_STEP_M


@pytest.mark.parametrize("name", sorted(SCENES))
def test_open3d_hits_what_mitsuba_hits(name):
    cfg = SCENES[name]()
    mitsuba, open3d = MitsubaScene(cfg, tracer="mitsuba"), MitsubaScene(cfg, tracer="open3d")
    rays = Capture(SENSOR).rays_optical.reshape(-1, 3)
    h, w = SENSOR.height_px, SENSOR.width_px
    for rot, trans in POSES:
        a = mitsuba.trace_camera(rays, rot, trans, SENSOR.baseline_m)
        b = open3d.trace_camera(rays, rot, trans, SENSOR.baseline_m)
        assert a.hit.any()
        same = (a.hit == b.hit) & ((a.points - b.points).abs().amax(dim=1) <= DEPTH_ATOL_M)
        same &= (a.reflectance == b.reflectance) & ((a.occluder_z - b.occluder_z).abs() <= OCCLUDER_ATOL_M)
        same &= ~a.hit | ((a.normals * b.normals).sum(dim=1).abs() > 0.9999)  # either orientation
        off = ~same
        assert float(off.float().mean()) <= MAX_DISAGREEING_SHARE, (name, int(off.sum()))
        depth = torch.where(a.hit, a.points[:, 2], torch.zeros(())).reshape(h, w)
        assert bool(at_depth_step(depth, off.reshape(h, w)).all()), (name, "a disagreement away from an edge")


def test_a_frame_has_the_same_depth_through_either_tracer():
    cfg = load_scene(ROOT / "configs/scenes/tabletop.yaml")
    pipe = DDSPipeline(SENSOR).eval()
    frames = []
    for tracer in ("mitsuba", "open3d"):
        with torch.no_grad():
            frames.append(pipe(MitsubaScene(cfg, tracer=tracer), torch.eye(3), torch.zeros(3),
                               generator=torch.Generator().manual_seed(3)))  # fmt: skip
    a, b = frames
    assert a.valid.float().mean() > 0.5
    differs = (a.valid != b.valid) | ((a.depth - b.depth).abs() > 1e-4)
    assert float(differs.float().mean()) <= 1e-3


def test_auto_picks_open3d_only_where_no_gradient_flows_through_the_trace():
    ms = MitsubaScene(primitives_scene(), tracer="auto")
    eye, zero = torch.eye(3), torch.zeros(3)
    moving = torch.zeros(ms.num_objects, 3, requires_grad=True)
    assert ms.uses_open3d(eye, zero)
    assert not ms.uses_open3d(eye, zero, moving)  # object motion: Mitsuba's AD
    assert not ms.uses_open3d(eye, zero.clone().requires_grad_())  # a pose to differentiate
    with torch.no_grad():
        assert ms.uses_open3d(eye, zero.clone().requires_grad_())
    assert not MitsubaScene(primitives_scene()).uses_open3d(eye, zero)  # the default is Mitsuba
    with pytest.raises(ValueError, match="tracer"):
        MitsubaScene(primitives_scene(), tracer="embree")
    # Gradients still reach an object's motion under auto.
    hits = ms.trace_camera(torch.tensor([[0.25 / 1.2, -0.1 / 1.2, 1.0]]), eye, zero, 0.075, moving)
    hits.points[:, 2].sum().backward()
    assert moving.grad is not None and float(moving.grad.abs().sum()) > 0
