"""``dds noise-study``: the sensor-noise protocol of paper 4.1 / Figure 5 with the published Kinect V1 models.

A flat wall at distance z (fronto-parallel) and, at 1.5 m and 2.5 m, tilted by alpha about the camera's y axis, is
simulated; the depth error is measured against the exact noise-free depth of the same frame (so no plane fit is
needed); its spread is reported as a function of z, alpha and the image radius r. Spread = standard deviation after
removing gross mismatches (farther from the median than 5 robust sigmas, the MAD's 1.4826 scaling, and than half a
pixel of disparity, 0.5 z^2 / (f b): a wrong correlation peak), whose share is reported beside it. A sensor that
quantises disparity gives one wall at one distance a spread that depends on where its disparity falls between two
lattice values (and the references' 1 / n_sub px grid); each distance is therefore the RMS over PHASES walls spread
over one reference period (1 / n_sub px of disparity) around it, as a measured wall of finite flatness averages it.
A tilted wall's spread is taken on its pixels within TILT_BAND of z (the whole frame's is reported beside it: a wall
that fills the frame spans a wide range of depths once tilted).
Besides: the lateral noise at a vertical depth edge against tilt (the edge's column per row, simulated minus true),
the hole share of the walls, and the real NYU frame's floor per 0.25 m band (``nyu_frame``: its residual spread, whole
and local (the device's noise, ``local_residual``), and hole share beside the simulation of that plane, with Nguyen's
model at the floor's incidence). Published models (docs/data.md) are drawn on the same axes:

- Nguyen et al. 2012: sigma_z = 0.0012 + 0.0019 (z - 0.4)^2 + 0.0001 / sqrt(z) * theta^2 / (pi/2 - theta)^2 m;
- Khoshelham and Oude Elberink 2012: sigma_z = 1.425e-3 z^2 m;
- Nguyen et al. 2012 lateral: sigma_L = 0.8 + 0.035 theta / (pi/2 - theta) px.

With ``--quantized`` the study also runs the sensor with ``disparity_quantization`` at 1/8 px on the real Kinect's
lattice and compares the emitted depth steps with the real device's (``kinect_depth_levels``, the package's data).
``--quick`` runs a reduced study (a check that it runs, not figures to quote): the walls and the lattice part at
1/QUICK_SCALE size on QUICK_Z_VALUES_M and QUICK_TILTS_DEG, the real floor at full size.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dds_model.base.atomic import atomic_folder, check_outputs
from dds_model.base.errors import ConfigError
from dds_model.base.progress import progress
from dds_model.config import SensorConfig, load_sensor
from dds_model.config.inputs import read_files
from dds_model.config.rescale import scaled_sensor
from dds_model.data import nyu_frame
from dds_model.sim.pipeline import DDSPipeline
from dds_model.studies.noise_measures import (
    BORDER_PX,
    EDGE_DISTANCE_M,
    distance_row,
    khoshelham_sigma_m,
    kinect_lattice_mm,
    kinect_lattice_sensor,
    lateral_row,
    mismatch_floor_m,
    nguyen_lateral_px,
    nguyen_sigma_m,
    nyu_floor_rows,
    robust_spread,
    simulate_wall,
    tilt_row,
)

Z_VALUES_M = tuple(np.round(np.arange(0.5, 4.01, 0.25), 3))
TILTS_DEG = (0, 10, 20, 30, 40, 50, 60, 70, 80)
TILT_DISTANCES_M = (1.5, 2.5)
EDGE_MAX_DEG = 60
OUTPUT_FILES = tuple(f"sigma_vs_{axis}.csv" for axis in ("distance", "tilt", "radius", "lateral", "nyu_floor")) + (
    "quantization_steps.csv", "real_kinect_steps.csv", "noise_study.png", "summary.json")  # fmt: skip
QUICK_Z_VALUES_M = (1.0, 2.0, 3.0)  # --quick: three distances,
QUICK_TILTS_DEG = (0, 30, 60)  # three tilts,
QUICK_SCALE = 4  # and the walls at 1/4 size (160 x 120 for the Kinect)
RADIUS_DISTANCE_M = 2.0
RADIUS_BIN_PX = 40
NGUYEN_RANGE_M = (0.75, 3.5)  # where [kinect] compares with the Nguyen model (fronto-parallel)


def study_sensor(label: str, cfg: SensorConfig, z_values, tilts, seed: int, nyu_frame_path=None,
                 scale: int = 1) -> dict:  # fmt: skip
    """The curves for one sensor: distance, tilt (two distances), radius, lateral noise (the walls at 1/``scale``
    size), and the real floor of ``nyu_frame_path`` (the NYU frame) when that file exists and the sensor has its
    size (at full size)."""
    full, cfg = cfg, (scaled_sensor(cfg, scale, scale_lattice=True) if scale > 1 else cfg)
    pipe = DDSPipeline(cfg).eval()
    rows_z = [distance_row(pipe, label, float(z), seed) for z in progress(z_values, f"{label}: distance")]
    rows_tilt = [tilt_row(pipe, label, zt, float(a), seed) for zt in TILT_DISTANCES_M
                 for a in progress(tilts, f"{label}: tilt at {zt} m")]  # fmt: skip
    # Up to 60 deg: beyond, the turned plate itself is mostly holes and its edge cannot be told from them.
    rows_edge = [lateral_row(pipe, label, float(a), seed) for a in progress(
        [a for a in tilts if a <= EDGE_MAX_DEG], f"{label}: edge")]  # fmt: skip
    rows_r = []
    err, radius, _, _, _ = simulate_wall(pipe, RADIUS_DISTANCE_M, 0.0, seed)
    for r0 in np.arange(0, radius.max() if radius.size else 0, RADIUS_BIN_PX):
        sel = (radius >= r0) & (radius < r0 + RADIUS_BIN_PX)
        if sel.sum() >= 50:
            s, out = robust_spread(err[sel], mismatch_floor_m(RADIUS_DISTANCE_M, cfg.focal_baseline))
            rows_r.append({"sensor": label, "r_px": float(r0 + RADIUS_BIN_PX / 2), "sigma_m": s, "outliers": out})
    out = {"distance": rows_z, "tilt": rows_tilt, "radius": rows_r, "lateral": rows_edge}
    real_frame = nyu_frame_path is not None and Path(nyu_frame_path).is_file()
    if real_frame and (full.width_px, full.height_px) == nyu_frame.FRAME_SIZE:
        out["nyu_floor"] = nyu_floor_rows(full, label, seed, nyu_frame_path)
    return out


def quantization_steps(cfg: SensorConfig, z_values, seed: int) -> list[dict]:
    """Median step between the distinct depths emitted on a slightly tilted wall, per distance, vs the lattice's."""
    pipe = DDSPipeline(cfg).eval()
    lattice = kinect_lattice_mm()
    rows = []
    for z in progress(z_values, "quantised"):
        # A 20 degree tilt spreads the wall over a band of depths, so several lattice steps are emitted per frame.
        _, _, _, mm, _ = simulate_wall(pipe, float(z), 20.0, seed)
        near = mm[np.abs(mm.astype(float) - z * 1000) < 0.05 * z * 1000]
        values = np.unique(near)
        steps = np.diff(values)
        on_lattice = float(np.isin(mm, lattice).mean()) if mm.size else float("nan")
        lat_near = lattice[np.abs(lattice - z * 1000) < 0.05 * z * 1000]
        rows.append({"z_m": float(z), "sim_step_mm": float(np.median(steps)) if steps.size else float("nan"),
                     "lattice_step_mm": float(np.median(np.diff(lat_near))) if lat_near.size > 1 else float("nan"),
                     "formula_step_mm": float((z * 1000) ** 2 / 345489.0), "on_lattice": on_lattice})  # fmt: skip
    return rows


def real_steps(lattice_file: str | Path) -> list[dict]:
    """Steps between the real Kinect's consecutive emitted values (within runs of adjacent lattice values), read from
    ``lattice_file`` (depth_lattice_values.json of ``kinect_depth_levels``, the package's data)."""
    values = np.array(json.loads(Path(lattice_file).read_text())["values_mm"])
    lattice = kinect_lattice_mm()
    rows = []
    for a, b in zip(values[:-1], values[1:], strict=True):
        ia, ib = np.searchsorted(lattice, a), np.searchsorted(lattice, b)
        if ib == ia + 1:  # adjacent on the lattice: the step is the device's quantum there
            rows.append({"z_m": float((a + b) / 2000.0), "step_mm": float(b - a)})
    return rows


def write_csv(path: Path, rows: list[dict]) -> None:
    if not rows:
        return
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def plot(results: dict, quant: list[dict] | None, real: list[dict] | None, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(16, 8.5))
    axes = axes.ravel()
    zs = np.linspace(0.5, 4.0, 100)
    ax = axes[0]
    ax.plot(zs, nguyen_sigma_m(zs) * 1000, "k--", label="Nguyen 2012")
    ax.plot(zs, khoshelham_sigma_m(zs) * 1000, "k:", label="Khoshelham 2012")
    for label, res in results.items():
        d = res["distance"]
        ax.plot([r["z_m"] for r in d], [r["sigma_m"] * 1000 for r in d], "o-", ms=3, label=f"DDS {label}")
    ax.set(xlabel="distance z (m)", ylabel="sigma_z (mm)", title="fronto-parallel wall")
    ax.legend(fontsize=7)
    ax = axes[1]
    al = np.linspace(0, 80, 81)
    for zt, style in zip(TILT_DISTANCES_M, ("--", "-."), strict=True):
        ax.plot(al, nguyen_sigma_m(zt, np.radians(al)) * 1000, "k" + style, label=f"Nguyen 2012, {zt} m")
    for label, res in results.items():
        for zt, mark in zip(TILT_DISTANCES_M, ("o-", "s:"), strict=True):
            t = [r for r in res["tilt"] if r["z_m"] == zt]
            ax.plot(
                [r["alpha_deg"] for r in t], [r["sigma_m"] * 1000 for r in t], mark, ms=3, label=f"DDS {label}, {zt} m"
            )
    ax.set(xlabel="tilt alpha (deg)", ylabel="sigma_z (mm)", title="tilted wall", yscale="log")
    ax.legend(fontsize=7)
    ax = axes[2]
    th = np.linspace(0, EDGE_MAX_DEG, 61)
    ax.plot(th, nguyen_lateral_px(np.radians(th)), "k--", label="Nguyen 2012")
    for label, res in results.items():
        e = res["lateral"]
        ax.plot([r["theta_deg"] for r in e], [r["sigma_l_px"] for r in e], "o-", ms=3, label=f"DDS {label}")
    ax.set(
        xlabel="target angle theta (deg)", ylabel="sigma_L (px)", title=f"lateral noise at an edge, {EDGE_DISTANCE_M} m"
    )
    ax.legend(fontsize=7)
    ax = axes[3]
    for label, res in results.items():
        d = res["distance"]
        ax.plot([r["z_m"] for r in d], [(1 - r["valid"]) * 100 for r in d], "o-", ms=3, label=f"DDS {label}, wall")
        t = [r for r in res["tilt"] if r["z_m"] == TILT_DISTANCES_M[0]]
        ax.plot([r["alpha_deg"] / 20 for r in t], [(1 - r["valid"]) * 100 for r in t], "s:", ms=3,
                label=f"DDS {label}, tilt/20 deg at {TILT_DISTANCES_M[0]} m")  # fmt: skip
    ax.set(xlabel="distance z (m), or tilt / 20 deg", ylabel="no depth (%)",
           title=f"no depth on the wall (inside a {BORDER_PX} px border)")  # fmt: skip
    ax.legend(fontsize=7)
    ax = axes[4]
    first = True
    for label, res in results.items():
        f = res.get("nyu_floor", [])
        if f and first:
            zf = [r["z_m"] for r in f]
            ax.plot(zf, [r["real_sigma_local_m"] * 1000 for r in f], "ko-", ms=4, label="real Kinect (NYU), local")
            ax.plot(zf, [r["real_sigma_m"] * 1000 for r in f], "^-.", color="0.6", ms=3, label="real, whole residual")
            ax.plot(zf, [r["nguyen_m"] * 1000 for r in f], "k--", label="Nguyen 2012 at the floor's angle")
            first = False
        ax.plot([r["z_m"] for r in f], [r["sigma_local_m"] * 1000 for r in f], "o-", ms=3, label=f"DDS {label}, local")
    ax2 = ax.twinx()
    first = True
    for label, res in results.items():
        f = res.get("nyu_floor", [])
        if f and first:
            ax2.plot([r["z_m"] for r in f], [r["real_holes"] * 100 for r in f], "k.:", label="real holes, all")
            ax2.plot([r["z_m"] for r in f], [r["real_floor_holes"] * 100 for r in f], "kx:",
                     label="real holes, not at objects")  # fmt: skip
            first = False
        ax2.plot([r["z_m"] for r in f], [r["floor_holes"] * 100 for r in f], ".:", label=f"holes {label}")
    ax2.set_ylabel("no depth on the floor (%), dotted")
    ax.set(xlabel="floor depth band centre (m)", ylabel="floor residual spread (mm)", title="real NYU frame's floor")
    ax.legend(fontsize=7, loc="upper left")
    ax = axes[5]
    if quant:
        ax.plot(zs, zs**2 * 1e6 / 345489.0, "k--", label="z^2 / 345,489 (1/8 px)")
        ax.plot([r["z_m"] for r in real], [r["step_mm"] for r in real], "k.", label="real Kinect")
        ax.plot([r["z_m"] for r in quant], [r["sim_step_mm"] for r in quant], "o", mfc="none", label="DDS, 1/8 px")
        ax.set(xlabel="distance z (m)", ylabel="depth step (mm)", title="quantisation steps")
        ax.legend(fontsize=7)
    else:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)


def _ratio_range(values) -> dict:
    v = [x for x in values if np.isfinite(x)]
    return {"min": float(min(v)), "max": float(max(v))} if v else {"min": None, "max": None}


def summary(results: dict) -> dict:
    """Per sensor: the ratios to Nguyen (distance 0.75 .. 3.5 m, tilt 0 .. 70 deg, lateral), and on the real floor
    the spread ratios per band (whole residual and local noise) and the hole shares."""
    out = {}
    for label, res in results.items():
        dist = [r for r in res["distance"] if NGUYEN_RANGE_M[0] <= r["z_m"] <= NGUYEN_RANGE_M[1]]
        tilt = [r for r in res["tilt"] if r["alpha_deg"] <= 70]
        entry = {
            "distance_ratio_to_nguyen": {f"{r['z_m']:.2f}": r["sigma_m"] / r["nguyen_m"] for r in dist},
            "distance_ratio_range": _ratio_range([r["sigma_m"] / r["nguyen_m"] for r in dist]),
            "tilt_ratio_to_nguyen": {
                f"{r['z_m']:.1f} m, {r['alpha_deg']:.0f} deg": r["sigma_m"] / r["nguyen_m"] for r in tilt
            },  # fmt: skip
            "lateral_ratio_to_nguyen": {
                f"{r['theta_deg']:.0f} deg": r["sigma_l_px"] / r["nguyen_px"] for r in res["lateral"]
            },  # fmt: skip
            "wall_hole_share_max": float(max(1 - r["valid"] for r in res["distance"])),
        }
        floor = res.get("nyu_floor", [])
        if floor:
            entry["nyu_floor_ratio"] = {f"{r['z_m']:.3f}": r["sigma_m"] / r["real_sigma_m"] for r in floor}
            entry["nyu_floor_local_ratio"] = {
                f"{r['z_m']:.3f}": r["sigma_local_m"] / r["real_sigma_local_m"] for r in floor
            }
            w = np.array([r["pixels"] for r in floor], dtype=float)
            entry["nyu_floor_holes"] = {
                "real": float(np.average([r["real_holes"] for r in floor], weights=w)),
                "sim": float(np.average([r["holes"] for r in floor], weights=w)),
            }
            wb = np.array([r["bare_pixels"] for r in floor], dtype=float)
            entry["nyu_bare_floor_holes"] = {  # the real holes at objects left out (nyu_frame.holes_at_objects)
                "real": float(np.average([r["real_floor_holes"] for r in floor], weights=wb)),
                "sim": float(np.average([r["floor_holes"] for r in floor], weights=wb)),
            }
        out[label] = entry
    return out


def run_noise_study(sensors: dict[str, SensorConfig], out: Path, z_values=Z_VALUES_M, tilts=TILTS_DEG,
                    quantized: bool = True, seed: int = 0, lattice_file=None, nyu_frame_path=None,
                    scale: int = 1) -> dict:  # fmt: skip
    """Run the study for every labelled sensor; write CSVs, noise_study.png and summary.json to ``out``.
    ``lattice_file`` (the real Kinect's depth values) is read with ``quantized``; ``nyu_frame_path`` and ``scale``
    (the walls' and the lattice part's 1/scale size): see ``study_sensor``."""
    if quantized and lattice_file is None:
        raise ValueError("run_noise_study: quantized needs lattice_file")
    out.mkdir(parents=True, exist_ok=True)
    results = {label: study_sensor(label, cfg, z_values, tilts, seed, nyu_frame_path, scale)
               for label, cfg in sensors.items()}  # fmt: skip
    for axis in ("distance", "tilt", "radius", "lateral", "nyu_floor"):
        write_csv(out / f"sigma_vs_{axis}.csv", [r for res in results.values() for r in res.get(axis, [])])
    quant = real = None
    if quantized:
        first = next(iter(sensors.values()))
        if "disparity_quantization" not in first.extensions:
            first = kinect_lattice_sensor(first)
        if scale > 1:  # the lattice keeps its depth values at 1/scale size (scale_lattice)
            first = scaled_sensor(first, scale, scale_lattice=True)
        quant = quantization_steps(first, [z for z in z_values if z >= 0.8], seed)
        real = real_steps(lattice_file)
        write_csv(out / "quantization_steps.csv", quant)
        write_csv(out / "real_kinect_steps.csv", real)
    plot(results, quant, real, out / "noise_study.png")
    summ = {"sensors": summary(results), "quantized_on_lattice_min": min(r["on_lattice"] for r in quant)
            if quant else None}  # fmt: skip
    (out / "summary.json").write_text(json.dumps(summ, indent=2) + "\n")
    return summ


@dataclass(frozen=True)
class NoiseStudyOptions:
    """What ``dds noise-study`` is asked to do."""

    sensor: str | Path  # sensor file of the first row
    out: str | Path  # output folder (created complete or not at all)
    lattice_file: str | Path  # the real Kinect's depth values (kinect_depth_levels/depth_lattice_values.json)
    nyu_frame: str | Path | None = None  # the NYU frame (real_kinect_frames/NYU_depth.pgm); None: no real floor rows
    compare: tuple[str | Path, ...] = ()  # more sensor files, one row each, labelled by their names
    fitted: tuple[str | Path, ...] = ()  # fitted sensor files (from dds train), one row each
    quantized: bool = True  # also run the 1/8 px lattice part (needs ``lattice_file``)
    quick: bool = False  # a reduced study (QUICK_Z_VALUES_M, QUICK_TILTS_DEG, walls at 1/QUICK_SCALE size)
    seed: int = 0  # noise seed of every simulation
    overwrite: bool = False  # replace an existing output folder


def run_noise_study_cli(opts: NoiseStudyOptions) -> int:
    """``dds noise-study``: load the sensors, run the study into ``opts.out``, print the summary.

    Raises:
        ConfigError: a bad sensor file, a missing lattice file (with ``quantized``), an output that may not be written.
    """
    first = load_sensor(opts.sensor)
    sensors = {first.name: first}
    for path in opts.compare:
        cfg = load_sensor(path)
        sensors[cfg.name if cfg.name not in sensors else Path(path).stem] = cfg
    for path in opts.fitted:
        sensors[f"fitted ({Path(path).stem})"] = load_sensor(path)
    lattice = Path(opts.lattice_file)
    if opts.quantized and not lattice.is_file():
        raise ConfigError(lattice, "", "the real Kinect's depth levels are needed for the lattice part")
    out = Path(opts.out)
    inputs = read_files(opts.sensor, *opts.compare, *opts.fitted, sensors.values(), lattice, opts.nyu_frame)
    check_outputs([out], inputs, overwrite=opts.overwrite, folder=True, owned=OUTPUT_FILES)
    with atomic_folder(out, overwrite=opts.overwrite, owned=OUTPUT_FILES) as tmp:  # every file, or none
        reduced = {"z_values": QUICK_Z_VALUES_M, "tilts": QUICK_TILTS_DEG, "scale": QUICK_SCALE} if opts.quick else {}
        summ = run_noise_study(sensors, tmp, quantized=opts.quantized, seed=opts.seed, lattice_file=lattice,
                               nyu_frame_path=opts.nyu_frame, **reduced)  # fmt: skip
    print(json.dumps(summ, indent=2))
    print(f"wrote {out}")
    return 0
