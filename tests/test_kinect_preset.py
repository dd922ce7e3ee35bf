"""The shipped Kinect V1 preset against the real device: Nguyen 2012's noise model, the real NYU frame's floor and the
real device's depth lattice. The walls are central crops of the 640 x 480 optics (the crop keeps every kept pixel's
ray: only the principal point moves), so the statistics are the full sensor's, at a fraction of the cost."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dds_model.conventions import depth_m_to_mm_u16
from dds_model.noise_study import (
    distance_row,
    kinect_lattice_mm,
    nyu_floor_rows,
    tilt_row,
)
from dds_model.pipeline import DDSPipeline
from dds_model.scene import MitsubaScene
from tests.conftest import KINECT, ROOT, SHARED_DATA, wall_scene

PAPER = ROOT / "configs" / "sensors" / "kinect_v1_paper.yaml"


def crop(cfg, width: int = 224, height: int = 168):
    """The central width x height pixels of the sensor, the same rays."""
    return cfg.replace(
        width_px=width,
        height_px=height,
        cx_px=cfg.cx_px - (cfg.width_px - width) / 2,
        cy_px=cfg.cy_px - (cfg.height_px - height) / 2,
    )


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


def test_fronto_parallel_sigma_z_follows_nguyen(preset_pipe):
    """sigma_z / Nguyen in [0.8, 1.25] from 1 to 3.5 m (each distance over 4 walls spanning one reference period).
    At 0.75 m the preset is short of Nguyen's constant 1.2 mm term (measured 0.78 on the full frame): [0.7, 1.25]."""
    ratios = {}
    for z in np.round(np.arange(0.75, 3.51, 0.25), 2):
        row = distance_row(preset_pipe, "preset", float(z), seed=1)
        ratios[float(z)] = row["sigma_m"] / row["nguyen_m"]
        assert row["outliers"] < 0.01, (z, row)
    low = {z: r for z, r in ratios.items() if not (0.8 <= r <= 1.25) and z >= 1.0}
    assert not low, ratios
    assert 0.7 <= ratios[0.75] <= 1.25, ratios


def test_the_paper_preset_is_far_too_clean_so_the_test_can_fail():
    from dds_model.config import load_sensor

    pipe = DDSPipeline(crop(load_sensor(PAPER))).eval()
    row = distance_row(pipe, "paper", 1.5, seed=1)
    assert row["sigma_m"] / row["nguyen_m"] < 0.5


def test_tilted_wall_sigma_z(preset_pipe):
    """Within [0.7, 1.4] of Nguyen up to 30 deg at 1.5 m. Beyond, the soft block matcher is less robust to the
    stretched pattern than the chip (the paper's own finding, 4.1): 40 .. 70 deg measure 1.5 .. 1.9x; bounded here."""
    for alpha in (0.0, 15.0, 30.0):
        row = tilt_row(preset_pipe, "preset", 1.5, alpha, seed=2)
        assert 0.7 <= row["sigma_m"] / row["nguyen_m"] <= 1.4, (alpha, row)
    for alpha in (45.0, 60.0):
        row = tilt_row(preset_pipe, "preset", 1.5, alpha, seed=2)
        assert 1.0 <= row["sigma_m"] / row["nguyen_m"] <= 2.2, (alpha, row)


def test_the_real_nyu_floor_spread_and_holes(kinect):
    """The real frame's floor per 0.25 m band: the simulated spread within 20 % of the real one from 2.5 m on (the
    2.25 .. 2.5 m band measures 0.78: the real residual there holds the frame's column distortion), and the hole share
    of the floor within 3 points of the real one."""
    assert (SHARED_DATA / "real_kinect_frames" / "NYU_depth.pgm").is_file()
    rows = nyu_floor_rows(kinect, "preset", seed=0)
    assert len(rows) >= 6
    for r in rows:
        ratio = r["sigma_m"] / r["real_sigma_m"]
        if r["z_m"] > 2.5:
            assert 0.8 <= ratio <= 1.2, r
        else:
            assert 0.7 <= ratio <= 1.2, r
    w = np.array([r["pixels"] for r in rows], dtype=float)
    real = np.average([r["real_holes"] for r in rows], weights=w)
    sim = np.average([r["holes"] for r in rows], weights=w)
    assert abs(sim - real) <= 0.03, (sim, real)
    assert 0.05 < real < 0.12  # the real frame's own share (8.3 %): the mask is the one the issue measured


def test_ir_noise_full_scale_clips_smoothly():
    from dds_model.config import load_sensor
    from dds_model.extensions import StageContext, validate_block
    from dds_model.extensions.ir_noise import IRNoise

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
