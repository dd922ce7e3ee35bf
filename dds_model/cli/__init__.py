"""The ``dds`` command line (DESIGN section 5). Errors print one line and exit 2, without a traceback.

One error path: every command's expected failures (DDSError; OSError such as a read-only or vanished folder; text
that is not UTF-8; a value too large for a float or for memory) end in ``main`` as one line and exit 2; bad option
values are one line too (the parser's own errors included), checked before any work. SIGTERM is handled like SIGINT:
the work stops, temporaries are removed on the way out, and the exit status is 128 + the signal's number.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from dds_model.base.errors import DDSError

EXIT_USAGE = 2
MAX_SEED = 2**63 - 1  # torch and numpy generators take 64-bit seeds
MAX_FRAMES = 100_000  # dds simulate --frames
MAX_TILE_PX = 4096  # dds diagnose --tile: no image is larger (config.MAX_IMAGE_SIDE_PX)
# What a failure can be besides a DDSError, in a command whose inputs were all checked: the file system (a folder made
# read-only or removed meanwhile, a full disk), undecodable text, a value no float or allocation holds.
EXPECTED_ERRORS = (OSError, UnicodeError, OverflowError, RecursionError, MemoryError)


class Interrupted(KeyboardInterrupt):
    """SIGTERM (or SIGINT) during a command: raised where the work is, so every cleanup on the way out runs."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _raise_interrupted(signum, frame) -> None:
    raise Interrupted(signum)


class OneLineParser(argparse.ArgumentParser):
    """argparse with its errors in one line (``dds simulate: error: ...``) and exit 2, like every other error."""

    def error(self, message: str):
        print(f"{self.prog}: error: {' '.join(message.split())} (see {self.prog} --help)", file=sys.stderr)
        raise SystemExit(EXIT_USAGE)


def _check_bounds(args: argparse.Namespace) -> None:
    """Option values every command shares, bounded before any work (a seed of 10^23 or 10^9 frames)."""
    bounds = (
        ("seed", "--seed", 0, MAX_SEED),
        ("frames", "--frames", 1, MAX_FRAMES),
        ("tile", "--tile", 4, MAX_TILE_PX),
    )
    for dest, flag, lo, hi in bounds:
        value = getattr(args, dest, None)
        if isinstance(value, int) and not lo <= value <= hi:
            raise DDSError(f"{flag}: must be in {lo}..{hi}, got {value}")


def _error_line(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.strerror:
        where = exc.filename if exc.filename is not None else "a file"
        return f"{where}: {exc.strerror}"
    if isinstance(exc, UnicodeError):
        return f"a file is not UTF-8 text ({exc})"
    if isinstance(exc, MemoryError | OverflowError | RecursionError):
        return f"a value is too large to work with ({type(exc).__name__}: {exc})"
    return str(exc)


def _cmd_simulate(args: argparse.Namespace) -> int:
    from dds_model.base.atomic import check_outputs
    from dds_model.config import load_scene, load_sensor
    from dds_model.data.io import CAPTURE_ENTRIES
    from dds_model.data.simulate import simulate_capture

    if args.sensor is None and args.model is None:
        raise DDSError("dds simulate: give --sensor, --model, or both (they must agree)")
    scene = load_scene(args.scene)
    simulator, model = None, None
    if args.model is not None:
        from export.model_file import check_sensor_agrees, load_model

        model = load_model(args.model)
        sensor = model.sensor if args.sensor is None else check_sensor_agrees(model, args.sensor)
    else:
        sensor = load_sensor(args.sensor)
    inputs = [args.sensor, args.model, args.scene, sensor.pattern.path, *(o.mesh for o in scene.objects)]
    check_outputs([args.out], inputs, overwrite=args.overwrite, folder=True, owned=CAPTURE_ENTRIES)
    # Build the Mitsuba scene (validates meshes) and the model's renderer before creating anything on disk.
    if model is not None:
        from export.model_file import model_renderer

        backend = args.backend or ("onnxruntime" if model.onnx is not None else "torch")
        simulator = model_renderer(model, backend, scene, args.seed)
    elif args.backend == "onnxruntime":
        from export.ort_backend import OrtSimulator

        simulator = OrtSimulator(sensor, scene, args.seed)
    out = simulate_capture(sensor, scene, args.out, frames=args.frames, seed=args.seed, overwrite=args.overwrite,
                           simulator=simulator)  # fmt: skip
    print(f"wrote {args.frames} frame(s) to {out} (preview: {out / 'preview.png'})")
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    from dds_model.train.loop import run_train

    return run_train(args)


def _cmd_node(args: argparse.Namespace) -> int:
    from dds_node.node import run_node

    return run_node(args.launch)


def _cmd_export(args: argparse.Namespace) -> int:
    from export.onnx_export import run_export

    return run_export(args)


def _cmd_bench(args: argparse.Namespace) -> int:
    from dds_model.studies.bench import run_bench

    return run_bench(args)


def _cmd_noise_study(args: argparse.Namespace) -> int:
    from dds_model.studies.noise_study import run_noise_study_cli

    return run_noise_study_cli(args)


def _cmd_stereo_eval(args: argparse.Namespace) -> int:
    from dds_model.studies.stereo_eval import run_stereo_eval

    return run_stereo_eval(args)


def _cmd_diagnose(args: argparse.Namespace) -> int:
    from dds_model.diagnosis.diagnose import run_diagnose_cli

    _check_diagnose_inputs(args)
    return run_diagnose_cli(args)


def _cmd_optimize(args: argparse.Namespace) -> int:
    from dds_model.inverse.optimize import run_optimize_cli

    return run_optimize_cli(args)


def _cmd_render_dataset(args: argparse.Namespace) -> int:
    from dds_model.dataset.run import run_render_dataset_cli

    return run_render_dataset_cli(args)


def _check_diagnose_inputs(args: argparse.Namespace) -> None:
    """What ``dds diagnose`` must refuse before its minutes of fitting: an output folder that is an input or cannot
    be written, a tile that leaves one frame no held-out part, measured depth with no pixel in the sensor's range."""
    import numpy as np

    from dds_model.base.atomic import check_outputs
    from dds_model.base.conventions import MM_PER_M
    from dds_model.config import load_sensor
    from dds_model.data.io import check_valid_depth, input_files, read_capture

    capture = read_capture(args.capture)
    sensor = load_sensor(args.sensor) if args.sensor else capture.sensor
    # diagnose itself refuses a non-empty folder; here the inputs and the folder's writability.
    check_outputs([args.out], [args.sensor, *input_files(capture)], overwrite=True, folder=True)
    longest = max(capture.sensor.width_px, capture.sensor.height_px)
    if len(capture.frames) == 1 and args.tile > longest // 2:
        raise DDSError(f"--tile: must be at most {longest // 2} px (half the image's longer side), so that the one "
                       f"frame splits into fitting and held-out tiles; got {args.tile}")  # fmt: skip
    depth = np.stack([capture.depth_mm(i) for i in range(len(capture.frames))]).astype(np.float32) / MM_PER_M
    check_valid_depth(capture, depth, sensor)


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog="dds", description="DDS: differentiable structured-light depth sensor simulation")
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("simulate", help="render a capture folder from a sensor and a scene file")
    s.add_argument("--sensor", help="sensor file (configs/sensors/*.yaml); with --model it must be the model's")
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
    s.add_argument("--overwrite", action="store_true", help="replace an existing capture folder")
    s.set_defaults(func=_cmd_simulate)

    t = sub.add_parser("train", help="fit sensor parameters to a measured capture folder")
    from dds_model.train.loop import add_train_arguments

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
    e.add_argument("--overwrite", action="store_true", help="replace an existing ONNX file")
    e.set_defaults(func=_cmd_export)

    b = sub.add_parser("bench", help="benchmark DDS side by side with OpenCV StereoBM")
    b.add_argument("--out", required=True, help="JSON file to write")
    b.add_argument("--sensor", default=None, help="sensor file (default: the Kinect V1 preset)")
    b.add_argument("--quick", action="store_true", help="small images and few repeats (CI)")
    b.add_argument("--repeats", type=int, default=None, help="timed repeats per figure")
    b.add_argument("--scaling", action="store_true", help="also sweep image size and disparities (plot)")
    b.add_argument("--overwrite", action="store_true", help="replace an existing JSON file (and plot)")
    b.set_defaults(func=_cmd_bench)

    from dds_model.studies.noise_study import add_noise_study_arguments

    ns = sub.add_parser("noise-study", help="the sensor-noise protocol of paper 4.1 against published Kinect models")
    add_noise_study_arguments(ns)
    _add_overwrite(ns, "replace an existing output folder")
    ns.set_defaults(func=_cmd_noise_study)

    from dds_model.studies.stereo_eval import add_stereo_eval_arguments

    se = sub.add_parser("stereo-eval", help="the soft matcher against StereoBM / StereoSGBM on Middlebury")
    add_stereo_eval_arguments(se)
    _add_overwrite(se, "replace an existing output folder")
    se.set_defaults(func=_cmd_stereo_eval)
    from dds_model.diagnosis.diagnose import add_diagnose_arguments

    dg = sub.add_parser("diagnose", help="what the simulation gets wrong on measured data: residuals, cause, gain")
    add_diagnose_arguments(dg)
    dg.set_defaults(func=_cmd_diagnose)

    from dds_model.inverse.optimize import add_optimize_arguments

    op = sub.add_parser("optimize", help="solve an inverse problem through the simulator (scene pose, paper 4.3)")
    add_optimize_arguments(op)
    op.set_defaults(func=_cmd_optimize)

    from dds_model.dataset.run import add_render_dataset_arguments

    rd = sub.add_parser("render-dataset", help="render a labelled dataset of many scenes and views on Ray (shards)")
    add_render_dataset_arguments(rd)
    rd.set_defaults(func=_cmd_render_dataset)
    return p


def _add_overwrite(parser: argparse.ArgumentParser, help_text: str) -> None:
    if not any("--overwrite" in a.option_strings for a in parser._actions):
        parser.add_argument("--overwrite", action="store_true", help=help_text)


def main(argv: list[str] | None = None) -> int:
    main_thread = threading.current_thread() is threading.main_thread()  # only there can a handler be set
    previous = signal.signal(signal.SIGTERM, _raise_interrupted) if main_thread else None  # the node sets its own
    try:
        try:
            args = build_parser().parse_args(argv)
        except SystemExit as exc:  # --help (0), or a bad option already printed in one line (2)
            return int(exc.code or 0)
        _check_bounds(args)
        return args.func(args)
    except DDSError as exc:
        print(f"dds: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return EXIT_USAGE
    except EXPECTED_ERRORS as exc:
        print(f"dds: error: {' '.join(_error_line(exc).split())[:300]}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt as exc:
        signum = exc.signum if isinstance(exc, Interrupted) else signal.SIGINT
        print(f"dds: interrupted ({signal.Signals(signum).name})", file=sys.stderr)
        return 128 + signum
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
