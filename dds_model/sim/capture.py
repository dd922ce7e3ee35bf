"""Pattern capture (paper 3.1, eq. 1 to 4): Mitsuba 3 traces the geometry, torch shades it differentiably.

For every camera pixel, Mitsuba gives the first surface point V and, tracing from the emitter towards V, the first
occluder. Torch then projects V into the emitter, looks the pattern up bilinearly (gamma_e, eq. 3), applies the soft
shadow map and falloff eta = eta_c / z_e^2 * (1 - sigmoid((z_e - z_hat - xi) / tau)) (eq. 4), the surface's IR
reflectance and the cosine of the emitter's incidence, adds the ambient term, and the reparameterised noise
f_n(I) = I + eps sigma_n + mu_n. The camera reads no negative intensity: the noisy image passes a soft floor at 0,
I_c = softplus(k f_n(I)) / k (k = ``IR_FLOOR_SHARPNESS``). Besides being what a photodiode does, the floor is what
makes mu_n observable at all: ZNCC is blind to a constant added to the image.

Camera rays carry the pixel footprint through one sample at the pixel centre; the spots' own extent comes from the
bilinear pattern (each pattern cell spans about 1.2 camera pixels with the default emitter focal length).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from dds_model.base.conventions import FALLOFF_LENGTH_UNIT_M, pixel_rays_optical
from dds_model.config import SensorConfig
from dds_model.sim.matching_kernels import fast_shade, kernels_apply
from dds_model.sim.pattern import Pattern
from dds_model.sim.scene import MitsubaScene

# Sharpness k of the soft floor at 0, per intensity unit: values above 5 / k = 0.025 pass within 0.7 % of themselves.
IR_FLOOR_SHARPNESS = 200.0


def soft_floor(x: torch.Tensor, sharpness: float = IR_FLOOR_SHARPNESS) -> torch.Tensor:
    """softplus(k x) / k: a differentiable max(x, 0)."""
    return F.softplus(x, beta=sharpness)


@dataclass(frozen=True)
class CaptureResult:
    """What the IR camera sees. All (1, 1, H, W)."""

    ir: torch.Tensor  # IR image I_c, intensity units (with noise)
    depth_clean: torch.Tensor  # noise-free depth z (optical axis), metres, 0 where no surface
    shadow: torch.Tensor  # soft shadow probability sigmoid((z_e - z_hat - xi) / tau), 0 where no surface
    hit: torch.Tensor  # bool, a surface was hit


def pattern_lookup(pattern: torch.Tensor, x_e: torch.Tensor, y_e: torch.Tensor) -> torch.Tensor:
    """Bilinear gamma_e(x_e, y_e): pattern (He, We), coordinates in pattern pixels (centres at integers), any shape.

    Outside the pattern the emitter sends nothing (0).
    """
    he, we = pattern.shape[-2:]
    grid = torch.stack([x_e / (we - 1) * 2 - 1, y_e / (he - 1) * 2 - 1], dim=-1).reshape(1, 1, -1, 2)
    g = F.grid_sample(
        pattern[None, None].to(grid.dtype), grid, mode="bilinear", padding_mode="zeros", align_corners=True
    )
    return g.reshape(x_e.shape)


def shade(
    points: torch.Tensor,
    normals: torch.Tensor,
    hit: torch.Tensor,
    reflectance: torch.Tensor,
    occluder_z: torch.Tensor,
    pattern: torch.Tensor,
    focal_e: float,
    baseline_m: float,
    eta_c: torch.Tensor,
    xi: torch.Tensor,
    tau: float,
    ambient: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Noise-free IR intensity and shadow probability of surface points (eq. 3 and 4).

    Args:
        points: (..., 3) surface points V in the camera optical frame, metres.
        normals: (..., 3) surface normals in the camera frame (either orientation).
        hit: (...) bool, V exists.
        reflectance: (...) IR albedo.
        occluder_z: (...) z_hat, camera-frame depth of the first surface on the emitter's ray towards V.
        pattern: (He, We) pattern gamma_e.
        focal_e: emitter focal length in pattern pixels.
        baseline_m: emitter offset along the camera's +x.
        eta_c: emitter intensity factor (falloff eta_c / z_e^2 with z_e in mm, paper A.3).
        xi: shadow bias, metres.
        tau: shadow sigmoid softness, metres.
        ambient: ambient IR irradiance, intensity units.
    Returns:
        (intensity, shadow), each (...).
    """
    he, we = pattern.shape[-2:]
    # V - e by components (reductions over a last axis of 3 are slow in torch: 4 ms for a norm at 640 x 480).
    ex, ey, ez = points[..., 0] - baseline_m, points[..., 1], points[..., 2]
    z_e = torch.where(hit, ez, torch.ones_like(ez))
    x_e = focal_e * ex / z_e + (we - 1) / 2
    y_e = focal_e * ey / z_e + (he - 1) / 2
    gamma = pattern_lookup(pattern, x_e, y_e)
    shadow = torch.sigmoid((z_e - occluder_z - xi) / tau)
    falloff = eta_c * (FALLOFF_LENGTH_UNIT_M / z_e) ** 2
    # |cos| of the incidence: |n . (e - V)| / |e - V|.
    dist = torch.sqrt(ex * ex + ey * ey + ez * ez).clamp_min(1e-9)
    cos_inc = (normals[..., 0] * ex + normals[..., 1] * ey + normals[..., 2] * ez).abs() / dist
    front = hit & (ez > 0)
    lit = gamma * falloff * (1 - shadow) * cos_inc
    intensity = torch.where(front, reflectance * (lit + ambient), torch.zeros_like(lit))
    return intensity, torch.where(front, shadow, torch.zeros_like(shadow))


def wall_intensity(
    cfg: SensorConfig, pattern: torch.Tensor, focal_e: float, depth_m: float, u0: int, width: int, eta_c, xi
) -> torch.Tensor:
    """IR image (H, width) of a fronto-parallel wall at ``depth_m``, columns u0 .. u0 + width - 1 (may lie outside).

    This is eq. 1 for a single flat surface parallel to the focal planes, where the ray-plane hit is closed form
    (V = ray * z), so the references need no ray tracing and stay differentiable in the pattern.
    """
    rays = pixel_rays_optical(width, cfg.height_px, cfg.fx_px, cfg.fy_px, cfg.cx_px, cfg.cy_px, u0=u0)
    rays = rays.to(pattern.dtype)
    points = rays * depth_m
    normals = torch.zeros_like(points)
    normals[..., 2] = -1.0
    hit = torch.ones(points.shape[:-1], dtype=torch.bool)
    ones = torch.ones(points.shape[:-1], dtype=pattern.dtype)
    # z_hat = z: nothing occludes a lone wall.
    intensity, _ = shade(
        points, normals, hit, ones, points[..., 2], pattern, focal_e, cfg.baseline_m, eta_c, xi,
        cfg.shadow_softness_m, 0.0,
    )  # fmt: skip
    return intensity


class Capture(nn.Module):
    """Holds the capture's learnable parameters (xi, eta_c, mu_n, sigma_n, pattern) and renders IR frames.

    Args:
        cfg: the sensor.
    """

    def __init__(self, cfg: SensorConfig):
        super().__init__()
        self.cfg = cfg
        self.pattern = Pattern(cfg.pattern)
        self.xi = nn.Parameter(torch.tensor(float(cfg.xi_m)))
        self.eta_c = nn.Parameter(torch.tensor(float(cfg.eta_c)))
        self.mu_n = nn.Parameter(torch.tensor(float(cfg.noise.mu_n)))
        self.sigma_n = nn.Parameter(torch.tensor(float(cfg.noise.sigma_n)))
        rays = pixel_rays_optical(cfg.width_px, cfg.height_px, cfg.fx_px, cfg.fy_px, cfg.cx_px, cfg.cy_px)
        self.register_buffer("rays_optical", rays.to(torch.float32), persistent=False)

    def forward(
        self,
        scene: MitsubaScene,
        rotation: torch.Tensor,
        translation: torch.Tensor,
        offsets: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        noise: bool = True,
    ) -> CaptureResult:
        """Render one frame.

        Args:
            scene: the Mitsuba scene.
            rotation: (3, 3) camera optical frame to world.
            translation: (3,) camera centre in the world, metres.
            offsets: optional ObjectMotion (or (N_obj, 3) object translations, world frame) to differentiate the scene
                through.
            generator: torch generator for the noise epsilon (determinism).
            noise: apply f_n; False gives the noise-free image.
        Returns:
            CaptureResult with (1, 1, H, W) tensors.
        """
        cfg = self.cfg
        h, w = cfg.height_px, cfg.width_px
        dtype = self.xi.dtype  # shading runs in the parameters' dtype (float64 for gradient checks)
        hits = scene.trace_camera(self.rays_optical.reshape(-1, 3), rotation, translation, cfg.baseline_m, offsets)
        points, normals = hits.points.to(dtype), hits.normals.to(dtype)
        occluder_z, reflectance = hits.occluder_z.to(dtype), hits.reflectance.to(dtype)
        pattern = self.pattern()
        inputs = (points, normals, occluder_z, reflectance, pattern, self.eta_c, self.xi)
        if not (torch.is_grad_enabled() and any(t.requires_grad for t in inputs)) and kernels_apply(*inputs):
            # Nothing to differentiate (the node, datasets, evaluation): the same shading in one C++ pass.
            ir, shadow, depth = fast_shade(
                points, normals, hits.hit, reflectance, occluder_z, pattern, self.pattern.focal_px, cfg.baseline_m,
                float(self.eta_c.detach()), float(self.xi.detach()), cfg.shadow_softness_m, cfg.ambient,
            )  # fmt: skip
        else:
            ir, shadow = shade(
                points, normals, hits.hit, reflectance, occluder_z, pattern, self.pattern.focal_px,
                cfg.baseline_m, self.eta_c, self.xi, cfg.shadow_softness_m, cfg.ambient,
            )  # fmt: skip
            depth = torch.where(hits.hit, points[:, 2], torch.zeros_like(points[:, 2]))
        if noise:
            ir = self.add_noise(ir, generator)
        shape = (1, 1, h, w)
        return CaptureResult(ir.reshape(shape), depth.reshape(shape), shadow.reshape(shape), hits.hit.reshape(shape))

    def add_noise(self, ir: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """The sensor's noise f_n(I) = I + eps sigma_n + mu_n, then the soft floor at 0 (any shape, intensity units)."""
        eps = torch.randn(ir.shape, generator=generator, dtype=ir.dtype)
        return soft_floor(ir + eps * self.sigma_n + self.mu_n)
