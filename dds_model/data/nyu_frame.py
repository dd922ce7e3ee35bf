"""The real Kinect V1 frame of ``dds_model/resources/real_kinect_frames`` (NYU Depth V2) and the floor plane it shows.

The file is read as its SOURCE.md says: little-endian uint16 after the 17-byte header, z = 351.3 / (1092.5 - raw) m,
2047 = no data. The floor is found by RANSAC on the lower image half and refitted by total least squares.
"""

from __future__ import annotations

import functools
from pathlib import Path

import cv2
import numpy as np

from dds_model.base.conventions import matrix_to_rpy_deg, pixel_rays_optical

FRAME_SIZE = (640, 480)  # width, height
PGM_HEADER_BYTES = 17
NYU_NO_DATA = 2047
NYU_DEPTH_A, NYU_DEPTH_B = 351.3, 1092.5  # z = A / (B - raw), metres (NYU toolbox)
NYU_INTRINSICS = {"fx_px": 582.6245, "fy_px": 582.6910, "cx_px": 313.0448, "cy_px": 238.4439}
RAW_STEPS_PER_PX = 8  # the Kinect's raw disparity counts 1/8 px


def nyu_lattice(baseline_m: float) -> dict:
    """The ``disparity_quantization`` block whose values are the frame's: the toolbox's z = A / (B - raw) is the raw
    1/8 px disparity at f b = A / 8 (f = 585.5 px at 7.5 cm, neither the PrimeSense table's 575.8 nor NYU's calibrated
    582.6), on the lattice d = (B - raw) / 8, offset (B mod 1) / 8; depth in metres, not floored."""
    return {"steps_per_px": RAW_STEPS_PER_PX, "offset_px": (NYU_DEPTH_B % 1.0) / RAW_STEPS_PER_PX,
            "depth_rounding": "none", "focal_px": NYU_DEPTH_A / RAW_STEPS_PER_PX / baseline_m}  # fmt: skip


def with_lattice_at_its_fx(sensor):
    """``sensor`` with its lattice (if any) taken in its own pixels (``focal_px`` 0): how the noise study's NYU floor
    was simulated before the lattice had a focal length of its own. The frame's own lattice (``with_nyu_lattice``)
    and the table's (the preset's 575.8 px) both move its unit-off whole residual beyond 4.5 m above the real's
    (x1.04 at 4.875 m with the frame's, x1.10 at 5.625 m with the table's), which
    ``test_the_units_distortion_is_what_closes_the_floors_whole_residual`` asserts below; that is not yet studied, so
    the study keeps its figures' lattice."""
    return _with_lattice(sensor, lambda q: {**q, "focal_px": 0.0})


def with_nyu_lattice(sensor):
    """``sensor`` with the frame's lattice (``nyu_lattice``) where it has one (a sensor without one keeps none)."""
    return _with_lattice(sensor, lambda q: nyu_lattice(sensor.baseline_m))


def _with_lattice(sensor, block):
    """``sensor`` with its ``disparity_quantization`` block replaced by ``block(old block)``; unchanged without one."""
    ext = sensor.extensions
    if "disparity_quantization" not in ext:
        return sensor
    return sensor.replace(extensions={**ext, "disparity_quantization": block(ext["disparity_quantization"])})


RANSAC_ITERATIONS = 400
RANSAC_INLIER_M = 0.03  # point-to-plane distance of a RANSAC inlier
FLOOR_BAND_M = 0.05  # a pixel is floor if its depth is within this of the plane's depth along its ray
FLOOR_SEARCH_FROM_ROW = 240  # the floor is searched for in the lower half of the image
OBJECT_ABOVE_M = 0.10  # a real depth this far off the floor plane is an object standing on or in front of it


def read_nyu_depth(path: Path) -> np.ndarray:
    """(480, 640) float64 depth in metres, NaN where the device gave no data."""
    raw = np.fromfile(path, dtype="<u2", offset=PGM_HEADER_BYTES)
    w, h = FRAME_SIZE
    if raw.size != w * h:
        raise ValueError(f"{path}: expected {w} x {h} samples after the header, got {raw.size}")
    raw = raw.reshape(h, w).astype(np.float64)
    return np.where(raw >= NYU_NO_DATA, np.nan, NYU_DEPTH_A / (NYU_DEPTH_B - raw))


def rays(height: int, width: int) -> np.ndarray:
    k = NYU_INTRINSICS
    return pixel_rays_optical(width, height, k["fx_px"], k["fy_px"], k["cx_px"], k["cy_px"]).numpy()


def fit_floor(z: np.ndarray, seed: int = 0) -> tuple[np.ndarray, float]:
    """Plane n . p = d (|n| = 1, d > 0) through the floor: RANSAC on the lower image half, least squares refit."""
    pts = rays(*z.shape) * z[..., None]
    cand = pts[FLOOR_SEARCH_FROM_ROW:][np.isfinite(z[FLOOR_SEARCH_FROM_ROW:])]
    rng = np.random.default_rng(seed)
    best, best_count = None, -1
    for _ in range(RANSAC_ITERATIONS):
        a, b, c = cand[rng.choice(len(cand), 3, replace=False)]
        n = np.cross(b - a, c - a)
        if np.linalg.norm(n) < 1e-9:
            continue
        n /= np.linalg.norm(n)
        count = int((np.abs(cand @ n - n @ a) < RANSAC_INLIER_M).sum())
        if count > best_count:
            best, best_count = (n, float(n @ a)), count
    n, d = best
    for _ in range(3):  # least squares (total) on the inliers, re-selected with each refit
        inl = cand[np.abs(cand @ n - d) < RANSAC_INLIER_M]
        centre = inl.mean(0)
        n = np.linalg.eigh(np.cov((inl - centre).T))[1][:, 0]
        d = float(n @ centre)
    return (n, d) if d > 0 else (-n, -d)


def plane_depth(n: np.ndarray, d: float, height: int, width: int) -> np.ndarray:
    """Depth z of the plane along every pixel's ray (NaN where the ray misses it in front of the camera)."""
    denom = rays(height, width) @ n
    z = np.where(np.abs(denom) > 1e-9, d / np.where(np.abs(denom) > 1e-9, denom, 1.0), np.nan)
    return np.where(z > 0, z, np.nan)


def plane_pose(n: np.ndarray, d: float) -> dict:
    """Scene-file pose of a plane primitive (local z = n) through the point of the plane nearest the camera."""
    e1 = np.cross([0.0, 0.0, 1.0], n)
    e1 /= np.linalg.norm(e1)
    r = np.stack([e1, np.cross(n, e1), n], axis=1)
    return {"translation": (n * d).tolist(), "rotation_rpy_deg": matrix_to_rpy_deg(r).tolist()}


def nyu_floor(path: str | Path, seed: int = 0):
    """(depth, plane depth, floor mask, plane normal, plane offset) of the real frame ``path`` (NYU_depth.pgm of
    ``dds_model/resources/real_kinect_frames``): (480, 640) arrays, metres,
    NaN where no data / no plane; floor pixels are real depths within FLOOR_BAND_M of the plane. ``seed``: RANSAC's.
    The fit is done once per file and seed (the arrays returned are copies)."""
    return tuple(a.copy() for a in _nyu_floor(str(Path(path).resolve()), seed))


@functools.lru_cache(maxsize=4)
def _nyu_floor(path: str, seed: int):
    z = read_nyu_depth(Path(path))
    n, d = fit_floor(z, seed)
    zp = plane_depth(n, d, *z.shape)
    floor = np.isfinite(z) & np.isfinite(zp) & (np.abs(z - zp) < FLOOR_BAND_M)
    return z, zp, floor, n, np.float64(d)


def holes_at_objects(z: np.ndarray, zp: np.ndarray, floor: np.ndarray, region: np.ndarray, border: int) -> np.ndarray:
    """The real frame's floor holes that are not the floor's: each connected patch (8-neighbours) of ``region``
    pixels without data that touches an object (a real depth more than OBJECT_ABOVE_M off the plane), a pixel outside
    ``region``'s plane (no plane depth) or the ``border`` px frame. (H, W) bool.

    Such a patch is the shadow or the occlusion of something standing on the floor (in the NYU frame: the pole, the
    boxes, the chair at the right edge), which a simulation of the bare plane cannot show. In that frame it is every
    hole: the floor itself has none.
    """
    holes = region & ~floor
    objects = (np.isfinite(z) & np.isfinite(zp) & (np.abs(np.nan_to_num(z - zp)) > OBJECT_ABOVE_M)) | ~np.isfinite(zp)
    objects[: border + 1], objects[-border - 1 :], objects[:, : border + 1], objects[:, -border - 1 :] = (True,) * 4
    _, labels = cv2.connectedComponents(holes.astype(np.uint8), connectivity=8)
    near = cv2.dilate(objects.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    touching = np.unique(labels[near & holes])
    return holes & np.isin(labels, touching[touching > 0])
