"""``dds optimize``: inverse problems solved through the simulator's gradients (paper 4.3, Figure 6).

Tasks (``TASKS``):

- ``pose-for-precision`` (Fig. 6B): an object (a plane, say, tilted by alpha) is rotated about its own origin to
  minimise the L1 error between its simulated depth and its noise-free depth (on the pixels with depth), averaged
  over ``NOISE_SEEDS`` noise draws, fresh at every step (a stochastic gradient: with the same draws at every step the
  plane stalls 11 .. 21 deg from fronto-parallel, in minima of those draws); the before / after losses are taken on
  the same draws (``--seed``). Gradients run through
  the whole simulator: Mitsuba's AD of the hit points (``scene.ObjectMotion``), the pattern lookup, the soft block
  matcher and the depth conversion; the noise-free depth's own dependence on the pose is kept too.
- ``pattern-for-scene`` (Fig. 6C): the scene stays as it is and the projector's pattern image (every cell's
  intensity, kept in [0, 1]) is optimised for the same L1 error; the references are rendered from the pattern being
  optimised, so both sides of the matching follow it. Whether the gain generalises is measured on held-out scenes:
  the objects turned by HELD_OUT_TILTS_DEG about the world's y axis, under other noise draws. One band only: the
  capture is monochrome (one IR band, one reflectance per object), so the paper's spectral variant does not apply.
  The optimised pattern is written as ``pattern.png`` (16-bit) and the sensor file names it.
- ``pose-from-scan``: the poses of known objects (``--object``, repeated for several, each with its own pose) are
  recovered from a measured depth frame (``--capture``: frame 0 and its camera pose): a global stage over each
  object's rotation, Gauss-Newton steps of a robust point-to-plane objective between the objects' visible surface
  (the simulator's ray trace) and the scan, then rounds against the measurement less the simulated sensor's error
  (``pose_from_scan``, ``scan_fit``; docs/inverse.md). The best poses are kept (never worse than the start by the
  loss); result.json says whether it ``converged``, and stderr says so when it did not. When the capture's own
  scene.yaml holds the objects, the rotation and translation errors against it are reported.

The scene's camera is the capture's first pose for ``pose-from-scan`` and the origin (identity) otherwise, as in
``dds simulate``. Every run writes ``scene.yaml`` and ``sensor.yaml`` (the optimised files, the formats of the
inputs, so ``dds simulate`` takes them), ``history.csv`` (loss and parameters per step), ``before.png`` /
``after.png``, ``result.json`` (and ``pattern.png``) into ``--out``, which appears complete or not at all.
"""

from __future__ import annotations

import csv
import json
import math
import sys
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from dds_model.base.atomic import atomic_folder, check_outputs
from dds_model.base.conventions import matrix_to_rpy_deg, rpy_deg_to_matrix
from dds_model.base.errors import ConfigError, DDSError
from dds_model.base.progress import progress
from dds_model.config import SceneConfig, SensorConfig, load_scene, load_sensor, save_sensor, scene_to_dict
from dds_model.config.inputs import read_files
from dds_model.data.io import input_files, read_capture, write_png_u16
from dds_model.sim.pipeline import DDSPipeline
from dds_model.sim.scene import MitsubaScene, ObjectMotion

TASKS = ("pose-for-precision", "pattern-for-scene", "pose-from-scan")
OUTPUT_FILES = ("scene.yaml", "sensor.yaml", "pattern.png", "history.csv", "before.png", "after.png", "result.json")
# (steps, learning rate) per task: Adam's step is about lr per parameter unit (degrees; metres for translations).
# pose-from-scan takes Gauss-Newton steps (no learning rate).
DEFAULTS = {"pose-for-precision": (60, 2.0), "pattern-for-scene": (60, 0.05), "pose-from-scan": (30, None)}
MAX_STEPS = 10_000
LR_FLOOR = 0.05  # the learning rate decays (cosine) to this share of --lr by the last step
MAX_LR = 100.0
NOISE_SEEDS = 2  # noise draws averaged per step (seed, seed + 1)
# pattern-for-scene: the held-out scenes are the scene's objects turned by these angles about the world's y axis
# (each about its own origin), under other noise draws (HELD_OUT_SEED_OFFSET + seed, + 1).
HELD_OUT_TILTS_DEG = (-15.0, 15.0)
HELD_OUT_SEED_OFFSET = 100
# pattern-for-scene's training draws its noise afresh every step (seed + TRAIN_SEED_OFFSET + 2 step, + 1): with fixed
# draws the training L1 fell about twice as fast as the held-out one (the pattern learns the draws).
TRAIN_SEED_OFFSET = 1000
HOLE_WEIGHT_M = 0.2  # metres of loss per unit of mean ZNCC deficit below min_zncc + HOLE_MARGIN
HOLE_MARGIN = 0.05
PATTERN_PNG_MAX = 65535
INITIALS = ("file", "icp")  # pose-from-scan's --initial: the global stage's starts, without or with open3d's ICP
MAX_PIXELS_LIMIT = 100_000_000  # --max-pixels at most
ALL_OBJECTS = "all"  # pose-from-scan's --object all: every movable object (movable_indices)
RESIDUAL_INLIER_M = 0.05  # pose-from-scan's report: pixels within this of the fitted surface are its inliers


@dataclass(frozen=True)
class Problem:
    """What a task optimises: the sensor, the scene, the object's index, the camera pose, and (pose-from-scan) the
    measured depth (H, W) metres, 0 = no data, and the object's true pose if the capture holds it."""

    sensor: SensorConfig
    scene: SceneConfig
    index: int  # the (first) object to move
    rotation: torch.Tensor
    translation: torch.Tensor
    measured: np.ndarray | None = None
    truth: tuple[np.ndarray, np.ndarray] | None = None  # (rotation (3, 3), translation (3,)) of the object
    indices: tuple[int, ...] = ()  # pose-from-scan: every object to move (index first)
    truths: tuple = ()  # pose-from-scan: each one's true pose, or None
    inputs: tuple[Path, ...] = ()  # the files read besides the sensor's and scene's (the capture folder's)


def movable_indices(scene: SceneConfig) -> tuple[int, ...]:
    """The objects ``--object all`` fits: every object that is not a plane primitive (a plane is the static
    background: a wall, a floor; the scene format has no flag for it). A table modelled as a box counts as movable;
    name the objects to fit instead when it should stay."""
    return tuple(i for i, o in enumerate(scene.objects) if not o.is_plane)


def object_index(scene: SceneConfig, name: str | None) -> int:
    """The index of the object called ``name`` (None: the scene's only object, else an error naming the choices)."""
    names = [o.name for o in scene.objects]
    if name is None:
        if len(names) == 1:
            return 0
        raise DDSError(f"--object: the scene has {len(names)} objects ({', '.join(names)}); name the one to optimise")
    if name not in names:
        raise ConfigError(scene.source, "objects", f"no object named {name!r} (objects: {', '.join(names)})")
    return names.index(name)


def moved_scene(scene: SceneConfig, index: int, rpy_deg: np.ndarray, translation: np.ndarray) -> SceneConfig:
    """The scene with object ``index`` moved as ObjectMotion moves it (rotation about its origin, world axes)."""
    obj = scene.objects[index]
    r = rpy_deg_to_matrix(rpy_deg) @ rpy_deg_to_matrix(obj.pose.rotation_rpy_deg)
    pose = replace(obj.pose, translation=tuple(float(v) for v in np.add(obj.pose.translation, translation)),
                   rotation_rpy_deg=tuple(float(v) for v in matrix_to_rpy_deg(r)))  # fmt: skip
    objects = list(scene.objects)
    objects[index] = replace(obj, pose=pose)
    return replace(scene, objects=tuple(objects))


def object_pose(scene: SceneConfig, index: int) -> tuple[np.ndarray, np.ndarray]:
    obj = scene.objects[index]
    return rpy_deg_to_matrix(obj.pose.rotation_rpy_deg), np.asarray(obj.pose.translation, dtype=np.float64)


def rotation_error_deg(a: np.ndarray, b: np.ndarray) -> float:
    """The angle of the rotation a^T b, degrees."""
    c = (np.trace(a.T @ b) - 1.0) / 2.0
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def line_angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle between the lines along unit vectors a and b (sign ignored), 0 .. 90 deg."""
    return math.degrees(math.acos(min(1.0, abs(float(a @ b)))))


def facing_angle_deg(scene: SceneConfig, index: int, camera_rotation: np.ndarray) -> float:
    """Angle between the object's local z axis (a plane's normal) and the camera's optical axis, 0 .. 90 deg."""
    normal = object_pose(scene, index)[0][:, 2]
    return line_angle_deg(normal, np.asarray(camera_rotation, dtype=np.float64)[:, 2])


def _motion(n_obj: int, index: int, rpy: torch.Tensor, translation: torch.Tensor | None = None) -> ObjectMotion:
    """An ObjectMotion that moves object ``index`` only (the parameters are its (3,) rotation and translation)."""
    rows = torch.zeros(n_obj, 3)
    one = torch.nn.functional.one_hot(torch.tensor(index), n_obj).to(torch.float32)[:, None]
    rot = rows + one * rpy[None]
    trans = None if translation is None else rows + one * translation[None]
    return ObjectMotion(translation=trans, rotation_rpy_deg=rot)


def precision_loss(pipe: DDSPipeline, scene: MitsubaScene, problem: Problem, motion: ObjectMotion, seed: int,
                   hole_weight: float = 0.0):  # fmt: skip
    """Mean over NOISE_SEEDS draws of the L1 error (m) between simulated and noise-free depth on valid pixels; and
    the last draw's (H, W) error map (m, NaN where no depth).

    ``hole_weight`` > 0 adds hole_weight x the mean over surface pixels of max(0, min_zncc + HOLE_MARGIN - peak):
    the L1 over valid pixels alone can be lowered by losing the worst pixels (validity itself has no gradient), the
    correlation peak that decides validity has one."""
    total, err_map = 0.0, None
    tau = pipe.cfg.matching.min_zncc + HOLE_MARGIN
    for k in range(NOISE_SEEDS):
        gen = torch.Generator().manual_seed(seed + k)
        res = pipe(scene, problem.rotation, problem.translation, motion, gen)
        valid = res.valid & (res.depth_clean > 0)
        err = (res.depth - res.depth_clean).abs()
        total = total + (err * valid).sum() / valid.sum().clamp_min(1) / NOISE_SEEDS
        if hole_weight > 0:
            surface = res.depth_clean > 0
            deficit = (torch.relu(tau - res.peak) * surface).sum() / surface.sum().clamp_min(1)
            total = total + hole_weight * deficit / NOISE_SEEDS
        err_map = torch.where(valid, err, torch.full_like(err, math.nan))[0, 0].detach().numpy()
    return total, err_map


def _figure(err_m: np.ndarray, title: str, path: Path, signed: bool = False) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.2, 4.0))
    mm = err_m * 1000.0
    finite = mm[np.isfinite(mm)]
    top = float(np.percentile(np.abs(finite), 99)) if finite.size else 1.0
    im = ax.imshow(mm, cmap="coolwarm" if signed else "magma", vmin=-top if signed else 0.0, vmax=max(top, 1e-3))
    fig.colorbar(im, ax=ax, label="depth residual (mm)" if signed else "|depth error| (mm)")
    ax.set_title(title, fontsize=9)
    ax.set_axis_off()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _frozen_pipeline(sensor: SensorConfig) -> DDSPipeline:
    """The sensor's pipeline in eval mode with no parameter requiring grad (only what a task optimises does), its
    expected response: without a ``unit_distortion``. A unit's pattern is one draw of the static error units have;
    a measured scan comes from another unit (pose-from-scan fitted to the real NYU floor with the preset's unit 0
    left 17.9 mm of residual, without it 14.1), and a pose cannot make a unit's static pattern more precise."""
    pipe = DDSPipeline(sensor.expected_response()).eval()
    for p in pipe.parameters():
        p.requires_grad_(False)
    return pipe


class OneScaleAdam(torch.optim.Optimizer):
    """Adam with one second moment for the whole gradient (its squared norm) instead of one per coordinate.

    Adam divides each coordinate by its own gradient scale, so a direction whose gradient is only noise (a plane's
    rotation about its own normal) takes steps of lr all the same and random-walks: from 40 deg the plane ended with
    15 .. 17 deg of spurious in-plane yaw. With one scale, a coordinate moves in proportion to its share of the
    gradient (those directions stayed within 2 deg, the facing angle as before). A step is about lr in norm.
    """

    def __init__(self, params, lr: float, betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-12):
        super().__init__(params, {"lr": lr, "betas": betas, "eps": eps})
        self._t, self._v = 0, 0.0

    @torch.no_grad()
    def step(self, closure=None):
        params = [p for g in self.param_groups for p in g["params"] if p.grad is not None]
        b1, b2 = self.param_groups[0]["betas"]
        self._t += 1
        self._v = b2 * self._v + (1 - b2) * sum(float((p.grad**2).sum()) for p in params)
        scale = math.sqrt(self._v / (1 - b2**self._t))
        for group in self.param_groups:
            for p in group["params"]:
                if p.grad is None:
                    continue
                m = self.state[p].setdefault("m", torch.zeros_like(p))
                m.mul_(b1).add_(p.grad, alpha=1 - b1)
                p.sub_(group["lr"] * m / (1 - b1**self._t) / (scale + group["eps"]))


def _descend(opt, lr: float, steps: int, task: str, loss_at, columns, project=None) -> list[dict]:
    """``steps`` optimiser steps on ``loss_at(step)`` (a scalar tensor) with a cosine decay of lr to LR_FLOOR * lr and
    a progress line with the L1; ``project()`` (no grad) after each step; returns the history rows (step, loss and
    ``columns()``, taken before the step)."""
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=steps, eta_min=LR_FLOOR * lr)
    history = []
    state = {"loss": math.nan}
    for step in progress(range(steps), f"optimize {task}", status=lambda: f"L1 {state['loss'] * 1000:.3f} mm"):
        opt.zero_grad()
        loss = loss_at(step)
        loss.backward()
        state["loss"] = float(loss.detach())
        history.append({"step": step, "loss": state["loss"], **columns()})
        opt.step()
        sched.step()
        if project is not None:
            with torch.no_grad():
                project()
    return history


def _optimise_pose_for_precision(problem: Problem, steps: int, lr: float, seed: int):
    pipe = _frozen_pipeline(problem.sensor)
    ms = MitsubaScene(problem.scene)
    rpy = torch.zeros(3, requires_grad=True)
    with torch.no_grad():
        before, first_map = precision_loss(pipe, ms, problem, _motion(ms.num_objects, problem.index, rpy), seed)

    def loss_at(step: int) -> torch.Tensor:
        motion = _motion(ms.num_objects, problem.index, rpy)
        return precision_loss(pipe, ms, problem, motion, seed + TRAIN_SEED_OFFSET + 2 * step)[0]

    history = _descend(OneScaleAdam([rpy], lr=lr), lr, steps, "pose-for-precision", loss_at, lambda: _rpy_columns(rpy))
    with torch.no_grad():
        final, last_map = precision_loss(pipe, ms, problem, _motion(ms.num_objects, problem.index, rpy), seed)
    result = rpy.detach().numpy().astype(np.float64)
    if float(final) >= float(before):  # never hand back a worse pose than the start (DESIGN section 12)
        print(f"dds optimize: pose-for-precision did not lower the L1 ({float(before):.4g} -> {float(final):.4g} m "
              "on the same noise draws); writing the start's pose", file=sys.stderr)  # fmt: skip
        result, final, last_map = np.zeros(3), before, first_map
    evals = {"loss_before": float(before), "loss_after": float(final), "converged": float(final) < float(before)}
    return result, np.zeros(3), history, first_map, last_map, evals


def _tilted(n_obj: int, degrees: float) -> ObjectMotion:
    return ObjectMotion(rotation_rpy_deg=torch.tensor([[0.0, degrees, 0.0]] * n_obj))


def _held_out(pipe: DDSPipeline, ms: MitsubaScene, problem: Problem, seed: int) -> tuple[float, float, np.ndarray]:
    """Mean L1 (m) and valid share over the held-out tilts, and the first tilt's error map."""
    losses, shares, first = [], [], None
    with torch.no_grad():
        for tilt in HELD_OUT_TILTS_DEG:
            motion = _tilted(ms.num_objects, tilt)
            loss, err = precision_loss(pipe, ms, problem, motion, seed + HELD_OUT_SEED_OFFSET)
            losses.append(float(loss))
            shares.append(float(np.isfinite(err).mean()))
            first = err if first is None else first
    return float(np.mean(losses)), float(np.mean(shares)), first


def _optimise_pattern_for_scene(problem: Problem, steps: int, lr: float, seed: int):
    pipe = _frozen_pipeline(problem.sensor)
    image = pipe.capture.pattern.image
    image.requires_grad_(True)  # the references are rendered from it too, every step (pipe.references)
    ms = MitsubaScene(problem.scene)
    held_before, valid_before, first_map = _held_out(pipe, ms, problem, seed)
    with torch.no_grad():
        before, _ = precision_loss(pipe, ms, problem, None, seed)

    def loss_at(step: int) -> torch.Tensor:
        return precision_loss(pipe, ms, problem, None, seed + TRAIN_SEED_OFFSET + 2 * step, HOLE_WEIGHT_M)[0]

    def project() -> None:
        image.clamp_(0.0, 1.0)  # a projector's pattern is an intensity: projected gradient descent

    history = _descend(torch.optim.Adam([image], lr=lr), lr, steps, "pattern-for-scene", loss_at,
                       lambda: {"pattern_mean": float(image.detach().mean())}, project)  # fmt: skip
    with torch.no_grad():
        final, _ = precision_loss(pipe, ms, problem, None, seed)
    held_after, valid_after, last_map = _held_out(pipe, ms, problem, seed)
    held = {"held_out_tilts_deg": list(HELD_OUT_TILTS_DEG), "held_out_loss_before": held_before,
            "held_out_loss_after": held_after, "held_out_ratio": held_after / held_before if held_before else None,
            "held_out_valid_before": valid_before, "held_out_valid_after": valid_after}  # fmt: skip
    return image.detach().clone(), held, history, first_map, last_map, {"loss_before": float(before),
                                                                        "loss_after": float(final)}  # fmt: skip


def _rpy_columns(rpy: torch.Tensor) -> dict:
    r = rpy.detach().tolist()
    return {"d_roll_deg": r[0], "d_pitch_deg": r[1], "d_yaw_deg": r[2]}


def _translation_columns(t: torch.Tensor) -> dict:
    v = t.detach().tolist()
    return {"d_tx_m": v[0], "d_ty_m": v[1], "d_tz_m": v[2]}


def load_problem(task: str, sensor_path, scene_path, capture_path=None, object_name=None) -> Problem:
    """Read and check a task's inputs (one-line errors naming the file / option). ``object_name``: a name, None,
    or (pose-from-scan) a list of names."""
    if task not in TASKS:
        raise DDSError(f"--task: unknown task {task!r} (choose from {', '.join(TASKS)})")
    sensor = load_sensor(sensor_path)
    scene = load_scene(scene_path)
    names = list(object_name) if isinstance(object_name, (list, tuple)) else [object_name]
    if len(names) > 1 and task != "pose-from-scan":
        raise DDSError(f"--object: task {task} moves one object, got {len(names)}")
    if len(set(names)) != len(names):
        raise DDSError("--object: an object is named twice")
    if ALL_OBJECTS in names and ALL_OBJECTS not in (o.name for o in scene.objects):
        if task != "pose-from-scan":
            raise DDSError(f"--object: {ALL_OBJECTS} is for task pose-from-scan; task {task} moves one object")
        if len(names) > 1:
            raise DDSError(f"--object: {ALL_OBJECTS} names every movable object; give it alone")
        names = [scene.objects[i].name for i in movable_indices(scene)]
        if not names:
            raise ConfigError(scene.source, "objects", f"--object {ALL_OBJECTS}: no movable object (every object "
                              "is a plane, the static background); name one with --object NAME")  # fmt: skip
    indices = tuple(object_index(scene, n) for n in names)
    index = indices[0]
    rotation, translation = torch.eye(3), torch.zeros(3)
    measured = truth = None
    inputs = ()
    if task == "pose-from-scan":
        if capture_path is None:
            raise DDSError("--capture: required by task pose-from-scan (the measured depth frame)")
        cap = read_capture(capture_path)
        if (cap.sensor.width_px, cap.sensor.height_px) != (sensor.width_px, sensor.height_px):
            raise ConfigError(sensor_path, "width_px", f"{sensor.width_px} x {sensor.height_px} px, but the capture "
                              f"is {cap.sensor.width_px} x {cap.sensor.height_px}")  # fmt: skip
        inputs = tuple(input_files(cap))
        measured = cap.depth_mm(0).astype(np.float32) / 1000.0
        if not (measured > 0).any():
            raise ConfigError(Path(capture_path) / cap.frames[0].depth_path, "depth", "no valid pixel in frame 0")
        rotation = torch.from_numpy(cap.frames[0].rotation.astype(np.float32))
        translation = torch.from_numpy(cap.frames[0].translation.astype(np.float32))
        truths = []
        for i in indices:
            known = [k for k, o in enumerate(cap.scene.objects) if o.name == scene.objects[i].name]
            truths.append(object_pose(cap.scene, known[0]) if known else None)
        return Problem(sensor, scene, index, rotation, translation, measured, truths[0], indices, tuple(truths), inputs)
    elif capture_path is not None:
        raise DDSError(f"--capture: task {task} takes no capture")
    return Problem(sensor, scene, index, rotation, translation, measured, truth, indices, inputs=inputs)


def run_optimize(problem: Problem, task: str, out: str | Path, steps: int | None = None, lr: float | None = None,
                 seed: int = 0, overwrite: bool = False, global_search: bool = True,
                 initial: str = "file", max_pixels: int | None = None) -> dict:  # fmt: skip
    """Run ``task`` on ``problem`` and write the output folder ``out`` (complete or not at all). Returns result.json.
    ``global_search``: pose-from-scan's global stage over the rotation (off: the local descent only); ``initial``
    (one of INITIALS) "icp": an open3d ICP start as one more candidate of that stage; ``max_pixels``: the pixels
    pose-from-scan compares at most (None: scan_fit.MAX_PIXELS; a stride over larger frames)."""
    d_steps, d_lr = DEFAULTS[task]
    steps = d_steps if steps is None else steps
    if task == "pose-from-scan" and lr is not None:
        raise DDSError("--lr: task pose-from-scan takes Gauss-Newton steps, no learning rate (use --steps)")
    if initial not in INITIALS:
        raise DDSError(f"--initial: must be one of {', '.join(INITIALS)}, got {initial!r}")
    if initial != "file" and task != "pose-from-scan":
        raise DDSError(f"--initial: {initial} is for task pose-from-scan")
    if max_pixels is not None and task != "pose-from-scan":
        raise DDSError("--max-pixels: is for task pose-from-scan")
    if max_pixels is not None and not 1 <= max_pixels <= MAX_PIXELS_LIMIT:
        raise DDSError(f"--max-pixels: must be in 1..{MAX_PIXELS_LIMIT}, got {max_pixels}")
    lr = d_lr if lr is None else lr
    if not 1 <= steps <= MAX_STEPS:
        raise DDSError(f"--steps: must be in 1..{MAX_STEPS}, got {steps}")
    if lr is not None and not (math.isfinite(lr) and 0 < lr <= MAX_LR):
        raise DDSError(f"--lr: must be in (0, {MAX_LR:g}], got {lr}")
    inputs = read_files(problem.sensor, problem.scene, problem.inputs)
    check_outputs([out], inputs, overwrite=overwrite, folder=True, owned=OUTPUT_FILES)
    pattern, held = None, {}
    if task == "pose-for-precision":
        rpy, trans, history, before, after, evals = _optimise_pose_for_precision(problem, steps, lr, seed)
    elif task == "pattern-for-scene":
        pattern, held, history, before, after, evals = _optimise_pattern_for_scene(problem, steps, lr, seed)
        rpy, trans = np.zeros(3), np.zeros(3)
    else:
        from dds_model.inverse.pose_from_scan import fit_pose_from_scan
        from dds_model.inverse.scan_fit import MAX_PIXELS

        pipe = _frozen_pipeline(problem.sensor)
        indices = problem.indices or (problem.index,)
        poses, history, before, after, evals, held = fit_pose_from_scan(
            problem, indices, steps, seed, global_search, pipe, initial, max_pixels or MAX_PIXELS
        )
        rpy, trans = poses.rpy_deg(problem.index), poses.translation[problem.index]
    scene = moved_scene(problem.scene, problem.index, rpy, trans)
    if task == "pose-from-scan":
        for i in problem.indices[1:]:
            scene = moved_scene(scene, i, poses.rpy_deg(i), poses.translation[i])
    cam = problem.rotation.numpy().astype(np.float64)
    result = {
        "task": task,
        "object": problem.scene.objects[problem.index].name,
        "steps": steps,
        "lr": lr,
        "seed": seed,
        **evals,
        "loss_ratio": evals["loss_after"] / evals["loss_before"] if evals["loss_before"] > 0 else None,
        "rotation_rpy_deg_change": rpy.tolist(),
        "translation_change_m": trans.tolist(),
        "facing_angle_before_deg": facing_angle_deg(problem.scene, problem.index, cam),
        "facing_angle_after_deg": facing_angle_deg(scene, problem.index, cam),
        "pose_after": {
            "translation": list(scene.objects[problem.index].pose.translation),
            "rotation_rpy_deg": list(scene.objects[problem.index].pose.rotation_rpy_deg),
        },
        **held,
    }
    if task == "pose-from-scan":
        result["objects"] = {}
        for i, truth in zip(problem.indices, problem.truths or (problem.truth,), strict=True):
            obj = scene.objects[i]
            entry = {"pose_after": {"translation": list(obj.pose.translation),
                                    "rotation_rpy_deg": list(obj.pose.rotation_rpy_deg)}}  # fmt: skip
            if truth is not None:
                entry.update(_pose_errors(problem.scene, scene, i, truth))
            result["objects"][obj.name] = entry
        # The first object's errors at the top (one object: as before); with several, the worst of each.
        for key in result["objects"][scene.objects[problem.index].name]:
            if key != "pose_after":
                result[key] = max(e[key] for e in result["objects"].values() if key in e)
        r = after[np.isfinite(after)]
        inliers = np.abs(r) < RESIDUAL_INLIER_M
        result["residual_inlier_share"] = float(inliers.mean()) if r.size else 0.0
        result["residual_median_abs_m"] = float(np.median(np.abs(r[inliers]))) if inliers.any() else None
    with atomic_folder(out, overwrite=overwrite, owned=OUTPUT_FILES) as tmp:
        (tmp / "scene.yaml").write_text(_yaml(scene_to_dict(scene)))
        sensor = problem.sensor
        if pattern is not None:  # the optimised pattern as a 16-bit image beside the sensor file that names it
            png = np.round(pattern.numpy().clip(0.0, 1.0) * PATTERN_PNG_MAX).astype(np.uint16)
            write_png_u16(tmp / "pattern.png", png)
            sensor = sensor.replace(pattern=replace(sensor.pattern, source="image", path="pattern.png"))
        save_sensor(sensor, tmp / "sensor.yaml")
        with open(tmp / "history.csv", "w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=list(history[0]))
            writer.writeheader()
            writer.writerows(history)
        signed = task == "pose-from-scan"
        unit = "loss" if signed else "L1"
        name, shown = task, evals
        if task == "pattern-for-scene":  # the maps are of the first held-out scene; the losses the held-out mean
            name = f"{task} (held out {HELD_OUT_TILTS_DEG[0]:+.0f} deg)"
            shown = {"loss_before": held["held_out_loss_before"], "loss_after": held["held_out_loss_after"]}
        _figure(before, f"{name}: before ({unit} {shown['loss_before']:.4g})", tmp / "before.png", signed)
        _figure(after, f"{name}: after {steps} steps ({unit} {shown['loss_after']:.4g})",
                tmp / "after.png", signed)  # fmt: skip
        (tmp / "result.json").write_text(json.dumps(result, indent=2) + "\n")
    return result


def _pose_errors(start: SceneConfig, after: SceneConfig, i: int, truth) -> dict:
    r_true, t_true = truth
    out = {}
    for label, sc in (("before", start), ("after", after)):
        r, t = object_pose(sc, i)
        out[f"rotation_error_{label}_deg"] = rotation_error_deg(r, r_true)
        out[f"translation_error_{label}_m"] = float(np.linalg.norm(t - t_true))
        if start.objects[i].is_plane:
            # A plane's in-plane shift and turn about its normal change nothing: its normal and offset do.
            normal, normal_true = r[:, 2], r_true[:, 2]
            out[f"normal_error_{label}_deg"] = line_angle_deg(normal, normal_true)
            out[f"offset_error_{label}_m"] = abs(abs(float(normal @ t)) - abs(float(normal_true @ t_true)))
    return out


def _yaml(data: dict) -> str:
    import yaml

    return yaml.safe_dump(data, sort_keys=False)


@dataclass(frozen=True)
class OptimizeOptions:
    """What ``dds optimize`` is asked to do (the option names of the command line, whose errors name them)."""

    sensor: str | Path  # sensor file
    scene: str | Path  # scene file: the starting poses
    task: str  # what to optimise, one of TASKS
    out: str | Path  # output folder (scene.yaml, sensor.yaml, history.csv, figures, result.json)
    capture: str | Path | None = None  # pose-from-scan: the measured capture folder (frame 0 and its camera pose)
    object: str | list[str] | None = None  # the object(s) to move (several: pose-from-scan); None: the only object
    steps: int | None = None  # optimisation steps, 1..MAX_STEPS; None: the task's default (DEFAULTS)
    lr: float | None = None  # Adam's rate: degrees per step for poses, intensity for the pattern; None: per task
    seed: int = 0  # noise seed (pose-for-precision; pose-from-scan's simulated sensor)
    overwrite: bool = False  # replace an existing output folder
    no_global: bool = False  # pose-from-scan: skip the global stage over the rotation (local descent only)
    initial: str = "file"  # pose-from-scan: "icp" adds an open3d ICP start to the global stage's candidates
    max_pixels: int | None = None  # pose-from-scan: pixels compared at most; None: scan_fit.MAX_PIXELS


def run_optimize_cli(opts: OptimizeOptions) -> int:
    """``dds optimize``: load the problem, run the task, print the losses and errors as one JSON line."""
    name = opts.object[0] if isinstance(opts.object, list) and len(opts.object) == 1 else opts.object
    problem = load_problem(opts.task, opts.sensor, opts.scene, opts.capture, name)
    result = run_optimize(problem, opts.task, opts.out, opts.steps, opts.lr, opts.seed, opts.overwrite,
                          not opts.no_global, opts.initial, opts.max_pixels)  # fmt: skip
    keys = ("loss", "converged", "facing", "rotation_error", "translation_error")
    summary = {k: v for k, v in result.items() if k.startswith(keys)}
    print(json.dumps(summary))
    return 0
