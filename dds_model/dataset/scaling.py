"""The scaling figure of ``dds render-dataset``: views/s against Ray workers on this machine, and a projection for
N machines from the per-view cost and Ray's overhead.

    dds bench-dataset --sensor S --scenes SCENES --views V --out docs/images/dataset_scaling.png

Measured: the per-view cost in one process (a warm Simulator, no Ray), then the whole command at each worker count
(Ray's start-up, the actors' start-up and the render, each timed). Projected: M machines of ``--cores`` workers each
render at M * cores / (t_view + t_ray) views/s, t_ray being the per-view overhead Ray adds at one worker (dispatch,
object transfer, the driver's writes, the actors' start-up spread over the views); the driver's writing of shards
is one process and caps the total, shown as a horizontal line from its measured cost per view.
"""

from __future__ import annotations

import dataclasses
import tempfile
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from dds_model.config import load_scene, load_sensor  # noqa: E402
from dds_model.dataset.render import ShardRenderer, ViewJob, object_class, scene_key  # noqa: E402
from dds_model.dataset.run import DatasetOptions, list_scenes, render_dataset  # noqa: E402
from dds_model.dataset.shards import sha256_bytes, write_shard  # noqa: E402
from dds_model.dataset.viewpoints import load_views, sample_viewpoints  # noqa: E402


def per_view_cost(args: DatasetOptions) -> tuple[float, float]:
    """(render seconds per view in one process with a warm Simulator, driver seconds per view to hash and write)."""
    sensor = load_sensor(args.sensor)
    paths = list_scenes(args.scenes)
    scenes = {scene_key(p): load_scene(p) for p in paths}
    classes = ["background", *sorted({object_class(o) for s in scenes.values() for o in s.objects})]
    r = ShardRenderer(sensor, scenes, {c: i for i, c in enumerate(classes)}, threads=1)  # as a Ray worker has
    key = next(iter(scenes))
    vps = sample_viewpoints(load_views(args.views_config), args.seed, key, args.views)
    jobs = [ViewJob(key, i, vp) for i, vp in enumerate(vps)]
    r.render_shard(jobs[:1])  # JIT and Simulator build
    t = time.perf_counter()
    data, _ = r.render_shard(jobs)
    t_view = (time.perf_counter() - t) / len(jobs)
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        for i in range(5):
            write_shard(Path(tmp) / f"{i}.tar", data)
            sha256_bytes(data)
        t_write = (time.perf_counter() - t) / (5 * len(jobs))
    return t_view, t_write


def measure_scaling(dataset: DatasetOptions) -> dict:
    """The numbers behind the figure: per-view costs (``per_view_cost``) and ``render_dataset`` at 1 and 2 workers.

    Args:
        dataset: what to render (its ``out`` and ``workers`` are replaced: each run renders into a temporary folder).
    Returns:
        t_view_s, t_ray_overhead_s, t_driver_write_s (seconds per view), runs (one mapping per worker count) and
        driver_cap_views_per_s.
    """
    t_view, t_write = per_view_cost(dataset)
    runs = []
    for w in (1, 2):
        with tempfile.TemporaryDirectory() as tmp:
            t = time.perf_counter()
            st = render_dataset(dataclasses.replace(dataset, out=str(Path(tmp) / "ds"), workers=w))["stats"]
            wall = time.perf_counter() - t
        # Steady state: after the first shard (whose time holds the actors' start-up: imports, Simulator, JIT).
        steady = (st["views_rendered"] - st["first_shard_views"]) / (st["render_s"] - st["first_shard_s"])
        runs.append({"workers": w, "views": st["views_rendered"], "ray_start_s": st["ray_start_s"],
                     "first_shard_s": st["first_shard_s"], "render_s": st["render_s"], "wall_s": wall,
                     "views_per_s": steady, "views_per_s_all": st["views_rendered"] / st["render_s"]})  # fmt: skip
    t_ray = max(1.0 / runs[0]["views_per_s"] - t_view, 0.0)
    return {"t_view_s": t_view, "t_ray_overhead_s": t_ray, "t_driver_write_s": t_write, "runs": runs,
            "driver_cap_views_per_s": 1.0 / t_write}  # fmt: skip


def plot_scaling(numbers: dict, dataset: DatasetOptions, figure: str | Path, cores: int = 2) -> None:
    """Draw ``measure_scaling``'s numbers with the projection for machines of ``cores`` workers into ``figure``."""
    t_view, t_ray, runs = numbers["t_view_s"], numbers["t_ray_overhead_s"], numbers["runs"]
    cap = numbers["driver_cap_views_per_s"]
    workers = np.arange(1, 129)
    projected = workers / (t_view + t_ray)
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    ax.loglog(workers, workers / t_view, "--", color="0.6", label=f"ideal: workers / t_view ({t_view * 1e3:.0f} ms)")
    ax.loglog(workers, np.minimum(projected, cap), "-", color="C0",
              label=f"projected, M machines x {cores} workers (Ray +{t_ray * 1e3:.0f} ms/view)")  # fmt: skip
    ax.axhline(cap, color="C3", lw=0.8, ls=":", label=f"driver writes shards: {cap:.0f} views/s")
    ax.loglog([r["workers"] for r in runs], [r["views_per_s"] for r in runs], "o", color="C1",
              label="measured here (2 cores, shared), steady state")  # fmt: skip
    for m in (1, 4, 16, 64):
        ax.annotate(f"{m} machine{'s' if m > 1 else ''}", (m * cores, min(m * cores / (t_view + t_ray), cap)),
                    textcoords="offset points", xytext=(4, -12), fontsize=7)  # fmt: skip
    s, n_scenes = load_sensor(dataset.sensor), len(list_scenes(dataset.scenes))
    ax.set(xlabel="Ray workers (one CPU each)", ylabel="views / s",
           title=f"dds render-dataset, {s.width_px} x {s.height_px}, {n_scenes} scenes x {dataset.views} views; "
           f"Ray start-up {runs[0]['ray_start_s']:.1f} s")  # fmt: skip
    ax.title.set_fontsize(8)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    figure = Path(figure)
    figure.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(figure, dpi=120)
    plt.close(fig)
