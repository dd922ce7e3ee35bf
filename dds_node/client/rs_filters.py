"""pyrealsense2's processing blocks on the virtual camera's frames, run by librealsense itself (``rs_bridge``).

Each block here holds the real librealsense block, so its parameters, option names, ranges, defaults and outputs are
librealsense's (post-processing-filters.md):

- ``decimation_filter(magnitude)``: filter_magnitude 1..8 (default 2); a median of the non-zero pixels of each
  block for magnitude 2 and 3, their mean for 4 and up; the intrinsics scale with it.
- ``spatial_filter(smooth_alpha, smooth_delta, magnitude, hole_fill)``: filter_magnitude 1..5, filter_smooth_alpha
  0.25..1, filter_smooth_delta 1..50, holes_fill 0..5 (0 none, 1: 2 px, 2: 4, 3: 8, 4: 16, 5: unlimited).
- ``temporal_filter(smooth_alpha, smooth_delta, persistence_control)``: filter_smooth_alpha 0..1,
  filter_smooth_delta 1..100, and the persistence index 0..8 (librealsense sets it through ``option.holes_fill``).
- ``hole_filling_filter(mode)``: holes_fill 0 fill_from_left, 1 farest_from_around, 2 nearest_from_around.
- ``threshold_filter(min_dist, max_dist)``: min_distance / max_distance in metres; depth outside becomes 0.
- ``disparity_transform(transform_to_disparity)``: depth <-> disparity32 (librealsense's scale: 32 x f x B / z).
- ``colorizer(color_scheme)``, ``pointcloud()`` with ``map_to`` and ``calculate``.

``align`` is written here (``rs_align``): librealsense's drops rows and columns on this camera's identical streams.
"""

from __future__ import annotations

from dds_node.client.frames import frame, points
from dds_node.client.rs_bridge import from_rs, to_rs
from dds_node.client.rs_types import check_enum, option, option_range, pyrealsense2, stream

POOL_HINT = ("; librealsense keeps at most 16 frames of one block alive (disparity frames stay librealsense's "
             "frames): drop old ones")  # fmt: skip


class processing_block:  # noqa: N801 - pyrealsense2's spelling
    """A librealsense block with pyrealsense2's option interface; ``process(frame)`` gives this package's frame."""

    _rs_name = ""

    def __init__(self, *args):
        self._block = getattr(pyrealsense2(), self._rs_name)(*args)

    def _rs_option(self, opt):
        return getattr(pyrealsense2().option, check_enum(opt, option, "option").name)

    def supports(self, opt) -> bool:
        return bool(self._block.supports(self._rs_option(opt)))

    def get_supported_options(self) -> list:
        return [option[o.name] for o in self._block.get_supported_options() if o.name in option.__members__]

    def get_option(self, opt) -> float:
        return float(self._block.get_option(self._rs_option(opt)))

    def set_option(self, opt, value: float) -> None:
        self._block.set_option(self._rs_option(opt), float(value))

    def get_option_range(self, opt) -> option_range:
        r = self._block.get_option_range(self._rs_option(opt))
        return option_range(float(r.min), float(r.max), float(r.step), float(r.default))

    def get_option_description(self, opt) -> str:
        return self._block.get_option_description(self._rs_option(opt))

    def is_option_read_only(self, opt) -> bool:
        return bool(self._block.is_option_read_only(self._rs_option(opt)))

    def process(self, f: frame) -> frame:
        """The block's output for ``f`` (a frame or a frameset), with ``f``'s stamp, number and metadata."""
        rs_in = to_rs(f)
        try:
            out = self._block.process(rs_in)
        except RuntimeError as exc:
            hint = POOL_HINT if "processing block" in str(exc) else ""  # librealsense's word for a failed allocation
            raise RuntimeError(f"{type(self).__name__}: {exc}{hint}") from exc
        return from_rs(out, f)


class decimation_filter(processing_block):  # noqa: N801
    _rs_name = "decimation_filter"


class spatial_filter(processing_block):  # noqa: N801
    _rs_name = "spatial_filter"


class temporal_filter(processing_block):  # noqa: N801
    _rs_name = "temporal_filter"


class hole_filling_filter(processing_block):  # noqa: N801
    _rs_name = "hole_filling_filter"


class threshold_filter(processing_block):  # noqa: N801
    _rs_name = "threshold_filter"


class disparity_transform(processing_block):  # noqa: N801
    _rs_name = "disparity_transform"


class colorizer(processing_block):  # noqa: N801
    """Depth to rgb8 with librealsense's colour schemes (color_scheme 0..9, histogram equalisation on by default)."""

    _rs_name = "colorizer"

    def colorize(self, depth: frame) -> frame:
        return self.process(depth)


class pointcloud(processing_block):  # noqa: N801
    """librealsense's point cloud: ``calculate(depth)`` gives ``points`` (vertices in metres, texture coordinates of
    the frame given to ``map_to``)."""

    _rs_name = "pointcloud"

    def __init__(self, *args):
        if args:
            args = (getattr(pyrealsense2().stream, check_enum(args[0], stream, "stream").name), *args[1:])
        super().__init__(*args)
        self._texture: frame | None = None

    def map_to(self, mapped: frame) -> None:
        """Texture coordinates of the next clouds refer to ``mapped`` (an IR or depth frame)."""
        self._block.map_to(to_rs(mapped))
        self._texture = mapped

    def calculate(self, depth: frame) -> points:
        pts = self._block.calculate(to_rs(depth))
        out = from_rs(pts, depth)

        def export(path: str, texture: frame) -> None:
            rs2 = pyrealsense2()
            pc, tex = rs2.pointcloud(), to_rs(texture)
            pc.map_to(tex)
            pc.calculate(to_rs(depth)).as_points().export_to_ply(path, tex.as_video_frame())

        out._export = export
        return out


class _BlockOption:
    """A block's own option (librealsense's save_to_ply.option_*), read from pyrealsense2 when first used (the
    client imports pyrealsense2 only for its blocks)."""

    def __init__(self, name: str):
        self.name = name

    def __get__(self, obj, owner):
        return getattr(getattr(pyrealsense2(), owner._rs_name), self.name)


class save_to_ply(processing_block):  # noqa: N801
    """librealsense's PLY writer as a block: ``process(frameset)`` writes the depth's points (colours from the other
    frame of the set unless ``option_ignore_color``) to ``filename`` and gives the frameset back. Its own options
    (class attributes, librealsense's values): option_ignore_color, option_ply_binary (default on), option_ply_mesh
    (default on), option_ply_normals, option_ply_threshold (m). Like librealsense it writes x, -y, -z."""

    _rs_name = "save_to_ply"

    def __init__(self, filename: str = "RealSense Pointcloud ", pc: pointcloud | None = None):
        if not isinstance(filename, str):
            raise TypeError(f"save_to_ply(): filename must be a str, got {type(filename).__name__}")
        if pc is not None and not isinstance(pc, pointcloud):
            raise TypeError(f"save_to_ply(): pc must be an rs.pointcloud, got {type(pc).__name__}")
        self._block = pyrealsense2().save_to_ply(filename, *(() if pc is None else (pc._block,)))

    def _rs_option(self, opt):
        if isinstance(opt, type(pyrealsense2().option.depth_units)):  # one of this block's own options
            return opt
        return super()._rs_option(opt)

    option_ignore_color = _BlockOption("option_ignore_color")
    option_ply_binary = _BlockOption("option_ply_binary")
    option_ply_mesh = _BlockOption("option_ply_mesh")
    option_ply_normals = _BlockOption("option_ply_normals")
    option_ply_threshold = _BlockOption("option_ply_threshold")
