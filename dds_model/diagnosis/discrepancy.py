"""How far a simulation is from measured depth, with a score that the right model minimises.

A pixel-wise RMSE between two noisy scans is minimised by a noise-free simulation (it rewards a model with too
little noise) and cannot see a lattice of depth values. DDS's decision score ``D`` (mm) has three terms:

- the continuous ranked probability score of the simulated depth distribution at each measured pixel, estimated
  without bias from two simulated draws x1, x2: CRPS = (|x1 - y| + |x2 - y|) / 2 - |x1 - x2| / 2 (mean over the
  pixels that did not fail in any of the three, see below). It is a proper score: in expectation it is lowest when
  the simulated distribution is the measured one, so it rewards matching a bias *and* a spread. For a deterministic
  error it is about the MAE.
- ``HOLE_WEIGHT_MM`` x the RMS over depth bins of (measured - simulated) share of *failed* pixels: without depth, or a
  gross mismatch (off the noise-free depth by more than ``GROSS_REL`` of it). Gross mismatches are counted, not
  measured, so one wrong match of a metre weighs as much as one hole, and a simulation that searches only the
  scene's disparity range (which cannot mismatch as far) is compared fairly;
- ``TIE_WEIGHT_MM`` x |measured - simulated| share of horizontally adjacent pixel pairs whose depths (whole mm, as
  the device writes them) are equal: a device that emits a lattice of values has many more ties than a continuous
  simulation (``disparity_quantization``), which no distribution distance sees under noise;
- ``LATTICE_WEIGHT_MM`` x |R_measured - R_simulated|, R the mean resultant (a complex number) of the phases
  2 pi n f b / z of the valid pixels on the 1 / n px disparity lattice the measured values sit on (``Lattice``; the
  term is 0 where they sit on none). The tie share does not see *where* the lattice lies: two lattices of the same
  steps with phases half a step apart tie alike, and R's phase tells them apart (the shipped preset's Kinect lattice
  at offset 0.113 px against another unit's at 0.05 px: |dR| ~ 1.9).

When the model is right, D is not 0 but the *floor*: the score of one nominal simulation against another. The
pixel-wise RMSE of measured - simulated mean is reported beside it (diagnosis.json's ``heldout_rmse_mm``,
docs/diagnosis.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from dds_model.base.conventions import MM_PER_M
from dds_model.sim.extensions.disparity_quantization import phase_terms as lattice_phase_terms
from dds_model.sim.matching_torch import border_mask
from dds_model.sim.scores import two_sample_score

HOLE_WEIGHT_MM = 100.0  # mm of score per unit of hole-share error (a 10 % hole mismatch weighs 10 mm)
TIE_WEIGHT_MM = 20.0  # mm of score per unit of tie-share error
# mm of score per unit of lattice-resultant gap: a lattice half a step off (|dR| ~ 1.9, the largest) weighs ~10 mm,
# about one floor of a 640 x 480 capture; a lattice the simulation lacks (|dR| ~ 0.9) about 4.5 mm on top of its ties.
LATTICE_WEIGHT_MM = 5.0
GROSS_REL = 0.04  # |z - z_clean| > this x z_clean: a gross mismatch (a failure, like a hole)
DEPTH_BINS = 8  # failure shares are compared per bin of noise-free depth
MIN_BIN_PIXELS = 50


@dataclass(frozen=True)
class Score:
    """A discrepancy between measured and simulated frames (see the module doc)."""

    score_mm: float  # D, the decision score
    crps_mm: float
    rmse_mm: float  # RMS of measured - mean simulated, pixels valid in both
    hole_error: float  # RMS over depth bins of the failed-share difference
    ties_measured: float
    ties_simulated: float
    lattice_gap: float = 0.0  # |R_measured - R_simulated| on the measured values' lattice (0: no lattice)

    def as_dict(self) -> dict:
        return {k: (None if v != v else round(float(v), 4)) for k, v in self.__dict__.items()}


def pseudo_abs(e: torch.Tensor, delta: float = 1e-3) -> torch.Tensor:
    """|e| with a rounded tip of width delta (m): conditionally negative definite, so the score stays proper, and
    differentiable at 0."""
    return torch.sqrt(e * e + delta * delta) - delta


def good(depth: torch.Tensor, valid: torch.Tensor, clean: torch.Tensor) -> torch.Tensor:
    """Pixels with depth that is not a gross mismatch (bool, same shape as depth)."""
    return valid & ((depth - clean).abs() <= GROSS_REL * clean)


def crps_map(measured, ok_m, simulated, ok_s, mask):
    """Per-pixel CRPS (m) from the first two draws, and where it is defined. Shapes (N, 1 | S, H, W)."""
    x1, x2 = simulated[:, :1], simulated[:, 1:2]
    ok = ok_m & ok_s[:, :1] & ok_s[:, 1:2] & mask
    s = two_sample_score(x1, x2, measured, pseudo_abs)
    return s, ok


def depth_bins(clean: torch.Tensor, mask: torch.Tensor, bins: int = DEPTH_BINS) -> torch.Tensor | None:
    """The equal-count noise-free-depth bin (long) of every masked pixel, or None with too few pixels. Depends only
    on the noise-free depth and the mask: a fit computes it once."""
    z = clean[mask]
    if z.numel() < bins * MIN_BIN_PIXELS:
        return None
    edges = torch.quantile(z.double(), torch.linspace(0, 1, bins + 1, dtype=torch.float64)).to(z.dtype)
    return torch.bucketize(z, edges[1:-1].contiguous())


def hole_terms(ok_m, ok_s, clean, mask, bins: int = DEPTH_BINS, idx: torch.Tensor | None = None, measured=None):
    """(simulated - measured) share of failed pixels per noise-free-depth bin (equal-count bins over the masked
    pixels): (K,) tensor. Failures cluster, so shares of small tiles are noisy; a few thousand pixels per depth bin
    are not, and how the failure rate grows with depth is what tells a loss of signal from a loss of contrast.

    ``ok_s`` (N, S, H, W) may be a soft (float) "did not fail": the term is then differentiable. ``idx``: the bins
    from ``depth_bins`` if already computed; ``measured``: ``measured_shares(ok_m, mask, idx)`` if already computed
    (a fit's measured side does not change from step to step).
    """
    idx = depth_bins(clean, mask, bins) if idx is None else idx
    if idx is None:
        return clean.new_zeros(0)
    fm, count = measured_shares(ok_m, mask, idx, bins) if measured is None else measured
    os_ = ok_s.to(torch.float32).mean(1, keepdim=True)[mask]
    fs = torch.zeros(bins, dtype=os_.dtype).index_add(0, idx, os_) / count.clamp_min(1)
    return (fm - fs)[count >= MIN_BIN_PIXELS]


def measured_shares(ok_m, mask, idx: torch.Tensor, bins: int = DEPTH_BINS) -> tuple[torch.Tensor, torch.Tensor]:
    """(measured share of pixels that did not fail, masked pixels) per depth bin ``idx``: (K,) float32 each."""
    om = ok_m[mask].to(torch.float32)
    count = torch.bincount(idx, minlength=bins).to(torch.float32)
    return torch.zeros(bins).index_add(0, idx, om) / count.clamp_min(1), count


def tie_share(depth_mm: torch.Tensor, valid: torch.Tensor, mask: torch.Tensor) -> float:
    """Share of horizontally adjacent valid pixel pairs in the mask with equal whole-mm depth."""
    ok = (valid & mask)[..., 1:] & (valid & mask)[..., :-1]
    same = depth_mm[..., 1:] == depth_mm[..., :-1]
    n = int(ok.sum())
    return float((same & ok).sum()) / n if n else float("nan")


@dataclass(frozen=True)
class Lattice:
    """The 1 / ``steps`` px disparity lattice a capture's measured values sit on (``structure.distinct_values``),
    with the nominal sensor's f b (px m) that turns depth into disparity."""

    steps: int
    focal_baseline: float


def phase_terms(depth, valid, mask, lattice: Lattice | None):
    """Per pixel of ``valid & mask``: (weight, weight x cos, weight x sin) of the lattice phase of its whole-mm depth
    (``disparity_quantization.phase_terms``), and the selection; None without a lattice."""
    if lattice is None:
        return None
    sel = valid & mask
    z_mm = torch.round(depth[sel].double() * MM_PER_M).clamp_min(1.0)
    return lattice_phase_terms(z_mm, lattice.focal_baseline, lattice.steps), sel


def _resultant(w, c, s) -> complex:
    return complex(float(c.sum()), float(s.sum())) / max(float(w.sum()), 1e-12)


def score(measured, valid_m, simulated, valid_s, clean, mask, lattice: Lattice | None = None) -> Score:
    """The discrepancy of simulated frames (N, S >= 2, H, W) from measured ones (N, 1, H, W) over ``mask``;
    ``clean`` (N, 1, H, W) is the noise-free depth; ``lattice`` the measured values' (its term is 0 without)."""
    with torch.no_grad():
        ok_m, ok_s = good(measured, valid_m, clean), good(simulated, valid_s, clean)
        s, ok = crps_map(measured, ok_m, simulated, ok_s, mask)
        crps = float(s[ok].mean()) * MM_PER_M if bool(ok.any()) else float("nan")
        v = valid_s.to(simulated.dtype)
        mean = (simulated * v).sum(1, keepdim=True) / v.sum(1, keepdim=True).clamp_min(1)
        both = valid_m & valid_s.any(1, keepdim=True) & mask
        rmse = float(((measured - mean)[both] ** 2).mean().sqrt()) * MM_PER_M if bool(both.any()) else float("nan")
        h = hole_terms(ok_m, ok_s, clean, mask)
        holes = float((h**2).mean().sqrt()) if h.numel() else 0.0
        ties_m = tie_share(torch.round(measured * MM_PER_M), valid_m, mask)
        ties_s = tie_share(torch.round(simulated[:, :1] * MM_PER_M), valid_s[:, :1], mask)
        tie_err = abs(ties_m - ties_s) if ties_m == ties_m and ties_s == ties_s else 0.0
        gap = 0.0
        terms = [phase_terms(d, v, mask, lattice) for d, v in ((measured, valid_m), (simulated[:, :1], valid_s[:, :1]))]
        if terms[0] is not None and bool(terms[0][1].any()) and bool(terms[1][1].any()):
            gap = abs(_resultant(*terms[0][0]) - _resultant(*terms[1][0]))
    total = crps + HOLE_WEIGHT_MM * holes + TIE_WEIGHT_MM * tie_err + LATTICE_WEIGHT_MM * gap
    return Score(total, crps, rmse, holes, ties_m, ties_s, gap)


def trimmed_mean(x: torch.Tensor, trim: float) -> torch.Tensor:
    """Mean of the 1-D ``x`` without its largest ``trim`` share (the cut-off is not differentiated: least trimmed
    squares' alternation, one step per call)."""
    keep = x.numel() - int(trim * x.numel())
    if trim <= 0 or keep >= x.numel() or keep < 1:
        return x.mean()
    cut = torch.kthvalue(x.detach(), keep).values
    return x[x <= cut].mean()


@dataclass(frozen=True)
class MeasuredTerms:
    """What ``loss`` reads of the measured frames alone (``measured_terms``): a fit computes it once, not per step."""

    ok_m: torch.Tensor  # ``good`` of the measured depth
    bins: torch.Tensor | None  # ``depth_bins(clean, mask)``
    shares: tuple[torch.Tensor, torch.Tensor] | None  # ``measured_shares`` per bin, None without bins


def measured_terms(measured, valid_m, clean, mask) -> MeasuredTerms:
    ok_m = good(measured, valid_m, clean)
    bins = depth_bins(clean, mask)
    return MeasuredTerms(ok_m, bins, None if bins is None else measured_shares(ok_m, mask, bins))


def loss(
    measured, valid_m, simulated, soft_valid, valid_s, clean, mask, bins=None, trim: float = 0.0, fixed=None
) -> torch.Tensor:
    """Differentiable fitting loss (m): mean CRPS + HOLE_WEIGHT x RMS failed-share term (soft validity); ``bins``:
    ``depth_bins(clean, mask)`` if already computed; ``trim``: share of the pixels with the largest CRPS left out
    of its mean (a robust fit: a few pixels the model cannot explain do not pull it); ``fixed``: the
    ``measured_terms`` of these measured frames (then ``bins`` is its own), the same loss without recomputing them."""
    ok_m = good(measured, valid_m, clean) if fixed is None else fixed.ok_m
    bins = bins if fixed is None else fixed.bins
    ok_s = good(simulated, valid_s, clean)
    s, ok = crps_map(measured, ok_m, simulated, ok_s, mask)
    crps = trimmed_mean(s[ok], trim) if bool(ok.any()) else simulated.sum() * 0.0
    not_gross = ((simulated - clean).abs() <= GROSS_REL * clean).to(simulated.dtype)
    h = hole_terms(
        ok_m, soft_valid * not_gross, clean, mask, idx=bins, measured=None if fixed is None else fixed.shares
    )
    holes = (h**2).mean().sqrt() if h.numel() else crps * 0.0
    return crps + HOLE_WEIGHT_MM / MM_PER_M * holes


def comparison_mask(clean: torch.Tensor, shadow: torch.Tensor, block: int, z_range, edge_rel: float = 0.025):
    """(N, 1, H, W) bool: where measured and simulated depth are comparable.

    Excludes the block border, pixels without a surface or outside the depth range, depth edges (a jump of more than
    ``edge_rel`` of the depth between adjacent pixels; a steep but smooth surface such as a floor seen at a grazing
    angle is not an edge) and shadows (shadow probability > 0.05), both with their block neighbourhood (mixed
    blocks, edge fattening).
    """
    r = block // 2
    k = 2 * r + 1
    z = torch.where(clean > 0, clean, torch.zeros_like(clean))
    jump = torch.zeros_like(z, dtype=torch.bool)
    dx = (z[..., :, 1:] - z[..., :, :-1]).abs() > edge_rel * torch.minimum(z[..., :, 1:], z[..., :, :-1]).clamp_min(
        1e-6
    )
    dy = (z[..., 1:, :] - z[..., :-1, :]).abs() > edge_rel * torch.minimum(z[..., 1:, :], z[..., :-1, :]).clamp_min(
        1e-6
    )
    jump[..., :, 1:] |= dx
    jump[..., :, :-1] |= dx
    jump[..., 1:, :] |= dy
    jump[..., :-1, :] |= dy
    near_edge = F.max_pool2d(jump.to(z.dtype), k, stride=1, padding=r) > 0
    near_shadow = F.max_pool2d(shadow, k, stride=1, padding=r) > 0.05
    inside = border_mask(clean.shape, block, clean.device)
    in_range = (clean >= z_range[0]) & (clean <= z_range[1])
    return inside & in_range & ~near_edge & ~near_shadow


@dataclass(frozen=True)
class TileStats:
    """The sums D is made of, per unit of the data (a tile of one frame), so D can be recomputed for any weighting of
    the units (a bootstrap) without touching the images. Arrays are float64 numpy, U units (and K depth bins)."""

    crps_sum: np.ndarray  # (U,) sum of per-pixel CRPS, m
    crps_count: np.ndarray  # (U,)
    bin_count: np.ndarray  # (U, K) masked pixels per noise-free-depth bin
    ok_measured: np.ndarray  # (U, K) measured pixels that did not fail
    ok_simulated: np.ndarray  # (U, K) simulated share that did not fail, summed over pixels
    pairs_measured: np.ndarray  # (U,) adjacent valid pairs, measured
    ties_measured: np.ndarray  # (U,)
    pairs_simulated: np.ndarray  # (U,)
    ties_simulated: np.ndarray  # (U,)
    phase_measured: np.ndarray | None = None  # (U, 3) sums of weight, weight cos, weight sin (``phase_terms``)
    phase_simulated: np.ndarray | None = None  # (U, 3); both None without a lattice


def unit_index(shape, tile: int) -> torch.Tensor:
    """(N, 1, H, W) long: the unit (frame, tile row, tile column) of every pixel, numbered frame-major."""
    n, _, h, w = shape
    ty, tx = -(-h // tile), -(-w // tile)
    rows = (torch.arange(h) // tile).view(1, 1, h, 1)
    cols = (torch.arange(w) // tile).view(1, 1, 1, w)
    frame = torch.arange(n).view(n, 1, 1, 1)
    return frame * (ty * tx) + rows * tx + cols


def tile_stats(
    measured, valid_m, simulated, valid_s, clean, mask, tile: int, lattice: Lattice | None = None
) -> TileStats:
    """Per-tile sums of D's terms (shapes and ``lattice`` as ``score``; ``tile`` px squares of every frame)."""
    with torch.no_grad():
        unit = unit_index(measured.shape, tile)
        n_units = int(unit.max()) + 1

        def per_unit(sel, values=None):
            v = None if values is None else values[sel].double()
            return torch.bincount(unit[sel], weights=v, minlength=n_units).numpy().astype(np.float64)

        ok_m, ok_s = good(measured, valid_m, clean), good(simulated, valid_s, clean)
        s, ok = crps_map(measured, ok_m, simulated, ok_s, mask)
        z = clean[mask]
        idx = depth_bins(clean, mask)
        bins = 1 if idx is None else DEPTH_BINS
        idx = torch.zeros_like(z, dtype=torch.long) if idx is None else idx
        cell = unit[mask] * bins + idx

        def per_cell(values):
            out = torch.bincount(cell, weights=values.double(), minlength=n_units * bins)
            return out.view(n_units, bins).numpy().astype(np.float64)

        pair = {}
        for key, depth, valid in (("measured", measured, valid_m), ("simulated", simulated[:, :1], valid_s[:, :1])):
            d_mm = torch.round(depth * MM_PER_M)
            both = (valid & mask)[..., 1:] & (valid & mask)[..., :-1]
            same = both & (d_mm[..., 1:] == d_mm[..., :-1])
            left = unit[..., :-1]
            pair[key] = [torch.bincount(left[m], minlength=n_units).numpy().astype(np.float64) for m in (both, same)]
        phase = {}
        for key, depth, valid in (("measured", measured, valid_m), ("simulated", simulated[:, :1], valid_s[:, :1])):
            terms = phase_terms(depth, valid, mask, lattice)
            if terms is not None:
                (w, c, s_), sel = terms
                at = unit[sel]
                phase[key] = np.stack([torch.bincount(at, weights=x, minlength=n_units).numpy() for x in (w, c, s_)], 1)
        return TileStats(
            crps_sum=per_unit(ok, s),
            crps_count=per_unit(ok),
            bin_count=per_cell(torch.ones_like(z)),
            ok_measured=per_cell(ok_m[mask].to(torch.float64)),
            ok_simulated=per_cell(ok_s.to(torch.float64).mean(1, keepdim=True)[mask]),
            pairs_measured=pair["measured"][0],
            ties_measured=pair["measured"][1],
            pairs_simulated=pair["simulated"][0],
            ties_simulated=pair["simulated"][1],
            phase_measured=phase.get("measured"),
            phase_simulated=phase.get("simulated"),
        )


def weighted_score(stats: TileStats, weights: np.ndarray) -> np.ndarray:
    """D (mm) of the units weighted by ``weights`` (B, U): one score per row. All ones gives ``score``'s D."""
    w = np.atleast_2d(weights)
    crps = (w @ stats.crps_sum) / np.maximum(w @ stats.crps_count, 1.0) * MM_PER_M
    count = w @ stats.bin_count
    used = stats.bin_count.sum(0) >= MIN_BIN_PIXELS
    share = lambda x: (w @ x) / np.maximum(count, 1.0)  # noqa: E731
    diff = (share(stats.ok_measured) - share(stats.ok_simulated))[:, used]
    holes = np.sqrt((diff**2).mean(1)) if used.any() and used.size > 1 else np.zeros(w.shape[0])
    ties_m = (w @ stats.ties_measured) / np.maximum(w @ stats.pairs_measured, 1.0)
    ties_s = (w @ stats.ties_simulated) / np.maximum(w @ stats.pairs_simulated, 1.0)
    gap = 0.0
    if stats.phase_measured is not None and stats.phase_simulated is not None:
        r = [(w @ x[:, 1] + 1j * (w @ x[:, 2])) / np.maximum(w @ x[:, 0], 1e-12)
             for x in (stats.phase_measured, stats.phase_simulated)]  # fmt: skip
        gap = np.abs(r[0] - r[1])
    return crps + HOLE_WEIGHT_MM * holes + TIE_WEIGHT_MM * np.abs(ties_m - ties_s) + LATTICE_WEIGHT_MM * gap
