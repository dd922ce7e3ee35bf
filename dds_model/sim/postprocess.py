"""Post-processing of the simulated depth (paper 3.1.1 and A.1): none, normal noise, or a two-layer conv net.

The conv net takes [depth, noise-free depth, shadow map] (A.1), applies 5x5 conv with ``hidden`` filters, ReLU, then
1x1 conv to one channel, and adds the result to the depth (residual). The last layer starts at zero, so the net starts
as the identity. It only changes valid pixels: validity is the matcher's decision.
"""

from __future__ import annotations

import torch
from torch import nn

from dds_model.base.errors import ShapeError, check_image
from dds_model.config import PostprocessConfig


def normal_depth_noise(depth, valid, sigma_m, generator=None):
    """depth + eps * sigma_m on valid pixels (reparameterised), (B, 1, H, W) metres."""
    eps = torch.randn(depth.shape, generator=generator, dtype=depth.dtype)
    return torch.where(valid, depth + eps * sigma_m, depth)


def check_inputs(depth, depth_clean, shadow, valid) -> None:
    """Raise ShapeError unless depth, depth_clean and shadow are floating (B, 1, H, W) of one shape and valid a bool
    tensor of that shape."""
    check_image("depth", depth)
    for name, x in (("depth_clean", depth_clean), ("shadow", shadow)):
        check_image(name, x)
        if x.shape != depth.shape:
            raise ShapeError(f"{name}: expected depth's shape {tuple(depth.shape)}, got {tuple(x.shape)}")
    check_image("valid", valid, dtype=torch.bool)
    if valid.shape != depth.shape:
        raise ShapeError(f"valid: expected depth's shape {tuple(depth.shape)}, got {tuple(valid.shape)}")


class PostProcess(nn.Module):
    """Post-process stage. ``forward(depth, depth_clean, shadow, valid, generator)`` -> depth (B, 1, H, W), metres."""

    def __init__(self, cfg: PostprocessConfig):
        super().__init__()
        self.kind = cfg.kind
        if cfg.kind == "normal":
            self.sigma_m = nn.Parameter(torch.tensor(float(cfg.sigma_m)))
        elif cfg.kind == "conv":
            self.conv1 = nn.Conv2d(3, cfg.hidden, 5, padding=2)
            self.conv2 = nn.Conv2d(cfg.hidden, 1, 1)
            nn.init.zeros_(self.conv2.weight)
            nn.init.zeros_(self.conv2.bias)

    @property
    def draws_noise(self) -> bool:
        """Whether ``forward`` draws from its generator (the ``normal`` kind)."""
        return self.kind == "normal"

    def forward(self, depth, depth_clean, shadow, valid, generator=None):
        """Args: depth, depth_clean (B, 1, H, W) metres; shadow (B, 1, H, W) in 0..1; valid (B, 1, H, W) bool.

        Raises:
            ShapeError: an input is not (B, 1, H, W), or not all of depth's shape, or valid is not bool.
        """
        if not (torch.jit.is_tracing() or torch.onnx.is_in_onnx_export()):  # an exported graph checks nothing
            check_inputs(depth, depth_clean, shadow, valid)
        if self.kind == "normal":
            return normal_depth_noise(depth, valid, self.sigma_m, generator)
        if self.kind == "conv":
            x = torch.cat([depth, depth_clean, shadow], dim=1)
            residual = self.conv2(torch.relu(self.conv1(x)))
            return torch.where(valid, depth + residual, depth)
        return depth
