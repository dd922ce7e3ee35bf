"""``dds bench`` (docs/bench.md): DDS side by side with OpenCV StereoBM, in one process, on the same inputs.

On one capture of the tabletop scene (Kinect V1 preset, 640 x 480 unless told otherwise) it times, as medians over
repeated runs after a warm-up: OpenCV ``StereoBM`` (block 9, the same disparity range, on the same IR / reference pair),
the torch soft matcher, the onnxruntime soft matcher, the Mitsuba capture, a full frame with each backend and with the
search restricted to the frame's z-buffer range with each backend (and what that restriction changes; every frame goes
through ``DDSPipeline.run``, onnxruntime's with its exported graph after the IR stage, whose window is an input), and
one training step (forward + backward of a depth loss through every parameter) with the process's peak memory during
it; then the whole process's peak memory. It prints a table and writes JSON with each figure, the ratios to StereoBM,
the machine's core count and its CPU (``cpu_info``: model and vector extensions; timings of the C++ kernels and of
torch's and onnxruntime's own depend on AVX2 against AVX-512).
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import resource
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

from dds_model.base.atomic import atomic_write, check_outputs
from dds_model.base.errors import DDSError
from dds_model.base.extras import missing
from dds_model.base.timing import interleaved_medians_ms, median_ms
from dds_model.config import SensorConfig, load_scene, load_sensor
from dds_model.config.inputs import read_files
from dds_model.config.rescale import scaled_sensor
from dds_model.sim.pipeline import DDSPipeline
from dds_model.sim.scene import MitsubaScene
from dds_model.studies import stage_times

QUICK_SCALE = 4  # --quick: 1/4 resolution (160 x 120 for the Kinect)
MAX_REPEATS = 1000  # --repeats
STEREOBM_DISPARITY_STEP = 16  # StereoBM's numDisparities must be a multiple of 16


def scaled(cfg: SensorConfig, scale: int) -> SensorConfig:
    """``cfg`` at 1/scale resolution with the same fields of view (f, principal point and emitter focal scaled)."""
    return cfg if scale == 1 else scaled_sensor(cfg, scale)


# The /proc/cpuinfo flags that decide which vector code runs (x86: the kernels' -march=native build, torch's and
# onnxruntime's dispatch; arm: NEON / SVE), in this order.
VECTOR_FLAGS = ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512bw", "avx512vl", "avx512_vnni", "avx512_bf16",
                "amx_tile", "asimd", "sve", "sve2")  # fmt: skip


def cpu_info(cpuinfo: str | None = None) -> dict:
    """The CPU: ``model`` (/proc/cpuinfo's first "model name", else platform.processor() or the architecture),
    ``vector_extensions`` (which of VECTOR_FLAGS its first "flags" / "Features" line holds) and ``torch_capability``
    (torch.backends.cpu.get_cpu_capability(): the vector code torch dispatches to, e.g. AVX2, AVX512).

    Args:
        cpuinfo: /proc/cpuinfo's text (default: read it; empty where it cannot be read).
    """
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            cpuinfo = ""
    fields: dict[str, str] = {}
    for line in cpuinfo.splitlines():
        key, sep, value = line.partition(":")
        if sep:
            fields.setdefault(key.strip(), value.strip())
    flags = set((fields.get("flags") or fields.get("Features") or "").split())
    return {
        "model": fields.get("model name") or platform.processor() or platform.machine(),
        "vector_extensions": [f for f in VECTOR_FLAGS if f in flags],
        "torch_capability": torch.backends.cpu.get_cpu_capability(),
    }


def cpu_line(cpu: dict) -> str:
    """One line for the tables: model, vector extensions, torch's dispatch."""
    ext = " ".join(cpu["vector_extensions"]) or "no vector extensions listed"
    return f"CPU {cpu['model']} ({ext}; torch dispatches {cpu['torch_capability']})"


def to_u8(x: np.ndarray, hi: float) -> np.ndarray:
    return (np.clip(x / hi, 0, 1) * 255).astype(np.uint8)


def stereobm_inputs(pipe: DDSPipeline, ir: torch.Tensor, refs: torch.Tensor):
    """The IR image (left) and reference I_o,0 cropped to the image (right), as uint8, and the matcher for them.

    I_c(u) = I_o(u - d) is StereoBM's convention (x_right = x_left - d) with the reference as the right image; the
    shift searched, d - d_min, runs over the same range as the soft matcher's.
    """
    cfg = pipe.cfg
    pad = refs.shape[-1] - cfg.width_px
    ref0 = refs[0, :, pad:].numpy()
    ir_np = ir[0, 0].numpy()
    left, right = to_u8(ir_np, float(np.percentile(ir_np, 99.5))), to_u8(ref0, float(np.percentile(ref0, 99.5)))
    n = -(-pipe.n_d // STEREOBM_DISPARITY_STEP) * STEREOBM_DISPARITY_STEP
    bm = cv2.StereoBM_create(numDisparities=n, blockSize=cfg.block_size_px)
    return bm, left, right


def zbuffer_sensor(sensor: SensorConfig, on: bool = True) -> SensorConfig:
    """``sensor`` with the search restricted to each frame's z-buffer range (paper 3.1.1; ``zbuffer_range: true``),
    or, ``on`` False, over the full range."""
    return sensor.replace(matching=dataclasses.replace(sensor.matching, zbuffer_range=on))


def zbuffer_changed_share(pipe: DDSPipeline, refs, cap, window) -> float:
    """What the z-buffer window costs in realism: the share of pixels whose validity changes, or whose depth moves
    by more than 1 mm, against the full search (the gross mismatches the window rules out)."""
    full_depth, full_valid, _, _ = pipe.match_with(refs, cap.ir, cap.shadow)
    zb_depth, zb_valid, _, _ = pipe.match_with(refs, cap.ir, cap.shadow, tuple(window))
    return _changed_share(full_depth, full_valid, zb_depth, zb_valid)


def local_spans_changed_share(pipe: DDSPipeline, refs, cap, window) -> float:
    """What the per-pixel search spans (``matching.zbuffer_local_px``) change against the frame's z-buffer window
    alone: the share of pixels whose validity changes or whose depth moves by more than 1 mm."""
    frame_depth, frame_valid, _, _ = pipe.match_with(refs, cap.ir, cap.shadow, tuple(window))
    local_depth, local_valid, _, _ = pipe.match_with(refs, cap.ir, cap.shadow, tuple(window), None, cap.depth_clean)
    return _changed_share(frame_depth, frame_valid, local_depth, local_valid)


def _changed_share(depth_a, valid_a, depth_b, valid_b) -> float:
    changed = (valid_a != valid_b) | ((depth_a - depth_b).abs() > 1e-3)
    return float(changed.float().mean())


def peak_rss_mb() -> float | None:
    """The process's RSS high-water mark so far (Linux: VmHWM), MB; None where it cannot be read."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def node_fps(sensor: SensorConfig, scene_path: str | Path, seconds: float) -> dict[str, float]:
    """Frames per second the virtual camera node sustains in its own frame loop (``dds_node.bench.node_loop_fps``:
    the next frame's capture overlapped, as ``overlap_capture`` does by default; every message built, none sent), at
    half and full width, both backends."""
    from dds_node.bench import node_loop_fps

    scene = load_scene(scene_path)
    out = {}
    for width in (sensor.width_px // 2, sensor.width_px):
        cfg = scaled_sensor(sensor, width_px=width)
        for backend in ("torch", "onnxruntime"):
            fps = node_loop_fps(cfg, scene, None, True, seconds=seconds, backend=backend).fps
            out[f"{cfg.width_px}x{cfg.height_px}_{backend}"] = fps
    return out


def run(
    sensor: SensorConfig, scene_path: str | Path, repeats: int, train_repeats: int, node_seconds: float = 0.0
) -> dict:
    """Every figure of the benchmark on one capture of the scene file ``scene_path`` (see the module's doc)."""
    from dds_export.ort_backend import OrtMatcher

    torch.manual_seed(0)
    pipe = DDSPipeline(sensor).eval()
    scene = MitsubaScene(load_scene(scene_path))
    eye, zero = torch.eye(3), torch.zeros(3)
    with torch.no_grad():
        cap = pipe.capture(scene, eye, zero)
        refs = pipe.references(pipe.capture)
    bm, left, right = stereobm_inputs(pipe, cap.ir, refs)

    def torch_match():
        with torch.no_grad():
            return pipe.match_with(refs, cap.ir, cap.shadow)

    def capture():
        with torch.no_grad():
            return pipe.capture(scene, eye, zero)

    def frame_torch():
        with torch.no_grad():
            return pipe(scene, eye, zero)

    zb_pipe = DDSPipeline(zbuffer_sensor(sensor)).eval()
    zb_pipe.load_state_dict(pipe.state_dict())
    full_pipe = DDSPipeline(zbuffer_sensor(sensor, False)).eval()  # frame_onnxruntime_ms: the full search
    full_pipe.load_state_dict(pipe.state_dict())

    def frame_ort(frame_pipe=full_pipe):
        # The staged API with the exported graph after the IR stage: the torch frame's stages, in its order.
        with torch.no_grad():
            return frame_pipe.run(frame_pipe.capture_stage(scene, eye, zero), after_sensing=ort_matcher.after_sensing)

    def frame_zbuffer():
        with torch.no_grad():
            return zb_pipe(scene, eye, zero)

    train_pipe = DDSPipeline(sensor)
    target = cap.depth_clean

    def train_step():
        res = train_pipe(scene, eye, zero)
        both = res.valid & (target > 0)
        loss = torch.nn.functional.huber_loss(res.depth[both], target[both], delta=0.05)
        train_pipe.zero_grad()
        loss.backward()

    # The training step first, while the process holds only what a training process holds (torch, Mitsuba, the
    # scene): the high-water mark is then the training's (memory freed later is not handed back to the system).
    out = {"train_step_ms": median_ms(train_step, train_repeats)}
    train_peak = peak_rss_mb()
    if train_peak is not None:  # Linux only; the table leaves the row out otherwise
        out["train_peak_rss_mb"] = train_peak
    ort_matcher = OrtMatcher(pipe)  # after: the export traces the torch reference's whole volume (gigabytes)
    # StereoBM and the torch stages in turn (their ratios are the headline), then onnxruntime's (seconds each).
    stages = {"stereobm_ms": lambda: bm.compute(left, right), "matcher_torch_ms": torch_match, "capture_ms": capture,
              "frame_ms": frame_torch, "frame_zbuffer_ms": frame_zbuffer}  # fmt: skip
    out |= interleaved_medians_ms(stages, max(repeats, 5))
    out |= {
        # The full search, as matcher_torch_ms's (no z-buffer given: no per-pixel spans either).
        "matcher_onnxruntime_ms": median_ms(lambda: ort_matcher(cap.ir, cap.shadow), repeats),
    }
    # The same graph (its window is an input) searching only the frame's z-buffer range, beside the full search.
    out |= interleaved_medians_ms(
        {"frame_onnxruntime_ms": frame_ort, "frame_ort_zbuffer_ms": lambda: frame_ort(zb_pipe)}, repeats
    )
    with torch.no_grad():
        out["zbuffer_window"] = list(zb_pipe.search_window(cap.depth_clean))
        out["zbuffer_changed_share"] = zbuffer_changed_share(pipe, refs, cap, out["zbuffer_window"])
        if zb_pipe.search_spans(cap.depth_clean) is not None:
            out["local_spans_changed_share"] = local_spans_changed_share(zb_pipe, refs, cap, out["zbuffer_window"])
    # getrusage's high-water mark is never reset; VmHWM counts a little differently: the larger of the two.
    out["peak_rss_mb"] = max(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, peak_rss_mb() or 0.0)
    if node_seconds > 0 and missing("node") is None:
        out["node_fps"] = node_fps(sensor, scene_path, node_seconds)
    elif node_seconds > 0:  # a core install: the node's figures need the node extra; said in the JSON and on stderr
        out["node_fps_skipped"] = f"no module {missing('node')!r}: pip install 'dds[node]'"
        print(f"dds bench: the node's frame rate skipped ({out['node_fps_skipped']})", file=sys.stderr)
    out["ratios"] = {
        "matcher_torch_vs_stereobm": out["matcher_torch_ms"] / out["stereobm_ms"],
        "matcher_onnxruntime_vs_stereobm": out["matcher_onnxruntime_ms"] / out["stereobm_ms"],
        "frame_vs_stereobm": out["frame_ms"] / out["stereobm_ms"],
    }
    out["setup"] = {
        "sensor": sensor.name,
        "image": [sensor.width_px, sensor.height_px],
        "disparities": pipe.n_d,
        "n_sub": sensor.n_sub,
        "block_px": sensor.block_size_px,
        "stereobm_num_disparities": int(bm.getNumDisparities()),
        "repeats": repeats,
        "train_repeats": train_repeats,
        "cores": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
        "cpu": cpu_info(),
        "torch": torch.__version__,
        "opencv": cv2.__version__,
    }
    return out


TABLE_ROWS = [
    ("OpenCV StereoBM", "stereobm_ms"),
    ("soft matcher, torch", "matcher_torch_ms"),
    ("soft matcher, onnxruntime", "matcher_onnxruntime_ms"),
    ("Mitsuba capture", "capture_ms"),
    ("full frame, torch", "frame_ms"),
    ("full frame, onnxruntime matcher", "frame_onnxruntime_ms"),
    ("full frame, torch, z-buffer search window", "frame_zbuffer_ms"),
    ("full frame, onnxruntime, z-buffer search window", "frame_ort_zbuffer_ms"),
    ("training step (fwd + bwd)", "train_step_ms"),
]


def local_spans_note(result: dict) -> str:
    """The table's words on what each pixel's own span changes (a sensor with ``zbuffer_local_px``), or nothing."""
    if "local_spans_changed_share" not in result:
        return ""
    share = 100 * result["local_spans_changed_share"]
    return f"; each pixel's own z-buffer span (zbuffer_local_px) a further {share:.3f} %"


def table(result: dict) -> str:
    """The markdown table of the README and docs/bench.md."""
    s = result["setup"]
    lines = [
        f"{s['sensor']} {s['image'][0]} x {s['image'][1]}, {s['disparities']} disparities x n_sub {s['n_sub']}, "
        f"block {s['block_px']}; {s['cores']} cores ({s['machine']}); medians of {s['repeats']} runs",
        cpu_line(s["cpu"]),
        f"z-buffer window: shifts {result['zbuffer_window'][0]} .. "
        f"{result['zbuffer_window'][0] + result['zbuffer_window'][1] - 1} of {s['disparities']}; it changes "
        f"{100 * result['zbuffer_changed_share']:.2f} % of the pixels (validity, or depth by > 1 mm) against the full "
        "search" + local_spans_note(result),
        "",
        "| stage | ms | x StereoBM |",
        "|---|---:|---:|",
    ]
    for label, key in TABLE_ROWS:
        lines.append(f"| {label} | {result[key]:.1f} | {result[key] / result['stereobm_ms']:.1f} |")
    if "train_peak_rss_mb" in result:
        lines.append(f"| peak memory (RSS) during the training steps | {result['train_peak_rss_mb']:.0f} MB | |")
    lines.append(f"| peak memory (RSS), the whole benchmark | {result['peak_rss_mb']:.0f} MB | |")
    for key, fps in result.get("node_fps", {}).items():
        size, backend = key.split("_", 1)
        lines.append(f"| dds node, {size}, {backend} | {fps:.2f} fps | |")
    return "\n".join(lines)


SCALING_SIZES = ((320, 240), (640, 480), (1280, 960))  # at SCALING_BASE_DISPARITIES
SCALING_DISPARITIES = (48, 97, 194)  # at 640 x 480
SCALING_BASE_DISPARITIES = 97
SCALING_TRUE_SHIFT = 0.4  # the synthetic scene's disparity, as a share of the searched range


def scaling_inputs(width: int, height: int, n_d: int, block: int, n_sub: int, seed: int = 0):
    """A synthetic matched pair: a sparse-dot texture (as a speckle pattern) as references, shifted and noisy as I_c.

    Returns ir (1, 1, H, W) and refs (n_sub, H, W + P), float32; reference i is the texture shifted by i / n_sub px.
    """
    from dds_model.sim.matching_torch import reference_padding

    g = torch.Generator().manual_seed(seed)
    pad = reference_padding(n_d, block)
    dots = (torch.rand(height, width + pad + 2, generator=g) < 0.08).float()
    tex = torch.nn.functional.avg_pool2d(dots[None, None], 3, stride=1, padding=1)[0, 0] + 0.05
    view = tex[:, 1 : 1 + width + pad]
    refs = torch.stack([(1 - i / n_sub) * view + (i / n_sub) * tex[:, : width + pad] for i in range(n_sub)])
    shift = int(SCALING_TRUE_SHIFT * n_d)
    ir = view[:, pad - shift : pad - shift + width][None, None]
    return (ir + 0.02 * torch.rand(ir.shape, generator=g)).contiguous(), refs.contiguous()


def scaling(sensor: SensorConfig, repeats: int) -> dict:
    """The fused torch matcher and StereoBM (same images, same range) over image sizes and disparity counts."""
    from dds_model.sim.matching_kernels import fast_soft_block_match

    m = sensor.matching
    cases = [(w, h, SCALING_BASE_DISPARITIES) for w, h in SCALING_SIZES]
    cases += [(640, 480, n) for n in SCALING_DISPARITIES if n != SCALING_BASE_DISPARITIES]
    rows = []
    for w, h, n_d in cases:
        ir, refs = scaling_inputs(w, h, n_d, sensor.block_size_px, sensor.n_sub)
        pad = refs.shape[-1] - w
        left, right = to_u8(ir[0, 0].numpy(), 1.0), to_u8(refs[0, :, pad:].numpy(), 1.0)
        n16 = -(-n_d // STEREOBM_DISPARITY_STEP) * STEREOBM_DISPARITY_STEP
        bm = cv2.StereoBM_create(numDisparities=n16, blockSize=sensor.block_size_px)

        def fast(ir=ir, refs=refs, n_d=n_d):
            with torch.no_grad():
                return fast_soft_block_match(ir, refs, 10, n_d, sensor.block_size_px, sensor.beta, m.min_zncc, m.eps,
                                             0, m.window_px)  # fmt: skip

        row = {"width": w, "height": h, "disparities": n_d, "stereobm_disparities": n16}
        pair = {"stereobm_ms": lambda bm=bm, left=left, right=right: bm.compute(left, right), "matcher_torch_ms": fast}
        row |= interleaved_medians_ms(pair, max(repeats, 5))
        row["ratio"] = row["matcher_torch_ms"] / row["stereobm_ms"]
        row["torch_ns_per_entry"] = row["matcher_torch_ms"] * 1e6 / (w * h * n_d * sensor.n_sub)
        rows.append(row)
    return {"rows": rows, "n_sub": sensor.n_sub, "block_px": sensor.block_size_px, "repeats": repeats}


def plot_scaling(result: dict, out: Path) -> Path:
    """Two panels: time against pixels (97 disparities) and against disparities (640 x 480), both matchers."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = result["rows"]
    by_size = sorted((r for r in rows if r["disparities"] == SCALING_BASE_DISPARITIES), key=lambda r: r["width"])
    by_disp = sorted((r for r in rows if (r["width"], r["height"]) == (640, 480)), key=lambda r: r["disparities"])
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, sel, x_of, label in (
        (axes[0], by_size, lambda r: r["width"] * r["height"] / 1e6, "megapixels (97 disparities)"),
        (axes[1], by_disp, lambda r: r["disparities"], "disparities (640 x 480)"),
    ):
        xs = [x_of(r) for r in sel]
        for key, name in (("matcher_torch_ms", "DDS soft matcher (fused, torch)"), ("stereobm_ms", "OpenCV StereoBM")):
            ax.plot(xs, [r[key] for r in sel], "o-", label=name)
        ax.set_xlabel(label)
        ax.set_ylabel("ms (median)")
        ax.grid(alpha=0.3)
    axes[0].legend()
    fig.suptitle(f"matching time, n_sub {result['n_sub']}, block {result['block_px']}, {os.cpu_count()} cores")
    fig.tight_layout()
    atomic_write(out, lambda tmp: fig.savefig(tmp, dpi=100))
    plt.close(fig)
    return out


def scaling_table(result: dict) -> str:
    lines = ["| image | disparities | StereoBM ms | soft matcher ms | x StereoBM | ns / volume entry |",
             "|---|---:|---:|---:|---:|---:|"]  # fmt: skip
    for r in result["rows"]:
        lines.append(f"| {r['width']} x {r['height']} | {r['disparities']} | {r['stereobm_ms']:.1f} | "
                     f"{r['matcher_torch_ms']:.1f} | {r['ratio']:.1f} | {r['torch_ns_per_entry']:.2f} |")  # fmt: skip
    return "\n".join(lines)


@dataclasses.dataclass(frozen=True)
class BenchOptions:
    """What ``dds bench`` is asked to do."""

    out: str | Path  # the JSON file to write
    sensor: str | Path  # the sensor file (the command's default: the Kinect V1 preset)
    scene: str | Path  # the scene file every figure is measured on (the command's: the tabletop)
    quick: bool = False  # 1/QUICK_SCALE resolution and few repeats (CI)
    repeats: int | None = None  # timed repeats per figure, 1..MAX_REPEATS; None: 2 with ``quick``, else 5
    scaling: bool = False  # also sweep image size and disparities (never with ``quick``)
    plot: str | Path | None = None  # where the sweep's plot goes; needed with ``scaling``
    overwrite: bool = False  # replace an existing JSON file (and plot)
    diagnose: bool = False  # also time ``dds diagnose`` on an 8-frame capture at the sensor's size (minutes)


def check_bench_outputs(opts: BenchOptions, sensor: SensorConfig, scaling_plot: bool) -> None:
    """The JSON file (and plot) may be written: not an input, replaced only with --overwrite, its folder writable."""
    outputs = [Path(opts.out)] + ([Path(opts.plot)] if scaling_plot else [])
    inputs = read_files(opts.sensor, sensor, load_scene(opts.scene))
    check_outputs(outputs, inputs, overwrite=opts.overwrite)


def run_bench(opts: BenchOptions) -> int:
    """Time every figure, print the table and write the JSON (and with ``scaling`` the sweep and its plot).

    Raises:
        DDSError: a repeat count out of range, or an output that may not be written (before any timing).
    """
    if opts.scaling and opts.plot is None:
        raise ValueError("BenchOptions.plot: needed with scaling")
    sensor = load_sensor(opts.sensor)
    repeats = opts.repeats if opts.repeats is not None else (2 if opts.quick else 5)
    if not 1 <= repeats <= MAX_REPEATS:
        raise DDSError(f"--repeats: must be in 1..{MAX_REPEATS}, got {repeats}")
    check_bench_outputs(opts, sensor, opts.scaling)  # before minutes of timing
    if opts.quick:
        sensor = scaled(sensor, QUICK_SCALE)
    # The node's fps at half and full size, both backends (a few frames each; skipped in --quick).
    result = run(sensor, opts.scene, repeats, train_repeats=1 if opts.quick else 3,
                 node_seconds=0.0 if opts.quick else 8.0)  # fmt: skip
    result["quick"] = bool(opts.quick)
    result["stage_times"] = stage_times.measure(sensor, opts.scene, repeats)  # where a frame's time goes
    if opts.scaling:  # the full-size sweep (never in --quick: seconds per case)
        result["scaling"] = scaling(load_sensor(opts.sensor), max(3, repeats // 2))
        result["scaling"]["plot"] = str(plot_scaling(result["scaling"], Path(opts.plot)))
    if opts.diagnose:
        result["diagnose"] = diagnose_time(Path(opts.sensor), result["stereobm_ms"], opts.quick)
    out = atomic_write(opts.out, lambda tmp: tmp.write_text(json.dumps(result, indent=2) + "\n"))
    print(table(result) + "\n\n" + stage_times.table(result["stage_times"]))
    if "diagnose" in result:
        print("\n" + diagnose_line(result["diagnose"]))
    if "scaling" in result:
        print("\n" + scaling_table(result["scaling"]) + f"\n\nwrote {result['scaling']['plot']}")
    print(f"\nwrote {out}")
    return 0


DIAGNOSE_TARGET_S = 180.0  # [diagnose]'s target: an 8-frame 640 x 480 capture diagnosed in 3 minutes on 2 cores


def diagnose_time(sensor_path: Path, stereobm_ms: float, quick: bool) -> dict:
    """``dds diagnose``'s wall time on a capture of the diagnosis scenarios' room simulated with the sensor (8
    frames at its size; ``quick``: 4 frames at 1/QUICK_SCALE), a depth scale hidden by numpy
    (``studies.diagnose_speed``), with the ratio to the StereoBM frame timed in the same run."""
    import tempfile

    from dds_model.studies.diagnose_speed import measure_diagnose

    with tempfile.TemporaryDirectory(prefix="dds-bench-diagnose-") as tmp:
        m = measure_diagnose(Path(tmp) / "run", sensor_path, QUICK_SCALE if quick else 1, 4 if quick else 8)
    m["target_s"] = DIAGNOSE_TARGET_S
    m["vs_stereobm_frame"] = m["diagnose_s"] * 1000.0 / stereobm_ms
    return m


def diagnose_line(m: dict) -> str:
    """One line of ``diagnose_time``'s figures for the printed table."""
    return (f"dds diagnose, {m['image'][0]} x {m['image'][1]}, {m['frames']} frames: {m['diagnose_s']:.0f} s "
            f"(target {m['target_s']:.0f} s; {m['vs_stereobm_frame']:.0f} StereoBM frames), cause {m['cause']} "
            f"({'right' if m['right'] else 'WRONG'}), load average {m['load_before']:.1f} before, "
            f"{m['load_after']:.1f} after")  # fmt: skip


def run_scaling_only(opts: BenchOptions) -> int:
    """Only the sweep: its JSON (with the load average) and its plot; ``opts.repeats`` defaults to 3 here."""
    if opts.plot is None:
        raise ValueError("BenchOptions.plot: needed for the sweep")
    sensor = load_sensor(opts.sensor)
    check_bench_outputs(opts, sensor, True)
    result = scaling(sensor, opts.repeats or 3)
    result["plot"] = str(plot_scaling(result, Path(opts.plot)))
    result["load_average"] = os.getloadavg()
    result["cpu"] = cpu_info()
    atomic_write(opts.out, lambda tmp: tmp.write_text(json.dumps(result, indent=2) + "\n"))
    print(cpu_line(result["cpu"]) + "\n\n" + scaling_table(result) + f"\n\nwrote {result['plot']} and {opts.out}")
    return 0
