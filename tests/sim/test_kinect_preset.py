"""The shipped Kinect V1 preset against the real device: Nguyen 2012's noise model, the real NYU frame's floor and the
real device's depth lattice. The walls are central crops of the 640 x 480 optics (the crop keeps every kept pixel's
ray: only the principal point moves), so the statistics are the full sensor's, at a fraction of the cost."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dds_model.base.conventions import depth_m_to_mm_u16
from dds_model.sim.pipeline import DDSPipeline
from dds_model.sim.scene import MitsubaScene
from dds_model.studies.noise_measures import distance_row, kinect_lattice_mm, lateral_row, nyu_floor_rows, tilt_row
from tests.conftest import KINECT, NYU_FRAME, ROOT, crop, wall_scene

PAPER = ROOT / "configs" / "sensors" / "kinect_v1_paper.yaml"


@pytest.fixture(scope="module")
def preset_pipe(kinect):
    return DDSPipeline(crop(kinect)).eval()


def test_the_preset_is_the_device_and_the_paper_preset_keeps_a3():
    from dds_model.config import load_sensor

    dev, paper = load_sensor(KINECT), load_sensor(PAPER)
    assert {"ir_noise", "disparity_quantization"} <= set(dev.extensions)
    assert dev.focal_baseline * 1000 == pytest.approx(43186.2, abs=1.0)  # the lattice's f b, px mm
    assert (paper.fx_px, paper.block_size_px, paper.beta, paper.n_sub, paper.xi_m) == (572.41, 9, 15.0, 2, 0.005)
    assert paper.extensions == {} and paper.noise.sigma_n == 0.01


def test_every_valid_pixel_is_on_the_real_kinects_lattice(preset_pipe):
    lattice = kinect_lattice_mm()
    for z, tilt in ((0.9, 20.0), (2.2, 35.0), (3.6, 10.0)):
        with torch.no_grad():
            res = preset_pipe(MitsubaScene(wall_scene(z, rpy=(0.0, tilt, 0.0))), torch.eye(3), torch.zeros(3))
        mm = depth_m_to_mm_u16(res.depth[0, 0].numpy(), res.valid[0, 0].numpy())
        values = mm[mm > 0]
        assert values.size > 0.7 * mm.size
        assert np.isin(values, lattice).all()


def test_a_recalibrated_focal_length_keeps_the_devices_depth_values(kinect):
    """The device's lattice is defined at its own f (``focal_px``): with NYU's calibrated fx = 582.6 px the emitted
    values are still the real device's; the lattice taken in the sensor's pixels (``focal_px: 0``) emits others."""
    lattice = kinect_lattice_mm()
    q = kinect.extensions["disparity_quantization"]
    share = {}
    for focal in (q["focal_px"], 0.0):
        ext = {**kinect.extensions, "disparity_quantization": {**q, "focal_px": focal}}
        pipe = DDSPipeline(crop(kinect).replace(fx_px=582.6, fy_px=582.6, extensions=ext)).eval()
        with torch.no_grad():
            res = pipe(MitsubaScene(wall_scene(2.2, rpy=(0.0, 35.0, 0.0))), torch.eye(3), torch.zeros(3))
        mm = depth_m_to_mm_u16(res.depth[0, 0].numpy(), res.valid[0, 0].numpy())
        share[focal] = float(np.isin(mm[mm > 0], lattice).mean())
    assert share[q["focal_px"]] == 1.0, share
    assert share[0.0] < 0.5, share


def test_the_nyu_frames_values_sit_on_its_toolbox_lattice(kinect):
    """NYU's z = 351.3 / (1092.5 - raw) is a 1/8 px lattice at f b = 351.3 / 8 (``nyu_frame.nyu_lattice``): the real
    frame's distinct values concentrate on it (>= 0.99) and not at the PrimeSense table's f b (the preset's)."""
    from dds_model.data.nyu_frame import nyu_lattice, read_nyu_depth
    from dds_model.sim.extensions import registry

    q = registry()["disparity_quantization"]
    z = torch.from_numpy(read_nyu_depth(NYU_FRAME))
    z = z[torch.isfinite(z)]
    block = nyu_lattice(kinect.baseline_m)
    on = q.resultant_of_depths(z, block["focal_px"] * kinect.baseline_m, block["steps_per_px"])
    assert abs(on) >= 0.99, on
    phase = math.atan2(on.imag, on.real) / (2 * math.pi * block["steps_per_px"]) % (1 / block["steps_per_px"])
    assert phase == pytest.approx(block["offset_px"], abs=0.005), phase
    table = kinect.extensions["disparity_quantization"]["focal_px"] * kinect.baseline_m
    assert abs(q.resultant_of_depths(z, table, 8)) < 0.5


def test_fronto_parallel_sigma_z_follows_nguyen(preset_pipe):
    """sigma_z / Nguyen from 0.75 to 3.5 m, each distance over 4 walls spanning one reference period: within [0.8,
    1.25] from 1 m (full frame: 0.85 .. 1.04). At 0.75 m the full frame gives 0.70: nothing in the model makes Nguyen's
    constant 1.2 mm term (defocus or saturation near the device would), bounded so it cannot get worse unseen."""
    ratios = {}
    for z in np.round(np.arange(0.75, 3.51, 0.25), 2):
        row = distance_row(preset_pipe, "preset", float(z), seed=1)
        ratios[float(z)] = row["sigma_m"] / row["nguyen_m"]
        assert row["outliers"] < 0.01, (z, row)
    assert all(0.8 <= r <= 1.25 for z, r in ratios.items() if z >= 1.0), ratios
    assert 0.6 <= ratios[0.75] <= 1.25, ratios


def test_the_paper_preset_is_far_too_clean_so_the_test_can_fail():
    from dds_model.config import load_sensor

    pipe = DDSPipeline(crop(load_sensor(PAPER))).eval()
    row = distance_row(pipe, "paper", 1.5, seed=1)
    assert row["sigma_m"] / row["nguyen_m"] < 0.5


def test_tilted_wall_sigma_z(preset_pipe):
    """Within [0.7, 1.4] of Nguyen from 0 to 70 deg at 1.5 m (full frame: 0.82 .. 1.04), on the wall's pixels within
    5 % of z (Nguyen's model is per distance; see noise_measures.tilt_row). The slanted re-match
    (sim/slanted_rematch.py) is what keeps 50 .. 70 deg there (x1.4 / x1.6 / x1.9 without it, and most of the 70 deg
    wall without depth)."""
    for alpha in (0.0, 20.0, 40.0, 60.0, 70.0):
        row = tilt_row(preset_pipe, "preset", 1.5, alpha, seed=2)
        assert row["band_pixels"] > 1000 and 0.7 <= row["sigma_m"] / row["nguyen_m"] <= 1.4, (alpha, row)
        assert row["valid"] > 0.9, (alpha, row)


def test_lateral_noise_at_an_edge(kinect):
    """Nguyen's sigma_L = 0.8 + 0.035 theta / (pi/2 - theta) px: within [0.6, 1.8] from 0 to 60 deg (full frame:
    1.12 .. 1.66; without the slanted re-match x1.7 / x3.3 at 50 / 60 deg: the turned plate's stretched pattern
    loses its matches near the edge on some rows and not on others). The statistic has a spread of its own: the
    references of the 10 m range (rendered for a wall at 10.8 m instead of 3.9 m) differ from the 4 m range's by
    7e-5 of their mean, which flips the first pass's validity at 4 pixels near the threshold of this frame and moves
    the 60 deg edge from x1.54 to x1.66 (from x1.36 to x1.45 with noise seed 4)."""
    pipe = DDSPipeline(kinect).eval()
    for theta in (0.0, 30.0, 50.0, 60.0):
        row = lateral_row(pipe, "preset", theta, seed=3)
        assert row["rows"] > 300 and 0.6 <= row["sigma_l_px"] / row["nguyen_px"] <= 1.8, row


def test_the_real_nyu_floor_spread_and_holes(kinect):
    """The real frame's floor per 0.25 m band, two noise seeds. The device's noise is compared: each residual minus
    its local 31 px mean, real and simulated alike (noise_measures.nyu_floor_rows: the real whole residual also holds
    the floor's unflatness and the unit's smooth distortion). Within 20 % of the real one in every band; the bands reach
    5.75 m (the 10 m range; full frame x0.82 .. 1.17), x0.75 allowed beyond 5 m: there a band holds ~500 px and the
    lattice steps 6 .. 7 cm, so its spread moves with where the unit's field puts the floor on the lattice (x0.79 at
    5.0 .. 5.25 m with the preset's unit, x0.82 without). The whole residual, with the preset's unit: within
    x0.7 .. 1.4 of the real floor's (test_the_units_distortion_is_what_closes_the_floors_whole_residual). Holes:
    every hole of the real floor is the shadow or occlusion of an object standing on it (nyu_frame.holes_at_objects:
    8.3 % of the floor's pixels, none on the bare floor); on the bare floor the simulation's share must be within 3
    points of the real 0 (full frame 2.1 %). Fitted to this frame: the speckle's shape (the local spread), the
    exposure (the bare floor beyond 4 m) and the unit's field as a whole (its smooth part); nothing else."""
    assert NYU_FRAME.is_file()
    runs = [nyu_floor_rows(kinect, "preset", seed=s, frame=NYU_FRAME) for s in (0, 1)]
    rows = runs[0]
    assert len(rows) >= 6 and all(len(r) == len(rows) for r in runs)
    for i, r in enumerate(rows):
        local = math.sqrt(np.mean([run[i]["sigma_local_m"] ** 2 for run in runs]))
        whole = math.sqrt(np.mean([run[i]["sigma_m"] ** 2 for run in runs]))
        assert (0.75 if r["z_m"] > 5.0 else 0.8) <= local / r["real_sigma_local_m"] <= 1.2, (r, local)
        assert 0.7 <= whole / r["real_sigma_m"] <= 1.4, (r, whole)
    w = np.array([r["pixels"] for r in rows], dtype=float)
    assert 0.05 < np.average([r["real_holes"] for r in rows], weights=w) < 0.12  # the mask: 8.3 %
    wb = np.array([r["bare_pixels"] for r in rows], dtype=float)
    assert wb.sum() > 0.85 * w.sum()
    real = np.average([r["real_floor_holes"] for r in rows], weights=wb)
    sim = np.average([run[i]["floor_holes"] for run in runs for i in range(len(rows))], weights=np.tile(wb, 2))
    assert real == 0.0 and sim <= 0.03, (sim, real)
    # Beyond 4 m (the paper's range end, which left no depth there): the floor's bands to 5.75 m, each with depth
    # on most of its bare floor (full frame 4 .. 17 % without; the real has none).
    far = [i for i, r in enumerate(rows) if r["z_m"] > 4.0]
    assert len(far) >= 6 and rows[far[-1]]["z_m"] > 5.5, [r["z_m"] for r in rows]
    for i in far:
        assert np.mean([run[i]["floor_holes"] for run in runs]) < 0.25, rows[i]


def test_the_units_distortion_is_what_closes_the_floors_whole_residual(kinect):
    """The real floor's whole residual (depth minus its plane) holds the unit's smooth distortion, which a perfect
    plane simulated without ``unit_distortion`` has no reason to have: there the simulated whole residual is its
    fine-grained noise (within 15 % of its local noise in every band) and below the real's, x0.62 at 2.25 .. 2.5 m.
    With the preset's unit (0): within x0.7 .. 1.4 of the real's in every band, and so, band by band, is the median
    of units 1 .. 6 (the field's settings were fitted to the floor's smooth part as a whole, not per band, and not to
    one unit: examples/unit_distortion.py)."""
    assert kinect.extensions["unit_distortion"] == {"unit_seed": 0, "sigma_px": 0.09, "length": 0.065}
    rows_off = nyu_floor_rows(kinect.expected_response(), "unit off", seed=0, frame=NYU_FRAME)
    for r in rows_off:
        assert r["sigma_m"] <= 1.15 * r["sigma_local_m"] and r["sigma_m"] < r["real_sigma_m"], r
    assert min(r["sigma_m"] / r["real_sigma_m"] for r in rows_off) < 0.7

    def ratios(unit: int) -> list[float]:
        ext = {**kinect.extensions, "unit_distortion": {"unit_seed": unit, "sigma_px": 0.09, "length": 0.065}}
        rows = nyu_floor_rows(kinect.replace(extensions=ext), "unit", seed=0, frame=NYU_FRAME)
        assert len(rows) == len(rows_off)
        return [r["sigma_m"] / r["real_sigma_m"] for r in rows]

    assert all(0.7 <= x <= 1.4 for x in ratios(0)), ratios(0)
    median = np.median(np.array([ratios(unit) for unit in range(1, 7)]), axis=0)
    assert bool(np.all((median >= 0.7) & (median <= 1.4))), median


def test_holes_at_objects_on_a_made_frame():
    """nyu_frame.holes_at_objects on a numpy-made floor: a hole patch beside an object (a block of depth well off the
    plane) and one at the frame's border are the objects'; a patch enclosed by floor is the floor's own."""
    from dds_model.data.nyu_frame import holes_at_objects

    zp = np.full((60, 80), 2.0)
    z = zp + np.random.default_rng(0).normal(0, 0.005, zp.shape)
    floor = np.ones(zp.shape, dtype=bool)
    z[10:20, 10:20] = 1.2  # an object in front of the floor
    floor[10:20, 10:20] = False
    z[20:26, 10:16] = np.nan  # its shadow, touching it
    z[40:44, 40:46] = np.nan  # a hole in the bare floor
    z[30:34, 74:80] = np.nan  # a hole at the frame's right border
    floor &= np.isfinite(z)
    region = floor | ~np.isfinite(z)
    out = holes_at_objects(z, zp, floor, region, border=2)
    assert out[20:26, 10:16].all() and out[30:34, 74:80].all()
    assert not out[40:44, 40:46].any() and int(out.sum()) == 36 + 24


def test_local_residual_removes_a_smooth_field_and_keeps_fine_noise():
    """noise_measures.local_residual on numpy-made data: a smooth bowl plus white noise of 5 mm."""
    from dds_model.studies.noise_measures import local_residual

    rng = np.random.default_rng(0)
    v, u = np.mgrid[0:200, 0:300].astype(float)
    bowl = 0.02 * (((u - 150) / 150) ** 2 + ((v - 100) / 100) ** 2)  # up to 4 cm over the frame
    noise = rng.normal(0.0, 0.005, bowl.shape)
    mask = rng.random(bowl.shape) > 0.1
    out = local_residual(bowl + noise, mask)
    inner = np.zeros_like(mask)
    inner[20:-20, 20:-20] = True
    assert np.isnan(out[~mask]).all()
    assert np.nanstd(out[inner & mask]) == pytest.approx(0.005, rel=0.05)
    assert np.std((bowl + noise)[inner & mask]) > 1.5 * 0.005


def test_ir_noise_full_scale_clips_smoothly():
    from dds_model.config import load_sensor
    from dds_model.config.extensions import validate_block
    from dds_model.sim.extensions import StageContext
    from dds_model.sim.extensions.ir_noise import IRNoise

    sensor = load_sensor(PAPER)
    params = validate_block(
        "ir_noise", {"full_scale_counts": 1023.0, "read_sigma_counts": 1e-6, "speckle_shape": 1e6,
                     "speckle_scale": 1e-6, "read_mean_counts": 0.0, "counts_per_unit": 1000.0}, "test",
    )  # fmt: skip
    ext = IRNoise(params, sensor)
    x = torch.tensor([0.2, 0.9, 1.0, 1.5, 4.0]).view(1, 1, 1, 5).double()
    with torch.no_grad():
        out = ext(x, None, StageContext(generator=torch.Generator().manual_seed(0)))[0, 0, 0]
    # speckle ~ 1 (shape 1e6, mean 1), no read noise: below full scale unchanged, above it 1.023 units
    assert out[0] == pytest.approx(0.2, abs=1e-3) and out[1] == pytest.approx(0.9, abs=1e-3)
    assert out[3] == pytest.approx(1.023, abs=1e-3) and out[4] == pytest.approx(1.023, abs=1e-3)
    assert float(out[2]) < 1.0 + 1e-3
    assert math.isfinite(float(out.sum()))
