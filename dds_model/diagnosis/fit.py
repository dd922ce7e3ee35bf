"""Fitting and scoring model extensions for ``dds diagnose``.

The ray tracing of every measured frame is done once (``Observed``: noise-free IR, clean depth, shadow); a candidate
sensor then only re-runs what its extensions change. ``disparity`` and ``depth`` stage candidates act after the
matcher, so the matcher's output for a few fixed noise draws is cached and each Adam step costs a few tensor ops;
``ir`` stage candidates re-run the sensor noise and the matcher (with gradients) at every step.

Every candidate is fitted the same way: Adam on its ``fittable`` coordinates, minimising ``discrepancy.loss`` on the
fitting part of the data; extensions with a ``prefit`` (the lattice of ``disparity_quantization``) first fit what has
no gradient from the measured values alone; an ``ir`` fit then goes back to the lowest loss its steps saw and ends
with a search, one coordinate at a time, on the hard score of its fitting frames (``_polish``). Nothing here knows
which effect the data holds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import torch

from dds_model.config import SensorConfig
from dds_model.diagnosis import discrepancy
from dds_model.sim import extensions
from dds_model.sim.matching_torch import border_mask
from dds_model.sim.pipeline import Captured, DDSPipeline, StageCache
from dds_model.sim.scores import soft_validity

DRAWS = 2  # simulated noise draws per frame (pooled per tile)
# Adam's step in every extension's coordinate (units put an effect's plausible range at a few units; a log
# coordinate moves by e^lr per step); with the cosine decay a fit can travel about steps x lr / 2 units.
LR_AFTER_MATCHER, STEPS_AFTER_MATCHER = 0.3, 150
LR_IR, STEPS_IR = 0.25, 30
# Adam's moment decays for an ir fit. torch's default (0.9, 0.999) remembers squared gradients over ~1000 steps, far
# beyond a 30-step fit: the steep first steps from a start above the optimum (d loss / d log level 0.018 at an
# ambient level of 2.3) then shrink every later step (0.0009 at 0.6, below the optimum), and the fit stopped where it
# overshot (ambient light 0.69 for 1.15 from a start at 2.3, loss 0.0085 against 0.0080 at the optimum). With a short
# memory a step is ~ lr x the cosine schedule whatever the gradient's size: both starts then land on the loss's
# optimum (ambient 1.267 / 1.269 from 0.1 / 2.3; pattern_blur 0.941 / 0.939). After-matcher fits keep the default.
ADAM_BETAS_IR = (0.5, 0.5)
# After Adam, an ir fit's coordinates are searched one at a time on the score the diagnosis decides on (``_polish``):
# the loss counts hard holes but its gradient is a soft validity's (straight-through, ``simulate``), and near the
# optimum the hole term is a narrow valley that gradient does not see. Measured on the independent simulator's 1 px
# blur at 640 x 480 (shipped preset): Adam stopped at sigma 0.736 px, where the fit frames' hard score is 29.6 mm
# and the held-out score 40.8 mm; both are lowest near 0.67 px (20.5 / 28.5 mm). Steps are in the coordinate (log:
# 0.1 = 10 %).
POLISH_STEP = 0.1
POLISH_MAX_MOVES = 4
# And before that search an ir fit goes back to the lowest loss its steps saw (``_descend``). Blur past the
# optimum makes every pixel a hole, and there the loss is its hole term alone (no pixel left for the CRPS): on 4
# frames of the same blur capture the loss was 19.3 mm at 0.67 px, 30.7 at 0.75 and 28.4 from 1.1 px on (every
# pixel a hole), and Adam's steps of ~25 % from 0.5 px crossed the narrow optimum into that plateau (1.31 px).
# What a fit looks at in a large capture (``_views``; the tests' captures are fitted whole): two fitting frames, bands
# of rows, and an after-matcher fit's loss on a fixed random subset of their pixels.
FIT_FRAMES = 2
FIT_PIXELS = 40_000  # per frame: larger frames are fitted on bands of rows
AFTER_MATCHER_FIT_PIXELS = 60_000
BAND_ROWS = 48
# Share of the fitting pixels with the largest CRPS that an effect's fit leaves out (``discrepancy.loss``'s trim): a
# robust loss against what no effect models (pose errors at surfaces' edges, the data's own matcher's outliers).
FIT_TRIM = 0.0
SOFT_VALID_T = 0.05  # temperature of the soft validity (as losses.LossConfig)
EVAL_SEED_STREAM = 7919  # held-out scoring draws use seeds offset by this (fixed across candidates)
FLOOR_SEED_STREAM = 104729  # the floor's pseudo-measured draw


@dataclass(frozen=True)
class Observed:
    """Measured frames with their noise-free simulation. Tensors (N, 1, H, W) unless said."""

    measured: torch.Tensor  # measured depth, m, 0 invalid
    ir_clean: torch.Tensor  # noise-free IR of the nominal capture
    depth_clean: torch.Tensor  # noise-free depth, m
    shadow: torch.Tensor  # shadow probability
    time_s: torch.Tensor  # (N,) seconds since the first frame
    mask: torch.Tensor  # bool: comparable pixels (discrepancy.comparison_mask)
    cache: StageCache = field(default_factory=StageCache)  # the stages up to the matcher, reused (``simulate``)
    lattice: discrepancy.Lattice | None = None  # the lattice the measured values sit on (the score's lattice term)

    @property
    def valid(self) -> torch.Tensor:
        return self.measured > 0


@dataclass(frozen=True)
class Part:
    """A part of the data: frames and, per frame, the pixels that belong to it ((F, 1, H, W) bool)."""

    frames: list[int]
    mask: torch.Tensor


@dataclass(frozen=True)
class Fitted:
    """A fitted candidate: the extension blocks of the sensor and the candidate's own fitted parameters."""

    name: str
    blocks: dict  # every extension block of the candidate sensor (earlier winners included)
    parameters: dict  # this extension's fittable parameters, fitted
    n_params: int
    nominal: dict | None = None  # a refit: those parameters in the nominal sensor's block (None: not in it)


def sensor_with(nominal: SensorConfig, blocks: dict) -> SensorConfig:
    return nominal.replace(extensions={**nominal.extensions, **blocks})


def windowed(sensor: SensorConfig) -> SensorConfig:
    """The sensor searching only the disparities of each frame's z-buffer range (paper 3.1.1), for fitting: 5 .. 15x
    faster with gradients. Scores are always computed with the sensor's own search (a device searches its whole
    range, and how often it mismatches far is part of what is compared)."""
    return sensor.replace(matching=replace(sensor.matching, zbuffer_range=True))


def simulate(pipe: DDSPipeline, obs: Observed, frames: list[int], seed: int, draws: int = DRAWS, soft: bool = False):
    """``draws`` noise draws of ``frames``, seeds fixed by ``seed``: depth (F, S, H, W) m, validity (F, S, H, W) and,
    with ``soft``, a straight-through soft validity (the hard one forward, sigmoid(peak) gradients backward).

    Without ``soft`` the stages up to the matcher are reused from ``obs.cache`` (``StageCache``) where the sensor up
    to the matcher, the frames and the draw are those of an earlier run: a candidate that acts after the matcher
    re-runs only the depth stage and the post-process, with ``DDSPipeline.run``'s result. Gradients then reach the
    after-matcher parameters alone (the after-matcher fits, ``_descend``).
    """
    f = frames
    cap = Captured(obs.ir_clean[f], obs.depth_clean[f], obs.shadow[f])
    depth, valid, soft_valid = [], [], []
    for s in range(draws):
        gen = torch.Generator().manual_seed(seed + s)
        cached = {} if soft else {"cache": obs.cache, "key": tuple(f)}
        res = pipe.run(cap, obs.time_s[f], gen, **cached)
        depth.append(res.depth)
        valid.append(res.valid)
        if soft:
            inside = border_mask(res.peak.shape, pipe.cfg.block_size_px)
            p = soft_validity(res.peak, res.shadow, pipe.cfg.matching.min_zncc, SOFT_VALID_T, inside)
            soft_valid.append(res.valid.to(p.dtype) + (p - p.detach()))
    soft_out = torch.cat(soft_valid, 1) if soft else None
    return torch.cat(depth, 1), torch.cat(valid, 1), soft_out


def evaluate(pipe: DDSPipeline, obs: Observed, part: Part, seed: int, tile: int):
    """The discrepancy on ``part`` with fixed noise draws (the same for every candidate), its per-tile sums (``tile``
    px) for the paired comparison of ``diagnose_rule``, and the simulation scored: (Score, TileStats, (depth,
    valid)), depth and validity (F, DRAWS, H, W)."""
    with torch.no_grad():
        depth, valid, _ = simulate(pipe, obs, part.frames, seed + EVAL_SEED_STREAM)
    f = part.frames
    args = (obs.measured[f], obs.valid[f], depth, valid, obs.depth_clean[f], obs.mask[f] & part.mask)
    return (discrepancy.score(*args, lattice=obs.lattice), discrepancy.tile_stats(*args, tile, lattice=obs.lattice),
            (depth, valid))  # fmt: skip


def prefit_block(cls, obs: Observed, part: Part, sensor: SensorConfig, block: dict) -> dict:
    """Parameters an extension fits from the measured values alone (no gradient), or {}; ``block`` the extension's
    block before (its f b for the values: ``Extension.prefit_focal_baseline``)."""
    if not cls.prefitted:
        return {}
    f = part.frames
    sel = obs.valid[f] & obs.mask[f] & part.mask
    out = cls.prefit_depths(obs.measured[f][sel], cls.prefit_focal_baseline(block, sensor))
    return {k: out[k] for k in cls.prefitted}


def fit(name: str, nominal: SensorConfig, base: dict, obs: Observed, part: Part, seed: int, start=None) -> Fitted:
    """Fit extension ``name`` on top of the extension blocks ``base`` (earlier winners, kept fixed), from the
    table's ``fit_start`` or from ``start`` ({parameter: value} of its fittable parameters)."""
    cls = extensions.registry()[name]
    # An extension the nominal sensor has is refitted from the nominal's block (its fixed parameters kept).
    block = {**cls.defaults, **cls.fit_start, **nominal.extensions.get(name, {}), **(start or {})}
    block.update(prefit_block(cls, obs, part, nominal, block))
    sensor = windowed(sensor_with(nominal, {**base, name: block}))
    views = _views(sensor, obs, part, rows=not getattr(cls, "whole_image", False))
    pipes = [DDSPipeline(v[0]).eval() for v in views]
    for pipe in pipes:
        for p in pipe.parameters():
            p.requires_grad_(False)
    ext = pipes[0].extensions[name]
    for pipe in pipes[1:]:
        pipe.extensions[name].coords = ext.coords  # one set of parameters for every band
    params = list(ext.coords.values())
    for p in params:
        p.requires_grad_(True)
    if params:
        triples = [(pipe, o, pt) for pipe, (_, o, pt) in zip(pipes, views, strict=True)]
        _descend(triples, ext, seed)
        if ext.stage == "ir":
            _polish(triples, ext, seed)
    fitted = pipes[0].to_sensor().extensions[name]
    keys = (*cls.fittable, *cls.prefitted)
    was = nominal.extensions.get(name)
    return Fitted(name, {**base, name: fitted}, {k: fitted[k] for k in keys}, len(keys),
                  None if was is None else {k: was[k] for k in keys})  # fmt: skip


def _views(sensor: SensorConfig, obs: Observed, part: Part, rows: bool) -> list[tuple[SensorConfig, Observed, Part]]:
    """What a fit looks at: at most FIT_FRAMES fitting frames (the first and the last, so a drift keeps its time
    span) and, with ``rows``, in frames of more than FIT_PIXELS pixels, BAND_ROWS-row bands spread evenly over the
    image from its top to its bottom, each seen by the sensor cropped to it (the same camera: height and principal
    point moved, so references, rays and an extension's pixel coordinates are those of the full frame's rows). The
    band edges are left out of the loss. An extension whose parameters span the whole image (``whole_image = True``)
    is fitted on whole frames. The tests' captures (4 frames of 160 x 120: 2 fitting frames) are fitted whole."""
    keep = sorted({0, len(part.frames) - 1}) if len(part.frames) > FIT_FRAMES else list(range(len(part.frames)))
    frames = [part.frames[k] for k in keep]
    _, _, h, w = obs.measured.shape
    n_bands = math.ceil(FIT_PIXELS / (BAND_ROWS * w))
    if not rows or h * w <= FIT_PIXELS or n_bands * BAND_ROWS >= h:
        rows = [(0, h)]
    else:
        starts = torch.linspace(0, h - BAND_ROWS, n_bands).round().long().tolist()
        rows = [(r0, r0 + BAND_ROWS) for r0 in starts]
    edge = sensor.block_size_px // 2
    out = []
    for r0, r1 in rows:
        band = sensor.replace(height_px=r1 - r0, cy_px=sensor.cy_px - r0) if (r0, r1) != (0, h) else sensor
        mask = obs.mask[frames, :, r0:r1].clone()
        if (r0, r1) != (0, h):
            mask[..., :edge, :] = False
            mask[..., -edge:, :] = False
        cut = [x[frames][..., r0:r1, :] for x in (obs.measured, obs.ir_clean, obs.depth_clean, obs.shadow)]
        view = Observed(*cut, obs.time_s[frames], mask, lattice=obs.lattice)
        out.append((band, view, Part(list(range(len(frames))), part.mask[keep][..., r0:r1, :])))
    return out


def _descend(views, ext, seed: int) -> None:
    """Adam on ``ext``'s coordinates; ``views``: (pipeline, observed, part) triples whose losses add, weighted by
    their pixels (one for after-matcher fits, the bands of ``_views`` for ir fits)."""
    params = list(ext.coords.values())
    after_matcher = ext.stage != "ir"
    steps, lr = (STEPS_AFTER_MATCHER, LR_AFTER_MATCHER) if after_matcher else (STEPS_IR, LR_IR)
    opt = torch.optim.Adam(params, lr=lr, betas=(0.9, 0.999) if after_matcher else ADAM_BETAS_IR)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda k: 0.5 * (1 + math.cos(math.pi * k / steps)) + 0.02)
    prepared = []
    for pipe, obs, part in views:
        f = part.frames
        mask = obs.mask[f] & part.mask
        pick = _subsample(mask, seed) if after_matcher else None
        data = [obs.measured[f], obs.valid[f], obs.depth_clean[f]]
        data = [_gather(x, pick) for x in data] if pick is not None else data
        mask = torch.ones_like(data[1]) if pick is not None else mask
        prepared.append((pipe, obs, f, data, mask, discrepancy.measured_terms(*data, mask), pick))
    total = sum(float(p[4].sum()) for p in prepared)
    best = (math.inf, None)
    for _ in range(steps):
        opt.zero_grad()
        loss = 0.0
        for pipe, obs, f, (measured, valid_m, clean), mask, fixed, pick in prepared:
            if after_matcher:  # the matcher's outputs from the cache (computed at the first step)
                depth, valid, _ = simulate(pipe, obs, f, seed)
                if pick is not None:
                    depth, valid = _gather(depth, pick), _gather(valid, pick)
                soft = valid.to(depth.dtype)
            else:
                # The same noise draws at every step (common random numbers): the loss is then a smooth function of
                # the parameters and its gradient does not flip sign with the draw.
                depth, valid, soft = simulate(pipe, obs, f, seed, soft=True)
            part_loss = discrepancy.loss(measured, valid_m, depth, soft, valid, clean, mask, trim=FIT_TRIM, fixed=fixed)
            loss = loss + part_loss * (float(mask.sum()) / max(total, 1.0))
        if not isinstance(loss, torch.Tensor) or not loss.requires_grad:
            return
        if not after_matcher and float(loss.detach()) < best[0]:
            best = (float(loss.detach()), [p.detach().clone() for p in params])
        loss.backward()
        opt.step()
        sched.step()
    if best[1] is not None:  # an ir fit ends at the lowest loss it saw (the note above POLISH_STEP)
        with torch.no_grad():
            for p, v in zip(params, best[1], strict=True):
                p.copy_(v)


def _polish(views, ext, seed: int) -> None:
    """Search each of ``ext``'s scalar coordinates in turn for a lower hard score (``discrepancy.score``, pixel-
    weighted over ``views``, the descent's noise draws): from the multiple of POLISH_STEP nearest the descent's end,
    step POLISH_STEP each way, walk downhill at most POLISH_MAX_MOVES steps, then try the parabola's vertex through
    the best point and its neighbours. The coordinate ends at the lowest point evaluated."""

    def cost() -> float:
        total, pixels = 0.0, 0.0
        with torch.no_grad():
            for pipe, obs, part in views:
                f = part.frames
                mask = obs.mask[f] & part.mask
                n = float(mask.sum())
                if n == 0:
                    continue
                depth, valid, _ = simulate(pipe, obs, f, seed, soft=True)  # uncached: the parameters move
                s = discrepancy.score(obs.measured[f], obs.valid[f], depth, valid, obs.depth_clean[f], mask,
                                      lattice=obs.lattice)  # fmt: skip
                if math.isfinite(s.score_mm):
                    total, pixels = total + s.score_mm * n, pixels + n
        return total / pixels if pixels else math.inf

    for coord in ext.coords.values():
        if coord.numel() != 1:
            continue
        x0 = round(float(coord.detach()) / POLISH_STEP) * POLISH_STEP  # on a fixed grid: two starts see one grid
        seen = {}  # steps from x0 -> hard score

        def at(k: float, coord=coord, x0=x0, seen=seen) -> float:
            if k not in seen:
                with torch.no_grad():
                    coord.fill_(x0 + k * POLISH_STEP)
                seen[k] = cost()
            return seen[k]

        if not math.isfinite(at(0)):  # no pixel valid in any view: nothing to compare
            continue
        side = -1 if at(-1) < min(at(0), at(1)) else 1
        best = min(seen, key=seen.get)
        for _ in range(POLISH_MAX_MOVES):
            if best == 0 or at(best + side) >= seen[best]:
                break
            best += side
        fa, fb, fc = at(best - 1), at(best), at(best + 1)
        if fa - 2 * fb + fc > 0:
            at(best + 0.5 * (fa - fc) / (fa - 2 * fb + fc))
        with torch.no_grad():
            coord.fill_(x0 + min(seen, key=seen.get) * POLISH_STEP)


def _subsample(mask: torch.Tensor, seed: int) -> torch.Tensor | None:
    """A fixed random subset of AFTER_MATCHER_FIT_PIXELS of the masked pixels (flat indices into (F, H, W)), or None
    when there are fewer: the loss of an after-matcher fit is a mean over pixels, and its cost is in the pixels."""
    where = torch.nonzero(mask[:, 0].reshape(-1)).squeeze(1)
    if where.numel() <= AFTER_MATCHER_FIT_PIXELS:
        return None
    gen = torch.Generator().manual_seed(seed)
    return where[torch.randperm(where.numel(), generator=gen)[:AFTER_MATCHER_FIT_PIXELS]].sort().values


def _gather(x: torch.Tensor, pick: torch.Tensor) -> torch.Tensor:
    """(F, S, H, W) -> (1, S, P, 1): the picked pixels of every draw (the loss only needs pixels, not images)."""
    f, s, h, w = x.shape
    return x.transpose(0, 1).reshape(s, f * h * w)[:, pick].reshape(1, s, -1, 1)
