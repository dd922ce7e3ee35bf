"""The parameter table and the sensor schema (dds_model.config): names round-trip, the pipeline writes itself back
into the sensor it was built from, the fitting coordinates invert, and the schema's save / load and key table cover
every key."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys

import pytest
import torch

from dds_model.config import load_sensor, parse_sensor, save_sensor, sensor_key_table, sensor_to_dict
from dds_model.config.coordinates import COORDINATES, from_coordinate, slope, to_coordinate
from dds_model.config.extensions import EXTENSIONS
from dds_model.config.parameters import PARAMETERS, TRAIN_PARAMETERS, by_file_key, by_module, with_values
from dds_model.sim.extensions import registry
from dds_model.sim.pipeline import DDSPipeline
from dds_model.train.fitting import PARAMS, FitParams, fitted_sensor
from tests.conftest import ROOT, small_kinect

PRESETS = sorted((ROOT / "configs" / "sensors").glob("*.yaml"))


def every_extension(sensor):
    """``sensor`` with every extension enabled at non-default values of its fitted parameters."""
    blocks = {}
    for name, cls in registry().items():
        block = dict(cls.defaults)
        for key in cls.fittable:
            block[key] = block[key] * 1.5 if block[key] else 0.01
        blocks[name] = block
    return sensor.replace(extensions=blocks)


@pytest.fixture(scope="module")
def small():
    return small_kinect(load_sensor(ROOT / "configs" / "sensors" / "kinect_v1_paper.yaml"), 8)


def test_every_name_round_trips_file_key_to_module_path_and_back():
    for name, row in PARAMETERS.items():
        assert by_module(row.module[0]).name == name
        if row.file_key is not None:
            assert by_file_key(row.file_key).module == row.module
    assert (
        set(PARAMS) == set(TRAIN_PARAMETERS) == {"xi", "eta_c", "beta", "mu_n", "sigma_n", "sigma_m", "pattern", "conv"}
    )
    assert PARAMETERS["xi"].file_key == "xi_m" and PARAMETERS["xi"].module == ("capture.xi",)


def test_every_module_path_is_a_pipeline_parameter(small):
    for kind in ("normal", "conv"):
        sensor = every_extension(small.replace(postprocess=small.postprocess.__class__(kind=kind, sigma_m=0.001)))
        named = dict(DDSPipeline(sensor).named_parameters())
        for row in PARAMETERS.values():
            if row.needs_postprocess in (None, kind):
                assert set(row.module) <= set(named), row.name


def test_the_extension_classes_take_their_declarations_from_the_table():
    assert list(registry()) == list(EXTENSIONS)
    for name, cls in registry().items():
        schema = EXTENSIONS[name]
        assert cls.defaults == schema.defaults
        assert cls.fittable == {p.key: p.fit for p in schema.params if p.fit is not None}
        assert cls.positive == tuple(p.key for p in schema.params if p.positive)


@pytest.mark.parametrize("path", PRESETS, ids=[p.stem for p in PRESETS])
def test_a_pipeline_writes_back_the_sensor_it_was_built_from(path):
    sensor = load_sensor(path)
    assert DDSPipeline(sensor).to_sensor() == sensor


def test_to_sensor_with_every_extension_and_after_a_change(small):
    sensor = every_extension(small)
    pipe = DDSPipeline(sensor)
    assert pipe.to_sensor() == sensor
    with torch.no_grad():
        pipe.capture.xi.fill_(0.0125)
        pipe.extensions["pattern_blur"].coords["sigma_px"].fill_(math.log(0.9))
        pipe.extensions["depth_scale"].coords["scale"].fill_(101.0)
    back = pipe.to_sensor()
    assert back.xi_m == pytest.approx(0.0125) and back.extensions["pattern_blur"]["sigma_px"] == pytest.approx(0.9)
    assert back.extensions["depth_scale"]["scale"] == pytest.approx(1.01)
    assert back.replace(xi_m=sensor.xi_m, extensions=sensor.extensions) == sensor
    assert back.extensions["ir_noise"] == sensor.extensions["ir_noise"]
    # The write-back of a pipeline rebuilt from its written-back sensor is that sensor again.
    assert DDSPipeline(back).to_sensor() == back


def test_fitted_sensor_is_what_the_pipeline_writes_back(small):
    pipe = DDSPipeline(small)
    fp = FitParams(pipe, ["xi", "beta", "mu_n"])
    with torch.no_grad():
        for c in fp.coordinates():
            c += 0.3
    fp.push()
    assert fitted_sensor(small, fp.scalar_values()) == pipe.to_sensor()


@pytest.mark.parametrize("kind", COORDINATES)
def test_the_coordinate_transform_inverts_and_its_slope_is_the_derivative(kind):
    for value in (0.005, 1.5e6, 15.0):
        c = to_coordinate(kind, 0.01, value)
        assert from_coordinate(kind, 0.01, c) == pytest.approx(value, rel=1e-12)
    x = torch.tensor([0.005, 2.0, 1.5e6], dtype=torch.float64)
    c = to_coordinate(kind, 0.01, x).requires_grad_(True)
    y = from_coordinate(kind, 0.01, c)
    assert torch.allclose(y, x, rtol=1e-12)
    (grad,) = torch.autograd.grad(y.sum(), c)
    assert torch.allclose(grad, torch.as_tensor(slope(kind, 0.01, x), dtype=torch.float64).expand_as(grad))


@pytest.mark.parametrize("path", PRESETS, ids=[p.stem for p in PRESETS])
def test_every_preset_round_trips_through_the_schema(path, tmp_path):
    sensor = load_sensor(path)
    save_sensor(sensor, tmp_path / "s.yaml")
    assert load_sensor(tmp_path / "s.yaml").replace(source="") == sensor.replace(source="")
    assert parse_sensor(sensor_to_dict(sensor), path) == sensor


def test_with_values_writes_by_file_key_and_refuses_a_key_the_sensor_has_not(small):
    out = with_values(small, {"noise.sigma_n": 0.02, "xi_m": 0.001})
    assert (out.noise.sigma_n, out.xi_m, out.noise.mu_n) == (0.02, 0.001, small.noise.mu_n)
    with pytest.raises(KeyError):
        with_values(small, {"extensions.pattern_blur.sigma_px": 1.0})  # the extension is not enabled


def flat_keys(mapping, prefix=""):
    out = set()
    for key, value in mapping.items():
        if isinstance(value, dict):
            out |= flat_keys(value, f"{prefix}{key}.")
        else:
            out.add(f"{prefix}{key}")
    return out


def test_the_key_table_lists_every_key(small):
    rows = sensor_key_table()
    assert rows[0] == "| key | default | unit | meaning |"
    listed = [row.split("|")[1].strip().strip("`") for row in rows[2:]]
    assert len(listed) == len(set(listed))
    sensor = every_extension(small).replace(
        pattern=small.pattern.__class__(min_gap_cells=1),  # written only if > 0
        matching=dataclasses.replace(
            small.matching, slope_window_px=15, slanted_rematch=True, zbuffer_local_px=3.0
        ),  # written if on
    )
    written = flat_keys(sensor_to_dict(sensor))  # a generated pattern: no pattern.path
    assert written | {"pattern.path"} == set(listed)
    assert all(len(row.split("|")) == 6 and row.split("|")[4].strip() for row in rows[2:])  # every key has a meaning


def test_loading_a_sensor_file_does_not_import_torch():
    code = (
        "import sys; from dds_model.config import load_sensor; "
        f"load_sensor({str(ROOT / 'configs' / 'sensors' / 'kinect_v1.yaml')!r}); print('torch' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.strip() == "False"
