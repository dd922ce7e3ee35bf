"""Frames from the node into librealsense and back: the processing blocks (``dds_node.client.rs_filters``) run
librealsense's own filters, align and point cloud on the virtual camera's frames.

librealsense 2.59's ``software_device.add_to(context)`` leaves the device out of ``context.query_devices()`` (the
context keeps a weak reference to a device-info nothing else holds), so ``rs.pipeline(ctx)`` cannot open it. A
software sensor opened and started on its own works: each frame is injected into one (per intrinsics, with
librealsense's depth units and a stereo baseline), taken back from its queue as a real ``rs2::frame`` with a real
profile, and handed to the blocks. Their outputs come back as this package's frames (data copied); a disparity
frame keeps its librealsense frame, since a software sensor cannot make one.
"""

from __future__ import annotations

import threading

import numpy as np

from dds_node.client.frames import (
    DEPTH_SCALE_M,
    composite_frame,
    depth_frame,
    disparity_frame,
    frame,
    points,
    video_frame,
    video_stream_profile,
)
from dds_node.client.rs_types import (
    BYTES_PER_PIXEL,
    STEREO_BASELINE_MM,
    distortion,
    format,
    intrinsics,
    pyrealsense2,
    stream,
)

INJECT_TIMEOUT_MS = 1000  # a software sensor hands an injected frame back at once; this only bounds a failure
QUEUE_CAPACITY = 4
# The streams a bridge camera offers: (stream, index, format). Index 1 for infrared, as a D400's left imager.
STREAMS = ((stream.depth, 0, format.z16), (stream.infrared, 1, format.y8), (stream.infrared, 1, format.y16))
_lock = threading.Lock()
_cameras: dict[tuple, _Camera] = {}


def rs_intrinsics(intr: intrinsics):
    rs2 = pyrealsense2()
    out = rs2.intrinsics()
    out.width, out.height, out.ppx, out.ppy, out.fx, out.fy = (intr.width, intr.height, intr.ppx, intr.ppy, intr.fx,
                                                               intr.fy)  # fmt: skip
    out.model = getattr(rs2.distortion, intr.model.name)
    out.coeffs = [float(c) for c in intr.coeffs]
    return out


def from_rs_intrinsics(intr) -> intrinsics:
    return intrinsics(intr.width, intr.height, intr.ppx, intr.ppy, intr.fx, intr.fy, distortion[intr.model.name],
                      [float(c) for c in intr.coeffs])  # fmt: skip


class _Camera:
    """A librealsense software sensor with one intrinsics, started into a frame queue."""

    def __init__(self, intr: intrinsics, fps: int):
        rs2 = pyrealsense2()
        self._rs2 = rs2
        self._device = rs2.software_device()
        self._sensor = self._device.add_sensor("Stereo Module")
        self._profiles = {}
        identity = rs2.extrinsics()
        identity.rotation, identity.translation = [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], [0.0, 0.0, 0.0]
        for uid, (s, index, fmt) in enumerate(STREAMS):
            vs = rs2.video_stream()
            vs.type, vs.index, vs.uid = getattr(rs2.stream, s.name), index, uid
            vs.width, vs.height, vs.fps = intr.width, intr.height, max(int(fps), 1)
            vs.bpp, vs.fmt, vs.intrinsics = BYTES_PER_PIXEL[fmt], getattr(rs2.format, fmt.name), rs_intrinsics(intr)
            self._profiles[(s, fmt)] = self._sensor.add_video_stream(vs)
        # One optical frame for all streams: align and map_to use these (identity) extrinsics.
        profiles = list(self._profiles.values())
        for a in profiles:
            for b in profiles:
                if a is not b:
                    a.register_extrinsics_to(b, identity)
        self._sensor.add_read_only_option(rs2.option.depth_units, DEPTH_SCALE_M)
        self._sensor.add_read_only_option(rs2.option.stereo_baseline, STEREO_BASELINE_MM)
        self._queue = rs2.frame_queue(QUEUE_CAPACITY, keep_frames=True)
        self._sensor.open(profiles)
        self._sensor.start(self._queue)
        self._lock = threading.Lock()

    def inject(self, f: frame):
        p = f.get_profile()
        key = (p.stream_type(), p.format())
        if key not in self._profiles:
            raise RuntimeError(f"librealsense's blocks take depth z16 and infrared y8 / y16 frames, got "
                               f"{p.stream_type().name} {p.format().name}")  # fmt: skip
        data = np.ascontiguousarray(f.get_data())
        sw = self._rs2.software_video_frame()
        sw.pixels, sw.stride, sw.bpp = data, data.shape[1] * data.itemsize, data.itemsize
        sw.timestamp, sw.frame_number = f.get_timestamp(), f.get_frame_number()
        sw.domain = self._rs2.timestamp_domain.system_time
        sw.profile = self._profiles[key].as_video_stream_profile()
        with self._lock:
            self._sensor.on_video_frame(sw)
            return self._queue.wait_for_frame(INJECT_TIMEOUT_MS)


def _camera(p: video_stream_profile) -> _Camera:
    i = p.get_intrinsics()
    key = (i.width, i.height, i.ppx, i.ppy, i.fx, i.fy, i.model, tuple(i.coeffs), p.fps())
    with _lock:
        if key not in _cameras:
            _cameras[key] = _Camera(i, p.fps())
        return _cameras[key]


def to_rs(f: frame):
    """The librealsense frame of ``f`` (its own when a block made it, else ``f`` injected into a software sensor)."""
    if not isinstance(f, frame):
        raise TypeError(f"expected a frame, got {type(f).__name__}")
    if not f:
        raise RuntimeError('null pointer passed for argument "frame"')
    if f._rs is not None:
        return f._rs
    if isinstance(f, composite_frame):
        return to_rs_frameset(list(f))
    return _camera(f.get_profile()).inject(f)


def to_rs_frameset(frames: list[frame]):
    """A librealsense frameset of ``frames`` (composed by a processing block, as librealsense's syncer does)."""
    rs2 = pyrealsense2()
    held = [to_rs(f) for f in frames]
    out = rs2.frame_queue(1, keep_frames=True)
    block = rs2.processing_block(lambda _f, src: src.frame_ready(src.allocate_composite_frame(held)))
    block.start(out)
    block.invoke(held[0])
    return out.wait_for_frame(INJECT_TIMEOUT_MS).as_frameset()


def _profile(rs_profile, like: frame) -> video_stream_profile:
    """A block's output profile, in the optical frame of the frame it came from (as librealsense's derived profiles
    keep their parent's extrinsics)."""
    vp = rs_profile.as_video_stream_profile()
    parent = like.get_profile() if like else None
    frame_id, tree = (None, None) if parent is None else (parent.frame_id, parent._tree)
    return video_stream_profile(stream[rs_profile.stream_type().name], format[rs_profile.format().name],
                                rs_profile.fps(), from_rs_intrinsics(vp.get_intrinsics()), rs_profile.stream_index(),
                                rs_profile.unique_id(), frame_id=frame_id, tree=tree)  # fmt: skip


def from_rs(rs_frame, like: frame) -> frame:
    """This package's frame of a librealsense block's output; stamp, frame number and metadata are ``like``'s."""
    info, md = like._info, like._metadata
    if rs_frame.is_frameset():
        fs = rs_frame.as_frameset()
        return composite_frame([from_rs(f, like) for f in fs], getattr(like, "dropped_before", 0))
    if rs_frame.is_points():
        pts = rs_frame.as_points()
        vertices = np.array(np.asanyarray(pts.get_vertices()).view(np.float32).reshape(-1, 3))
        tex = np.array(np.asanyarray(pts.get_texture_coordinates()).view(np.float32).reshape(-1, 2))
        depth = like if isinstance(like, depth_frame) else None
        shape = (depth.get_height(), depth.get_width()) if depth is not None else (1, vertices.shape[0])
        return points(vertices, tex, shape, info, _profile(rs_frame.get_profile(), like))
    profile = _profile(rs_frame.get_profile(), like)
    fmt = profile.format()
    raw = np.asanyarray(rs_frame.get_data())
    if fmt is format.disparity32:
        # librealsense's disparity frames cannot be injected again: keep this one for the next block.
        return disparity_frame(np.array(raw).view(np.float32), info, profile, like.camera_info, rs_frame, md)
    data = np.array(raw)
    cls = depth_frame if fmt is format.z16 else video_frame
    return cls(data, info, profile, like.camera_info, None, md)
