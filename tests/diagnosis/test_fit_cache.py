"""The diagnosis's cached simulation (``fit.simulate`` without ``soft``: ``DDSPipeline.run`` through the observed
frames' ``StageCache``) gives ``DDSPipeline.run``'s frames draw for draw."""

from __future__ import annotations

import pytest
import torch

from dds_model.config import PostprocessConfig, load_scene
from dds_model.diagnosis import fit
from dds_model.sim.pipeline import Captured, DDSPipeline
from dds_model.sim.scene import MitsubaScene
from tests.conftest import ROOT, small_kinect


@pytest.mark.parametrize("post", ["none", "normal"])
def test_the_cached_simulation_is_runs_draw_for_draw(kinect, post):
    # The shipped preset at 1/4 (its IR noise draws before the matcher); "normal" draws again after it.
    cfg = small_kinect(kinect, 4)
    if post == "normal":
        cfg = cfg.replace(postprocess=PostprocessConfig(kind="normal", sigma_m=0.01))
    pipe = DDSPipeline(cfg).eval()
    scene = MitsubaScene(load_scene(ROOT / "configs/scenes/tabletop.yaml"))
    rot = torch.eye(3).expand(2, 3, 3)
    trans = torch.tensor([[0.0, 0.0, 0.0], [0.05, 0.0, 0.0]])
    with torch.no_grad():
        cap = pipe.capture_stage(scene, rot, trans)
    time_s = torch.tensor([0.0, 0.5])
    obs = fit.Observed(torch.zeros_like(cap.depth_clean), cap.ir_clean, cap.depth_clean, cap.shadow, time_s,
                       cap.depth_clean > 0)  # fmt: skip
    with torch.no_grad():
        depth, valid, _ = fit.simulate(pipe, obs, [0, 1], seed=11, draws=2)
    assert len(obs.cache) == 2  # one matcher output per draw, kept
    for s in range(2):
        with torch.no_grad():
            res = pipe.run(Captured(cap.ir_clean, cap.depth_clean, cap.shadow), time_s,
                           torch.Generator().manual_seed(11 + s))  # fmt: skip
        assert res.valid.float().mean() > 0.5
        assert torch.equal(valid[:, s : s + 1], res.valid)
        assert torch.equal(depth[:, s : s + 1], res.depth)
    with torch.no_grad():
        again, _, _ = fit.simulate(pipe, obs, [0, 1], seed=11, draws=2)  # from the cache
    assert len(obs.cache) == 2
    assert torch.equal(again, depth)
    if post == "normal":  # the post-process's noise is drawn, not left out
        plain = DDSPipeline(small_kinect(kinect, 4)).eval()
        with torch.no_grad():
            res = plain.run(
                Captured(cap.ir_clean, cap.depth_clean, cap.shadow), time_s, torch.Generator().manual_seed(11)
            )
        both = res.valid & valid[:, :1]
        assert (res.depth[both] - depth[:, :1][both]).abs().mean() > 1e-3
