"""The public simulation entry point shared by ``dds simulate`` and the virtual camera node.

``Simulator`` owns a sensor, a scene and a DDSPipeline and renders numpy frames from camera poses; ``simulate_capture``
renders a whole capture folder.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from dds_model.base.conventions import depth_m_to_mm_u16, matrix_to_quaternion_xyzw
from dds_model.base.progress import progress
from dds_model.config import SceneConfig, SensorConfig
from dds_model.data.io import CaptureWriter, color_preview_image, preview_image, preview_range
from dds_model.sim.color import ColorCamera, register_depth
from dds_model.sim.pipeline import Captured, DDSPipeline, Sensed, SimResult
from dds_model.sim.scene import MitsubaScene

STAMP_PERIOD_NS = 33_333_333  # frames of a static capture are stamped at 30 Hz


@dataclass(frozen=True)
class Frame:
    """One simulated frame as numpy arrays (H, W); the colour ones (H_c, W_c) when the sensor's colour camera is on."""

    depth_mm: np.ndarray  # uint16 mm, 0 invalid
    ir: np.ndarray  # float32 intensity
    gt_depth_mm: np.ndarray  # uint16 mm, noise-free, 0 where no surface
    depth_m: np.ndarray  # float32 metres, NaN invalid
    rgb: np.ndarray | None = None  # (H_c, W_c, 3) uint8 RGB of the colour camera
    registered_mm: np.ndarray | None = None  # (H_c, W_c) uint16 mm: depth_mm registered to the colour camera


@dataclass(frozen=True)
class FrameCapture:
    """``Simulator.capture``'s result: the IR camera's geometry and, with a colour camera, its image."""

    geometry: Captured
    rgb: np.ndarray | None = None
    sensed: Sensed | None = None  # the IR stage's output, drawn here where the post-process draws nothing


class Simulator:
    """Renders frames of one scene with one sensor.

    Args:
        sensor: the sensor.
        scene: the scene.
        seed: seed of the noise generator; the same seed and poses give the same frames.
        pipeline: the (trained) pipeline to render with, e.g. from a checkpoint (default: the sensor's nominal one).
    """

    def __init__(self, sensor: SensorConfig, scene: SceneConfig, seed: int = 0, pipeline: DDSPipeline | None = None):
        self.sensor = sensor
        self.scene = MitsubaScene(scene)
        self.pipeline = (DDSPipeline(sensor) if pipeline is None else pipeline).eval()
        self.generator = torch.Generator().manual_seed(int(seed))
        self.color = ColorCamera(self.scene, sensor.color) if sensor.color.enabled else None

    def run_stages(self, cap, time_s: torch.Tensor, sensed: Sensed | None = None) -> SimResult:
        """The stages after the geometry (``DDSPipeline.run``; a backend swaps what runs after the IR stage)."""
        return self.pipeline.run(cap, time_s, self.generator, sensed=sensed)

    @torch.no_grad()
    def render(self, rotation: np.ndarray, translation: np.ndarray, time_s: float = 0.0) -> Frame:
        """Render one frame from a camera pose (optical frame to world: (3, 3) rotation, (3,) translation in m) at
        ``time_s`` seconds since the capture started (used by time-dependent extensions): ``finish(capture(...))``."""
        return self.finish(self.capture(rotation, translation), time_s)

    @torch.no_grad()
    def capture(self, rotation: np.ndarray, translation: np.ndarray) -> FrameCapture:
        """The frame's geometry (``capture_stage``) and the colour camera's image: what the node computes for the next
        frame while this one is matched (``finish``). Where the post-process draws no noise, the IR stage too (its
        noise from this simulator's generator) and the search spans: the generator's draws are then the IR stage's
        alone, frame after frame in capture order, which is the frames' order (``render``; the node's worker
        captures one frame ahead, in order), so a seed gives the same frames as before."""
        pose = (torch.as_tensor(np.asarray(x), dtype=torch.float32) for x in (rotation, translation))
        sensed = None
        if self.pipeline.post.draws_noise:
            geometry = self.pipeline.capture_stage(self.scene, *pose)
        else:
            geometry, sensed = self.pipeline.sensed_capture(self.scene, *pose, self.generator)
        rgb = None if self.color is None else self.color.render(rotation, translation)
        return FrameCapture(geometry, rgb, sensed)

    @torch.no_grad()
    def finish(self, cap: FrameCapture, time_s: float = 0.0) -> Frame:
        """Everything after the geometry (``run_stages``: noise drawn from this simulator's generator, so frames
        finished in order get the same noise however their captures were scheduled)."""
        res = self.run_stages(cap.geometry, torch.tensor([float(time_s)]), cap.sensed)
        frame = self.frame_from(res.depth[0, 0].numpy(), res.valid[0, 0].numpy(), res.ir[0, 0].numpy(),
                                res.depth_clean[0, 0].numpy())  # fmt: skip
        if cap.rgb is None:
            return frame
        s = self.sensor
        registered = register_depth(frame.depth_mm, s.fx_px, s.fy_px, s.cx_px, s.cy_px, s.color)
        return dataclasses.replace(frame, rgb=cap.rgb, registered_mm=registered)

    @staticmethod
    def frame_from(depth: np.ndarray, valid: np.ndarray, ir: np.ndarray, clean: np.ndarray) -> Frame:
        """Assemble a Frame from (H, W) metres, validity, IR and noise-free depth (the conventions' conversions)."""
        return Frame(
            depth_mm=depth_m_to_mm_u16(depth, valid),
            ir=np.asarray(ir, dtype=np.float32),
            gt_depth_mm=depth_m_to_mm_u16(clean, clean > 0),
            depth_m=np.where(valid, depth, np.nan).astype(np.float32),
        )


def simulate_capture(
    sensor: SensorConfig,
    scene: SceneConfig,
    out: str | Path,
    frames: int = 1,
    seed: int = 0,
    poses=None,
    stamps_ns: list[int] | None = None,
    overwrite: bool = False,
    simulator: Simulator | None = None,
) -> Path:
    """Render ``frames`` frames into a capture folder (docs/formats.md) plus ``preview.png`` of the first frame.

    Args:
        sensor, scene: what to simulate.
        out: the folder to create (must not exist or be empty); nothing is left there if rendering fails.
        frames: number of frames.
        seed: noise seed.
        poses: optional list of (rotation (3, 3), translation (3,)); default: a static camera at the origin.
        stamps_ns: optional stamp of every frame, ns (default: 30 Hz from 0); time since the first drives
            time-dependent extensions.
        overwrite: replace an existing capture folder ``out`` (only once the new one is complete).
        simulator: what renders (default: ``Simulator(sensor, scene, seed)``; a model's, or another backend's).
    Returns:
        The folder.
    """
    sim = Simulator(sensor, scene, seed) if simulator is None else simulator
    if poses is None:
        poses = [(np.eye(3), np.zeros(3))] * frames
    if stamps_ns is None:
        stamps_ns = [i * STAMP_PERIOD_NS for i in range(len(poses))]
    if len(stamps_ns) != len(poses):
        raise ValueError(f"{len(stamps_ns)} stamps for {len(poses)} poses")
    with CaptureWriter(out, sensor, scene, overwrite=overwrite) as writer:
        for i, (rot, trans) in enumerate(progress(poses, "simulate")):
            f = sim.render(rot, trans, (stamps_ns[i] - stamps_ns[0]) * 1e-9)
            q = matrix_to_quaternion_xyzw(rot)
            writer.add(i, int(stamps_ns[i]), f.depth_mm, rot, trans, q, ir=f.ir, gt_mm=f.gt_depth_mm, rgb=f.rgb,
                       registered_mm=f.registered_mm)  # fmt: skip
            if i == 0:
                z_range = preview_range(f.depth_mm, (sensor.z_min_m, sensor.z_max_m))
                ok, png = cv2.imencode(".png", preview_image(f.ir, f.depth_mm, z_range))
                writer.write_file("preview.png", png.tobytes())
                if f.rgb is not None:
                    ok, png = cv2.imencode(".png", color_preview_image(f.rgb, f.registered_mm, z_range))
                    writer.write_file("preview_color.png", png.tobytes())
    return Path(out)
