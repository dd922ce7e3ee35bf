"""A trained model for ``dds simulate --model M`` and a launch file's ``model: M``: a ``dds train`` checkpoint or a
``dds export`` ONNX file, and the renderer that runs it.

A checkpoint holds the whole pipeline. An ONNX file holds the stages after the IR stage as a graph, and the whole
checkpoint in its ``dds.checkpoint`` metadata (the capture and IR stages run in torch + Mitsuba): the file is checked
to be a DDS export whose embedded pipeline is the one exported (``dds.parameter_hash``) and whose graph is that
pipeline's (``onnx_check``: metadata, inputs and outputs, ops, one probe frame); ``dds simulate``, ``dds node`` and
``dds render-dataset`` all read a model through ``load_model``. A sensor file given as well
must be the model's sensor: the same ``dds.sensor_hash`` (sha256 of the sensor mapping; for a ``dds train`` checkpoint
its STEM.sensor.yaml, the nominal sensor with the fitted scalars), else a one-line error naming both files.
"""

from __future__ import annotations

import base64
import binascii
from dataclasses import dataclass
from pathlib import Path

from dds_export.onnx_check import check_graph
from dds_export.onnx_export import META_CHECKPOINT, parameter_hash, sensor_hash
from dds_model.base.errors import ConfigError
from dds_model.config import SceneConfig, SensorConfig, load_sensor
from dds_model.data.checkpoint import load_pipeline
from dds_model.sim.pipeline import DDSPipeline

ZIP_MAGIC = b"PK\x03\x04"  # torch.save writes a zip archive
BACKENDS = ("torch", "onnxruntime")
MAX_MODEL_BYTES = 512 * 1024 * 1024  # an export at 640 x 480 is 9 MB; read whole, so bounded before reading


@dataclass(frozen=True)
class Model:
    """A loaded model: its pipeline (eval mode) and, for an ONNX file, the graph's bytes."""

    path: Path
    pipeline: DDSPipeline
    onnx: bytes | None  # the file's bytes for an ONNX model, None for a checkpoint

    @property
    def sensor(self) -> SensorConfig:
        return self.pipeline.cfg


def _read_onnx(path: Path):
    import onnx
    from google.protobuf.message import DecodeError

    size = path.stat().st_size
    if size > MAX_MODEL_BYTES:
        raise ConfigError(path, "", f"{size} bytes: larger than any DDS export (at most {MAX_MODEL_BYTES})")
    data = path.read_bytes()
    try:
        model = onnx.load_from_string(data)
        onnx.checker.check_model(model)
    except (DecodeError, onnx.checker.ValidationError, ValueError, RuntimeError) as exc:
        raise ConfigError(
            path, "", f"not a readable ONNX model ({type(exc).__name__}: truncated or damaged?)"
        ) from None
    meta = {p.key: p.value for p in model.metadata_props}
    if model.producer_name != "dds" or META_CHECKPOINT not in meta or "dds.parameter_hash" not in meta:
        raise ConfigError(path, "metadata", "not a DDS export (no dds.checkpoint / dds.parameter_hash metadata; write "
                          "one with dds export)")  # fmt: skip
    return model, data, meta


def load_model(path: str | Path) -> Model:
    """Load a checkpoint or an ONNX file (told apart by content, not by name).

    Raises:
        ConfigError: naming the file: missing, truncated, not a DDS model, tensors of another layout, or an embedded
            checkpoint that is not the exported one.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(path, "", "model file not found")
    with path.open("rb") as f:
        head = f.read(4)
    if head == ZIP_MAGIC:
        return Model(path, load_pipeline(path)[0].eval(), None)
    graph, data, meta = _read_onnx(path)
    try:
        ckpt = base64.b64decode(meta[META_CHECKPOINT], validate=True)
    except (binascii.Error, ValueError):
        raise ConfigError(path, META_CHECKPOINT, "is not base64 (a damaged DDS export)") from None
    pipe = load_pipeline(f"{path} ({META_CHECKPOINT})", ckpt)[0].eval()
    if parameter_hash(pipe) != meta["dds.parameter_hash"]:
        raise ConfigError(path, "dds.parameter_hash", "does not match the embedded checkpoint (a damaged export)")
    check_graph(path, graph, data, meta, pipe)  # the graph is the checkpoint's: before anything runs or opens
    return Model(path, pipe, data)


def check_sensor_agrees(model: Model, sensor_path: str | Path) -> SensorConfig:
    """The sensor file given beside a model must be the model's sensor (same dds.sensor_hash). Returns the model's.

    Raises:
        ConfigError: naming both files and both hashes' first digits.
    """
    given = sensor_hash(load_sensor(sensor_path))
    own = sensor_hash(model.sensor)
    if given != own:
        raise ConfigError(sensor_path, "dds.sensor_hash", f"{given[:12]} does not match the model {model.path}'s "
                          f"{own[:12]}: not the model's sensor (give its own, e.g. dds train's STEM.sensor.yaml, or "
                          "leave the sensor out: the model carries it)")  # fmt: skip
    return model.sensor


def model_renderer(model: Model, backend: str, scene: SceneConfig, seed: int, sensor: SensorConfig | None = None):
    """The renderer of a model: torch runs its pipeline; onnxruntime runs the ONNX file as it is, or the checkpoint's
    pipeline exported in memory. ``sensor``: the model's sensor as the caller renders it (a launch file's
    ``outputs.color`` switches its colour camera on; the pipeline stays the model's); default the model's own."""
    sensor = model.sensor if sensor is None else sensor
    if backend == "torch":
        from dds_model.data.simulator import Simulator

        return Simulator(sensor, scene, seed, model.pipeline)
    if backend == "onnxruntime":
        from dds_export.ort_backend import OrtSimulator

        return OrtSimulator(sensor, scene, seed, pipeline=model.pipeline, model=model.onnx)
    raise ConfigError(model.path, "backend", f"must be one of {', '.join(BACKENDS)}; got {backend!r}")
