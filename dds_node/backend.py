"""Which renderer the node uses: the torch pipeline of ``dds simulate``, or the onnxruntime one of ``export``.

Both are ``Simulator``-like: ``render(rotation (3, 3), translation (3,)) -> dds_model.data.simulator.Frame``. The
onnxruntime backend is ``dds_export.ort_backend.OrtSimulator`` (imported when asked for: it loads onnx and onnxruntime).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from dds_model.base.errors import ConfigError
from dds_model.config import SceneConfig, SensorConfig


class Renderer(Protocol):
    """What the node needs from a backend."""

    def render(self, rotation: np.ndarray, translation: np.ndarray, time_s: float = 0.0):
        """One frame (dds_model.data.simulator.Frame) from a camera pose (optical frame to world) at ``time_s`` seconds
        since the start (what time-dependent sensor extensions such as ``temporal_drift`` see)."""


def make_renderer(
    backend: str, sensor: SensorConfig, scene: SceneConfig, seed: int, source: str = "", model=None
) -> Renderer:
    """Build the renderer a launch file asks for.

    Args:
        backend: "torch" or "onnxruntime".
        sensor, scene: what to render.
        seed: noise seed.
        source: the launch file, for messages.
        model: an ``dds_export.model_file.Model`` (a launch file's ``model:``), rendered instead of the nominal sensor:
            onnxruntime runs an ONNX file as it is, a checkpoint exported in memory; ``sensor`` is then the model's
            (with the launch file's colour camera switched on when it asks for the colour stream).
    Raises:
        ConfigError: naming ``backend`` when it is unknown or its module is not available.
    """
    if model is not None and backend in ("torch", "onnxruntime"):
        from dds_export.model_file import model_renderer

        return model_renderer(model, backend, scene, seed, sensor)
    if backend == "torch":
        from dds_model.data.simulator import Simulator

        return Simulator(sensor, scene, seed)
    if backend == "onnxruntime":
        from dds_export.ort_backend import OrtSimulator

        return OrtSimulator(sensor, scene, seed)
    raise ConfigError(source, "backend", f"must be one of torch, onnxruntime; got {backend!r}")
