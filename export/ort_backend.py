"""The onnxruntime backend of the matching stage: what the pipeline (or the node) runs instead of torch's matcher.

``OrtMatcher`` exports a pipeline's matching stage in memory (or loads a ``dds export`` file) and runs it with
onnxruntime's CPU provider. ``OrtSimulator`` is ``dds_model.simulate.Simulator`` with its matching done by onnxruntime:
the capture stays in torch + Mitsuba.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch

from dds_model.pipeline import DDSPipeline
from dds_model.simulate import Frame, Simulator
from export.onnx_export import export_onnx, input_names


def session_options(threads: int | None = None) -> ort.SessionOptions:
    """CPU session options: all graph optimisations; intra-op threads = the machine's cores unless given; no spinning.

    onnxruntime's intra-op threads busy-wait after each run by default: on 2 cores that starves the capture and torch
    stages between runs (a full frame after an onnxruntime run: 194 ms spinning, 143 ms not; the run itself is as fast).
    """
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    if threads is not None:
        so.intra_op_num_threads = threads
    so.log_severity_level = 3
    return so


class OrtMatcher:
    """Runs an exported matching stage.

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
        self.metadata = dict(self.session.get_modelmeta().custom_metadata_map)

    def __call__(self, ir, shadow, depth_clean=None) -> np.ndarray:
        """depth (B, 1, H, W) float32 metres, 0 invalid, from (B, 1, H, W) arrays or tensors."""
        feeds = {"ir": ir, "shadow": shadow, "depth_clean": depth_clean}
        feed = {}
        for name in self.inputs:
            x = feeds[name]
            if x is None:
                raise ValueError(f"the exported model needs input {name!r}")
            x = x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)
            feed[name] = np.ascontiguousarray(x, dtype=np.float32)
        return self.session.run(["depth"], feed)[0]


class OrtSimulator(Simulator):
    """A Simulator whose matching and post-processing run in onnxruntime (capture stays torch + Mitsuba)."""

    def __init__(self, sensor, scene, seed: int = 0, threads: int | None = None):
        super().__init__(sensor, scene, seed)
        self.matcher = OrtMatcher(self.pipeline, threads)
        self.uses_depth_clean = "depth_clean" in input_names(self.pipeline)

    @torch.no_grad()
    def render(self, rotation: np.ndarray, translation: np.ndarray, time_s: float = 0.0) -> Frame:
        """As ``Simulator.render``; the exported graph has no time input (time-dependent extensions see t = 0)."""
        ir_clean, depth_clean, shadow = self.pipeline.capture_clean(
            self.scene,
            torch.as_tensor(np.asarray(rotation), dtype=torch.float32),
            torch.as_tensor(np.asarray(translation), dtype=torch.float32),
        )
        ir = self.pipeline.sensor_noise(ir_clean, self.generator)
        depth = self.matcher(ir, shadow, depth_clean if self.uses_depth_clean else None)[0, 0]
        return self.frame_from(depth, depth > 0, ir[0, 0].numpy(), depth_clean[0, 0].numpy())
