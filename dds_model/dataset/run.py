"""``dds render-dataset``: plan the shards, skip the complete ones, render the rest on Ray, keep the manifest current.

Everything that can be refused is refused before Ray starts: scenes that do not load, an output folder that cannot
be written or holds someone else's files, a manifest from another sensor, model, seed, sampler or scene set. Then one
Ray instance per command (a local one on 127.0.0.1 by default, or ``--address``'s cluster), one actor per worker, each
rendering whole shards; the driver writes each shard atomically as it arrives and rewrites the manifest after it,
so a crash, Ctrl-C or SIGTERM loses at most the shards in flight.
"""

from __future__ import annotations

import os
import sys
import tarfile
import time
from dataclasses import dataclass
from pathlib import Path

from dds_model.base.atomic import check_outputs, clean_stale
from dds_model.base.errors import ConfigError, DDSError
from dds_model.base.progress import note, progress
from dds_model.config import SceneConfig, load_scene, load_sensor
from dds_model.config.inputs import read_files
from dds_model.dataset.ray_start import check_address, ray_session
from dds_model.dataset.render import ViewJob, object_class, scene_key, view_key
from dds_model.dataset.shards import (
    DATASET_ENTRIES,
    FORMAT,
    MANIFEST,
    SHARDS,
    read_manifest,
    sha256_bytes,
    sha256_file,
    tar_index,
    write_manifest,
    write_shard,
)
from dds_model.dataset.viewpoints import load_views, sample_viewpoints

MAX_VIEWS = 1_000_000  # per scene
MAX_WORKERS = 1024  # on an existing cluster (--address); a local instance is bounded by the machine (local_workers)
# One actor's peak RSS: torch, Mitsuba and a Simulator at 640 x 480 (650 to 700 MB measured, issue 27).
WORKER_MEMORY_BYTES = 700 * 1024 * 1024
MAX_SHARD_VIEWS = 10_000
SCENE_SUFFIXES = (".yaml", ".yml")


@dataclass(frozen=True)
class DatasetOptions:
    """What ``dds render-dataset`` is asked to do (the option names of the command line, whose errors name them)."""

    scenes: str | Path  # a folder of scene files (*.yaml), or a text file listing them (``list_scenes``)
    views: int  # views per scene, 1..MAX_VIEWS
    out: str | Path  # dataset folder: created, or resumed when it holds a manifest
    sensor: str | Path | None = None  # sensor file; with ``model`` it must be the model's; one of the two is needed
    model: str | Path | None = None  # a dds train checkpoint or dds export ONNX file to render with (torch backend)
    views_config: str | Path | None = None  # viewpoint sampler YAML (orbit / hemisphere / poses); None: hemisphere
    workers: int | None = None  # Ray workers, one CPU each, 1..MAX_WORKERS; None: the CPU count
    address: str | None = None  # an existing Ray cluster's address; None: a local instance on 127.0.0.1
    seed: int = 0  # seed of the viewpoints and the noise
    shard_views: int = 8  # views per shard, 1..MAX_SHARD_VIEWS
    color: bool = False  # also render the sensor's colour camera (on when the sensor file sets color.enabled)


@dataclass(frozen=True)
class Shard:
    """One planned shard: its file (relative to the dataset folder) and its views."""

    file: str
    scene: str
    jobs: tuple[ViewJob, ...]


def list_scenes(scenes: str | Path) -> list[Path]:
    """The scene files a folder holds (*.yaml, sorted) or a list file names (one a line, relative to the list file;
    blank lines and '#' comments skipped).

    Raises:
        ConfigError: naming ``--scenes`` when it is missing, empty, or names a missing file.
    """
    path = Path(scenes)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix in SCENE_SUFFIXES and p.is_file())
        if not files:
            raise ConfigError(path, "--scenes", f"holds no scene files ({', '.join(SCENE_SUFFIXES)})")
        return files
    if not path.is_file():
        raise ConfigError(path, "--scenes", "no such folder or list file")
    files = []
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        p = Path(line) if Path(line).is_absolute() else path.parent / line
        if not p.is_file():
            raise ConfigError(path, f"line {n}", f"scene file not found: {p}")
        files.append(p)
    if not files:
        raise ConfigError(path, "--scenes", "lists no scene files")
    return files


def _scene_digest(path: Path, scene: SceneConfig) -> str:
    """sha256 over the scene file, its meshes and textures: a rerun must render the same scenes."""
    import hashlib

    h = hashlib.sha256(path.read_bytes())
    for o in scene.objects:
        for f in (o.mesh, o.texture):
            if f is not None:
                h.update(sha256_file(Path(f)).encode())
    return h.hexdigest()


def plan_shards(keys: list[str], views_cfg, seed: int, views: int, shard_views: int) -> list[Shard]:
    """Every shard of the dataset, in order: each scene's views in runs of ``shard_views``."""
    shards = []
    for key in keys:
        vps = sample_viewpoints(views_cfg, seed, key, views)
        for c, start in enumerate(range(0, views, shard_views)):
            jobs = tuple(ViewJob(key, i, vps[i]) for i in range(start, min(start + shard_views, views)))
            shards.append(Shard(f"{SHARDS}/{key}-{c:05d}.tar", key, jobs))
    return shards


def entry_matches(path: Path, shard: Shard, entry: dict) -> bool:
    """Whether a kept shard's manifest entry says what the shard holds: the planned scene, and per planned view its
    view_id and the sha256 of its depth image (the entry a reader trusts without opening the shard)."""
    if entry.get("scene") != shard.scene or not isinstance(entry.get("views"), list):
        return False
    try:
        index = tar_index(path)
        with open(path, "rb") as fh:
            expected = []
            for job in shard.jobs:
                view_id = view_key(job.scene, job.index)
                offset, size = index[f"{view_id}.depth.png"]
                fh.seek(offset)
                expected.append({"view_id": view_id, "sha256": sha256_bytes(fh.read(size))})
    except (OSError, KeyError, tarfile.TarError):
        return False
    return entry["views"] == expected


def _check_same(old: dict, new: dict, path: Path) -> None:
    """A manifest from another run: one line naming what differs."""
    what = {"sensor_hash": "another sensor", "model_hash": "another model (or none)", "seed": "another --seed",
            "views_per_scene": "another --views", "shard_views": "another --shard-views",
            "views_config": "another --views-config", "scenes": "other scenes"}  # fmt: skip
    for field, words in what.items():
        if old.get(field) != new[field]:
            was, now = old.get(field), new[field]
            shown = f" ({str(was)[:16]} there, {str(now)[:16]} here)" if field not in ("views_config", "scenes") else ""
            raise ConfigError(path, field, f"the dataset there was rendered with {words}{shown}; give a new --out "
                              "or the same options")  # fmt: skip


def _status(start: float, done_views: list[int], total_views: int):
    def text() -> str:
        elapsed = max(time.monotonic() - start, 1e-9)
        rate = done_views[0] / elapsed
        eta = (total_views - done_views[0]) / rate if rate > 0 else float("nan")
        return f"{done_views[0]}/{total_views} views  {rate:.2f} views/s  ETA {eta:.0f} s"

    return text


def available_memory_bytes() -> int | None:
    """MemAvailable of /proc/meminfo (what can be allocated without swapping), or None where there is none."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def local_workers(asked: int | None) -> int:
    """The workers of a local Ray instance: ``asked`` (None: as many as fit), refused above the cores this process
    may run on or the memory available at WORKER_MEMORY_BYTES a worker (more only swap and contend: 3 workers on 2
    cores peaked at 2.2 GB and ran slower than 1).

    Raises:
        DDSError: naming ``--workers``, the bound and why.
    """
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    memory = available_memory_bytes()
    fit = cores if memory is None else max(1, min(cores, memory // WORKER_MEMORY_BYTES))
    if asked is not None and asked > fit:
        per = WORKER_MEMORY_BYTES / 2**30
        room = "" if memory is None else f", {memory / 2**30:.1f} GiB available at {per:.2f} GiB"
        raise DDSError(f"--workers: at most {fit} on this machine ({cores} cores{room} a worker), got {asked}")
    return fit if asked is None else asked


def _worker_error(exc: BaseException) -> DDSError:
    cause = getattr(exc, "cause", None) or exc
    if isinstance(cause, DDSError):
        return cause
    return DDSError(f"a render worker failed: {type(cause).__name__}: {' '.join(str(cause).split())[:200]}")


def render_dataset(opts: DatasetOptions, stream=None) -> dict:
    """Render (or finish) the dataset ``opts`` describe; returns the final manifest. See the module's doc."""
    stream = stream or sys.stderr
    if opts.sensor is None and opts.model is None:
        raise DDSError("dds render-dataset: give --sensor, --model, or both (they must agree)")
    for flag, value, lo, hi in (("--views", opts.views, 1, MAX_VIEWS), ("--shard-views", opts.shard_views, 1,
                                MAX_SHARD_VIEWS), ("--workers", opts.workers, 1, MAX_WORKERS)):  # fmt: skip
        if value is not None and not lo <= value <= hi:
            raise DDSError(f"{flag}: must be in {lo}..{hi}, got {value}")
    workers = local_workers(opts.workers) if opts.address is None else opts.workers
    if opts.address is not None:
        check_address(opts.address)  # seconds, not Ray's minutes of retries, and before any work
    from dds_export.onnx_export import parameter_hash, sensor_hash

    pipeline, model_hash = None, None
    if opts.model is not None:
        from dds_export.model_file import check_sensor_agrees, load_model

        model = load_model(opts.model)
        sensor = model.sensor if opts.sensor is None else check_sensor_agrees(model, opts.sensor)
        pipeline, model_hash = model.pipeline, parameter_hash(model.pipeline)
    else:
        sensor = load_sensor(opts.sensor)
    if opts.color:
        sensor = sensor.with_color()
    paths = list_scenes(opts.scenes)
    scenes, digests = {}, {}
    for p in paths:
        key = scene_key(p)
        if key in scenes:
            raise ConfigError(p, "--scenes", f"has the key {key!r} of another scene file; scene file names must "
                              "differ in more than their suffix and punctuation")  # fmt: skip
        scenes[key] = load_scene(p)
        digests[key] = _scene_digest(p, scenes[key])
    views_cfg = load_views(opts.views_config)
    out = Path(opts.out)
    if out.is_dir():
        clean_stale(out / MANIFEST)  # a killed run's temporary manifest is not a foreign file
    inputs = read_files(opts.sensor, opts.model, sensor, opts.views_config, views_cfg.poses_file, opts.scenes, paths,
                        scenes.values())  # fmt: skip
    check_outputs([out], inputs, overwrite=True, folder=True, owned=DATASET_ENTRIES)
    classes = ["background", *sorted({object_class(o) for s in scenes.values() for o in s.objects})]
    identity = {"sensor": sensor.name, "sensor_hash": sensor_hash(sensor), "model_hash": model_hash,
                "seed": opts.seed, "views_per_scene": opts.views, "shard_views": opts.shard_views,
                "views_config": views_cfg.to_dict(),
                "scenes": [{"key": k, "sha256": digests[k]} for k in scenes]}  # fmt: skip
    old = read_manifest(out)
    if old is None and out.is_dir() and any(out.iterdir()):
        raise ConfigError(out, "--out", f"holds files but no {MANIFEST}; give a new or empty folder")
    if old is not None:
        _check_same(old, identity, out / MANIFEST)
    plan = plan_shards(list(scenes), views_cfg, opts.seed, opts.views, opts.shard_views)
    recorded = {s["file"]: s for s in (old or {}).get("shards", []) if isinstance(s, dict) and "file" in s}
    done, todo = {}, []
    for shard in plan:
        entry, path = recorded.get(shard.file), out / shard.file
        if entry is not None and path.is_file():
            if sha256_file(path) == entry.get("sha256") and entry_matches(path, shard, entry):
                done[shard.file] = entry
                continue
            note(f"render-dataset: {shard.file} is corrupt (its sha256, scene or views' ids and hashes differ from the "
                 "manifest): rendering it again", stream)  # fmt: skip
        todo.append(shard)
    manifest = {"format": FORMAT, **identity, "classes": classes, "intrinsics": None, "complete": False,
                "shards": []}  # fmt: skip
    from dds_model.dataset.render import intrinsics

    manifest["intrinsics"] = intrinsics(sensor)

    def save() -> None:
        manifest["shards"] = [done[s.file] for s in plan if s.file in done]
        manifest["complete"] = len(done) == len(plan)
        write_manifest(out, manifest)

    created = not out.exists()  # removed again if the run ends before its first shard (nothing to resume)
    stats = {"shards": len(plan), "kept": len(done), "rendered": 0, "views_rendered": 0, "ray_start_s": 0.0,
             "render_s": 0.0, "first_shard_s": 0.0, "first_shard_views": 0}  # fmt: skip
    if not todo:
        out.mkdir(parents=True, exist_ok=True)
        save()
        manifest["stats"] = stats
        return manifest
    workers = min(workers or os.cpu_count() or 1, len(todo))
    t0 = time.monotonic()
    try:
        with ray_session(opts.address, workers) as ray:
            stats["ray_start_s"] = time.monotonic() - t0
            from dds_model.dataset.render import ShardRenderer

            actor_cls = ray.remote(num_cpus=1)(ShardRenderer)
            class_ids = {c: i for i, c in enumerate(classes)}
            shared = [ray.put(x) for x in (sensor, scenes, class_ids, pipeline)]  # sent once, not once per actor
            actors = [actor_cls.remote(*shared, threads=1) for _ in range(workers)]
            t1 = time.monotonic()
            total_views = sum(len(s.jobs) for s in todo)
            views_done = [0]
            status = _status(t1, views_done, total_views)
            rendered = progress(_dispatch(ray, actors, todo), "render-dataset", total=len(todo), stream=stream,
                                status=status)  # fmt: skip
            for shard, (data, views) in rendered:
                sha = write_shard(out / shard.file, data)
                done[shard.file] = {"file": shard.file, "sha256": sha, "scene": shard.scene, "views": views}
                save()
                views_done[0] += len(views)
                if not stats["rendered"]:  # the actors' start-up (imports, Simulator, JIT) is in the first shard
                    stats["first_shard_s"], stats["first_shard_views"] = time.monotonic() - t1, len(views)
                stats["rendered"] += 1
                stats["views_rendered"] += len(views)
            stats["render_s"] = time.monotonic() - t1
    finally:
        if created and out.is_dir() and not any(out.iterdir()):
            out.rmdir()
    manifest["stats"] = stats
    return manifest


def _dispatch(ray, actors: list, todo: list[Shard]):
    """Yield (shard, result) as the actors finish them. An idle actor takes the next shard of the scene it last
    rendered when there is one (its Simulator is built), else the next shard in order."""
    pending = list(todo)
    last_scene: dict[int, str | None] = dict.fromkeys(range(len(actors)))
    running = {}

    def submit(a: int) -> None:
        pick = next((i for i, s in enumerate(pending) if s.scene == last_scene[a]), 0)
        shard = pending.pop(pick)
        last_scene[a] = shard.scene
        running[actors[a].render_shard.remote(list(shard.jobs))] = (a, shard)

    for a in range(len(actors)):
        if pending:
            submit(a)
    while running:
        ready, _ = ray.wait(list(running), num_returns=1)
        a, shard = running.pop(ready[0])
        try:
            result = ray.get(ready[0])
        except ray.exceptions.RayError as exc:
            raise _worker_error(exc) from None
        if pending:
            submit(a)
        yield shard, result


def run_render_dataset_cli(opts: DatasetOptions) -> int:
    """``dds render-dataset``: render, then print one line of what was rendered and kept."""
    m = render_dataset(opts)
    st = m["stats"]
    n_views = sum(len(s["views"]) for s in m["shards"])
    rate = f", {st['views_rendered'] / st['render_s']:.2f} views/s after {st['ray_start_s']:.1f} s of Ray start-up" \
        if st["rendered"] else ""  # fmt: skip
    print(f"{opts.out}: {len(m['shards'])} shard(s), {n_views} view(s); rendered {st['rendered']} shard(s) "
          f"({st['views_rendered']} views{rate}), kept {st['kept']}")  # fmt: skip
    return 0
