"""Fitting and scoring model extensions for ``dds diagnose``.

The ray tracing of every measured frame is done once (``Observed``: noise-free IR, clean depth, shadow); a candidate
sensor then only re-runs what its extensions change. ``disparity`` and ``depth`` stage candidates act after the
matcher, so the matcher's output for a few fixed noise draws is cached and each Adam step costs a few tensor ops;
``ir`` stage candidates re-run the sensor noise and the matcher (with gradients) at every step.

Every candidate is fitted the same way: Adam on its ``fittable`` coordinates, minimising ``discrepancy.loss`` on the
fitting part of the data; extensions with a ``prefit`` (the lattice of ``disparity_quantization``) first fit what has
no gradient from the measured values alone. Nothing here knows which effect the data holds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import torch

from dds_model import discrepancy, extensions
from dds_model.config import SensorConfig
from dds_model.discrepancy import Score
from dds_model.losses import border_mask, soft_validity
from dds_model.pipeline import DDSPipeline

DRAWS = 2  # simulated noise draws per frame (pooled per tile)
# Adam's step in every extension's coordinate (units put an effect's plausible range at a few units; a log
# coordinate moves by e^lr per step); with the cosine decay a fit can travel about steps x lr / 2 units.
LR_AFTER_MATCHER, STEPS_AFTER_MATCHER = 0.3, 150
LR_IR, STEPS_IR = 0.25, 30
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


def sensor_with(nominal: SensorConfig, blocks: dict) -> SensorConfig:
    return nominal.replace(extensions={**nominal.extensions, **blocks})


def windowed(sensor: SensorConfig) -> SensorConfig:
    """The sensor searching only the disparities of each frame's z-buffer range (paper 3.1.1), for fitting: 5 .. 15x
    faster with gradients. Scores are always computed with the sensor's own search (a device searches its whole
    range, and how often it mismatches far is part of what is compared)."""
    return sensor.replace(matching=replace(sensor.matching, zbuffer_range=True))


def simulate(pipe: DDSPipeline, obs: Observed, frames: list[int], seed: int, draws: int = DRAWS, soft: bool = False):
    """``draws`` noise draws of ``frames``, seeds fixed by ``seed``: depth (F, S, H, W) m, validity (F, S, H, W) and,
    with ``soft``, a straight-through soft validity (the hard one forward, sigmoid(peak) gradients backward)."""
    depth, valid, soft_valid = [], [], []
    f = frames
    for s in range(draws):
        gen = torch.Generator().manual_seed(seed + s)
        res = pipe.sense(obs.ir_clean[f], obs.shadow[f], obs.depth_clean[f], obs.time_s[f], gen)
        depth.append(res.depth)
        valid.append(res.valid)
        if soft:
            inside = border_mask(res.peak.shape, pipe.cfg.block_size_px)
            p = soft_validity(res.peak, res.shadow, pipe.cfg.matching.min_zncc, SOFT_VALID_T, inside)
            soft_valid.append(res.valid.to(p.dtype) + (p - p.detach()))
    soft_out = torch.cat(soft_valid, 1) if soft else None
    return torch.cat(depth, 1), torch.cat(valid, 1), soft_out


def evaluate(pipe: DDSPipeline, obs: Observed, part: Part, seed: int) -> Score:
    """The discrepancy on ``part`` with fixed noise draws (the same for every candidate)."""
    with torch.no_grad():
        depth, valid, _ = simulate(pipe, obs, part.frames, seed + EVAL_SEED_STREAM)
    f = part.frames
    return discrepancy.score(obs.measured[f], obs.valid[f], depth, valid, obs.depth_clean[f], obs.mask[f] & part.mask)


def prefit_block(cls, obs: Observed, part: Part, sensor: SensorConfig) -> dict:
    """Parameters an extension fits from the measured values alone (no gradient), or {}."""
    if not cls.prefitted:
        return {}
    f = part.frames
    sel = obs.valid[f] & obs.mask[f] & part.mask
    out = cls.prefit_depths(obs.measured[f][sel], sensor.focal_baseline)
    return {k: out[k] for k in cls.prefitted}


def fit(name: str, nominal: SensorConfig, base: dict, obs: Observed, part: Part, seed: int) -> Fitted:
    """Fit extension ``name`` on top of the extension blocks ``base`` (earlier winners, kept fixed)."""
    cls = extensions.registry()[name]
    block = {**cls.defaults, **cls.fit_start}
    block.update(prefit_block(cls, obs, part, nominal))
    pipe = DDSPipeline(windowed(sensor_with(nominal, {**base, name: block}))).eval()
    for p in pipe.parameters():
        p.requires_grad_(False)
    ext = pipe.extensions[name]
    params = list(ext.coords.values())
    for p in params:
        p.requires_grad_(True)
    if params:
        _descend(pipe, ext, obs, part, seed)
    fitted = ext.block()
    return Fitted(name, {**base, name: fitted}, {k: fitted[k] for k in (*cls.fittable, *cls.prefitted)},
                  len(cls.fittable) + len(cls.prefitted))  # fmt: skip


def _descend(pipe: DDSPipeline, ext, obs: Observed, part: Part, seed: int) -> None:
    f = part.frames
    mask = obs.mask[f] & part.mask
    measured, valid_m, clean = obs.measured[f], obs.valid[f], obs.depth_clean[f]
    params = list(ext.coords.values())
    after_matcher = ext.stage != "ir"
    steps, lr = (STEPS_AFTER_MATCHER, LR_AFTER_MATCHER) if after_matcher else (STEPS_IR, LR_IR)
    opt = torch.optim.Adam(params, lr=lr)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda k: 0.5 * (1 + math.cos(math.pi * k / steps)) + 0.02)
    if after_matcher:
        cached = _match_cache(pipe, obs, f, seed)
    for _ in range(steps):
        opt.zero_grad()
        if after_matcher:
            depth, valid = _after_matcher(pipe, cached, obs, f)
            soft = valid.to(depth.dtype)
        else:
            # The same noise draws at every step (common random numbers): the loss is then a smooth function of the
            # parameters and its gradient does not flip sign with the draw.
            depth, valid, soft = simulate(pipe, obs, f, seed, soft=True)
        loss = discrepancy.loss(measured, valid_m, depth, soft, valid, clean, mask)
        if not loss.requires_grad:
            return
        loss.backward()
        opt.step()
        sched.step()


def _match_cache(pipe: DDSPipeline, obs: Observed, frames: list[int], seed: int):
    """The matcher's raw (disparity, valid) for DRAWS noise draws of ``frames``, each (F, 1, H, W)."""
    out = []
    with torch.no_grad():
        for s in range(DRAWS):
            gen = torch.Generator().manual_seed(seed + s)
            ir = pipe.sensor_noise(obs.ir_clean[frames], gen)
            window = pipe.search_window(obs.depth_clean[frames])
            m = pipe.matcher(ir, pipe.references(pipe.capture), window)
            out.append((m.disparity, pipe.validity(m.valid, m.disparity, obs.shadow[frames])))
    return out


def _after_matcher(pipe: DDSPipeline, cached, obs: Observed, frames: list[int]):
    depth, valid = [], []
    for s, (disparity, v) in enumerate(cached):
        z, _ = pipe.to_depth(disparity, v, obs.time_s[frames])
        gen = torch.Generator().manual_seed(s)  # the post-process's own noise, if any, fixed per draw
        z = pipe.post(z, obs.depth_clean[frames], obs.shadow[frames], v, gen)
        depth.append(z)
        valid.append(v)
    return torch.cat(depth, 1), torch.cat(valid, 1)
