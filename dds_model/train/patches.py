"""Depth patches as a discriminator sees them: ``dds realism``'s two-sample score (``studies.realism``) and the
unpaired fit (``train.unpaired``) read sets of depth frames, cut patches and normalise them alike, here.

Each patch is normalised to the sensor's traits, not the scene's content (``normalise``; ``studies.realism``'s module
doc says why each step): inverse depth, minus its least-squares plane over the valid pixels, times PATCH_SCALE and
clipped to +-PATCH_CLIP, with the holes as a second channel. ``PatchClassifier`` tells real (1) from simulated (0).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn

from dds_model.base.conventions import MM_PER_M
from dds_model.base.errors import ConfigError
from dds_model.data.io import png_size, read_png_u16

PATCH_PX = 32
MAX_FRAMES = 200  # frames read per set at most (evenly spaced over a larger set): memory stays under ~0.5 GB at VGA
MIN_VALID_SHARE = 0.25  # a patch with less depth than this is left out (a wall beyond range, the sky)
PATCH_SCALE = 100.0  # 1/m of inverse depth -> the classifier's units: 0.01 / m (a Kinect's ~0.4 px at f b = 43 px m)
PATCH_CLIP = 3.0


def depth_files(folder: str | Path, field: str, source: str) -> list[Path]:
    """The depth PNGs of ``folder`` (or of its ``depth/``, a capture folder), sorted; all of one size.

    Raises:
        ConfigError: naming ``source`` (the command) and ``field`` when there are none, or a frame's size differs
            from the first's.
    """
    root = Path(folder)
    if not root.is_dir():
        raise ConfigError(source, field, f"not a folder: {root}")
    where = root / "depth" if (root / "depth").is_dir() else root
    files = sorted(where.glob("*.png"))
    if not files:
        raise ConfigError(source, field, f"no depth PNGs in {where} (*.png, or depth/*.png of a capture folder)")
    first = png_size(files[0])
    for f in files[1:]:
        size = png_size(f)
        if size != first:
            got = "not a PNG" if size is None else f"{size[0]} x {size[1]}"
            want = "a PNG" if first is None else f"{first[0]} x {first[1]} as {files[0].name}"
            raise ConfigError(f, "size", f"is {got}, expected {want} (one size per set)")
    return files


def read_set(folder: str | Path, field: str, source: str) -> np.ndarray:
    """(N, H, W) float64 depth in m (0 = no depth) of a set's frames (``depth_files``; at most MAX_FRAMES of them,
    evenly spaced)."""
    files = depth_files(folder, field, source)
    files = [files[i] for i in np.unique(np.linspace(0, len(files) - 1, min(len(files), MAX_FRAMES)).astype(int))]
    frames = [read_png_u16(f, Path(folder), field).astype(np.float64) / MM_PER_M for f in files]
    depth = np.stack(frames)
    if depth.shape[1] < PATCH_PX or depth.shape[2] < 2 * PATCH_PX:
        raise ConfigError(source, field, f"frames of {depth.shape[2]} x {depth.shape[1]} px are smaller than "
                                             f"two {PATCH_PX} px patches side by side")  # fmt: skip
    return depth


def normalise(patch: np.ndarray) -> np.ndarray:
    """(2, P, P) float32 of a (P, P) depth patch (m, 0 = none): the plane-removed, scaled and clipped inverse depth
    (0 at holes) and the holes (see the module doc)."""
    valid = patch > 0
    resid = plane_residual(np.where(valid, 1.0 / np.where(valid, patch, 1.0), 0.0), valid)
    return np.stack([np.clip(resid * PATCH_SCALE, -PATCH_CLIP, PATCH_CLIP), (~valid).astype(np.float64)]).astype(
        np.float32
    )


class PatchClassifier(nn.Module):
    """Real (1) or simulated (0) from a (2, P, P) normalised patch: three 3 x 3 convolutions, global mean, a logit."""

    def __init__(self):
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(2, 8, 3, padding=1), nn.ReLU(),
            nn.Conv2d(8, 16, 3, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(16, 16, 3, stride=2, padding=1), nn.ReLU(),
        )  # fmt: skip
        self.head = nn.Linear(16, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.net(x).mean(dim=(-2, -1)))[:, 0]


def plane_residual(x: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(P, P) ``x`` minus its least-squares plane in the pixel coordinates over ``valid``; 0 elsewhere."""
    v, u = np.nonzero(valid)
    a = np.column_stack([u, v, np.ones_like(u)]).astype(np.float64)
    coef, *_ = np.linalg.lstsq(a, x[v, u], rcond=None)
    out = np.zeros(x.shape)
    out[v, u] = x[v, u] - a @ coef
    return out


def plane_residuals(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """(K, P, P) ``x`` minus its least-squares plane in the pixel coordinates, weighted by ``w`` (0 or 1), times w:
    ``plane_residual`` for a batch, differentiable in x."""
    k, p, _ = x.shape
    v, u = torch.meshgrid(torch.arange(p, dtype=x.dtype), torch.arange(p, dtype=x.dtype), indexing="ij")
    a = torch.stack([u.reshape(-1), v.reshape(-1), torch.ones(p * p, dtype=x.dtype)], dim=1)  # (P^2, 3)
    wf, xf = w.reshape(k, -1), x.reshape(k, -1)
    ata = torch.einsum("nc,kn,nd->kcd", a, wf, a) + 1e-9 * torch.eye(3, dtype=x.dtype)
    atx = torch.einsum("nc,kn->kc", a, wf * xf)
    coef = torch.linalg.solve(ata, atx)
    return ((xf - coef @ a.T) * wf).reshape(k, p, p)


def normalised_patches(depth: torch.Tensor, valid: torch.Tensor, p: torch.Tensor, ys, xs) -> torch.Tensor:
    """(K, 2, P, P) patches with top-left corners (ys, xs), normalised as ``normalise`` does but in torch (so a
    gradient passes): the plane-removed, scaled, clipped inverse depth and the holes 1 - p.

    Args:
        depth: (H, W) metres, 0 where invalid; valid: (H, W) bool; p: (H, W) the validity whose 1 - p is the hole
            channel (``valid`` itself for real frames, straight-through for simulated ones).
        ys, xs: (K,) int64 corners.
    """
    dy = torch.arange(PATCH_PX)
    rows = (torch.as_tensor(ys)[:, None] + dy)[:, :, None]
    cols = (torch.as_tensor(xs)[:, None] + dy)[:, None, :]
    z, v, q = depth[rows, cols], valid[rows, cols], p[rows, cols]
    w = v.to(depth.dtype)
    inv = torch.where(v, 1.0 / torch.where(v, z, torch.ones_like(z)), torch.zeros_like(z))
    resid = torch.clamp(plane_residuals(inv, w) * PATCH_SCALE, -PATCH_CLIP, PATCH_CLIP)
    return torch.stack([resid, 1.0 - q], dim=1).to(torch.float32)
