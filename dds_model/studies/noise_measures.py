"""The noise study's measurements, each a small function the study composes into its tables and the core tests
use as their oracle (tests/sim/test_kinect_preset.py, test_slanted_rematch.py, test_recentre.py): the published
Kinect V1 noise models, a robust spread, one wall's errors, a distance row (phase-averaged walls), a tilt row (the
band within TILT_BAND of z), an edge's column per row (lateral noise), the real NYU floor's bands, and the residual
decompositions (local part, smooth part, plane residual, correlation length). Each is tested on numpy-made data in
tests/studies/test_noise_measures.py; ``noise_study`` only runs them over its grids and writes tables and plots.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from dds_model.base.conventions import depth_m_to_mm_u16
from dds_model.config import SensorConfig, parse_scene
from dds_model.data import nyu_frame
from dds_model.sim.pipeline import DDSPipeline
from dds_model.sim.scene import MitsubaScene

TILT_BAND = 0.05  # a tilted wall's sigma_z is measured on its pixels within 5 % of z (see tilt_row)
PHASES = 4  # walls per distance, spread over one reference period of disparity
MISMATCH_PX = 0.5  # a disparity error above this is a wrong correlation peak, not noise
EDGE_DISTANCE_M = 1.5  # the lateral-noise target
EDGE_TARGET_WIDTH_M = 0.8
EDGE_SEARCH_PX = 12  # how far beyond the true edge a fattened edge is looked for
EDGE_OFFSET_M = -0.3  # target centre left of the axis: its right edge near the image centre
NYU_BAND_M = 0.25
NYU_MIN_PIXELS = 300
NYU_CROP_MARGIN_ROWS = 8
# The device's noise on the real floor is its residual minus the residual's local mean over this window (px), the same
# for the simulation: the real residual also holds the floor's unflatness and the unit's smooth depth distortion,
# which a plane in the simulation has no reason to have (see nyu_floor_rows).
NYU_LOCAL_PX = 31
BORDER_PX = 12  # block half-width plus a margin
OUTLIER_SIGMAS = 5.0
MAD_TO_SIGMA = 1.4826
# The real Kinect's lattice (kinect_depth_levels/SOURCE.md): 1/z = 1/1200 - k * 0.1042/36000 per mm.
LATTICE_INV0_PER_MM = 1.0 / 1200.0
LATTICE_STEP_PER_MM = 0.1042 / 36000.0
LATTICE_STEPS_PER_PX = 8


def nguyen_sigma_m(z_m, theta_rad=0.0):
    """Nguyen et al. 2012 axial noise, metres (docs/data.md)."""
    z = np.asarray(z_m, dtype=float)
    th = np.asarray(theta_rad, dtype=float)
    return 0.0012 + 0.0019 * (z - 0.4) ** 2 + 0.0001 / np.sqrt(z) * th**2 / (math.pi / 2 - th) ** 2


def nguyen_lateral_px(theta_rad):
    """Nguyen et al. 2012 lateral noise at a depth edge, pixels."""
    th = np.asarray(theta_rad, dtype=float)
    return 0.8 + 0.035 * th / (math.pi / 2 - th)


def mismatch_floor_m(z_m: float, focal_baseline: float) -> float:
    """Half a pixel of disparity as depth at z: errors within it are never called mismatches."""
    return MISMATCH_PX * z_m * z_m / focal_baseline


def khoshelham_sigma_m(z_m):
    """Khoshelham and Oude Elberink 2012 axial noise, metres."""
    return 1.425e-3 * np.asarray(z_m, dtype=float) ** 2


def robust_spread(err: np.ndarray, floor_m: float = 0.0) -> tuple[float, float]:
    """(std after removing gross mismatches, share removed).

    A mismatch is an error farther from the median than OUTLIER_SIGMAS robust sigmas (MAD) and than ``floor_m``. The
    floor matters for quantised depth, where most pixels share one value and the MAD collapses to 0.
    """
    if err.size == 0:
        return float("nan"), float("nan")
    med = np.median(err)
    mad = MAD_TO_SIGMA * np.median(np.abs(err - med))
    keep = np.abs(err - med) <= max(OUTLIER_SIGMAS * mad, floor_m, 1e-9)
    return float(np.std(err[keep])), float(1.0 - keep.mean())


def kinect_lattice_mm(z_max_mm: int = 10000) -> np.ndarray:
    """Every depth value (mm) of the real Kinect's lattice up to z_max_mm: floor(1 / (1/1200 - k 0.1042/36000))."""
    k = np.arange(-4000, 4000)
    inv = LATTICE_INV0_PER_MM - k * LATTICE_STEP_PER_MM
    z = np.floor(1.0 / inv[inv > 1.0 / z_max_mm]).astype(np.int64)
    return np.unique(z[z > 0])


def kinect_lattice_sensor(cfg: SensorConfig) -> SensorConfig:
    """``cfg`` with the real device's f b (43,186 px mm, f = 575.8 px) and disparity_quantization on its lattice."""
    fb_mm = 1.0 / (LATTICE_STEP_PER_MM * LATTICE_STEPS_PER_PX)
    f = fb_mm / (cfg.baseline_m * 1000.0)
    offset = ((fb_mm * LATTICE_INV0_PER_MM * LATTICE_STEPS_PER_PX) % 1.0) / LATTICE_STEPS_PER_PX
    ext = {"steps_per_px": LATTICE_STEPS_PER_PX, "offset_px": offset, "depth_rounding": "floor"}
    return cfg.replace(fx_px=f, fy_px=f, extensions={**cfg.extensions, "disparity_quantization": ext})


def wall(z_m: float, tilt_deg: float = 0.0):
    return parse_scene(
        {"objects": [{"name": "wall", "primitive": "plane", "size": [30.0, 30.0],
                      "pose": {"translation": [0.0, 0.0, z_m], "rotation_rpy_deg": [0.0, tilt_deg, 0.0]}}]},
        "noise-study wall",
    )  # fmt: skip


def unit_response(pipe: DDSPipeline, truth: np.ndarray) -> np.ndarray:
    """The depth (m, H x W) a noise-free sensor with the pipeline's ``unit_distortion`` (if any) reports for the true
    depth ``truth``: f b / (f b / z + the unit's disparity error). The unit's pattern is the same in every frame, a
    per-pixel bias: what Nguyen's and Landau's per-pixel errors spread around."""
    if "unit_distortion" not in pipe.extensions:
        return truth
    unit = pipe.extensions["unit_distortion"]
    fb = pipe.cfg.focal_baseline
    shift = unit.shift_px()[0, 0].numpy()
    return np.where(truth > 0, fb / (fb / np.where(truth > 0, truth, 1.0) + shift), truth)


def simulate_wall(pipe: DDSPipeline, z_m: float, tilt_deg: float, seed: int):
    """Errors (m), radii (px) and true depths (m) of the valid pixels of one wall frame, the emitted mm, and the share
    of the wall's pixels inside the BORDER_PX border that have depth. The errors are taken from the unit's response
    (``unit_response``): the sensor's noise, not its unit's static pattern (which the NYU floor's whole residual
    holds, ``nyu_floor_rows``)."""
    cfg = pipe.cfg
    with torch.no_grad():
        res = pipe(MitsubaScene(wall(z_m, tilt_deg)), torch.eye(3), torch.zeros(3),
                   generator=torch.Generator().manual_seed(seed))  # fmt: skip
    b = BORDER_PX
    valid = res.valid[0, 0].numpy().copy()
    valid[:b], valid[-b:], valid[:, :b], valid[:, -b:] = False, False, False, False
    depth, truth = res.depth[0, 0].numpy(), res.depth_clean[0, 0].numpy()
    valid &= truth > 0
    surface = np.zeros_like(valid)
    surface[b:-b, b:-b] = truth[b:-b, b:-b] > 0
    v, u = np.nonzero(valid)
    radius = np.hypot(u - cfg.cx_px, v - cfg.cy_px)
    mm = depth_m_to_mm_u16(depth, valid)
    share = float(valid.sum() / max(int(surface.sum()), 1))
    return depth[valid] - unit_response(pipe, truth)[valid], radius, truth[valid], mm[mm > 0], share


def phase_offsets_m(cfg: SensorConfig, z_m: float, phases: int = PHASES) -> list[float]:
    """Distances around z whose disparities are spread evenly over one reference period (1 / n_sub px)."""
    fb = cfg.focal_baseline
    d = fb / z_m
    period = 1.0 / cfg.n_sub
    return [fb / (d + (k + 0.5) / phases * period - period / 2) for k in range(phases)]


def distance_row(pipe: DDSPipeline, label: str, z: float, seed: int, phases: int = PHASES) -> dict:
    """sigma_z at z: the RMS of the spreads of ``phases`` fronto-parallel walls around z."""
    fb = pipe.cfg.focal_baseline
    var, out, med, valid = [], [], [], []
    for k, zk in enumerate(phase_offsets_m(pipe.cfg, z, phases)):
        err, _, _, _, share = simulate_wall(pipe, zk, 0.0, seed + k)
        s, o = robust_spread(err, mismatch_floor_m(zk, fb))
        var.append(s * s)
        out.append(o)
        med.append(float(np.median(err)) if err.size else float("nan"))
        valid.append(share)
    return {"sensor": label, "z_m": float(z), "sigma_m": float(math.sqrt(np.mean(var))), "bias_m": float(np.mean(med)),
            "outliers": float(np.mean(out)), "valid": float(np.mean(valid)),
            "nguyen_m": float(nguyen_sigma_m(z)), "khoshelham_m": float(khoshelham_sigma_m(z))}  # fmt: skip


def tilt_row(pipe: DDSPipeline, label: str, z: float, alpha: float, seed: int) -> dict:
    """sigma_z of a wall at z tilted by alpha, on its pixels within TILT_BAND of z (``sigma_m``) and on all of them
    (``sigma_whole_m``).

    Nguyen's model is a function of the distance and the angle; the wall fills the frame, so tilted by 40 deg it spans
    1.0 .. 2.8 m of depth across the image at z = 1.5 m, and its whole spread is mostly the far side's larger
    distance noise (x1.8 of Nguyen at z, against x1.3 in the band). The band is the part of the wall at the distance
    the model is evaluated at, as Nguyen's target of finite size around the optical axis was.
    """
    err, _, truth, _, share = simulate_wall(pipe, z, alpha, seed)
    floor = mismatch_floor_m(z, pipe.cfg.focal_baseline)
    band = np.abs(truth - z) <= TILT_BAND * z
    s, out = robust_spread(err[band], floor)
    whole, _ = robust_spread(err, floor)
    theta = min(math.radians(alpha), math.radians(89))
    return {"sensor": label, "z_m": float(z), "alpha_deg": float(alpha), "sigma_m": s, "sigma_whole_m": whole,
            "outliers": out, "valid": share, "band_pixels": int(band.sum()),
            "nguyen_m": float(nguyen_sigma_m(z, theta))}  # fmt: skip


def edge_scene(theta_deg: float):
    """A target plate at EDGE_DISTANCE_M, turned by theta about its vertical axis, its right edge near the centre."""
    return parse_scene(
        {"objects": [{"name": "target", "primitive": "plane", "size": [EDGE_TARGET_WIDTH_M, 30.0],
                      "pose": {"translation": [EDGE_OFFSET_M, 0.0, EDGE_DISTANCE_M],
                               "rotation_rpy_deg": [0.0, theta_deg, 0.0]}}]},
        "noise-study edge",
    )  # fmt: skip


def edge_columns(on_target: np.ndarray, start: np.ndarray, stop: np.ndarray | None = None) -> np.ndarray:
    """Per row, the last ``on_target`` column in [start, stop) (the whole row from start without stop; -1: none)."""
    out = np.full(on_target.shape[0], -1, dtype=np.int64)
    for v in range(on_target.shape[0]):
        row = on_target[v, start[v] : None if stop is None else max(start[v], stop[v])]
        if row.any():
            out[v] = start[v] + row.size - 1 - int(np.argmax(row[::-1]))
    return out


def lateral_row(pipe: DDSPipeline, label: str, theta: float, seed: int) -> dict:
    """Nguyen's lateral noise: the spread over rows of the simulated edge column minus the true one, px."""
    with torch.no_grad():
        res = pipe(MitsubaScene(edge_scene(theta)), torch.eye(3), torch.zeros(3),
                   generator=torch.Generator().manual_seed(seed))  # fmt: skip
    truth, depth = res.depth_clean[0, 0].numpy(), res.depth[0, 0].numpy()
    valid = res.valid[0, 0].numpy()
    rows = slice(BORDER_PX, truth.shape[0] - BORDER_PX)
    truth, depth, valid = truth[rows], depth[rows], valid[rows]
    hit = truth > 0
    # Start each row's run well inside the target (a third of the way from its left edge to its right edge).
    left = np.argmax(hit, axis=1)
    right = edge_columns(hit, left)
    start = left + (right - left) // 3
    # The simulated edge: the last pixel with the target's depth up to EDGE_SEARCH_PX beyond the true edge (holes
    # inside the target do not end it; edge fattening and erosion both count).
    on_target = valid & (np.abs(depth - truth) < 0.05 * EDGE_DISTANCE_M) | valid & ~hit
    on_target &= np.abs(depth - EDGE_DISTANCE_M) < 0.5 * EDGE_DISTANCE_M
    sim = edge_columns(on_target, start, right + EDGE_SEARCH_PX)
    ok = (right > 0) & (sim > 0) & (right < truth.shape[1] - BORDER_PX)
    diff = (sim - right)[ok].astype(float)
    th = math.radians(theta)
    return {"sensor": label, "theta_deg": float(theta),
            "sigma_l_px": float(np.std(diff)) if diff.size else float("nan"),
            "bias_px": float(np.mean(diff)) if diff.size else float("nan"), "rows": int(ok.sum()),
            "nguyen_px": float(nguyen_lateral_px(th))}  # fmt: skip


def nyu_floor_rows(cfg: SensorConfig, label: str, seed: int, frame: str | Path) -> list[dict]:
    """The real frame's floor per 0.25 m band of plane depth: the residual spread (depth - plane, on floor pixels) and
    the hole share (no depth, among the pixels that are floor or holes) of the real frame and of the sensor's
    simulation of that plane (NYU Depth V2's intrinsics; the rows above the floor are cropped, rays unchanged).
    ``*floor_holes``: the same among the ``bare_pixels``, those that are not a real hole at an object (the shadows
    and occlusions of what stands on the real floor, nyu_frame.holes_at_objects): every real hole of the NYU frame is
    one, so the real share there is 0 and the bare plane's simulation is measured against the floor itself.
    ``*_local_m`` is the spread of the residual minus its local mean (``local_residual``, NYU_LOCAL_PX), real and
    simulated alike: the device's noise. The whole residual of the real floor also holds the floor's unflatness and the
    unit's smooth depth distortion (its spread drops from 16 .. 27 mm to 9 .. 18 mm, 0.74 .. 1.07 of Nguyen's model at
    the floor's distance and angle, while the simulation's, whose noise is fine-grained, changes by a few %; the two
    residuals' autocorrelations at lags 1 .. 12 px agree within 0.1).
    ``seed`` is the simulation's noise; the floor plane is the frame's own (one fit, whatever the seed). ``frame``:
    the NYU frame's file (``nyu_frame.nyu_floor``)."""
    z, zp, floor, n, d = nyu_frame.nyu_floor(frame)
    region = np.isfinite(zp) & (floor | ~np.isfinite(z))
    region &= np.cumsum(floor.any(1))[:, None] > 0  # rows from the floor's first one down
    r0 = max(0, int(np.nonzero(floor.any(1))[0].min()) - NYU_CROP_MARGIN_ROWS)
    sensor = nyu_frame.with_lattice_at_its_fx(cfg.replace(**nyu_frame.NYU_INTRINSICS))
    sensor = sensor.replace(height_px=sensor.height_px - r0, cy_px=sensor.cy_px - r0)
    scene = parse_scene(
        {"objects": [{"name": "floor", "primitive": "plane", "size": [40.0, 40.0],
                      "pose": nyu_frame.plane_pose(n, d)}]},
        "noise-study NYU floor",
    )  # fmt: skip
    pipe = DDSPipeline(sensor).eval()
    with torch.no_grad():
        res = pipe(MitsubaScene(scene), torch.eye(3), torch.zeros(3), generator=torch.Generator().manual_seed(seed))
    sim_depth, sim_valid = res.depth[0, 0].numpy().astype(float), res.valid[0, 0].numpy()
    b = BORDER_PX
    inside = np.zeros_like(region)
    inside[r0 + b : -b, b:-b] = True
    region &= inside
    sim_r = np.full(z.shape, np.nan)
    sim_r[r0:] = np.where(sim_valid, sim_depth - np.nan_to_num(zp[r0:]), np.nan)
    sim_ok = np.zeros_like(floor)
    sim_ok[r0:] = sim_valid
    real_r = z - zp
    sim_keep = floor & sim_ok & (np.abs(np.nan_to_num(sim_r, nan=1.0)) < nyu_frame.FLOOR_BAND_M)
    ray = nyu_frame.rays(*z.shape)
    incidence = np.degrees(np.arccos(np.clip(np.abs(ray @ n) / np.linalg.norm(ray, axis=-1), 0.0, 1.0)))
    # The real holes at objects (their shadows and occlusions) are left out of the second hole share of both frames.
    bare = region & ~nyu_frame.holes_at_objects(z, zp, floor, region, b)
    real_local = local_residual(np.nan_to_num(real_r), floor)
    sim_local = local_residual(np.nan_to_num(sim_r), sim_keep)
    rows = []
    lo = math.floor(np.nanmin(zp[floor]) / NYU_BAND_M) * NYU_BAND_M
    while lo < min(float(np.nanmax(zp[floor])), cfg.z_max_m):
        band = region & (zp >= lo) & (zp < lo + NYU_BAND_M)
        real_floor = band & floor
        if real_floor.sum() >= NYU_MIN_PIXELS:
            sim_floor = real_floor & sim_keep
            floor_m = mismatch_floor_m(lo, cfg.focal_baseline)
            real_s, _ = robust_spread(real_r[real_floor], floor_m)
            sim_s, _ = robust_spread(sim_r[sim_floor], floor_m)
            real_l, _ = robust_spread(real_local[real_floor], floor_m)
            sim_l, _ = robust_spread(sim_local[sim_floor], floor_m)
            centre, angle = lo + NYU_BAND_M / 2, float(np.median(incidence[real_floor]))
            rows.append({"sensor": label, "z_m": float(centre), "pixels": int(band.sum()),
                         "real_sigma_m": real_s, "sigma_m": sim_s,
                         "real_sigma_local_m": real_l, "sigma_local_m": sim_l,
                         "incidence_deg": angle, "nguyen_m": float(nguyen_sigma_m(centre, math.radians(angle))),
                         "real_holes": float(1 - floor[band].mean()),
                         "holes": float(1 - sim_ok[band].mean()),
                         "bare_pixels": int((band & bare).sum()),
                         "real_floor_holes": float(1 - floor[band & bare].mean()),
                         "floor_holes": float(1 - sim_ok[band & bare].mean())})  # fmt: skip
        lo += NYU_BAND_M
    return rows


def local_residual(residual: np.ndarray, mask: np.ndarray, size: int = NYU_LOCAL_PX) -> np.ndarray:
    """``residual`` minus its mean over the ``mask`` pixels of the size x size window around each pixel (NaN where
    ``mask`` is False): the part of a residual that varies faster than the window."""
    r = torch.from_numpy(np.where(mask, residual, 0.0))[None, None]
    m = torch.from_numpy(mask.astype(np.float64))[None, None]

    def pool(x):
        return torch.nn.functional.avg_pool2d(x, size, 1, size // 2, count_include_pad=True)[0, 0].numpy()

    mean = pool(r) / np.maximum(pool(m), 1e-12)
    return np.where(mask, residual - mean, np.nan)


def smooth_part(residual: np.ndarray, mask: np.ndarray, size: int = NYU_LOCAL_PX) -> np.ndarray:
    """The part of ``residual`` that ``local_residual`` takes away: its local mean (NaN where ``mask`` is False)."""
    return np.where(mask, residual - np.nan_to_num(local_residual(residual, mask, size)), np.nan)


def plane_residual(value: np.ndarray, mask: np.ndarray, rounds: int = 2) -> np.ndarray:
    """``value`` (H, W; a disparity, or an inverse depth: a plane's is affine in the pixels) minus the affine
    function of (u, v) fitted to it over ``mask`` by least squares, refitted without the pixels beyond 3 MADs of the
    previous fit (``rounds`` fits); NaN outside ``mask``."""
    v, u = np.nonzero(mask)
    a = np.stack([np.ones(len(u)), u, v], axis=1).astype(np.float64)
    y = value[mask].astype(np.float64)
    keep = np.ones(len(y), bool)
    for _ in range(rounds):
        coef, *_ = np.linalg.lstsq(a[keep], y[keep], rcond=None)
        r = y - a @ coef
        mad = np.median(np.abs(r[keep] - np.median(r[keep])))
        keep = np.abs(r) <= 3.0 * 1.4826 * mad + 1e-12
    out = np.full(value.shape, np.nan)
    out[mask] = r
    return out


def half_correlation_lag_px(field: np.ndarray, mask: np.ndarray, max_lag: int = 160) -> float:
    """The lag (px, along rows and columns alike: the mean of the two) at which ``field``'s autocorrelation over
    ``mask`` falls to 1/2, interpolated linearly between whole-pixel lags; max_lag if it never does."""
    f = np.where(mask, np.nan_to_num(field), 0.0)
    w = mask.astype(np.float64)

    def corr(dy: int, dx: int) -> float:
        h, wd = f.shape
        a, b = f[: h - dy, : wd - dx], f[dy:, dx:]
        m = w[: h - dy, : wd - dx] * w[dy:, dx:]
        return float((a * b * m).sum() / np.sqrt((a * a * m).sum() * (b * b * m).sum()))

    lags = []
    for axis in (0, 1):
        prev = 1.0
        for lag in range(1, max_lag + 1):
            c = corr(lag, 0) if axis == 0 else corr(0, lag)
            if c <= 0.5:
                lags.append(lag - (0.5 - c) / (prev - c))
                break
            prev = c
        else:
            lags.append(float(max_lag))
    return float(np.mean(lags))
