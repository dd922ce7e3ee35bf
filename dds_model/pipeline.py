"""The DDS pipeline: capture -> soft block matching with sub-pixel references -> depth -> post-process.

Only composes the stages (like PyTorch3D's ``MeshRenderer(rasterizer, shader)``). Every learnable parameter is a torch
parameter: ``capture.xi``, ``capture.eta_c``, ``capture.mu_n``, ``capture.sigma_n``, ``capture.pattern.image``,
``matcher.beta`` and the post-process's (``post.sigma_m`` or the conv weights).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from dds_model import extensions
from dds_model.capture import Capture
from dds_model.config import SensorConfig
from dds_model.conventions import disparity_to_depth
from dds_model.matching import SoftBlockMatcher
from dds_model.postprocess import PostProcess
from dds_model.refine import References
from dds_model.scene import MitsubaScene

# A pixel whose centre is more likely shadowed than lit gets no depth (the device sees no pattern there).
SHADOW_INVALID_ABOVE = 0.5


@dataclass(frozen=True)
class SimResult:
    """One simulated frame batch. Every tensor is (B, 1, H, W)."""

    depth: torch.Tensor  # simulated depth, metres, 0 where invalid
    valid: torch.Tensor  # bool
    ir: torch.Tensor  # captured IR image I_c, intensity units
    depth_clean: torch.Tensor  # noise-free depth, metres, 0 where no surface
    shadow: torch.Tensor  # soft shadow probability
    disparity: torch.Tensor  # soft disparity, px, 0 where invalid
    peak: torch.Tensor  # best ZNCC


class DDSPipeline(nn.Module):
    """Z = G(Phi): a scene and a camera pose in, a realistic depth scan out.

    Args:
        cfg: the sensor.
    """

    def __init__(self, cfg: SensorConfig):
        super().__init__()
        self.cfg = cfg
        self.d_min, self.d_max = cfg.disparity_range
        self.n_d = self.d_max - self.d_min + 1
        m = cfg.matching
        self.capture = Capture(cfg)
        self.references = References(cfg, self.d_min, self.n_d)
        self.matcher = SoftBlockMatcher(
            self.d_min, self.n_d, cfg.block_size_px, cfg.beta, m.min_zncc, m.eps, m.band_rows, m.window_px
        )
        self.post = PostProcess(cfg.postprocess)
        self.extensions = extensions.build(cfg)

    def search_window(self, depth_clean: torch.Tensor) -> tuple[int, int]:
        """(first shift, shifts) covering the frame's z-buffer range (paper 3.1.1), or the full range."""
        if not self.cfg.matching.zbuffer_range:
            return 0, self.n_d
        surface = depth_clean > 0
        if not bool(surface.any()):
            return 0, self.n_d
        z_max = float(depth_clean.amax())  # misses are 0: below any surface
        z_min = float(torch.where(surface, depth_clean, torch.full_like(depth_clean, math.inf)).amin())
        fb = self.cfg.focal_baseline
        lo = max(self.d_min, math.floor(fb / z_max) - 1)
        hi = min(self.d_max, math.ceil(fb / z_min) + 1)
        return lo - self.d_min, max(1, hi - lo + 1)

    def match(self, ir: torch.Tensor, shadow: torch.Tensor, depth_clean: torch.Tensor | None = None, time_s=None):
        """Matching + depth + validity from a captured image; returns (depth, valid, disparity, peak), (B, 1, H, W)."""
        refs = self.references(self.capture)
        window = self.search_window(depth_clean) if depth_clean is not None else None
        return self.match_with(refs, ir, shadow, window, time_s)

    def match_with(self, refs: torch.Tensor, ir: torch.Tensor, shadow: torch.Tensor, window=None, time_s=None):
        """Matching against given references (the stage ONNX export bakes): (depth, valid, disparity, peak).

        Args:
            refs: (n_sub, H, W + P) references from ``self.references``.
            ir: (B, 1, H, W) captured image. shadow: (B, 1, H, W) shadow probability.
            window: optional (first shift, shifts) search window.
            time_s: optional (B,) seconds since the capture started (time-dependent extensions).
        """
        m = self.matcher(ir, refs, window)
        valid = self.validity(m.valid, m.disparity, shadow)
        depth, disparity = self.to_depth(m.disparity, valid, time_s)
        return depth, valid, disparity, m.peak

    def validity(self, matched: torch.Tensor, disparity: torch.Tensor, shadow: torch.Tensor) -> torch.Tensor:
        """A pixel has depth when it matched, is lit and its disparity is in range (all (B, 1, H, W))."""
        in_range = (disparity >= self.d_min) & (disparity <= self.d_max + 1.0)
        return matched & (shadow <= SHADOW_INVALID_ABOVE) & in_range

    def to_depth(self, disparity: torch.Tensor, valid: torch.Tensor, time_s=None):
        """The matcher's disparity (px) -> (depth m, disparity px) through the ``disparity`` and ``depth`` stage
        extensions; both 0 where invalid. (B, 1, H, W)."""
        ctx = extensions.StageContext(time_s)
        disparity = extensions.apply_stage(self.extensions, "disparity", disparity, valid, ctx)
        disparity = torch.where(valid, disparity, torch.zeros_like(disparity))
        depth = disparity_to_depth(disparity, self.cfg.focal_baseline)
        return extensions.apply_stage(self.extensions, "depth", depth, valid, ctx), disparity

    def sensor_noise(self, ir_clean: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Noise-free captures (B, 1, H, W) -> what the camera records: the ``ir`` stage extensions, then f_n.

        Frames are drawn one after another, so a batch gets the same noise as the frames one by one.
        """
        ctx = extensions.StageContext(None, generator)
        out = []
        for b in range(ir_clean.shape[0]):
            x = extensions.apply_stage(self.extensions, "ir", ir_clean[b : b + 1], None, ctx)
            out.append(self.capture.add_noise(x, generator))
        return torch.cat(out)

    def sense(self, ir_clean, shadow, depth_clean, time_s=None, generator=None) -> SimResult:
        """Everything after the geometry: sensor noise, matching, depth, post-process. Inputs (B, 1, H, W); time_s (B,).

        ``dds diagnose`` calls this on cached noise-free captures (the ray tracing does not depend on the sensor's
        noise or extensions).
        """
        ir = self.sensor_noise(ir_clean, generator)
        depth, valid, disparity, peak = self.match(ir, shadow, depth_clean, time_s)
        depth = self.post(depth, depth_clean, shadow, valid, generator)
        return SimResult(depth, valid, ir, depth_clean, shadow, disparity, peak)

    def capture_clean(self, scene: MitsubaScene, rotation, translation, offsets=None):
        """Noise-free captures of frames: (ir_clean, depth_clean, shadow), each (B, 1, H, W)."""
        rots = rotation.reshape(-1, 3, 3)
        trans = translation.reshape(-1, 3)
        caps = [self.capture(scene, r, t, offsets, noise=False) for r, t in zip(rots, trans, strict=True)]
        return tuple(torch.cat([getattr(c, k) for c in caps]) for k in ("ir", "depth_clean", "shadow"))

    def forward(
        self,
        scene: MitsubaScene,
        rotation: torch.Tensor,
        translation: torch.Tensor,
        offsets: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        time_s: torch.Tensor | None = None,
    ) -> SimResult:
        """Simulate frames.

        Args:
            scene: the Mitsuba scene.
            rotation: (3, 3) or (B, 3, 3) camera optical frame to world.
            translation: (3,) or (B, 3) camera centre, world frame, metres.
            offsets: optional (N_obj, 3) object translations to differentiate the scene through.
            generator: torch generator for all noise (determinism).
            time_s: optional (B,) seconds since the capture started (time-dependent extensions).
        Returns:
            SimResult with (B, 1, H, W) tensors.
        """
        ir_clean, depth_clean, shadow = self.capture_clean(scene, rotation, translation, offsets)
        return self.sense(ir_clean, shadow, depth_clean, time_s, generator)
