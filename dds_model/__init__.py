"""DDS: physics-based differentiable simulation of structured-light depth sensors.

Implements Planche and Singh, "Physics-based Differentiable Depth Sensor Simulation" (ICCV 2021): a Mitsuba 3
capture of the projected dot pattern with soft shadows, soft block matching with sub-pixel refinement and a small
post-process, all in torch and differentiable with respect to the sensor's parameters and the scene's object poses.

Layers, lowest first (a module imports only its own layer and those below; ``tests/test_layers.py`` checks it, and
docs/architecture.md draws it):

- ``base``: errors, conventions, the bounded YAML reader, atomic writes, progress;
- ``config``: the file schemas (sensor, scene) and the parameter table;
- ``sim``: the simulator's stages and the pipeline that orders them;
- ``data``: capture folders, checkpoints, the NYU frame, ``simulate``;
- ``train``, ``inverse``, ``diagnosis`` and the top-level ``export`` package (ONNX, onnxruntime);
- the top-level ``dds_node`` package and ``dataset``;
- ``studies``: noise study, stereo evaluation, benchmark;
- ``cli``: the ``dds`` command, one module per subcommand.

The names below are loaded on first use, so that ``import dds_model.config`` (reading a YAML file) does not load
torch.
"""

from __future__ import annotations

import os
import sys
from typing import TYPE_CHECKING, Any

# onnxruntime, when it is imported, writes a device id and an event queue under ~/.cache/Microsoft and looks up its
# telemetry host through the machine's resolver, unless ORT_DISABLE_TELEMETRY=1 is set before that import
# (``onnxruntime.disable_telemetry_events()`` afterwards does not stop it). Every package of the project (``export``,
# ``dds_node``) imports this one first, so it is set before any onnxruntime import the project makes, in library code
# and in every process it starts (Ray workers, the node's children inherit the environment). Forced, not defaulted:
# the project never runs onnxruntime with telemetry on.
# True when the caller imported onnxruntime with telemetry on before the project could switch it off (a warning is
# given when the project then creates a session: ``dds_export.ort_backend``).
ORT_IMPORTED_FIRST = "onnxruntime" in sys.modules and os.environ.get("ORT_DISABLE_TELEMETRY") != "1"
os.environ["ORT_DISABLE_TELEMETRY"] = "1"

if TYPE_CHECKING:
    from dds_model.base.errors import ConfigError, DDSError, ShapeError
    from dds_model.config import SensorConfig, load_scene, load_sensor
    from dds_model.sim.pipeline import DDSPipeline, SimResult

__all__ = [
    "ConfigError",
    "DDSError",
    "DDSPipeline",
    "SensorConfig",
    "ShapeError",
    "SimResult",
    "load_scene",
    "load_sensor",
]


def __getattr__(name: str) -> Any:
    # PEP 562: the public names resolve on first access (plain imports, no import by string).
    if name in ("ConfigError", "DDSError", "ShapeError"):
        from dds_model.base import errors

        return getattr(errors, name)
    if name in ("SensorConfig", "load_scene", "load_sensor"):
        from dds_model import config

        return getattr(config, name)
    if name in ("DDSPipeline", "SimResult"):
        from dds_model.sim import pipeline

        return getattr(pipeline, name)
    raise AttributeError(f"module 'dds_model' has no attribute {name!r}")
