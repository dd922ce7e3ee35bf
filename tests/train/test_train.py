"""``dds train`` recovers known sensor parameters from simulated captures, and the conv learns what physics cannot.

Sizes: every capture is the Kinect preset at 160 x 120 (``small_kinect(scale=4)``, f = 143 px), with the disparity
search restricted to the scene's z-buffer range (paper 3.1.1) so a training step costs about 0.2 s on two cores.
Six frames (small camera motions) per capture: frames 2 and 5 are held out, four are fitted.

The scene is a floor tilted 50 degrees (disparity varies across the image, which is what beta shapes) with six
rails lying on it: their contact lines are where the shadow bias xi moves the shadow boundary (paper eq. 4).

What is identifiable (and so what is asserted):
- ZNCC ignores a global intensity scale, so eta_c and sigma_n act only through the signal-to-noise ratio
  eta_c / sigma_n: fitted together, the ratio is recovered (each value drifts along the ratio's level line);
  fitted alone with sigma_n known, eta_c itself is.
- xi acts through the lit fraction 1 - sigmoid(-xi / tau) of every lit pixel (an SNR change of 0.7 % at 5 mm) and
  the shadow boundary at contact lines (a strip of f b |delta xi| / z^2 = 0.3 px per contact row here): it is
  recovered with the noise known; in a joint fit with the SNR free it is only weakly constrained (docs/train.md).
"""

from __future__ import annotations

import numpy as np
import pytest

from dds_model.base.conventions import depth_m_to_mm_u16, matrix_to_quaternion_xyzw, rpy_deg_to_matrix
from dds_model.cli import main
from dds_model.config import MatchingConfig, NoiseConfig, parse_scene, save_sensor
from dds_model.data.checkpoint import read_checkpoint
from dds_model.data.io import CaptureWriter
from dds_model.data.simulator import Simulator, simulate_capture
from tests.conftest import small_kinect

FLOOR_TILT_DEG = 50.0
POSES = [(0.0, 0.0), (3.0, 0.05), (-3.0, -0.05), (2.0, -0.02), (-2.0, 0.03), (1.0, 0.0)]  # (yaw deg, x m)
CAPTURE_SEED = 5  # the "device's" noise; training draws its own from --seed
# 8 % steps in the log (or 10 mm) coordinates, shrinking by 15 % per epoch; no early stop within these short runs.
SCHEDULE = ("--lr-physics", "0.08", "--lr-decay", "0.85", "--patience", "8")


def rails_scene():
    """A tilted floor 0.8 m ahead with six 3 x 8 cm rails lying on it (world = the first camera's frame)."""
    r = rpy_deg_to_matrix((FLOOR_TILT_DEG, 0.0, 0.0))
    rpy = [FLOOR_TILT_DEG, 0.0, 0.0]
    centre = np.array([0.0, 0.0, 0.8])
    objects = [{"name": "floor", "primitive": "plane", "size": [5.0, 5.0],
                "pose": {"translation": centre.tolist(), "rotation_rpy_deg": rpy}}]  # fmt: skip
    for i, x in enumerate(np.linspace(-0.25, 0.2, 6)):
        height = 0.08
        c = centre + r @ np.array([x, 0.0, -height / 2])  # local -z is towards the camera
        objects.append({"name": f"rail{i}", "primitive": "box", "size": [0.03, 0.5, height],
                        "pose": {"translation": c.tolist(), "rotation_rpy_deg": rpy}})  # fmt: skip
    return parse_scene({"objects": objects}, "test-rails")


def poses():
    return [(rpy_deg_to_matrix((0.0, yaw, 0.0)), np.array([x, 0.0, 0.0])) for yaw, x in POSES]


def train_sensor(kinect, **changes):
    """The 160 x 120 Kinect preset with the z-buffer-restricted disparity search."""
    return small_kinect(kinect, 4, matching=MatchingConfig(zbuffer_range=True), **changes)


def make_capture(tmp, truth, nominal, effect=None):
    """Simulate the rails capture with ``truth`` into tmp/cap (optionally post-processed by ``effect(depth_m)``) and
    write ``nominal`` to tmp/nominal.yaml. Returns (capture folder, nominal sensor file)."""
    if effect is None:
        simulate_capture(truth, rails_scene(), tmp / "cap", poses=poses(), seed=CAPTURE_SEED)
    else:
        sim = Simulator(truth, rails_scene(), seed=CAPTURE_SEED)
        with CaptureWriter(tmp / "cap", truth, rails_scene()) as w:
            for i, (rot, t) in enumerate(poses()):
                d = np.nan_to_num(sim.render(rot, t).depth_m)
                w.add(i, i * 33_333_333, depth_m_to_mm_u16(effect(d), d > 0), rot, t, matrix_to_quaternion_xyzw(rot))
    save_sensor(nominal, tmp / "nominal.yaml")
    return tmp / "cap", tmp / "nominal.yaml"


def train(cap, sensor, out, *args):
    rc = main(["train", str(cap), "--sensor", str(sensor), "--out", str(out), "--heldout-every", "3", *args])
    assert rc == 0
    return read_checkpoint(out)["meta"]


def best_heldout(meta):
    return meta["history"][meta["best_epoch"]]["heldout"]


def test_recovers_beta_and_the_signal_to_noise_ratio(kinect_paper, tmp_path):
    nominal = train_sensor(kinect_paper)
    truth = nominal.replace(beta=25.0, eta_c=nominal.eta_c / 2, noise=NoiseConfig(0.0, 0.03))
    cap, sensor = make_capture(tmp_path, truth, nominal)
    meta = train(cap, sensor, tmp_path / "fit.pt", "--params", "beta,sigma_n,eta_c", "--epochs", "8", *SCHEDULE)
    fitted = meta["fitted"]
    assert fitted["beta"] == pytest.approx(25.0, rel=0.10)
    snr_true = truth.eta_c / truth.noise.sigma_n
    assert fitted["eta_c"] / fitted["sigma_n"] == pytest.approx(snr_true, rel=0.10)
    # From nominal SNR 1.5e8 to 2.5e7: the fit moved most of the way, not a few per cent.
    assert fitted["sigma_n"] > 0.02
    assert best_heldout(meta)["loss"] < 0.8 * meta["heldout_start"]["loss"]


def test_recovers_xi_with_the_noise_known(kinect_paper, tmp_path):
    nominal = train_sensor(kinect_paper)
    cap, sensor = make_capture(tmp_path, nominal.replace(xi_m=0.012), nominal)
    meta = train(cap, sensor, tmp_path / "fit.pt", "--params", "xi", "--epochs", "8", *SCHEDULE)
    assert meta["fitted"]["xi"] == pytest.approx(0.012, rel=0.10)
    assert best_heldout(meta)["loss"] < meta["heldout_start"]["loss"]


def test_recovers_eta_c_with_sigma_n_known(kinect, tmp_path):
    """eta_c is seen through the signal-to-noise ratio, so the test fixes the IR noise it is judged against: Landau et
    al.'s speckle and the exposure of 3000 counts (the shipped preset's speckle is fitted to the real frame and
    will move; with it, 8 and 6000, eta_c / 2 is recovered within 12 %)."""
    nominal = train_sensor(kinect, noise=NoiseConfig(0.0, 0.03))
    ir = {**nominal.extensions["ir_noise"], "speckle_shape": 4.54, "speckle_scale": 0.196, "counts_per_unit": 3000.0}
    nominal = nominal.replace(extensions={**nominal.extensions, "ir_noise": ir})
    cap, sensor = make_capture(tmp_path, nominal.replace(eta_c=nominal.eta_c / 2), nominal)
    meta = train(cap, sensor, tmp_path / "fit.pt", "--params", "eta_c", "--epochs", "6", *SCHEDULE)
    assert meta["fitted"]["eta_c"] == pytest.approx(nominal.eta_c / 2, rel=0.10)
    assert best_heldout(meta)["loss"] < 0.8 * meta["heldout_start"]["loss"]


def distance_bias(depth_m):
    """The 'device' adds 2 cm * ((z - 0.5 m) / 0.5 m)^2: a depth error growing with distance that no physical
    parameter of the model produces (the matcher is unbiased on a plane)."""
    return np.where(depth_m > 0, depth_m + 0.02 * ((depth_m - 0.5) / 0.5) ** 2, 0.0)


def test_conv_post_process_learns_what_the_physics_does_not_model(kinect_paper, tmp_path):
    nominal = train_sensor(kinect_paper)
    cap, sensor = make_capture(tmp_path, nominal, nominal, effect=distance_bias)
    meta = train(cap, sensor, tmp_path / "fit.pt", "--params", "conv", "--epochs", "5", "--patience", "5")
    # The conv starts as the identity, so the start evaluation is the error without it (same frames and seeds).
    before, after = meta["heldout_start"], best_heldout(meta)
    assert after["rmse_mm"] < 0.6 * before["rmse_mm"]
    assert after["loss"] < 0.6 * before["loss"]
