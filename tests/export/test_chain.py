"""One model from training to every consumer (issue #15).

A "trained" checkpoint (a conv post-process that is not the identity, an IR-stage extension ``pattern_blur`` and a
disparity-stage one ``disparity_offset``, a 160 x 120 Kinect) goes into ``dds simulate --model`` (the checkpoint and its
``dds export`` file), into a node (client side) running either, and into onnxruntime: every frame agrees with
``DDSPipeline`` loaded from the checkpoint (depth within 1e-4 m where both are valid, validity on >= 99.9 %). Torch
and onnxruntime agree with ``window_px: 0``, with the extensions, on a batch of two and with the z-buffer window input.
Bad models fail in one line, exit 2, with nothing written and no node left running.

Depth files hold millimetres (rounded): a frame within 1e-4 m of the reference holds ``rint`` of a value within 1e-4 m
of it, so its millimetres lie within 0.5 + 0.1 of the reference's (``MM_TOL``).
"""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import onnx.helper
import pytest
import torch
import yaml

from dds_export.ort_backend import OrtMatcher
from dds_model.base.conventions import MM_PER_M
from dds_model.cli import main
from dds_model.config import PostprocessConfig, load_scene, save_sensor
from dds_model.data.checkpoint import load_pipeline, save_checkpoint
from dds_model.data.io import read_capture
from dds_model.sim.pipeline import DDSPipeline
from dds_model.sim.scene import MitsubaScene
from tests.conftest import ROOT, free_port, small_kinect

SEED = 3
DEPTH_TOL_M = 1e-4
AGREE_MIN = 0.999
MM_TOL = 0.5 + DEPTH_TOL_M * MM_PER_M
EXTENSIONS = {"pattern_blur": {"sigma_px": 0.5}, "disparity_offset": {"offset_px": 0.05}}
BOX = {"objects": [
    {"name": "wall", "primitive": "plane", "size": [20.0, 20.0], "pose": {"translation": [0.0, 0.0, 1.5]}},
    {"name": "box", "primitive": "box", "size": [0.3, 0.3, 0.1], "pose": {"translation": [0.0, 0.0, 1.05]}},
]}  # fmt: skip
YAW = torch.tensor([[0.995, 0.0, 0.0998], [0.0, 1.0, 0.0], [-0.0998, 0.0, 0.995]])  # a second pose, ~5.7 deg
NODE_START_MS = 90_000  # a node imports torch and Mitsuba and exports or loads its graph first; the machine is shared
EXIT_S = 60


def trained(cfg) -> DDSPipeline:
    """A pipeline whose conv post-process is no longer the identity (a few mm of residual) and whose beta moved."""
    pipe = DDSPipeline(cfg)
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        # Every weight from this generator: conv1's default init draws from the global RNG, whose state depends on
        # the tests run before (the conv's effect then ranged from 0.9 to 36 mm between runs). Its default bound:
        bound = 1.0 / pipe.post.conv1.weight[0].numel() ** 0.5
        for p in (pipe.post.conv1.weight, pipe.post.conv1.bias):
            p.copy_((torch.rand(p.shape, generator=g) * 2 - 1) * bound)
        pipe.post.conv2.weight.copy_(torch.randn(pipe.post.conv2.weight.shape, generator=g) * 0.01)
        pipe.post.conv2.bias.fill_(0.002)
        pipe.matcher.beta.fill_(16.0)
    return pipe.eval()


@pytest.fixture(scope="module")
def chain(tmp_path_factory, kinect_paper):
    d = tmp_path_factory.mktemp("chain")
    cfg = small_kinect(kinect_paper, 4, extensions=EXTENSIONS, postprocess=PostprocessConfig(kind="conv"))
    save_sensor(cfg, d / "sensor.yaml")
    save_sensor(cfg.replace(beta=cfg.beta + 1.0), d / "other.yaml")
    (d / "box.yaml").write_text(yaml.safe_dump(BOX))
    save_checkpoint(d / "ckpt.pt", trained(cfg), {"note": "test"})
    assert main(["export", str(d / "ckpt.pt"), "--out", str(d / "model.onnx")]) == 0
    return d


def reference(chain: Path, seed: int = SEED, frames: int = 1):
    """Frames of DDSPipeline loaded from the checkpoint, the torch stages, a static camera at the origin."""
    pipe = load_pipeline(chain / "ckpt.pt")[0].eval()
    scene = MitsubaScene(load_scene(chain / "box.yaml"))
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        cap = pipe.capture_stage(scene, torch.eye(3), torch.zeros(3))
        return [pipe.run(cap, torch.zeros(1), g) for _ in range(frames)]


def assert_frame_agrees(res, depth_mm: np.ndarray) -> None:
    ref_m, ref_valid = res.depth[0, 0].numpy(), res.valid[0, 0].numpy()
    valid = depth_mm > 0
    assert ref_valid.mean() > 0.5, "the box scene should be mostly measured"
    assert (valid == ref_valid).mean() >= AGREE_MIN
    both = valid & ref_valid
    assert np.abs(depth_mm[both].astype(np.float64) - ref_m[both] * MM_PER_M).max() <= MM_TOL


def test_the_checkpoint_is_trained_as_the_issue_asks(chain):
    pipe = load_pipeline(chain / "ckpt.pt")[0]
    assert {e.stage for e in pipe.extensions.values()} == {"ir", "disparity"}
    res = reference(chain)[0]
    with torch.no_grad():
        pipe.post.conv2.weight.zero_()
        pipe.post.conv2.bias.zero_()
    identity = reference_with(pipe, chain)
    both = res.valid & identity.valid
    assert (res.depth - identity.depth)[both].abs().median() > 1e-3  # the conv moves depth by mm, not by rounding


def reference_with(pipe, chain):
    scene = MitsubaScene(load_scene(chain / "box.yaml"))
    with torch.no_grad():
        cap = pipe.eval().capture_stage(scene, torch.eye(3), torch.zeros(3))
        return pipe.run(cap, torch.zeros(1), torch.Generator().manual_seed(SEED))


@pytest.mark.parametrize("model", ["ckpt.pt", "model.onnx"])
def test_simulate_with_a_model_agrees_with_the_checkpoint(chain, tmp_path, model):
    out = tmp_path / "cap"
    args = ["simulate", "--model", str(chain / model), "--scene", str(chain / "box.yaml"), "--out", str(out)]
    # The sensor may be given too when it is the model's.
    assert main([*args, "--seed", str(SEED), "--sensor", str(chain / "sensor.yaml")]) == 0
    assert_frame_agrees(reference(chain)[0], read_capture(out).depth_mm(0))


def test_simulate_torch_backend_of_an_onnx_file_and_onnxruntime_of_a_checkpoint(chain, tmp_path):
    ref = reference(chain)[0]
    for model, backend in (("model.onnx", "torch"), ("ckpt.pt", "onnxruntime")):
        out = tmp_path / backend
        argv = ["simulate", "--model", str(chain / model), "--backend", backend, "--scene", str(chain / "box.yaml"),
                "--out", str(out), "--seed", str(SEED)]  # fmt: skip
        assert main(argv) == 0
        assert_frame_agrees(ref, read_capture(out).depth_mm(0))


# ---- torch against onnxruntime, through the staged API (the graph replaces DDSPipeline.after_sensing)


def parity(pipe: DDSPipeline, matcher: OrtMatcher, rot, trans, chain: Path, window=None):
    scene = MitsubaScene(load_scene(chain / "box.yaml"))
    with torch.no_grad():
        cap = pipe.capture_stage(scene, rot, trans)
        if window is None:
            a = pipe.run(cap, None, torch.Generator().manual_seed(SEED))
            b = pipe.run(cap, None, torch.Generator().manual_seed(SEED), matcher.after_sensing)
        else:
            sensed = pipe.sense_stage(cap, torch.Generator().manual_seed(SEED))
            a, b = pipe.after_sensing(sensed, window), matcher.after_sensing(sensed, window)
    assert a.valid.float().mean() > 0.3
    assert (a.valid == b.valid).float().mean().item() >= AGREE_MIN
    both = a.valid & b.valid
    assert (a.depth - b.depth)[both].abs().max().item() < DEPTH_TOL_M
    return a, b


def test_parity_window_px_0(chain, kinect_paper):
    cfg = small_kinect(kinect_paper, 4, matching=dataclasses.replace(kinect_paper.matching, window_px=0.0))
    pipe = DDSPipeline(cfg).eval()
    parity(pipe, OrtMatcher(pipe), torch.eye(3), torch.zeros(3), chain)


def test_parity_extensions_and_a_batch_of_two_on_the_exported_file(chain):
    pipe = load_pipeline(chain / "ckpt.pt")[0].eval()
    matcher = OrtMatcher(chain / "model.onnx")
    parity(pipe, matcher, torch.eye(3), torch.zeros(3), chain)
    a, b = parity(pipe, matcher, torch.stack([torch.eye(3), YAW]), torch.zeros(2, 3), chain)
    assert a.depth.shape[0] == b.depth.shape[0] == 2 and not torch.equal(a.valid[0], a.valid[1])


def test_parity_with_the_zbuffer_window_input(chain):
    ckpt = load_pipeline(chain / "ckpt.pt")[0]
    cfg = ckpt.cfg.replace(matching=dataclasses.replace(ckpt.cfg.matching, zbuffer_range=True))
    pipe = DDSPipeline(cfg).eval()
    pipe.load_state_dict(ckpt.state_dict())
    matcher = OrtMatcher(chain / "model.onnx")  # the same graph: the window is an input
    scene = MitsubaScene(load_scene(chain / "box.yaml"))
    with torch.no_grad():
        first, count = pipe.search_window(pipe.capture_stage(scene, torch.eye(3), torch.zeros(3)).depth_clean)
    assert count < pipe.n_d // 2  # the box scene spans a few shifts of the sensor's range
    parity(pipe, matcher, torch.eye(3), torch.zeros(3), chain)
    # A window that misses the box's shifts: both backends search only it (and lose the box the same way).
    full, _ = parity(ckpt.eval(), matcher, torch.eye(3), torch.zeros(3), chain, window=(0, pipe.n_d))
    narrow, _ = parity(ckpt, matcher, torch.eye(3), torch.zeros(3), chain, window=(first, 2))
    assert (full.valid != narrow.valid).float().mean() > 0.01


def test_parity_of_a_time_dependent_extension_through_the_time_input(chain, kinect_paper):
    cfg = small_kinect(kinect_paper, 4, extensions={"temporal_drift": {"rate_per_min": 0.01}})
    pipe = DDSPipeline(cfg).eval()
    matcher = OrtMatcher(pipe)
    assert "time_s" in matcher.inputs
    scene = MitsubaScene(load_scene(chain / "box.yaml"))
    with torch.no_grad():
        cap = pipe.capture_stage(scene, torch.stack([torch.eye(3)] * 2), torch.zeros(2, 3))
        t = torch.tensor([0.0, 120.0])  # 2 min: 2 % deeper
        a = pipe.run(cap, t, torch.Generator().manual_seed(SEED))
        b = pipe.run(cap, t, torch.Generator().manual_seed(SEED), matcher.after_sensing)
    both = a.valid & b.valid
    assert (a.depth - b.depth)[both].abs().max().item() < DEPTH_TOL_M
    later = both[0] & both[1]
    assert (b.depth[1] / b.depth[0])[later].median().item() == pytest.approx(1.02, abs=2e-3)


# ---- the node, client side


def node_launch(chain: Path, path: Path, model: str, backend: str, endpoint: str, **extra) -> Path:
    data = {"model": str(chain / model), "scene": str(chain / "box.yaml"), "backend": backend, "seed": SEED,
            "fps": 1.0, "trajectory": {"kind": "static"},
            "outputs": {"ir": True, "zenoh": {"enabled": True, "endpoint": endpoint}}}  # fmt: skip
    data.update(extra)
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def run_node(launch: Path, log: Path) -> subprocess.Popen:
    with open(log, "w") as fh:
        return subprocess.Popen([sys.executable, "-m", "dds_model.cli", "node", "--launch", str(launch)], cwd=ROOT,
                                stdout=fh, stderr=subprocess.STDOUT, start_new_session=True)  # fmt: skip


def stop_node(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(EXIT_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(EXIT_S)
    with pytest.raises(ProcessLookupError):
        os.killpg(proc.pid, 0)


@pytest.mark.parametrize(("model", "backend"), [("ckpt.pt", "torch"), ("model.onnx", "onnxruntime")])
def test_node_running_a_model_agrees_with_the_checkpoint(chain, tmp_path, model, backend):
    from dds_node import client as rs
    from dds_node import messages as m
    from tests.node.test_node_e2e import read_mcap

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    mcap = tmp_path / "rec.mcap"
    launch = node_launch(chain, tmp_path / "l.yaml", model, backend, endpoint, max_frames=3,
                         outputs={"ir": True, "zenoh": {"enabled": True, "endpoint": endpoint},
                                  "mcap": {"enabled": True, "path": str(mcap)}})  # fmt: skip
    proc = run_node(launch, tmp_path / "node.log")
    try:
        pipe = rs.Pipeline(endpoint=endpoint, namespace="/camera")
        pipe.start(timeout_ms=NODE_START_MS)
        try:
            f = pipe.wait_for_frames(NODE_START_MS).get_depth_frame()
        finally:
            pipe.stop()
        assert proc.wait(EXIT_S) == 0, (tmp_path / "node.log").read_text()
    finally:
        stop_node(proc)
    k = f.get_frame_number()
    assert k < 3
    assert_frame_agrees(reference(chain, frames=k + 1)[k], f.get_data())
    # ir/camera_info beside ir/image_raw, one per image (image_pipeline pairs them by stamp).
    _, by_topic = read_mcap(mcap)
    infos = [msg for _, msg in by_topic["/camera/ir/camera_info"]]
    assert len(infos) == len(by_topic["/camera/ir/image_raw"]) == 3
    assert {m.stamp_to_ns(i.header.stamp) for i in infos} == {
        m.stamp_to_ns(msg.header.stamp) for _, msg in by_topic["/camera/ir/image_raw"]
    }


# ---- bad models: one line, exit 2, nothing written, no node left running


def bad_model(chain: Path, tmp: Path, case: str) -> tuple[Path, Path | None]:
    """(model, sensor or None) of a case."""
    if case == "hash_mismatch":
        return chain / "ckpt.pt", chain / "other.yaml"
    if case == "truncated_onnx":
        data = (chain / "model.onnx").read_bytes()
        (tmp / "cut.onnx").write_bytes(data[: len(data) // 2])
        return tmp / "cut.onnx", None
    if case == "foreign_onnx":
        node = onnx.helper.make_node("Identity", ["x"], ["y"])
        vi = [onnx.helper.make_tensor_value_info(n, onnx.TensorProto.FLOAT, [1]) for n in "xy"]
        onnx.save_model(onnx.helper.make_model(onnx.helper.make_graph([node], "g", vi[:1], vi[1:])), tmp / "f.onnx")
        return tmp / "f.onnx", None
    # A checkpoint whose tensors are another layout's (no conv post-process): it does not fit its own sensor.
    payload = torch.load(chain / "ckpt.pt", weights_only=True)
    payload["state_dict"] = {k: v for k, v in payload["state_dict"].items() if not k.startswith("post.")}
    torch.save(payload, tmp / "other_layout.pt")
    return tmp / "other_layout.pt", None


CASES = ["hash_mismatch", "truncated_onnx", "foreign_onnx", "other_layout"]
EXPECT = {"hash_mismatch": "dds.sensor_hash", "truncated_onnx": "not a readable ONNX", "foreign_onnx": "not a DDS "
          "export", "other_layout": "does not fit"}  # fmt: skip


@pytest.mark.parametrize("case", CASES)
def test_bad_model_in_simulate_is_one_line_exit_2_nothing_written(chain, tmp_path, capsys, case):
    model, sensor = bad_model(chain, tmp_path, case)
    out = tmp_path / "cap"
    argv = ["simulate", "--model", str(model), "--scene", str(chain / "box.yaml"), "--out", str(out)]
    assert main(argv + (["--sensor", str(sensor)] if sensor else [])) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and EXPECT[case] in err and str(model) in err
    if sensor is not None:
        assert str(sensor) in err  # names both files
    assert not out.exists()


@pytest.mark.parametrize("case", CASES)
def test_bad_model_in_a_launch_file_is_one_line_exit_2_no_node_left(chain, tmp_path, case):
    model, sensor = bad_model(chain, tmp_path, case)
    mcap = tmp_path / "rec.mcap"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    launch = node_launch(chain, tmp_path / "l.yaml", str(model), "onnxruntime", endpoint,
                         outputs={"zenoh": {"enabled": True, "endpoint": endpoint},
                                  "mcap": {"enabled": True, "path": str(mcap)}})  # fmt: skip
    if sensor is not None:
        data = yaml.safe_load(launch.read_text())
        launch.write_text(yaml.safe_dump({"sensor": str(sensor), **data}, sort_keys=False))
    proc = run_node(launch, tmp_path / "node.log")
    try:
        rc = proc.wait(EXIT_S)
    finally:
        stop_node(proc)
    log = (tmp_path / "node.log").read_text().strip()
    assert rc == 2 and len(log.splitlines()) == 1 and EXPECT[case] in log, log
    assert not mcap.exists()
