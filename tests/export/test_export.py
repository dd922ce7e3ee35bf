"""ONNX export: onnxruntime's depth equals torch's; metadata; dynamic batch; bad input; the benchmark runs."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import onnx
import onnx.numpy_helper
import pytest
import torch

from dds_export.onnx_export import export_onnx, parameter_hash, sensor_hash
from dds_export.ort_backend import OrtMatcher
from dds_model.config import PostprocessConfig, load_scene, load_sensor
from dds_model.data.checkpoint import save_checkpoint
from dds_model.sim.pipeline import DDSPipeline
from dds_model.sim.scene import MitsubaScene
from dds_model.studies.bench import scaled
from tests.conftest import PRO2, ROOT

TABLETOP = ROOT / "configs" / "scenes" / "tabletop.yaml"
DEPTH_TOL_M = 1e-4
# At a near-tied, low-ZNCC match the two runtimes' float32 sums (in an order that also depends on the thread count) can
# tip a pixel's soft-argmax by a hair more: 1.03e-4 m on one pixel of the conv test at OMP_NUM_THREADS=1. Such pixels
# may reach NEAR_TIE_TOL_M, and at most NEAR_TIE_SHARE of the pixels may be beyond DEPTH_TOL_M.
# Measured on the 2-core AMD EPYC (AVX2, no AVX-512; onnxruntime at 1 and 2 threads alike), tabletop scene, since the
# images' standardisation takes its mean and std in float64 (matching_torch._standardise): the Pro2 at 1/4 has no pixel
# beyond DEPTH_TOL_M (largest gap 1.8e-6 m, 1.9e-5 px); the Kinect with the real pattern at full resolution 1 of
# 264,751 (one 3 mm lattice step; every other pixel equal), and the same with torch's scalar kernels
# (ATEN_CPU_CAPABILITY=default) and the C++ kernels built for the x86-64 baseline (bit-identical to the AVX2 build).
# Before, the two runtimes' float32 means and stds (torch split between threads, onnxruntime's own kernels) differed by
# ~1e-5 (the Pro2's IR is ~1e5), which near-flat reference blocks (variance pure rounding: 6e-8 in torch, 0 in
# onnxruntime) turned into ZNCCs of up to 13: 28 (Pro2, up to 4.1 m) and 33 (Kinect, up to 1.8 m) pixels apart.
NEAR_TIE_TOL_M = 5e-4
NEAR_TIE_SHARE = 1e-4
# With the slanted re-match (the shipped Kinect preset) one such near-tie also moves the second pass's plane, fitted
# over the 15 x 15 px around it, so its neighbours' disparities move by a fraction of a lattice step and some cross
# one: on a 2-core AMD EPYC with AVX-512 (onnxruntime's kernels take its 16-lane paths) the real-pattern tabletop has
# 26 of 264,751 pixels apart, one cluster of 9 x 6 px, one or two 1/8 px steps (4 isolated pixels, one step, with the
# slanted passes off; the torch reference and the fused kernels 2 pixels). Each near-tie may move up to a window.
SLANT_WINDOW_SHARE = 1e-3
SLANT_STEPS = 2
AGREE_MIN = 0.999


def dds(*args):
    return subprocess.run([sys.executable, "-m", "dds_model.cli", *args], capture_output=True, text=True, cwd=ROOT)


def capture(pipe, seed=0):
    with torch.no_grad():
        return pipe.capture(MitsubaScene(load_scene(TABLETOP)), torch.eye(3), torch.zeros(3), None,
                            torch.Generator().manual_seed(seed))  # fmt: skip


def assert_parity(pipe, model=None):
    cap = capture(pipe)
    with torch.no_grad():
        depth, valid, _, _ = pipe.match_with(pipe.references(pipe.capture), cap.ir, cap.shadow,
                                             depth_clean=cap.depth_clean)  # fmt: skip
        depth = pipe.post(depth, cap.depth_clean, cap.shadow, valid)
    ort_depth = OrtMatcher(model if model is not None else pipe)(cap.ir, cap.shadow, cap.depth_clean)
    ort_depth = torch.from_numpy(ort_depth)
    ort_valid = ort_depth > 0
    agree = (ort_valid == valid).float().mean().item()
    both = valid & ort_valid
    assert valid.float().mean() > 0.5, "the scene should be mostly measured"
    assert agree >= AGREE_MIN, f"validity agrees on {agree:.5f}"
    gap = (depth[both] - ort_depth[both]).abs()
    slanted = pipe.cfg.matching.slanted_rematch
    share = SLANT_WINDOW_SHARE if slanted else NEAR_TIE_SHARE
    assert (gap > DEPTH_TOL_M).float().mean().item() <= share, f"{int((gap > DEPTH_TOL_M).sum())} pixels"
    # With the device's 1/8 px lattice a near-tie can also land on the next lattice value: at most one step (two with
    # the slanted passes, above), plus the whole-mm flooring, apart. The Kinect preset's slope pass makes such pixels
    # (4 of 307,200 on the tabletop): its smooth gates see window sums that round differently in the two runtimes.
    allowed = torch.full_like(gap, NEAR_TIE_TOL_M)
    lattice = pipe.cfg.extensions.get("disparity_quantization")
    if lattice:
        step = depth[both] ** 2 / pipe.cfg.focal_baseline / lattice["steps_per_px"] + 1e-3
        allowed = torch.maximum(allowed, step * (SLANT_STEPS if slanted else 1) * 1.01)
    assert bool((gap < allowed).all()), gap.max()


def test_parity_kinect_real_pattern_full_resolution(kinect_real_pattern):
    assert_parity(DDSPipeline(kinect_real_pattern).eval())


def test_parity_matterport_pro2(tmp_path):
    # The Pro2 preset (n_sub 4, block 11, 0.4 .. 8 m, beta 25) at 1/4 of its 1024 x 1280 so the test stays quick.
    assert_parity(DDSPipeline(scaled(load_sensor(PRO2), 4)).eval())


@pytest.fixture
def conv_checkpoint(tmp_path, kinect_paper):
    # The paper's Kinect: the device preset's 1/8 px disparity lattice turns a 1e-6 px float difference at a step
    # into a whole step (mm), which is no test of the export.
    cfg = scaled(kinect_paper, 2).replace(postprocess=PostprocessConfig(kind="conv"))
    pipe = DDSPipeline(cfg)
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():  # a "trained" post-process: no longer the identity
        pipe.post.conv2.weight.copy_(torch.randn(pipe.post.conv2.weight.shape, generator=g) * 0.01)
        pipe.post.conv2.bias.fill_(0.002)
        pipe.matcher.beta.fill_(21.0)
    path = save_checkpoint(tmp_path / "conv.pt", pipe, {"note": "test"})
    return path, pipe.eval()


def test_parity_trained_checkpoint_with_conv_post_process(tmp_path, conv_checkpoint):
    ckpt, pipe = conv_checkpoint
    out = tmp_path / "conv.onnx"
    r = dds("export", str(ckpt), "--out", str(out))
    assert r.returncode == 0, r.stderr
    model = onnx.load(out)
    assert [i.name for i in model.graph.input] == ["ir", "shadow", "window", "depth_clean"]
    assert_parity(pipe, out)


def test_exported_model_checks_carries_metadata_and_takes_any_batch(kinect):
    pipe = DDSPipeline(scaled(kinect, 4)).eval()
    model = export_onnx(pipe)
    onnx.checker.check_model(model)
    meta = {p.key: p.value for p in model.metadata_props}
    assert meta["dds.sensor"] == "kinect_v1" and meta["dds.parameter_hash"] == parameter_hash(pipe)
    assert meta["dds.sensor_hash"] == sensor_hash(pipe.cfg)
    # depth_clean: the preset's per-pixel search spans (matching.zbuffer_local_px) are the z-buffer's.
    assert [i.name for i in model.graph.input] == ["ir", "shadow", "window", "depth_clean"]
    # The references are baked in: an initialiser holding the (n_sub, H, W + P) references (maybe with a batch axis).
    refs = pipe.references(pipe.capture).detach()
    baked = [onnx.numpy_helper.to_array(i) for i in model.graph.initializer]
    assert any(b.squeeze().shape == tuple(refs.shape) and np.allclose(b.squeeze(), refs.numpy()) for b in baked)
    cap = capture(pipe)
    m = OrtMatcher(model.SerializeToString())
    one = m(cap.ir, cap.shadow, cap.depth_clean)
    two = m(*(torch.cat([t, t]) for t in (cap.ir, cap.shadow, cap.depth_clean)))
    # Without a z-buffer (real IR images) every pixel searches the whole window, as torch does without one.
    with torch.no_grad():
        torch_full = pipe.match_with(pipe.references(pipe.capture), cap.ir, cap.shadow)[0]
    full = m(cap.ir, cap.shadow)
    assert np.array_equal(full, m(cap.ir, cap.shadow, torch.zeros_like(cap.depth_clean)))
    assert ((full > 0) == (torch_full.numpy() > 0)).mean() > 0.999 and not np.array_equal(full, one)
    assert two.shape == (2, 1, pipe.cfg.height_px, pipe.cfg.width_px)
    # Each image of a batch gets its own result (onnxruntime's batched kernels may differ in the last float bit).
    for k in range(2):
        assert np.array_equal(two[k] > 0, one[0] > 0) and np.allclose(two[k], one[0], atol=1e-5)
    # A changed parameter changes the hash.
    with torch.no_grad():
        pipe.matcher.beta.add_(1.0)
    assert parameter_hash(pipe) != meta["dds.parameter_hash"]


def test_export_from_sensor_file(tmp_path, small_sensor):
    # The shipped preset at 160 x 120 (the full-size graph is checked by the parity tests above).
    out = tmp_path / "k.onnx"
    r = dds("export", "--sensor", str(small_sensor), "--out", str(out))
    assert r.returncode == 0, r.stderr
    onnx.checker.check_model(onnx.load(out))


@pytest.mark.parametrize("case", ["missing", "corrupt", "foreign", "other_layout", "both_args"])
def test_bad_export_input_is_one_line_and_exit_2(tmp_path, kinect, case):
    ckpt = tmp_path / "c.pt"
    args = [str(ckpt)]
    if case == "corrupt":
        ckpt.write_bytes(b"\x80\x04not a checkpoint" * 10)
    elif case == "foreign":
        torch.save({"weights": torch.zeros(3)}, ckpt)
    elif case == "other_layout":
        # A checkpoint whose tensors come from another sensor's layout (the Pro2's pattern and post-process).
        small = DDSPipeline(scaled(kinect, 4))
        other = DDSPipeline(scaled(load_sensor(PRO2), 4).replace(postprocess=PostprocessConfig(kind="conv")))
        save_checkpoint(ckpt, small)
        payload = torch.load(ckpt, weights_only=True)
        payload["state_dict"] = other.state_dict()
        torch.save(payload, ckpt)
    elif case == "both_args":
        save_checkpoint(ckpt, DDSPipeline(scaled(kinect, 4)))
        args += ["--sensor", "configs/sensors/kinect_v1.yaml"]
    out = tmp_path / "m.onnx"
    r = dds("export", *args, "--out", str(out))
    assert r.returncode == 2, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    assert not out.exists()
    expect = {"missing": "checkpoint not found", "corrupt": "not a readable checkpoint", "foreign": "not a DDS",
              "other_layout": "does not fit the sensor's layout", "both_args": "exactly one"}[case]  # fmt: skip
    assert expect in r.stderr


def test_bench_quick_writes_every_figure(tmp_path):
    out = tmp_path / "bench.json"
    r = dds("bench", "--quick", "--out", str(out))
    assert r.returncode == 0, r.stderr
    res = json.loads(out.read_text())
    for key in ("stereobm_ms", "matcher_torch_ms", "matcher_onnxruntime_ms", "capture_ms", "frame_ms",
                "frame_zbuffer_ms", "frame_onnxruntime_ms", "frame_ort_zbuffer_ms", "train_step_ms",
                "train_peak_rss_mb", "peak_rss_mb"):  # fmt: skip
        assert res[key] > 0, key
    assert res["train_peak_rss_mb"] <= res["peak_rss_mb"]
    first, count = res["zbuffer_window"]
    assert 0 <= first and 1 <= count < res["setup"]["disparities"]  # the tabletop spans part of the range
    assert 0 <= res["zbuffer_changed_share"] < 0.05
    assert res["ratios"]["matcher_torch_vs_stereobm"] == pytest.approx(res["matcher_torch_ms"] / res["stereobm_ms"])
    assert res["ratios"]["matcher_onnxruntime_vs_stereobm"] > 0
    assert res["setup"]["cores"] >= 1
    cpu = res["setup"]["cpu"]  # the CPU and its vector extensions (tests/studies/test_bench_cpu.py)
    assert cpu["model"] and cpu["vector_extensions"]
    assert cpu["torch_capability"] == torch.backends.cpu.get_cpu_capability()
    assert "| OpenCV StereoBM |" in r.stdout and f"CPU {cpu['model']} (" in r.stdout
