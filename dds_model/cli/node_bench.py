"""``python -m dds_model.cli.node_bench``: the virtual camera node's achievable frame rate (``dds_node.bench``) for a
sensor at a few widths on one scene, per backend."""

from __future__ import annotations

import argparse
import os

from dds_model.cli.common import CONFIGS

DEFAULT_SENSOR = CONFIGS / "sensors" / "kinect_v1.yaml"
DEFAULT_SCENE = CONFIGS / "scenes" / "tabletop.yaml"


def main(argv: list[str] | None = None) -> int:
    """Errors as a traceback, like any script."""
    from dds_model.config import load_scene, load_sensor
    from dds_model.config.rescale import scaled_sensor
    from dds_node.bench import measure

    p = argparse.ArgumentParser(prog="python -m dds_model.cli.node_bench", description=__doc__.split("\n\n")[0])
    p.add_argument("--sensor", default=str(DEFAULT_SENSOR))
    p.add_argument("--scene", default=str(DEFAULT_SCENE))
    p.add_argument("--widths", default="320,640", help="image widths to measure (height keeps the aspect ratio)")
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--backends", default="torch", help="comma-separated: torch,onnxruntime")
    args = p.parse_args(argv)
    sensor, scene = load_sensor(args.sensor), load_scene(args.scene)
    for backend in args.backends.split(","):
        for w in (int(v) for v in args.widths.split(",")):
            s = scaled_sensor(sensor, width_px=w)
            r = measure(s, scene, args.seconds, backend)
            print(
                f"{backend:12s} {s.width_px}x{s.height_px}: {r.fps:.2f} fps ({1000.0 / r.fps:.0f} ms per frame, "
                f"{r.cpu_s_per_frame:.2f} CPU s per frame, {r.frames} frames; load {os.getloadavg()[0]:.1f})"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
