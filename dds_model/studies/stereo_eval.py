"""``dds stereo-eval`` (issue 8; paper B.1, Figure S1): the soft block matcher alone on real Middlebury pairs.

The DDS soft matcher (paper 3.1.1, eq. 5) without sub-pixel references (n_sub = 1, as in Figure S1) is run on the four
Middlebury pairs of ``dds_model/resources/middlebury/`` (tsukuba, venus, teddy, cones; see its NOTICE.md) next to OpenCV
``StereoBM`` (Konolige's block matcher, the paper's baseline) and ``StereoSGBM`` (semi-global matching), on the same
disparity range. Scores: the bad-pixel rates at 1 and 2 px over the pixels with ground truth (GT > 0), where a pixel
without a valid estimate counts as bad; each method's density (share of GT pixels with a valid estimate); the rates
over the valid pixels only; and the run time of each method (median of repeated runs after a warm-up).

Conventions (SOURCE.md): x_right = x_left - d. The left image plays the captured image I_c, the right image the
reference I_o: I_c(u) = I_o(u - d), which is also StereoBM's convention. The soft matcher's reference is the right image
padded on its left by ``reference_padding(n_d, block)`` columns by edge replication (flat blocks there score ZNCC 0).
"""

from __future__ import annotations

import json
import os
import platform
import statistics
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from dds_model.base.atomic import atomic_folder, check_outputs
from dds_model.base.errors import ConfigError, DDSError, ShapeError
from dds_model.base.timing import round_robin
from dds_model.sim.matching_torch import reference_padding, soft_block_match

CLI_SOURCE = "dds stereo-eval"  # what errors on command-line values name as their source


@dataclass(frozen=True)
class PairSpec:
    """One Middlebury pair as it lies on disk (SOURCE.md).

    Attributes:
        left: left image file (I_c; the GT is of this view).
        right: right image file (I_o).
        gt: ground-truth disparity file of the left view, 8-bit; 0 = unknown.
        gt_scale: stored value per pixel of disparity.
        num_disparities: disparities searched, 0 .. num_disparities - 1 px, by every method (a multiple of 16, as
            StereoBM and StereoSGBM require, and above the pair's largest GT disparity).
    """

    left: str
    right: str
    gt: str
    gt_scale: float
    num_disparities: int


PAIRS: dict[str, PairSpec] = {
    "tsukuba": PairSpec("im3.png", "im4.png", "disp3.pgm", 16.0, 16),  # GT 5 .. 14 px
    "venus": PairSpec("im2.png", "im6.png", "disp2.pgm", 8.0, 32),  # GT 3 .. 19.75 px
    "teddy": PairSpec("im2.png", "im6.png", "disp2.png", 4.0, 64),  # GT 12.5 .. 52.75 px
    "cones": PairSpec("im2.png", "im6.png", "disp2.png", 4.0, 64),  # GT 5.5 .. 55 px
}

BLOCK_PX = 9  # block width of StereoBM and of the soft matcher
BAD_THRESHOLDS_PX = (1.0, 2.0)  # |d_est - d_gt| above which a pixel is bad
OPENCV_DISPARITY_SCALE = 16.0  # StereoBM / StereoSGBM return disparities in 1/16 px (CV_16S)
DEFAULT_BETA = 15.0  # softargmax inverse temperature (the Kinect V1 preset's)
DEFAULT_MIN_ZNCC = 0.6  # soft matcher validity threshold on the best ZNCC
DENSE_MIN_ZNCC = -1.0  # ZNCC >= -1 always: every pixel inside the block border is valid
LOCAL_WINDOW_PX = 2.0  # the project's local soft-argmax window (std, px); 0 = the paper's full-range softargmax
DEFAULT_REPEATS = 5  # timed runs per method and pair (median reported), after WARMUP_RUNS untimed runs each
WARMUP_RUNS = 1

# StereoSGBM as in OpenCV's stereo_match sample: P1 = 8 cn w^2, P2 = 32 cn w^2 for cn = 3 channels (colour input).
SGBM_BLOCK_PX = 5
SGBM_CHANNELS = 3
SGBM_SETTINGS = {
    "blockSize": SGBM_BLOCK_PX,
    "P1": 8 * SGBM_CHANNELS * SGBM_BLOCK_PX**2,
    "P2": 32 * SGBM_CHANNELS * SGBM_BLOCK_PX**2,
    "uniquenessRatio": 10,
    "disp12MaxDiff": 1,  # left-right consistency check, px
    "preFilterCap": 63,
    "speckleWindowSize": 100,  # speckle filter: regions under 100 px ...
    "speckleRange": 2,  # ... whose disparity varies by at most 2 px are removed
    "mode": "STEREO_SGBM_MODE_SGBM",
}


@dataclass(frozen=True)
class StereoPair:
    """A loaded pair: colour images (H, W, 3) uint8 BGR and the GT of the left view (H, W) float32 px, 0 = unknown."""

    name: str
    left: np.ndarray
    right: np.ndarray
    gt: np.ndarray
    num_disparities: int


def _read(path: Path, flags: int) -> np.ndarray:
    if not path.is_file():
        raise ConfigError(path, "", "missing (the Middlebury pairs and their layout are described in SOURCE.md)")
    img = cv2.imread(str(path), flags)
    if img is None:
        raise ConfigError(path, "", "cannot be read as an image")
    return img


def load_pair(data_dir: str | Path, name: str) -> StereoPair:
    """Read one pair of ``data_dir`` (``data_dir/name/{left,right,gt}``) with its documented GT scale.

    Raises:
        ConfigError: unknown pair (naming the allowed ones), a missing or unreadable file, sizes that differ, or a GT
            without any known pixel.
    """
    if name not in PAIRS:
        raise ConfigError(data_dir, "--pairs", f"unknown pair '{name}'; allowed: {', '.join(PAIRS)}")
    spec, folder = PAIRS[name], Path(data_dir) / name
    left = _read(folder / spec.left, cv2.IMREAD_COLOR)
    right = _read(folder / spec.right, cv2.IMREAD_COLOR)
    gt_raw = _read(folder / spec.gt, cv2.IMREAD_GRAYSCALE)
    for path, img in ((folder / spec.right, right), (folder / spec.gt, gt_raw)):
        if img.shape[:2] != left.shape[:2]:
            raise ConfigError(
                path,
                "",
                f"size {img.shape[1]}x{img.shape[0]} differs from the left image's {left.shape[1]}x{left.shape[0]}",
            )
    if not gt_raw.any():
        raise ConfigError(folder / spec.gt, "", "no pixel has ground truth (all 0)")
    gt = gt_raw.astype(np.float32) / np.float32(spec.gt_scale)
    return StereoPair(name, left, right, gt, spec.num_disparities)


def bad_pixel_rates(disparity: np.ndarray, valid: np.ndarray, gt: np.ndarray) -> dict[str, float | None]:
    """Bad-pixel rates of an estimate against GT, over the pixels with GT > 0.

    Args:
        disparity: (H, W) estimate, px.
        valid: (H, W) bool, True where the estimate is valid; an invalid pixel counts as bad.
        gt: (H, W) ground truth, px; 0 = unknown (not scored).
    Returns:
        ``bad_1``, ``bad_2``: share of GT pixels with no valid estimate or |error| > 1 (2) px, 0 .. 1;
        ``density``: share of GT pixels with a valid estimate; ``bad_1_valid``, ``bad_2_valid``: the rates over the
        GT pixels with a valid estimate only (None where there is none).
    Raises:
        ShapeError: the shapes differ.
        DDSError: no pixel has GT.
    """
    if disparity.shape != gt.shape or valid.shape != gt.shape:
        raise ShapeError(f"disparity, valid, gt: shapes differ: {disparity.shape}, {valid.shape}, {gt.shape}")
    scored = gt > 0
    n_gt = int(scored.sum())
    if n_gt == 0:
        raise DDSError("gt: no pixel has ground truth (all 0)")
    ok = scored & valid.astype(bool)
    n_ok = int(ok.sum())
    err = np.abs(disparity.astype(np.float64) - gt)
    out: dict[str, float | None] = {"density": n_ok / n_gt}
    for t in BAD_THRESHOLDS_PX:
        good = int((ok & (err <= t)).sum())
        out[f"bad_{t:g}"] = 1.0 - good / n_gt
        out[f"bad_{t:g}_valid"] = 1.0 - good / n_ok if n_ok else None
    return out


def grey(img: np.ndarray) -> np.ndarray:
    """(H, W, 3) BGR uint8 -> (H, W) uint8 luma; (H, W) is returned as it is."""
    return img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)


def soft_disparity(
    left: np.ndarray,
    right: np.ndarray,
    num_disparities: int,
    block: int,
    beta: float,
    min_zncc: float,
    window_px: float,
) -> tuple[np.ndarray, np.ndarray]:
    """The DDS soft matcher with one reference (n_sub = 1): the left image against the right one.

    Args:
        left, right: (H, W) grey or (H, W, 3) BGR images (any scale: ZNCC ignores offsets and gains).
        num_disparities: shifts searched; disparities 0 .. num_disparities - 1 px.
        block: odd block width, px.
        beta: softargmax inverse temperature, per unit of ZNCC.
        min_zncc: validity threshold on the best ZNCC (-1 keeps every pixel inside the block border).
        window_px: local soft-argmax window, px; 0 = the paper's full-range softargmax.
    Returns:
        (H, W) float32 disparity, px (0 where invalid), and (H, W) bool validity.
    """
    ir = torch.from_numpy(grey(left).astype(np.float32))[None, None]
    pad = reference_padding(num_disparities, block)
    # Column pad + u of the reference holds camera column u; the columns left of the image repeat its first column.
    ref = np.pad(grey(right).astype(np.float32), ((0, 0), (pad, 0)), mode="edge")
    with torch.inference_mode():
        res = soft_block_match(
            ir, torch.from_numpy(ref)[None], 0.0, num_disparities, block, beta, min_zncc=min_zncc, window_px=window_px
        )
    return res.disparity[0, 0].numpy(), res.valid[0, 0].numpy()


def stereobm_disparity(left: np.ndarray, right: np.ndarray, num_disparities: int) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV StereoBM (block BLOCK_PX, OpenCV's other defaults) on the grey images: (H, W) px and validity."""
    bm = cv2.StereoBM_create(numDisparities=num_disparities, blockSize=BLOCK_PX)
    raw = bm.compute(grey(left), grey(right))
    return raw.astype(np.float32) / OPENCV_DISPARITY_SCALE, raw >= 0  # invalid: (minDisparity - 1) * 16 < 0


def stereosgbm_disparity(left: np.ndarray, right: np.ndarray, num_disparities: int) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV StereoSGBM (SGBM_SETTINGS) on the colour images: (H, W) px and validity."""
    settings = {k: v for k, v in SGBM_SETTINGS.items() if k != "mode"}
    sgbm = cv2.StereoSGBM_create(
        minDisparity=0, numDisparities=num_disparities, mode=cv2.STEREO_SGBM_MODE_SGBM, **settings
    )
    raw = sgbm.compute(left, right)
    return raw.astype(np.float32) / OPENCV_DISPARITY_SCALE, raw >= 0


@dataclass(frozen=True)
class Method:
    """A matcher under test: ``run(pair)`` returns its (H, W) disparity (px) and validity."""

    key: str
    label: str
    run: Callable[[StereoPair], tuple[np.ndarray, np.ndarray]]


def methods(beta: float, min_zncc: float) -> list[Method]:
    """StereoBM, StereoSGBM and the soft matcher: full-range and local soft-argmax, thresholded and dense."""

    def soft(window_px: float, zncc: float) -> Callable[[StereoPair], tuple[np.ndarray, np.ndarray]]:
        return lambda p: soft_disparity(p.left, p.right, p.num_disparities, BLOCK_PX, beta, zncc, window_px)

    out = [
        Method("stereobm", "OpenCV StereoBM", lambda p: stereobm_disparity(p.left, p.right, p.num_disparities)),
        Method("stereosgbm", "OpenCV StereoSGBM", lambda p: stereosgbm_disparity(p.left, p.right, p.num_disparities)),
    ]
    for kind, window in (("full", 0.0), ("local", LOCAL_WINDOW_PX)):
        name = "full range (window 0)" if window == 0 else f"local (window {window:g} px)"
        out.append(Method(f"soft_{kind}", f"soft, {name}, ZNCC >= {min_zncc:g}", soft(window, min_zncc)))
        out.append(Method(f"soft_{kind}_dense", f"soft, {name}, dense", soft(window, DENSE_MIN_ZNCC)))
    return out


def evaluate(pairs: list[StereoPair], methods_: list[Method], repeats: int) -> tuple[dict, dict]:
    """Scores and times of every method on every pair.

    Returns:
        The per-pair results (JSON-ready: pair -> size, range, GT stats, method key -> rates and times; the rates
        ``*_inner`` are over the columns x >= P = reference_padding(num_disparities, BLOCK_PX) only) and the
        disparity maps, pair -> method key -> ((H, W) px, (H, W) bool validity), for the figure.
    """
    results, maps = {}, {}
    for pair in pairs:
        known = pair.gt[pair.gt > 0]
        entry = {
            "size": [int(pair.gt.shape[1]), int(pair.gt.shape[0])],
            "num_disparities": pair.num_disparities,
            "gt_range_px": [float(known.min()), float(known.max())],
            "gt_share": float(known.size / pair.gt.size),
            "methods": {},
        }
        # Left of column P no block matcher can test every disparity inside the right image (StereoBM answers nothing
        # there): the rates right of it are reported apart.
        p0 = reference_padding(pair.num_disparities, BLOCK_PX)
        entry["inner_first_col"] = p0
        entry["gt_share_left_of_inner"] = float((pair.gt[:, :p0] > 0).sum() / known.size)
        maps[pair.name] = {}
        outputs, all_times = round_robin([lambda m=m, pair=pair: m.run(pair) for m in methods_], repeats, WARMUP_RUNS)
        for m, (disp, valid), times in zip(methods_, outputs, all_times, strict=True):
            maps[pair.name][m.key] = (disp, valid)
            inner = bad_pixel_rates(disp[:, p0:], valid[:, p0:], pair.gt[:, p0:])
            entry["methods"][m.key] = {
                "label": m.label,
                **bad_pixel_rates(disp, valid, pair.gt),
                **{f"{k}_inner": v for k, v in inner.items() if not k.endswith("_valid")},
                "ms": statistics.median(times),
                "times_ms": times,
            }
        results[pair.name] = entry
    return results, maps


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{100 * x:.1f}"


def markdown_table(result: dict) -> str:
    """The markdown tables: per pair and method, then the means over the pairs."""
    s = result["setup"]
    lines = [
        f"Middlebury pairs {', '.join(result['pairs'])}; {s['cores']} cores ({s['machine']}), torch {s['torch']} "
        f"({s['torch_threads']} threads), OpenCV {s['opencv']} ({s['opencv_threads']} threads), 1-min load average "
        f"{s['load_average_1min'][0]:.1f} -> {s['load_average_1min'][1]:.1f}; times: median and min of {s['repeats']} "
        f"runs after {s['warmup']} warm-up, the methods interleaved. Rates in % of the pixels with GT; a pixel "
        "without a valid estimate counts as bad.",
        "",
        "Columns 'x >= P': only the columns from P = n_d - 1 + block // 2 on, where every disparity searched keeps "
        "the block inside the right image (StereoBM answers nothing left of P). Share of the GT pixels left of P: "
        + ", ".join(f"{n} {_pct(result['results'][n]['gt_share_left_of_inner'])} %" for n in result["pairs"])
        + ".",
        "",
        "| pair | range (px) | method | bad > 1 px | bad > 2 px | density | bad > 1 px, valid only | "
        "bad > 2 px, valid only | bad > 2 px, x >= P | density, x >= P | median ms | min ms |",
        "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name in result["pairs"]:
        p = result["results"][name]
        for r in p["methods"].values():
            lines.append(
                f"| {name} | 0 .. {p['num_disparities'] - 1} | {r['label']} | {_pct(r['bad_1'])} | "
                f"{_pct(r['bad_2'])} | {_pct(r['density'])} | {_pct(r['bad_1_valid'])} | "
                f"{_pct(r['bad_2_valid'])} | {_pct(r['bad_2_inner'])} | {_pct(r['density_inner'])} | {r['ms']:.1f} | "
                f"{min(r['times_ms']):.1f} |"
            )
    lines += [
        "",
        f"Means over the {len(result['pairs'])} pair(s):",
        "",
        "| method | bad > 1 px | bad > 2 px | density | bad > 2 px, valid only | bad > 2 px, x >= P | total ms |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    first = result["results"][result["pairs"][0]]["methods"]
    for key, r0 in first.items():
        rows = [result["results"][n]["methods"][key] for n in result["pairs"]]
        mean = {k: statistics.fmean(r[k] for r in rows) for k in ("bad_1", "bad_2", "density", "bad_2_inner")}
        valid = [r["bad_2_valid"] for r in rows if r["bad_2_valid"] is not None]
        mean_valid = statistics.fmean(valid) if valid else None
        lines.append(
            f"| {r0['label']} | {_pct(mean['bad_1'])} | {_pct(mean['bad_2'])} | {_pct(mean['density'])} | "
            f"{_pct(mean_valid)} | {_pct(mean['bad_2_inner'])} | {sum(r['ms'] for r in rows):.1f} |"
        )
    return "\n".join(lines) + "\n"


FIGURE_TILE_W = 300  # px: every tile is resized to this width
FIGURE_LABEL_H = 22  # px: label band above each tile
FIGURE_FONT_SCALE = 0.45
OUTPUT_FILES = ("stereo_eval.md", "stereo_eval.json", "stereo_eval.png")  # what --out holds (and --overwrite replaces)
FIGURE_PNG_COMPRESSION = 9  # zlib level 0 .. 9 (lossless; 9: about 1.3 MB for the four pairs instead of 1.8)
FIGURE_COLUMNS = (
    ("left", "left image"),
    ("gt", "ground truth"),
    ("stereobm", "StereoBM"),
    ("stereosgbm", "StereoSGBM"),
    ("soft_full", "soft, window 0"),
    ("soft_local", "soft, window 2"),
)


def colorize(disparity: np.ndarray, valid: np.ndarray, d_max: float) -> np.ndarray:
    """(H, W) px -> (H, W, 3) BGR uint8 through the jet colour map over 0 .. d_max; invalid pixels black."""
    u8 = (np.clip(disparity / d_max, 0.0, 1.0) * 255).astype(np.uint8)
    out = cv2.applyColorMap(u8, cv2.COLORMAP_JET)
    out[~valid.astype(bool)] = 0
    return out


def _tile(img: np.ndarray, label: str, interpolation: int) -> np.ndarray:
    h = round(img.shape[0] * FIGURE_TILE_W / img.shape[1])
    body = cv2.resize(img, (FIGURE_TILE_W, h), interpolation=interpolation)
    band = np.full((FIGURE_LABEL_H, FIGURE_TILE_W, 3), 255, np.uint8)
    cv2.putText(
        band, label, (4, FIGURE_LABEL_H - 7), cv2.FONT_HERSHEY_SIMPLEX, FIGURE_FONT_SCALE, (0, 0, 0), 1, cv2.LINE_AA
    )
    return np.vstack([band, body])


def disparity_figure(pairs: list[StereoPair], maps: dict, results: dict) -> np.ndarray:
    """One row per pair: left image, GT, StereoBM, StereoSGBM, soft matcher (window 0 and 2; thresholded).

    Every map of a row shares the colour scale 0 .. the pair's largest GT disparity; black = invalid or unknown. Labels
    give the bad-2px rate (invalid counted as bad) and the density. Returns an (H, W, 3) BGR uint8 image.
    """
    rows = []
    for pair in pairs:
        d_max = float(pair.gt.max())
        tiles = []
        for key, name in FIGURE_COLUMNS:
            if key == "left":
                tiles.append(_tile(pair.left, f"{pair.name}: {name}", cv2.INTER_AREA))
            elif key == "gt":
                tiles.append(_tile(colorize(pair.gt, pair.gt > 0, d_max), name, cv2.INTER_NEAREST))
            else:
                r = results[pair.name]["methods"][key]
                label = f"{name}: bad2 {_pct(r['bad_2'])}%, dens {_pct(r['density'])}%"
                tiles.append(_tile(colorize(*maps[pair.name][key], d_max), label, cv2.INTER_NEAREST))
        rows.append(np.hstack(tiles))
    return np.vstack(rows)


@dataclass(frozen=True)
class StereoEvalOptions:
    """What ``dds stereo-eval`` is asked to do (the option names of the command line, whose errors name them)."""

    out: str | Path  # folder to write stereo_eval.{md,json,png} to
    data: str | Path  # the Middlebury folder (one subfolder per pair, as SOURCE.md lays them out)
    beta: float = DEFAULT_BETA  # softargmax inverse temperature, > 0
    min_zncc: float = DEFAULT_MIN_ZNCC  # soft matcher validity threshold on the best ZNCC, in [-1, 1]
    pairs: tuple[str, ...] = tuple(PAIRS)  # the pairs to evaluate, of PAIRS (repeats are dropped)
    repeats: int = DEFAULT_REPEATS  # timed runs per method and pair (median reported), >= 1
    overwrite: bool = False  # replace an existing output folder


def run_stereo_eval(opts: StereoEvalOptions) -> int:
    """Run every method on every pair; write OUT/stereo_eval.md, .json and .png; print the table.

    Raises:
        ConfigError: a bad option value (``--out`` a file), an unknown pair, or a missing or unreadable data file.
    """
    if not opts.beta > 0:
        raise ConfigError(CLI_SOURCE, "--beta", f"must be > 0, got {opts.beta}")
    if not -1.0 <= opts.min_zncc <= 1.0:
        raise ConfigError(CLI_SOURCE, "--min-zncc", f"must be in [-1, 1], got {opts.min_zncc}")
    if opts.repeats < 1:
        raise ConfigError(CLI_SOURCE, "--repeats", f"must be >= 1, got {opts.repeats}")
    out = Path(opts.out)
    overwrite = opts.overwrite
    check_outputs([out], [opts.data], overwrite=overwrite, folder=True, owned=OUTPUT_FILES)
    names = list(dict.fromkeys(opts.pairs))
    load_before = os.getloadavg()[0]
    pairs = [load_pair(opts.data, n) for n in names]  # every file is checked before anything is written
    results, maps = evaluate(pairs, methods(opts.beta, opts.min_zncc), opts.repeats)
    bm = cv2.StereoBM_create(numDisparities=16, blockSize=BLOCK_PX)
    result = {
        "pairs": names,
        "setup": {
            "data": str(Path(opts.data).resolve()),
            "block_px": BLOCK_PX,
            "beta": opts.beta,
            "min_zncc": opts.min_zncc,
            "dense_min_zncc": DENSE_MIN_ZNCC,
            "local_window_px": LOCAL_WINDOW_PX,
            "n_sub": 1,
            "soft_reference_padding": "edge replication",
            "stereobm": {
                "blockSize": BLOCK_PX,
                "preFilterType": "XSOBEL" if bm.getPreFilterType() == cv2.STEREO_BM_PREFILTER_XSOBEL else "NORMALIZED",
                "preFilterCap": bm.getPreFilterCap(),
                "preFilterSize": bm.getPreFilterSize(),
                "textureThreshold": bm.getTextureThreshold(),
                "uniquenessRatio": bm.getUniquenessRatio(),
                "speckleWindowSize": bm.getSpeckleWindowSize(),
                "disp12MaxDiff": bm.getDisp12MaxDiff(),
                "input": "grey",
            },
            "stereosgbm": {**SGBM_SETTINGS, "input": "colour (BGR)"},
            "repeats": opts.repeats,
            "warmup": WARMUP_RUNS,
            "cores": os.cpu_count(),
            "torch_threads": torch.get_num_threads(),
            "opencv_threads": cv2.getNumThreads(),
            # Other processes share the cores: the 1-minute load average before and after says how busy they were.
            "load_average_1min": [load_before, os.getloadavg()[0]],
            "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
            "torch": torch.__version__,
            "opencv": cv2.__version__,
        },
        "results": results,
    }
    table = markdown_table(result)
    figure = disparity_figure(pairs, maps, results)
    with atomic_folder(out, overwrite=overwrite, owned=OUTPUT_FILES) as tmp:  # all three files, or none
        (tmp / "stereo_eval.md").write_text(table)
        (tmp / "stereo_eval.json").write_text(json.dumps(result, indent=2) + "\n")
        if not cv2.imwrite(str(tmp / "stereo_eval.png"), figure, [cv2.IMWRITE_PNG_COMPRESSION, FIGURE_PNG_COMPRESSION]):
            raise ConfigError(out / "stereo_eval.png", "", "cannot be written")
    print(table)
    print(f"wrote {out / 'stereo_eval.md'}, {out / 'stereo_eval.json'} and {out / 'stereo_eval.png'}")
    return 0
