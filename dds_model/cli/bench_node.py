"""``dds bench-node``: the virtual camera node's achievable frame rate (``dds_node.bench``) for a sensor at a few
widths on one scene, per backend. Needs the ``node`` extra."""

from __future__ import annotations

import argparse
import os

from dds_model.base.errors import DDSError
from dds_model.base.extras import require
from dds_model.cli.common import KINECT_PRESET, SENSOR_HELP, TABLETOP_SCENE, sensor_file

BACKENDS = ("torch", "onnxruntime")


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("bench-node", help="the virtual camera node's achievable frame rate, per backend")
    p.add_argument("--sensor", default=str(KINECT_PRESET), type=sensor_file, help=f"{SENSOR_HELP} (default kinect_v1)")
    p.add_argument("--scene", default=str(TABLETOP_SCENE), help="scene file (default: the tabletop scene)")
    p.add_argument("--widths", default="320,640", help="image widths to measure (height keeps the aspect ratio)")
    p.add_argument("--seconds", type=float, default=20.0, help="seconds per measurement (default 20)")
    p.add_argument("--backends", default="torch", help=f"comma-separated: {','.join(BACKENDS)} (default torch)")
    return p


def run(args: argparse.Namespace) -> int:
    require("node", "dds bench-node")
    backends = args.backends.split(",")
    if not set(backends) <= set(BACKENDS):
        raise DDSError(f"--backends: each must be one of {', '.join(BACKENDS)}, got {args.backends!r}")
    try:
        widths = [int(v) for v in args.widths.split(",")]
    except ValueError:
        raise DDSError(f"--widths: comma-separated integers, got {args.widths!r}") from None
    if not args.seconds > 0 or any(w < 16 for w in widths):
        raise DDSError("--seconds must be > 0 and every --widths value at least 16")
    from dds_model.config import load_scene, load_sensor
    from dds_model.config.rescale import scaled_sensor
    from dds_node.bench import measure

    sensor, scene = load_sensor(args.sensor), load_scene(args.scene)
    for backend in backends:
        for w in widths:
            s = scaled_sensor(sensor, width_px=w)
            r = measure(s, scene, args.seconds, backend)
            print(
                f"{backend:12s} {s.width_px}x{s.height_px}: {r.fps:.2f} fps ({1000.0 / r.fps:.0f} ms per frame, "
                f"{r.cpu_s_per_frame:.2f} CPU s per frame, {r.frames} frames; load {os.getloadavg()[0]:.1f})"
            )
    return 0
