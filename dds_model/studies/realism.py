"""``dds realism --real REAL --sim SIM --out DIR``: how far a set of simulated depth frames is from a set of real ones,
as distributions (DESIGN.md section 15): no pairing, other scenes allowed.

The score is a classifier two-sample test (Lopez-Paz and Oquab 2017): a small CNN is told to tell real patches from
simulated ones, trained on one half of each set and scored on the other half (whole frames per half, so no frame
is seen in both; a set of one frame is split into alternate stripes of columns). Its held-out accuracy is 0.5 when the
two sets cannot be told apart; ``interval`` is its 95 % Wilson interval over the held-out patches (patches of one
frame overlap, so the interval is too narrow, the more so the fewer the frames: a single frame's half gives
MIN_TRIES_PER_HALF overlapping patches).

What the classifier sees is each patch normalised to the sensor's traits, not the scene's content:

- inverse depth (1 / z): a structured-light sensor's error is nearly constant in disparity, which is f b / z, so a
  disparity step or a noise level look the same at 1 m and at 4 m;
- minus the least-squares plane of the patch's valid pixels: the scene's position and orientation are gone, what
  is left is the sensor's noise, its lattice of values, its edge errors;
- times PATCH_SCALE and clipped to +-PATCH_CLIP: a depth edge inside a patch (content) shows as a clipped step, the
  same whatever the depths on either side;
- and, as a second channel, the patch's holes (no depth), the sensor's other trait.

Beside it, statistics a person can read, per set: the hole share, and per band of depth (the patches' median) the
local noise (the median over patches of the MAD of a patch's plane residual, mm), the median depth step between
horizontal neighbours (mm) and the share of equal neighbouring values (a lattice of depths).

What it cannot separate: the sensor's traits as the scene brings them out. Two sets of one sensor at other depth
ranges differ (its edge holes follow the disparity step; a PNG's whole millimetres are a lattice in inverse depth 16
times coarser at 1 m than at 4 m): on the tests' numpy frames, near rooms (0.8 .. 2 m) against far ones (2 .. 4 m)
scored 0.63 with the same sensor, against 0.5 for the same depth range.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from dds_model.base.atomic import atomic_folder, check_outputs
from dds_model.base.conventions import MM_PER_M
from dds_model.base.errors import ConfigError
from dds_model.train.patches import (
    MIN_VALID_SHARE,
    PATCH_CLIP,
    PATCH_PX,
    PATCH_SCALE,
    PatchClassifier,
    normalise,
    plane_residual,
    read_set,
)

CLI_SOURCE = "dds realism"
OUTPUT_FILES = ("realism.json", "report.md", "patches.png")
PATCHES_PER_FRAME = 64  # drawn at random positions (overlapping) among those with enough depth
MIN_TRIES_PER_HALF = 512  # ... and more per frame in a half of fewer than 8 frames (a single real frame)
STRIPE_PX = 2 * PATCH_PX  # a single frame's halves: alternate stripes of this many columns
BAND_M = 0.5  # depth bands of the statistics
EPOCHS = 12
BATCH = 128
LEARNING_RATE = 3e-3
Z95 = 1.959964


@dataclass(frozen=True)
class RealismOptions:
    """What ``dds realism`` is asked to do (the option names of the command line, whose errors name them)."""

    real: str | Path  # folder of depth PNGs (uint16 mm, 0 = no depth) or a capture folder (its depth/)
    sim: str | Path  # the same, for the simulated set
    out: str | Path  # folder to write realism.json, report.md and patches.png to
    seed: int = 0  # patch positions, the halves' order, the classifier's initialisation and batches
    overwrite: bool = False  # replace an existing output folder


def patches(depth: np.ndarray, columns: list[tuple[int, int]], rng: np.random.Generator) -> np.ndarray:
    """(M, 2, P, P) normalised patches: PATCHES_PER_FRAME tries per frame (at least
    MIN_TRIES_PER_HALF in all) at random positions within one of the ``columns`` stripes ([start, stop) each, at
    least PATCH_PX wide) of each frame, those with at least MIN_VALID_SHARE depth kept."""
    out = []
    tries = max(PATCHES_PER_FRAME, -(-MIN_TRIES_PER_HALF // len(depth)))
    starts = np.array([a for a, _ in columns])
    spans = np.array([b - a - PATCH_PX + 1 for a, b in columns])
    for frame in depth:
        ys = rng.integers(0, frame.shape[0] - PATCH_PX + 1, tries)
        stripe = rng.integers(0, len(columns), tries)
        xs = starts[stripe] + (rng.random(tries) * spans[stripe]).astype(np.int64)
        for y, x in zip(ys, xs, strict=True):
            p = frame[y : y + PATCH_PX, x : x + PATCH_PX]
            if (p > 0).mean() >= MIN_VALID_SHARE:
                out.append(normalise(p))
    return np.stack(out) if out else np.zeros((0, 2, PATCH_PX, PATCH_PX), np.float32)


def halves(depth: np.ndarray, rng: np.random.Generator) -> list[tuple[np.ndarray, list[tuple[int, int]]]]:
    """[(frames, column stripes) to train on, (frames, column stripes) to score on]: alternate frames (after a
    shuffle), or of a single frame alternate stripes of STRIPE_PX columns (interleaved, so that both halves hold
    every region of the frame; its left and right halves scored 0.33 .. 0.41 against each other on the real NYU
    frame: what the classifier learnt of one side's regions did not hold on the other's)."""
    n, _, w = depth.shape
    if n == 1:
        stripes = [(a, min(a + STRIPE_PX, w)) for a in range(0, w - PATCH_PX + 1, STRIPE_PX)]
        stripes = [s for s in stripes if s[1] - s[0] >= PATCH_PX]
        return [(depth, stripes[0::2]), (depth, stripes[1::2])]
    order = rng.permutation(n)
    return [(depth[np.sort(order[0::2])], [(0, w)]), (depth[np.sort(order[1::2])], [(0, w)])]


def balanced(a: np.ndarray, b: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The same number of patches of each class (the larger set subsampled), so 0.5 is chance."""
    n = min(len(a), len(b))
    return a[rng.permutation(len(a))[:n]], b[rng.permutation(len(b))[:n]]


def two_sample_accuracy(real: tuple, sim: tuple, seed: int) -> dict:
    """Train on the first halves, score on the second: {"accuracy", "interval", "patches": {"train", "test"}}."""
    rng = np.random.default_rng(seed)
    (r_train, s_train), (r_test, s_test) = (balanced(real[k], sim[k], rng) for k in range(2))
    if min(len(r_train), len(r_test)) < 10:
        raise ConfigError(CLI_SOURCE, "--real / --sim", f"too few patches with depth ({len(r_train)} and "
                                                        f"{len(r_test)} per class; need 10)")  # fmt: skip
    gen = torch.Generator().manual_seed(seed)
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        model = PatchClassifier()
    x = torch.from_numpy(np.concatenate([r_train, s_train]))
    y = torch.cat([torch.ones(len(r_train)), torch.zeros(len(s_train))])
    opt = torch.optim.Adam(model.parameters(), lr=LEARNING_RATE)
    for _ in range(EPOCHS):
        for idx in torch.randperm(len(x), generator=gen).split(BATCH):
            opt.zero_grad()
            F.binary_cross_entropy_with_logits(model(x[idx]), y[idx]).backward()
            opt.step()
    with torch.no_grad():
        x_t = torch.from_numpy(np.concatenate([r_test, s_test]))
        y_t = torch.cat([torch.ones(len(r_test)), torch.zeros(len(s_test))])
        right = int(((model(x_t) > 0).float() == y_t).sum())
    n = len(y_t)
    return {"accuracy": round(right / n, 4), "interval": [round(v, 4) for v in wilson(right, n)],
            "patches": {"train": int(len(x)), "test": int(n)}}  # fmt: skip


def wilson(k: int, n: int) -> tuple[float, float]:
    """The 95 % Wilson score interval of a proportion k / n."""
    p, z2 = k / n, Z95**2
    centre = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = Z95 * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / (1 + z2 / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def statistics(depth: np.ndarray) -> dict:
    """The interpretable statistics of a set (see the module doc): hole share and, per BAND_M band of the patches'
    median depth, the local noise, the neighbour step and the share of equal neighbours."""
    bands: dict[float, list] = {}
    for frame in depth:
        h, w = frame.shape
        for y in range(0, h - PATCH_PX + 1, PATCH_PX):
            for x in range(0, w - PATCH_PX + 1, PATCH_PX):
                p = frame[y : y + PATCH_PX, x : x + PATCH_PX]
                if (p > 0).mean() < MIN_VALID_SHARE:
                    continue
                lo = math.floor(float(np.median(p[p > 0])) / BAND_M) * BAND_M
                bands.setdefault(lo, []).append(p)
    rows = []
    for lo in sorted(bands):
        ps = np.stack(bands[lo])
        resid = [plane_residual(p, p > 0)[p > 0] * MM_PER_M for p in ps]
        mads = [1.4826 * np.median(np.abs(r - np.median(r))) for r in resid]
        left, right = ps[:, :, :-1], ps[:, :, 1:]
        both = (left > 0) & (right > 0)
        step = np.abs(left - right)[both] * MM_PER_M
        rows.append({"band_m": [lo, lo + BAND_M], "patches": int(len(ps)),
                     "holes": round(float((ps == 0).mean()), 4),
                     "local_noise_mm": round(float(np.median(mads)), 3),
                     "neighbour_step_mm": round(float(np.median(step)), 3) if step.size else None,
                     "equal_neighbours": round(float((step == 0).mean()), 4) if step.size else None})  # fmt: skip
    return {"frames": int(depth.shape[0]), "size": [int(depth.shape[2]), int(depth.shape[1])],
            "holes": round(float((depth == 0).mean()), 4), "bands": rows}  # fmt: skip


def _split_name(depth: np.ndarray) -> str:
    return "alternate frames" if len(depth) > 1 else f"alternate {STRIPE_PX} px column stripes of the frame"


def patch_figure(real: np.ndarray, sim: np.ndarray, per_row: int = 8) -> np.ndarray:
    """A BGR picture: a row of real and a row of simulated normalised patches (inverse-depth residual grey, holes
    red), each x4."""

    def tile(p: np.ndarray) -> np.ndarray:
        g = ((p[0] / PATCH_CLIP + 1.0) * 127.5).clip(0, 255).astype(np.uint8)
        img = cv2.cvtColor(g, cv2.COLOR_GRAY2BGR)
        img[p[1] > 0] = (40, 40, 220)
        return cv2.resize(img, None, fx=4, fy=4, interpolation=cv2.INTER_NEAREST)

    blank = np.zeros((PATCH_PX * 4, PATCH_PX * 4, 3), np.uint8)
    rows = []
    for ps in (real, sim):
        cells = [tile(p) for p in ps[:per_row]] + [blank] * max(0, per_row - len(ps))
        rows.append(np.concatenate([np.pad(c, ((2, 2), (2, 2), (0, 0))) for c in cells], axis=1))
    return np.concatenate(rows, axis=0)


def report(result: dict) -> str:
    lines = ["# dds realism", "",
             f"Classifier two-sample test on {PATCH_PX} px patches (0.5: the sets cannot be told apart): accuracy "
             f"**{result['accuracy']:.3f}** (95 % interval {result['interval'][0]:.3f} .. {result['interval'][1]:.3f}, "
             f"{result['patches']['test']} held-out patches).", "",
             "![patches: real (top), simulated (bottom)](patches.png)", "",
             "| set | band (m) | patches | holes | local noise (mm) | neighbour step (mm) | equal neighbours |",
             "|---|---|---|---|---|---|---|"]  # fmt: skip
    for name in ("real", "sim"):
        for b in result["statistics"][name]["bands"]:
            lines.append(f"| {name} | {b['band_m'][0]:.1f} .. {b['band_m'][1]:.1f} | {b['patches']} | {b['holes']} | "
                         f"{b['local_noise_mm']} | {b['neighbour_step_mm']} | {b['equal_neighbours']} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def realism(opts: RealismOptions) -> dict:
    """Score ``opts.sim`` against ``opts.real`` and write OUT/realism.json, report.md and patches.png (all or none).

    Raises:
        ConfigError: a missing or empty set, mixed frame sizes, a PNG that is not a uint16 depth image, too few
            patches with depth, or ``--out`` not writable as a new folder.
    """
    out = Path(opts.out)
    check_outputs([out], [opts.real, opts.sim], overwrite=opts.overwrite, folder=True, owned=OUTPUT_FILES)
    real, sim = read_set(opts.real, "--real", CLI_SOURCE), read_set(opts.sim, "--sim", CLI_SOURCE)
    rng = np.random.default_rng(opts.seed)
    sets = {}
    for name, depth in (("real", real), ("sim", sim)):
        sets[name] = tuple(patches(frames, cols, rng) for frames, cols in halves(depth, rng))
    score = two_sample_accuracy(sets["real"], sets["sim"], opts.seed)
    result = {**score, "statistics": {"real": statistics(real), "sim": statistics(sim)},
              "setup": {"real": str(Path(opts.real).resolve()), "sim": str(Path(opts.sim).resolve()),
                        "patch_px": PATCH_PX, "patches_per_frame": PATCHES_PER_FRAME,
                        "min_valid_share": MIN_VALID_SHARE, "patch_scale": PATCH_SCALE, "patch_clip": PATCH_CLIP,
                        "epochs": EPOCHS, "seed": opts.seed,
                        "split": {name: _split_name(d) for name, d in (("real", real), ("sim", sim))}}}  # fmt: skip
    figure = patch_figure(sets["real"][1], sets["sim"][1])
    with atomic_folder(out, overwrite=opts.overwrite, owned=OUTPUT_FILES) as tmp:
        (tmp / "realism.json").write_text(json.dumps(result, indent=1) + "\n")
        (tmp / "report.md").write_text(report(result))
        if not cv2.imwrite(str(tmp / "patches.png"), figure):
            raise ConfigError(out / "patches.png", "", "cannot be written")
    return result
