"""The emitter's dot pattern: a generator with Kinect-like statistics and a loader for any pattern image.

A pattern is a (He, We) float tensor in [0, 1], one pixel per spot cell in the emitter's own image plane. The emitter
projects it with focal length ``PatternConfig.focal_px`` (pattern pixels) about its centre; ``capture`` looks it up
bilinearly (gamma_e of eq. 3 as a continuous function).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch
from torch import nn

from dds_model.base.errors import ConfigError
from dds_model.config import PatternConfig


def generate_pattern(
    width: int = 633, height: int = 495, tiles=(3, 3), fill: float = 0.11, seed: int = 0, min_gap: int = 0
) -> torch.Tensor:
    """A binary pseudo-random spot pattern with the real Kinect V1's statistics.

    The real projector repeats one tile of pseudo-random spots 3 x 3 times (211 x 165 spots per tile, about 11 % lit).
    Spots are drawn without replacement inside one tile, so the fill is exact to one spot, then the tile is repeated.
    With ``min_gap`` g > 0 no two spots are closer than g + 1 cells in either direction (random sequential addition
    in the tile, wrapping round so the repeated tiles keep it too): the real pattern has g = 1 (no two of its 34,749
    spots touch, not even diagonally), which spreads the spots evenly (its 7 x 7 windows hold 5.4 +- 1.1 spots; a
    pattern without the gap 5.4 +- 2.2, with g = 1 5.4 +- 1.4).

    Args:
        width, height: pattern size in spot cells (the real one is 633 x 495).
        tiles: (rows, cols) of identical tiles.
        fill: share of lit cells, in (0, 1].
        seed: generator seed (the same seed gives the same pattern).
        min_gap: dark cells kept between any two spots.
    Returns:
        (height, width) float32 tensor of 0 and 1.
    Raises:
        ConfigError: if ``fill`` cannot be reached with ``min_gap`` (field ``pattern.fill``).
    """
    rows, cols = int(tiles[0]), int(tiles[1])
    th, tw = -(-height // rows), -(-width // cols)
    rng = np.random.default_rng(seed)
    target = max(1, int(round(fill * th * tw)))
    if min_gap == 0:
        tile = np.zeros(th * tw, dtype=np.float32)
        tile[rng.choice(th * tw, size=target, replace=False)] = 1.0
        tile = tile.reshape(th, tw)
    else:
        tile = np.zeros((th, tw), dtype=np.float32)
        blocked = np.zeros((th, tw), dtype=bool)
        offsets = np.arange(-min_gap, min_gap + 1)
        count = 0
        for idx in rng.permutation(th * tw):
            y, x = divmod(int(idx), tw)
            if blocked[y, x]:
                continue
            tile[y, x] = 1.0
            blocked[np.ix_((y + offsets) % th, (x + offsets) % tw)] = True
            count += 1
            if count == target:
                break
        if count < target:
            raise ConfigError(
                "pattern",
                "pattern.fill",
                f"{fill} is more than min_gap_cells {min_gap} leaves room for ({count / (th * tw):.3f})",
            )
    full = np.tile(tile, (rows, cols))[:height, :width]
    return torch.from_numpy(np.ascontiguousarray(full))


def load_pattern_image(path: str | Path) -> torch.Tensor:
    """Read a pattern image (any 8- or 16-bit grey or colour image cv2 reads) as a (H, W) float32 tensor in [0, 1].

    Raises:
        ConfigError: if the file is missing or not an image.
    """
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ConfigError(path, "pattern.path", "not a readable image")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    scale = 65535.0 if img.dtype == np.uint16 else 255.0 if img.dtype == np.uint8 else max(float(img.max()), 1e-12)
    return torch.from_numpy(img.astype(np.float32) / scale)


def make_pattern(cfg: PatternConfig) -> torch.Tensor:
    """The pattern a PatternConfig describes: generated or loaded."""
    if cfg.source == "image":
        return load_pattern_image(cfg.path)
    return generate_pattern(cfg.width_px, cfg.height_px, cfg.tiles, cfg.fill, cfg.seed, cfg.min_gap_cells)


class Pattern(nn.Module):
    """Holds the pattern gamma_e as a learnable parameter (H_e, W_e) and the emitter's focal length."""

    def __init__(self, cfg: PatternConfig):
        super().__init__()
        self.image = nn.Parameter(make_pattern(cfg))
        self.focal_px = float(cfg.focal_px)

    def forward(self) -> torch.Tensor:
        return self.image
