"""``dds train`` as a command: outputs other commands accept, resume == uninterrupted, and bad input.

Bad input exits 2 with one line naming the file or field, before anything is written: no checkpoint, no sensor
file, no temporary file beside them.
"""

from __future__ import annotations

import csv

import cv2
import numpy as np
import pytest
import torch

from dds_model.cli import main
from dds_model.config import NoiseConfig, load_sensor
from dds_model.data.checkpoint import load_pipeline, read_checkpoint
from dds_model.data.io import read_capture
from dds_model.sim.pipeline import DDSPipeline
from tests.train.test_train import make_capture, train_sensor


@pytest.fixture(scope="module")
def capture(kinect, tmp_path_factory):
    """A small noisy capture (beta 25, sigma_n 0.03) and the nominal sensor file."""
    tmp = tmp_path_factory.mktemp("train_cli")
    nominal = train_sensor(kinect)
    return make_capture(tmp, nominal.replace(beta=25.0, noise=NoiseConfig(0.0, 0.03)), nominal)


def run(cap, sensor, out, *extra):
    return main(["train", str(cap), "--sensor", str(sensor), "--out", str(out), "--params", "beta,sigma_n",
                 "--heldout-every", "3", "--batch", "2", "--lr-physics", "0.05", "--lr-decay", "0.8", "--seed", "3",
                 *extra])  # fmt: skip


def test_resume_gives_the_same_result_as_an_uninterrupted_run(capture, tmp_path):
    cap, sensor = capture
    assert run(cap, sensor, tmp_path / "whole.pt", "--epochs", "3") == 0
    assert run(cap, sensor, tmp_path / "parts.pt", "--epochs", "1") == 0
    assert run(cap, sensor, tmp_path / "parts.pt", "--epochs", "3", "--resume") == 0
    whole, parts = read_checkpoint(tmp_path / "whole.pt"), read_checkpoint(tmp_path / "parts.pt")
    for key, value in whole["state_dict"].items():
        assert torch.equal(value, parts["state_dict"][key]), key
    a, b = whole["meta"]["train_state"], parts["meta"]["train_state"]
    assert a["step"] == b["step"] == 6
    for x, y in zip(a["coordinates"], b["coordinates"], strict=True):
        assert torch.equal(x, y)
    assert whole["meta"]["history"] == parts["meta"]["history"]
    # ... and the run did move the parameters (a resume that restored nothing would differ from the start).
    assert whole["meta"]["fitted"]["beta"] != pytest.approx(15.0, rel=0.02)


def test_outputs_are_what_simulate_and_export_read(capture, tmp_path):
    cap, sensor = capture
    out = tmp_path / "fit.pt"
    assert run(cap, sensor, out, "--epochs", "1") == 0
    fitted_file = tmp_path / "fit.sensor.yaml"
    fitted = load_sensor(fitted_file)
    meta = read_checkpoint(out)["meta"]
    assert fitted.beta == pytest.approx(meta["fitted"]["beta"])
    assert fitted.noise.sigma_n == pytest.approx(meta["fitted"]["sigma_n"])
    nominal = load_sensor(sensor)
    assert (fitted.xi_m, fitted.eta_c, fitted.fx_px) == (nominal.xi_m, nominal.eta_c, nominal.fx_px)
    pipe, ckpt_sensor, _ = load_pipeline(out)  # weights_only=True inside
    assert float(pipe.matcher.beta.detach()) == pytest.approx(meta["fitted"]["beta"])
    assert ckpt_sensor.beta == pytest.approx(meta["fitted"]["beta"])
    rc = main(["simulate", "--sensor", str(fitted_file), "--scene", str(cap / "scene.yaml"), "--out",
               str(tmp_path / "resim")])  # fmt: skip
    assert rc == 0 and read_capture(tmp_path / "resim").depth_mm(0).shape == (120, 160)


def test_fitting_the_conv_switches_the_post_process_on(capture, tmp_path):
    cap, sensor = capture
    rc = main(["train", str(cap), "--sensor", str(sensor), "--out", str(tmp_path / "c.pt"), "--params", "conv",
               "--epochs", "1", "--heldout-every", "3", "--batch", "4"])  # fmt: skip
    assert rc == 0
    pipe, cfg, _ = load_pipeline(tmp_path / "c.pt")
    assert cfg.postprocess.kind == "conv" and torch.count_nonzero(pipe.post.conv2.weight) > 0
    assert load_sensor(tmp_path / "c.sensor.yaml").postprocess.kind == "conv"


def test_fitting_the_pattern_writes_an_image_the_sensor_file_points_to(capture, tmp_path):
    cap, sensor = capture
    rc = main(["train", str(cap), "--sensor", str(sensor), "--out", str(tmp_path / "p.pt"), "--params", "pattern",
               "--epochs", "1", "--heldout-every", "3", "--batch", "4", "--samples", "1"])  # fmt: skip
    assert rc == 0
    fitted = load_sensor(tmp_path / "p.sensor.yaml")
    assert fitted.pattern.source == "image" and fitted.pattern.path == str((tmp_path / "p.pattern.png").resolve())
    pipe, _, _ = load_pipeline(tmp_path / "p.pt")
    image = pipe.capture.pattern.image.detach()
    assert float(image.min()) >= 0.0 and float(image.max()) <= 1.0
    nominal = DDSPipeline(load_sensor(sensor)).capture.pattern.image.detach()
    assert not torch.equal(image, nominal)
    reread = cv2.imread(str(tmp_path / "p.pattern.png"), cv2.IMREAD_UNCHANGED)
    assert reread.dtype == np.uint16 and np.abs(reread / 65535.0 - image.numpy()).max() < 1e-4


def copy_capture(cap, dst):
    import shutil

    shutil.copytree(cap, dst)
    return dst


def _rows(cap):
    with open(cap / "frames.csv", newline="") as fh:
        return list(csv.reader(fh))


def _write_rows(cap, rows):
    with open(cap / "frames.csv", "w", newline="") as fh:
        csv.writer(fh).writerows(rows)


def break_missing_frame(cap):
    (cap / "depth" / "000001.png").unlink()
    return ["frames.csv", "line 3.depth", "file not found"]


def break_size(cap):
    cv2.imwrite(str(cap / "depth" / "000004.png"), np.zeros((60, 80), np.uint16))
    return ["000004.png", "size", "80 x 60"]


def break_type(cap):
    cv2.imwrite(str(cap / "depth" / "000002.png"), np.zeros((120, 160), np.uint8))
    return ["frame 2.depth", "uint16"]


def break_rotation(cap):
    rows = _rows(cap)
    rows[2][6:10] = ["0.5", "0.5", "0.5", "0.9"]  # |q| = 1.17
    _write_rows(cap, rows)
    return ["frames.csv", "line 3.qx..qw", "not a rotation"]


@pytest.mark.parametrize("breaker", [break_missing_frame, break_size, break_type, break_rotation])
def test_bad_capture_is_one_line_naming_the_file_and_writes_nothing(capture, tmp_path, capsys, breaker):
    cap, sensor = capture
    bad = copy_capture(cap, tmp_path / "bad")
    expected = breaker(bad)
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    assert run(bad, sensor, out_dir / "fit.pt", "--epochs", "1") == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("dds: error:")
    for part in expected:
        assert part in err
    assert list(out_dir.iterdir()) == []


@pytest.mark.parametrize(
    ("params", "extra", "expected"),
    [
        ("xi,focus", [], "--params: focus: unknown parameter (allowed: xi, eta_c"),
        ("sigma_m", [], "postprocess.kind: is none; fitting sigma_m needs normal"),
        ("conv", ["--postprocess", "normal"], "fitting conv needs conv"),
        ("beta", ["--epochs", "0"], "--epochs: must be >= 1"),
    ],
)
def test_bad_arguments_are_one_line_and_write_nothing(capture, tmp_path, capsys, params, extra, expected):
    cap, sensor = capture
    rc = main(["train", str(cap), "--sensor", str(sensor), "--out", str(tmp_path / "o" / "fit.pt"),
               "--params", params, *extra])  # fmt: skip
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and expected in err
    assert not (tmp_path / "o").exists()


def test_resume_refuses_a_different_run(capture, tmp_path, capsys):
    cap, sensor = capture
    assert run(cap, sensor, tmp_path / "fit.pt", "--epochs", "1") == 0
    before = (tmp_path / "fit.pt").read_bytes()
    rc = main(["train", str(cap), "--sensor", str(sensor), "--out", str(tmp_path / "fit.pt"), "--params", "beta",
               "--heldout-every", "3", "--batch", "2", "--lr-physics", "0.05", "--lr-decay", "0.8", "--seed", "3",
               "--resume"])  # fmt: skip
    assert rc == 2
    assert "meta.config.params" in capsys.readouterr().err
    assert (tmp_path / "fit.pt").read_bytes() == before
