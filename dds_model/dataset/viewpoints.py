"""Viewpoints of a dataset: where the camera of each view stands, drawn from a small YAML file and the seed.

```yaml
sampler: hemisphere        # orbit | hemisphere | poses
look_at_m: [0.0, 0.0, 1.5] # the point every camera looks at (world frame, metres)
distance_m: [1.0, 2.0]     # camera to look-at point, drawn uniformly in this range
azimuth_deg: [-30.0, 30.0] # about the world's up axis (-y); 0: the camera on the -z side, looking along +z
elevation_deg: [0.0, 30.0] # above the look-at point's horizontal plane
poses_file: frames.csv     # sampler poses only: a frames.csv (relative to this file), view i takes row i
```

``orbit`` spaces the azimuths evenly over the range (the views of a turntable), ``hemisphere`` draws directions
uniformly over the spherical zone the ranges bound (uniform in azimuth and in sin(elevation)). Every draw comes from
a generator seeded by (seed, scene key, view index) alone, so a view's pose and noise seed do not depend on which
worker renders it, in what order, or how many views other scenes have.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dds_model.base.errors import ConfigError
from dds_model.base.yaml_reader import read_yaml
from dds_model.config import MAX_EXTENT_M, Fields

SAMPLERS = ("orbit", "hemisphere", "poses")
WORLD_DOWN = np.array([0.0, 1.0, 0.0])  # scene files have the optical frame's y (down) as the world's down
MAX_ELEVATION_DEG = 89.0  # a camera looking straight down has no defined roll (look_at)
SEED_MASK = 2**63 - 1  # torch generators take seeds below 2**64; keep them non-negative int64


@dataclass(frozen=True)
class ViewsConfig:
    """The viewpoint sampler of a dataset (see the module's doc for the file)."""

    sampler: str = "hemisphere"  # orbit | hemisphere | poses
    look_at_m: tuple[float, float, float] = (0.0, 0.0, 1.5)  # world frame, metres
    distance_m: tuple[float, float] = (1.0, 2.0)  # metres, > 0, lo <= hi
    azimuth_deg: tuple[float, float] = (-30.0, 30.0)  # degrees, lo <= hi, span <= 360
    elevation_deg: tuple[float, float] = (0.0, 30.0)  # degrees in -89..89, lo <= hi
    poses_file: str | None = None  # absolute path of a frames.csv (sampler poses)

    def to_dict(self) -> dict:
        """The plain mapping a manifest records (and compares on a rerun)."""
        return {"sampler": self.sampler, "look_at_m": list(self.look_at_m), "distance_m": list(self.distance_m),
                "azimuth_deg": list(self.azimuth_deg), "elevation_deg": list(self.elevation_deg),
                "poses_file": self.poses_file}  # fmt: skip


def _range(f: Fields, key: str, default, lo: float, hi: float) -> tuple[float, float]:
    a, b = f.vector(key, 2, default, bound=MAX_EXTENT_M)
    if not (lo <= a <= b <= hi):
        raise f.error(key, f"expected [lo, hi] with {lo:g} <= lo <= hi <= {hi:g}, got [{a:g}, {b:g}]")
    return a, b


def parse_views(data, source: str | Path, base_dir: Path | None = None) -> ViewsConfig:
    """Validate a views mapping (unknown keys rejected by name).

    Raises:
        ConfigError: naming ``source`` and the field.
    """
    d = ViewsConfig()
    f = Fields(data, source, "")
    sampler = f.string("sampler", d.sampler, choices=SAMPLERS)
    if sampler == "poses":
        rel = Path(f.string("poses_file"))
        path = rel if rel.is_absolute() else (base_dir or Path(source).parent) / rel
        if not path.is_file():
            raise f.error("poses_file", f"file not found: {path}")
        f.done()
        return ViewsConfig(sampler=sampler, poses_file=str(path.resolve()))
    cfg = ViewsConfig(
        sampler=sampler,
        look_at_m=f.vector("look_at_m", 3, d.look_at_m, bound=MAX_EXTENT_M),
        distance_m=_range(f, "distance_m", d.distance_m, 1e-3, MAX_EXTENT_M),
        azimuth_deg=_range(f, "azimuth_deg", d.azimuth_deg, -360.0, 360.0),
        elevation_deg=_range(f, "elevation_deg", d.elevation_deg, -MAX_ELEVATION_DEG, MAX_ELEVATION_DEG),
    )
    if cfg.azimuth_deg[1] - cfg.azimuth_deg[0] > 360.0:
        raise f.error("azimuth_deg", f"spans more than 360 degrees: {list(cfg.azimuth_deg)}")
    f.done()
    return cfg


def load_views(path: str | Path | None) -> ViewsConfig:
    """The views file at ``path``, or the defaults when None. Raises ConfigError naming the file and field."""
    if path is None:
        return ViewsConfig()
    path = Path(path)
    return parse_views(read_yaml(path), path, path.parent)


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(3, 3) optical-to-world rotation of a camera at ``eye`` looking at ``target``, its y axis towards world down."""
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    x = np.cross(WORLD_DOWN, z)
    x /= np.linalg.norm(x)  # elevation is bounded by MAX_ELEVATION_DEG, so x is never 0
    return np.stack([x, np.cross(z, x), z], axis=1)


def key_number(scene_key: str) -> int:
    """A stable 64-bit number for a scene key (Python's hash() changes from process to process)."""
    return int.from_bytes(hashlib.sha256(scene_key.encode()).digest()[:8], "big")


@dataclass(frozen=True)
class Viewpoint:
    """One view's camera: optical frame to world, and the seed of its noise."""

    rotation: np.ndarray  # (3, 3)
    translation: np.ndarray  # (3,) metres
    noise_seed: int  # seeds the simulator's torch generator for this view alone


def view_rng(seed: int, scene_key: str, index: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), key_number(scene_key), int(index)]))


def sample_viewpoints(cfg: ViewsConfig, seed: int, scene_key: str, views: int) -> list[Viewpoint]:
    """The ``views`` viewpoints of one scene.

    Raises:
        ConfigError: sampler poses with fewer rows in its poses file than ``views``.
    """
    poses = None
    if cfg.sampler == "poses":
        from dds_model.data.io import read_frames_csv

        poses = [rec for _, rec in read_frames_csv(Path(cfg.poses_file))]
        if len(poses) < views:
            raise ConfigError(cfg.poses_file, "", f"has {len(poses)} poses; --views asks for {views}")
    out = []
    target = np.asarray(cfg.look_at_m, float)
    for i in range(views):
        rng = view_rng(seed, scene_key, i)
        noise_seed = int(rng.integers(0, SEED_MASK, dtype=np.int64))
        if poses is not None:
            out.append(Viewpoint(poses[i].rotation.copy(), poses[i].translation.copy(), noise_seed))
            continue
        a0, a1 = cfg.azimuth_deg
        if cfg.sampler == "orbit":
            full = a1 - a0 >= 360.0  # a closed circle: the last view must not repeat the first
            azimuth = a0 + (a1 - a0) * (i / views if full else (i / (views - 1) if views > 1 else 0.5))
        else:
            azimuth = rng.uniform(a0, a1)
        e0, e1 = np.sin(np.radians(cfg.elevation_deg))
        elevation = math.degrees(math.asin(rng.uniform(e0, e1)))
        distance = rng.uniform(*cfg.distance_m)
        az, el = math.radians(azimuth), math.radians(elevation)
        direction = np.array([math.cos(el) * math.sin(az), -math.sin(el), -math.cos(el) * math.cos(az)])
        eye = target + distance * direction
        out.append(Viewpoint(look_at(eye, target), eye, noise_seed))
    return out
