"""The ``dds`` command line (DESIGN section 5). Errors print one line and exit 2, without a traceback."""

from __future__ import annotations

import argparse
import sys

from dds_model.errors import DDSError

EXIT_USAGE = 2


def _cmd_simulate(args: argparse.Namespace) -> int:
    from dds_model.config import load_scene, load_sensor
    from dds_model.simulate import simulate_capture

    if args.frames < 1:
        raise DDSError(f"--frames: must be >= 1, got {args.frames}")
    sensor = load_sensor(args.sensor)
    scene = load_scene(args.scene)
    # Build the Mitsuba scene (validates meshes) before creating anything on disk.
    out = simulate_capture(sensor, scene, args.out, frames=args.frames, seed=args.seed)
    print(f"wrote {args.frames} frame(s) to {out} (preview: {out / 'preview.png'})")
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    from dds_model.train import run_train

    return run_train(args)


def _cmd_node(args: argparse.Namespace) -> int:
    from dds_node.node import run_node

    return run_node(args.launch)


def _cmd_export(args: argparse.Namespace) -> int:
    from export.onnx_export import run_export

    return run_export(args)


def _cmd_bench(args: argparse.Namespace) -> int:
    from export.bench import run_bench

    return run_bench(args)


def _cmd_noise_study(args: argparse.Namespace) -> int:
    from dds_model.noise_study import run_noise_study_cli

    return run_noise_study_cli(args)


def _cmd_stereo_eval(args: argparse.Namespace) -> int:
    from dds_model.stereo_eval import run_stereo_eval

    return run_stereo_eval(args)


def _cmd_diagnose(args: argparse.Namespace) -> int:
    from dds_model.diagnose import run_diagnose_cli

    return run_diagnose_cli(args)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="dds", description="DDS: differentiable structured-light depth sensor simulation")
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("simulate", help="render a capture folder from a sensor and a scene file")
    s.add_argument("--sensor", required=True, help="sensor file (configs/sensors/*.yaml)")
    s.add_argument("--scene", required=True, help="scene file (configs/scenes/*.yaml)")
    s.add_argument("--out", required=True, help="capture folder to create")
    s.add_argument("--frames", type=int, default=1, help="number of frames (default 1)")
    s.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    s.set_defaults(func=_cmd_simulate)

    t = sub.add_parser("train", help="fit sensor parameters to a measured capture folder")
    from dds_model.train import add_train_arguments

    add_train_arguments(t)
    t.set_defaults(func=_cmd_train)

    n = sub.add_parser("node", help="run the virtual depth camera from a launch file")
    n.add_argument("--launch", required=True, help="launch file (launch/*.yaml)")
    n.set_defaults(func=_cmd_node)

    e = sub.add_parser("export", help="export matching + post-processing to ONNX")
    e.add_argument("checkpoint", nargs="?", help="checkpoint written by dds train")
    e.add_argument("--sensor", help="sensor file, instead of a checkpoint")
    e.add_argument("--out", required=True, help="ONNX file to write")
    e.add_argument("--opset", type=int, default=17, help="ONNX opset (default 17)")
    e.set_defaults(func=_cmd_export)

    b = sub.add_parser("bench", help="benchmark DDS side by side with OpenCV StereoBM")
    b.add_argument("--out", required=True, help="JSON file to write")
    b.add_argument("--sensor", default=None, help="sensor file (default: the Kinect V1 preset)")
    b.add_argument("--quick", action="store_true", help="small images and few repeats (CI)")
    b.add_argument("--repeats", type=int, default=None, help="timed repeats per figure")
    b.add_argument("--scaling", action="store_true", help="also sweep image size and disparities (plot)")
    b.set_defaults(func=_cmd_bench)

    from dds_model.noise_study import add_noise_study_arguments

    ns = sub.add_parser("noise-study", help="the sensor-noise protocol of paper 4.1 against published Kinect models")
    add_noise_study_arguments(ns)
    ns.set_defaults(func=_cmd_noise_study)

    from dds_model.stereo_eval import add_stereo_eval_arguments

    se = sub.add_parser("stereo-eval", help="the soft matcher against StereoBM / StereoSGBM on Middlebury")
    add_stereo_eval_arguments(se)
    se.set_defaults(func=_cmd_stereo_eval)
    from dds_model.diagnose import add_diagnose_arguments

    dg = sub.add_parser("diagnose", help="what the simulation gets wrong on measured data: residuals, cause, gain")
    add_diagnose_arguments(dg)
    dg.set_defaults(func=_cmd_diagnose)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except DDSError as exc:
        print(f"dds: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("dds: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
