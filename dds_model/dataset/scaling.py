"""The scaling figure of ``dds render-dataset``: views/s against Ray workers on this machine, and a projection for
N machines from the per-view cost and Ray's overhead.

    python -m dds_model.dataset.scaling --sensor S --scenes SCENES --views V --out docs/images/dataset_scaling.png

Measured: the per-view cost in one process (a warm Simulator, no Ray), then the whole command at each worker count
(Ray's start-up, the actors' start-up and the render, each timed). Projected: M machines of ``--cores`` workers each
render at M * cores / (t_view + t_ray) views/s, t_ray being the per-view overhead Ray adds at one worker (dispatch,
object transfer, the driver's writes, the actors' start-up spread over the views); the driver's writing of shards
is one process and caps the total, shown as a horizontal line from its measured cost per view.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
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


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sensor", required=True, help="sensor file")
    p.add_argument("--scenes", required=True, help="a folder of scene files (*.yaml), or a text file listing them")
    p.add_argument("--views", type=int, required=True, help="views per scene")
    p.add_argument("--views-config", help="viewpoint sampler YAML (default hemisphere)")
    p.add_argument("--seed", type=int, default=0, help="seed of the viewpoints and the noise (default 0)")
    p.add_argument("--shard-views", type=int, default=8, help="views per shard (default 8)")
    p.add_argument("--out", required=True, help="the figure to write (PNG)")
    p.add_argument("--cores", type=int, default=2, help="workers per machine in the projection")
    p.add_argument("--json", help="also write the numbers here")
    args = p.parse_args()
    figure = Path(args.out)
    dataset = DatasetOptions(args.scenes, args.views, args.out, sensor=args.sensor, views_config=args.views_config,
                             seed=args.seed, shard_views=args.shard_views)  # fmt: skip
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
    workers = np.arange(1, 129)
    projected = workers / (t_view + t_ray)
    cap = 1.0 / t_write
    numbers = {"t_view_s": t_view, "t_ray_overhead_s": t_ray, "t_driver_write_s": t_write, "runs": runs,
               "driver_cap_views_per_s": cap}  # fmt: skip
    print(json.dumps(numbers, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(numbers, indent=1) + "\n")
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    ax.loglog(workers, workers / t_view, "--", color="0.6", label=f"ideal: workers / t_view ({t_view * 1e3:.0f} ms)")
    ax.loglog(workers, np.minimum(projected, cap), "-", color="C0",
              label=f"projected, M machines x {args.cores} workers (Ray +{t_ray * 1e3:.0f} ms/view)")  # fmt: skip
    ax.axhline(cap, color="C3", lw=0.8, ls=":", label=f"driver writes shards: {cap:.0f} views/s")
    ax.loglog([r["workers"] for r in runs], [r["views_per_s"] for r in runs], "o", color="C1",
              label="measured here (2 cores, shared), steady state")  # fmt: skip
    for m in (1, 4, 16, 64):
        ax.annotate(f"{m} machine{'s' if m > 1 else ''}", (m * args.cores, min(m * args.cores / (t_view + t_ray), cap)),
                    textcoords="offset points", xytext=(4, -12), fontsize=7)  # fmt: skip
    s, n_scenes = load_sensor(args.sensor), len(list_scenes(args.scenes))
    ax.set(xlabel="Ray workers (one CPU each)", ylabel="views / s",
           title=f"dds render-dataset, {s.width_px} x {s.height_px}, {n_scenes} scenes x {args.views} views; "
           f"Ray start-up {runs[0]['ray_start_s']:.1f} s")  # fmt: skip
    ax.title.set_fontsize(8)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    figure.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(figure, dpi=120)


if __name__ == "__main__":
    main()
