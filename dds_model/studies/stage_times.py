"""Where a frame's time goes: every stage of ``DDSPipeline`` timed on one capture, interleaved (``dds bench``'s
per-stage section, issue #32).

One frame of the scene from the world origin is split into the pipeline's public stages (``capture_stage``,
``sense_stage``, ``match_stage``, ``depth_stage``, ``post_stage``) and the capture and matching into their parts: the
camera rays alone (``trace_object_index``: the same primary trace), camera and emitter rays (``trace_camera``), the
shading (the capture less its trace), the matcher alone and the slanted re-match (``rematch_slanted``). Every part runs
in the same round-robin (``base.timing.round_robin``), so a busy second on a shared machine is charged to all of them
alike; the table gives medians and each part's share of the whole frame's median.
"""

from __future__ import annotations

import statistics
from pathlib import Path

import torch

from dds_model.base.timing import round_robin
from dds_model.config import SensorConfig, load_scene
from dds_model.sim.pipeline import DDSPipeline
from dds_model.sim.scene import MitsubaScene, trace_object_index
from dds_model.sim.slanted_rematch import rematch_slanted

# (key, label) of the table's rows, in the frame's order; "derived" rows are differences of measured ones.
ROWS = (
    ("capture_ms", "capture (capture_stage)"),
    ("camera_rays_ms", "  camera rays"),
    ("emitter_rays_ms", "  emitter (shadow) rays [trace - camera rays]"),
    ("shading_ms", "  shading [capture - trace]"),
    ("sense_ms", "sense (sense_stage: ir extensions, f_n)"),
    ("match_ms", "match (match_stage)"),
    ("spans_ms", "  each pixel's search span (zbuffer_local_px)"),
    ("matcher_ms", "  soft block matcher (within the spans)"),
    ("slanted_ms", "  slanted re-match"),
    ("depth_ms", "depth (depth_stage)"),
    ("post_ms", "post (post_stage)"),
    ("frame_ms", "whole frame (DDSPipeline.forward)"),
)


def measure(sensor: SensorConfig, scene_path: str | Path, repeats: int, tracer: str = "mitsuba") -> dict:
    """Median ms of every stage of one frame, interleaved over ``repeats`` rounds, with each one's share of the frame.

    Args:
        sensor: the sensor; scene_path: the scene file; repeats: timed rounds (after one untimed);
        tracer: the scene's tracer (``sim.scene.TRACERS``).
    Returns:
        {"ms": {key: median ms}, "share_of_frame": {key: ms / frame ms}, "window": the search window, "repeats"}.
    """
    pipe = DDSPipeline(sensor).eval()
    scene = MitsubaScene(load_scene(scene_path), tracer=tracer)
    eye, zero = torch.eye(3), torch.zeros(3)
    rays = pipe.capture.rays_optical.reshape(-1, 3)
    m = sensor.matching
    with torch.no_grad():
        cap = pipe.capture_stage(scene, eye, zero)
        sensed = pipe.sense_stage(cap, torch.Generator().manual_seed(0))
        window = pipe.search_window(cap.depth_clean)
        spans = pipe.search_spans(cap.depth_clean)
        refs = pipe.references(pipe.capture)
        first = pipe.matcher(sensed.ir, refs, window, spans)
        matched = pipe.match_stage(sensed, window)
        depth = pipe.depth_stage(matched)

    def slanted():
        return rematch_slanted(sensed.ir, refs, first.disparity, first.valid, first.peak, pipe.d_min,
                               sensor.block_size_px, m.slope_window_px, pipe.matcher.beta, m.window_px, m.min_zncc,
                               m.eps)  # fmt: skip

    fns = {
        "capture_ms": lambda: pipe.capture_stage(scene, eye, zero),
        "camera_rays_ms": lambda: trace_object_index(scene, rays, eye, zero),
        "trace_ms": lambda: scene.trace_camera(rays, eye, zero, sensor.baseline_m),
        "sense_ms": lambda: pipe.sense_stage(cap, torch.Generator().manual_seed(0)),
        "match_ms": lambda: pipe.match_stage(sensed, window),
        "spans_ms": lambda: pipe.search_spans(cap.depth_clean),
        "matcher_ms": lambda: pipe.matcher(sensed.ir, refs, window, spans),
        "depth_ms": lambda: pipe.depth_stage(matched),
        "post_ms": lambda: pipe.post_stage(depth, sensed, torch.Generator().manual_seed(0)),
        "frame_ms": lambda: pipe(scene, eye, zero, generator=torch.Generator().manual_seed(0)),
    }
    if m.slanted_rematch:
        fns["slanted_ms"] = slanted
    if spans is None:
        del fns["spans_ms"]
    with torch.no_grad():
        _, times = round_robin(list(fns.values()), repeats)
    ms = {k: statistics.median(t) for k, t in zip(fns, times, strict=True)}
    ms["emitter_rays_ms"] = max(ms["trace_ms"] - ms["camera_rays_ms"], 0.0)
    ms["shading_ms"] = max(ms["capture_ms"] - ms["trace_ms"], 0.0)
    share = {k: v / ms["frame_ms"] for k, v in ms.items()}
    return {"ms": ms, "share_of_frame": share, "window": list(window), "repeats": repeats, "tracer": tracer,
            "torch_threads": torch.get_num_threads()}  # fmt: skip


def table(result: dict) -> str:
    """The section ``dds bench`` prints: one row per stage, ms and share of the frame."""
    ms, share = result["ms"], result["share_of_frame"]
    lines = [
        f"Where a frame's time goes (medians of {result['repeats']} interleaved rounds, {result['tracer']} tracer, "
        f"{result['torch_threads']} torch threads; [..]: differences of medians)",
        "",
        "| stage | ms | share of the frame |",
        "|---|---:|---:|",
    ]
    for key, label in ROWS:
        if key in ms:
            lines.append(f"| {label} | {ms[key]:.1f} | {100 * share[key]:.0f} % |")
    return "\n".join(lines)
