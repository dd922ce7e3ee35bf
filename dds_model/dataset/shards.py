"""Dataset shards and the manifest: the on-disk layout of ``dds render-dataset``.

```
DIR/manifest.json                 sensor hash, model hash, seed, the plan, and per shard its file, sha256 and views
DIR/shards/<scene>-<NNNNN>.tar    WebDataset-style tar: per view KEY = <scene>/<view index, 6 digits>
    KEY.depth.png     uint16 mm, 0 = invalid (the simulated scan)
    KEY.gt_depth.png  uint16 mm, noise-free depth, 0 where no surface
    KEY.ir.png        uint16 round(I * IR_PNG_SCALE), the IR image (as a capture folder's ir/)
    KEY.instance.png  uint16: 1 + index of the scene object the pixel's ray hits first, 0 where it hits nothing
    KEY.class.png     uint16: index into the manifest's ``classes`` (0 = background: no hit)
    KEY.json          view_id, pose (optical frame to world), intrinsics (ROS CameraInfo k), names of the ids
    with the colour camera on (--color):
    KEY.rgb.png       8-bit RGB, the colour camera's image (its calibration in KEY.json's "color")
    KEY.depth_registered.png  uint16 mm, the depth registered to the colour camera, 0 = no depth
```

Tar members are written in a fixed order with fixed metadata (mtime 0, uid 0, mode 0644), so a shard's bytes depend on
its views alone: the same view renders the same shard whatever the worker count, and a rerun's shard hashes the same.
"""

from __future__ import annotations

import hashlib
import io
import json
import tarfile
from pathlib import Path

import cv2
import numpy as np

from dds_model.base.atomic import atomic_write
from dds_model.base.errors import ConfigError

MANIFEST = "manifest.json"
SHARDS = "shards"
FORMAT = "dds-dataset/1"
# What a dataset folder holds: anything else in --out means it is not ours to write into.
DATASET_ENTRIES = (MANIFEST, SHARDS)
IMAGE_MEMBERS = ("depth", "gt_depth", "ir", "instance", "class")  # each KEY.<name>.png, uint16
TAR_NAME_MAX = 100  # ustar's limit on a member name


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def encode_png_u16(image: np.ndarray) -> bytes:
    """PNG bytes of a (H, W) uint16 image (cv2's encoder is deterministic: same pixels, same bytes)."""
    if image.dtype != np.uint16 or image.ndim != 2:
        raise ValueError(f"expected a (H, W) uint16 image, got {image.dtype} {image.shape}")
    ok, png = cv2.imencode(".png", image)
    if not ok:
        raise OSError("could not encode a PNG")
    return png.tobytes()


def encode_png_rgb(image: np.ndarray) -> bytes:
    """PNG bytes of an (H, W, 3) uint8 RGB image (stored as PNG's RGB; cv2 takes BGR)."""
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"expected an (H, W, 3) uint8 image, got {image.dtype} {image.shape}")
    ok, png = cv2.imencode(".png", np.ascontiguousarray(image[:, :, ::-1]))
    if not ok:
        raise OSError("could not encode PNG")
    return png.tobytes()


def decode_png_rgb(data: bytes, where: str) -> np.ndarray:
    """(H, W, 3) uint8 RGB from PNG bytes; ConfigError naming ``where`` when they are not an 8-bit colour PNG."""
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None or image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ConfigError(where, "", "not an 8-bit RGB PNG")
    return np.ascontiguousarray(image[:, :, ::-1])


def decode_png_u16(data: bytes, where: str) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None or img.dtype != np.uint16 or img.ndim != 2:
        raise ConfigError(where, "", "not a single-channel uint16 PNG")
    return img


def tar_bytes(members: list[tuple[str, bytes]]) -> bytes:
    """A tar of ``(name, bytes)`` members in the given order, with fixed metadata (reproducible bytes)."""
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w", format=tarfile.USTAR_FORMAT) as tar:
        for name, data in members:
            if len(name) > TAR_NAME_MAX:
                raise ValueError(f"tar member name longer than {TAR_NAME_MAX} characters: {name}")
            info = tarfile.TarInfo(name)
            info.size, info.mtime, info.mode, info.uid, info.gid = len(data), 0, 0o644, 0, 0
            info.uname = info.gname = ""
            tar.addfile(info, io.BytesIO(data))
    return buf.getvalue()


def write_shard(path: Path, data: bytes) -> str:
    """Write a shard atomically (temporary name, then rename). Returns its sha256."""
    atomic_write(path, lambda tmp: tmp.write_bytes(data))
    return sha256_bytes(data)


def tar_index(path: Path) -> dict[str, tuple[int, int]]:
    """Member name -> (data offset, size) of a shard, for reads by seek (no tarfile object kept open)."""
    with tarfile.open(path, mode="r:") as tar:
        return {m.name: (m.offset_data, m.size) for m in tar.getmembers() if m.isfile()}


def read_manifest(out: Path) -> dict | None:
    """The manifest of a dataset folder, or None when there is none.

    Raises:
        ConfigError: naming the manifest when it is not a DDS dataset manifest.
    """
    path = Path(out) / MANIFEST
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (ValueError, UnicodeError) as exc:
        raise ConfigError(path, "", f"not a JSON manifest ({exc}); give a new --out") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT or not isinstance(data.get("shards"), list):
        raise ConfigError(path, "format", f"not a {FORMAT} manifest; give a new --out")
    return data


def write_manifest(out: Path, manifest: dict) -> None:
    """Write the manifest atomically (a crash leaves the previous one whole)."""
    text = json.dumps(manifest, indent=1, sort_keys=True) + "\n"
    atomic_write(Path(out) / MANIFEST, lambda tmp: tmp.write_text(text, encoding="utf-8"))
