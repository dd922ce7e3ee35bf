"""pyrealsense2's enums and small value types, spelt as pyrealsense2 spells them, for ``dds_node.client``.

The enum values are librealsense's own (``rs2_stream``, ``rs2_format``, ``rs2_option`` ...), so ``int(rs.option.x)``
means the same in both. Only the members a depth camera with an IR stream uses are listed; the option enum carries
librealsense's first 46 options (every one the post-processing blocks and a D400's depth sensor use).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum


class _RsEnum(IntEnum):
    """An IntEnum that prints as pyrealsense2's do (``format.y8``)."""

    def __str__(self) -> str:
        return f"{type(self).__name__}.{self.name}"


class _OptionEnum(_RsEnum):
    def __str__(self) -> str:  # pyrealsense2 prints an option by its title ("Filter Magnitude")
        return _title(self)


class stream(_RsEnum):  # noqa: N801 - pyrealsense2's spelling
    any = 0
    depth = 1
    color = 2
    infrared = 3


class format(_RsEnum):  # noqa: N801, A001 - pyrealsense2's spelling
    any = 0
    z16 = 1
    xyz32f = 3
    rgb8 = 5
    bgr8 = 6
    rgba8 = 7
    bgra8 = 8
    y8 = 9
    y16 = 10
    disparity32 = 19


BYTES_PER_PIXEL = {format.z16: 2, format.y16: 2, format.y8: 1, format.rgb8: 3, format.bgr8: 3, format.rgba8: 4,
                   format.bgra8: 4, format.disparity32: 4, format.xyz32f: 12}  # fmt: skip


class distortion(_RsEnum):  # noqa: N801
    none = 0
    modified_brown_conrady = 1
    inverse_brown_conrady = 2
    ftheta = 3
    brown_conrady = 4
    kannala_brandt4 = 5


class camera_info(_RsEnum):  # noqa: N801
    name = 0
    serial_number = 1
    firmware_version = 2
    recommended_firmware_version = 3
    physical_port = 4
    debug_op_code = 5
    advanced_mode = 6
    product_id = 7
    camera_locked = 8
    usb_type_descriptor = 9
    product_line = 10


class timestamp_domain(_RsEnum):  # noqa: N801
    hardware_clock = 0
    system_time = 1
    global_time = 2


class frame_metadata_value(_RsEnum):  # noqa: N801
    frame_counter = 0
    frame_timestamp = 1  # microseconds
    sensor_timestamp = 2  # microseconds
    actual_exposure = 3
    gain_level = 4
    auto_exposure = 5
    white_balance = 6
    time_of_arrival = 7  # milliseconds, system clock
    temperature = 8
    backend_timestamp = 9
    actual_fps = 10
    frame_laser_power = 11
    frame_laser_power_mode = 12
    exposure_priority = 13
    raw_frame_size = 31


_OPTION_NAMES = (
    "backlight_compensation brightness contrast exposure gain gamma hue saturation sharpness white_balance "
    "enable_auto_exposure enable_auto_white_balance visual_preset laser_power accuracy motion_range filter_option "
    "confidence_threshold emitter_enabled frames_queue_size total_frame_drops fisheye_auto_exposure_mode "
    "power_line_frequency asic_temperature error_polling_enabled projector_temperature output_trigger_enabled "
    "motion_module_temperature depth_units enable_motion_correction auto_exposure_priority color_scheme "
    "histogram_equalization_enabled min_distance max_distance texture_source filter_magnitude filter_smooth_alpha "
    "filter_smooth_delta holes_fill stereo_baseline auto_exposure_converge_step inter_cam_sync_mode stream_filter "
    "stream_format_filter stream_index_filter"
).split()
option = _OptionEnum("option", [(n, i) for i, n in enumerate(_OPTION_NAMES)])  # pyrealsense2's rs.option
option.__doc__ = "librealsense's rs2_option (values as in librealsense)."


@dataclass
class option_range:  # noqa: N801
    """What an option accepts: [min, max] in steps of ``step``; ``default`` is its value at start."""

    min: float
    max: float
    step: float
    default: float


@dataclass
class intrinsics:  # noqa: N801
    """A stream's intrinsics in pixels, pyrealsense2's fields (``ppx``, ``ppy`` = principal point, ``model`` a
    ``distortion``, ``coeffs`` its five coefficients k1 k2 p1 p2 k3)."""

    width: int = 0
    height: int = 0
    ppx: float = 0.0
    ppy: float = 0.0
    fx: float = 0.0
    fy: float = 0.0
    model: distortion = distortion.none
    coeffs: list[float] = field(default_factory=lambda: [0.0] * 5)


@dataclass
class extrinsics:  # noqa: N801
    """A rigid transform between two streams: ``rotation`` 9 floats column-major (librealsense's layout) and
    ``translation`` in metres; p_to = R p_from + t."""

    rotation: list[float] = field(default_factory=lambda: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0])
    translation: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])


def check_enum(value, enum_type, what: str):
    """``value`` as a member of ``enum_type``, else TypeError (pyrealsense2's "incompatible function arguments")."""
    if isinstance(value, enum_type):
        return value
    if hasattr(value, "name") and value.name in enum_type.__members__:  # pyrealsense2's own enum member
        return enum_type[value.name]
    raise TypeError(f"{what}: incompatible argument {value!r}, expected rs.{enum_type.__name__}")


class Options:
    """pyrealsense2's options interface over a dict {option: [value, option_range, read_only, description]}."""

    _options: dict

    def supports(self, opt) -> bool:
        return check_enum(opt, option, "supports") in self._options

    def get_supported_options(self) -> list:
        return list(self._options)

    def _entry(self, opt) -> list:
        opt = check_enum(opt, option, "option")
        if opt not in self._options:
            raise RuntimeError(f"object doesn't support option {_title(opt)}")
        return self._options[opt]

    def get_option(self, opt) -> float:
        return float(self._entry(opt)[0])

    def get_option_range(self, opt) -> option_range:
        return self._entry(opt)[1]

    def get_option_description(self, opt) -> str:
        return self._entry(opt)[3]

    def is_option_read_only(self, opt) -> bool:
        return bool(self._entry(opt)[2])

    def set_option(self, opt, value: float) -> None:
        entry = self._entry(opt)
        if entry[2]:
            raise RuntimeError(f"option {_title(check_enum(opt, option, 'option'))} is read-only")
        r: option_range = entry[1]
        if not r.min <= float(value) <= r.max:
            raise RuntimeError('out of range value for argument "value"')
        entry[0] = float(value)


def _title(opt) -> str:
    return opt.name.replace("_", " ").title()


STEREO_BASELINE_MM = 75.0  # the stereo baseline the client's device reports (option.stereo_baseline)


def pyrealsense2():
    """The pyrealsense2 module, or RuntimeError saying how to get it (the processing blocks need librealsense)."""
    try:
        import pyrealsense2 as rs2
    except ImportError as exc:
        raise RuntimeError("the processing blocks (filters, align, pointcloud, colorizer) run librealsense: "
                           "pip install pyrealsense2") from exc  # fmt: skip
    return rs2
