"""``dds diagnose``'s report.md and its figures (PNG, matplotlib's Agg backend)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import cv2  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from dds_model.base.conventions import MM_PER_M  # noqa: E402
from dds_model.diagnosis.discrepancy import DEPTH_BINS, HOLE_WEIGHT_MM, TIE_WEIGHT_MM  # noqa: E402
from dds_model.diagnosis.structure import FACTORS  # noqa: E402

SPREAD_WINDOW_PX = 9  # window of the local residual spread map
FACTOR_LABELS = {"depth_m": "depth (m)", "radius": "image radius (normalised)", "incidence_deg": "incidence (deg)",
                 "row": "row (px)", "column": "column (px)", "time_s": "time (s)"}  # fmt: skip


def _mean_map(r: np.ndarray, frames: list[int]) -> np.ndarray:
    sel = r[frames]
    count = np.isfinite(sel).sum(0)
    total = np.nansum(sel, 0)
    return np.where(count > 0, total / np.maximum(count, 1), np.nan) * MM_PER_M


def _spread_map(r: np.ndarray, frames: list[int], k: int = SPREAD_WINDOW_PX) -> np.ndarray:
    """Local spread of the residual: the std over k x k windows of each frame (NaN-aware), mean over frames, mm."""
    sel = r[frames]
    ok = np.isfinite(sel).astype(np.float64)
    x = np.where(ok > 0, sel, 0.0)
    kernel = np.ones((k, k), np.float64)
    out = []
    for xi, oi in zip(x, ok, strict=True):
        n = cv2.filter2D(oi, -1, kernel, borderType=cv2.BORDER_CONSTANT)
        s1 = cv2.filter2D(xi, -1, kernel, borderType=cv2.BORDER_CONSTANT)
        s2 = cv2.filter2D(xi * xi, -1, kernel, borderType=cv2.BORDER_CONSTANT)
        var = np.where(n >= k, s2 / np.maximum(n, 1) - (s1 / np.maximum(n, 1)) ** 2, np.nan)
        out.append(np.sqrt(np.clip(var, 0, None)))
    stack = np.stack(out)
    count = np.isfinite(stack).sum(0)
    return np.where(count > 0, np.nansum(stack, 0) / np.maximum(count, 1), np.nan) * MM_PER_M


def residual_maps(path: Path, arrays: dict, frames: list[int], after_label: str = "extended model") -> None:
    """Mean residual (top) and its local spread (bottom), nominal (left) and extended (right), held-out frames."""
    means = [_mean_map(arrays[k], frames) for k in ("r_before", "r_after")]
    spreads = [_spread_map(arrays[k], frames) for k in ("r_before", "r_after")]
    finite = np.abs(means[0][np.isfinite(means[0])])
    lim = float(np.quantile(finite, 0.98)) if finite.size else 1.0
    sp = spreads[0][np.isfinite(spreads[0])]
    top = float(np.quantile(sp, 0.98)) if sp.size else 1.0
    fig, axes = plt.subplots(2, 2, figsize=(10, 7), constrained_layout=True)
    for col, title in enumerate(("nominal model", after_label)):
        im = axes[0, col].imshow(means[col], cmap="RdBu_r", vmin=-lim, vmax=lim)
        axes[0, col].set_title(f"mean residual, {title}")
        im2 = axes[1, col].imshow(spreads[col], cmap="magma", vmin=0, vmax=top)
        axes[1, col].set_title(f"local spread ({SPREAD_WINDOW_PX} px), {title}")
    for ax in axes.flat:
        ax.axis("off")
    fig.colorbar(im, ax=axes[0], label="mm (measured - simulated)", shrink=0.9)
    fig.colorbar(im2, ax=axes[1], label="mm (std of the residual)", shrink=0.9)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def error_curves(path: Path, arrays: dict) -> None:
    fig, axes = plt.subplots(2, 3, figsize=(12, 6.5), constrained_layout=True)
    for ax, f in zip(axes.flat, FACTORS, strict=True):
        for key, style in (("before", "o-"), ("after", "s--")):
            c = arrays["curves"][key][f]
            if c["centres"]:
                ax.plot(c["centres"], c["median_mm"], style, ms=3, label=f"{key} (R2 {c['r2']:.2f})")
        ax.axhline(0.0, color="0.6", lw=0.8)
        ax.set_xlabel(FACTOR_LABELS[f])
        ax.set_ylabel("median residual (mm)")
        ax.legend(fontsize=7)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def candidate_bars(path: Path, result: dict) -> None:
    rows = [c for c in result["candidates"] if c["heldout_score_mm"] is not None]
    fig, ax = plt.subplots(figsize=(8, 3.2), constrained_layout=True)
    ax.barh([c["effect"] for c in rows][::-1], [c["heldout_score_mm"] for c in rows][::-1], color="0.55")
    rm = result["heldout_score_mm"]
    ax.axvline(rm["before"], color="C3", label=f"nominal {rm['before']} mm")
    ax.axvline(rm["floor"], color="C2", ls="--", label=f"floor {rm['floor']} mm")
    ax.set_xlabel("held-out score D (mm, lower is better)")
    ax.legend(fontsize=8)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _table(rows: list[list], header: list[str]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join("" if v is None else str(v) for v in row) + " |" for row in rows]
    return "\n".join(out)


def _params(p: dict) -> str:
    return ", ".join(f"{k} = {v:.4g}" if isinstance(v, float) else f"{k} = {v}" for k, v in p.items())


def write_report(out: Path, result: dict, arrays: dict, obs) -> None:
    """Write out/report.md and its figures: the finding, the criterion, the candidates, the residual's structure."""
    after_label = "extended model"
    residual_maps(out / "residual_maps.png", arrays, result["heldout_frames"], after_label)
    error_curves(out / "error_curves.png", arrays)
    candidate_bars(out / "candidates.png", result)
    n, _, h, w = obs.measured.shape
    lines = [
        "# DDS diagnosis",
        "",
        f"{n} frames of {w} x {h} px; fitting frames {result['fit_frames']}, held-out frames "
        f"{result['heldout_frames']} ({result['split']}).",
        "",
        "## Finding",
        "",
        *_finding(result),
        "",
        _criterion(result["criterion"]),
        "",
        *_candidates(result),
        *_structure(result),
    ]
    (out / "report.md").write_text("\n".join(lines) + "\n")


def _finding(result: dict) -> list[str]:
    """The cause (or "none", "unexplained"), the alternatives, the next effects, the rejected candidates, the
    remainder and the nuisance fit, a paragraph each."""
    rm = result["heldout_score_mm"]
    rmse = result["heldout_rmse_mm"]
    cause = result["cause"]
    st = result["structure"]
    lines = []
    if cause == "none":
        lines.append(f"**The nominal model explains the data**: its held-out score, {rm['before']} mm, is within "
                     f"{result['criterion']['explained_ratio']}x of the floor ({rm['floor']} mm, the score of one "
                     "nominal simulation against another).")  # fmt: skip
    elif cause == "unexplained":
        top = next(c for c in st["correlations"] if c["factor"] == result["correlates_with"])
        lines.append(f"**Unexplained**: the nominal model misses the data (held-out score {rm['before']} mm, floor "
                     f"{rm['floor']} mm; excess z {result['excess_over_floor']['z']}) and no registered extension "
                     "improves on it significantly while removing the structure it predicts. The residual "
                     f"correlates most with **{top['factor']}** (binned medians explain {top['r2_before']:.0%} of its "
                     "variance); see the curves below.")  # fmt: skip
    else:
        won = result["named"][0]
        sig = won["significance"]
        lines.append(f"**Cause: `{cause}`** ({_params(result['parameters'])}): held-out score {rm['before']} -> "
                     f"{won['heldout_score_mm']} mm (floor {rm['floor']} mm), a paired gain of {sig['gain_mm']} +- "
                     f"{sig['sd_mm']} mm (z {sig['z']}, p {sig['p']}); RMSE of measured - simulated "
                     f"{rmse['before']} -> {won['heldout_rmse_mm']} mm.")  # fmt: skip
        if result.get("alternatives"):
            alt = ", ".join(f"`{a['effect']}` ({_params(a['parameters'])}, {a['heldout_score_mm']} mm)"
                            for a in result["alternatives"])  # fmt: skip
            lines.append(f"\nThe held-out data does not tell it from {alt}: its paired gain over each is not "
                         "significant by the same rule, so any of them describes the data about as well.")  # fmt: skip
        for k, nx in enumerate(result["named"][1:]):
            sig = nx["significance"]
            lines.append(f"\n{'Next' if k == 0 else 'Then'} effect: **`{nx['effect']}`** ({_params(nx['parameters'])}) "
                         f"on top: {nx['heldout_score_mm']} mm, a further gain of {sig['gain_mm']} mm (z {sig['z']}), "
                         f"{nx['gain']:.0%} of the score above the floor.")  # fmt: skip
    for rej in result.get("rejected") or []:
        shares = ", ".join(f"{k} {'-' if v is None else f'{v:.0%}'}" for k, v in rej["explains"].items())
        lines.append(f"\n`{rej['effect']}` improves the held-out score significantly (p {rej['significance']['p']}) "
                     f"but is not named: it {rej['why']} (shares removed: {shares}; a named effect removes at least "
                     f"{result['criterion']['explain_min']:.0%} of one).")  # fmt: skip
    left = result["remainder"]
    if result["named"] and left["unexplained"]:
        lines.append(f"\n**Unexplained remainder**: with the named effects the model is still above its floor "
                     f"(excess z {left['excess_over_floor']['z']}); what is left correlates most with "
                     f"**{left['correlates_with']}**.")  # fmt: skip
    if result.get("nuisance"):
        nz = result["nuisance"]
        vals = ", ".join(f"{k} {v['nominal']:g} -> {v['fitted']:g}" for k, v in nz["parameters"].items())
        score = nz["heldout_score_mm"]
        lines.append(f"\nNuisance fitted before the effects were compared: {vals} (held-out score {score['nominal']} "
                     f"-> {score['nuisance']} mm; the scores above are against this baseline).")  # fmt: skip
    return lines


def _criterion(c: dict) -> str:
    """The decision rule and the score, in words, with their constants."""
    return (
        f"Criterion: an effect is named when its held-out gain over the model it extends is significant, p <= "
        f"{c['p_max']} in a paired bootstrap over held-out units ({c['unit_tile_px']} px tiles; {c['resampling']}), "
        f"and at least {c['min_effect_of_floor']} x the floor; significant candidates are ranked by score x "
        f"(1 + {c['param_penalty']} x fitted parameters); 'none' when no effect is named and the nominal score is "
        f"within {c['explained_ratio']}x of the floor or not significantly above it. Score D: the per-pixel CRPS "
        f"of the simulated depth (two draws) at the measured depth, plus {HOLE_WEIGHT_MM:g} mm per unit of "
        f"failed-share error (RMS over {DEPTH_BINS} depth bins; failed: no depth or a gross mismatch) and "
        f"{TIE_WEIGHT_MM:g} mm per unit of error in the share of equal neighbouring depths (a lattice of values); "
        "the floor is D of one nominal simulation against another."
    )


def _candidates(result: dict) -> list[str]:
    """The first round's candidates as a table, and the nominal model's figures."""
    rm = result["heldout_score_mm"]
    rmse = result["heldout_rmse_mm"]
    return [
        "## Candidates (each fitted on the fitting frames, scored on the held-out frames)",
        "",
        _table(
            [
                [
                    x["effect"],
                    _params(x["parameters"]),
                    x["heldout_score_mm"],
                    x["heldout"]["crps_mm"],
                    x["heldout_rmse_mm"],
                    x["heldout"]["hole_error"],
                    x["heldout"]["ties_simulated"],
                    (x["significance"] or {}).get("gain_mm"),
                    (x["significance"] or {}).get("z"),
                ]
                for x in result["candidates"]
            ],
            [
                "effect",
                "fitted parameters",
                "score D (mm)",
                "CRPS (mm)",
                "RMSE (mm)",
                "hole-share error",
                "tie share",
                "gain (mm)",
                "z",
            ],
        ),  # fmt: skip
        "",
        f"Nominal: D {rm['before']} mm, RMSE {rmse['before']} mm, tie share measured "
        f"{result['heldout']['before']['ties_measured']} vs simulated {result['heldout']['before']['ties_simulated']}.",
        "",
        "![candidates](candidates.png)",
        "",
    ]


def _structure(result: dict) -> list[str]:
    """The residual's figures, its correlations with the factors, the hole rates and the distinct values."""
    st = result["structure"]
    lines = [
        "## Residual structure (mean and local spread, held-out frames)",
        "",
        "![residual maps](residual_maps.png)",
        "",
        "![error curves](error_curves.png)",
        "",
        _table(
            [[x["factor"], x["r2_before"], x["r2_after"]] for x in st["correlations"]],
            ["factor", "R2 nominal", "R2 extended"],
        ),  # fmt: skip
        "",
        "Hole rates (share of surface pixels without depth):",
        "",
        _table(
            [
                [region, v["pixels"], v["measured"], v["simulated"], st["holes"]["after"][region]["simulated"]]
                for region, v in st["holes"]["before"].items()
            ],
            ["region", "pixels", "measured", "nominal", "extended"],
        ),  # fmt: skip
        "",
    ]
    dv = st["distinct_values"]
    lat = dv.get("lattice")
    lines.append(f"Distinct measured depth values: {dv['count']} over {dv['pixels']} pixels.")
    if lat:
        conc = ", ".join(f"1/{k} px: {v}" for k, v in lat["concentration"].items())
        lines.append(f" Concentration of their disparities on lattices ({conc}); >= 0.5 means on the lattice.")
    return lines
