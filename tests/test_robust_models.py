"""Issue 27, item 4: crafted ONNX files that pass ``onnx.checker`` are refused by every command that reads a model,
in one line naming the file, exit 2, before any output opens (``dds_export.onnx_check``); the genuine export still loads
and renders the same through both backends."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
import yaml
from onnx import TensorProto, helper

from tests.test_robust import WALL_SCENE, cli


@pytest.fixture(scope="module")
def genuine(tmp_path_factory, small_sensor):
    """The small sensor's nominal pipeline exported (what ``dds export --sensor`` writes)."""
    from dds_export.onnx_export import export_onnx
    from dds_model.config import load_sensor
    from dds_model.sim.pipeline import DDSPipeline

    path = tmp_path_factory.mktemp("model") / "genuine.onnx"
    onnx.save(export_onnx(DDSPipeline(load_sensor(small_sensor))), str(path))
    return path


def _meta(model, key, value):
    for p in model.metadata_props:
        if p.key == key:
            p.value = value


def _reroute_depth(model, make):
    """The graph's depth output renamed depth_raw; ``make(graph)`` adds the nodes that write a new ``depth``."""
    for node in model.graph.node:
        node.output[:] = ["depth_raw" if o == "depth" else o for o in node.output]
    make(model.graph)


def wrong_input_shape(m):
    m.graph.input[0].type.tensor_type.shape.dim[2].dim_value = 60


def custom_op(m):
    m.opset_import.append(helper.make_opsetid("com.example", 1))
    _reroute_depth(m, lambda g: g.node.append(helper.make_node("Leak", ["depth_raw"], ["depth"],
                                                                domain="com.example")))  # fmt: skip


def huge_allocation(m):
    shape = helper.make_tensor("huge_shape", TensorProto.INT64, [2], [1 << 20, 1 << 20])
    m.graph.initializer.append(shape)

    def make(g):
        g.node.extend([helper.make_node("ConstantOfShape", ["huge_shape"], ["huge"]),
                       helper.make_node("ReduceMax", ["huge"], ["huge_max"], keepdims=0),
                       helper.make_node("Add", ["depth_raw", "huge_max"], ["depth"])])  # fmt: skip

    _reroute_depth(m, make)


def no_depth_output(m):
    del m.graph.output[0]


def wrong_depth_shape(m):
    m.graph.output[0].type.tensor_type.shape.dim[3].dim_value = 7


def fractional_shifts(m):
    _meta(m, "dds.shifts", "25.5")


def tampered_sensor_hash(m):
    _meta(m, "dds.sensor_hash", "0" * 40)


def ir_copied_to_depth(m):
    _reroute_depth(m, lambda g: g.node.append(helper.make_node("Identity", ["ir"], ["depth"])))


CRAFTED = [wrong_input_shape, custom_op, huge_allocation, no_depth_output, wrong_depth_shape, fractional_shifts,
           tampered_sensor_hash, ir_copied_to_depth]  # fmt: skip


def crafted(genuine, tmp_path, edit):
    m = onnx.load(str(genuine))
    edit(m)
    onnx.checker.check_model(m)  # each passes the checker: only the DDS checks can refuse it
    path = tmp_path / f"{edit.__name__}.onnx"
    onnx.save(m, str(path))
    return path


@pytest.mark.parametrize("edit", CRAFTED, ids=lambda e: e.__name__)
def test_a_crafted_model_is_refused_in_one_line_before_any_output(tmp_path, capsys, genuine, small_sensor, edit):
    model = crafted(genuine, tmp_path, edit)
    out = tmp_path / "out"
    line = cli(capsys, "simulate", "--model", model, "--scene", WALL_SCENE, "--out", out)
    assert "not a DDS model" in line and str(model) in line, line
    mcap = tmp_path / "rec.mcap"
    launch = tmp_path / "launch.yaml"
    launch.write_text(
        yaml.safe_dump(
            {
                "model": str(model),
                "scene": str(WALL_SCENE),
                "fps": 5,
                "max_frames": 1,
                "trajectory": {"kind": "static"},
                "outputs": {"mcap": {"path": str(mcap)}},
            }
        )
    )
    line = cli(capsys, "node", "--launch", launch)
    assert "not a DDS model" in line, line
    line = cli(capsys, "render-dataset", "--model", model, "--scenes", WALL_SCENE.parent, "--views", "1",
               "--out", tmp_path / "ds")  # fmt: skip
    assert "not a DDS model" in line, line
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["launch.yaml", model.name])


def test_the_huge_allocation_is_refused_in_little_memory(tmp_path, genuine):
    import subprocess
    import sys

    from tests.conftest import ROOT

    model = crafted(genuine, tmp_path, huge_allocation)
    code = ("import re, sys; from dds_model.cli import main; rc = main(sys.argv[1:]); "
            "print(re.search(r'VmHWM:\\s+(\\d+)', open('/proc/self/status').read()).group(1), file=sys.stderr); "
            "sys.exit(rc)")  # fmt: skip
    argv = ["simulate", "--model", str(model), "--scene", str(WALL_SCENE), "--out", str(tmp_path / "out")]
    r = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True, cwd=ROOT, timeout=600)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 2 and "not a DDS model" in lines[0], r.stderr[-2000:]
    assert int(lines[1]) < 1_500_000, f"peak RSS {int(lines[1]) / 1e3:.0f} MB"  # KiB; torch + mitsuba alone ~700 MB
    assert not (tmp_path / "out").exists()


def test_the_genuine_export_loads_and_both_backends_agree(genuine):
    from dds_export.model_file import load_model
    from dds_export.onnx_check import probe
    from dds_export.ort_backend import OrtMatcher

    model = load_model(genuine)
    sensed = probe(model.pipeline)
    want = model.pipeline.after_sensing(sensed).depth.detach().numpy()
    got = OrtMatcher(model.onnx, threads=1)(sensed.ir, sensed.shadow, sensed.depth_clean)
    assert (want > 0).mean() > 0.5, "the probe wall should be mostly measured"
    assert np.abs(got - want).max() < 1e-3
