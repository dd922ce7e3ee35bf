"""Is an ONNX file the ``dds export`` of the checkpoint it embeds? Checked before anything runs or opens (issue 27, 4).

``onnx.checker`` passes graphs that are valid ONNX yet no DDS model: inputs of another shape, a custom op, a constant
shape that allocates gigabytes, no ``depth`` output, a ``dds.shifts`` that is no number, a graph that copies the IR
to the depth. ``check_graph`` refuses each, in this order, with one line naming the file and the field:

1. the metadata against the embedded pipeline: ``dds.sensor_hash``, ``dds.shifts`` (an integer, the pipeline's N_d),
   ``dds.image``, ``dds.postprocess``, ``dds.inputs``;
2. the declared inputs and outputs: the names, element types and shapes the exporter writes for that pipeline;
3. the ops: the standard ONNX domain only (no custom op, no local function), constants and constant shapes bounded;
4. the graph's behaviour against the embedded pipeline's: one probe frame (a fronto-parallel wall, closed form, no
   ray tracing), searched over a few shifts around its disparity, through onnxruntime and through torch must give
   the same depth. Re-exporting the checkpoint and comparing graphs would be exact but costs minutes (tracing a
   640 x 480 matcher: 120 to 150 s on this loaded 2-core machine); the probe costs about one frame, most of it the
   references torch renders (cached in the model's pipeline, so its torch backend does not render them again).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from dds_export.onnx_export import OUTPUTS, input_names, sensor_hash
from dds_model.base.errors import ConfigError
from dds_model.sim.capture import wall_intensity
from dds_model.sim.pipeline import DDSPipeline, Sensed

NOT_DDS = "not a DDS model"
MAX_CONSTANT_ELEMENTS = 1 << 26  # one initializer, Constant or constant shape: 64 M elements (256 MB of float32)
ELEM_FLOAT, ELEM_INT64, ELEM_BOOL = 1, 7, 9  # onnx.TensorProto's element types the exporter writes
OUTPUT_TYPES = {"depth": ELEM_FLOAT, "valid": ELEM_BOOL, "disparity": ELEM_FLOAT, "peak": ELEM_FLOAT}
# Ops whose output size is read from a constant input (the index of the shape-like input).
SHAPE_INPUT = {"ConstantOfShape": 0, "Expand": 1, "Reshape": 1, "Tile": 1, "Range": 1}
PROBE_DISPARITY_FRACTION = 0.43  # the probe wall's disparity: this far into the search range (not on a shift)
PROBE_HALF_WINDOW = 4  # shifts searched either side of the probe's disparity
PROBE_DEPTH_TOL_M = 1e-3  # torch and onnxruntime agree to 1e-4 m (tests/export); a different graph does not
PROBE_AGREE_MIN = 0.99  # share of the probe's pixels whose validity and depth must agree


def _fail(path: Path, field: str, why: str) -> ConfigError:
    return ConfigError(path, field, f"{why}: {NOT_DDS} (write one with dds export)")


def _dims(value) -> list:
    return [d.dim_param if d.HasField("dim_param") or not d.HasField("dim_value") else d.dim_value
            for d in value.type.tensor_type.shape.dim]  # fmt: skip


def check_metadata(path: Path, meta: dict[str, str], pipe: DDSPipeline) -> None:
    cfg = pipe.cfg
    shifts = meta.get("dds.shifts", "")
    if not (shifts.isascii() and shifts.isdigit()) or int(shifts) != pipe.n_d:
        raise _fail(path, "dds.shifts", f"{shifts[:20]!r} is not the embedded checkpoint's {pipe.n_d} shifts")
    expected = {
        "dds.sensor_hash": sensor_hash(cfg),
        "dds.image": f"{cfg.width_px}x{cfg.height_px}",
        "dds.postprocess": cfg.postprocess.kind,
    }
    for key, want in expected.items():
        if meta.get(key) != want:
            raise _fail(path, key, f"{meta.get(key, '(missing)')[:20]!r} does not match the embedded checkpoint")


def check_signature(path: Path, model, meta: dict[str, str], pipe: DDSPipeline) -> None:
    """The inputs and outputs ``export_onnx`` declares for ``pipe`` (time_s may be absent: nothing read it)."""
    cfg = pipe.cfg
    image = [1, cfg.height_px, cfg.width_px]
    graph = model.graph
    names = [i.name for i in graph.input]
    allowed = input_names(pipe)
    if names not in (allowed, [n for n in allowed if n != "time_s"]):
        raise _fail(path, "graph.input", f"inputs {', '.join(names)[:60]}, expected {', '.join(allowed)}")
    if meta.get("dds.inputs") != ",".join(names):
        raise _fail(path, "dds.inputs", "does not list the graph's inputs")
    for value in graph.input:
        elem, dims = value.type.tensor_type.elem_type, _dims(value)
        if value.name == "window":
            ok = elem == ELEM_INT64 and dims == [2]
        elif value.name == "time_s":
            ok = elem == ELEM_FLOAT and len(dims) == 1 and isinstance(dims[0], str)
        else:
            ok = elem == ELEM_FLOAT and len(dims) == 4 and isinstance(dims[0], str) and dims[1:] == image
        if not ok:
            raise _fail(path, f"graph.input.{value.name}", f"type {elem} shape {dims} is not the exporter's")
    outs = [o.name for o in graph.output]
    if outs != list(OUTPUTS):
        raise _fail(path, "graph.output", f"outputs {', '.join(outs)[:60]}, expected {', '.join(OUTPUTS)}")
    for value in graph.output:
        elem, dims = value.type.tensor_type.elem_type, _dims(value)
        fixed = value.name == "peak" or dims[1:] == image  # peak's H, W stay symbolic in the trace
        if elem != OUTPUT_TYPES[value.name] or len(dims) != 4 or not fixed:
            raise _fail(path, f"graph.output.{value.name}", f"type {elem} shape {dims} is not the exporter's")


def _size(dims) -> int:
    n = 1
    for d in dims:
        n *= max(int(d), 1)
    return n


def check_ops(path: Path, model) -> None:
    """Standard-domain ops only; no constant (or constant shape) above MAX_CONSTANT_ELEMENTS."""
    from onnx import defs, numpy_helper

    graph = model.graph
    if len(model.functions):
        raise _fail(path, "functions", "holds local functions")
    for imp in model.opset_import:
        if imp.domain not in ("", "ai.onnx"):
            raise _fail(path, "opset_import", f"imports the custom domain {imp.domain[:40]!r}")
    constants = {}
    for t in graph.initializer:
        if _size(t.dims) > MAX_CONSTANT_ELEMENTS:
            raise _fail(path, f"initializer.{t.name[:40]}", f"{_size(t.dims)} elements")
        constants[t.name] = t
    for node in graph.node:
        if node.domain not in ("", "ai.onnx") or not defs.has(node.op_type):
            raise _fail(path, f"node.{node.name[:40]}", f"op {node.domain[:30]}:{node.op_type[:30]} is no standard op")
        if any(a.g.node or a.graphs for a in node.attribute):
            raise _fail(path, f"node.{node.name[:40]}", "holds a subgraph")
        if node.op_type == "Constant":
            for a in node.attribute:
                if a.t.dims and _size(a.t.dims) > MAX_CONSTANT_ELEMENTS:
                    raise _fail(path, f"node.{node.name[:40]}", f"a constant of {_size(a.t.dims)} elements")
                if a.name == "value":
                    constants[node.output[0]] = a.t
        at = SHAPE_INPUT.get(node.op_type)
        if at is not None and len(node.input) > at and node.input[at] in constants:
            shape = numpy_helper.to_array(constants[node.input[at]]).reshape(-1)
            if shape.size and _size(np.clip(shape, 1, None).tolist()) > MAX_CONSTANT_ELEMENTS:
                raise _fail(path, f"node.{node.name[:40]}", f"{node.op_type} to {shape.tolist()[:6]}: too large")


def probe(pipe: DDSPipeline) -> Sensed:
    """A (1, 1, H, W) wall at a fractional disparity in the middle of the search range, lit, noise-free."""
    cfg = pipe.cfg
    z = cfg.focal_baseline / (pipe.d_min + PROBE_DISPARITY_FRACTION * (pipe.n_d - 1))
    with torch.no_grad():
        ir = wall_intensity(cfg, pipe.capture.pattern(), pipe.capture.pattern.focal_px, z, 0, cfg.width_px,
                            pipe.capture.eta_c, pipe.capture.xi)  # fmt: skip
    ir = ir.reshape(1, 1, cfg.height_px, cfg.width_px).float()
    return Sensed(ir, torch.zeros_like(ir), torch.full_like(ir, z))


def check_behaviour(path: Path, data: bytes, pipe: DDSPipeline) -> None:
    """The graph's depth on ``probe`` is the embedded pipeline's (validity and depth on PROBE_AGREE_MIN of pixels)."""
    from dds_export.ort_backend import OrtMatcher

    sensed = probe(pipe)
    time_s = torch.zeros(1)
    # The shifts around the wall's disparity only: the cost volume, and the probe's time, shrink with the window.
    centre = round(PROBE_DISPARITY_FRACTION * (pipe.n_d - 1))
    first = max(0, centre - PROBE_HALF_WINDOW)
    window = (first, min(pipe.n_d, centre + PROBE_HALF_WINDOW + 1) - first)
    try:
        got = OrtMatcher(data, threads=1).run(sensed.ir, sensed.shadow, sensed.depth_clean, window, time_s)
    except Exception as exc:  # noqa: BLE001 - whatever onnxruntime raises on a foreign graph is the file's fault
        first = (str(exc).splitlines() or [""])[0][:120]
        raise _fail(path, "graph", f"onnxruntime cannot run it ({type(exc).__name__}: {first})") from None
    with torch.no_grad():
        want = pipe.after_sensing(sensed, window, time_s).depth.numpy()
    depth = got["depth"]
    if depth.shape != want.shape or depth.dtype != np.float32:
        raise _fail(path, "graph.output.depth", f"a {depth.dtype} {depth.shape} frame, expected float32 {want.shape}")
    same = ((depth > 0) == (want > 0)) & (np.abs(np.nan_to_num(depth) - want) <= PROBE_DEPTH_TOL_M)
    if float(same.mean()) < PROBE_AGREE_MIN:
        raise _fail(path, "graph", f"renders a probe wall differently from its embedded checkpoint ({same.mean():.0%}"
                    " of pixels agree)")  # fmt: skip


def check_graph(path: Path, model, data: bytes, meta: dict[str, str], pipe: DDSPipeline) -> None:
    """Raise ConfigError ("not a DDS model") unless ``model`` (``data``'s parsed graph) is ``pipe``'s export."""
    check_metadata(path, meta, pipe)
    check_signature(path, model, meta, pipe)
    check_ops(path, model)
    check_behaviour(path, data, pipe)
