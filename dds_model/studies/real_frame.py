"""The real Kinect V1 frame (NYU Depth V2) as a capture folder whose scene is the frame's fitted floor plane.

``make_capture`` keeps the whole frame (``examples/real_kinect_fit.py`` fits the noise to it); ``make_floor_capture``
keeps only the bottom rows where the floor fills at least ``FLOOR_ROW_SHARE`` of the row (rows 391 .. 479; the other
rows are mostly furniture the scene does not describe), sets the few non-floor pixels there to 0 ("no data"), and can
subsample (``examples/real_kinect_diagnose.py`` diagnoses it): ``scale`` k keeps every k-th pixel of every k-th row
(the depth values are untouched, so the device's disparity lattice survives: 1/8 px of the full image is 1/(8k) px
of the subsampled one) and scales the intrinsics and the pattern's focal length to match; the rows above the floor
are cropped (only cy moves).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np

from dds_model.base.conventions import depth_m_to_mm_u16
from dds_model.config import SceneConfig, load_sensor, parse_scene
from dds_model.config.rescale import scaled_sensor
from dds_model.data.io import CaptureWriter
from dds_model.data.nyu_frame import (
    FLOOR_BAND_M,
    NYU_INTRINSICS,
    fit_floor,
    plane_depth,
    plane_pose,
    read_nyu_depth,
    with_nyu_lattice,
)

PLANE_SIZE_M = 40.0  # the scene's floor plane, metres (much larger than what the camera sees)
FLOOR_ROW_SHARE = 0.8  # make_floor_capture keeps a row when this share of its pixels is floor


def floor_scene(n: np.ndarray, d: float) -> SceneConfig:
    """The scene of the frame: one large plane with normal ``n`` at distance ``d`` (m) from the camera."""
    return parse_scene(
        {"objects": [{"name": "floor", "primitive": "plane", "size": [PLANE_SIZE_M, PLANE_SIZE_M],
                      "pose": plane_pose(n, d)}]},
        "real_kinect_floor",
    )  # fmt: skip


def floor_pixels(z: np.ndarray, seed: int = 0) -> tuple[np.ndarray, float, np.ndarray, np.ndarray]:
    """The frame's floor: (normal n, distance d m, (H, W) plane depth m, (H, W) bool floor pixels) of depth ``z``
    ((H, W) m, NaN where no data): the pixels within FLOOR_BAND_M of the fitted plane along their ray."""
    n, d = fit_floor(z, seed)
    zp = plane_depth(n, d, *z.shape)
    floor = np.isfinite(z) & np.isfinite(zp) & (np.abs(z - zp) < FLOOR_BAND_M)
    return n, d, zp, floor


def make_capture(out: Path, z: np.ndarray, n: np.ndarray, d: float, floor: np.ndarray, preset: str | Path) -> Path:
    """Write the real frame as a capture folder whose scene is the fitted floor plane: the real depth, ``preset``
    (the paper's Kinect V1) with NYU Depth V2's intrinsics, and ``floor_mask.png`` marking the floor pixels."""
    sensor = with_nyu_lattice(load_sensor(preset).replace(name="kinect_v1_nyu", **NYU_INTRINSICS))
    with CaptureWriter(out, sensor, floor_scene(n, d)) as w:
        w.add(0, 0, depth_m_to_mm_u16(np.nan_to_num(z), np.isfinite(z)), np.eye(3), np.zeros(3), [0, 0, 0, 1.0])
        ok, png = cv2.imencode(".png", floor.astype(np.uint8) * 255)
        w.write_file("floor_mask.png", png.tobytes())
    return out


def make_floor_capture(out: Path, frame: Path, preset: str | Path, scale: int = 1, seed: int = 0) -> Path:
    """Write the real frame's floor rows as a capture folder (see the module doc; ``out`` is replaced).

    Args:
        out: the capture folder.
        frame: the raw NYU Depth V2 Kinect frame (PGM).
        preset: the sensor file whose model the capture holds (NYU's intrinsics replace its own; the examples and
            tests pass the paper's Kinect V1).
        scale: keep every ``scale``-th pixel of every ``scale``-th row.
        seed: the floor fit's RANSAC seed.
    Returns:
        ``out``.
    """
    z = read_nyu_depth(frame)
    n, d, _, floor = floor_pixels(z, seed)
    full = floor.mean(1) >= FLOOR_ROW_SHARE
    top = int(np.flatnonzero(~full)[-1]) + 1 if not full.all() else 0  # the rows below the last mostly-other row
    top += (-top) % scale  # keep the subsampling grid of the full image
    z = np.where(floor, z, 0.0)[top::scale, ::scale]
    top //= scale
    k = NYU_INTRINSICS
    # A lattice keeps the frame's values at every scale (every k-th pixel of the full-size frame).
    sensor = scaled_sensor(with_nyu_lattice(load_sensor(preset).replace(**k)), scale, scale_lattice=True).replace(
        name=f"kinect_v1_nyu_1_{scale}",
        width_px=z.shape[1],
        height_px=z.shape[0],
        cx_px=k["cx_px"] / scale,
        cy_px=k["cy_px"] / scale - top,
    )
    if out.exists():
        shutil.rmtree(out)
    with CaptureWriter(out, sensor, floor_scene(n, d)) as w:
        w.add(0, 0, depth_m_to_mm_u16(z, z > 0), np.eye(3), np.zeros(3), [0, 0, 0, 1.0])
    return out
