"""The onnxruntime backend of the stages after the IR stage: what the pipeline (or the node) runs instead of torch's.

``OrtMatcher`` exports a pipeline's ``after_sensing`` in memory (or loads a ``dds export`` file) and runs it with
onnxruntime's CPU provider; its ``after_sensing`` has the torch method's signature, so ``DDSPipeline.run`` orders the
stages for both backends. ``OrtSimulator`` is ``dds_model.data.simulator.Simulator`` with those stages in onnxruntime:
the capture and the IR stage (extensions, noise) stay in torch + Mitsuba.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch

import dds_model
from dds_export.onnx_export import export_onnx
from dds_model.config import SceneConfig, SensorConfig
from dds_model.data.simulator import Simulator
from dds_model.sim.pipeline import DDSPipeline, Sensed, SimResult


def session_options(threads: int | None = None) -> ort.SessionOptions:
    """CPU session options: all graph optimisations; intra-op threads = the machine's cores unless given; no spinning.

    onnxruntime's intra-op threads busy-wait after each run by default: on 2 cores that starves the capture and torch
    stages between runs (a full frame after an onnxruntime run: 194 ms spinning, 143 ms not; the run itself is as fast).
    """
    if dds_model.ORT_IMPORTED_FIRST:
        warnings.warn(
            "onnxruntime was imported before dds_model, so its telemetry is on in this process: set "
            "ORT_DISABLE_TELEMETRY=1 before importing onnxruntime, or import dds_model first",
            stacklevel=2,
        )
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    if threads is not None:
        so.intra_op_num_threads = threads
    so.log_severity_level = 3
    return so


def _array(x, dtype) -> np.ndarray:
    x = x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)
    return np.ascontiguousarray(x, dtype=dtype)


class OrtMatcher:
    """Runs an exported ``after_sensing`` graph.

    Args:
        model: an ONNX model path or bytes, or a DDSPipeline to export in memory.
        threads: intra-op threads (default: onnxruntime's, the core count).
    """

    def __init__(self, model: DDSPipeline | str | Path | bytes, threads: int | None = None):
        if isinstance(model, DDSPipeline):
            model = export_onnx(model).SerializeToString()
        elif isinstance(model, str | Path):
            model = Path(model).read_bytes()
        self.session = ort.InferenceSession(model, session_options(threads), providers=["CPUExecutionProvider"])
        self.inputs = [i.name for i in self.session.get_inputs()]
        self.outputs = [o.name for o in self.session.get_outputs()]
        self.metadata = dict(self.session.get_modelmeta().custom_metadata_map)
        self.shifts = int(self.metadata.get("dds.shifts", 0)) or None

    def run(self, ir, shadow, depth_clean=None, window=None, time_s=None) -> dict[str, np.ndarray]:
        """Every output of the graph by name, from (B, 1, H, W) arrays or tensors, an optional (first shift, shifts)
        window (default: the full range) and optional (B,) seconds (default 0). ``depth_clean`` is needed by the conv
        post-process; for a sensor's per-pixel search spans it is optional (none: the whole window everywhere). A graph
        without a window or time input (an older export) searches the full range at t = 0 whatever these say."""
        if window is None and "window" in self.inputs:
            if self.shifts is None:
                raise ValueError("the exported model has a window input but no dds.shifts metadata; give window")
            window = (0, self.shifts)
        if time_s is None:
            time_s = np.zeros(np.shape(ir)[0], np.float32)
        if depth_clean is None and "depth_clean" in self.inputs and self.metadata.get("dds.postprocess") != "conv":
            # Read only for the per-pixel search spans (matching.zbuffer_local_px): without a z-buffer (real IR
            # images) every pixel searches the whole window, as torch's does without one.
            depth_clean = np.zeros(np.shape(ir), np.float32)
        if window is not None and self.shifts is not None:
            first, count = (int(v) for v in window)
            if not (0 <= first and 1 <= count and first + count <= self.shifts):
                raise ValueError(f"window {first, count}: must lie within the model's 0 .. {self.shifts - 1} shifts")
        feeds = {"ir": ir, "shadow": shadow, "depth_clean": depth_clean, "window": window, "time_s": time_s}
        feed = {}
        for name in self.inputs:
            x = feeds.get(name)
            if x is None:
                raise ValueError(f"the exported model needs input {name!r}")
            feed[name] = _array(x, np.int64 if name == "window" else np.float32)
        return dict(zip(self.outputs, self.session.run(self.outputs, feed), strict=True))

    def __call__(self, ir, shadow, depth_clean=None, window=None, time_s=None) -> np.ndarray:
        """depth (B, 1, H, W) float32 metres, 0 invalid (see ``run``)."""
        return self.run(ir, shadow, depth_clean, window, time_s)["depth"]

    def after_sensing(self, sensed: Sensed, window=None, time_s=None, generator=None) -> SimResult:
        """``DDSPipeline.after_sensing`` in onnxruntime (an exported post-process draws no noise: no generator)."""
        ran = self.run(sensed.ir, sensed.shadow, sensed.depth_clean, window, time_s)
        out = {k: torch.from_numpy(v) for k, v in ran.items()}
        depth = out["depth"]
        valid = out["valid"] if "valid" in out else depth > 0
        zeros = torch.zeros_like(depth)
        return SimResult(depth, valid, sensed.ir, sensed.depth_clean, sensed.shadow, out.get("disparity", zeros),
                         out.get("peak", zeros))  # fmt: skip


class OrtSimulator(Simulator):
    """A Simulator whose matching, depth and post-processing run in onnxruntime (capture stays torch + Mitsuba).

    Args:
        sensor, scene, seed: as Simulator.
        threads: onnxruntime intra-op threads.
        pipeline: the (trained) pipeline to render with (default: the sensor's nominal one).
        model: an exported graph (path or bytes) of ``pipeline`` to run (default: ``pipeline`` exported in memory).
    """

    def __init__(
        self,
        sensor: SensorConfig,
        scene: SceneConfig,
        seed: int = 0,
        threads: int | None = None,
        pipeline: DDSPipeline | None = None,
        model: str | Path | bytes | None = None,
    ):
        super().__init__(sensor, scene, seed, pipeline)
        self.matcher = OrtMatcher(self.pipeline if model is None else model, threads)

    def run_stages(self, cap, time_s, sensed=None):
        return self.pipeline.run(cap, time_s, self.generator, self.matcher.after_sensing, sensed)
