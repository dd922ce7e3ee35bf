"""``dds realism``: the two-sample score on depth frames made here with numpy, and on the simulator's captures.

The generator: planes and a box in front of a pinhole camera (inverse depth affine in the pixel coordinates, as a
3D plane's is), a structured-light sensor's disparity noise and holes. Two sets of the same sensor over other
scenes must score about 0.5; a sensor with twice the noise, or three times the holes, must be told apart.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from dds_model.cli import main
from dds_model.config import load_scene, load_sensor
from dds_model.config.rescale import scaled_sensor
from dds_model.data.simulator import simulate_capture
from dds_model.studies.realism import RealismOptions, realism
from tests.conftest import KINECT_PAPER, ROOT

H, W = 120, 160
FB_PX_M = 43.2  # f b of a Kinect-like sensor, px m


def scene_inverse_depth(rng: np.random.Generator, near_m: float, far_m: float) -> np.ndarray:
    """(H, W) 1 / z of a tilted plane and a box in front of it."""
    v, u = np.mgrid[:H, :W].astype(np.float64)
    q0 = 1.0 / rng.uniform(near_m, far_m)
    q = q0 + rng.uniform(-1, 1) * 0.3 * q0 / W * (u - W / 2) + rng.uniform(-1, 1) * 0.3 * q0 / H * (v - H / 2)
    y0, x0 = rng.integers(0, H - 40), rng.integers(0, W - 50)
    box = (v >= y0) & (v < y0 + rng.integers(25, 40)) & (u >= x0) & (u < x0 + rng.integers(30, 50))
    q_box = 1.0 / max(1.0 / q0 - rng.uniform(0.3, 0.8), 0.4)
    return np.where(box, q_box + 0.1 * q_box / W * (u - x0), q)


def sensor(q: np.ndarray, rng: np.random.Generator, sigma_px: float, holes: float) -> np.ndarray:
    """uint16 mm depth of inverse depth ``q``: disparity f b q plus N(0, sigma_px), holes at random and at the
    depth edges."""
    d = FB_PX_M * q + sigma_px * rng.standard_normal(q.shape)
    z_mm = np.rint(FB_PX_M / d * 1000.0)
    edge = np.abs(np.diff(q, axis=1, prepend=q[:, :1])) > 0.05
    drop = (rng.random(q.shape) < holes) | cv2.dilate(edge.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    return np.where(drop, 0, z_mm).astype(np.uint16)


def write_set(folder: Path, seed: int, frames: int, sigma_px: float = 0.08, holes: float = 0.04,
              near_m: float = 0.8, far_m: float = 3.0) -> Path:  # fmt: skip
    rng = np.random.default_rng(seed)
    (folder / "depth").mkdir(parents=True)
    for i in range(frames):
        img = sensor(scene_inverse_depth(rng, near_m, far_m), rng, sigma_px, holes)
        assert cv2.imwrite(str(folder / "depth" / f"{i:06d}.png"), img)
    return folder


def score(tmp_path: Path, real: Path, sim: Path, name: str = "out") -> dict:
    return realism(RealismOptions(real=real, sim=sim, out=tmp_path / name))


def test_two_sets_of_one_sensor_over_other_scenes_score_about_half(tmp_path):
    """The score sees the sensor, not the scenes: two sets of other planes and boxes (other depths, tilts and
    positions), the same sensor. (Sets of other depth ranges differ in what the sensor does there: its edge holes
    follow the disparity step, and the PNG's whole millimetres are a lattice in inverse depth 16 times coarser at
    1 m than at 4 m, so near rooms against far rooms scored 0.63.)"""
    a = write_set(tmp_path / "a", seed=1, frames=24)
    b = write_set(tmp_path / "b", seed=2, frames=24)
    result = score(tmp_path, a, b)
    assert abs(result["accuracy"] - 0.5) <= 0.05, result
    assert result["patches"]["test"] >= 1000, result["patches"]
    out = tmp_path / "out"
    assert sorted(p.name for p in out.iterdir()) == ["patches.png", "realism.json", "report.md"]


@pytest.mark.parametrize(("change", "kwargs"), [("noise x2", {"sigma_px": 0.16}), ("holes x3", {"holes": 0.12})])
def test_a_noisier_sensor_or_one_with_more_holes_is_told_apart(tmp_path, change, kwargs):
    real = write_set(tmp_path / "real", seed=3, frames=24, **kwargs)
    sim = write_set(tmp_path / "sim", seed=4, frames=24)
    result = score(tmp_path, real, sim)
    assert result["accuracy"] >= 0.75, (change, result)
    assert result["interval"][0] > 0.55, result
    stats = result["statistics"]
    if "sigma_px" in kwargs:
        sim_bands = {tuple(b["band_m"]): b for b in stats["sim"]["bands"] if b["patches"] >= 20}
        noise = [(r["local_noise_mm"], sim_bands[tuple(r["band_m"])]["local_noise_mm"]) for r in stats["real"]["bands"]
                 if r["patches"] >= 20 and tuple(r["band_m"]) in sim_bands]  # fmt: skip
        assert len(noise) >= 3 and np.median([r / s for r, s in noise]) > 1.5, noise
    else:
        assert stats["real"]["holes"] > 2 * stats["sim"]["holes"], stats


def test_a_single_frame_set_is_split_into_column_stripes(tmp_path):
    real = write_set(tmp_path / "real", seed=5, frames=1)
    sim = write_set(tmp_path / "sim", seed=6, frames=8)
    result = score(tmp_path, real, sim)
    assert result["setup"]["split"]["real"].startswith("alternate 64 px column stripes"), result["setup"]
    assert 0.0 <= result["interval"][0] <= result["accuracy"] <= result["interval"][1] <= 1.0


@pytest.mark.parametrize("bad", ["empty", "mixed sizes", "8-bit PNG"])
def test_bad_input_is_one_line_and_exit_2_and_nothing_written(tmp_path, capsys, bad):
    good = write_set(tmp_path / "good", seed=7, frames=2)
    real = tmp_path / "real"
    real.mkdir()
    if bad == "mixed sizes":
        write_set(real, seed=8, frames=1)
        assert cv2.imwrite(str(real / "depth" / "000001.png"), np.ones((60, 80), np.uint16))
    elif bad == "8-bit PNG":
        assert cv2.imwrite(str(real / "000000.png"), np.ones((H, W), np.uint8))
    code = main(["realism", "--real", str(real), "--sim", str(good), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1, (code, err)
    want = {"empty": "no depth PNGs", "mixed sizes": "size", "8-bit PNG": "uint16"}[bad]
    assert want in err[0], err
    assert not (tmp_path / "out").exists()


def test_the_simulators_capture_folders_with_three_times_the_ir_noise_are_told_apart(tmp_path):
    """Capture folders of the project's simulator (160 x 120, the tabletop, random views): the nominal sensor
    against itself over other views about 0.5; a sensor with three times sigma_n told apart (0.73 when measured)."""
    nominal = scaled_sensor(load_sensor(KINECT_PAPER), 4)
    noisy = nominal.replace(noise=type(nominal.noise)(mu_n=nominal.noise.mu_n, sigma_n=3 * nominal.noise.sigma_n))
    scene = load_scene(ROOT / "configs" / "scenes" / "tabletop.yaml")

    def capture(name: str, sensor, seed: int) -> Path:
        rng = np.random.default_rng(seed)
        poses = [(cv2.Rodrigues(np.radians(rng.uniform(-8, 8, 3)))[0], rng.uniform(-0.15, 0.15, 3)) for _ in range(16)]
        return simulate_capture(sensor, scene, tmp_path / name, seed=seed, poses=poses)

    a, b, c = capture("a", nominal, 1), capture("b", nominal, 2), capture("c", noisy, 3)
    same = score(tmp_path, a, b, "same")
    assert abs(same["accuracy"] - 0.5) <= 0.05, same
    told = score(tmp_path, c, a, "told")
    assert told["accuracy"] >= 0.65 and told["interval"][0] > 0.55, told
