"""The ``pose-from-scan`` task: stages of ``scan_fit.ScanFit`` from the scene file's poses, and what it reports.

Stages, each from the best poses of the one before (the start's own are always among the candidates, so the written
poses are never worse than the start by the final loss):

1. global (unless ``global_search`` is off): short descents from each object's start turned about its axes, and
   (``initial`` "icp") from open3d's ICP start;
2. geometry: ``steps`` Gauss-Newton steps against the measured depth, the ray-traced depth as the model;
3. sensor: ``SENSOR_ROUNDS`` rounds against the measurement less the simulated sensor's predicted error at the
   current poses (the block matcher's edge fattening, the depth lattice, the slope bias: the simulator's knowledge
   of the device), judged by ``sensor_loss``, the loss of the simulated sensor's depth against the measured one;
4. polish: a compass search on the ray-traced loss against that corrected measurement (``ScanFit.polish``), kept
   unless ``sensor_loss`` finds it worse.

The reported loss (``loss_before`` / ``loss_after``) is ``sensor_loss``. ``converged``: the loss fell (or the start
was already the best) and, for every object, CONVERGED_SHARE of its lit pixels and of the unexplained scan points
near it agree with the model within FIT_TOLERANCE_M.
"""

from __future__ import annotations

import sys

from dds_model.inverse.scan_fit import CONVERGED_SHARE, FIT_TOLERANCE_M, GOF_RATIO, MAX_PIXELS, Poses, ScanFit
from dds_model.sim.scene import MitsubaScene

SENSOR_ROUNDS = 2
SENSOR_STEPS = 10


def fit_pose_from_scan(problem, indices, steps: int, seed: int, global_search: bool = True, pipe=None,
                       initial: str = "file", max_pixels: int = MAX_PIXELS):  # fmt: skip
    """Fit the objects ``indices`` of ``problem`` (optimize.Problem) to its measured frame. ``initial`` "icp": an
    open3d ICP start is one more candidate of the global stage (with ``global_search`` off, the only other one).

    Returns:
        (poses: Poses, history rows, before map, after map (H, W) model - measured metres, evals dict, extras dict).
    """
    ms = MitsubaScene(problem.scene)
    fit = ScanFit(problem.sensor, ms, indices, problem.rotation, problem.translation, problem.measured, pipe, seed,
                  max_pixels)  # fmt: skip
    start = Poses.identity(indices)
    before_loss = fit.sensor_loss(start)
    start_geometry, first_render = fit.loss(start)
    extras: dict = {"initial": initial, "global_stage": [], "start_won": {}}
    poses = start
    # A plane's turns about its axes are the same plane or a far one: no turns for planes.
    turns = global_search and any(not ms.config.objects[i].is_plane for i in indices)
    if turns or initial == "icp":
        poses, extras["global_stage"], extras["start_won"] = fit.global_stage(start, turns, initial == "icp")
    local = fit.descend(poses, steps, label="geometry")
    history = local.history
    best, rows = fit.sensor_stage(local.poses, SENSOR_ROUNDS, SENSOR_STEPS)
    history += rows
    best = fit.polish(best)
    history += best.history
    if before_loss <= best.loss:  # never hand back a worse pose than the start
        best = type(best)(start.copy(), before_loss)
    final_geometry, last_render = fit.loss(best.poses)
    shares = fit.fit_shares(last_render)
    good = fit.goodness(best.poses)
    fell = best.loss < before_loss
    fits = all(min(shares[i]) >= CONVERGED_SHARE and good[i][0] <= GOF_RATIO * good[i][1] for i in indices)
    converged = bool(fits and (fell or best.loss == before_loss))
    names = [ms.config.objects[i].name for i in indices]
    extras["fit"] = {names[k]: {"support": shares[i][0], "coverage": shares[i][1], "loss": good[i][0],
                                "loss_if_correct": good[i][1]} for k, i in enumerate(indices)}  # fmt: skip
    evals = {"loss_before": before_loss, "loss_after": best.loss, "converged": converged,
             "geometry_loss_before": start_geometry, "geometry_loss_after": final_geometry}  # fmt: skip
    if not converged:
        worst = max(indices, key=lambda i: good[i][0] / max(good[i][1], 1e-9))
        support, coverage = shares[worst]
        why = "the loss did not fall" if not fell else "the fit does not explain the scan"
        print(f"dds optimize: pose-from-scan did not converge ({why}: loss {before_loss:.4g} -> {best.loss:.4g}; "
              f"object {ms.config.objects[worst].name!r}: loss {good[worst][0]:.4g} where a correct pose would give "
              f"about {good[worst][1]:.4g}, {support:.0%} of its pixels and {coverage:.0%} of the scan points near it "
              f"within {FIT_TOLERANCE_M * 100:.0f} cm); writing the best pose found"
              f"{' (the start)' if not fell else ''}", file=sys.stderr)  # fmt: skip
    history.append(fit.history_row(len(history), final_geometry, best.poses, "final"))
    for k, row in enumerate(history):
        row["step"] = k
    return best.poses, history, fit.residual_map(first_render), fit.residual_map(last_render), evals, extras
