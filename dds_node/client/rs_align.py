"""pyrealsense2's ``rs.align`` for the virtual camera, through the projection path (``rs_geometry``).

librealsense's own align splats each depth pixel over the footprint of its reprojected corners, truncating float
coordinates: with this camera's identical depth and IR intrinsics (principal point at (W - 1) / 2), float32 rounding
drops whole rows and columns (measured with pyrealsense2 2.59.1 on a 16 x 12 constant depth: row 2 and column 4
come out 0). Here each depth pixel's centre is deprojected with its depth, moved by the streams' extrinsics, projected
and rounded to the nearest pixel (nearest depth wins), so the identity mapping of this camera is exact and any other
calibration still goes through the same maths: ``align(rs.stream.color)`` moves the depth by the colour camera's
extrinsics (from the node's /tf_static) into the colour camera's pixels, the node's ``depth_registered`` image to
within a pixel's rounding (the node splats each depth pixel over its footprint, this projects its centre).
"""

from __future__ import annotations

import numpy as np

from dds_node.client.frames import DEPTH_SCALE_M, composite_frame, depth_frame, frame, video_frame, video_stream_profile
from dds_node.client.rs_geometry import deproject, project, transform
from dds_node.client.rs_types import Options, check_enum, stream


def _pixels(intr, x, y, z):
    """Nearest target pixels (row, col) of points, and which of them land inside the target image."""
    with np.errstate(divide="ignore", invalid="ignore"):  # z = 0 (invalid depth) projects nowhere
        u, v = project(intr, x, y, z)
    u, v = np.where(np.isfinite(u), u, -1.0), np.where(np.isfinite(v), v, -1.0)
    col, row = np.rint(u).astype(np.int64), np.rint(v).astype(np.int64)
    inside = (z > 0) & (col >= 0) & (col < intr.width) & (row >= 0) & (row < intr.height)
    return row, col, inside


def depth_to_other(depth_mm: np.ndarray, depth_intr, other_intr, extrin) -> np.ndarray:
    """The depth (H', W') uint16 mm seen from the other stream's pixels (0 where nothing lands; nearest wins)."""
    v, u = np.indices(depth_mm.shape, dtype=np.float64)
    z = depth_mm.astype(np.float64) * DEPTH_SCALE_M
    x, y, z = transform(extrin, *deproject(depth_intr, u, v, z))
    row, col, inside = _pixels(other_intr, x, y, z)
    inside &= depth_mm > 0
    out = np.full(other_intr.height * other_intr.width, np.inf)
    np.minimum.at(out, row[inside] * other_intr.width + col[inside], z[inside])
    out = np.where(np.isfinite(out), np.rint(out / DEPTH_SCALE_M), 0.0)
    return out.reshape(other_intr.height, other_intr.width).astype(np.uint16)


def other_to_depth(other: np.ndarray, depth_mm: np.ndarray, depth_intr, other_intr, extrin) -> np.ndarray:
    """The other stream's pixels sampled at each depth pixel (nearest), 0 where the depth is invalid."""
    v, u = np.indices(depth_mm.shape, dtype=np.float64)
    z = depth_mm.astype(np.float64) * DEPTH_SCALE_M
    x, y, z = transform(extrin, *deproject(depth_intr, u, v, z))
    row, col, inside = _pixels(other_intr, x, y, z)
    inside &= depth_mm > 0
    out = np.zeros(depth_mm.shape + other.shape[2:], dtype=other.dtype)
    out[inside] = other[row[inside], col[inside]]
    return out


class align(Options):  # noqa: N801 - pyrealsense2's spelling
    """``align(rs.stream.depth)`` maps the other frames of a frameset into the depth's pixels;
    ``align(rs.stream.infrared)`` or ``align(rs.stream.color)`` maps the depth into the IR's or the colour's.
    ``process(frameset)`` gives a frameset."""

    def __init__(self, align_to: stream):
        self.align_to = check_enum(align_to, stream, "align_to")
        if self.align_to not in (stream.depth, stream.infrared, stream.color):
            raise RuntimeError(f"align_to must be depth, infrared or color, got {self.align_to.name}")
        self._options = {}

    def process(self, frames: frame) -> composite_frame:
        if not isinstance(frames, frame):
            raise TypeError(f"align.process(): expected a frameset, got {type(frames).__name__}")
        fs = frames.as_frameset()
        depth = fs.get_depth_frame() if fs else frame()
        if not depth:
            raise RuntimeError("align needs a frameset with a depth frame")
        dp = depth.get_profile()
        out = []
        if self.align_to is stream.depth:
            for f in fs:
                if f is depth:
                    out.append(f)
                    continue
                p = f.get_profile()
                data = other_to_depth(f.get_data(), depth.get_data(), dp.get_intrinsics(), p.get_intrinsics(),
                                      dp.get_extrinsics_to(p))  # fmt: skip
                prof = video_stream_profile(p.stream_type(), p.format(), p.fps(), dp.get_intrinsics(),
                                            p.stream_index(), p.unique_id(), f.camera_info, frame_id=dp.frame_id,
                                            tree=dp._tree)  # fmt: skip
                out.append(video_frame(data, f._info, prof, f.camera_info, None, f._metadata))
        else:
            target = fs.first_or_default(self.align_to)
            if not target:
                raise RuntimeError(f"align needs a {self.align_to.name} frame in the frameset")
            tp = target.get_profile()
            data = depth_to_other(depth.get_data(), dp.get_intrinsics(), tp.get_intrinsics(), dp.get_extrinsics_to(tp))
            # The aligned depth is in the target's pixels and optical frame, with its calibration.
            prof = video_stream_profile(stream.depth, dp.format(), dp.fps(), tp.get_intrinsics(), dp.stream_index(),
                                        dp.unique_id(), target.camera_info, frame_id=tp.frame_id,
                                        tree=tp._tree)  # fmt: skip
            out = [depth_frame(data, depth._info, prof, target.camera_info, None, depth._metadata)]
            out += [f for f in fs if f is not depth]
        return composite_frame(out, fs.dropped_before)
