"""The virtual camera as pyrealsense2 shows a device: camera info, a depth sensor with read-only options (and an "RGB
Camera" sensor when the node publishes colour), the active pipeline profile."""

from __future__ import annotations

from importlib import metadata

from dds_node.client.frames import DEPTH_SCALE_M, video_stream_profile
from dds_node.client.rs_types import STEREO_BASELINE_MM, Options, camera_info, check_enum, option, option_range, stream

DEVICE_NAME = "DDS Virtual Depth Camera"
PRODUCT_ID = "DD50"  # not a USB product id: the virtual camera's own four hex digits
PRODUCT_LINE = "DDS"
SENSOR_NAME = "Stereo Module"  # what a D400's depth sensor reports, so code that looks it up by name finds it
COLOR_SENSOR_NAME = "RGB Camera"  # a D400's colour sensor (librealsense's examples look for it by this name)
# The node's CameraInfo has P = [K | 0] (no right camera), so the baseline is not on the wire: librealsense's
# disparity_transform needs one; this is the Kinect V1's projector-camera baseline, the default sensor's.


def _package_version() -> str:
    try:
        return metadata.version("dds")
    except metadata.PackageNotFoundError:
        return "0.0.0"


class sensor(Options):  # noqa: N801 - pyrealsense2's spelling
    """A sensor of the device: the depth sensor (its stream profiles and read-only options: depth units, baseline) or,
    with ``depth=False``, the colour sensor (no options)."""

    def __init__(self, profiles: list[video_stream_profile], depth: bool = True):
        self._profiles, self._depth = list(profiles), depth
        self._name = SENSOR_NAME if depth else COLOR_SENSOR_NAME
        self._options = {} if not depth else {
            option.depth_units: [DEPTH_SCALE_M, option_range(DEPTH_SCALE_M, DEPTH_SCALE_M, 0.0, DEPTH_SCALE_M), True,
                                 "Number of meters represented by a single depth unit"],
            option.stereo_baseline: [STEREO_BASELINE_MM, option_range(STEREO_BASELINE_MM, STEREO_BASELINE_MM, 0.0,
                                     STEREO_BASELINE_MM), True, "Distance in mm between the stereo imagers"],
        }  # fmt: skip

    def get_info(self, info: camera_info) -> str:
        info = check_enum(info, camera_info, "camera_info")
        if info is not camera_info.name:
            raise RuntimeError(f"sensor does not support camera info {info.name}")
        return self._name

    def supports_camera_info(self, info: camera_info) -> bool:
        return check_enum(info, camera_info, "camera_info") is camera_info.name

    @property
    def name(self) -> str:
        return self._name

    def get_stream_profiles(self) -> list[video_stream_profile]:
        return list(self._profiles)

    @property
    def profiles(self) -> list[video_stream_profile]:
        return self.get_stream_profiles()

    def get_depth_scale(self) -> float:
        """Metres per depth unit: 0.001 (16UC1 millimetres); RuntimeError on the colour sensor."""
        if not self._depth:
            raise RuntimeError("the RGB Camera is not a depth sensor")
        return DEPTH_SCALE_M

    def is_depth_sensor(self) -> bool:
        return self._depth

    def is_color_sensor(self) -> bool:
        return not self._depth

    def as_depth_sensor(self) -> sensor:
        return self


depth_sensor = sensor


class device:  # noqa: N801
    """The virtual camera: one node (endpoint and namespace), a depth sensor and, when the node publishes colour
    (``color``), an RGB Camera sensor; ``profiles`` go to the sensor of their stream."""

    def __init__(self, namespace: str, endpoint: str = "", profiles: list[video_stream_profile] | None = None,
                 color: bool = False):  # fmt: skip
        self.namespace, self.endpoint = namespace, endpoint
        profiles = profiles or []
        self._sensor = sensor([p for p in profiles if p.stream_type() is not stream.color])
        self._sensors = [self._sensor]
        if color or any(p.stream_type() is stream.color for p in profiles):
            self._sensors.append(sensor([p for p in profiles if p.stream_type() is stream.color], depth=False))
        self._info = {
            camera_info.name: DEVICE_NAME,
            camera_info.serial_number: namespace.strip("/") or "camera",
            camera_info.firmware_version: _package_version(),
            camera_info.product_id: PRODUCT_ID,
            camera_info.product_line: PRODUCT_LINE,
            camera_info.physical_port: endpoint,
        }

    def supports(self, info: camera_info) -> bool:
        return check_enum(info, camera_info, "camera_info") in self._info

    def get_info(self, info: camera_info) -> str:
        """name, serial_number (the namespace), firmware_version (this package's), product_id, product_line,
        physical_port (the Zenoh endpoint); RuntimeError for the others."""
        info = check_enum(info, camera_info, "camera_info")
        if info not in self._info:
            raise RuntimeError(f"Selected camera info {info.name} is not supported by this device")
        return self._info[info]

    def query_sensors(self) -> list[sensor]:
        return list(self._sensors)

    @property
    def sensors(self) -> list[sensor]:
        return self.query_sensors()

    def first_depth_sensor(self) -> sensor:
        return self._sensor

    def hardware_reset(self) -> None:
        raise RuntimeError("a virtual camera cannot be reset; restart the node instead")


class pipeline_profile:  # noqa: N801
    def __init__(self, streams: list[video_stream_profile], dev: device):
        self._streams, self._device = list(streams), dev

    def get_stream(self, stream_type: stream, stream_index: int = -1) -> video_stream_profile:
        """The active profile of ``stream_type`` (and index; -1 any); RuntimeError when it is not streaming."""
        stream_type = check_enum(stream_type, stream, "stream")
        for p in self._streams:
            if p.stream_type() is stream_type and stream_index in (-1, p.stream_index()):
                return p
        raise RuntimeError(f"Profile does not contain the requested stream ({stream_type.name}, index "
                           f"{stream_index})")  # fmt: skip

    def get_streams(self) -> list[video_stream_profile]:
        return list(self._streams)

    def get_device(self) -> device:
        return self._device


# The client's earlier names.
Device = device
DepthSensor = sensor
PipelineProfile = pipeline_profile
