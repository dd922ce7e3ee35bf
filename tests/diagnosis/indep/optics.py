"""Light of the independent simulator: its own dot pattern, the projector, the IR camera's optics and sensor.

The pattern is a Poisson field of Gaussian spots (random position, size and brightness; no grid, no tiles, spots may
overlap), held in the emitter's image plane at OVERSAMPLE samples per camera pixel. The emitter shares the camera's
orientation and focal length and sits ``baseline_m`` along the camera's +x, so a point at camera pixel u and depth z
lights emitter column u - f b / z (the same row). The IR camera records, per pixel, the radiance of the surface its
ray hits: albedo * (pattern * cos(incidence at the emitter) / distance^2 * exposure + ambient), then speckle (on the
laser light only), shot noise, read noise, clipping and whole counts.
"""

from __future__ import annotations

import functools
import math

import cv2
import numpy as np

OVERSAMPLE = 2  # pattern samples per camera pixel (bilinear look-ups between samples of spots >= 0.45 px std)
SPOT_SIGMA_PX = (0.45, 0.7)  # spot std, camera px at the capture's size (FWHM 1.1 .. 1.6 px)
SPOT_DENSITY = 1.0 / 15.0  # spots per camera px^2 (the real Kinect: ~1 / 14): ~10 % of the pixels above half a peak
SPOT_BRIGHTNESS_SIGMA = 0.25  # log-normal spread of the spots' peaks (mean 1)
SPOT_RADIUS_SAMPLES = 4  # splat support, +-4 samples = +-2 px (over 2.8 std of the widest spot)
PATTERN_SEED = 20261223  # the device's pattern: fixed, whatever the capture's seed
PATTERN_MARGIN_PX = 40  # beyond the camera's frustum (distorted rays, the search's ends)
REFERENCE_DEPTH_M = 1.5  # where the device recorded its reference (what it believes)
COUNTS_AT_REFERENCE = 0.5  # a unit spot on a white fronto wall at 1.5 m, in counts per ir_noise.counts_per_unit
ELECTRONS_AT_REFERENCE = 2000.0  # the same spot in photo-electrons: sets the shot noise
FULL_SCALE_AT_DEFAULT = 1023.0  # 10-bit full scale at the default 500 counts per unit; scaled with the exposure
DEFAULT_COUNTS_PER_UNIT = 500.0


@functools.lru_cache(maxsize=4)
def pattern(width_px: int, height_px: int, d_max_px: float) -> tuple[np.ndarray, float, float]:
    """The emitter's pattern: (image, u0, v0), image[i, j] = pattern at emitter pixel (u0 + j / OVERSAMPLE,
    v0 + i / OVERSAMPLE) in camera pixel units. Covers the image and d_max_px to its left, plus a margin."""
    m = PATTERN_MARGIN_PX
    u0, v0 = -float(m + math.ceil(d_max_px)), -float(m)
    wc, hc = width_px - u0 + m, height_px - v0 + m  # camera px covered
    ws, hs = int(wc * OVERSAMPLE), int(hc * OVERSAMPLE)
    rng = np.random.default_rng(PATTERN_SEED)
    n = rng.poisson(SPOT_DENSITY * wc * hc)
    xs, ys = rng.uniform(0, ws, n), rng.uniform(0, hs, n)
    sig = rng.uniform(*SPOT_SIGMA_PX, n) * OVERSAMPLE
    amp = rng.lognormal(-0.5 * SPOT_BRIGHTNESS_SIGMA**2, SPOT_BRIGHTNESS_SIGMA, n)
    r = SPOT_RADIUS_SAMPLES
    off = np.arange(-r, r + 1)
    ix = np.floor(xs).astype(np.int64)[:, None, None] + off[None, None, :]
    iy = np.floor(ys).astype(np.int64)[:, None, None] + off[None, :, None]
    dx, dy = ix - xs[:, None, None], iy - ys[:, None, None]
    w = amp[:, None, None] * np.exp(-(dx * dx + dy * dy) / (2 * sig[:, None, None] ** 2))
    inside = (ix >= 0) & (ix < ws) & (iy >= 0) & (iy < hs)
    flat = np.bincount((iy * ws + ix)[inside], weights=w[inside], minlength=ws * hs)
    return flat.reshape(hs, ws).astype(np.float32), u0, v0


def lookup(pat: tuple[np.ndarray, float, float], u_e: np.ndarray, v_e: np.ndarray) -> np.ndarray:
    """Bilinear pattern values at emitter pixels (camera px units), 0 outside the pattern."""
    img, u0, v0 = pat
    mx = ((u_e - u0) * OVERSAMPLE).astype(np.float32)
    my = ((v_e - v0) * OVERSAMPLE).astype(np.float32)
    return cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)


def undistort(x_d: np.ndarray, y_d: np.ndarray, k1: float, k2: float, iterations: int = 8):
    """Ideal normalised coordinates of distorted ones: x_d = x (1 + k1 r^2 + k2 r^4), r^2 = x^2 + y^2 (ideal),
    inverted by fixed-point iteration (converges for |k1| r^2 << 1)."""
    x, y = x_d.copy(), y_d.copy()
    for _ in range(iterations):
        r2 = x * x + y * y
        g = 1.0 + k1 * r2 + k2 * r2 * r2
        x, y = x_d / g, y_d / g
    return x, y


def camera_rays(intr: dict, k1: float = 0.0, k2: float = 0.0) -> np.ndarray:
    """(H, W, 3) optical-frame ray directions (x, y, 1) of the pixel centres, through a lens with radial distortion
    k1, k2 (0: pinhole)."""
    u, v = np.meshgrid(np.arange(intr["width"], dtype=np.float64), np.arange(intr["height"], dtype=np.float64))
    x, y = (u - intr["cx"]) / intr["fx"], (v - intr["cy"]) / intr["fy"]
    if k1 or k2:
        x, y = undistort(x, y, k1, k2)
    return np.stack([x, y, np.ones_like(x)], axis=-1)


def exposure(counts_per_unit: float) -> float:
    """Counts of a unit spot on a white surface facing the emitter, times metres^2."""
    return COUNTS_AT_REFERENCE * counts_per_unit * REFERENCE_DEPTH_M**2


def reference_image(intr: dict, pat, z_m: float, col0: int, cols: int, rows0: int, rows: int) -> np.ndarray:
    """The device's reference: the pattern on a white fronto wall at ``z_m`` through an ideal lens, noise-free (it is
    averaged at calibration), for camera columns col0 .. col0 + cols - 1 and rows rows0 .. rows0 + rows - 1."""
    u, v = np.meshgrid(np.arange(col0, col0 + cols, dtype=np.float64), np.arange(rows0, rows0 + rows, dtype=np.float64))
    fb = intr["fx"] * intr["baseline"]
    x, y = (u - intr["cx"]) / intr["fx"], (v - intr["cy"]) / intr["fy"]
    # Emitter at (b, 0, 0): the wall point (x z, y z, z) is at emitter column u - f b / z.
    ex = x * z_m - intr["baseline"]
    d2 = ex * ex + (y * z_m) ** 2 + z_m * z_m
    shade = z_m / np.sqrt(d2) / d2  # cos at the emitter / distance^2
    return (lookup(pat, u - fb / z_m, v) * shade).astype(np.float32)


def sensor_noise(signal: np.ndarray, laser: np.ndarray, noise: dict, rng: np.random.Generator) -> np.ndarray:
    """Counts read by the sensor: ``signal`` (total, counts) with speckle Gamma(k, 1/k) on its ``laser`` part,
    Poisson-like shot noise, Gaussian read noise, clipping at full scale and whole counts."""
    out = signal.astype(np.float64)
    if noise.get("speckle_shape"):
        k = float(noise["speckle_shape"])
        out = out + laser * (rng.gamma(k, 1.0 / k, laser.shape) - 1.0)
    gain = noise["counts_per_electron"]
    out = out + rng.standard_normal(out.shape) * np.sqrt(np.clip(out, 0, None) * gain)
    out = out + noise["read_mean_counts"] + noise["read_sigma_counts"] * rng.standard_normal(out.shape)
    return np.rint(np.clip(out, 0.0, noise["full_scale_counts"])).astype(np.float32)


def blur(img: np.ndarray, sigma_px: float) -> np.ndarray:
    """Defocus: a Gaussian of std ``sigma_px`` (support +-4 std), replicated border."""
    if sigma_px <= 0:
        return img
    k = 2 * int(math.ceil(4 * sigma_px)) + 1
    return cv2.GaussianBlur(img, (k, k), sigma_px, borderType=cv2.BORDER_REPLICATE)
