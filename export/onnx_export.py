"""``dds export``: soft block matching, sub-pixel refinement and post-processing as one ONNX graph.

The graph is ``DDSPipeline.after_sensing`` traced (matching -> depth -> post-process, the code the torch path runs).
Inputs: ``ir`` and ``shadow`` (B, 1, H, W) float32 (shadow decides validity, as in the torch pipeline); ``window`` (2,)
int64, the (first shift, shifts) searched of the sensor's 0 .. N_d - 1 (``search_window``: the frame's z-buffer range
with ``matching.zbuffer_range: true``, else (0, N_d); the cost volume's size follows it at run time, so a narrow window
is faster, as in torch); ``time_s`` (B,) float32 seconds since the capture started (time-dependent extensions such as
``temporal_drift``; left out of a graph where nothing reads it); ``depth_clean`` (B, 1, H, W) when the post-process is
the conv net (A.1 feeds it the noise-free depth) or the sensor searches each pixel's own z-buffer span
(``matching.zbuffer_local_px``; ``OrtMatcher`` feeds zeros when none is given: the whole window everywhere). Outputs
``depth`` (B, 1, H, W) float32 metres, 0 where invalid, ``valid`` (bool), ``disparity`` (px) and ``peak`` (best ZNCC).
The n_sub references are baked in as an initialiser; the batch is dynamic, H and W are fixed per export.

Metadata: ``dds.sensor`` (name), ``dds.sensor_hash`` (sha256 of the sensor mapping: a sensor file given beside the
model must hash the same), ``dds.parameter_hash`` (every parameter too), ``dds.checkpoint`` (the whole checkpoint,
base64: the capture stage, which stays in torch + Mitsuba, is rebuilt from it), ``dds.image``, ``dds.inputs``,
``dds.shifts``, ``dds.postprocess``.
"""

from __future__ import annotations

import base64
import hashlib
import io
import json
import warnings
from dataclasses import dataclass
from pathlib import Path

import onnx
import torch
from torch import nn

from dds_model.base.atomic import atomic_write, check_outputs
from dds_model.base.errors import DDSError
from dds_model.config import SensorConfig, load_sensor, sensor_to_dict
from dds_model.config.inputs import read_files
from dds_model.sim.pipeline import DDSPipeline, Sensed

DEFAULT_OPSET = 17
INPUTS_BASE = ("ir", "shadow", "window", "time_s")
OUTPUTS = ("depth", "valid", "disparity", "peak")
META_CHECKPOINT = "dds.checkpoint"


class MatchingStage(nn.Module):
    """``DDSPipeline.after_sensing`` with the references frozen as a buffer (what the graph traces).

    ``forward(ir, shadow, window, time_s[, depth_clean]) -> (depth, valid, disparity, peak)``.
    """

    def __init__(self, pipeline: DDSPipeline):
        super().__init__()
        self.pipeline = pipeline
        with torch.no_grad():
            self.register_buffer("refs", pipeline.references(pipeline.capture).detach().clone())

    def forward(self, ir, shadow, window, time_s, depth_clean=None):
        res = self.pipeline.after_sensing(Sensed(ir, shadow, depth_clean), window, time_s, refs=self.refs)
        return res.depth, res.valid, res.disparity, res.peak


def sensor_hash(cfg: SensorConfig) -> str:
    """sha256 of the sensor mapping (what a sensor file holds; a trained model keeps its nominal sensor's)."""
    return hashlib.sha256(json.dumps(sensor_to_dict(cfg), sort_keys=True).encode()).hexdigest()


def parameter_hash(pipeline: DDSPipeline) -> str:
    """sha256 over the sensor mapping and every parameter and buffer (a checkpoint's identity)."""
    h = hashlib.sha256(json.dumps(sensor_to_dict(pipeline.cfg), sort_keys=True).encode())
    for name, t in sorted(pipeline.state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def input_names(pipeline: DDSPipeline) -> list[str]:
    """The traced function's inputs: ir, shadow, window, time_s, and depth_clean where the graph reads it (the conv
    post-process; the per-pixel search spans of ``matching.zbuffer_local_px``). The exporter drops time_s where
    nothing reads it: ``dds.inputs`` holds the graph's own."""
    m = pipeline.cfg.matching
    reads_depth = pipeline.cfg.postprocess.kind == "conv" or (m.zbuffer_range and m.zbuffer_local_px > 0)
    return [*INPUTS_BASE, "depth_clean"] if reads_depth else list(INPUTS_BASE)


def export_onnx(pipeline: DDSPipeline, opset: int = DEFAULT_OPSET) -> onnx.ModelProto:
    """Export ``pipeline``'s matching stage to an in-memory ONNX model (checked by onnx.checker).

    Raises:
        DDSError: if the export fails or the model does not pass the checker.
    """
    cfg: SensorConfig = pipeline.cfg
    if cfg.postprocess.kind == "normal":
        raise DDSError("export: the normal-noise post-process draws random numbers; export with kind none or conv")
    stage = MatchingStage(pipeline.eval()).eval()
    names = input_names(pipeline)
    shape = (1, 1, cfg.height_px, cfg.width_px)
    example = {"window": torch.tensor([0, pipeline.n_d], dtype=torch.int64), "time_s": torch.zeros(1)}
    args = tuple(example.get(n, torch.zeros(shape)) for n in names)
    buf = io.BytesIO()
    try:
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(
                stage, args, buf, dynamo=False, opset_version=opset, input_names=names, output_names=list(OUTPUTS),
                dynamic_axes={n: {0: "batch"} for n in [*names, *OUTPUTS] if n != "window"},
                do_constant_folding=True,
            )  # fmt: skip
        model = onnx.load_from_string(buf.getvalue())
        onnx.checker.check_model(model)
    except DDSError:
        raise
    except Exception as exc:
        raise DDSError(f"export: ONNX export failed: {type(exc).__name__}: {str(exc).splitlines()[0]}") from None
    meta = {
        "dds.sensor": cfg.name,
        "dds.sensor_hash": sensor_hash(cfg),
        "dds.parameter_hash": parameter_hash(pipeline),
        "dds.image": f"{cfg.width_px}x{cfg.height_px}",
        "dds.inputs": ",".join(i.name for i in model.graph.input),  # time_s is left out where nothing reads it
        "dds.shifts": str(pipeline.n_d),
        "dds.postprocess": cfg.postprocess.kind,
        META_CHECKPOINT: base64.b64encode(checkpoint_bytes(pipeline)).decode("ascii"),
    }
    for k, v in meta.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = k, v
    model.producer_name = "dds"
    return model


def checkpoint_bytes(pipeline: DDSPipeline) -> bytes:
    """The checkpoint ``save_checkpoint`` would write, in memory (embedded in the graph's metadata)."""
    from dds_model.data.checkpoint import checkpoint_payload

    buf = io.BytesIO()
    torch.save(checkpoint_payload(pipeline), buf)
    return buf.getvalue()


def save_model(model: onnx.ModelProto, out: str | Path) -> Path:
    """Write atomically: a failed write leaves no partial file."""
    return atomic_write(out, lambda tmp: onnx.save_model(model, str(tmp)))


def pipeline_from_args(checkpoint: str | None, sensor: str | None) -> DDSPipeline:
    """The pipeline a checkpoint holds, or the nominal one of a sensor file (exactly one must be given)."""
    if (checkpoint is None) == (sensor is None):
        raise DDSError("export: give exactly one of CKPT or --sensor")
    if checkpoint is not None:
        from dds_model.data.checkpoint import load_pipeline

        return load_pipeline(checkpoint)[0]
    return DDSPipeline(load_sensor(sensor))


def check_finite(pipeline: DDSPipeline, source: str) -> None:
    """Raise DDSError naming the first parameter or buffer that holds NaN or inf (an exported graph would carry it
    into every frame)."""
    for name, t in pipeline.state_dict().items():
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise DDSError(f"{source}: state_dict.{name}: holds NaN or inf values; refusing to export it")


@dataclass(frozen=True)
class ExportOptions:
    """What ``dds export`` is asked to do."""

    out: str | Path  # the ONNX file to write
    checkpoint: str | Path | None = None  # a dds train checkpoint to export; exactly one of this and ``sensor``
    sensor: str | Path | None = None  # a sensor file whose nominal pipeline is exported, instead of a checkpoint
    opset: int = DEFAULT_OPSET  # the ONNX opset
    overwrite: bool = False  # replace an existing ONNX file


def run_export(opts: ExportOptions) -> int:
    """Export the checkpoint's (or the sensor's nominal) pipeline to ``opts.out``; print what was written.

    Raises:
        DDSError: not exactly one of checkpoint and sensor, an output that may not be written, or NaN parameters.
    """
    pipeline = pipeline_from_args(opts.checkpoint, opts.sensor)
    inputs = read_files(opts.checkpoint, opts.sensor, pipeline.cfg)
    check_outputs([opts.out], inputs, overwrite=opts.overwrite)
    check_finite(pipeline, str(opts.checkpoint or opts.sensor))
    model = export_onnx(pipeline, opts.opset)
    out = save_model(model, opts.out)
    inputs = ", ".join(i.name for i in model.graph.input)
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB, inputs {inputs} -> "
          f"{', '.join(OUTPUTS)})")  # fmt: skip
    return 0
