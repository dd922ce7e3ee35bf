"""``dds train --unpaired REAL --scenes SCENES``: fit sensor parameters to real depth frames nobody labelled, after
PixelDA (Bousmalis et al. 2017; the paper's Table 2, rows b and c).

There is no pairing: the real frames' scenes and poses are unknown. The synthetic side is rendered from the user's
scene files at views drawn by the dataset's viewpoint sampler (``dataset.viewpoints``), and a discriminator D (the
``dds realism`` classifier, ``train.patches.PatchClassifier``) learns to tell real depth patches from simulated
ones. The simulator is PixelDA's generator G: its parameters move to make D take simulated patches for real ones.
Each step, as PixelDA alternates them:

1. D steps: binary cross-entropy of D on batches of real patches (label 1) against simulated ones (label 0,
   detached) drawn from a history of the latest simulated patches (SimGAN's buffer, Shrivastava et al. 2017),
   ``d_steps`` minibatches at ``lr_d``, so that D keeps up with G without a render for each;
2. G step: the non-saturating generator loss softplus(-D(sim)) (-log D) of this step's simulated patches under the
   updated D, back through the patches, the matcher and the capture into the chosen parameters, Adam in the
   parameters' fitting coordinates (``train.fitting``) at ``lr_physics`` (and ``lr`` for the pattern and conv weights).

PixelDA's content-similarity loss keeps its generator from changing what a rendered image shows; a physics
simulator cannot change the scene, so it has none. Its task network T (a classifier trained on the generated
images alongside) is what a user's recognition network would be: ``--task FILE`` loads a Python file whose
``task_loss(result, view)`` returns a 0-d tensor added to G's loss (``result`` the step's ``SimResult``, ``view`` the
``dataset.viewpoints.Viewpoint``); without it the fit is purely adversarial.

What D sees is what ``dds realism`` scores: each 32 px patch as the plane-removed, scaled, clipped inverse depth and
its holes (``train.patches.normalised_patches``: ``normalise`` in torch, so that G's gradient passes through it).
A simulated pixel's hole channel is 1 - p with p the straight-through validity of ``dds train`` (its value the hard
rule, its gradient the soft validity's), so D's verdict on holes reaches the parameters that make them.

A GAN's parameters oscillate about the equilibrium rather than settle, so G's rates fall linearly to LR_END of
theirs over the run and the parameters written are the average of the fitting coordinates over the last ``average``
share of the steps (a Polyak average). Every random draw comes from (seed, stream, step): a run resumed from its
checkpoint (which holds both optimisers, D, its history and the running average) continues exactly as an
uninterrupted one.
"""

from __future__ import annotations

import importlib.util
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from dds_model.base.atomic import check_outputs
from dds_model.base.conventions import MM_PER_M
from dds_model.base.errors import ConfigError, DDSError, brief
from dds_model.base.progress import Progress
from dds_model.config import load_scene
from dds_model.config.inputs import read_files
from dds_model.config.parameters import PARAMETERS
from dds_model.dataset.render import scene_key
from dds_model.dataset.viewpoints import Viewpoint, load_views, sample_viewpoints
from dds_model.sim.matching_torch import border_mask
from dds_model.sim.pipeline import DDSPipeline
from dds_model.sim.scene import MitsubaScene
from dds_model.sim.scores import soft_validity
from dds_model.train.fitting import FitParams, parse_params
from dds_model.train.loop import (
    RESUME_ERRORS,
    TrainOptions,
    _check_options,
    malformed_state,
    nominal_sensor,
    resume_meta,
    seed_of,
    sensor_path_for,
    write_outputs,
)
from dds_model.train.losses import LossConfig
from dds_model.train.patches import MIN_VALID_SHARE, PATCH_PX, PatchClassifier, normalised_patches, read_set

CLI_SOURCE = "dds train --unpaired"
META_KIND = "dds-train-unpaired-1"
D_INIT_STREAM, VIEW_STREAM, PATCH_STREAM, REAL_STREAM = 10, 11, 12, 13  # seed streams (loop.py uses 0 .. 2)
D_INIT_INDEX = 2**31 - 1  # D's initial weights: the index the runs in docs/realism.md were made with
REAL_PATCHES_PER_FRAME = 64  # the pool of real patches D draws from (``dds realism``'s PATCHES_PER_FRAME) ...
MIN_REAL_PATCHES = 1024  # ... and more per frame in a set of fewer than 16 frames (a single real frame)
D_BETAS = (0.5, 0.999)  # PixelDA's (and DCGAN's) Adam, for D
# G's Adam keeps the usual momentum: with beta1 0.5 its steps followed D's noisy verdicts and a joint fit of beta and
# sigma_n drifted along the direction where the two trade off (one seed in four ended at 59 % / 150 % of the way).
G_BETAS = (0.9, 0.999)
SCENE_SUFFIXES = (".yaml", ".yml")
# G's rates fall linearly to this share of theirs over the run, so that its oscillation about the equilibrium
# (D's verdicts are noisy) shrinks towards the end, where the average is taken.
LR_END = 0.1


@dataclass(frozen=True)
class UnpairedOptions:
    """What ``dds train --unpaired`` is asked to do (the option names of the command line, whose errors name them)."""

    unpaired: str | Path  # real depth frames: a folder of depth PNGs (uint16 mm) or a capture folder
    scenes: str | Path  # folder of scene files (*.yaml) the synthetic side is rendered from
    sensor: str | Path  # nominal sensor file to start from
    params: str  # comma-separated parameters to fit (``fitting.PARAMS``)
    out: str | Path  # checkpoint to write; the fitted sensor goes to STEM.sensor.yaml beside it
    views: int = 16  # views drawn per scene (``dds render-dataset --views``)
    views_config: str | Path | None = None  # viewpoint sampler file (``dataset.viewpoints``); None: its defaults
    steps: int = 300  # alternating D / G steps, >= 1
    views_per_step: int = 1  # simulated views per step, >= 1
    patches: int = 64  # patches per simulated view, >= 1
    lr: float = 1e-3  # Adam learning rate of the pattern and conv weights
    lr_physics: float = 0.02  # Adam learning rate of the physical scalars (their fitting coordinates)
    lr_d: float = 3e-3  # Adam learning rate of the discriminator (``dds realism``'s classifier's)
    d_steps: int = 4  # D's minibatch steps per G step, on the real pool against the history of simulated patches
    history: int = 1024  # simulated patches D trains on: the latest ones (SimGAN's history buffer)
    average: float = 0.5  # the last share of the steps whose coordinates are averaged into the result, 0 < a <= 1
    log_every: int = 25  # steps between history rows (and checkpoint writes)
    seed: int = 0  # seed of the views, the patches, D's initialisation and all noise
    postprocess: str | None = None  # post-process kind (none, normal, conv); None: the sensor's, or conv if fitted
    task: str | Path | None = None  # a Python file with task_loss(result, view) -> 0-d tensor (PixelDA's T)
    resume: bool = False  # continue the run stored in ``out``
    overwrite: bool = False  # replace an existing checkpoint (and its sensor file)


def check_unpaired_options(opts: UnpairedOptions) -> None:
    """Bounds of the options, before anything is read (one line naming the option)."""
    counts = (("--steps", opts.steps), ("--views-per-step", opts.views_per_step), ("--patches", opts.patches),
              ("--views", opts.views), ("--log-every", opts.log_every),
              ("--d-steps", opts.d_steps), ("--history", opts.history))  # fmt: skip
    for name, value in counts:
        if value < 1:
            raise DDSError(f"{name}: must be >= 1, got {value}")
    if not (math.isfinite(opts.lr_d) and 0 < opts.lr_d <= 10.0):
        raise DDSError(f"--lr-d: must be a positive number of at most 10, got {opts.lr_d}")
    if not (math.isfinite(opts.average) and 0 < opts.average <= 1):
        raise DDSError(f"--average: must be in (0, 1], got {opts.average}")
    # The rates, the output and the post-process as ``dds train`` checks them.
    _check_options(TrainOptions(capture="", sensor=opts.sensor, params=opts.params, out=opts.out, lr=opts.lr,
                                lr_physics=opts.lr_physics))  # fmt: skip


def scene_files(folder: str | Path) -> list[Path]:
    """The scene files (*.yaml, *.yml) of ``folder``, sorted.

    Raises:
        ConfigError: naming --scenes when it is not a folder or holds none.
    """
    root = Path(folder)
    if not root.is_dir():
        raise ConfigError("--scenes", "", f"not a folder: {root}")
    files = sorted(p for p in root.iterdir() if p.suffix in SCENE_SUFFIXES and p.is_file())
    if not files:
        raise ConfigError("--scenes", "", f"no scene files (*.yaml) in {root}")
    return files


def load_task(path: str | Path | None) -> Callable | None:
    """``task_loss`` of the ``--task`` file (PixelDA's task network as the user's own loss), or None."""
    if path is None:
        return None
    path = Path(path)
    if not path.is_file():
        raise ConfigError(path, "--task", "no such file")
    spec = importlib.util.spec_from_file_location(f"dds_task_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
    except Exception as exc:  # the user's file: whatever it raises is its error, reported in one line
        raise ConfigError(
            path, "--task", f"could not be loaded ({type(exc).__name__}: {brief(str(exc), 80)})"
        ) from None
    fn = getattr(module, "task_loss", None)
    if not callable(fn):
        raise ConfigError(path, "task_loss", "missing: the file must define task_loss(result, view)")
    return fn


def patch_margin(sensor) -> int:
    """Patches start this far from the image's edges: the simulation has no depth within half a block of them."""
    return sensor.block_size_px // 2 + 1


def patch_corners(valid: np.ndarray, margin: int, count: int, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """``count`` random top-left corners (ys, xs) of PATCH_PX patches with at least MIN_VALID_SHARE depth, lying at
    least ``margin`` px from every edge (the simulation's border never has depth); fewer if the frame has fewer."""
    h, w = valid.shape
    inner = valid[margin : h - margin, margin : w - margin].astype(np.int64)
    if inner.shape[0] < PATCH_PX or inner.shape[1] < PATCH_PX:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    c = np.pad(inner.cumsum(0).cumsum(1), ((1, 0), (1, 0)))
    s = c[PATCH_PX:, PATCH_PX:] - c[:-PATCH_PX, PATCH_PX:] - c[PATCH_PX:, :-PATCH_PX] + c[:-PATCH_PX, :-PATCH_PX]
    ys, xs = np.nonzero(s >= MIN_VALID_SHARE * PATCH_PX * PATCH_PX)
    if len(ys) == 0:
        return ys, xs
    pick = rng.integers(0, len(ys), count)
    return ys[pick] + margin, xs[pick] + margin


def real_patch_pool(real: np.ndarray, margin: int, seed: int) -> torch.Tensor:
    """(M, 2, P, P): REAL_PATCHES_PER_FRAME normalised patches of every real frame, at least MIN_REAL_PATCHES in all
    (the pool D's batches come from)."""
    out = []
    per_frame = max(REAL_PATCHES_PER_FRAME, -(-MIN_REAL_PATCHES // len(real)))
    for i, frame in enumerate(real):
        valid = frame > 0
        ys, xs = patch_corners(valid, margin, per_frame, np.random.default_rng(seed_of(seed, REAL_STREAM, i)))
        if len(ys):
            d = torch.from_numpy(frame)
            v = torch.from_numpy(valid)
            out.append(normalised_patches(d, v, v.to(d.dtype), ys, xs))
    if not out:
        raise ConfigError(
            "--unpaired", "", f"no {PATCH_PX} px patch of the real frames has {MIN_VALID_SHARE:.0%} depth"
        )
    return torch.cat(out)


@dataclass(frozen=True)
class View:
    scene: int  # index into the scenes
    viewpoint: Viewpoint


def simulated_patches(pipe: DDSPipeline, scene: MitsubaScene, view: View, count: int, seed: int):
    """Render ``view`` (with gradients) and cut ``count`` normalised patches of it: (patches or None, SimResult)."""
    vp = view.viewpoint
    rot = torch.from_numpy(vp.rotation).float()
    trans = torch.from_numpy(vp.translation).float()
    res = pipe(scene, rot, trans, generator=torch.Generator().manual_seed(seed))
    cfg, loss = pipe.cfg, LossConfig()
    inside = border_mask(res.depth.shape, cfg.block_size_px)
    soft = soft_validity(res.peak, res.shadow, cfg.matching.min_zncc, loss.valid_temperature, inside)
    p = res.valid.to(soft.dtype) + soft - soft.detach()  # straight-through, as dds train's validity term
    valid = res.valid[0, 0]
    # A device writes whole millimetres (the real frames are uint16 PNGs): so do the simulated patches, by a
    # straight-through rounding (the value rounded, the gradient the depth's), so that D cannot tell the sets apart
    # by that lattice. (It did not change the sigma_n overshoot measured on two rooms a side: that came from the
    # rooms, docs/realism.md.)
    depth = res.depth[0, 0]
    depth = depth + (torch.round(depth * MM_PER_M) / MM_PER_M - depth).detach()
    ys, xs = patch_corners(valid.numpy(), patch_margin(cfg), count, np.random.default_rng(seed))
    if len(ys) == 0:
        return None, res
    return normalised_patches(depth, valid, p[0, 0], ys, xs), res


def run_unpaired(opts: UnpairedOptions) -> int:
    """The ``dds train --unpaired`` command. Returns 0; raises DDSError (the CLI prints it) on bad input."""
    check_unpaired_options(opts)
    names = parse_params(opts.params, PARAMETERS)  # dds train's, and the extensions' NAME.KEY
    core = [n for n in names if PARAMETERS[n].extension is None]
    sensor = nominal_sensor(TrainOptions(capture="", sensor=opts.sensor, params=opts.params, out=opts.out,
                                         postprocess=opts.postprocess), core)  # fmt: skip
    for name in names:
        ext = PARAMETERS[name].extension
        if ext is not None and ext not in sensor.extensions:
            raise ConfigError(opts.sensor, f"extensions.{ext}", f"is not on: --params {name} fits it")
    files = scene_files(opts.scenes)
    task = load_task(opts.task)
    real = read_set(opts.unpaired, "--unpaired", CLI_SOURCE)
    if real.shape[1:] != (sensor.height_px, sensor.width_px):
        raise ConfigError("--unpaired", "size", f"frames are {real.shape[2]} x {real.shape[1]}, the sensor's "
                                                f"{sensor.width_px} x {sensor.height_px}")  # fmt: skip
    scenes_cfg = [load_scene(f) for f in files]
    views_cfg = load_views(opts.views_config)
    out = Path(opts.out)
    outputs = [out, sensor_path_for(out)]
    inputs = (
        read_files(opts.sensor, sensor) + [opts.unpaired, *files] + ([opts.views_config] if opts.views_config else [])
    )
    check_outputs(outputs, inputs, overwrite=opts.overwrite, replaceable=outputs if opts.resume else ())
    pool = real_patch_pool(real, patch_margin(sensor), opts.seed)
    scenes = [MitsubaScene(c) for c in scenes_cfg]
    views = []
    for i, f in enumerate(files):
        drawn = sample_viewpoints(views_cfg, opts.seed, scene_key(f), opts.views)
        views += [View(i, vp) for vp in drawn]
    pipe = DDSPipeline(sensor)
    fp = FitParams(pipe, names)
    g_opt = torch.optim.Adam([{**g, "betas": G_BETAS} for g in fp.groups(opts.lr, opts.lr_physics)])
    with torch.random.fork_rng():
        torch.manual_seed(seed_of(opts.seed, D_INIT_STREAM, D_INIT_INDEX))
        disc = PatchClassifier()
    d_opt = torch.optim.Adam(disc.parameters(), lr=opts.lr_d, betas=D_BETAS)
    config = {"params": names, "seed": opts.seed, "views_per_step": opts.views_per_step, "patches": opts.patches,
              "views": opts.views, "scenes": [scene_key(f) for f in files],
              "lr": opts.lr, "lr_physics": opts.lr_physics, "lr_d": opts.lr_d, "steps": opts.steps,
              "average": opts.average, "postprocess": sensor.postprocess.kind}  # fmt: skip
    first_avg = opts.steps - max(1, round(opts.average * opts.steps))  # steps >= this are averaged
    state = {"step": 0, "history": [], "avg_sum": None, "avg_count": 0, "buffer": None}
    if opts.resume:
        _resume(out, config, fp, g_opt, disc, d_opt, state)
    report = Progress("train --unpaired", opts.steps, status=lambda: f"step {state['step']}")
    report.line(f"{len(pool)} real patches from {len(real)} frames; {len(views)} views of {len(files)} scenes")
    rows: list[dict] = []
    while state["step"] < opts.steps:
        step = state["step"]
        row = _step(pipe, scenes, views, fp, g_opt, disc, d_opt, pool, opts, state, task)
        if row is not None:
            rows.append(row)
        if step >= first_avg:
            snap, acc = fp.snapshot(), state["avg_sum"]
            state["avg_sum"] = snap if acc is None else [a + b for a, b in zip(acc, snap, strict=True)]
            state["avg_count"] += 1
        state["step"] += 1
        report.update(state["step"])
        if state["step"] % opts.log_every == 0 or state["step"] == opts.steps:
            entry = _history_row(rows, state["step"], fp.scalar_values())
            state["history"].append(entry)
            rows = []
            report.line(_line(entry, opts.steps))
            write_outputs(out, pipe, fp, _result(fp, state), _meta(opts, config, state, fp, g_opt, disc, d_opt))
    report.close()
    values = fp.scalar_values(_result(fp, state))
    shown = ", ".join(f"{k} = {v:.6g}" for k, v in values.items()) or "network weights"
    print(f"fitted {shown} (the mean over the last {state['avg_count']} of {opts.steps} steps)")
    print(f"wrote {out} and {sensor_path_for(out)}")
    return 0


def _step(pipe, scenes, views, fp, g_opt, disc, d_opt, pool, opts, state, task) -> dict | None:
    """``d_steps`` D steps and one G step; the row of losses and D's accuracies on its last batch (None: no simulated
    patch this step)."""
    step = state["step"]
    rng = np.random.default_rng(seed_of(opts.seed, VIEW_STREAM, step))
    chosen = [
        views[i] for i in rng.choice(len(views), size=opts.views_per_step, replace=len(views) < opts.views_per_step)
    ]
    pipe.zero_grad(set_to_none=True)
    fp.push()
    sims, extra = [], []
    for b, view in enumerate(chosen):
        sim, res = simulated_patches(pipe, scenes[view.scene], view, opts.patches,
                                     seed_of(opts.seed, PATCH_STREAM, step * opts.views_per_step + b))  # fmt: skip
        if sim is not None:
            sims.append(sim)
        if task is not None:
            extra.append(task(res, view.viewpoint))
    if not sims:
        return None
    sim = torch.cat(sims)
    buffer = torch.cat([sim.detach(), state["buffer"]])[: opts.history] if state["buffer"] is not None else sim.detach()
    state["buffer"] = buffer
    # D steps: real 1, simulated 0, the simulated ones from the history (detached: D's steps do not move the sensor).
    n = len(sim)
    for _ in range(opts.d_steps):
        real = pool[torch.from_numpy(rng.integers(0, len(pool), n))]
        old = buffer[torch.from_numpy(rng.integers(0, len(buffer), n))]
        d_opt.zero_grad(set_to_none=True)
        logit_r, logit_s = disc(real), disc(old)
        d_loss = F.binary_cross_entropy_with_logits(logit_r, torch.ones_like(logit_r)) + \
            F.binary_cross_entropy_with_logits(logit_s, torch.zeros_like(logit_s))  # fmt: skip
        d_loss.backward()
        d_opt.step()
    # G step: -log D(sim) under the updated D, into the sensor's coordinates only.
    for q in disc.parameters():
        q.requires_grad_(False)
    g_loss = F.softplus(-disc(sim)).mean()
    total = g_loss + (torch.stack(extra).sum() if extra else 0.0)
    for q in disc.parameters():
        q.requires_grad_(True)
    if total.requires_grad:
        total.backward()
        fp.pull_grads()
        decay = 1.0 - (1.0 - LR_END) * step / opts.steps  # a function of the step only: a resumed run follows it
        for group in g_opt.param_groups:
            group["lr"] = (opts.lr_physics if group["name"] == "physics" else opts.lr) * decay
        g_opt.step()
        g_opt.zero_grad(set_to_none=True)
        fp.project()
    return {"d_loss": float(d_loss.detach()), "g_loss": float(g_loss.detach()),
            "d_real": float((logit_r > 0).float().mean()), "d_sim": float((logit_s < 0).float().mean())}  # fmt: skip


def _history_row(rows: list[dict], step: int, values: dict) -> dict:
    keys = ("d_loss", "g_loss", "d_real", "d_sim")
    mean = {k: float(np.mean([r[k] for r in rows])) if rows else math.nan for k in keys}
    return {"step": step, **mean, "values": values}


def _line(entry: dict, steps: int) -> str:
    vals = "  ".join(f"{k} {v:.4g}" for k, v in entry["values"].items())
    return (f"step {entry['step']}/{steps}  D {entry['d_loss']:.3f} (right on real {entry['d_real']:.2f}, on "
            f"simulated {entry['d_sim']:.2f})  G {entry['g_loss']:.3f}  {vals}")  # fmt: skip


def _result(fp: FitParams, state: dict) -> list[torch.Tensor]:
    """The coordinates written: the running average once it has begun, else the current ones."""
    if not state["avg_count"]:
        return fp.snapshot()
    return [s / state["avg_count"] for s in state["avg_sum"]]


def _meta(opts, config, state, fp, g_opt, disc, d_opt) -> dict:
    return {
        "kind": META_KIND,
        "unpaired": str(Path(opts.unpaired).resolve()),
        "scenes": str(Path(opts.scenes).resolve()),
        "nominal_sensor": str(Path(opts.sensor).resolve()),
        "config": config,
        "fitted": fp.scalar_values(_result(fp, state)),
        "history": state["history"],
        "train_state": {
            "step": state["step"],
            "coordinates": fp.snapshot(),
            "avg_sum": state["avg_sum"],
            "avg_count": state["avg_count"],
            "buffer": state["buffer"],
            "optimizer": g_opt.state_dict(),
            "discriminator": disc.state_dict(),
            "discriminator_optimizer": d_opt.state_dict(),
        },
    }


def _resume(out: Path, config: dict, fp: FitParams, g_opt, disc, d_opt, state: dict) -> None:
    """Restore the coordinates, both players and their optimisers, the average and the step from ``out``."""
    meta = resume_meta(out, META_KIND, CLI_SOURCE, config, ignore=("steps",))
    ts = meta["train_state"]
    try:
        step, count = ts["step"], ts["avg_count"]
        if not all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in (step, count)):
            raise TypeError("step and avg_count must be integers >= 0")
        fp.load(ts["coordinates"])
        g_opt.load_state_dict(ts["optimizer"])
        disc.load_state_dict(ts["discriminator"])
        d_opt.load_state_dict(ts["discriminator_optimizer"])
        avg = None if ts["avg_sum"] is None else [a.clone() for a in ts["avg_sum"]]
        buffer = ts["buffer"]
        if buffer is not None and (not isinstance(buffer, torch.Tensor) or buffer.shape[1:] != (2, PATCH_PX, PATCH_PX)):
            raise TypeError("buffer must be a (M, 2, P, P) tensor")
        state.update(step=step, avg_count=count, avg_sum=avg, history=list(meta["history"]), buffer=buffer)
    except RESUME_ERRORS as exc:
        raise malformed_state(out, exc) from None
