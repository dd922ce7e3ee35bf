"""A torch Dataset over the shards of ``dds render-dataset`` (usable with torch's DataLoader, any worker count).

Each item is a dict of tensors::

    depth     (1, H, W) float32 metres, NaN invalid (the simulated scan)
    gt_depth  (1, H, W) float32 metres, NaN where no surface (noise-free)
    ir        (1, H, W) float32 IR intensity
    instance  (H, W) int64: 1 + object index in the view's scene, 0 = no hit
    label     (H, W) int64: class id (the manifest's ``classes``), 0 = background
    pose      (4, 4) float32 camera optical frame to world
    K         (3, 3) float32 intrinsics
    view_id   str
    rendered with the colour camera on (``--color``):
    rgb               (3, H_c, W_c) uint8 RGB
    depth_registered  (1, H_c, W_c) float32 metres, NaN where no depth lands
    K_color           (3, 3) float32 the colour camera's intrinsics

Members are read by offset from each shard (indexed once), so no open file is shared between DataLoader workers.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from dds_model.base.conventions import IR_PNG_SCALE, depth_mm_u16_to_m
from dds_model.base.errors import ConfigError
from dds_model.dataset.shards import decode_png_rgb, decode_png_u16, read_manifest, sha256_file, tar_index


class ShardDataset(Dataset):
    """The views of a dataset folder, in the manifest's order.

    Args:
        root: the dataset folder (with manifest.json).
        verify: check every shard's sha256 against the manifest first (a corrupt shard raises).
    Raises:
        ConfigError: no manifest, an incomplete dataset, a missing or corrupt shard.
    """

    def __init__(self, root: str | Path, verify: bool = True):
        self.root = Path(root)
        manifest = read_manifest(self.root)
        if manifest is None:
            raise ConfigError(self.root, "", "no manifest.json: not a dds render-dataset folder")
        if not manifest.get("complete"):
            raise ConfigError(self.root / "manifest.json", "complete", "the dataset is not finished; run the same "
                              "dds render-dataset command again")  # fmt: skip
        self.classes = list(manifest["classes"])
        self.items: list[tuple[Path, str, dict]] = []
        for shard in manifest["shards"]:
            path = self.root / shard["file"]
            if not path.is_file():
                raise ConfigError(path, "", "shard missing")
            if verify and sha256_file(path) != shard["sha256"]:
                raise ConfigError(path, "sha256", "does not match the manifest (a corrupt shard)")
            index = tar_index(path)
            for v in shard["views"]:
                self.items.append((path, v["view_id"], index))

    def __len__(self) -> int:
        return len(self.items)

    def _member(self, path: Path, index: dict, name: str) -> bytes:
        if name not in index:
            raise ConfigError(path, name, "member missing from the shard")
        offset, size = index[name]
        with open(path, "rb") as fh:
            fh.seek(offset)
            return fh.read(size)

    def __getitem__(self, i: int) -> dict:
        path, key, index = self.items[i]
        img = {n: decode_png_u16(self._member(path, index, f"{key}.{n}.png"), f"{path}:{key}.{n}.png")
               for n in ("depth", "gt_depth", "ir", "instance", "class")}  # fmt: skip
        meta = json.loads(self._member(path, index, f"{key}.json"))
        color = {}
        if f"{key}.rgb.png" in index:  # rendered with the colour camera on
            rgb = decode_png_rgb(self._member(path, index, f"{key}.rgb.png"), f"{path}:{key}.rgb.png")
            reg = decode_png_u16(self._member(path, index, f"{key}.depth_registered.png"),
                                 f"{path}:{key}.depth_registered.png")  # fmt: skip
            color = {"rgb": torch.from_numpy(rgb).permute(2, 0, 1).contiguous(),
                     "depth_registered": torch.from_numpy(depth_mm_u16_to_m(reg))[None],
                     "K_color": torch.tensor(meta["color"]["k"], dtype=torch.float32).reshape(3, 3)}  # fmt: skip
        pose = np.eye(4, dtype=np.float32)
        pose[:3, :3] = np.asarray(meta["pose"]["rotation"], dtype=np.float32)
        pose[:3, 3] = np.asarray(meta["pose"]["translation_m"], dtype=np.float32)

        def metres(mm: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(depth_mm_u16_to_m(mm))[None]

        return {
            "depth": metres(img["depth"]),
            "gt_depth": metres(img["gt_depth"]),
            "ir": torch.from_numpy(img["ir"].astype(np.float32) / IR_PNG_SCALE)[None],
            "instance": torch.from_numpy(img["instance"].astype(np.int64)),
            "label": torch.from_numpy(img["class"].astype(np.int64)),
            "pose": torch.from_numpy(pose),
            "K": torch.tensor(meta["intrinsics"]["k"], dtype=torch.float32).reshape(3, 3),
            "view_id": key,
            **color,
        }
