"""Which structure of the residual a candidate removes: a named effect must explain what it is named for.

A significant held-out gain says that a candidate improves the score; it does not say that it is the cause. A
proper score rewards any change that brings the simulated distribution nearer the measured one: a disparity offset
lowers the mean error of a capture whose depth drifts with time, an IR noise level fits the holes of a blur. What
tells causes apart is the *structure* each predicts. Every extension names the structures it makes
(``Extension.explains``); this module measures them on the held-out part, for the model a candidate extends and for
the candidate, and says what share of each the candidate removes.

Structures (all on the held-out pixels of the comparison mask, every ``PIXEL_STRIDE``-th row and column):

- along a factor (``structure.FACTORS``: depth, image radius, incidence, row, column, time): the variance of the
  residual r = measured - mean simulated depth that the binned medians of r along the factor explain (mm^2;
  ``structure.curve``'s R^2 times the trimmed variance). A depth scale makes structure along depth, a drift along
  time, a lens distortion along the radius;
- ``mean``: the square of the residual's median (mm^2), a bias the curves (centred) do not see: a depth scale on a
  wall at one distance;
- ``ties``: |measured - simulated| share of horizontally adjacent pixels with equal whole-mm depth (a lattice of
  depth values, ``disparity_quantization``);
- ``lattice``: |measured - simulated| mean resultant (a complex number) of the depth values' phases on the disparity
  lattice the measured ones sit on (``structure.distinct_values``' steps;
  ``DisparityQuantization.resultant_of_depths``): its length is 1 for values all on it, a few % for continuous ones,
  and its angle says where the lattice lies, so a lattice of the same steps at another offset is a gap too (up to 2:
  the shipped preset's 0.113 px against a unit's 0.05 px, half a step). The tie share counts equal neighbours, so it
  also depends on the depth's noise: on the independent simulator's 1/8 px lattice (320 x 240, paper preset) the
  measured tie share was 0.375, the nominal model's 0.102 and the model with the lattice fitted exactly 0.578 (its
  sub-pixel noise is lower than the other device's), 26 % of the tie gap, while the values' concentration at 1/16 px
  went from a gap of about 0.9 to under 0.1;
- ``holes``: the measured - simulated share of failed pixels, RMS over three equal-count bins of the noise-free IR's
  block contrast (``contrast_map``), among the pixels whose contrast is at least HOLES_MIN_SNR times the nominal
  sensor's read noise (``read_noise``): an effect that lowers the IR's signal to noise makes blocks fail that the
  model finds safely valid. The dim blocks are left out because another device's matcher differs there with nothing
  hidden: on the independent simulator's nothing-hidden captures (tests/diagnosis/indep_sim.py, the paper preset,
  read noise 0.01) the measured hole share exceeded the model's up to a contrast of ~0.035 (0.50 against 0.25 in
  the dimmest tenth of a dark room, 0.13 against 0.02 in the next), and above it by at most 0.01, against 0.07 ..
  0.13 with a hidden IR noise or ambient light and 0.04 .. 0.2 with a 1 px blur at 640 x 480;
- ``spread``: |log| of the ratio of the measured and simulated depth's pixel-to-pixel spread (the MAD of the
  difference of horizontal neighbours, less the noise-free depth's), the fine-grained noise an IR effect changes. A
  candidate removes it only where it closes it (leaves less than MIN_SPREAD_LOG); a partial reduction counts as
  none. Another device's matcher makes a spread gap with nothing hidden (e^0.73 .. e^0.76 on the independent
  simulator's nothing-hidden captures, its sub-pixel error), and any added IR noise narrows such a gap without
  closing it (a proper score rewards extra noise where the mean is wrong: a blur took 30 and 66 % of it, leaving
  e^0.26 and more); a hidden IR effect of the project's own simulator is closed to e^0.013 (ambient light, 93 %).
  A closed spread confirms a candidate (``confirming``) only where the residual of the model it extends has no
  strong deterministic structure (``Structure.deterministic_share`` under SPREAD_MAX_STRUCTURE): a proper score
  inflates a noise to cover a wrong mean, and a noise so fitted can close the other device's spread gap by chance.
  On the independent simulator's slant bias (outside the registry: a depth bias growing with the surface's
  incidence, whose curve held 0.25 of the residual's variance) a 0.79 px blur closed it (97 %), removed none of
  the incidence structure (112.9 -> 120.0 mm^2) and was named with p 0.0005; the holes said nothing (0.0021, under
  MIN_HOLES); on top of a depth field that took most of the bias (a share of 0.079 left) a 0.78 px blur closed it
  again. The hidden IR effects of the project's own simulator at 160 x 120 (ambient light, which only the spread
  confirms: 93 %; IR noise; a blur) come with a share of 0.015 .. 0.018, the independent simulator's hidden IR noise
  with 0.020: the threshold is 2.5 x MIN_FACTOR_SHARE, the least share of a structure that is present at all.

A structure the reference model's residual hardly has (below ``MIN_STRUCTURE`` of what it would need to be seen)
cannot be removed, so its share is None.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from dds_model.diagnosis.discrepancy import Lattice, Score
from dds_model.diagnosis.structure import BINS, FACTORS, PIXEL_BIN_PX, curve, lattice_focal_baseline
from dds_model.sim.matching_torch import block_stats

PIXEL_STRIDE = 2  # the structure is measured on every 2nd row and column (a smooth structure loses nothing)
STRUCTURES = (*FACTORS, "mean", "ties", "lattice", "holes", "spread")
# Below these a structure is not there to be removed (its share is None): a factor's curve explaining less than
# MIN_FACTOR_SHARE of the residual's variance, a tie-share gap under MIN_TIES (the tie share of a continuous
# simulation is a few %), a hole gap under MIN_HOLES, a spread ratio within MIN_SPREAD_LOG (5 %).
MIN_FACTOR_SHARE = 0.02
MIN_TIES = 0.01
# A lattice-concentration gap under MIN_LATTICE is no lattice structure: continuous values concentrate a few % at any
# steps (the independent simulator's 1/8 px lattice at 320 x 240: 0.02 .. 0.07 at the steps not on it, 0.919 at 16).
MIN_LATTICE = 0.2
MIN_HOLES = 0.01
HOLES_MIN_SNR = 5.0  # the holes structure counts blocks of at least this contrast / read noise (see above)
MIN_SPREAD_LOG = 0.05
SPREAD_MAX_STRUCTURE = 0.05  # a closed spread confirms only below this deterministic share (see above)
# The share of a structure a candidate must remove to explain it (``diagnose.confirmed`` asks it of a structure the
# candidate predicts).
EXPLAIN_MIN = 0.5
# A candidate that models the mean along factors and leaves at least this share of its residual's variance along the
# reference's dominant factor, which it does not predict, is a proxy for that structure (``leaves_dominant``).
DOMINANT_LEFT = SPREAD_MAX_STRUCTURE  # the same least share of a strong deterministic structure
# ... or that takes at least PROXY_TAKES of that structure and leaves at least PROXY_LEAVES of it (see
# ``leaves_dominant``): the share of the structure itself, which a general mismatch's random part does not dilute.
PROXY_TAKES = EXPLAIN_MIN
PROXY_LEAVES = 0.15


@dataclass(frozen=True)
class Structure:
    """The residual's structures of one model on the held-out part (see the module doc)."""

    along_mm2: dict[str, float]  # factor -> residual variance its binned medians explain, mm^2
    total_mm2: float  # the trimmed residual's variance, mm^2
    mean: float  # the residual's median squared, mm^2
    ties: float  # |measured - simulated tie share|
    lattice: float  # |measured - simulated mean resultant (complex) on the measured values' disparity lattice|
    holes: float  # RMS failed-share gap over depth bins
    spread: float  # |log(measured spread / simulated spread)|

    def size(self, name: str) -> float:
        if name in FACTORS:
            return self.along_mm2[name]
        return getattr(self, name)

    def present(self, name: str) -> bool:
        """Whether the structure is there to be removed (above the module's minimum)."""
        if name in FACTORS:
            return self.total_mm2 > 0 and self.along_mm2[name] >= MIN_FACTOR_SHARE * self.total_mm2
        if name == "mean":
            return self.mean > 0 and self.mean >= MIN_FACTOR_SHARE * (self.total_mm2 + self.mean)
        minimum = {"ties": MIN_TIES, "lattice": MIN_LATTICE, "holes": MIN_HOLES, "spread": MIN_SPREAD_LOG}[name]
        return self.size(name) >= minimum

    def deterministic_share(self) -> float:
        """The share of the residual's variance its strongest deterministic structure holds: the dominant factor's
        curve (of the trimmed variance) or the median's square (of the trimmed variance plus it), the larger."""
        if self.total_mm2 <= 0:
            return 0.0
        return max(max(self.along_mm2.values()) / self.total_mm2, self.mean / (self.total_mm2 + self.mean))

    def dominant(self) -> str | None:
        """The factor whose curve explains most of the residual's variance, if it is present."""
        name = max(FACTORS, key=lambda f: self.along_mm2[f])
        return name if self.present(name) else None

    def as_dict(self) -> dict:
        r = lambda x: None if not math.isfinite(x) else round(float(x), 4)  # noqa: E731
        return {**{f: r(v) for f, v in self.along_mm2.items()}, "total_mm2": r(self.total_mm2), "mean": r(self.mean),
                "ties": r(self.ties), "lattice": r(self.lattice), "holes": r(self.holes), "spread": r(self.spread),
                "deterministic_share": r(self.deterministic_share())}  # fmt: skip


def removed(before: Structure, after: Structure, names) -> dict[str, float | None]:
    """The share of each structure in ``names`` that ``after`` removes from ``before`` (1: all of it; negative: it
    added some), None where ``before`` does not have it; the spread's only where ``after`` closes it, else at most 0."""
    out = {}
    for name in names:
        b = before.size(name)
        share = round(1.0 - after.size(name) / b, 3) if before.present(name) and b > 0 else None
        if name == "spread" and share is not None and after.present(name):
            share = min(share, 0.0)  # narrowed, not closed: see the module doc
        out[name] = share
    return out


def confirming(before: Structure, shares: dict[str, float | None]) -> dict[str, float | None]:
    """The shares of ``removed`` that may confirm a candidate: all but the spread's where ``before`` has a strong
    deterministic structure (``Structure.deterministic_share`` of at least SPREAD_MAX_STRUCTURE; see the module
    doc)."""
    if before.deterministic_share() < SPREAD_MAX_STRUCTURE:
        return dict(shares)
    return {name: share for name, share in shares.items() if name != "spread"}


def leaves_dominant(before: Structure, after: Structure, predicted) -> str | None:
    """The factor of ``before``'s dominant structure where a candidate that models the mean along factors (one of
    its ``predicted`` structures is a factor) does not predict it and leaves, in ``after``, at least DOMINANT_LEFT of
    the residual's variance along it; else None. Such a candidate lowers the score as a proxy: on the independent
    simulator's slant bias (a depth bias growing with the surface's incidence; the incidence curve held 113 of 458
    mm^2) a 12-knot depth field took row structure (87 %) and most of the incidence curve, but left 7 % of its
    residual's variance along the incidence, against 3 % where the field was the hidden effect (the camera pans +-5
    deg, so a bias fixed to the slanted floor is nearly fixed in the image too). A candidate that predicts no factor
    (a lattice, an IR effect) does not change the mean, so the mean's structure says nothing about it.

    The share of the residual's variance does not see a proxy where the model's general mismatch is large: with the
    shipped preset at 640 x 480 the slant bias's incidence curve held 18 of 192 mm^2 (most of the variance is the
    other device's noise), and the field took it to 6.1 of 180 mm^2, 3 % of the variance, and was named. So a
    candidate is a proxy too where it takes at least PROXY_TAKES of the dominant structure (it acts on it) but leaves
    at least PROXY_LEAVES of it (it does not explain it): the field left 34 % of the incidence structure there and
    21 % with the paper preset (141.6 -> 29.4 mm^2), while a true cause whose structure shows along a factor it does
    not name removes it all (the field took 97.5 % of the incidence structure and 92 % of the depth's where it was
    the hidden effect, a lens distortion 97.5 % and 99.5 %, a depth scale all of the row's). A candidate that leaves
    the dominant structure nearly untouched (takes under PROXY_TAKES: a general mismatch along another factor) is
    not a proxy for it: the remainder reports it as unexplained beside the named effect."""
    if not any(name in FACTORS for name in predicted):
        return None
    factor = before.dominant()
    if factor is None or factor in predicted or after.total_mm2 <= 0:
        return None
    left = after.along_mm2[factor]
    if left >= DOMINANT_LEFT * after.total_mm2:
        return factor
    taken = 1.0 - left / before.along_mm2[factor]
    return factor if PROXY_TAKES <= taken <= 1.0 - PROXY_LEAVES else None


def spread(depth: torch.Tensor, valid: torch.Tensor, clean: torch.Tensor, mask: torch.Tensor) -> float:
    """The MAD (m) of the pixel-to-pixel depth difference less the noise-free one, over horizontally adjacent pairs
    valid and in the mask; shapes (N, 1, H, W)."""
    ok = (valid & mask)[..., 1:] & (valid & mask)[..., :-1]
    d = (depth[..., 1:] - depth[..., :-1]) - (clean[..., 1:] - clean[..., :-1])
    d = d[ok]
    if d.numel() < 100:
        return float("nan")
    return float((d - d.median()).abs().median()) * 1.4826


CONTRAST = "ir_contrast"  # the factor maps' key of ``contrast_map``'s array, in read noises (``reference_maps``)
LATTICE = "lattice_reference"  # the maps' key of ``lattice_reference`` (``reference_maps``)


def reference_maps(obs, sensor, distinct: dict) -> dict:
    """What the structures are measured against, computed once per capture: {CONTRAST: ``contrast_in_read_noises``,
    LATTICE: ``lattice_reference``}; ``distinct``: ``structure.distinct_values`` of the capture."""
    return {CONTRAST: contrast_in_read_noises(obs, sensor), LATTICE: lattice_reference(distinct, sensor)}


def contrast_in_read_noises(obs, sensor) -> np.ndarray:
    """``contrast_map`` divided by the sensor's ``read_noise`` (the contrast itself without read noise)."""
    return contrast_map(obs, sensor.block_size_px) / (read_noise(sensor) or 1.0)


def lattice_reference(distinct: dict, sensor) -> dict:
    """The disparity lattice the measured values sit on (``structure.distinct_values``' steps, from the measured
    depth alone): {"steps", "focal_baseline"}."""
    lattice = distinct.get("lattice")
    return {"steps": int(lattice["steps_per_px"]) if lattice else 1, "focal_baseline": lattice_focal_baseline(sensor)}


def score_lattice(distinct: dict, sensor) -> Lattice | None:
    """The lattice the score's lattice term compares on (``discrepancy.Lattice``): the measured values' steps where
    their concentration on it reaches the prefit's CONCENTRATION_MIN (they sit on a lattice), else None."""
    lattice = distinct.get("lattice")
    if not lattice:
        return None
    steps = int(lattice["steps_per_px"])
    if lattice["concentration"].get(str(steps), 0.0) < _quantization().concentration_min:
        return None
    return Lattice(steps, lattice_focal_baseline(sensor))


def _quantization():
    from dds_model.sim.extensions import registry

    return registry()["disparity_quantization"]


def contrast_map(obs, block_px: int) -> np.ndarray:
    """(N, H, W) the noise-free IR's standard deviation over each pixel's block (``block_px``, odd; an even block:
    the next odd one), the matcher's own block statistics (``matching_torch.block_stats``): what a block matcher's
    signal to noise rests on. 0 within block // 2 of the edge, where no block fits (the comparison mask's border)."""
    k = block_px | 1
    _, var = block_stats(obs.ir_clean.double(), k)
    return F.pad(var.sqrt(), (k // 2,) * 4)[:, 0].numpy()


def read_noise(sensor) -> float:
    """The nominal sensor's IR read noise std in intensity units: its f_n's sigma_n and ``ir_noise``'s read noise."""
    irn = sensor.extensions.get("ir_noise") or {}
    read = float(irn.get("read_sigma_counts", 0.0)) / float(irn.get("counts_per_unit", 1.0)) if irn else 0.0
    return math.hypot(float(sensor.noise.sigma_n), read)


def hole_gap(contrast: np.ndarray, measured_valid: np.ndarray, simulated_valid: np.ndarray, mask: np.ndarray,
             floor: float) -> float:  # fmt: skip
    """RMS over three equal-count contrast bins of the masked pixels of contrast >= ``floor`` of the measured -
    simulated failed share; ``contrast``, ``measured_valid``, ``mask`` (F, H, W), ``simulated_valid`` (F, S, H, W)."""
    keep = mask & (contrast >= floor)
    c = contrast[keep]
    if c.size < 300:
        return 0.0
    failed_m = 1.0 - measured_valid[keep].astype(np.float64)
    failed_s = 1.0 - simulated_valid.mean(1)[keep]
    which = np.searchsorted(np.quantile(c, [1 / 3, 2 / 3]), c, side="right")
    gaps = [failed_m[which == q].mean() - failed_s[which == q].mean() for q in range(3) if np.any(which == q)]
    return float(np.sqrt(np.mean(np.square(gaps))))


def measure(obs, maps: dict[str, np.ndarray], frames: list[int], part_mask, sim, score: Score) -> Structure:
    """The structures of a simulation ``sim`` = (depth, valid), each (F, S, H, W), of the frames ``frames`` of
    ``obs`` (``fit.Observed``) against its measured depth, over ``obs.mask & part_mask`` ((F, 1, H, W) bool);
    ``maps``: ``structure.factor_maps`` of every frame and ``reference_maps``; ``score``: the
    simulation's ``discrepancy.Score``."""
    depth, valid = sim
    v = valid.to(depth.dtype)
    mean = (depth * v).sum(1, keepdim=True) / v.sum(1, keepdim=True).clamp_min(1)
    measured, clean = obs.measured[frames], obs.depth_clean[frames]
    mask = obs.mask[frames] & part_mask
    ok = mask & (measured > 0) & valid.any(1, keepdim=True)
    s = (slice(None), 0, slice(None, None, PIXEL_STRIDE), slice(None, None, PIXEL_STRIDE))
    r = torch.where(ok, measured - mean, torch.full_like(mean, float("nan")))[s].numpy()
    along, total = {}, 0.0
    h, w = obs.measured.shape[-2:]
    for f in FACTORS:
        bins = {"row": h, "column": w}.get(f, BINS * PIXEL_BIN_PX) // (PIXEL_BIN_PX * PIXEL_STRIDE)
        c = curve(maps[f][frames][:, ::PIXEL_STRIDE, ::PIXEL_STRIDE], r, max(bins, 2))
        along[f] = c["explained_mm2"]
        total = max(total, c["total_mm2"])
    s_m = spread(measured, measured > 0, clean, mask)
    s_s = spread(depth[:, :1], valid[:, :1], clean, mask)
    gap = abs(math.log(s_m / s_s)) if s_m > 0 and s_s > 0 else float("nan")
    ties = abs(score.ties_measured - score.ties_simulated)
    q, ref = _quantization(), maps[LATTICE]
    on_lattice = [q.resultant_of_depths(values, ref["focal_baseline"], ref["steps"])
                  for values in (measured[mask & obs.valid[frames]], depth[:, :1][mask & valid[:, :1]])]  # fmt: skip
    lattice = abs(on_lattice[0] - on_lattice[1])  # phase-aware: a lattice of the same steps elsewhere is a gap
    finite = r[np.isfinite(r)]
    mean = float(np.median(finite)) ** 2 * 1e6 if finite.size else 0.0
    holes = hole_gap(maps[CONTRAST][frames], (obs.valid[frames])[:, 0].numpy(), valid.double().numpy(),
                     mask[:, 0].numpy(), HOLES_MIN_SNR)  # fmt: skip
    return Structure(along, total, mean, ties if math.isfinite(ties) else 0.0, lattice, holes, gap)


def explained_share(shares: dict[str, float | None]) -> float | None:
    """The largest share a candidate removes of the structures it predicts (None: none of them is present)."""
    known = [s for s in shares.values() if s is not None]
    return max(known) if known else None
