"""Where ``unit_distortion``'s settings come from (dds_model/sim/extensions/unit_distortion.py, its defaults).

Two real units: the NYU frame's floor (dds_model/resources/real_kinect_frames) and, given with ``--redwood``,
Redwood's PrimeSense table (Choi, Zhou and Koltun 2015; ``redwood-depth-dist-model.npy`` of
facebookresearch/habitat-sim, MIT; not shipped). Each residual is taken in disparity, the floor refitted to a plane
(``noise_measures.plane_residual``), and its smooth part is its 31 x 31 px local mean (what
``noise_measures.local_residual`` takes away). The seeded field is measured the same way on the floor's pixels, over
UNITS seeds, for a few correlation lengths: the length whose smooth part falls to half its correlation where the
floor's does, and the std that gives the floor's smooth part (the simulation's own noise adds a little to it: the
whole residuals are compared in ``tests/sim/test_kinect_preset.py``).

    python examples/unit_distortion.py [--redwood redwood-depth-dist-model.npy]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from dds_model import resources
from dds_model.config import load_sensor
from dds_model.data import nyu_frame
from dds_model.sim.extensions.unit_distortion import unit_field
from dds_model.studies.noise_measures import half_correlation_lag_px, plane_residual, smooth_part

ROOT = Path(__file__).resolve().parents[1]
UNITS = 16
LENGTHS = (0.04, 0.05, 0.06, 0.07, 0.08)
BANDS = np.arange(2.25, 4.5, 0.25)


def redwood(path: Path, fb: float) -> None:
    """Redwood's table as a disparity error: its slices' std and their correlation (one pattern whatever z?)."""
    table = np.load(path).reshape(80, 80, 5)  # (x // 8, y // 6, z = 1, 3, 5, 7, 9 m)
    ok = (table > 0).all(-1)
    zs = (1.0, 3.0, 5.0, 7.0, 9.0)
    disp = np.stack([fb / z * (1.0 - 1.0 / np.where(ok, table[..., i], 1.0)) for i, z in enumerate(zs)])
    for i, z in enumerate(zs):
        corr = [np.corrcoef(disp[i][ok], disp[j][ok])[0, 1] for j in range(5)]
        print(f"Redwood z {z:.0f} m: disparity error std {disp[i][ok].std():.3f} px; correlation with the slices "
              + ", ".join(f"{c:.2f}" for c in corr))  # fmt: skip


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--redwood", type=Path, help="Redwood's table, (80, 400) float32 (skipped without)")
    args = parser.parse_args(argv)
    sensor = nyu_frame.with_lattice_at_its_fx(
        load_sensor(ROOT / "configs" / "sensors" / "kinect_v1.yaml").replace(**nyu_frame.NYU_INTRINSICS)
    )
    fb = sensor.focal_baseline
    z, zp, floor, _, _ = nyu_frame.nyu_floor(resources.path(resources.NYU_FRAME))
    r = plane_residual(fb / np.where(floor, z, 1.0), floor)  # the measured disparity minus its refitted plane
    smooth = smooth_part(r, floor)
    print(f"NYU floor: disparity residual {np.nanstd(r):.3f} px, its smooth part {np.nanstd(smooth):.3f} px, "
          f"half correlation at {half_correlation_lag_px(smooth, floor):.0f} px")  # fmt: skip
    for lo in BANDS:
        band = floor & (zp >= lo) & (zp < lo + 0.25)
        print(f"  band {lo:.2f} .. {lo + 0.25:.2f} m: smooth part {np.nanstd(smooth[band]):.3f} px ({band.sum()} px)")
    for length in LENGTHS:
        stds, lags = [], []
        for seed in range(UNITS):
            f = smooth_part(plane_residual(unit_field(seed, length, sensor), floor), floor)
            stds.append(np.nanstd(f))
            lags.append(half_correlation_lag_px(f, floor))
        print(f"field length {length:.2f}: on the floor, smooth part {np.mean(stds):.3f} (per unit of sigma_px; "
              f"{min(stds):.3f} .. {max(stds):.3f} over {UNITS} units), half correlation {np.median(lags):.0f} px "
              f"({min(lags):.0f} .. {max(lags):.0f})")  # fmt: skip
    if args.redwood is not None:
        redwood(args.redwood, fb)


if __name__ == "__main__":
    main()
