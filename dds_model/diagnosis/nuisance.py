"""Nuisance parameters of ``dds diagnose``: what real data always gets a little wrong, fitted before any effect.

A nominal sensor never has the data's exact IR signal to noise: the materials are darker or brighter than the scene
file says, the exposure differs, the camera is noisier, the projector's pattern is not the generated one. ZNCC sees
all of these as one number, the ratio of the pattern's contrast to the sensor's noise, so one nuisance parameter
absorbs them: the sensor's IR noise level ``sigma_n`` (f_n, paper 3.1), fitted on the fitting frames of the
nominal model before the effects are compared. Each effect's gain is then measured against this nuisance-absorbed
baseline, so an IR effect is named only for what it does beyond a noise level.

The nuisance must not absorb a deterministic error: a proper score rewards a wider simulated spread when the mean
is wrong, so a noise level fitted on the whole residual would grow with, say, a depth scale. The nuisance's loss
therefore sees only what a noise level changes and a smooth effect does not (``noise_loss``):

- the failed share per noise-free-depth bin (``discrepancy.hole_terms``; failed: no depth, or off the local mean
  below by more than ``discrepancy.GROSS_REL`` of the depth), and
- the CRPS of the *high-passed* depth: depth minus its valid-pixel mean over a ``HIGHPASS_PX`` box, measured
  against simulated, so a scale, an offset, a radial field or a drift (smooth across 5 px) leaves it unchanged.

The fitted ratio (a grid search, ``fit_nuisance``) is bounded to ``[1 / MAX_RATIO, MAX_RATIO]`` of the nominal
value: a nuisance is a correction of the nominal model, not an effect; a larger loss of signal to noise is left to
the effects to explain.

Measured (``examples/diagnose_nuisance.py``, the tests' mismatched captures, 160 x 120), and why ``dds diagnose``
leaves it off unless asked (``--nuisance``): the fitted level is the same with and without a deterministic error
(2.13x vs 2.13x nominal, scale 1.025), but it is 2.0 - 2.2x nominal in the first room and 1.0 - 1.3x in the second
(the real pattern's depth is noisier than the generated one's at equal sigma_n, more so in one room than the
other); the nuisance-only best gains fell only a little (0.19, 0.16, 0.11, 0.13 floors -> 0.12, 0.10, 0.02,
0.14), while the floor doubled (4.25 -> 9.1 mm) and with it every true gain in floors halved or worse (the 1/8 px
lattice 1.70 -> 0.62 floors, the depth scale 8.6 -> 3.3); the held-out score of the nuisance baseline was worse
than the nominal one in five of eleven captures; and with the project's own data the IR effects (speckle, blur,
ambient light) were absorbed (named: none, ir_noise for a blur, none). A noise level is too crude a nuisance for
what the real pattern changes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from dds_model.base.conventions import MM_PER_M
from dds_model.config import SensorConfig, parameters
from dds_model.diagnosis import discrepancy
from dds_model.diagnosis.fit import Observed, Part, _views, simulate, windowed
from dds_model.sim.pipeline import DDSPipeline

HIGHPASS_PX = 5  # box of the local mean removed from depth before the nuisance's CRPS (smooth effects cancel)
MAX_RATIO = 4.0  # the fitted noise level stays within this factor of the nominal one
GRID_STEPS_PER_OCTAVE = 2  # the noise level's grid: ratios 2^(k / 2) of the nominal one
MIN_SIGMA_N = 1e-4  # intensity units: a nominal sensor without noise starts its nuisance fit here


@dataclass(frozen=True)
class Nuisance:
    """The fitted nuisance: the sensor with it, and its values for diagnosis.json."""

    sensor: SensorConfig
    parameters: dict  # name -> {"nominal": x, "fitted": y}


def highpass(depth: torch.Tensor, valid: torch.Tensor, box: int = HIGHPASS_PX):
    """(depth - its valid-pixel local mean over a ``box`` px square, where that mean is defined by at least half of
    the box): (high-passed depth, defined) with the shapes of ``depth`` (N, S, H, W)."""
    v = valid.to(depth.dtype)
    n, s, h, w = depth.shape
    flat = lambda x: x.reshape(n * s, 1, h, w)  # noqa: E731
    r = box // 2
    num = F.avg_pool2d(flat(depth * v), box, stride=1, padding=r, count_include_pad=True)
    den = F.avg_pool2d(flat(v), box, stride=1, padding=r, count_include_pad=True)
    mean = (num / den.clamp_min(1e-6)).reshape(n, s, h, w)
    return depth - mean, valid & (den.reshape(n, s, h, w) >= 0.5)


def noise_loss(measured, valid_m, simulated, soft_valid, valid_s, clean, mask, bins=None) -> torch.Tensor:
    """What a noise level changes (see the module doc), m: CRPS of the high-passed depth + the failed-share term."""
    hp_m, def_m = highpass(measured, valid_m)
    hp_s, def_s = highpass(simulated, valid_s)
    # A failure is no depth or a gross *local* outlier (off its neighbours' mean by GROSS_REL of the depth), not a
    # gross error against the nominal depth, which a deterministic effect of a few per cent would raise.
    ok_m = def_m & (hp_m.abs() <= discrepancy.GROSS_REL * clean)
    local = (hp_s.abs() <= discrepancy.GROSS_REL * clean).to(simulated.dtype)
    s, ok = discrepancy.crps_map(hp_m, ok_m, hp_s, def_s & (local > 0), mask)
    crps = s[ok].mean() if bool(ok.any()) else simulated.sum() * 0.0
    h = discrepancy.hole_terms(ok_m, soft_valid * def_s.to(simulated.dtype) * local, clean, mask, idx=bins)
    holes = (h**2).mean().sqrt() if h.numel() else crps * 0.0
    return crps + discrepancy.HOLE_WEIGHT_MM / MM_PER_M * holes


def fit_nuisance(nominal: SensorConfig, obs: Observed, part: Part, seed: int) -> Nuisance:
    """Fit the IR noise level on ``part`` of the data with the nominal model (``noise_loss``).

    One parameter, so no gradient descent: the loss on a grid of ratios GRID_STEPS_PER_OCTAVE per octave over
    [1 / MAX_RATIO, MAX_RATIO] of the nominal level, refined by a parabola through the best and its neighbours (in
    log ratio). The loss is flat near its minimum (more noise costs little until the holes grow), so Adam's steps,
    on a noisy gradient, wandered to the bound; a grid is deterministic and costs no backward pass.
    """
    s0 = max(float(nominal.noise.sigma_n), MIN_SIGMA_N)
    views = _views(windowed(nominal), obs, part, rows=True)
    total = max(sum(float((o.mask[pt.frames] & pt.mask).sum()) for _, o, pt in views), 1.0)
    octaves = math.log2(MAX_RATIO)
    logs = [k / GRID_STEPS_PER_OCTAVE for k in range(-round(octaves * GRID_STEPS_PER_OCTAVE),
                                                     round(octaves * GRID_STEPS_PER_OCTAVE) + 1)]  # fmt: skip
    losses = []
    for lg in logs:
        sigma = s0 * 2.0**lg
        loss = 0.0
        for band, o, pt in views:
            sensor = parameters.with_values(band, {"noise.sigma_n": sigma})
            f = pt.frames
            mask = o.mask[f] & pt.mask
            with torch.no_grad():
                depth, valid, _ = simulate(DDSPipeline(sensor).eval(), o, f, seed)
                part_loss = noise_loss(o.measured[f], o.valid[f], depth, valid.to(depth.dtype), valid,
                                       o.depth_clean[f], mask)  # fmt: skip
            loss += float(part_loss) * float(mask.sum()) / total
        losses.append(loss)
    k = min(range(len(logs)), key=losses.__getitem__)
    best = logs[k]
    if 0 < k < len(logs) - 1:
        a, b, c = losses[k - 1], losses[k], losses[k + 1]
        curv = a - 2 * b + c
        if curv > 0:
            best += 0.5 * (a - c) / curv / GRID_STEPS_PER_OCTAVE
    fitted = s0 * 2.0**best
    sensor = parameters.with_values(nominal, {"noise.sigma_n": fitted})
    return Nuisance(sensor, {"sigma_n": {"nominal": float(nominal.noise.sigma_n), "fitted": round(fitted, 6)}})
