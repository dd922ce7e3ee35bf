"""What the client hands out, in pyrealsense2's shapes: stream profiles with intrinsics, frames, point clouds and
framesets. Plain holders of the data the Pipeline (``dds_node.client``) received or a processing block produced.

As in pyrealsense2, an absent frame is an empty frame that is falsy (``frames.get_infrared_frame(2)``), and every
accessor of an empty frame raises RuntimeError. ``get_data()`` gives a numpy array (pyrealsense2 gives a buffer that
``np.asanyarray`` turns into the same array).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from dds_model.base.conventions import MM_PER_M
from dds_node.client.rs_node import extrinsics_between
from dds_node.client.rs_types import (
    BYTES_PER_PIXEL,
    check_enum,
    distortion,
    extrinsics,
    format,
    frame_metadata_value,
    intrinsics,
    pyrealsense2,
    stream,
    timestamp_domain,
)
from dds_node.wire import SampleInfo

DEPTH_SCALE_M = 1.0 / MM_PER_M  # metres per depth unit (16UC1 millimetres)
NS_PER_MS = 1_000_000
NS_PER_US = 1_000
VERTEX = np.dtype([("f0", "<f4"), ("f1", "<f4"), ("f2", "<f4")])  # pyrealsense2's vertex buffer: (f, f, f)
TEXTURE_COORDINATE = np.dtype([("f0", "<f4"), ("f1", "<f4")])
# CameraInfo.distortion_model -> librealsense's model (realsense-ros publishes brown_conrady as plumb_bob).
CAMERA_INFO_MODELS = {"plumb_bob": distortion.brown_conrady, "": distortion.none, "none": distortion.none}


def _rate(fps: float) -> int | float:
    """A rate as pyrealsense2's ``fps()`` gives it: an int when whole, else the float (a node may run at 0.5 fps)."""
    return int(fps) if float(fps).is_integer() else float(fps)


def intrinsics_from_camera_info(info) -> intrinsics:
    """pyrealsense2 intrinsics of a sensor_msgs/CameraInfo (K, D; D padded to the five Brown-Conrady terms)."""
    model = info.distortion_model
    if model not in CAMERA_INFO_MODELS:
        raise RuntimeError(f"camera_info distortion_model {model!r} has no librealsense equivalent "
                           f"(allowed: {', '.join(repr(m) for m in CAMERA_INFO_MODELS)})")  # fmt: skip
    k = info.k
    coeffs = ([float(v) for v in info.d] + [0.0] * 5)[:5]
    return intrinsics(int(info.width), int(info.height), float(k[2]), float(k[5]), float(k[0]), float(k[4]),
                      CAMERA_INFO_MODELS[model], coeffs)  # fmt: skip


class video_stream_profile:  # noqa: N801 - pyrealsense2's spelling
    """One stream's profile: type, index, format, rate and intrinsics, and where its optical frame is.

    Args:
        fps: the rate the node runs at (its launch file's fps; 0 when a poses file's stamps set the pace): an int
            when whole, as pyrealsense2's, else the float.
        camera_info: the sensor_msgs/CameraInfo the intrinsics came from (None for a processing block's output).
        frame_id: the stream's optical frame (default: ``camera_info``'s); streams in one frame have identity
            extrinsics.
        tree: the node's /tf_static frames (``rs_node.frame_tree``), for the extrinsics between frames.
    """

    def __init__(self, stream_type: stream | video_stream_profile, fmt: format | None = None, fps: float = 0,
                 intrin: intrinsics | None = None, index: int = 0, unique_id: int = 0, camera_info=None, *,
                 frame_id: str | None = None, tree: dict | None = None):  # fmt: skip
        if isinstance(stream_type, video_stream_profile):  # pyrealsense2's cast: rs.video_stream_profile(profile)
            other = stream_type
            stream_type, fmt, fps, intrin = other._stream, other._format, other._fps, other._intrinsics
            index, unique_id, camera_info = other._index, other._uid, other.camera_info
            frame_id, tree = other.frame_id, other._tree
        if fmt is None or intrin is None:
            raise TypeError("video_stream_profile(): give a profile to cast, or stream, format, fps and intrinsics")
        self._stream, self._format, self._fps, self._intrinsics = stream_type, fmt, _rate(fps), intrin
        self._index, self._uid, self.camera_info = int(index), int(unique_id), camera_info
        if frame_id is None and camera_info is not None:
            frame_id = camera_info.header.frame_id
        self.frame_id, self._tree = frame_id, tree

    def stream_type(self) -> stream:
        return self._stream

    def stream_index(self) -> int:
        return self._index

    def stream_name(self) -> str:
        name = self._stream.name.capitalize()
        return f"{name} {self._index}" if self._stream is stream.infrared else name

    def unique_id(self) -> int:
        return self._uid

    def format(self) -> format:
        return self._format

    def fps(self) -> int | float:
        """The rate the node runs at (its launch file's fps, read from /diagnostics at start), as a device's profile
        reports its mode's rate; what it achieves is ``pipeline.get_achieved_fps()``."""
        return self._fps

    def width(self) -> int:
        return self._intrinsics.width

    def height(self) -> int:
        return self._intrinsics.height

    def bytes_per_pixel(self) -> int:
        return BYTES_PER_PIXEL[self._format]

    def is_default(self) -> bool:
        return True

    def is_video_stream_profile(self) -> bool:
        return True

    def as_video_stream_profile(self) -> video_stream_profile:
        return self

    def as_stream_profile(self) -> video_stream_profile:
        return self

    def get_intrinsics(self) -> intrinsics:
        i = self._intrinsics
        return intrinsics(i.width, i.height, i.ppx, i.ppy, i.fx, i.fy, i.model, list(i.coeffs))

    @property
    def intrinsics(self) -> intrinsics:
        return self.get_intrinsics()

    def get_extrinsics_to(self, other: video_stream_profile) -> extrinsics:
        """The transform from this stream's optical frame to ``other``'s (librealsense's: p_other = R p + t, rotation
        column-major, translation in metres), from the node's /tf_static: the identity between depth and IR (the
        depth is computed in the IR camera), the colour camera's offset between either and colour.

        Raises:
            RuntimeError: "Requested extrinsics are not available!" when a frame is not in the node's tree.
        """
        if not isinstance(other, video_stream_profile):
            raise TypeError(f"get_extrinsics_to: expected a stream profile, got {type(other).__name__}")
        return extrinsics_between(self._tree or other._tree, self.frame_id, other.frame_id)

    def __eq__(self, other) -> bool:
        return isinstance(other, video_stream_profile) and (self._stream, self._index, self._format) == (
            other._stream, other._index, other._format)  # fmt: skip

    def __hash__(self) -> int:
        return hash((self._stream, self._index, self._format))

    def __repr__(self) -> str:
        return f"<dds_node.video_stream_profile: {self.stream_name()}({self._index}) {self.width()}x{self.height()} " \
               f"@ {self._fps}fps {self._format.name}>"  # fmt: skip


class frame:  # noqa: N801
    """A frame: data, stamp, frame number and profile; empty (falsy) when ``data`` is None.

    Args:
        rs_frame: the pyrealsense2 frame this one mirrors when a librealsense block made it (processing blocks reuse
            it, so a chain of blocks stays inside librealsense).
        metadata: extra frame_metadata_value -> int entries (the client adds time_of_arrival).
    """

    def __init__(self, data: np.ndarray | None = None, info: SampleInfo | None = None,
                 profile: video_stream_profile | None = None, camera_info=None, rs_frame=None,
                 metadata: dict | None = None):  # fmt: skip
        self._data, self._info, self._profile, self.camera_info = data, info, profile, camera_info
        self._rs, self._metadata = rs_frame, dict(metadata or {})

    def __bool__(self) -> bool:
        return self._data is not None

    def _check(self) -> None:
        if self._data is None:
            raise RuntimeError('null pointer passed for argument "frame"')

    def get_data(self) -> np.ndarray:
        """The pixels: (H, W) uint16 for z16 / y16 (depth in millimetres, 0 invalid; IR as round(I * 1000)),
        (H, W) uint8 for y8, (H, W) float32 for disparity32, (H, W, 3) uint8 for rgb8."""
        self._check()
        return self._data

    @property
    def data(self) -> np.ndarray:
        return self.get_data()

    def get_data_size(self) -> int:
        self._check()
        return int(self._data.nbytes)

    def get_timestamp(self) -> float:
        """The frame's stamp in milliseconds since the Unix epoch (pyrealsense2's system-time domain)."""
        self._check()
        return self._info.stamp_ns / NS_PER_MS

    @property
    def timestamp(self) -> float:
        return self.get_timestamp()

    def get_stamp_ns(self) -> int:
        self._check()
        return self._info.stamp_ns

    def get_frame_timestamp_domain(self) -> timestamp_domain:
        self._check()
        return timestamp_domain.system_time

    def get_frame_number(self) -> int:
        self._check()
        return self._info.frame_number

    @property
    def frame_number(self) -> int:
        return self.get_frame_number()

    def get_profile(self) -> video_stream_profile:
        self._check()
        return self._profile

    @property
    def profile(self) -> video_stream_profile:
        return self.get_profile()

    def _all_metadata(self) -> dict:
        stamp_us = self._info.stamp_ns // NS_PER_US
        md = {frame_metadata_value.frame_counter: self._info.frame_number,
              frame_metadata_value.frame_timestamp: stamp_us, frame_metadata_value.sensor_timestamp: stamp_us,
              frame_metadata_value.raw_frame_size: int(self._data.nbytes)}  # fmt: skip
        md.update(self._metadata)
        return md

    def supports_frame_metadata(self, value: frame_metadata_value) -> bool:
        self._check()
        return check_enum(value, frame_metadata_value, "frame_metadata") in self._all_metadata()

    def get_frame_metadata(self, value: frame_metadata_value) -> int:
        """frame_counter, frame_timestamp / sensor_timestamp (the stamp, microseconds), time_of_arrival
        (milliseconds, when the client received it), raw_frame_size; RuntimeError for any other value."""
        self._check()
        md = self._all_metadata()
        value = check_enum(value, frame_metadata_value, "frame_metadata")
        if value not in md:
            raise RuntimeError(f"metadata {value.name} is not available for this frame")
        return int(md[value])

    def keep(self) -> None:
        """A no-op: these frames are Python objects, kept as long as they are referenced."""

    def is_frame(self) -> bool:
        return True

    def is_video_frame(self) -> bool:
        return isinstance(self, video_frame) and bool(self)

    def is_depth_frame(self) -> bool:
        return isinstance(self, depth_frame) and bool(self)

    def is_disparity_frame(self) -> bool:
        return isinstance(self, disparity_frame) and bool(self)

    def is_points(self) -> bool:
        return isinstance(self, points) and bool(self)

    def is_frameset(self) -> bool:
        return isinstance(self, composite_frame) and bool(self)

    def _as(self, cls):
        return self if isinstance(self, cls) else cls()  # pyrealsense2: a frame of another kind casts to an empty one

    def as_frame(self) -> frame:
        return self

    def as_video_frame(self) -> video_frame:
        return self._as(video_frame)

    def as_depth_frame(self) -> depth_frame:
        return self._as(depth_frame)

    def as_disparity_frame(self) -> disparity_frame:
        return self._as(disparity_frame)

    def as_points(self) -> points:
        return self._as(points)

    def as_frameset(self) -> composite_frame:
        return self._as(composite_frame)

    def __repr__(self) -> str:
        if not self:
            return "<dds_node.frame NULL>"
        return f"<dds_node.{type(self).__name__} {self._profile.format().name} #{self._info.frame_number} " \
               f"@{self.get_timestamp():.3f}>"  # fmt: skip


class video_frame(frame):  # noqa: N801
    def get_width(self) -> int:
        self._check()
        return int(self._data.shape[1])

    def get_height(self) -> int:
        self._check()
        return int(self._data.shape[0])

    @property
    def width(self) -> int:
        return self.get_width()

    @property
    def height(self) -> int:
        return self.get_height()

    def get_bytes_per_pixel(self) -> int:
        self._check()
        return BYTES_PER_PIXEL[self._profile.format()]

    def get_bits_per_pixel(self) -> int:
        return 8 * self.get_bytes_per_pixel()

    def get_stride_in_bytes(self) -> int:
        return self.get_width() * self.get_bytes_per_pixel()

    @property
    def bytes_per_pixel(self) -> int:
        return self.get_bytes_per_pixel()

    @property
    def stride_in_bytes(self) -> int:
        return self.get_stride_in_bytes()


class depth_frame(video_frame):  # noqa: N801
    def get_units(self) -> float:
        """Metres per depth unit: 0.001 (16UC1 millimetres)."""
        self._check()
        return DEPTH_SCALE_M

    def get_distance(self, x: int, y: int) -> float:
        """Depth at column ``x``, row ``y`` in metres (0.0 where invalid).

        Raises:
            RuntimeError: 'out of range value for argument "x"' (or "y") outside the image, as pyrealsense2.
        """
        self._check()
        h, w = self._data.shape[:2]
        for name, value, size in (("x", x, w), ("y", y, h)):
            if not isinstance(value, int | np.integer):
                raise TypeError(f"get_distance(): {name} must be an int, got {type(value).__name__}")
            if not 0 <= value < size:
                raise RuntimeError(f'out of range value for argument "{name}"')
        return float(self._data[y, x]) * DEPTH_SCALE_M


class disparity_frame(depth_frame):  # noqa: N801
    """A disparity32 frame (librealsense's disparity_transform output); made by librealsense, read here."""

    def get_baseline(self) -> float:
        """The stereo baseline (millimetres) the disparity was computed with."""
        self._check()
        return float(pyrealsense2().disparity_frame(self._rs).get_baseline())

    def get_distance(self, x: int, y: int) -> float:
        raise RuntimeError("get_distance needs a depth (z16) frame; apply disparity_transform(False) first")


class points(frame):  # noqa: N801
    """A point cloud: one vertex (metres, the depth stream's optical frame; 0, 0, 0 where invalid) and one texture
    coordinate per depth pixel, in pyrealsense2's buffer layouts."""

    def __init__(self, vertices: np.ndarray | None = None, tex_coords: np.ndarray | None = None,
                 shape: tuple[int, int] = (0, 0), info: SampleInfo | None = None,
                 profile: video_stream_profile | None = None, rs_frame=None):  # fmt: skip
        super().__init__(vertices, info, profile, None, rs_frame)
        self._tex, self._shape = tex_coords, shape
        # Set by the pointcloud block that made it (rs_filters): writes the PLY of the depth it was calculated from.
        self._export: Callable[[str, frame], None] | None = None

    def size(self) -> int:
        self._check()
        return int(self._data.shape[0])

    def get_vertices(self, dims: int = 1) -> np.ndarray:
        """(N,) structured (f0, f1, f2) float32 (dims=1, as pyrealsense2: ``.view(np.float32).reshape(-1, 3)`` gives
        x y z) or (H, W) structured (dims=2)."""
        return self._shaped(self._data, VERTEX, dims)

    def get_texture_coordinates(self, dims: int = 1) -> np.ndarray:
        """(N,) structured (f0, f1) float32 u v in [0, 1] of the mapped frame (dims=1) or (H, W) (dims=2)."""
        self._check()
        return self._shaped(self._tex, TEXTURE_COORDINATE, dims)

    def _shaped(self, flat: np.ndarray, dtype: np.dtype, dims: int) -> np.ndarray:
        self._check()
        if dims not in (1, 2):
            raise RuntimeError(f"dims must be 1 or 2, got {dims}")
        out = np.ascontiguousarray(flat, dtype=np.float32).view(dtype).reshape(-1)
        return out if dims == 1 else out.reshape(self._shape)

    def get_data_size(self) -> int:
        self._check()
        return int(self._data.nbytes)

    def export_to_ply(self, path: str, texture: frame) -> None:
        """librealsense's PLY writer (vertices, faces of the organised cloud, colours from ``texture``), run again on
        the depth this cloud was calculated from (librealsense's own points are not kept: a block keeps 16 alive)."""
        self._check()
        if self._export is None:
            raise RuntimeError("export_to_ply needs points made by rs.pointcloud().calculate(depth)")
        self._export(str(path), texture)


class composite_frame(frame):  # noqa: N801
    """The frames of one stamp (pyrealsense2's frameset): iterable, ``len``, ``first(stream)``; falsy when empty (what
    ``poll_for_frames`` returns when nothing is new).

    Args:
        frames: the frames, depth first.
        dropped: frames the consumer missed just before this one.
    """

    def __init__(self, frames: list[frame] | None = None, dropped: int = 0, rs_frame=None):
        frames = [f for f in (frames or []) if f]
        first = frames[0] if frames else None
        super().__init__(None if first is None else first._data, None if first is None else first._info,
                         None if first is None else first._profile, None, rs_frame)  # fmt: skip
        self._frames = frames
        self.dropped_before = dropped

    def size(self) -> int:
        return len(self._frames)

    def __len__(self) -> int:
        return len(self._frames)

    def __iter__(self):
        return iter(self._frames)

    def __getitem__(self, i: int) -> frame:
        return self._frames[i]

    def foreach(self, callback) -> None:
        for f in self._frames:
            callback(f)

    def first_or_default(self, stream_type: stream, fmt: format = format.any) -> frame:
        """The first frame of ``stream_type`` (and format), or an empty frame."""
        stream_type = check_enum(stream_type, stream, "stream")
        fmt = check_enum(fmt, format, "format")
        for f in self._frames:
            p = f.get_profile()
            if stream_type in (stream.any, p.stream_type()) and fmt in (format.any, p.format()):
                return f
        return frame()

    def first(self, stream_type: stream, fmt: format = format.any) -> frame:
        """The first frame of ``stream_type``; RuntimeError when there is none (pyrealsense2's message)."""
        f = self.first_or_default(stream_type, fmt)
        if not f:
            raise RuntimeError("Frame of requested stream type was not found!")
        return f

    def get_depth_frame(self) -> depth_frame:
        """The depth frame, or an empty (falsy) one."""
        return self.first_or_default(stream.depth).as_depth_frame()

    def get_infrared_frame(self, index: int = 0) -> video_frame:
        """The infrared frame of stream index ``index`` (0: any), or an empty (falsy) one."""
        for f in self._frames:
            p = f.get_profile()
            if p.stream_type() is stream.infrared and index in (0, p.stream_index()):
                return f
        return video_frame()

    def get_color_frame(self) -> video_frame:
        """The colour frame (rgb8 or bgr8, (H, W, 3) uint8), or an empty (falsy) one."""
        return self.first_or_default(stream.color).as_video_frame()

    def __repr__(self) -> str:
        return f"<dds_node.composite_frame {len(self._frames)} frames>" if self else "<dds_node.frame NULL>"


# The client's earlier names.
VideoStreamProfile = video_stream_profile
VideoFrame = video_frame
DepthFrame = depth_frame
FrameSet = composite_frame
frameset = composite_frame
