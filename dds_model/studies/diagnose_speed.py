"""How long ``dds diagnose`` takes on a real-size capture: the paper's Kinect V1 at 640 x 480 (or 1/scale), N frames
of the diagnosis scenarios' room turning 12 deg and moving 10 cm across the frames, an effect applied with numpy.

The hidden effects (``SPEED_HIDDEN``, applied by ``scenarios.apply_in_numpy`` to the depth PNGs): a depth scale 1.02;
lens distortion k1 0.015 as a radial disparity field; the device's 1/8 px disparity lattice (offset 0.05 px; the
steps are per px of the full-size image, scaled with ``scale``); a time ramp of the depth scale, 0.02 / min; a
radial depth field, z (1 + 0.02 r^2) with r the normalised image radius. A benchmark, not a test: the time depends
on the machine and on what else runs on it (``examples/diagnose_speed.py`` prints it with the load average).
"""

from __future__ import annotations

import math
import os
import shutil
import time
from pathlib import Path

import numpy as np
import torch

from dds_model.config import load_sensor, save_sensor
from dds_model.config.rescale import scaled_sensor
from dds_model.data.simulator import simulate_capture
from dds_model.diagnosis.diagnose import diagnose
from dds_model.diagnosis.scenarios import FRAME_PERIOD_NS, apply_in_numpy, scene

SPEED_HIDDEN = {
    "depth_scale": {"scale": 1.02},
    "lens_distortion": {"k1": 0.015},
    "disparity_quantization": {"steps_per_px": 8, "offset_px": 0.05},
    "temporal_drift": {"rate_per_min": 0.02},
    "radial_field": {"k": 0.02},
}
# What each hidden effect should be named as ("radial_field" is a smooth multiplier no single extension is: the
# depth field's knots or a radial distortion both describe it).
EXPECTED = {"radial_field": ("depth_distortion_field", "lens_distortion")}


def speed_poses(n: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` camera poses turning from -6 to +6 deg and moving from -5 to +5 cm along x."""
    out = []
    for i in range(n):
        yaw = math.radians(-6 + 12 * i / max(n - 1, 1))
        c, s = math.cos(yaw), math.sin(yaw)
        out.append((np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]), np.array([0.1 * i / max(n - 1, 1) - 0.05, 0, 0])))
    return out


def effect_parameters(effect: str, scale: int) -> dict:
    """SPEED_HIDDEN's parameters of ``effect`` at 1/``scale`` resolution (a lattice keeps its depth values)."""
    p = SPEED_HIDDEN[effect]
    if effect == "disparity_quantization":
        return {"steps_per_px": p["steps_per_px"] * scale, "offset_px": p["offset_px"] / scale}
    return p


def diagnose_speed(
    out: Path, preset: str | Path, scale: int = 1, frames: int = 8, effect: str = "depth_scale", nuisance: bool = False
) -> str:
    """Simulate the capture by ``preset``'s sensor (a sensor file; at 1/``scale`` size) into ``out``/data, hide
    ``effect``, diagnose into ``out``/report (``out`` replaced); returns one line: the times, the thread count, the
    load average before and after, and what was found (``measure_diagnose``'s figures)."""
    m = measure_diagnose(out, preset, scale, frames, effect, nuisance)
    return (f"{m['image'][0]} x {m['image'][1]}, {frames} frames, torch threads {m['torch_threads']}, "
            f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}: simulate {m['simulate_s']:.0f} s, diagnose "
            f"{m['diagnose_s']:.0f} s (load average {m['load_before']:.1f} before, {m['load_after']:.1f} after, "
            f"{m['load_after_5min']:.1f} over 5 min); hidden: {effect} {SPEED_HIDDEN[effect]}; cause {m['cause']} "
            f"({'right' if m['right'] else 'WRONG'}), named {m['named']}, nuisance {m['nuisance']}")  # fmt: skip


def measure_diagnose(
    out: Path, preset: str | Path, scale: int = 1, frames: int = 8, effect: str = "depth_scale", nuisance: bool = False
) -> dict:
    """``diagnose_speed``'s run as figures: {"image", "frames", "effect", "simulate_s", "diagnose_s", "cause",
    "right", "named", "nuisance", "torch_threads", "load_before", "load_after", "load_after_5min"}."""
    shutil.rmtree(out, ignore_errors=True)
    sensor = load_sensor(preset)
    if scale > 1:
        sensor = scaled_sensor(sensor, scale, scale_lattice=True)
    t0 = time.monotonic()
    data = simulate_capture(sensor, scene(), out / "data", poses=speed_poses(frames), seed=1,
                            stamps_ns=[i * FRAME_PERIOD_NS for i in range(frames)])  # fmt: skip
    save_sensor(sensor, data / "sensor.yaml")
    apply_in_numpy(data, effect, effect_parameters(effect, scale), sensor)
    t1 = time.monotonic()
    load0 = os.getloadavg()
    result = diagnose(data, out / "report", nuisance=nuisance)
    t2 = time.monotonic()
    load1 = os.getloadavg()
    return {"image": [sensor.width_px, sensor.height_px], "frames": frames, "effect": effect,
            "simulate_s": round(t1 - t0, 1), "diagnose_s": round(t2 - t1, 1), "cause": result.cause,
            "right": result.cause in EXPECTED.get(effect, (effect,)),
            "named": [(n["effect"], n["parameters"]) for n in result.named],
            "nuisance": (result.nuisance or {}).get("parameters"), "torch_threads": torch.get_num_threads(),
            "load_before": load0[0], "load_after": load1[0], "load_after_5min": load1[1]}  # fmt: skip
