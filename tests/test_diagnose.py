"""``dds diagnose``: hidden effects are found, nothing hidden gives "none", an effect outside the registry gives
"unexplained", two effects are ranked, the real frame is diagnosed, bad input is refused.

Every test makes measured data with the project's own simulator and an effect at a magnitude drawn from a seeded
range, writes the NOMINAL sensor into the capture folder (what the data's owner believes), and gives the diagnosis
only that folder. The diagnosis never sees the generator's sensor, seed or effect.
"""

from __future__ import annotations

import importlib.util
import json
import math
import shutil

import numpy as np
import pytest

from dds_model.cli import main
from dds_model.config import load_sensor, parse_scene, save_sensor
from dds_model.diagnose import diagnose
from dds_model.errors import ConfigError
from dds_model.extensions import registry
from dds_model.io import read_png_u16, write_png_u16
from dds_model.simulate import simulate_capture
from tests.conftest import KINECT, ROOT, SHARED_DATA, small_kinect

FRAMES = 4
FRAME_PERIOD_NS = 20_000_000_000  # 20 s between frames: a warm-up recording, so a drift shows
# Magnitude ranges the hidden effects are drawn from (160 x 120 sensor: 1 px here is 4 px of the full Kinect).
HIDDEN = {
    "depth_scale": {"scale": (1.015, 1.03)},
    "disparity_offset": {"offset_px": (0.1, 0.2)},
    "lens_distortion": {"k1": (0.01, 0.02)},
    "disparity_quantization": {"steps_per_px": (32, 32), "offset_px": (0.0, 0.02)},
    "ir_noise": {"speckle_shape": (3.5, 5.5), "read_sigma_counts": (8.0, 12.0)},
    "pattern_blur": {"sigma_px": (0.8, 1.2)},
    "ambient_ir": {"level": (0.8, 1.5)},
    "temporal_drift": {"rate_per_min": (0.008, 0.015)},
}
RELATIVE_TOLERANCE = 0.2  # fitted effect vs hidden effect (for a scale: of scale - 1)
NO_EFFECT = {"depth_scale": {"scale": 1.0}}  # the parameter values at which each effect vanishes


def nominal():
    return small_kinect(load_sensor(KINECT), 4)


def scene():
    return parse_scene(
        {"objects": [
            {"name": "wall", "primitive": "plane", "size": [8.0, 6.0], "pose": {"translation": [0.0, 0.0, 2.3]},
             "material": {"reflectance": 0.8}},
            {"name": "floor", "primitive": "plane", "size": [8.0, 8.0],
             "pose": {"translation": [0.0, 0.35, 1.5], "rotation_rpy_deg": [90.0, 0.0, 0.0]},
             "material": {"reflectance": 0.6}},
            {"name": "box", "primitive": "box", "size": [0.4, 0.4, 0.4],
             "pose": {"translation": [-0.35, 0.15, 0.95], "rotation_rpy_deg": [0.0, 20.0, 0.0]},
             "material": {"reflectance": 0.7}},
            {"name": "ball", "primitive": "sphere", "size": [0.25], "pose": {"translation": [0.4, 0.1, 1.5]},
             "material": {"reflectance": 0.9}},
        ]},
        "diagnose-scene",
    )  # fmt: skip


def poses():
    out = []
    for i in range(FRAMES):
        yaw = math.radians(-6 + 4 * i)
        c, s = math.cos(yaw), math.sin(yaw)
        out.append((np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]), np.array([0.05 * (i - 1.5), 0.0, -0.1 * (i % 2)])))
    return out


def draw(effect: str) -> dict:
    """The hidden effect's parameters, drawn from HIDDEN's ranges with a seed of the effect's name."""
    rng = np.random.default_rng(sum(map(ord, effect)))
    out = {}
    for k, (lo, hi) in HIDDEN[effect].items():
        out[k] = int(lo) if isinstance(lo, int) else float(rng.uniform(lo, hi))
    return out


def make_measured(folder, effects: dict, seed: int = 123):
    """A capture folder measured by a sensor with ``effects``; its sensor.yaml is the nominal sensor."""
    cfg = nominal()
    blocks = {n: {**registry()[n].defaults, **p} for n, p in effects.items()}
    simulate_capture(cfg.replace(extensions=blocks), scene(), folder, poses=poses(), seed=seed,
                     stamps_ns=[i * FRAME_PERIOD_NS for i in range(FRAMES)])  # fmt: skip
    save_sensor(cfg, folder / "sensor.yaml")
    return folder


def effect_size(effect: str, params: dict) -> float:
    """The one number tested within RELATIVE_TOLERANCE: how strong the effect is."""
    key = next(iter(HIDDEN[effect]))
    if effect == "disparity_quantization":
        key = "steps_per_px"
    value = params[key]
    return value - 1.0 if effect == "depth_scale" else value


@pytest.mark.parametrize("effect", list(HIDDEN))
def test_a_hidden_effect_is_found_fitted_and_halves_the_heldout_score(tmp_path, effect):
    assert set(HIDDEN) == set(registry()), "every registered extension has a hidden-effect test"
    hidden = draw(effect)
    result = diagnose(make_measured(tmp_path / "data", {effect: hidden}), tmp_path / "report")
    assert result["cause"] == effect, (hidden, result["candidates"][:3])
    got, want = effect_size(effect, result["parameters"]), effect_size(effect, hidden)
    assert abs(got - want) <= RELATIVE_TOLERANCE * abs(want), (got, want, result["parameters"])
    # The score above its floor at least halves (the floor: D of the model against itself, see discrepancy).
    assert result["gain"] >= 0.5, (result["gain"], result["heldout_score_mm"])
    rm = result["heldout_rmse_mm"]
    if registry()[effect].stage != "ir" and effect != "disparity_quantization":
        assert rm["after"] < rm["before"], rm  # a deterministic error: the pixel-wise RMSE falls too
    for name in ("diagnosis.json", "sensor_extended.yaml", "report.md", "residual_maps.png", "error_curves.png"):
        assert (tmp_path / "report" / name).is_file()
    extended = load_sensor(tmp_path / "report" / "sensor_extended.yaml")
    assert effect in extended.extensions
    assert json.loads((tmp_path / "report" / "diagnosis.json").read_text())["cause"] == effect


def test_nothing_hidden_gives_none(tmp_path):
    result = diagnose(make_measured(tmp_path / "data", {}), tmp_path / "report")
    assert result["cause"] == "none", result["heldout_rmse_mm"]
    assert not load_sensor(tmp_path / "report" / "sensor_extended.yaml").extensions


def test_an_effect_outside_the_registry_is_unexplained_and_its_factor_named(tmp_path):
    """A periodic ripple of depth across the image columns (no extension models it)."""
    data = make_measured(tmp_path / "data", {})
    for png in sorted((data / "depth").glob("*.png")):
        z = read_png_u16(png, png, "depth").astype(np.float64)
        cols = np.arange(z.shape[1])
        ripple = 1.0 + 0.02 * np.sin(2 * np.pi * cols / 20.0)
        write_png_u16(png, np.where(z > 0, np.round(z * ripple[None]), 0).astype(np.uint16))
    result = diagnose(data, tmp_path / "report")
    assert result["cause"] == "unexplained", result["candidates"][:3]
    assert result["correlates_with"] == "column", result["structure"]["correlations"]
    assert "column" in (tmp_path / "report" / "report.md").read_text()


def test_two_effects_the_larger_first_the_other_as_next_gain(tmp_path):
    effects = {"depth_scale": {"scale": 1.03}, "temporal_drift": {"rate_per_min": 0.01}}
    result = diagnose(make_measured(tmp_path / "data", effects), tmp_path / "report")
    assert result["cause"] == "depth_scale", result["candidates"][:3]
    assert result["next"] is not None and result["next"]["effect"] == "temporal_drift", result["next_candidates"][:3]
    assert set(load_sensor(tmp_path / "report" / "sensor_extended.yaml").extensions) == set(effects)


def _real_script():
    spec = importlib.util.spec_from_file_location("real_kinect_diagnose", ROOT / "scripts" / "real_kinect_diagnose.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_real_kinect_frame_is_diagnosed_as_its_disparity_lattice(tmp_path):
    """The real NYU Kinect frame's floor at half size: the device's 1/8 px lattice (1/16 px of the half-size image)."""
    assert (SHARED_DATA / "real_kinect_frames" / "NYU_depth.pgm").is_file()
    cap = _real_script().make_floor_capture(tmp_path / "real", scale=2)
    result = diagnose(cap, tmp_path / "report")
    assert result["structure"]["distinct_values"]["lattice"]["steps_per_px"] == 16
    assert result["cause"] == "disparity_quantization", result["candidates"][:3]
    assert result["parameters"]["steps_per_px"] == 16
    assert result["split"].startswith("checkerboard")


def test_bad_input_is_refused_with_one_line_and_nothing_written(tmp_path, capsys):
    data = make_measured(tmp_path / "data", {})
    bad = tmp_path / "missing"
    shutil.copytree(data, bad)
    (bad / "depth" / "000002.png").unlink()
    with pytest.raises(ConfigError, match="frames.csv.*line 4.depth"):
        diagnose(bad, tmp_path / "r1")
    wrong = tmp_path / "wrong.yaml"
    save_sensor(small_kinect(load_sensor(KINECT), 2), wrong)
    with pytest.raises(ConfigError, match="wrong.yaml.*image"):
        diagnose(data, tmp_path / "r2", sensor_path=wrong)
    empty = tmp_path / "empty"
    shutil.copytree(data, empty)
    for png in (empty / "depth").glob("*.png"):
        write_png_u16(png, np.zeros((120, 160), np.uint16))
    with pytest.raises(ConfigError, match="every pixel invalid"):
        diagnose(empty, tmp_path / "r3")
    assert main(["diagnose", str(empty), "--out", str(tmp_path / "r4")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "frames.csv" in err
    assert not any(p.name.startswith(("r1", "r2", "r3", "r4", ".r")) for p in tmp_path.iterdir())
