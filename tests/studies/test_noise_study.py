"""The noise study's parts, and the lattice test: with disparity_quantization at 1/8 px the simulated Kinect emits
the real Kinect's depth values."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
import torch
import yaml

from dds_model.base.conventions import depth_m_to_mm_u16
from dds_model.base.errors import ConfigError
from dds_model.config import load_sensor, parse_sensor, sensor_to_dict
from dds_model.sim.pipeline import DDSPipeline
from dds_model.sim.scene import MitsubaScene
from dds_model.studies.noise_measures import (
    khoshelham_sigma_m,
    kinect_lattice_mm,
    kinect_lattice_sensor,
    nguyen_sigma_m,
    robust_spread,
)
from tests.conftest import KINECT, KINECT_PAPER, LATTICE_FILE, ROOT, wall_scene


def test_published_models_known_values():
    assert nguyen_sigma_m(1.0) == pytest.approx(0.0012 + 0.0019 * 0.36)
    assert nguyen_sigma_m(2.0, math.radians(60)) == pytest.approx(
        0.0012 + 0.0019 * 1.6**2 + 0.0001 / math.sqrt(2) * (math.pi / 3) ** 2 / (math.pi / 6) ** 2
    )
    assert khoshelham_sigma_m(5.0) == pytest.approx(0.0356, abs=1e-4)  # "about 3.6 cm at 5 m"


def test_robust_spread_ignores_gross_mismatches_and_counts_them():
    rng = np.random.default_rng(0)
    err = rng.normal(0.0, 0.004, 20000)
    err[:500] = rng.uniform(0.2, 1.0, 500)  # 2.5 % mismatches
    s, share = robust_spread(err)
    assert s == pytest.approx(0.004, rel=0.03)
    assert share == pytest.approx(0.025, abs=0.002)


def test_formula_lattice_reproduces_the_real_kinects_levels():
    real = np.array(json.loads(LATTICE_FILE.read_text())["values_mm"])
    assert len(real) == 266
    assert np.isin(real, kinect_lattice_mm()).all()


def test_quantized_kinect_emits_values_on_the_real_lattice():
    # The paper's sensor with the extension on (the shipped preset has it on: tests/sim/test_kinect_preset.py).
    cfg = kinect_lattice_sensor(load_sensor(KINECT_PAPER))
    lattice = kinect_lattice_mm()
    pipe = DDSPipeline(cfg)
    for z in (1.0, 2.2, 3.4):
        with torch.no_grad():
            res = pipe(MitsubaScene(wall_scene(z, rpy=(0.0, 25.0, 0.0))), torch.eye(3), torch.zeros(3))
        mm = depth_m_to_mm_u16(res.depth[0, 0].numpy(), res.valid[0, 0].numpy())
        values = mm[mm > 0]
        assert values.size > 0.8 * mm.size
        assert np.isin(values, lattice).mean() >= 0.99
        # Without the extension the same wall's depths are not on the lattice (the test can fail).
    plain = DDSPipeline(load_sensor(KINECT_PAPER))
    with torch.no_grad():
        res = plain(MitsubaScene(wall_scene(2.2, rpy=(0.0, 25.0, 0.0))), torch.eye(3), torch.zeros(3))
    mm = depth_m_to_mm_u16(res.depth[0, 0].numpy(), res.valid[0, 0].numpy())
    assert np.isin(mm[mm > 0], lattice).mean() < 0.5


def test_quantization_passes_gradients_straight_through(kinect):
    from tests.conftest import small_kinect

    cfg = small_kinect(kinect, extensions={"disparity_quantization": {"steps_per_px": 8, "offset_px": 0.0,
                                                                      "depth_rounding": "none"}})  # fmt: skip
    pipe = DDSPipeline(cfg)
    res = pipe(MitsubaScene(wall_scene(1.5)), torch.eye(3), torch.zeros(3))
    d = res.disparity[res.valid]
    assert torch.allclose(d * 8, torch.round(d * 8), atol=1e-4)
    res.depth[res.valid].mean().backward()
    assert pipe.matcher.beta.grad is not None and pipe.matcher.beta.grad != 0


@pytest.mark.parametrize(
    ("block", "field", "message"),
    [
        ({"disparity_quantization": {"steps": 8}}, "extensions.disparity_quantization.steps", "unknown key"),
        ({"disparity_quantization": {"steps_per_px": 0}}, "extensions.disparity_quantization.steps_per_px", ">= 1"),
        (
            {"disparity_quantization": {"depth_rounding": "ceil"}},
            "extensions.disparity_quantization.depth_rounding",
            "must be one of",
        ),  # fmt: skip
        ({"lens_flare": {}}, "extensions.lens_flare", "unknown extension"),
    ],
)
def test_bad_extension_blocks_name_the_field(block, field, message):
    data = sensor_to_dict(load_sensor(KINECT))
    data["extensions"] = block
    with pytest.raises(ConfigError, match=message) as info:
        parse_sensor(data, "sensor.yaml")
    assert info.value.field == field


def test_noise_study_command_writes_its_tables_and_plot(tmp_path):
    data = yaml.safe_load(KINECT.read_text())
    data["image"] = {"width_px": 160, "height_px": 120}
    data["intrinsics"] = {"fx_px": 143.1, "fy_px": 143.1, "cx_px": 79.5, "cy_px": 59.5}
    data["pattern"]["focal_px"] = 115.0
    data["extensions"]["disparity_quantization"].update(steps_per_px=32, offset_px=0.11348 / 4)  # the same lattice
    sensor = tmp_path / "small.yaml"
    sensor.write_text(yaml.safe_dump(data))
    out = tmp_path / "study"
    r = subprocess.run([sys.executable, "-m", "dds_model.cli", "noise-study", "--sensor", str(sensor), "--out",
                        str(out), "--no-quantized"], capture_output=True, text=True, cwd=ROOT)  # fmt: skip
    assert r.returncode == 0, r.stderr
    for name in ("sigma_vs_distance.csv", "sigma_vs_tilt.csv", "sigma_vs_radius.csv", "sigma_vs_lateral.csv",
                 "noise_study.png"):  # fmt: skip
        assert (out / name).is_file(), name
    assert not (out / "sigma_vs_nyu_floor.csv").exists()  # the real frame is 640 x 480: compared at that size only
    summ = json.loads((out / "summary.json").read_text())["sensors"]["kinect_v1"]
    assert 0 < summ["distance_ratio_range"]["min"] <= summ["distance_ratio_range"]["max"]
    assert set(summ["tilt_ratio_to_nguyen"]) == {f"{z} m, {a} deg" for z in (1.5, 2.5) for a in range(0, 71, 10)}
    lines = (out / "sigma_vs_distance.csv").read_text().splitlines()
    assert lines[0].startswith("sensor,z_m,sigma_m") and len(lines) == 16


def test_robust_spread_of_quantised_errors_keeps_the_steps():
    # Most pixels on one level and a quarter one 3 mm step either side: the MAD is 0, the spread is not.
    err = np.concatenate([np.zeros(500), np.full(125, 0.003), np.full(125, -0.003), np.full(10, 0.5)])
    s, share = robust_spread(err, floor_m=0.01)
    assert s == pytest.approx(np.std(err[:750]))
    assert share == pytest.approx(10 / 760)


def test_summary_reports_the_floor_s_local_noise_ratio():
    """summary() on hand-made rows: the local ratio is the simulated over the real local spread, per band; the hole
    shares weighted by each band's pixels (the bare floor's by its own pixels)."""
    from dds_model.studies.noise_study import summary

    floor = [{"z_m": 2.375, "pixels": 100, "sigma_m": 0.010, "real_sigma_m": 0.016, "sigma_local_m": 0.0096,
              "real_sigma_local_m": 0.0094, "real_holes": 0.02, "holes": 0.03, "bare_pixels": 90,
              "real_floor_holes": 0.0, "floor_holes": 0.01},
             {"z_m": 2.625, "pixels": 300, "sigma_m": 0.012, "real_sigma_m": 0.016, "sigma_local_m": 0.0115,
              "real_sigma_local_m": 0.0107, "real_holes": 0.05, "holes": 0.05, "bare_pixels": 210,
              "real_floor_holes": 0.0, "floor_holes": 0.04}]  # fmt: skip
    res = {"distance": [{"z_m": 1.5, "sigma_m": 0.0035, "nguyen_m": 0.0035, "valid": 1.0}], "tilt": [],
           "lateral": [], "nyu_floor": floor}  # fmt: skip
    s = summary({"s": res})["s"]
    assert s["nyu_floor_local_ratio"] == pytest.approx({"2.375": 0.0096 / 0.0094, "2.625": 0.0115 / 0.0107})
    assert s["nyu_floor_ratio"]["2.375"] == pytest.approx(0.010 / 0.016)
    assert s["nyu_floor_holes"]["sim"] == pytest.approx((0.03 * 100 + 0.05 * 300) / 400)
    assert s["nyu_bare_floor_holes"] == pytest.approx({"real": 0.0, "sim": (0.01 * 90 + 0.04 * 210) / 300})
