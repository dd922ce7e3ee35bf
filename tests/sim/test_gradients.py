"""Every learnable parameter receives a finite, non-zero gradient from a depth loss."""

from __future__ import annotations

import torch

from dds_model.config import PostprocessConfig
from dds_model.sim.pipeline import DDSPipeline
from dds_model.sim.scene import MitsubaScene
from tests.conftest import small_kinect

TABLETOP = "configs/scenes/tabletop.yaml"


def depth_loss(pipe, scene, target):
    res = pipe(scene, torch.eye(3), torch.zeros(3), generator=torch.Generator().manual_seed(0))
    both = res.valid & (target > 0)
    return torch.nn.functional.huber_loss(res.depth[both], target[both], delta=0.05)


def grads(pipe):
    return {name: p.grad for name, p in pipe.named_parameters()}


def test_every_parameter_gets_a_gradient_with_the_conv_post_process(kinect):
    from dds_model.config import load_scene

    cfg = small_kinect(kinect, scale=2, postprocess=PostprocessConfig(kind="conv"))
    pipe = DDSPipeline(cfg)
    scene = MitsubaScene(load_scene(TABLETOP))
    with torch.no_grad():
        target = (
            pipe(scene, torch.eye(3), torch.zeros(3), generator=torch.Generator().manual_seed(9)).depth_clean * 1.01
        )
    depth_loss(pipe, scene, target).backward()
    g = grads(pipe)
    expected = {
        "capture.xi", "capture.eta_c", "capture.mu_n", "capture.sigma_n", "capture.pattern.image", "matcher.beta",
        "post.conv1.weight", "post.conv1.bias", "post.conv2.weight", "post.conv2.bias",
        # the preset's IR noise (its speckle shape and read noise are fitted parameters of the ir_noise extension)
        "extensions.ir_noise.coords.speckle_shape", "extensions.ir_noise.coords.read_sigma_counts",
    }  # fmt: skip
    assert set(g) == expected
    for name, grad in g.items():
        assert grad is not None and torch.isfinite(grad).all(), name
    # The residual net starts as the identity (its last layer is zero), so at the start only the last layer and
    # the physics see the loss; after one step of the last layer the first layer does too.
    assert torch.count_nonzero(g["post.conv1.weight"]) == 0
    for name in expected - {"post.conv1.weight", "post.conv1.bias"}:
        assert torch.count_nonzero(g[name]) > 0, name
    opt = torch.optim.SGD(pipe.post.parameters(), lr=1e-2)
    opt.step()
    pipe.zero_grad()
    depth_loss(pipe, scene, target).backward()
    assert torch.count_nonzero(pipe.post.conv1.weight.grad) > 0
    assert torch.count_nonzero(pipe.post.conv1.bias.grad) > 0


def test_normal_noise_post_process_sigma_gets_a_gradient(kinect):
    from tests.conftest import wall_scene

    cfg = small_kinect(kinect, postprocess=PostprocessConfig(kind="normal", sigma_m=0.01))
    pipe = DDSPipeline(cfg)
    scene = MitsubaScene(wall_scene(1.5))
    target = torch.full((1, 1, cfg.height_px, cfg.width_px), 1.5)
    depth_loss(pipe, scene, target).backward()
    assert pipe.post.sigma_m.grad is not None and pipe.post.sigma_m.grad != 0
