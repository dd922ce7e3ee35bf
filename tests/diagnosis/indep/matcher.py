"""A hard ZNCC block matcher along rows, the device's (independent of the project's soft matcher).

Camera pixel u is compared with reference column u - s for every integer shift s (the pattern moves right, +u, as a
surface comes nearer than the reference). Block statistics come from cv2.boxFilter; per shift only the product term
is filtered. The best shift is refined by a parabola through the ZNCC at s - 1, s, s + 1. A pixel is invalid where the
block leaves the image, the best ZNCC is under ``min_zncc``, the best shift is an end of the search (no parabola),
or the block has no contrast above the sensor's noise (shadows, black surfaces).
"""

from __future__ import annotations

import cv2
import numpy as np

EPS_VAR = 1e-6  # counts^2: guards 0 / 0 on flat blocks (those are invalid by the contrast test anyway)


def _box(x: np.ndarray, block: int) -> np.ndarray:
    return cv2.boxFilter(x, cv2.CV_32F, (block, block), normalize=True, borderType=cv2.BORDER_REPLICATE)


def match(
    ir: np.ndarray,
    ref: np.ndarray,
    ref_col0: int,
    ref_row0: int,
    shifts: range,
    block: int,
    min_zncc: float,
    min_std: float,
    rows: tuple[int, ...] = (0,),
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Match an IR image against the reference.

    Args:
        ir: (H, W) float32 IR, counts.
        ref: (Hr, Wr) float32 reference; ref[i, j] is camera row ref_row0 + i, column ref_col0 + j. It must cover
            columns -max(shifts) - block // 2 .. W - 1 - min(shifts) + block // 2 and the rows +-max |rows| around
            the image.
        shifts: the integer shifts s searched (ascending).
        block: square block side, px (odd).
        min_zncc: validity threshold on the best ZNCC.
        min_std: validity threshold on the IR block's standard deviation, counts.
        rows: vertical offsets of the reference also searched (a 2-D search; (0,): along rows only).
    Returns:
        (shift, peak, valid): sub-pixel shift s + delta (H, W) float64, best ZNCC (H, W), validity (H, W) bool.
    """
    h, w = ir.shape
    r = block // 2
    ir = ir.astype(np.float32)
    m_i = _box(ir, block)
    s_i = np.sqrt(np.maximum(_box(ir * ir, block) - m_i * m_i, 0.0))
    m_r = _box(ref, block)
    inv_r = 1.0 / np.sqrt(np.maximum(_box(ref * ref, block) - m_r * m_r, 0.0) + EPS_VAR)
    inv_i = (1.0 / (s_i + EPS_VAR)).astype(np.float32)
    best = np.full((h, w), -2.0, np.float32)
    best_k = np.full((h, w), -1, np.int32)
    z_prev_at_best = np.full((h, w), -2.0, np.float32)
    z_next_at_best = np.full((h, w), -2.0, np.float32)
    prev = np.full((h, w), -2.0, np.float32)
    prod, tmp, z = (np.empty((h, w), np.float32) for _ in range(3))
    up, was_prev = np.empty((h, w), bool), np.empty((h, w), bool)
    for k, s in enumerate(shifts):
        for n, dv in enumerate(rows):
            i0, j0 = -dv - ref_row0, -s - ref_col0  # reference row v - dv, column u - s
            sl = (slice(i0, i0 + h), slice(j0, j0 + w))
            np.multiply(ir, ref[sl], out=prod)
            cross = _box(prod, block)
            np.multiply(m_i, m_r[sl], out=tmp)
            np.subtract(cross, tmp, out=cross)
            np.multiply(cross, inv_i, out=cross)
            np.multiply(cross, inv_r[sl], out=cross)
            if n == 0:
                z, cross = cross, z
            else:
                np.maximum(z, cross, out=z)
        np.equal(best_k, k - 1, out=was_prev)
        np.copyto(z_next_at_best, z, where=was_prev)
        np.greater(z, best, out=up)
        np.copyto(best, z, where=up)
        np.copyto(best_k, k, where=up)
        np.copyto(z_prev_at_best, prev, where=up)
        np.copyto(z_next_at_best, -2.0, where=up)
        prev, z = z, prev
    interior = (best_k > 0) & (best_k < len(shifts) - 1)
    delta = peak_offset(z_prev_at_best, best, z_next_at_best)
    interior &= np.isfinite(delta)
    shift = shifts.start + shifts.step * best_k + np.where(interior, np.clip(delta, -0.5, 0.5), 0.0)
    valid = interior & (best >= min_zncc) & (s_i >= min_std)
    valid[:r], valid[h - r :], valid[:, :r], valid[:, w - r :] = False, False, False, False
    return shift, best, valid


def peak_offset(z_m: np.ndarray, z_0: np.ndarray, z_p: np.ndarray) -> np.ndarray:
    """Sub-pixel offset of a correlation peak from its samples at -1, 0, +1 (NaN: no peak).

    A block's ZNCC against shifted copies of a random Gaussian-spot pattern falls off like a Gaussian of the shift
    to a baseline near 0, so a Gaussian is fitted through the three samples (a parabola in log ZNCC, exact for a
    Gaussian peak); a parabola in ZNCC pulls the estimate towards whole pixels by up to 0.07 px ("pixel locking").
    Where a neighbour is not positive, the parabola in ZNCC is used.
    """
    tiny = np.float32(1e-6)
    positive = (z_m > tiny) & (z_p > tiny) & (z_0 > tiny)
    lm, l0, lp = (np.log(np.maximum(x, tiny)) for x in (z_m, z_0, z_p))
    den_log = lm - 2.0 * l0 + lp
    den_lin = z_m - 2.0 * z_0 + z_p
    with np.errstate(divide="ignore", invalid="ignore"):
        gauss = 0.5 * (lm - lp) / den_log
        parab = 0.5 * (z_m - z_p) / den_lin
    out = np.where(positive & (den_log < 0), gauss, parab)
    return np.where(den_lin < 0, out, np.nan)
