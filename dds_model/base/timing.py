"""Wall-clock timing of several functions side by side, for ``dds bench`` and ``dds stereo-eval``."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Mapping, Sequence


def round_robin(fns: Sequence[Callable[[], object]], repeats: int, warmup: int = 1) -> tuple[list, list[list[float]]]:
    """Run every ``fn`` ``warmup`` times untimed, then ``repeats`` rounds of one timed run of each.

    Interleaving the functions spreads the load of other processes on a shared or frequency-scaled machine over all
    of them alike, instead of charging a busy minute to whichever function ran in it: their ratios hold.

    Args:
        fns: the functions, called without arguments.
        repeats: timed rounds.
        warmup: untimed rounds first (JIT compilation, caches).
    Returns:
        The last result of each ``fn`` and, per ``fn``, its ``repeats`` wall times, ms.
    """
    results: list = [None] * len(fns)
    for _ in range(warmup):
        results = [fn() for fn in fns]
    times: list[list[float]] = [[] for _ in fns]
    for _ in range(repeats):
        for i, fn in enumerate(fns):
            t0 = time.perf_counter()
            results[i] = fn()
            times[i].append((time.perf_counter() - t0) * 1e3)
    return results, times


def interleaved_medians_ms(fns: Mapping[str, Callable[[], object]], repeats: int, warmup: int = 1) -> dict[str, float]:
    """Median wall time (ms) of each function over ``repeats`` interleaved rounds (``round_robin``)."""
    _, times = round_robin(list(fns.values()), repeats, warmup)
    return {k: statistics.median(t) for k, t in zip(fns, times, strict=True)}


def median_ms(fn: Callable[[], object], repeats: int, warmup: int = 1) -> float:
    """Median wall time of ``fn`` in ms over ``repeats`` runs after ``warmup`` untimed runs."""
    return interleaved_medians_ms({"fn": fn}, repeats, warmup)["fn"]
