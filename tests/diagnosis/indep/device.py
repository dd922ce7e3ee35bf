"""The independent simulator's device: one frame from a room, a pose and the device's (possibly faulty) state.

Disparity convention: the device matches the IR image against its reference (recorded at REFERENCE_DEPTH_M as it
believes) and finds the shift s = u - u_ref of the pattern; its absolute disparity is d = f b / z_ref + s and its depth
z = (f b)_device / d. Each effect acts where it physically does (``EFFECT_STAGES``).
"""

from __future__ import annotations

import math

import numpy as np

from tests.diagnosis.indep import optics
from tests.diagnosis.indep.geometry import Room
from tests.diagnosis.indep.matcher import match

# The validity threshold on the best ZNCC: the sensor file's matching.min_zncc, at most MAX_ZNCC (a higher one goes
# with the project's slanted re-matching, which this device does not have: at 0.84 it loses 40 % of a 45 deg floor).
MIN_ZNCC, MAX_ZNCC = 0.7, 0.75
MIN_STD_READ_SIGMAS = 1.0  # a block needs this many (nominal) read-noise sigmas of contrast
BAND_ROWS = 24  # rows per band of the lens's 2-D search
TAN2_CAP = 8.0  # incidence_bias stops growing beyond 70.5 deg
EMITTER_SHADOW_TOL_M = 0.003  # a hit nearer than this before the point along the emitter's ray does not shadow it

# Where each effect acts (what it physically is); the registry's names and parameters, plus two outside it.
EFFECT_STAGES = {
    "depth_scale": "the device's f b (triangulation): z = scale f b / d",
    "disparity_offset": "the reference rendered at the true distance f b / (f b / z_ref - offset_px)",
    "lens_distortion": "the IR image rendered through distorted pixel rays (the reference through an ideal lens)",
    "disparity_quantization": "the device's disparity rounded to offset_px + k / steps_per_px",
    "ir_noise": "the sensor's speckle shape and read noise",
    "pattern_blur": "defocus: the IR image blurred before the sensor",
    "ambient_ir": "albedo-weighted ambient light, level x the frame's mean pattern light, exposure renormalised",
    "temporal_drift": "the device's f b drifting with time: z = (1 + rate_per_min t) f b / d",
    "depth_distortion_field": "the device's per-pixel depth calibration: z m(u, v), knots bilinear",
    "column_ripple": "per-column depth gain: z (1 + amplitude sin(2 pi u / period_px))",
    "incidence_bias": "a slant bias: z + bias_m min(tan^2(incidence at the camera), TAN2_CAP)",
}
PARAMS = {
    "depth_scale": ("scale",),
    "disparity_offset": ("offset_px",),
    "lens_distortion": ("k1", "k2"),
    "disparity_quantization": ("steps_per_px", "offset_px", "depth_rounding"),
    "ir_noise": ("speckle_shape", "read_sigma_counts"),
    "pattern_blur": ("sigma_px",),
    "ambient_ir": ("level",),
    "temporal_drift": ("rate_per_min",),
    "depth_distortion_field": tuple(f"m_{r}_{c}" for r in range(3) for c in range(4)),
    "column_ripple": ("amplitude", "period_px"),
    "incidence_bias": ("bias_m",),
}
OPTIONAL = {"disparity_quantization": ("depth_rounding",), "lens_distortion": ("k2",)}


def check_effects(effects: dict) -> None:
    """Raise ValueError naming an unknown effect or parameter, or a missing one."""
    for name, p in effects.items():
        if name not in PARAMS:
            raise ValueError(f"unknown effect {name!r} (known: {', '.join(PARAMS)})")
        unknown = set(p) - set(PARAMS[name])
        missing = set(PARAMS[name]) - set(p) - set(OPTIONAL.get(name, ()))
        if unknown or missing:
            raise ValueError(f"effect {name}: unknown {sorted(unknown)}, missing {sorted(missing)}")


class Device:
    """The nominal device of a (rescaled) sensor file, with ``effects`` (capture-size units) switched on."""

    def __init__(self, sensor: dict, effects: dict):
        check_effects(effects)
        self.effects = effects
        im, k = sensor["image"], sensor["intrinsics"]
        self.intr = {"width": int(im["width_px"]), "height": int(im["height_px"]), "fx": float(k["fx_px"]),
                     "fy": float(k["fy_px"]), "cx": float(k["cx_px"]), "cy": float(k["cy_px"]),
                     "baseline": float(sensor["baseline_m"])}  # fmt: skip
        self.fb = self.intr["fx"] * self.intr["baseline"]  # px m
        self.z_min, self.z_max = float(sensor["depth_range_m"]["min"]), float(sensor["depth_range_m"]["max"])
        self.block = int(sensor["block_size_px"])
        self.min_zncc = min(float((sensor.get("matching") or {}).get("min_zncc", MIN_ZNCC)), MAX_ZNCC)
        if float(sensor.get("ambient", 0.0)) != 0.0:
            raise ValueError("sensor.ambient: only 0 is modelled by the independent simulator")
        ext = sensor.get("extensions") or {}
        irn = {**ext.get("ir_noise", {}), **effects.get("ir_noise", {})}  # a hidden ir_noise replaces the nominal
        cpu = float(irn.get("counts_per_unit", optics.DEFAULT_COUNTS_PER_UNIT))
        noise = sensor.get("noise", {})
        fn_sigma = float(noise.get("sigma_n", 0.0)) * cpu  # the sensor file's own f_n noise, in counts
        read = math.hypot(float(irn.get("read_sigma_counts", 0.0)), fn_sigma)
        full = float(irn.get("full_scale_counts", 0.0)) or optics.FULL_SCALE_AT_DEFAULT * cpu / 500.0
        self.noise = {"speckle_shape": irn.get("speckle_shape"), "read_sigma_counts": read,
                      "read_mean_counts": float(irn.get("read_mean_counts", 0.0)) + float(noise.get("mu_n", 0.0)) * cpu,
                      "counts_per_electron": optics.COUNTS_AT_REFERENCE * cpu / optics.ELECTRONS_AT_REFERENCE,
                      "full_scale_counts": full}  # fmt: skip
        # The contrast floor is the device's: from its nominal read noise, whatever the hidden one.
        nominal_read = math.hypot(float(ext.get("ir_noise", {}).get("read_sigma_counts", 0.0)), fn_sigma)
        self.min_std = max(MIN_STD_READ_SIGMAS * nominal_read, 1.0)
        self.exposure = optics.exposure(cpu)
        # The nominal unit's own disparity error (the sensor file's unit_distortion block), drawn from its
        # description in docs/formats.md, before the device's lattice.
        unit = ext.get("unit_distortion")
        self.unit_shift = unit_disparity(unit, self.intr) if unit else None
        q = dict(ext.get("disparity_quantization", {}))
        q.update(effects.get("disparity_quantization", {}))
        self.quant = q or None
        self.pattern = optics.pattern(self.intr["width"], self.intr["height"], self.fb / self.z_min)
        lens = effects.get("lens_distortion", {})
        self.rays = optics.camera_rays(self.intr, lens.get("k1", 0.0), lens.get("k2", 0.0))
        self.rays32 = self.rays.reshape(-1, 3).astype(np.float32)
        self.view = self.rays32 / np.linalg.norm(self.rays32, axis=1, keepdims=True)
        self._reference()

    def _reference(self) -> None:
        """The search's shifts and the reference image (at the distance it was really recorded)."""
        self.d_ref = self.fb / optics.REFERENCE_DEPTH_M
        lo = math.floor(self.fb / self.z_max - self.d_ref) - 1
        hi = math.ceil(self.fb / self.z_min - self.d_ref) + 1
        self.shifts = range(lo, hi + 1)
        # Lens: the ideal reference row a pixel's pattern sits on is off by dv = fy (y_distorted - y_ideal); bands of
        # rows search the nearest whole rows of their dv too (the sub-row rest lowers the ZNCC a little).
        y_d = (np.arange(self.intr["height"]) - self.intr["cy"]) / self.intr["fy"]
        dv = np.rint((y_d[:, None] - self.rays[..., 1]) * self.intr["fy"]).astype(int)
        v = int(np.abs(dv).max())
        self.bands = []
        for r0 in range(0, self.intr["height"], BAND_ROWS):
            band = dv[r0 : r0 + BAND_ROWS]
            self.bands.append((r0, min(r0 + BAND_ROWS, self.intr["height"]), tuple(range(band.min(), band.max() + 1))))
        r = self.block // 2
        self.ref_col0, self.ref_row0 = -hi - r - 1, -v - r - 1
        cols = self.intr["width"] - lo + r + 2 - self.ref_col0
        rows = self.intr["height"] + 2 * (v + r + 1)
        z_true = self.fb / (self.d_ref - self.effects.get("disparity_offset", {}).get("offset_px", 0.0))
        self.ref = optics.reference_image(self.intr, self.pattern, z_true, self.ref_col0, cols, self.ref_row0, rows)

    def frame(self, room: Room, rot: np.ndarray, trans: np.ndarray, t_s: float, rng: np.random.Generator) -> dict:
        """One frame at camera-to-world pose (rot, trans), ``t_s`` seconds after the first.

        Returns:
            {"depth_mm": (H, W) uint16 (0 invalid), "ir": (H, W) float32 counts, "z_true": (H, W) m (0: no
            surface), "incidence_deg": (H, W) at the camera, "lit": (H, W) bool (the emitter sees the point)}.
        """
        h, w = self.intr["height"], self.intr["width"]
        b = self.intr["baseline"]
        rays = self.rays32
        rot32 = rot.astype(np.float32)
        hits = room.cast(trans[None], _rotate(rays, rot32))
        z = hits["t"]
        hit = np.isfinite(z)
        z = np.where(hit, z, np.float32(0.0))
        p_c = rays * z[:, None]
        n_c = _rotate(hits["normal"], rot32.T)  # R^T n
        lit = np.zeros(z.shape, bool)
        emitter = (trans + rot[:, 0] * b).astype(np.float32)
        to_p = _rotate(p_c[hit], rot32) + (trans.astype(np.float32) - emitter)
        t_e = room.cast(emitter[None], to_p)["t"]
        dist = np.sqrt(np.einsum("ij,ij->i", to_p, to_p))
        lit[hit] = (1.0 - t_e) * dist <= EMITTER_SHADOW_TOL_M
        zs = np.where(hit, z, np.float32(1.0))
        u_e = self.intr["fx"] * (p_c[:, 0] - b) / zs + self.intr["cx"]
        v_e = self.intr["fy"] * p_c[:, 1] / zs + self.intr["cy"]
        pat = optics.lookup(self.pattern, u_e.reshape(h, w), v_e.reshape(h, w)).reshape(-1)
        to_e = np.array([b, 0.0, 0.0], np.float32) - p_c
        d2 = np.maximum(np.einsum("ij,ij->i", to_e, to_e), 1e-12)
        cos_e = np.abs(np.einsum("ij,ij->i", n_c, to_e)) / np.sqrt(d2)
        albedo = hits["albedo"]
        laser = np.where(lit, albedo * pat * cos_e / d2 * np.float32(self.exposure), 0.0).reshape(h, w)
        laser = laser.astype(np.float32)
        ambient = np.zeros_like(laser)
        if "ambient_ir" in self.effects:  # diffuse room light: albedo-weighted, level x the pattern's mean light
            level = float(self.effects["ambient_ir"]["level"])
            a = albedo.reshape(h, w).astype(np.float32)
            ambient = a * (level * laser.mean() / max(float(a.mean()), 1e-9))
            laser, ambient = laser / (1 + level), ambient / (1 + level)  # the auto-exposure keeps the total
        sigma = self.effects.get("pattern_blur", {}).get("sigma_px", 0.0)
        laser, ambient = optics.blur(laser, sigma), optics.blur(ambient, sigma)
        ir = optics.sensor_noise(laser + ambient, laser, self.noise, rng)
        shift, valid = self.match(ir)
        cos_c = np.clip(np.abs(np.einsum("ij,ij->i", n_c, self.view)), 0.0, 1.0).reshape(h, w)
        depth_mm, valid = self.depth(shift, valid, t_s, cos_c)
        return {"depth_mm": depth_mm, "ir": ir, "z_true": z.reshape(h, w), "lit": lit.reshape(h, w),
                "incidence_deg": np.degrees(np.arccos(cos_c))}  # fmt: skip

    def match(self, ir: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The matcher's sub-pixel shifts and validity (H, W), band by band where the lens moves rows."""
        args = (self.shifts, self.block, self.min_zncc, self.min_std)
        if len(self.bands) == 1 or all(rows == (0,) for *_, rows in self.bands):
            shift, _, valid = match(ir, self.ref, self.ref_col0, self.ref_row0, *args)
            return shift, valid
        shift, valid = np.zeros(ir.shape), np.zeros(ir.shape, bool)
        halo = self.block // 2
        for r0, r1, rows in self.bands:
            a, b = max(r0 - halo, 0), min(r1 + halo, ir.shape[0])
            s, _, ok = match(ir[a:b], self.ref, self.ref_col0, self.ref_row0 - a, *args, rows=rows)
            shift[r0:r1], valid[r0:r1] = s[r0 - a : r1 - a], ok[r0 - a : r1 - a]
        return shift, valid

    def depth(self, shift: np.ndarray, valid: np.ndarray, t_s: float, cos_c: np.ndarray):
        """The device's depth (H, W) uint16 mm from the matcher's shifts, and its validity."""
        fx = self.effects
        d = self.d_ref + shift
        if self.unit_shift is not None:
            d = d + self.unit_shift
        if self.quant:
            n, off = float(self.quant["steps_per_px"]), float(self.quant.get("offset_px", 0.0))
            d = off + np.rint((d - off) * n) / n
        fb = self.fb * fx.get("depth_scale", {}).get("scale", 1.0)
        fb *= 1.0 + fx.get("temporal_drift", {}).get("rate_per_min", 0.0) * t_s / 60.0
        valid = valid & (d > 0)
        z = fb / np.where(valid, d, 1.0)
        h, w = z.shape
        if "depth_distortion_field" in fx:
            z = z * knot_field(fx["depth_distortion_field"], h, w)
        if "column_ripple" in fx:
            p = fx["column_ripple"]
            z = z * (1.0 + p["amplitude"] * np.sin(2 * np.pi * np.arange(w) / p["period_px"]))[None]
        if "incidence_bias" in fx:
            tan2 = (1.0 - cos_c**2) / np.maximum(cos_c**2, 1e-12)
            z = z + fx["incidence_bias"]["bias_m"] * np.minimum(tan2, TAN2_CAP)
        valid &= (z >= self.z_min) & (z <= self.z_max)
        mm = np.floor(z * 1000.0) if self.quant and self.quant.get("depth_rounding") == "floor" else np.rint(z * 1000)
        return np.where(valid, np.clip(mm, 0, 65535), 0).astype(np.uint16), valid


def _rotate(x: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """(N, 3) vectors x -> rot x each (numpy's matmul with a 3 x 3 matrix is ~5x slower)."""
    return x[:, :1] * rot[:, 0] + x[:, 1:2] * rot[:, 1] + x[:, 2:] * rot[:, 2]


def unit_disparity(block: dict, intr: dict, modes: int = 64, norm_cells: int = 64) -> np.ndarray:
    """(H, W) a unit's disparity error, px: ``sigma_px`` x a sum of ``modes`` cosines, wave vectors N(0, 1 / length^2)
    and uniform phases drawn in that order from numpy's default_rng(unit_seed), at the pixel's offset from the
    principal point in image widths; shifted and scaled to mean 0, std 1 over the cell centres of the square
    |p| <= 1/2 (``norm_cells`` a side)."""
    rng = np.random.default_rng(int(block.get("unit_seed", 0)))
    k = rng.standard_normal((modes, 2)) / float(block.get("length", 0.065))
    phi = rng.uniform(0.0, 2.0 * np.pi, modes)
    w = intr["width"]

    def waves(xs: np.ndarray, ys: np.ndarray) -> np.ndarray:  # (len(ys), len(xs))
        px, py = np.meshgrid(xs, ys)
        return np.cos(px[..., None] * k[:, 0] + py[..., None] * k[:, 1] + phi).sum(axis=-1)

    cells = (np.arange(norm_cells) + 0.5) / norm_cells - 0.5
    ref = waves(cells, cells)
    at = waves((np.arange(w) - intr["cx"]) / w, (np.arange(intr["height"]) - intr["cy"]) / w)
    return float(block.get("sigma_px", 0.09)) * (at - ref.mean()) / ref.std()


def knot_field(p: dict, h: int, w: int, rows: int = 3, cols: int = 4) -> np.ndarray:
    """(h, w) the multiplier bilinear between knots m_R_C, corner knots on the corner pixels."""
    knots = np.array([[p[f"m_{r}_{c}"] for c in range(cols)] for r in range(rows)], float)
    y = np.arange(h) * (rows - 1) / (h - 1)
    x = np.arange(w) * (cols - 1) / (w - 1)
    by = np.array([np.interp(y, np.arange(rows), np.eye(rows)[i]) for i in range(rows)])  # (rows, h) hat weights
    bx = np.array([np.interp(x, np.arange(cols), np.eye(cols)[j]) for j in range(cols)])  # (cols, w)
    return by.T @ knots @ bx
