"""Model extensions (docs/formats.md): each one's known answer, its gradient, and its sensor-file block."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dds_model.base.conventions import disparity_to_depth
from dds_model.base.errors import ConfigError
from dds_model.config import load_sensor, parse_sensor, sensor_to_dict
from dds_model.sim.extensions import StageContext, registry
from dds_model.sim.pipeline import DDSPipeline
from tests.conftest import ROOT, small_kinect

KINECT_PAPER = ROOT / "configs" / "sensors" / "kinect_v1_paper.yaml"  # the paper's values (does not change)


@pytest.fixture(scope="module")
def cfg():
    return small_kinect(load_sensor(KINECT_PAPER), 8)


def make(cfg, name, **params):
    return registry()[name]({**registry()[name].defaults, **params}, cfg)


def test_the_registry_holds_the_eight_extensions_of_design_section_6():
    assert set(registry()) >= {"depth_scale", "disparity_offset", "lens_distortion", "disparity_quantization",
                               "ir_noise", "pattern_blur", "ambient_ir", "temporal_drift"}  # fmt: skip
    for cls in registry().values():
        assert cls.stage in ("ir", "disparity", "depth") and set(cls.fittable) <= set(cls.defaults)


def test_depth_scale_and_disparity_offset_follow_their_laws(cfg):
    z = torch.tensor([0.8, 1.6, 3.2]).view(1, 1, 1, 3)
    valid = torch.ones_like(z, dtype=torch.bool)
    ctx = StageContext()
    assert torch.allclose(make(cfg, "depth_scale", scale=1.02)(z, valid, ctx), z * 1.02)
    fb = cfg.focal_baseline
    d = fb / z
    z2 = disparity_to_depth(make(cfg, "disparity_offset", offset_px=0.01)(d, valid, ctx), fb)
    err = z - z2
    # The error grows like z^2 (first order: offset z^2 / fb).
    assert torch.allclose(err, 0.01 * z**2 / fb, rtol=0.05)


def test_lens_distortion_shift_is_odd_in_the_column_and_grows_with_radius(cfg):
    ext = make(cfg, "lens_distortion", k1=0.05)
    du = ext.shift_px(torch.zeros(1, 1, cfg.height_px, cfg.width_px))[0, 0]
    row = int(round(cfg.cy_px))
    du = du.detach()
    assert float(du[row, 0]) < 0 < float(du[row, -1])
    assert abs(float(du[row, 0] + du[row, -1])) < 0.05 * abs(float(du[row, -1]))
    x_n = (cfg.width_px - 1 - cfg.cx_px) / cfg.fx_px
    y_n = (row - cfg.cy_px) / cfg.fy_px
    assert float(du[row, -1]) == pytest.approx(x_n * cfg.fx_px * 0.05 * (x_n**2 + y_n**2), rel=1e-4)


def test_temporal_drift_scales_with_time_and_needs_it(cfg):
    ext = make(cfg, "temporal_drift", rate_per_min=0.01)
    z = torch.full((2, 1, 2, 2), 2.0)
    valid = torch.ones_like(z, dtype=torch.bool)
    out = ext(z, valid, StageContext(time_s=torch.tensor([0.0, 120.0])))
    assert torch.allclose(out[0], z[0]) and torch.allclose(out[1], z[1] * 1.02)
    assert torch.equal(ext(z, valid, StageContext()), z)


def test_pattern_blur_keeps_the_mean_and_lowers_the_contrast(cfg):
    img = (torch.rand(1, 1, 40, 40, generator=torch.Generator().manual_seed(0)) > 0.9).float()
    out = make(cfg, "pattern_blur", sigma_px=1.0)(img, None, StageContext())
    assert out.shape == img.shape
    assert float(out[..., 8:-8, 8:-8].detach().mean()) == pytest.approx(float(img[..., 8:-8, 8:-8].mean()), rel=0.05)
    assert float(out.detach().std()) < 0.6 * float(img.std())


def test_ambient_ir_lowers_the_contrast_by_one_plus_level(cfg):
    img = torch.rand(1, 1, 10, 10, generator=torch.Generator().manual_seed(1))
    out = make(cfg, "ambient_ir", level=1.5)(img, None, StageContext()).detach()
    assert float(out.std()) == pytest.approx(float(img.std()) / 2.5, rel=1e-5)


def test_ir_noise_has_landaus_moments_and_a_gradient_in_its_shape(cfg):
    ext = make(cfg, "ir_noise", read_sigma_counts=1e-6)
    img = torch.ones(1, 1, 200, 200)
    out = ext(img, None, StageContext(generator=torch.Generator().manual_seed(2)))
    k, theta = 4.54, 0.196
    assert float(out.detach().mean()) == pytest.approx(k * theta, rel=0.01)
    assert float(out.detach().std()) == pytest.approx(math.sqrt(k) * theta, rel=0.03)
    out.std().backward()
    assert ext.coords["speckle_shape"].grad is not None and float(ext.coords["speckle_shape"].grad) != 0.0


def test_quantization_prefit_finds_the_lattice_and_its_offset():
    gen = torch.Generator().manual_seed(3)
    k = torch.randint(20, 300, (2000,), generator=gen)
    d = k / 8.0 + 0.07
    fit = registry()["disparity_quantization"].prefit(d, torch.ones_like(d))
    assert fit["steps_per_px"] == 8 and fit["offset_px"] == pytest.approx(0.07, abs=1e-4)
    smooth = torch.rand(2000, generator=gen, dtype=torch.float64) * 30 + 2
    conc = registry()["disparity_quantization"].prefit(smooth, torch.ones_like(smooth))["concentration"]
    assert max(conc.values()) < 0.2


@pytest.mark.parametrize(
    "name", ["depth_scale", "disparity_offset", "lens_distortion", "temporal_drift", "depth_distortion_field"]
)
def test_after_matcher_extensions_pass_gradcheck(cfg, name):
    ext = make(cfg, name).double()
    x = torch.rand(1, 1, cfg.height_px, cfg.width_px, dtype=torch.float64) + 1.0
    valid = torch.ones_like(x, dtype=torch.bool)
    ctx = StageContext(time_s=torch.tensor([30.0], dtype=torch.float64))
    key = next(iter(ext.coords))
    start = torch.tensor(0.7, dtype=torch.float64, requires_grad=True)  # an effect of 0.7 coordinate units

    def f(c):
        return torch.func.functional_call(ext, {f"coords.{key}": c}, (x, valid, ctx))

    assert torch.autograd.gradcheck(f, (start,), eps=1e-6, atol=1e-6)
    assert float(torch.autograd.grad(f(start).sum(), start)[0]) != 0.0


def test_an_extended_sensor_round_trips_through_its_file_and_bad_blocks_are_refused(cfg, tmp_path):
    blocks = {"pattern_blur": {"sigma_px": 0.8}, "temporal_drift": {"rate_per_min": 0.002}}
    data = sensor_to_dict(cfg.replace(extensions={n: {**registry()[n].defaults, **b} for n, b in blocks.items()}))
    back = parse_sensor(data, "x.yaml")
    assert back.extensions["pattern_blur"]["sigma_px"] == 0.8
    pipe = DDSPipeline(back)
    assert set(pipe.extensions) == set(blocks)
    for block, field in (({"pattern_blur": {"sigma_px": -1.0}}, "extensions.pattern_blur.sigma_px"),
                         ({"ambient_ir": {"level": "high"}}, "extensions.ambient_ir.level"),
                         ({"ir_noise": {"speckle": 4.0}}, "extensions.ir_noise.speckle")):  # fmt: skip
        with pytest.raises(ConfigError, match=field):
            parse_sensor({**data, "extensions": block}, "bad.yaml")


def test_the_simulator_passes_time_to_a_drifting_sensor(cfg):
    """Simulator.render(time_s) (what `dds simulate` and the node call) reaches temporal_drift."""
    import numpy as np

    from dds_model.data.simulator import Simulator
    from tests.conftest import wall_scene

    drifting = cfg.replace(extensions={"temporal_drift": {"rate_per_min": 0.01}})
    z0 = Simulator(drifting, wall_scene(1.5), seed=0).render(np.eye(3), np.zeros(3), 0.0).depth_m
    z1 = Simulator(drifting, wall_scene(1.5), seed=0).render(np.eye(3), np.zeros(3), 60.0).depth_m
    ok = np.isfinite(z0) & np.isfinite(z1)
    assert ok.mean() > 0.5
    assert np.allclose(z1[ok], z0[ok] * 1.01, rtol=1e-5)


def _numpy_field(knots, h: int, w: int):
    """The bilinear upsampling of a (rows, cols) knot grid to (h, w), corner knots on corner pixels, in numpy."""
    import numpy as np

    rows, cols = knots.shape
    y = np.linspace(0, rows - 1, h)[:, None]
    x = np.linspace(0, cols - 1, w)[None, :]
    r0, c0 = np.minimum(np.floor(y).astype(int), rows - 2), np.minimum(np.floor(x).astype(int), cols - 2)
    fy, fx = y - r0, x - c0
    k = np.asarray(knots)
    return ((1 - fy) * (1 - fx) * k[r0, c0] + (1 - fy) * fx * k[r0, c0 + 1] + fy * (1 - fx) * k[r0 + 1, c0]
            + fy * fx * k[r0 + 1, c0 + 1])  # fmt: skip


def test_depth_distortion_field_is_a_bilinear_knot_field_and_is_fitted_back(cfg):
    """Against a field applied with numpy: the same depths, and Adam on the depth error recovers the knots."""
    import numpy as np

    from dds_model.sim.extensions.depth_distortion_field import GRID_COLS, GRID_ROWS, KNOTS

    rng = np.random.default_rng(4)
    knots = 1.0 + 0.02 * rng.normal(size=(GRID_ROWS, GRID_COLS))
    h, w = cfg.height_px, cfg.width_px
    z = torch.from_numpy(1.0 + 2.0 * rng.random((1, 1, h, w)))
    valid = torch.from_numpy(rng.random((1, 1, h, w)) > 0.1)
    want = np.where(valid.numpy(), z.numpy() * _numpy_field(knots, h, w), z.numpy())
    ext = make(cfg, "depth_distortion_field", **{k: float(v) for k, v in zip(KNOTS, knots.ravel(), strict=True)})
    got = ext.double()(z, valid, StageContext())
    assert torch.allclose(got, torch.from_numpy(want), rtol=1e-6, atol=0.0)  # knots held in float32 coordinates
    assert float(got.detach()[~valid].sub(z[~valid]).abs().max()) == 0.0
    fit = make(cfg, "depth_distortion_field").double()
    opt = torch.optim.Adam(fit.coords.values(), lr=0.1)
    target = torch.from_numpy(want)
    for _ in range(300):
        opt.zero_grad()
        loss = ((fit(z, valid, StageContext()) - target)[valid] ** 2).mean()
        loss.backward()
        opt.step()
    back = np.array([fit.block()[k] for k in KNOTS]).reshape(GRID_ROWS, GRID_COLS)
    assert np.abs(back - knots).max() < 1e-3, (back, knots)


def test_a_units_field_is_the_same_unit_in_a_band_of_rows_and_at_half_size(kinect):
    """unit_distortion's field (mean 0, std 1 over its square) seen by the sensor cropped to a band of rows (its
    principal point moved with it, as the diagnosis's bands are) is the full frame's rows; at half size it is the
    same pattern (one value per 2 x 2 block, to the sampling's offset) and its std in px halves; another seed is
    another unit."""
    from dds_model.config.rescale import scaled_sensor
    from dds_model.sim.extensions.unit_distortion import NORM_GRID, unit_field

    cfg = kinect.replace(extensions={"unit_distortion": {"unit_seed": 3, "sigma_px": 0.09, "length": 0.065}})
    full = unit_field(3, 0.065, cfg)
    assert abs(full.mean()) < 0.3 and 0.6 < full.std() < 1.4 and NORM_GRID == 64
    band = cfg.replace(height_px=48, cy_px=cfg.cy_px - 200)
    assert np.allclose(unit_field(3, 0.065, band), full[200:248], atol=1e-12)
    half = scaled_sensor(cfg, 2)
    assert half.extensions["unit_distortion"]["sigma_px"] == pytest.approx(0.045)
    small = unit_field(3, 0.065, half)
    block = full.reshape(240, 2, 320, 2).mean(axis=(1, 3))
    assert np.corrcoef(small.ravel(), block.ravel())[0, 1] > 0.99
    assert abs(np.corrcoef(unit_field(4, 0.065, cfg).ravel(), full.ravel())[0, 1]) < 0.5
    # In the pipeline: the disparity moves by sigma_px x the field where valid, before the lattice.
    ext = registry()["unit_distortion"]({**registry()["unit_distortion"].defaults, "unit_seed": 3}, cfg)
    d = torch.full((1, 1, 480, 640), 20.0, dtype=torch.float64)
    valid = torch.ones_like(d, dtype=torch.bool)
    valid[..., :10] = False
    out = ext(d, valid, StageContext())
    assert torch.allclose(out[0, 0, :, 10:], 20.0 + 0.09 * torch.from_numpy(full)[:, 10:], atol=1e-12)
    assert bool((out[..., :10] == 20.0).all())
    assert registry()["unit_distortion"].candidate is False and registry()["depth_scale"].candidate
