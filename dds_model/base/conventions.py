"""Every convention in one place: frames, pixel centres, units, invalid values, rotations.

- Units: metres and seconds inside; millimetres only in uint16 images.
- Camera optical frame: x right, y down, z forward. Pixel (u, v) has its centre at integer coordinates (OpenCV / ROS
  CameraInfo convention), so the ray through column u has x/z = (u - cx) / fx.
- The emitter sits at +baseline along the camera's x axis, with the camera's orientation, so a point at depth z appears
  in the camera shifted by d = f * b / z pixels to the right of where the pattern's reference at infinity puts it:
  I_c(u) = I_o(u - d).
- Depth is z along the optical axis (not ray length). uint16 images hold millimetres with 0 = invalid (REP 118,
  ``16UC1``); float images hold metres with NaN = invalid (``32FC1``). Quantisation rounds, then clamps.
- Rotations: ``rotation_rpy_deg`` = (roll about x, pitch about y, yaw about z), R = Rz(yaw) Ry(pitch) Rx(roll).
  Quaternions are (x, y, z, w), Hamilton, as in ROS.
"""

from __future__ import annotations

import math

import numpy as np
import torch

DEPTH_FRAME_ID = "camera_depth_optical_frame"
MM_PER_M = 1000.0
UINT16_MAX = 65535
# IR images are stored as uint16 PNG holding round(I * IR_PNG_SCALE), I in the capture's intensity units.
IR_PNG_SCALE = 1000.0
# The emitter's intensity factor eta_c is given as in the paper (A.3), where the falloff eta_c / z_e^2 takes z_e in mm.
FALLOFF_LENGTH_UNIT_M = 1e-3


def depth_m_to_mm_u16(depth_m: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """Metres (float, NaN or 0 invalid) to uint16 millimetres with 0 = invalid: round, then clamp.

    Args:
        depth_m: (..., H, W) depth in metres.
        valid: optional boolean mask of the same shape; False pixels become 0.
    Returns:
        uint16 array of the same shape.
    """
    d = np.asarray(depth_m, dtype=np.float64)
    ok = np.isfinite(d) & (d > 0)
    if valid is not None:
        ok &= np.asarray(valid, dtype=bool)
    mm = np.clip(np.rint(np.where(ok, d, 0.0) * MM_PER_M), 0, UINT16_MAX).astype(np.uint16)
    mm[~ok] = 0
    return mm


def depth_mm_u16_to_m(depth_mm: np.ndarray) -> np.ndarray:
    """uint16 millimetres (0 invalid) to float32 metres with NaN = invalid."""
    d = np.asarray(depth_mm).astype(np.float32) / MM_PER_M
    d[np.asarray(depth_mm) == 0] = np.nan
    return d


def disparity_to_depth(disparity_px: torch.Tensor, focal_baseline_px_m: float) -> torch.Tensor:
    """z = f * b / d (paper section 3). Non-positive disparities give 0 (invalid), without dividing by zero."""
    safe = torch.where(disparity_px > 0, disparity_px, torch.ones_like(disparity_px))
    return torch.where(disparity_px > 0, focal_baseline_px_m / safe, torch.zeros_like(disparity_px))


def disparity_range_px(focal_px: float, baseline_m: float, z_min_m: float, z_max_m: float) -> tuple[int, int]:
    """[round(f b / z_max), round(f b / z_min)] (paper 3.1.1)."""
    fb = focal_px * baseline_m
    return int(round(fb / z_max_m)), int(round(fb / z_min_m))


def rpy_deg_to_matrix(rpy_deg) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll), angles in degrees, as a (3, 3) float64 array."""
    r, p, y = (math.radians(a) for a in rpy_deg)
    rx = np.array([[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]])
    ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
    rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    return rz @ ry @ rx


def rpy_deg_to_matrix_torch(rpy_deg: torch.Tensor) -> torch.Tensor:
    """rpy_deg_to_matrix for (..., 3) torch angles (degrees), differentiable: (..., 3, 3)."""
    r, p, y = torch.deg2rad(rpy_deg).unbind(-1)
    one, zero = torch.ones_like(r), torch.zeros_like(r)

    def mat(rows):
        return torch.stack([torch.stack(row, -1) for row in rows], -2)

    rx = mat([[one, zero, zero], [zero, r.cos(), -r.sin()], [zero, r.sin(), r.cos()]])
    ry = mat([[p.cos(), zero, p.sin()], [zero, one, zero], [-p.sin(), zero, p.cos()]])
    rz = mat([[y.cos(), -y.sin(), zero], [y.sin(), y.cos(), zero], [zero, zero, one]])
    return rz @ ry @ rx


def matrix_to_rpy_deg(r: np.ndarray) -> np.ndarray:
    """The inverse of rpy_deg_to_matrix: (roll, pitch, yaw) in degrees, pitch in [-90, 90] (roll 0 at the pole)."""
    r = np.asarray(r, dtype=np.float64)
    pitch = math.asin(max(-1.0, min(1.0, -r[2, 0])))
    if abs(r[2, 0]) < 1.0 - 1e-9:
        roll, yaw = math.atan2(r[2, 1], r[2, 2]), math.atan2(r[1, 0], r[0, 0])
    else:  # gimbal lock: only roll - yaw (or roll + yaw) is defined
        roll, yaw = 0.0, math.atan2(-r[0, 1], r[1, 1])
    return np.degrees([roll, pitch, yaw])


def quaternion_xyzw_to_matrix(q) -> np.ndarray:
    """Unit quaternion (x, y, z, w) to a (3, 3) rotation matrix. Raises ValueError if |q| is not 1 (to 1e-3)."""
    x, y, z, w = (float(v) for v in q)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if not math.isfinite(n) or abs(n - 1.0) > 1e-3:
        raise ValueError(f"quaternion norm is {n:.6g}, not 1")
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quaternion_xyzw(r: np.ndarray) -> np.ndarray:
    """(3, 3) rotation matrix to a unit quaternion (x, y, z, w) with w >= 0."""
    m = np.asarray(r, dtype=np.float64)
    t = np.trace(m)
    if t > 0:
        s = math.sqrt(t + 1.0) * 2
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return q if q[3] >= 0 else -q


def is_rotation(r: np.ndarray, tol: float = 1e-4) -> bool:
    """True if ``r`` is orthonormal with determinant +1 (to ``tol``)."""
    r = np.asarray(r, dtype=np.float64)
    return r.shape == (3, 3) and np.allclose(r @ r.T, np.eye(3), atol=tol) and abs(np.linalg.det(r) - 1) < tol


def pixel_rays_optical(
    width: int, height: int, fx: float, fy: float, cx: float, cy: float, u0: int = 0
) -> torch.Tensor:
    """Directions (H, W, 3) with z = 1 through pixel centres, in the optical frame (float64).

    Column u (starting at ``u0``) and row v give ((u - cx) / fx, (v - cy) / fy, 1).
    """
    u = torch.arange(u0, u0 + width, dtype=torch.float64)
    v = torch.arange(height, dtype=torch.float64)
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    return torch.stack([(uu - cx) / fx, (vv - cy) / fy, torch.ones_like(uu)], dim=-1)
