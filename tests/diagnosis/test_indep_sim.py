"""The independent simulator (tests/diagnosis/indep_sim.py) against known answers, and its capture folders against
the project's reader. The simulator itself never imports dds_model; these tests do, to check compatibility."""

from __future__ import annotations

import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from tests.diagnosis import indep_sim as sim
from tests.diagnosis.indep import optics
from tests.diagnosis.indep.device import Device, knot_field
from tests.diagnosis.indep.geometry import Room, camera_path, wall_scene

PAPER, KINECT = "kinect_v1_paper", "kinect_v1"
FRAMES = 3


def run(effect=None, preset=PAPER, scale=2, frames=FRAMES, seed=1, scene="room_a") -> dict:
    return sim.simulate(effect, preset=preset, scene=scene, frames=frames, scale=scale, seed=seed)


@pytest.fixture(scope="module")
def none():
    return run()


def stacked(s: dict, key: str = "depth_mm") -> np.ndarray:
    return np.stack([f[key] for f in s["frames"]]).astype(np.float64)


def fb_mm(s: dict) -> float:
    return s["sensor"]["intrinsics"]["fx_px"] * s["sensor"]["baseline_m"] * 1000.0


def both(a: dict, b: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    za, zb = stacked(a), stacked(b)
    ok = (za > 0) & (zb > 0)
    return za, zb, ok


def wall(z_m: float, scale: int, effects: dict | None = None, preset=PAPER, seed=0) -> tuple[dict, Device]:
    dev = Device(sim.nominal_sensor(preset, scale), effects or {})
    return dev.frame(Room(wall_scene(z_m)), np.eye(3), np.zeros(3), 0.0, np.random.default_rng(seed)), dev


@pytest.mark.parametrize("scale", [1, 2])
def test_fronto_wall_gives_its_depth(scale):
    z = 1.8
    f, dev = wall(z, scale)
    d = f["depth_mm"].astype(float)
    ok = d > 0
    assert ok.mean() > 0.9
    assert abs(np.median(d[ok]) - z * 1000) < 0.002 * z * 1000
    # Disparity noise of a 9 x 9 block: 0.03 .. 0.15 px at either size (Nguyen's Kinect: ~0.1 px at VGA).
    spread_px = 1.4826 * np.median(np.abs(d[ok] - np.median(d[ok]))) * dev.fb / (z * 1000) ** 2 * 1000
    assert 0.02 < spread_px < 0.15
    assert np.all(f["lit"][f["z_true"] > 0])


def test_capture_folder_reads_with_the_project_reader(tmp_path):
    from dds_model.config import load_scene, load_sensor
    from dds_model.config.rescale import scaled_sensor
    from dds_model.data.io import read_capture

    folder = sim.make_capture(tmp_path / "cap", preset=KINECT, scene="room_b", frames=2, scale=2)
    cap = read_capture(folder)
    want = scaled_sensor(load_sensor(sim.PRESETS / "kinect_v1.yaml"), 2, scale_lattice=True)
    assert (cap.sensor.width_px, cap.sensor.height_px) == (320, 240)
    for field in ("fx_px", "fy_px", "cx_px", "cy_px", "baseline_m", "z_min_m", "z_max_m"):
        assert getattr(cap.sensor, field) == pytest.approx(getattr(want, field)), field
    assert cap.sensor.pattern.focal_px == pytest.approx(want.pattern.focal_px)
    assert cap.sensor.extensions == want.extensions
    assert [o.name for o in load_scene(folder / "scene.yaml").objects] == ["wall", "floor", "pillar", "crate", "cube"]
    assert [f.stamp_ns for f in cap.frames] == [0, sim.FRAME_PERIOD_NS]
    for rec, (rot, t) in zip(cap.frames, camera_path(2), strict=True):
        np.testing.assert_allclose(rec.rotation, rot, atol=1e-7)
        np.testing.assert_allclose(rec.translation, t, atol=1e-8)
    depth = cap.depth_mm(1)
    assert depth.dtype == np.uint16 and (depth > 0).mean() > 0.7


def test_full_size_sensor_file_is_the_preset(tmp_path):
    from dds_model.config import load_sensor

    folder = sim.make_capture(tmp_path / "cap", preset=sim.PRESETS / "kinect_v1_paper.yaml", frames=1, scale=1)
    assert yaml.safe_load((folder / "sensor.yaml").read_text()) == yaml.safe_load(
        (sim.PRESETS / "kinect_v1_paper.yaml").read_text()
    )
    assert load_sensor(folder / "sensor.yaml").width_px == 640


def test_refuses_a_used_folder_and_unknown_effects(tmp_path):
    used = tmp_path / "used"
    used.mkdir()
    (used / "x").write_text("keep")
    with pytest.raises(FileExistsError, match="used"):
        sim.make_capture(used, preset=PAPER, frames=1, scale=2)
    assert sorted(p.name for p in used.iterdir()) == ["x"]
    with pytest.raises(ValueError, match="unknown effect"):
        run({"no_such": {}})
    with pytest.raises(ValueError, match="missing"):
        run({"depth_scale": {}})
    assert list(tmp_path.iterdir()) == [used]


def test_same_seed_same_capture_other_seed_other_noise():
    a, b, c = run(frames=1, seed=4), run(frames=1, seed=4), run(frames=1, seed=5)
    np.testing.assert_array_equal(stacked(a), stacked(b))
    assert (stacked(a) != stacked(c)).mean() > 0.2


def test_pattern_is_random_dots_at_about_ten_percent_fill():
    img, _, _ = optics.pattern(320, 240, 60.0)
    cam = img[:: optics.OVERSAMPLE, :: optics.OVERSAMPLE]
    assert 0.07 < (cam > 0.5).mean() < 0.14
    # Not tiled: no shift of up to half the pattern correlates the pattern with itself.
    x = cam - cam.mean()
    for sx in (64, 128, 200):
        assert abs(float((x[:, sx:] * x[:, :-sx]).mean() / x.var())) < 0.05


def test_depth_scale_multiplies_depth(none):
    za, zb, ok = both(run("depth_scale"), none)
    assert np.median(za[ok] / zb[ok]) == pytest.approx(1.02, abs=5e-4)


def test_temporal_drift_grows_with_time(none):
    za, zb, ok = both(run("temporal_drift"), none)
    for i in range(FRAMES):
        want = 1 + 0.015 * i * 20 / 60
        assert np.median(za[i][ok[i]] / zb[i][ok[i]]) == pytest.approx(want, abs=5e-4)


def test_disparity_offset_adds_to_disparity(none):
    s = run("disparity_offset")
    za, zb, ok = both(s, none)
    shift = np.median(fb_mm(s) / za[ok] - fb_mm(s) / zb[ok])
    assert shift == pytest.approx(0.25, abs=0.02)  # 0.5 px at full size; depth smaller, by ~ offset z^2 / (f b)


def test_quantization_puts_depth_on_the_lattice(none):
    s = run("disparity_quantization")
    n, off = 16, 0.025  # 1/8 px, offset 0.05 px at full size
    za, zb, _ = both(s, none)

    def on_lattice(z):
        z = z[z > 0]
        phase = (fb_mm(s) / z - off) * n
        tol = fb_mm(s) / z**2 * 0.5 * n + 1e-6  # the whole-mm rounding of depth
        return np.mean(np.abs(phase - np.rint(phase)) <= tol)

    assert on_lattice(za) > 0.99
    assert on_lattice(zb) < 0.6


def test_kinect_preset_floors_on_its_lattice():
    s = run(preset=KINECT, frames=1)
    q = s["sensor"]["extensions"]["disparity_quantization"]
    z = stacked(s)[0]
    z = z[z > 0]
    k = np.arange(0, 2000)
    levels = np.floor(fb_mm(s) / (q["offset_px"] + k / q["steps_per_px"])[1:])
    assert np.isin(z, levels).mean() > 0.999


def test_lens_distortion_moves_disparity_by_the_radial_shift():
    k1 = -0.015
    plain, dev = wall(1.5, 2, seed=3)
    bent, _ = wall(1.5, 2, {"lens_distortion": {"k1": k1, "k2": 0.0}}, seed=3)
    ok = (plain["depth_mm"] > 0) & (bent["depth_mm"] > 0)
    d = dev.fb * 1000 / np.where(ok, bent["depth_mm"], 1.0) - dev.fb * 1000 / np.where(ok, plain["depth_mm"], 1.0)
    h, w = ok.shape
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    x, y = (u - dev.intr["cx"]) / dev.intr["fx"], (v - dev.intr["cy"]) / dev.intr["fy"]
    du = dev.intr["fx"] * x * k1 * (x * x + y * y)  # the registry's du (distorted pixel coordinates)
    sel = ok & (np.abs(du) > 0.3)
    slope = float(np.sum(d[sel] * du[sel]) / np.sum(du[sel] ** 2))
    # Physics with the emitter at +x: d' = d + du (the registry's d - du has the other sign; expected_fit says so).
    assert slope == pytest.approx(1.0, abs=0.15)
    assert sim.expected_fit("lens_distortion", {"k1": k1, "k2": 0.0}, 2) == {"k1": -k1, "k2": -0.0}


def test_ir_noise_and_ambient_and_blur_act_on_the_image(none):
    ir0 = stacked(none, "ir")
    z0 = stacked(none)
    lit = stacked(none, "z_true") > 0
    spread = {}
    for effect in ("ir_noise", "ambient_ir", "pattern_blur"):
        s = run(effect)
        ir = stacked(s, "ir")
        spread[effect] = float(ir[lit].std() / ir0[lit].std())
        assert (stacked(s) > 0).mean() <= (z0 > 0).mean() + 0.005, effect  # never more depth than nominal
        if effect == "pattern_blur":
            lap = lambda a: np.diff(a, 2, axis=-1)[lit[..., 1:-1]].std()  # noqa: E731
            assert lap(ir) / lap(ir0) < 0.8
    assert spread["ambient_ir"] == pytest.approx(1 / 2, abs=0.1)  # level 1: the pattern's contrast halves
    assert spread["ir_noise"] > 1.1  # speckle Gamma(4.54) on a sensor without


def test_distortion_field_and_column_ripple_follow_their_maps(none):
    h, w = none["frames"][0]["depth_mm"].shape
    field = knot_field(sim.HIDDEN["depth_distortion_field"], h, w)
    za, zb, ok = both(run("depth_distortion_field"), none)
    ratio = np.where(ok, za / np.where(ok, zb, 1.0), np.nan)
    assert np.nanmedian(np.abs(ratio - field[None])) < 3e-4
    assert field[0, 0] == sim.HIDDEN["depth_distortion_field"]["m_0_0"]
    assert field[-1, -1] == sim.HIDDEN["depth_distortion_field"]["m_2_3"]
    za, zb, ok = both(run("column_ripple"), none)
    ripple = 1 + 0.01 * np.sin(2 * np.pi * np.arange(w) / (640 / 3 / 2))
    ratio = np.where(ok, za / np.where(ok, zb, 1.0), np.nan)
    assert np.nanmedian(np.abs(ratio - ripple[None, None])) < 3e-4


@pytest.mark.parametrize("effect", list(sim.OUTSIDE))
def test_outside_effects_correlate_with_their_factor(effect):
    from dds_model.diagnosis.structure import FACTORS, curve

    params, factor = sim.OUTSIDE[effect]
    assert factor in FACTORS
    s = run(effect, frames=4)
    sensor = s["sensor"]["intrinsics"]
    z, zt = stacked(s) / 1000, stacked(s, "z_true")
    n, h, w = z.shape
    v, u = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    x, y = (u - sensor["cx_px"]) / sensor["fx_px"], (v - sensor["cy_px"]) / sensor["fy_px"]
    maps = {"depth_m": zt, "radius": np.hypot(x, y), "incidence_deg": stacked(s, "incidence_deg"), "row": v,
            "column": u, "time_s": np.array(s["stamps_ns"], float)[:, None, None] * 1e-9}  # fmt: skip
    r = np.where(z > 0, z - zt, np.nan)
    r2 = {k: curve(np.broadcast_to(m, r.shape).astype(float), r)["r2"] for k, m in maps.items()}
    assert max(r2, key=r2.get) == factor, r2


def test_the_simulator_imports_no_project_code():
    project = ("dds_model", "export", "dds_node")
    imp = "import sys, tests.diagnosis.indep_sim; "
    code = imp + f"print(sorted(m for m in sys.modules if m.split('.')[0] in {project}))"
    root = Path(__file__).resolve().parents[2]
    out = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
    for path in [root / "tests/diagnosis/indep_sim.py", *(root / "tests/diagnosis/indep").glob("*.py")]:
        project = r"^\s*(from|import)\s+(dds_model|dds_export|export|dds_node)\b"
        assert not re.search(project, path.read_text(), re.M), path
    assert math.isclose(sim.at_scale("pattern_blur", {"sigma_px": 1.0}, 2)["sigma_px"], 0.5)
