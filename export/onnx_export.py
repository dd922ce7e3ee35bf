"""``dds export``: soft block matching, sub-pixel refinement and post-processing as one ONNX graph.

Inputs ``ir`` and ``shadow`` (B, 1, H, W) float32 (shadow decides validity, as in the torch pipeline), plus
``depth_clean`` (B, 1, H, W) when the post-process is the conv net (A.1 feeds it the noise-free depth). Output
``depth`` (B, 1, H, W) float32 metres, 0 where invalid. The n_sub references are baked in as an initialiser; the batch
is dynamic, H and W are fixed per export. The sensor's name and a hash of its parameters go into the metadata.

The exported graph always searches the sensor's full disparity range: a z-buffer window depends on the scene, which
the matcher alone does not see.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import warnings
from pathlib import Path

import onnx
import torch
from torch import nn

from dds_model.atomic import atomic_write, check_outputs
from dds_model.config import SensorConfig, load_sensor, sensor_to_dict
from dds_model.errors import DDSError
from dds_model.pipeline import DDSPipeline

DEFAULT_OPSET = 17
INPUTS_BASE = ("ir", "shadow")


class MatchingStage(nn.Module):
    """The pipeline's matching + depth + post-process with its references frozen as a buffer.

    ``forward(ir, shadow[, depth_clean]) -> depth`` calls ``DDSPipeline.match_with`` and ``DDSPipeline.post``, the same
    code the torch pipeline runs.
    """

    def __init__(self, pipeline: DDSPipeline):
        super().__init__()
        self.pipeline = pipeline
        with torch.no_grad():
            self.register_buffer("refs", pipeline.references(pipeline.capture).detach().clone())
        self.uses_depth_clean = pipeline.cfg.postprocess.kind == "conv"

    def forward(self, ir: torch.Tensor, shadow: torch.Tensor, depth_clean: torch.Tensor | None = None):
        depth, valid, _, _ = self.pipeline.match_with(self.refs, ir, shadow)
        if self.uses_depth_clean:
            depth = self.pipeline.post(depth, depth_clean, shadow, valid)
        elif self.pipeline.cfg.postprocess.kind == "normal":
            raise DDSError("export: the normal-noise post-process draws random numbers; export with kind none or conv")
        return torch.where(valid, depth, torch.zeros_like(depth))


def parameter_hash(pipeline: DDSPipeline) -> str:
    """sha256 over the sensor mapping and every parameter and buffer (a checkpoint's identity)."""
    h = hashlib.sha256(json.dumps(sensor_to_dict(pipeline.cfg), sort_keys=True).encode())
    for name, t in sorted(pipeline.state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def input_names(pipeline: DDSPipeline) -> list[str]:
    return [*INPUTS_BASE, "depth_clean"] if pipeline.cfg.postprocess.kind == "conv" else list(INPUTS_BASE)


def export_onnx(pipeline: DDSPipeline, opset: int = DEFAULT_OPSET) -> onnx.ModelProto:
    """Export ``pipeline``'s matching stage to an in-memory ONNX model (checked by onnx.checker).

    Raises:
        DDSError: if the export fails or the model does not pass the checker.
    """
    cfg: SensorConfig = pipeline.cfg
    stage = MatchingStage(pipeline.eval()).eval()
    names = input_names(pipeline)
    shape = (1, 1, cfg.height_px, cfg.width_px)
    args = tuple(torch.zeros(shape) for _ in names)
    buf = io.BytesIO()
    try:
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(
                stage, args, buf, dynamo=False, opset_version=opset, input_names=names, output_names=["depth"],
                dynamic_axes={n: {0: "batch"} for n in [*names, "depth"]}, do_constant_folding=True,
            )  # fmt: skip
        model = onnx.load_from_string(buf.getvalue())
        onnx.checker.check_model(model)
    except DDSError:
        raise
    except Exception as exc:
        raise DDSError(f"export: ONNX export failed: {type(exc).__name__}: {str(exc).splitlines()[0]}") from None
    meta = {
        "dds.sensor": cfg.name,
        "dds.sensor_hash": parameter_hash(pipeline),
        "dds.image": f"{cfg.width_px}x{cfg.height_px}",
        "dds.inputs": ",".join(names),
        "dds.postprocess": cfg.postprocess.kind,
    }
    for k, v in meta.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = k, v
    model.producer_name = "dds"
    return model


def save_model(model: onnx.ModelProto, out: str | Path) -> Path:
    """Write atomically: a failed write leaves no partial file."""
    return atomic_write(out, lambda tmp: onnx.save_model(model, str(tmp)))


def pipeline_from_args(checkpoint: str | None, sensor: str | None) -> DDSPipeline:
    """The pipeline a checkpoint holds, or the nominal one of a sensor file (exactly one must be given)."""
    if (checkpoint is None) == (sensor is None):
        raise DDSError("export: give exactly one of CKPT or --sensor")
    if checkpoint is not None:
        from dds_model.checkpoint import load_pipeline

        return load_pipeline(checkpoint)[0]
    return DDSPipeline(load_sensor(sensor))


def check_finite(pipeline: DDSPipeline, source: str) -> None:
    """Raise DDSError naming the first parameter or buffer that holds NaN or inf (an exported graph would carry it
    into every frame)."""
    for name, t in pipeline.state_dict().items():
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise DDSError(f"{source}: state_dict.{name}: holds NaN or inf values; refusing to export it")


def run_export(args: argparse.Namespace) -> int:
    pipeline = pipeline_from_args(args.checkpoint, args.sensor)
    inputs = [args.checkpoint, args.sensor, pipeline.cfg.pattern.path]
    check_outputs([args.out], inputs, overwrite=getattr(args, "overwrite", False))
    check_finite(pipeline, args.checkpoint or args.sensor)
    model = export_onnx(pipeline, args.opset)
    out = save_model(model, args.out)
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB, inputs {', '.join(input_names(pipeline))} -> depth)")
    return 0
