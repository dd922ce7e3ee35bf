"""Checkpoints: tensors plus plain config, written atomically, loaded with ``weights_only=True``.

A checkpoint is a dict ``{"format": "dds-checkpoint-1", "sensor": <sensor mapping>, "state_dict": {name: tensor},
"meta": {plain values}}``. The sensor mapping is what ``config.sensor_to_dict`` writes, so a checkpoint rebuilds its
pipeline without any pickled object.
"""

from __future__ import annotations

import io
import warnings
import zipfile
from pathlib import Path
from typing import Any

import torch

from dds_model.base.atomic import atomic_write
from dds_model.base.errors import ConfigError
from dds_model.config import SensorConfig, parse_sensor, sensor_to_dict

FORMAT = "dds-checkpoint-1"
# A checkpoint's bounds, checked on the zip's directory before torch inflates or unpickles anything: a pipeline's
# tensors are a few MB (the largest, a trained 1900 x 1500 pattern, 11 MB), so 256 MB leaves room for any sensor
# while a 2 MB zip bomb that inflates to gigabytes is refused. miniz (torch's reader) inflates an entry into a buffer
# of the size the directory declares, so a lying directory cannot take it past the bound.
MAX_CHECKPOINT_BYTES = 256 * 1024 * 1024  # the file, and the sum of its entries inflated
MAX_CHECKPOINT_ENTRIES = 10_000  # one per tensor plus a few


def checkpoint_payload(pipeline, meta: dict[str, Any] | None = None) -> dict[str, Any]:
    """What a checkpoint of ``pipeline`` (a DDSPipeline) holds, ``meta`` plain values only."""
    return {
        "format": FORMAT,
        "sensor": sensor_to_dict(pipeline.cfg),
        "state_dict": {k: v.detach().cpu().clone() for k, v in pipeline.state_dict().items()},
        "meta": dict(meta or {}),
    }


def save_checkpoint(path: str | Path, pipeline, meta: dict[str, Any] | None = None) -> Path:
    """Write ``pipeline`` (a DDSPipeline) and ``meta`` (plain values only) to ``path``, atomically."""
    payload = checkpoint_payload(pipeline, meta)
    return atomic_write(path, lambda tmp: torch.save(payload, tmp))


def read_checkpoint(path: str | Path, data: bytes | None = None) -> dict[str, Any]:
    """Load a checkpoint's payload (``weights_only=True``) from ``path``, or from ``data`` (a checkpoint's bytes;
    ``path`` then names where they came from). Raises ConfigError if missing, corrupt or not ours."""
    path = Path(path)
    if data is None and not path.is_file():
        raise ConfigError(path, "", "checkpoint not found")
    check_archive(path, data)
    try:
        with warnings.catch_warnings():  # torch warns before it raises on a foreign pickle; the error says it all
            warnings.simplefilter("ignore")
            source = path if data is None else io.BytesIO(data)
            payload = torch.load(source, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for a damaged or foreign file
        raise ConfigError(path, "", f"not a readable checkpoint ({type(exc).__name__})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ConfigError(path, "format", f"not a DDS checkpoint (expected format {FORMAT})")
    for key in ("sensor", "state_dict"):
        if key not in payload:
            raise ConfigError(path, key, "missing from checkpoint")
    state = payload["state_dict"]
    if not isinstance(state, dict) or not all(isinstance(k, str) and torch.is_tensor(v) for k, v in state.items()):
        raise ConfigError(path, "state_dict", f"expected a mapping of names to tensors, got {type(state).__name__}")
    if not isinstance(payload.get("meta", {}), dict):
        raise ConfigError(path, "meta", f"expected a mapping, got {type(payload['meta']).__name__}")
    return payload


def check_archive(path: Path, data: bytes | None = None) -> None:
    """Raise ConfigError unless the checkpoint (the file ``path``, or ``data``) is a zip within the bounds above."""
    size = path.stat().st_size if data is None else len(data)
    if size > MAX_CHECKPOINT_BYTES:
        raise ConfigError(path, "", f"{size} bytes: larger than any DDS checkpoint (at most {MAX_CHECKPOINT_BYTES})")
    try:
        with zipfile.ZipFile(path if data is None else io.BytesIO(data)) as z:
            entries = z.infolist()
    except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, ValueError, EOFError) as exc:
        raise ConfigError(path, "", f"not a readable checkpoint ({type(exc).__name__})") from None
    inflated = sum(e.file_size for e in entries)
    if len(entries) > MAX_CHECKPOINT_ENTRIES or inflated > MAX_CHECKPOINT_BYTES:
        raise ConfigError(path, "", f"{len(entries)} entries inflating to {inflated} bytes: larger than any DDS "
                          f"checkpoint (at most {MAX_CHECKPOINT_BYTES} bytes); refused before reading")  # fmt: skip


def load_pipeline(path: str | Path, data: bytes | None = None):
    """Rebuild the DDSPipeline a checkpoint (a file, or ``data``: its bytes) holds. Returns (pipeline, sensor, meta).

    Raises:
        ConfigError: missing or corrupt file, or tensors that do not fit the stored sensor's layout.
    """
    from dds_model.sim.pipeline import DDSPipeline

    payload = read_checkpoint(path, data)
    sensor: SensorConfig = parse_sensor(payload["sensor"], f"{path} (sensor)", Path(path).parent)
    pipe = DDSPipeline(sensor)
    try:
        pipe.load_state_dict(payload["state_dict"], strict=True)
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[0]
        raise ConfigError(path, "state_dict", f"does not fit the sensor's layout: {first}") from None
    return pipe, sensor, payload.get("meta", {})
