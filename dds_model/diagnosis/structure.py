"""The structure of the residual measured - simulated depth, for ``dds diagnose``'s report.

Per pixel the residual is the measured depth minus the mean of the simulated draws, where both have depth and the
comparison mask holds. Its structure is summarised by binned median curves against six factors (depth, image radius,
incidence angle, row, column, time) with the share of the residual's variance each curve explains (R^2, after
trimming gross mismatches), hole rates inside and outside shadows, and the set of distinct measured depth values
(with the disparity lattice they sit on, if any).
"""

from __future__ import annotations

import numpy as np
import torch

from dds_model.base.conventions import MM_PER_M, pixel_rays_optical
from dds_model.config import SensorConfig
from dds_model.sim.extensions import registry

FACTORS = ("depth_m", "radius", "incidence_deg", "row", "column", "time_s")
BINS = 12
PIXEL_BIN_PX = 4
TRIM_MADS = 5.0  # residuals further than this many robust sigmas from the median are gross mismatches
SHADOWED = 0.5  # shadow probability above which a pixel counts as shadowed
REPEAT_CLIP_M = 0.1


def residual(obs, sim) -> tuple[np.ndarray, np.ndarray]:
    """(N, H, W) residual, m (NaN where not comparable), and (N, H, W) simulated mean depth."""
    depth, valid = sim
    v = valid.to(depth.dtype)
    mean = (depth * v).sum(1) / v.sum(1).clamp_min(1)
    ok = (valid.any(1)) & (obs.measured[:, 0] > 0) & obs.mask[:, 0]
    r = torch.where(ok, obs.measured[:, 0] - mean, torch.full_like(mean, float("nan")))
    return r.numpy(), mean.numpy()


def repeatable(r: np.ndarray, clip_m: float = REPEAT_CLIP_M) -> tuple[float, float]:
    """(repeatable variance, total variance) of a residual (N, H, W), m^2: the mean over frame pairs of the product of
    their residuals at the same pixel (what repeats from frame to frame: a deterministic error), and the mean square.
    NaN with a single frame. Residuals are clipped to +-clip_m so a few gross mismatches do not decide."""
    x = np.clip(r, -clip_m, clip_m)
    total = float(np.nanmean(x**2)) if np.isfinite(x).any() else float("nan")
    prods = []
    for i in range(x.shape[0]):
        for j in range(i + 1, x.shape[0]):
            p = x[i] * x[j]
            if np.isfinite(p).sum() > 0:
                prods.append(float(np.nanmean(p)))
    return (float(np.mean(prods)) if prods else float("nan")), total


def factor_maps(obs, sensor: SensorConfig) -> dict[str, np.ndarray]:
    """Each factor as an (N, H, W) array."""
    n, _, h, w = obs.measured.shape
    clean = obs.depth_clean[:, 0].numpy()
    rays = pixel_rays_optical(w, h, sensor.fx_px, sensor.fy_px, sensor.cx_px, sensor.cy_px).numpy()  # (H, W, 3)
    x_n, y_n = rays[..., 0] / rays[..., 2], rays[..., 1] / rays[..., 2]
    pts = rays[None] * (clean / rays[None, ..., 2])[..., None]
    du = np.gradient(pts, axis=2)
    dv = np.gradient(pts, axis=1)
    nrm = np.cross(du, dv)
    nrm /= np.linalg.norm(nrm, axis=-1, keepdims=True).clip(1e-12)
    view = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    incidence = np.degrees(np.arccos(np.abs((nrm * view[None]).sum(-1)).clip(0, 1)))
    rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    return {
        "depth_m": clean,
        "radius": np.broadcast_to(np.hypot(x_n, y_n), (n, h, w)),
        "incidence_deg": incidence,
        "row": np.broadcast_to(rows, (n, h, w)).astype(np.float64),
        "column": np.broadcast_to(cols, (n, h, w)).astype(np.float64),
        "time_s": np.broadcast_to(obs.time_s.numpy()[:, None, None], (n, h, w)).astype(np.float64),
    }


def curve(x: np.ndarray, r: np.ndarray, bins: int = BINS) -> dict:
    """Median residual (mm) per bin of x (equal-count bins), the share of the residual variance the binned medians
    explain (``r2``), that variance (``total_mm2``, after trimming gross mismatches) and the part of it explained
    (``explained_mm2``)."""
    ok = np.isfinite(r) & np.isfinite(x)
    x, r = x[ok], r[ok]
    if r.size < 2 * bins:
        return {"centres": [], "median_mm": [], "count": [], "r2": float("nan"), "explained_mm2": 0.0, "total_mm2": 0.0}
    med = np.median(r)
    mad = 1.4826 * np.median(np.abs(r - med)) + 1e-12
    keep = np.abs(r - med) <= TRIM_MADS * mad
    x, r = x[keep], r[keep]
    values = np.unique(x)
    if 2 <= values.size <= bins:  # a discrete factor (time over a few frames): one bin per value
        edges = np.append(values, np.inf)
    else:
        edges = np.unique(np.quantile(x, np.linspace(0, 1, bins + 1)))
    variance_mm2 = float(np.var(r)) * MM_PER_M**2
    if edges.size < 3:  # a factor that does not vary (time in a single frame)
        return {"centres": [float(x.mean())], "median_mm": [float(np.median(r)) * MM_PER_M], "count": [int(r.size)],
                "r2": 0.0, "explained_mm2": 0.0, "total_mm2": variance_mm2}  # fmt: skip
    idx = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, edges.size - 2)
    centres, medians, counts = [], [], []
    fitted = np.zeros_like(r)
    for b in range(edges.size - 1):
        sel = idx == b
        if not sel.any():
            continue
        m = float(np.median(r[sel]))
        fitted[sel] = m
        centres.append(float(np.median(x[sel])))
        medians.append(m * MM_PER_M)
        counts.append(int(sel.sum()))
    total = float(((r - r.mean()) ** 2).sum())
    r2 = 1.0 - float(((r - fitted) ** 2).sum()) / total if total > 0 else 0.0
    r2 = max(0.0, r2)
    return {"centres": centres, "median_mm": medians, "count": counts, "r2": r2, "explained_mm2": r2 * variance_mm2,
            "total_mm2": variance_mm2}  # fmt: skip


def hole_rates(obs, sim) -> dict:
    """Share of pixels without depth, measured and simulated, on surfaces in range outside / inside shadows."""
    _, valid = sim
    surface = obs.depth_clean > 0
    lit = surface & (obs.shadow <= SHADOWED)
    shadowed = surface & (obs.shadow > SHADOWED)
    sim_valid = valid.float().mean(1, keepdim=True)
    out = {}
    for name, region in (("outside_shadow", lit & obs.mask), ("inside_shadow", shadowed)):
        n = int(region.sum())
        out[name] = {
            "pixels": n,
            "measured": None if n == 0 else round(1.0 - float(obs.valid[region].float().mean()), 4),
            "simulated": None if n == 0 else round(1.0 - float(sim_valid[region].mean()), 4),
        }
    return out


def lattice_focal_baseline(sensor: SensorConfig) -> float:
    """The f b (px m) the measured values' lattice is looked for at: the sensor's lattice's own (its ``focal_px``)
    where it has one, else the sensor's."""
    q = registry()["disparity_quantization"]
    return q.lattice_focal_baseline(sensor.extensions.get("disparity_quantization", {}), sensor)


def distinct_values(obs, sensor: SensorConfig) -> dict:
    """The distinct measured depth values (mm) and the disparity lattice they sit on, if any (at
    ``lattice_focal_baseline``)."""
    sel = obs.valid & obs.mask
    z_mm = torch.round(obs.measured[sel].double() * MM_PER_M)
    values = torch.unique(z_mm)
    out = {"count": int(values.numel()), "pixels": int(z_mm.numel())}
    if values.numel() > 0:
        lattice = registry()["disparity_quantization"].prefit_depths(values / MM_PER_M, lattice_focal_baseline(sensor))
        conc = {str(k): round(v, 3) for k, v in lattice["concentration"].items()}
        out["lattice"] = {"steps_per_px": lattice["steps_per_px"], "offset_px": round(lattice["offset_px"], 5),
                          "concentration": conc}  # fmt: skip
    return out


def structure(obs, sim_before, sim_after, maps: dict, distinct: dict) -> tuple[dict, dict]:
    """(summary for diagnosis.json, arrays for the figures); ``maps``: ``factor_maps`` of the capture, ``distinct``:
    its ``distinct_values`` (each computed once per diagnosis)."""
    r_before, _ = residual(obs, sim_before)
    r_after, _ = residual(obs, sim_after)
    curves = {"before": {}, "after": {}}
    h, w = r_before.shape[-2:]
    for f in FACTORS:
        # Rows and columns in bins of PIXEL_BIN_PX, so a pattern across the image (a ripple) is not averaged away.
        bins = {"row": h, "column": w}.get(f, BINS * PIXEL_BIN_PX) // PIXEL_BIN_PX
        curves["before"][f] = curve(maps[f], r_before, bins)
        curves["after"][f] = curve(maps[f], r_after, bins)
    corr = sorted(
        ({"factor": f, "r2_before": round(curves["before"][f]["r2"], 3), "r2_after": round(curves["after"][f]["r2"], 3)}
         for f in FACTORS),
        key=lambda c: -c["r2_before"] if np.isfinite(c["r2_before"]) else 0.0,
    )  # fmt: skip
    rep_b, tot_b = repeatable(r_before)
    rep_a, tot_a = repeatable(r_after)
    mm2 = MM_PER_M**2
    summary = {
        "correlations": corr,
        "repeatable_mm2": {
            "before": _num(rep_b * mm2),
            "after": _num(rep_a * mm2),
            "total_before": _num(tot_b * mm2),
            "total_after": _num(tot_a * mm2),
        },  # fmt: skip
        "holes": {"before": hole_rates(obs, sim_before), "after": hole_rates(obs, sim_after)},
        "distinct_values": distinct,
        "residual_median_mm": {
            "before": _nanmedian(r_before) * MM_PER_M,
            "after": _nanmedian(r_after) * MM_PER_M,
        },
    }
    arrays = {"r_before": r_before, "r_after": r_after, "curves": curves}
    return summary, arrays


def _num(x: float) -> float | None:
    return round(x, 2) if np.isfinite(x) else None


def _nanmedian(x: np.ndarray) -> float | None:
    x = x[np.isfinite(x)]
    return round(float(np.median(x)), 6) if x.size else None
