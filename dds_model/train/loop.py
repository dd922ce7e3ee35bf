"""``dds train`` (paper 4.2, A.1): fit sensor parameters to a measured capture folder.

Every frame's scene and pose is simulated (``samples`` times, with independent noise) and compared with the measured
depth by the losses of ``losses.py``; Adam moves the chosen parameters in the coordinates of ``fitting.py``. Frames are
split once into fitting and held-out frames (every ``heldout_every``-th frame is held out); after each epoch the
held-out loss is evaluated with fixed noise seeds, the best parameters so far are kept, and training stops when the
held-out loss has not improved for ``patience`` epochs.

All randomness comes from the seed: the frame order of epoch e from (seed, e), the noise of step k from (seed, k), the
held-out noise of frame i from (seed, i). Nothing depends on a generator's running state, so a run resumed from a
checkpoint (which stores the step, the coordinates and Adam's state) continues exactly as an uninterrupted one.

Outputs, both written atomically after every epoch: CKPT (``checkpoint.save_checkpoint``: the fitted sensor, the best
parameters, and in ``meta`` the history and the resume state) and CKPT's stem + ``.sensor.yaml`` (the nominal sensor
with the fitted values, for ``dds simulate --sensor``; a fitted pattern goes to stem + ``.pattern.png`` beside it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import torch

from dds_model.base.atomic import atomic_write, check_outputs
from dds_model.base.conventions import MM_PER_M, UINT16_MAX
from dds_model.base.errors import ConfigError, DDSError, brief
from dds_model.base.progress import Progress
from dds_model.config import PostprocessConfig, SensorConfig, load_sensor, save_sensor
from dds_model.config.inputs import read_files
from dds_model.data.checkpoint import read_checkpoint, save_checkpoint
from dds_model.data.io import check_valid_depth, input_files, read_capture
from dds_model.sim.pipeline import DDSPipeline
from dds_model.sim.scene import MitsubaScene
from dds_model.train.fitting import PARAMS, FitParams, check_finite, parse_params
from dds_model.train.losses import LossConfig, frame_losses

META_KIND = "dds-train-1"
EVAL_STREAM = 1  # seed stream of the held-out noise (stream 0 is the training steps, 2 the frame order)
ORDER_STREAM = 2

# Bounds of the rates and weights, checked before the capture is read: beyond them a run only diverges (an Adam step
# of more than 10 in log / linear coordinates, a schedule that grows the rates, a loss term that drowns the rest).
MAX_LR = 10.0
MAX_LR_DECAY = 1.0
MAX_LOSS_WEIGHT = 1e6


@dataclass(frozen=True)
class TrainOptions:
    """What ``dds train`` is asked to do (the option names of the command line, whose errors name them)."""

    capture: str | Path  # measured capture folder (docs/formats.md)
    sensor: str | Path  # nominal sensor file to start from
    params: str  # comma-separated parameters to fit (``fitting.PARAMS``)
    out: str | Path  # checkpoint to write; the fitted sensor goes to STEM.sensor.yaml beside it
    epochs: int = 20  # passes over the fitting frames, >= 1
    batch: int = 1  # frames per step, >= 1
    samples: int = 2  # simulations (noise draws) per frame, 1 or 2
    lr: float = 1e-3  # Adam learning rate of the pattern and conv weights, > 0
    lr_physics: float = 0.02  # Adam learning rate of the physical scalars, > 0
    lr_decay: float = 1.0  # both learning rates times this after each epoch, > 0
    seed: int = 0  # seed of all noise and of the frame order
    heldout_every: int = 4  # hold out every k-th frame; 0 = none
    patience: int = 5  # epochs without held-out improvement before stopping, >= 1
    postprocess: str | None = None  # post-process kind (none, normal, conv); None: the sensor's, or conv if fitted
    resume: bool = False  # continue the run stored in ``out``
    overwrite: bool = False  # replace an existing checkpoint (and its sensor file)
    huber_delta_mm: float = LossConfig.huber_delta_m * MM_PER_M  # pseudo-Huber delta of the depth term, mm, > 0
    w_grad: float = LossConfig.w_grad  # weight of the Sobel-gradient term
    w_valid: float = LossConfig.w_valid  # weight of the validity term


@dataclass(frozen=True)
class Measured:
    """The measured frames of a capture folder as tensors."""

    depth: torch.Tensor  # (N, 1, H, W) metres, 0 invalid
    rotation: torch.Tensor  # (N, 3, 3) camera optical frame to world
    translation: torch.Tensor  # (N, 3) metres


def load_measured(capture, sensor: SensorConfig, sensor_source: str) -> Measured:
    """Read every frame's depth (validated: file, type, size) before anything is written."""
    h, w = capture.sensor.height_px, capture.sensor.width_px
    if (sensor.height_px, sensor.width_px) != (h, w):
        raise ConfigError(
            sensor_source, "image", f"is {sensor.width_px} x {sensor.height_px}, the capture's frames are {w} x {h}"
        )
    depth = np.stack([capture.depth_mm(i).astype(np.float32) / MM_PER_M for i in range(len(capture.frames))])
    check_valid_depth(capture, depth, sensor)  # all zeros would train to a checkpoint of NaN losses
    rot = np.stack([f.rotation for f in capture.frames])
    trans = np.stack([f.translation for f in capture.frames])
    return Measured(torch.from_numpy(depth)[:, None], torch.from_numpy(rot).float(), torch.from_numpy(trans).float())


def split_frames(n: int, heldout_every: int) -> tuple[list[int], list[int]]:
    """(fitting, held-out) frame indices: index i is held out when (i + 1) % heldout_every == 0."""
    held = [i for i in range(n) if heldout_every > 0 and (i + 1) % heldout_every == 0]
    fit = [i for i in range(n) if i not in held]
    if not fit:
        raise ConfigError("--heldout-every", "", f"leaves no fitting frame out of {n}")
    return fit, held


def seed_of(seed: int, stream: int, index: int) -> int:
    """A 63-bit seed for (seed, stream, index), independent across streams and indices."""
    return int(np.random.SeedSequence([seed, stream, index]).generate_state(2, np.uint64)[0] >> np.uint64(1))


def mean_rows(rows: list[dict[str, float]]) -> dict[str, float]:
    """Per key, the mean of the finite values (NaN if none: e.g. an RMSE where no pixel was valid in both)."""
    out = {}
    for k in rows[0] if rows else ():
        finite = [r[k] for r in rows if math.isfinite(r[k])]
        out[k] = sum(finite) / len(finite) if finite else math.nan
    return out


def simulate_batch(pipe, scene, data: Measured, frames: list[int], samples: int, seed: int):
    """Simulate ``samples`` noise draws of each frame: SimResult with S * F frames, sample s of frame f at s * F + f."""
    idx = torch.tensor(frames * samples)
    gen = torch.Generator().manual_seed(seed)
    return pipe(scene, data.rotation[idx], data.translation[idx], generator=gen)


def batch_losses(pipe, res, data: Measured, frames: list[int], samples: int, loss_cfg: LossConfig):
    m = pipe.cfg.matching
    return frame_losses(
        res.depth,
        res.valid,
        res.peak,
        res.shadow,
        data.depth[frames],
        samples,
        m.min_zncc,
        pipe.cfg.block_size_px,
        loss_cfg,
    )


@torch.no_grad()
def evaluate(pipe, scene, data, frames, opts, loss_cfg) -> dict[str, float]:
    """Mean loss terms over ``frames``, each simulated with its own fixed seed (comparable across epochs)."""
    rows = []
    for i in frames:
        res = simulate_batch(pipe, scene, data, [i], opts.samples, seed_of(opts.seed, EVAL_STREAM, i))
        rows.append(batch_losses(pipe, res, data, [i], opts.samples, loss_cfg).as_floats())
    return mean_rows(rows)


def sensor_path_for(out: Path) -> Path:
    return out.with_name(out.stem + ".sensor.yaml")


def pattern_path_for(out: Path) -> Path:
    return out.with_name(out.stem + ".pattern.png")


def write_outputs(out: Path, pipe: DDSPipeline, fp: FitParams, best, meta: dict) -> SensorConfig:
    """Write CKPT (best parameters) and the fitted sensor file (plus the pattern image when it is fitted): the
    pipeline's nominal sensor with the best values, written back through the parameter table (``to_sensor``)."""
    current = fp.snapshot()
    fp.push(best)
    check_finite(fp.scalar_values(best))
    cfg = pipe.to_sensor()
    snap = DDSPipeline(cfg)
    snap.load_state_dict(pipe.state_dict())
    fp.push(current)
    save_checkpoint(out, snap, meta)
    file_cfg = cfg
    if "pattern" in fp.names:
        png = pattern_path_for(out)
        img = np.rint(snap.capture.pattern.image.detach().clamp(0, 1).numpy() * UINT16_MAX).astype(np.uint16)
        atomic_write(png, lambda p: _write_png(p, img))
        file_cfg = cfg.replace(pattern=replace(cfg.pattern, source="image", path=str(png.resolve())))
    atomic_write(sensor_path_for(out), lambda p: save_sensor(file_cfg, p))
    return cfg


def _write_png(path: Path, img: np.ndarray) -> None:
    if not cv2.imwrite(str(path), img):
        raise OSError(f"{path}: could not write PNG")


def _check_options(opts: TrainOptions) -> None:
    for name, value, lo in (
        ("--epochs", opts.epochs, 1),
        ("--batch", opts.batch, 1),
        ("--patience", opts.patience, 1),
        ("--heldout-every", opts.heldout_every, 0),
    ):
        if value < lo:
            raise DDSError(f"{name}: must be >= {lo}, got {value}")
    positive = (
        ("--lr", opts.lr),
        ("--lr-physics", opts.lr_physics),
        ("--huber-delta-mm", opts.huber_delta_mm),
        ("--lr-decay", opts.lr_decay),
    )
    for name, value in positive:
        if not (math.isfinite(value) and value > 0):
            raise DDSError(f"{name}: must be a positive number, got {value}")
    for name, value, hi in (("--lr", opts.lr, MAX_LR), ("--lr-physics", opts.lr_physics, MAX_LR),
                            ("--lr-decay", opts.lr_decay, MAX_LR_DECAY)):  # fmt: skip
        if value > hi:
            raise DDSError(f"{name}: must be at most {hi:g}, got {value}")
    for name, value in (("--w-grad", opts.w_grad), ("--w-valid", opts.w_valid)):  # 0 turns a term off
        if not (math.isfinite(value) and 0 <= value <= MAX_LOSS_WEIGHT):
            raise DDSError(f"{name}: must be a number in 0..{MAX_LOSS_WEIGHT:g}, got {value}")
    if Path(opts.out).is_dir():
        raise ConfigError(opts.out, "--out", "is a folder; give a checkpoint file name")


def nominal_sensor(opts: TrainOptions, names: list[str]) -> SensorConfig:
    """The --sensor file, with the post-process kind that --postprocess or the fitted parameters ask for."""
    sensor = load_sensor(opts.sensor)
    kind = opts.postprocess or ("conv" if "conv" in names else sensor.postprocess.kind)
    if kind != sensor.postprocess.kind:
        sensor = sensor.replace(
            postprocess=PostprocessConfig(
                kind=kind, sigma_m=sensor.postprocess.sigma_m, hidden=sensor.postprocess.hidden
            )
        )
    for name in names:
        need = PARAMS[name].needs_postprocess
        if need is not None and need != kind:
            raise ConfigError(opts.sensor, "postprocess.kind", f"is {kind}; fitting {name} needs {need}")
    return sensor


def run_train(opts: TrainOptions) -> int:
    """The ``dds train`` command. Returns 0; raises DDSError (the CLI prints it) on bad input."""
    _check_options(opts)
    names = parse_params(opts.params)
    sensor = nominal_sensor(opts, names)
    capture = read_capture(opts.capture)
    out = Path(opts.out)
    outputs = [out, sensor_path_for(out)] + ([pattern_path_for(out)] if "pattern" in names else [])
    inputs = read_files(opts.sensor, sensor, input_files(capture))
    check_outputs(outputs, inputs, overwrite=opts.overwrite, replaceable=outputs if opts.resume else ())
    data = load_measured(capture, sensor, opts.sensor)
    fit, held = split_frames(len(capture.frames), opts.heldout_every)
    loss_cfg = LossConfig(huber_delta_m=opts.huber_delta_mm / MM_PER_M, w_grad=opts.w_grad, w_valid=opts.w_valid)
    out.parent.mkdir(parents=True, exist_ok=True)
    scene = MitsubaScene(capture.scene)
    pipe = DDSPipeline(sensor)
    fp = FitParams(pipe, names)
    opt = torch.optim.Adam(fp.groups(opts.lr, opts.lr_physics))
    config = {
        "params": names,
        "seed": opts.seed,
        "batch": opts.batch,
        "samples": opts.samples,
        "heldout_every": opts.heldout_every,
        "lr": opts.lr,
        "lr_physics": opts.lr_physics,
        "lr_decay": opts.lr_decay,
        "loss": loss_cfg.to_dict(),
        "postprocess": sensor.postprocess.kind,
    }
    state = {"step": 0, "epoch": 0, "best_loss": math.inf, "best_epoch": -1, "bad_epochs": 0, "history": []}
    best = fp.snapshot()
    if opts.resume:
        best = _resume(out, config, fp, opt, state)
    else:
        state["start"] = evaluate(pipe, scene, data, held or fit, opts, loss_cfg)
    last = {"loss": math.nan}
    report = Progress("train", opts.epochs * math.ceil(len(fit) / opts.batch),
                      status=lambda: f"epoch {state['epoch'] + 1}  loss {last['loss']:.4g}")  # fmt: skip
    which = "held-out" if held else "fitting"
    report.line(f"nominal: {which} loss {state['start']['loss']:.4g} (rmse {state['start']['rmse_mm']:.1f} mm)")
    while state["epoch"] < opts.epochs and state["bad_epochs"] < opts.patience:
        epoch = state["epoch"]
        for group in opt.param_groups:  # a function of the epoch only, so a resumed run follows the same schedule
            group["lr"] = (opts.lr_physics if group["name"] == "physics" else opts.lr) * opts.lr_decay**epoch
        order = np.random.default_rng(seed_of(opts.seed, ORDER_STREAM, epoch)).permutation(fit).tolist()
        fit_mean = _fit_epoch(pipe, scene, data, fp, opt, order, opts, loss_cfg, state, report, last)
        ev = evaluate(pipe, scene, data, held, opts, loss_cfg) if held else {}
        score = ev["loss"] if ev else fit_mean["loss"]
        state["epoch"] += 1
        if score < state["best_loss"] or not held:
            state.update(best_loss=score, best_epoch=epoch, bad_epochs=0)
            best = fp.snapshot()
        else:
            state["bad_epochs"] += 1
        values = fp.scalar_values()
        state["history"].append(
            {"epoch": epoch, "step": state["step"], "fit": fit_mean, "heldout": ev, "values": values}
        )
        report.line(epoch_line(state, opts.epochs, fit_mean, ev, values))
        write_outputs(out, pipe, fp, best, _meta(opts, capture, fit, held, config, state, fp, opt, best))
    report.close()
    stopped = state["bad_epochs"] >= opts.patience
    values = fp.scalar_values(best)
    shown = ", ".join(f"{k} = {v:.6g}" for k, v in values.items()) or "network weights"
    print(
        f"fitted {shown} (best held-out loss {state['best_loss']:.5g} at epoch {state['best_epoch'] + 1}"
        f"{', stopped early' if stopped else ''})"
    )
    print(f"wrote {out} and {sensor_path_for(out)}")
    return 0


def _fit_epoch(pipe, scene, data, fp, opt, order, opts, loss_cfg, state, report, last) -> dict[str, float]:
    """One pass over ``order`` in batches of ``opts.batch`` frames; returns the mean loss terms (``last["loss"]``:
    the latest step's loss, for the progress bar)."""
    rows = []
    for b in range(0, len(order), opts.batch):
        frames = order[b : b + opts.batch]
        pipe.zero_grad(set_to_none=True)
        fp.push()
        res = simulate_batch(pipe, scene, data, frames, opts.samples, seed_of(opts.seed, 0, state["step"]))
        terms = batch_losses(pipe, res, data, frames, opts.samples, loss_cfg)
        if terms.total.requires_grad:  # False only when no pixel is valid anywhere (nothing to learn from)
            terms.total.backward()
            fp.pull_grads()
            opt.step()
            opt.zero_grad(set_to_none=True)
            fp.project()
        state["step"] += 1
        rows.append(terms.as_floats())
        last["loss"] = rows[-1]["loss"]
        report.update(state["step"])
    fp.push()
    return mean_rows(rows)


def epoch_line(state: dict, epochs: int, fit: dict, ev: dict, values: dict) -> str:
    """The line each epoch leaves on stderr: the losses, the valid shares and the fitted values."""
    held = f"  held-out {ev['loss']:.4g} (rmse {ev['rmse_mm']:.1f} mm)" if ev else ""
    vals = "  ".join(f"{k} {v:.4g}" for k, v in values.items())
    return (
        f"epoch {state['epoch']}/{epochs}  fit {fit['loss']:.4g}{held}  "
        f"valid {fit['valid_sim']:.3f}/{fit['valid_meas']:.3f}  {vals}"
    )


def _meta(opts, capture, fit, held, config, state, fp, opt, best) -> dict:
    return {
        "kind": META_KIND,
        "capture": str(Path(opts.capture).resolve()),
        "nominal_sensor": str(Path(opts.sensor).resolve()),
        "fit_frames": [capture.frames[i].frame for i in fit],
        "heldout_frames": [capture.frames[i].frame for i in held],
        "config": config,
        "fitted": fp.scalar_values(best),
        "best_epoch": state["best_epoch"],
        "best_heldout_loss": state["best_loss"],
        "heldout_start": state["start"],
        "history": state["history"],
        # Resume state: the current (not the best) coordinates, Adam's state and the counters. Tensors load under
        # weights_only=True like the state_dict's.
        "train_state": {
            "step": state["step"],
            "epoch": state["epoch"],
            "bad_epochs": state["bad_epochs"],
            "coordinates": fp.snapshot(),
            "best_coordinates": [b.clone() for b in best],
            "optimizer": opt.state_dict(),
        },
    }


# What reading a checkpoint's resume state can raise when a value is missing or of the wrong kind.
RESUME_ERRORS = (KeyError, TypeError, ValueError, AttributeError, IndexError, RuntimeError)


def resume_meta(out: Path, kind: str, command: str, config: dict, ignore: tuple[str, ...] = ()) -> dict:
    """The meta of the checkpoint ``out`` a ``--resume`` continues: written by ``command`` (its ``kind``), with a
    train state, and the same ``config`` as this run (but the keys in ``ignore``).

    Raises:
        ConfigError: naming the field that is missing or differs.
    """
    if not out.is_file():
        raise ConfigError(out, "--resume", "no checkpoint to resume from")
    meta = read_checkpoint(out).get("meta", {})
    if not isinstance(meta, dict) or meta.get("kind") != kind or not isinstance(meta.get("train_state"), dict):
        raise ConfigError(out, "meta.kind", f"not a checkpoint written by {command}")
    if not isinstance(meta.get("config"), dict):
        raise ConfigError(out, "meta.config", f"missing or not a mapping: not a checkpoint written by {command}")
    for key, value in config.items():
        if key not in ignore and meta["config"].get(key) != value:
            got = brief(meta["config"].get(key))
            raise ConfigError(out, f"meta.config.{key}", f"is {got}, this run asks {brief(value)}")
    return meta


def malformed_state(out: Path, exc: BaseException) -> ConfigError:
    """The one-line error of a resume state that could not be read (one of RESUME_ERRORS)."""
    what = f"missing {exc}" if isinstance(exc, KeyError) else f"{type(exc).__name__}: {brief(str(exc), 80)}"
    return ConfigError(out, "meta.train_state", f"malformed resume state ({what})")


def _resume(out: Path, config: dict, fp: FitParams, opt, state: dict) -> list[torch.Tensor]:
    """Restore coordinates, Adam's state and counters from ``out``; returns the best coordinates so far."""
    meta = resume_meta(out, META_KIND, "dds train", config)
    ts = meta["train_state"]
    try:
        counters = {k: ts[k] for k in ("step", "epoch", "bad_epochs")}
        if not all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in counters.values()):
            raise TypeError("counters must be integers >= 0")
        best = [b.clone() for b in ts["best_coordinates"]]
        fp.load(ts["coordinates"])
        opt.load_state_dict(ts["optimizer"])
        state.update(
            **counters,
            history=list(meta["history"]),
            best_loss=float(meta["best_heldout_loss"]),
            best_epoch=int(meta["best_epoch"]),
            start=dict(meta["heldout_start"]),
        )
    except RESUME_ERRORS as exc:
        raise malformed_state(out, exc) from None
    return best
