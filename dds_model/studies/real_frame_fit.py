"""Fit DDS's noise to a real Kinect V1 frame: the floor's residual standard deviation per 0.25 m depth band.

``fit_real_frame`` (``examples/real_kinect_fit.py`` runs it; the table and figure of docs/train.md come from it):

1. Reads the raw NYU Depth V2 frame (``data.nyu_frame.read_nyu_depth``), fits the floor plane robustly (RANSAC on
   the lower image half, then least squares on the inliers) and writes a capture folder (docs/formats.md): the real
   depth, the Kinect V1 preset with NYU Depth V2's intrinsics, and a scene that is that plane
   (``real_frame.make_capture``). ``floor_mask.png`` marks the floor pixels.
2. Simulates the frame with the preset and measures the residual depth - plane depth on floor pixels, per 0.25 m band
   of plane depth, for the real frame and the simulation.
3. Fits the noise three ways, Adam on log values (``fitting.FitParams``) so that the simulated per-band standard
   deviations match the real ones (squared log ratio, averaged over the bands): sigma_n alone (the IR noise);
   sigma_n with the post-process's normal depth noise sigma_m; sigma_n with the device's 1/8 px disparity lattice
   (``disparity_quantization``). Each is measured again with a fresh noise seed.
4. Writes ``OUT/real_frame.md`` (table), ``OUT/real_frame.json``, ``OUT/fitted_*.sensor.yaml`` and the plot; with
   ``doc``, replaces the table between the markers in that file.

Speed: the simulation is cropped to the image rows that hold floor within the sensor's range (the rays of the kept
pixels are unchanged: only cy moves) and searches the disparities of the scene's z-buffer range (paper 3.1.1).
"""

from __future__ import annotations

import json
import math
import shutil
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import torch

from dds_model.base.progress import progress
from dds_model.config import PostprocessConfig, save_sensor
from dds_model.config.extensions import validate_block
from dds_model.data.io import read_capture
from dds_model.data.nyu_frame import FLOOR_BAND_M, read_nyu_depth
from dds_model.sim.matching_torch import border_mask
from dds_model.sim.pipeline import DDSPipeline
from dds_model.sim.scene import MitsubaScene
from dds_model.studies.real_frame import floor_pixels, make_capture
from dds_model.train.fitting import FitParams, fitted_sensor
from dds_model.train.losses import band_std, soft_validity

BAND_M = 0.25  # depth band width
MIN_BAND_PIXELS = 300  # bands with fewer floor pixels (real or simulated) are not reported
CROP_MARGIN_ROWS = 8  # rows kept above the floor's first row (the matcher's block border)
SOFT_VALID_T = 0.05  # temperature of the soft validity (as losses.LossConfig.valid_temperature)
SHARE_WEIGHT = 1.0  # weight of the missing-floor term: a band measured at 70 % costs 0.09, a 30 % std error 0.07
LR_DECAY_PER_STEP = 0.95  # the last steps average the noise of the per-step std estimates out
SIGMA_M_START_M = 0.005  # start of the post-process's normal depth noise when it is fitted


def band_index(z_plane: np.ndarray, lo: float) -> np.ndarray:
    return np.floor((z_plane - lo) / BAND_M).astype(np.int64)


class FloorSim:
    """The cropped simulation of the capture's frame, and the real and simulated floor residuals per band.

    Args:
        capture: the capture folder (sensor, scene), read back.
        z: (H, W) real depth, metres, NaN where no data.
        z_plane: (H, W) depth of the fitted plane along each pixel's ray.
        floor: (H, W) bool, the real floor pixels.
    """

    def __init__(self, capture, z: np.ndarray, z_plane: np.ndarray, floor: np.ndarray):
        s = capture.sensor
        rows = np.nonzero((floor & (z_plane <= s.z_max_m)).any(1))[0]
        self.r0 = max(0, int(rows.min()) - CROP_MARGIN_ROWS)
        self.cfg = s.replace(height_px=s.height_px - self.r0, cy_px=s.cy_px - self.r0,
                             matching=replace(s.matching, zbuffer_range=True))  # fmt: skip
        self.scene = MitsubaScene(capture.scene)
        self.floor = torch.from_numpy(floor[self.r0 :])
        self.z_plane = torch.from_numpy(np.nan_to_num(z_plane[self.r0 :])).float()
        self.lo = math.floor(np.nanmin(z_plane[floor]) / BAND_M) * BAND_M
        self.n_bands = int(math.ceil((min(np.nanmax(z_plane[floor]), s.z_max_m) - self.lo) / BAND_M))
        self.bands = torch.from_numpy(np.where(floor, band_index(np.nan_to_num(z_plane), self.lo), -1)[self.r0 :])
        real_r = torch.from_numpy((np.nan_to_num(z) - np.nan_to_num(z_plane))[self.r0 :]).float()
        self.real_std, self.real_n = band_std(real_r[self.floor], self.bands[self.floor], self.n_bands)

    @property
    def centres(self) -> np.ndarray:
        return self.lo + BAND_M * (np.arange(self.n_bands) + 0.5)

    def simulate(self, pipe, seed: int):
        """Simulate the frame. Returns (r, mask, p), each (H', W'): the residual depth - plane depth (m), the floor
        pixels the simulation measured within the cut, and their validity (hard value, soft gradient: losses.py)."""
        res = pipe(self.scene, torch.eye(3), torch.zeros(3), generator=torch.Generator().manual_seed(seed))
        r = res.depth[0, 0] - self.z_plane
        mask = res.valid[0, 0] & self.floor & (r.abs() < FLOOR_BAND_M)
        inside = border_mask(res.peak.shape, pipe.cfg.block_size_px)
        soft = soft_validity(res.peak, res.shadow, pipe.cfg.matching.min_zncc, SOFT_VALID_T, inside)[0, 0]
        return r, mask, mask.to(soft.dtype) + soft - soft.detach()

    def measure(self, pipe, seed: int):
        """Per band: (simulated std (m), simulated pixel count, share of the real floor pixels measured)."""
        r, mask, p = self.simulate(pipe, seed)
        std, count = band_std(r[mask], self.bands[mask], self.n_bands)
        b = self.bands[self.floor]
        ok = (b >= 0) & (b < self.n_bands)
        measured = torch.zeros(self.n_bands, dtype=p.dtype).index_add(0, b[ok], p[self.floor][ok])
        return std, count, measured / self.real_n.clamp_min(1).to(p.dtype)


def fit_noise(sim: FloorSim, cfg, names, use, steps: int, lr: float, seed: int):
    """Adam on the log of ``names``: per band, the simulated std should match the real one, and the simulation
    should measure the floor pixels the device measured (the real share is 1 by construction of the floor mask).

    Returns (fitted pipeline, fitted values).
    """
    pipe = DDSPipeline(cfg)
    fp = FitParams(pipe, names)
    opt = torch.optim.Adam(fp.groups(lr, lr))
    target = torch.log(sim.real_std)
    use = torch.as_tensor(use)
    last = {"text": ""}
    for step in progress(range(steps), f"fit {'+'.join(names)}", status=lambda: last["text"]):
        for group in opt.param_groups:
            group["lr"] = lr * LR_DECAY_PER_STEP**step
        pipe.zero_grad(set_to_none=True)
        fp.push()
        std, count, share = sim.measure(pipe, seed + step)
        ok = use & (count >= MIN_BAND_PIXELS)
        loss = (torch.log(std[ok]) - target[ok]).pow(2).mean() + SHARE_WEIGHT * (share[use] - 1.0).pow(2).mean()
        loss.backward()
        fp.pull_grads()
        opt.step()
        opt.zero_grad(set_to_none=True)
        shown = "  ".join(f"{k} {v:.4g}" for k, v in fp.scalar_values().items())
        last["text"] = f"loss {float(loss.detach()):.4f}  {shown}"
    fp.push()
    return pipe, fp.scalar_values()


# The fits (the changes to the preset, the parameters fitted): IR noise alone (the physical parameter); plus the
# post-process's normal depth noise (paper 3.1.1); IR noise with the device's disparity lattice of 1/8 px (the
# disparity_quantization extension, docs/formats.md), which the real frame's raw values show directly.
VARIANT_LABELS = {"sigma_n": "", "sigma_m": " + depth noise", "lattice": " + 1/8 px disparity lattice"}
PLOT_COLOURS = [(40, 40, 220), (200, 110, 20), (40, 160, 40), (160, 40, 160)]  # BGR


def variants() -> dict[str, tuple[dict, list[str]]]:
    lattice = {"disparity_quantization": validate_block("disparity_quantization", {"steps_per_px": 8}, "script")}
    return {
        "sigma_n": ({}, ["sigma_n"]),
        "sigma_m": ({"postprocess": PostprocessConfig(kind="normal", sigma_m=SIGMA_M_START_M)}, ["sigma_n", "sigma_m"]),
        "lattice": ({"extensions": lattice}, ["sigma_n"]),
    }


FONT = cv2.FONT_HERSHEY_SIMPLEX
GREY, BLACK = (60, 60, 60), (0, 0, 0)


def draw_panel(img, box, centres, series, ymax: float, ytick: float, title: str, legend: bool) -> None:
    """One line chart in ``box`` = (left, top, right, bottom) pixels of ``img``; series: label -> (values, BGR)."""
    left, top, right, bottom = box
    x0, x1 = centres[0] - BAND_M / 2, centres[-1] + BAND_M / 2
    px = lambda x: int(left + (x - x0) / (x1 - x0) * (right - left))  # noqa: E731
    py = lambda y: int(bottom - y / ymax * (bottom - top))  # noqa: E731
    for y in np.arange(0, ymax + 1e-9, ytick):
        cv2.line(img, (left, py(y)), (right, py(y)), (225, 225, 225), 1)
        cv2.putText(img, f"{y:.0f}", (left - 38, py(y) + 4), FONT, 0.45, GREY, 1, cv2.LINE_AA)
    for c in centres:
        cv2.putText(img, f"{c:.2f}", (px(c) - 16, bottom + 20), FONT, 0.45, GREY, 1, cv2.LINE_AA)
    cv2.rectangle(img, (left, top), (right, bottom), BLACK, 1)
    cv2.putText(img, title, (left - 60, top - 12), FONT, 0.5, BLACK, 1, cv2.LINE_AA)
    for vals, colour in series.values():
        pts = [(px(c), py(v)) for c, v in zip(centres, vals, strict=True) if np.isfinite(v)]
        for a, b in zip(pts, pts[1:], strict=False):
            cv2.line(img, a, b, colour, 2, cv2.LINE_AA)
        for p in pts:
            cv2.circle(img, p, 4, colour, -1, cv2.LINE_AA)
    if legend:
        for k, (label, (_, colour)) in enumerate(series.items()):
            cv2.putText(img, label, (left + 12, top + 22 + 20 * k), FONT, 0.5, colour, 1, cv2.LINE_AA)


def draw_plot(path: Path, centres, std: dict, share: dict) -> None:
    """Floor residual std (mm, top) and the share of the floor measured (%, bottom) per band, drawn with cv2."""
    w, h = 760, 720
    img = np.full((h, w, 3), 255, np.uint8)
    # Head room above the data for the legend.
    ymax = math.ceil(max(np.nanmax(v) for v, _ in std.values()) * (1.0 + 0.09 * len(std)) / 5.0) * 5.0
    draw_panel(img, (80, 40, w - 20, 400), centres, std, ymax, 5.0, "floor residual std (mm)", legend=True)
    draw_panel(img, (80, 480, w - 20, 660), centres, share, 100.0, 25.0, "floor pixels measured (%)", legend=False)
    cv2.putText(img, "band centre depth (m)", (w // 2 - 90, h - 15), FONT, 0.5, BLACK, 1, cv2.LINE_AA)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), img):
        raise OSError(f"{path}: could not write PNG")


def markdown_table(centres, counts, real, columns: dict[str, tuple[np.ndarray, np.ndarray]]) -> str:
    """Rows per band: range, floor pixels, the real std, and per simulation "std (share of the floor measured)"."""
    lines = ["| depth band (m) | floor pixels | real Kinect | " + " | ".join(columns) + " |",
             "|---" * (3 + len(columns)) + "|"]  # fmt: skip
    for i, c in enumerate(centres):
        cells = []
        for std, share in columns.values():
            value = "holes" if np.isnan(std[i]) else f"{std[i]:.1f}"
            cells.append(f"{value} ({share[i] * 100:.0f} %)")
        lines.append(
            f"| {c - BAND_M / 2:.2f} .. {c + BAND_M / 2:.2f} | {counts[i]} | {real[i]:.1f} | {' | '.join(cells)} |"
        )
    return "\n".join(lines)


def replace_between_markers(doc: Path, text: str, name: str = "real-frame-table") -> None:
    start, end = f"<!-- {name}:start -->", f"<!-- {name}:end -->"
    body = doc.read_text()
    if start not in body or end not in body:
        raise ValueError(f"{doc}: markers {start} / {end} not found")
    head, rest = body.split(start, 1)
    doc.write_text(head + start + "\n" + text + "\n" + end + rest.split(end, 1)[1])


def write_report(out: Path, plot: Path, sim: FloorSim, use, measured: dict, record: dict) -> str:
    """Write real_frame.md, real_frame.json and the plot; returns the markdown table."""
    centres, real_mm = sim.centres[use], sim.real_std.numpy()[use] * 1000.0
    cols = {}
    for label, (std, count, share) in measured.items():
        enough = (count >= MIN_BAND_PIXELS).numpy()[use]
        cols[label] = (np.where(enough, std.numpy()[use] * 1000.0, np.nan), share.numpy()[use])
    table = markdown_table(centres, sim.real_n.numpy()[use], real_mm, cols)
    (out / "real_frame.md").write_text(table + "\n")
    record = record | {"crop_first_row": sim.r0, "band_centres_m": centres.tolist(),
                       "pixels": sim.real_n.numpy()[use].tolist(), "real_std_mm": real_mm.tolist(),
                       "std_mm": {k: [None if np.isnan(x) else float(x) for x in v[0]] for k, v in cols.items()},
                       "measured_share": {k: v[1].tolist() for k, v in cols.items()}}  # fmt: skip
    (out / "real_frame.json").write_text(json.dumps(record, indent=2))
    std = {"real Kinect V1 (NYU Depth V2)": (real_mm, BLACK)}
    std |= {k: (v[0], c) for (k, v), c in zip(cols.items(), PLOT_COLOURS, strict=False)}
    share = {"real": (np.full(len(centres), 100.0), BLACK)}
    share |= {k: (v[1] * 100.0, c) for (k, v), c in zip(cols.items(), PLOT_COLOURS, strict=False)}
    draw_plot(plot, centres, std, share)
    return table


def fit_real_frame(frame: Path, out: Path, plot: Path, preset: Path, steps: int = 40, lr: float = 0.05, seed: int = 0,
                   doc: Path | None = None) -> str:  # fmt: skip
    """The whole measurement (see the module doc). Returns the markdown table.

    Args:
        frame: the raw NYU Depth V2 Kinect frame (PGM).
        out: the output folder (its ``capture`` subfolder is replaced).
        plot: the figure's PNG.
        preset: the sensor file whose model the capture holds (the paper's Kinect V1; NYU's intrinsics replace its own).
        steps, lr: Adam steps and learning rate (on log sigma_n) of each noise fit.
        seed: the floor fit's and the simulations' seed.
        doc: a markdown file whose real-frame table to replace, or None.
    """
    out.mkdir(parents=True, exist_ok=True)
    z = read_nyu_depth(frame)
    n, d, zp, floor = floor_pixels(z, seed)
    cap_dir = out / "capture"
    if cap_dir.exists():
        shutil.rmtree(cap_dir)
    capture = read_capture(make_capture(cap_dir, z, n, d, floor, preset))
    print(f"floor plane n = {np.round(n, 4).tolist()}, d = {d:.4f} m; {int(floor.sum())} floor pixels")

    sim = FloorSim(capture, z, zp, floor)
    use = (sim.real_n >= MIN_BAND_PIXELS).numpy()
    preset = f"DDS preset (sigma_n {capture.sensor.noise.sigma_n:.3g})"
    with torch.no_grad():
        measured = {preset: sim.measure(DDSPipeline(sim.cfg), seed + 10_000)}
    fits = {}
    for key, (changes, names) in variants().items():
        pipe, values = fit_noise(sim, sim.cfg.replace(**changes), names, use, steps, lr, seed)
        shown = ", ".join(f"{k} {v * 1000:.1f} mm" if k == "sigma_m" else f"{k} {v:.3g}" for k, v in values.items())
        with torch.no_grad():
            measured[f"fitted{VARIANT_LABELS[key]}: {shown}"] = sim.measure(pipe, seed + 20_000)
        fits[key] = values
        save_sensor(fitted_sensor(capture.sensor.replace(**changes), values), out / f"fitted_{key}.sensor.yaml")
    record = {"plane_normal": n.tolist(), "plane_d_m": d, "fits": fits}
    table = write_report(out, plot, sim, use, measured, record)
    if doc is not None:
        replace_between_markers(doc, table)
    return table
