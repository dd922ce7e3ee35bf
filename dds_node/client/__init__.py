"""pyrealsense2's API for the virtual camera, over Zenoh: ``import dds_node.client as rs`` and a script written for a
RealSense runs with one more change, the endpoint.

```python
import dds_node.client as rs  # with a RealSense: import pyrealsense2 as rs

pipeline = rs.pipeline(endpoint="tcp/127.0.0.1:7448", namespace="/camera")  # the node's default endpoint
config = rs.config()
config.enable_stream(rs.stream.depth, 640, 480, rs.format.z16, 30)
config.enable_stream(rs.stream.infrared, 1, 640, 480, rs.format.y8, 30)
profile = pipeline.start(config)  # RuntimeError "No device connected" if no camera answers within timeout_ms
intr = profile.get_stream(rs.stream.depth).as_video_stream_profile().get_intrinsics()
frames = pipeline.wait_for_frames(5000)  # RuntimeError("Frame didn't arrive within 5000")
depth, ir = frames.get_depth_frame(), frames.get_infrared_frame(1)
z = depth.get_distance(320, 240)  # metres, 0.0 where invalid; RuntimeError outside the image
point = rs.rs2_deproject_pixel_to_point(intr, [320, 240], z)
depth = rs.spatial_filter().process(rs.decimation_filter(2).process(depth))
vertices = np.asanyarray(rs.pointcloud().calculate(depth).get_vertices()).view(np.float32).reshape(-1, 3)
pipeline.stop()
```

What is librealsense's and what is written here:
- the post-processing blocks (decimation, spatial, temporal, hole filling, threshold, disparity transform), the
  colorizer and the point cloud are librealsense's own (pyrealsense2, ``rs_filters``), fed through a software sensor
  (``rs_bridge``): their options, ranges and outputs are the real ones;
- ``align`` goes through the projection path here (``rs_align``): librealsense's drops rows and columns on this
  camera's identical depth and IR intrinsics;
- the pipeline (``rs_pipeline``), frames and profiles (``frames``), device (``rs_device``), discovery and
  ``config.resolve`` (``rs_context``), what the node tells besides images (``rs_node``: camera_info, the
  /tf_static tree behind ``get_extrinsics_to``, the rate behind ``fps()``), ``frame_queue`` and ``syncer``
  (``rs_queue``), enums (``rs_types``) and the projection
  helpers (``rs_geometry``: ``rs2_deproject_pixel_to_point`` etc., the formulas of librealsense's rsutil.h, tested
  against pyrealsense2's) are written here.

Differences from pyrealsense2: the camera is found by its Zenoh endpoint and namespace (its serial number is the
namespace, "camera"); ``enable_stream`` checks index, size and format against the camera's and takes the frame rate as
a hint only (``fps()`` is the node's); the streams are depth (z16, index 0), infrared (y16 = round(I x 1000), or y8,
index 1) and, when the node publishes it, colour (rgb8 or bgr8, index 0); ``get_data`` gives numpy arrays. Buffers
are bounded: ``queue_size`` framesets (default 1, the newest wins), and ``get_dropped_frames`` counts every frame the
consumer never saw (lost in transport or overwritten).

The client is a program apart from the node (the server): nothing here imports the server's modules (``node``,
``sinks``, ``messages``, ``transport``, ...; tests/test_layers.py checks it). What both ends agree on (types, topics,
decoding, the Zenoh keys and attachment) is ``dds_node.wire``.
"""

from dds_node.client.frames import (
    DEPTH_SCALE_M,
    DepthFrame,
    FrameSet,
    VideoFrame,
    VideoStreamProfile,
    composite_frame,
    depth_frame,
    disparity_frame,
    frame,
    frameset,
    points,
    video_frame,
    video_stream_profile,
)
from dds_node.client.rs_align import align
from dds_node.client.rs_context import context, device_list, pipeline_wrapper
from dds_node.client.rs_device import (
    DepthSensor,
    Device,
    PipelineProfile,
    depth_sensor,
    device,
    pipeline_profile,
    sensor,
)
from dds_node.client.rs_filters import (
    colorizer,
    decimation_filter,
    disparity_transform,
    hole_filling_filter,
    pointcloud,
    processing_block,
    save_to_ply,
    spatial_filter,
    temporal_filter,
    threshold_filter,
)
from dds_node.client.rs_geometry import (
    rs2_deproject_pixel_to_point,
    rs2_fov,
    rs2_project_point_to_pixel,
    rs2_transform_point_to_point,
)
from dds_node.client.rs_pipeline import Config, Pipeline
from dds_node.client.rs_queue import frame_queue, syncer
from dds_node.client.rs_types import (
    camera_info,
    distortion,
    extrinsics,
    format,
    frame_metadata_value,
    intrinsics,
    option,
    option_range,
    stream,
    timestamp_domain,
)
from dds_node.wire import DEFAULT_ENDPOINT

# pyrealsense2's lower-case names.
pipeline = Pipeline
config = Config

__all__ = [
    "DEFAULT_ENDPOINT",
    "DEPTH_SCALE_M",
    "Config",
    "DepthFrame",
    "DepthSensor",
    "Device",
    "FrameSet",
    "Pipeline",
    "PipelineProfile",
    "VideoFrame",
    "VideoStreamProfile",
    "align",
    "camera_info",
    "colorizer",
    "composite_frame",
    "config",
    "context",
    "decimation_filter",
    "depth_frame",
    "depth_sensor",
    "device",
    "device_list",
    "disparity_frame",
    "disparity_transform",
    "distortion",
    "extrinsics",
    "format",
    "frame",
    "frame_metadata_value",
    "frame_queue",
    "frameset",
    "hole_filling_filter",
    "intrinsics",
    "option",
    "option_range",
    "pipeline",
    "pipeline_wrapper",
    "pipeline_profile",
    "pointcloud",
    "points",
    "processing_block",
    "rs2_deproject_pixel_to_point",
    "rs2_fov",
    "rs2_project_point_to_pixel",
    "rs2_transform_point_to_point",
    "save_to_ply",
    "sensor",
    "spatial_filter",
    "stream",
    "syncer",
    "temporal_filter",
    "threshold_filter",
    "timestamp_domain",
    "video_frame",
    "video_stream_profile",
]
