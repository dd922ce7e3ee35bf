"""``dds simulate``: render a capture folder from a sensor (or a trained model) and a scene file."""

from __future__ import annotations

import argparse

from dds_model.base.errors import DDSError
from dds_model.cli.common import SENSOR_HELP, sensor_file


def add_parser(subparsers) -> argparse.ArgumentParser:
    s = subparsers.add_parser("simulate", help="render a capture folder from a sensor and a scene file")
    s.add_argument("--sensor", type=sensor_file, help=f"{SENSOR_HELP}; with --model it must be the model's")
    s.add_argument("--model", help="a dds train checkpoint or a dds export ONNX file (its sensor from its metadata)")
    s.add_argument(
        "--backend",
        choices=("torch", "onnxruntime"),
        default=None,
        help="what runs matching and post-processing (default: onnxruntime for an ONNX model, else torch)",
    )
    s.add_argument("--scene", required=True, help="scene file (configs/scenes/*.yaml)")
    s.add_argument("--out", required=True, help="capture folder to create")
    s.add_argument("--frames", type=int, default=1, help="number of frames (default 1)")
    s.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    s.add_argument("--color", action="store_true",
                   help="also render the sensor's colour camera (rgb/, depth_registered/; on when the sensor file "
                        "sets color.enabled)")  # fmt: skip
    s.add_argument("--overwrite", action="store_true", help="replace an existing capture folder")
    return s


def run(args: argparse.Namespace) -> int:
    from dds_model.base.atomic import check_outputs
    from dds_model.config import load_scene, load_sensor
    from dds_model.config.inputs import read_files
    from dds_model.data.io import CAPTURE_ENTRIES
    from dds_model.data.simulator import simulate_capture

    if args.sensor is None and args.model is None:
        raise DDSError("dds simulate: give --sensor, --model, or both (they must agree)")
    scene = load_scene(args.scene)
    simulator, model = None, None
    if args.model is not None:
        from dds_export.model_file import check_sensor_agrees, load_model

        model = load_model(args.model)
        sensor = model.sensor if args.sensor is None else check_sensor_agrees(model, args.sensor)
    else:
        sensor = load_sensor(args.sensor)
    if args.color:
        sensor = sensor.with_color()
    inputs = read_files(args.sensor, args.model, sensor, scene)
    check_outputs([args.out], inputs, overwrite=args.overwrite, folder=True, owned=CAPTURE_ENTRIES)
    # Build the Mitsuba scene (validates meshes) and the model's renderer before creating anything on disk.
    if model is not None:
        from dds_export.model_file import model_renderer

        backend = args.backend or ("onnxruntime" if model.onnx is not None else "torch")
        simulator = model_renderer(model, backend, scene, args.seed, sensor)  # sensor: with --color's camera on
    elif args.backend == "onnxruntime":
        from dds_export.ort_backend import OrtSimulator

        simulator = OrtSimulator(sensor, scene, args.seed)
    out = simulate_capture(sensor, scene, args.out, frames=args.frames, seed=args.seed, overwrite=args.overwrite,
                           simulator=simulator)  # fmt: skip
    colour = f", {out / 'preview_color.png'}" if sensor.color.enabled else ""
    print(f"wrote {args.frames} frame(s) to {out} (preview: {out / 'preview.png'}{colour})")
    return 0
