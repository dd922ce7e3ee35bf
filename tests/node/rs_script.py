"""A pyrealsense2 script as robotics code writes it, run against the virtual camera by
tests/node/test_client_rs_script.py.

With a RealSense it runs as it stands after three changes: ``import pyrealsense2 as rs`` instead of the first import,
``rs.context()`` and ``rs.pipeline()`` instead of ``rs.context(ENDPOINT)`` and ``rs.pipeline(endpoint=ENDPOINT)``.
Everything else is pyrealsense2's API.

Usage: python tests/node/rs_script.py ENDPOINT WALL_M [color OUT.npz]. Prints one JSON line with what it measured;
exits non-zero on any failed check. With ``color`` it runs librealsense's colour examples instead, shape for shape
(wrappers/python/examples/opencv_viewer_example.py, then align-depth2color.py, without the windows), and saves the
aligned depth with its stamp and the depth-to-colour extrinsics to OUT.npz.
"""

import json
import sys

import cv2
import numpy as np

import dds_node.client as rs  # with a RealSense: import pyrealsense2 as rs

ENDPOINT = sys.argv[1]
WALL_M = float(sys.argv[2])


def main() -> dict:
    # ---- the opening of librealsense's examples: is a camera there, and can it stream what is asked for
    ctx = rs.context(ENDPOINT)  # with a RealSense: rs.context()
    devices = ctx.query_devices()
    if len(devices) == 0:
        raise SystemExit("No device connected")
    listed = [d.get_info(rs.camera_info.serial_number) for d in devices]
    assert devices.size() == len(listed) and devices.front().get_info(rs.camera_info.name)
    pipeline = rs.pipeline(endpoint=ENDPOINT)  # with a RealSense: rs.pipeline()
    config = rs.config()
    config.enable_stream(rs.stream.depth, 0, 0, rs.format.z16, 2)
    config.enable_stream(rs.stream.infrared, 1, 0, 0, rs.format.y8, 2)
    pipeline_wrapper = rs.pipeline_wrapper(pipeline)
    assert config.can_resolve(pipeline_wrapper)
    resolved = config.resolve(pipeline_wrapper)
    product_line = str(resolved.get_device().get_info(rs.camera_info.product_line))
    assert resolved.get_device().get_info(rs.camera_info.serial_number) in listed
    profile = pipeline.start(config)

    # ---- device, sensor, options
    device = profile.get_device()
    name = device.get_info(rs.camera_info.name)
    serial = device.get_info(rs.camera_info.serial_number)
    firmware = device.get_info(rs.camera_info.firmware_version)
    product = device.get_info(rs.camera_info.product_id)
    assert device.supports(rs.camera_info.name) and name and serial and firmware and product
    sensors = device.query_sensors()
    depth_sensor = device.first_depth_sensor()
    assert depth_sensor in sensors and depth_sensor.is_depth_sensor()
    depth_scale = depth_sensor.get_depth_scale()
    assert depth_sensor.supports(rs.option.depth_units)
    assert depth_sensor.get_option(rs.option.depth_units) == depth_scale == 0.001
    units_range = depth_sensor.get_option_range(rs.option.depth_units)
    assert units_range.min <= depth_scale <= units_range.max
    sensor_name = depth_sensor.get_info(rs.camera_info.name)

    # ---- profiles, intrinsics, extrinsics
    depth_profile = rs.video_stream_profile(profile.get_stream(rs.stream.depth))
    ir_profile = profile.get_stream(rs.stream.infrared, 1).as_video_stream_profile()
    intr = depth_profile.get_intrinsics()
    ir_intr = ir_profile.get_intrinsics()
    assert intr.model == rs.distortion.brown_conrady and len(intr.coeffs) == 5
    assert (ir_intr.fx, ir_intr.ppx) == (intr.fx, intr.ppx)
    assert depth_profile.format() == rs.format.z16 and ir_profile.format() == rs.format.y8
    assert ir_profile.stream_index() == 1 and depth_profile.stream_type() == rs.stream.depth
    extrinsics = depth_profile.get_extrinsics_to(ir_profile)
    assert list(extrinsics.translation) == [0.0, 0.0, 0.0]
    w, h = depth_profile.width(), depth_profile.height()

    # ---- frames
    for _ in range(2):
        pipeline.wait_for_frames()  # let auto-exposure settle, as scripts for a real camera do
    frames = pipeline.wait_for_frames(10000)
    assert frames and frames.size() == 2 and len(frames) == 2
    kinds = sorted(f.get_profile().stream_name() for f in frames)
    depth = frames.get_depth_frame()
    ir = frames.get_infrared_frame(1)
    assert depth and ir and not frames.get_infrared_frame(2) and not frames.get_color_frame()
    assert frames.first(rs.stream.depth).get_frame_number() == depth.get_frame_number()
    assert not frames.first_or_default(rs.stream.color)
    assert depth.is_depth_frame() and not ir.is_depth_frame()
    depth = depth.as_depth_frame()
    ir = ir.as_video_frame()
    depth_image = np.asanyarray(depth.get_data())
    ir_image = np.asanyarray(ir.get_data())
    assert depth_image.shape == (h, w) and depth_image.dtype == np.uint16 and ir_image.dtype == np.uint8
    assert (depth.get_width(), depth.get_height(), depth.width, depth.height) == (w, h, w, h)
    assert depth.get_stride_in_bytes() == 2 * w and depth.get_bytes_per_pixel() == 2
    assert ir.get_bytes_per_pixel() == 1 and depth.get_data_size() == 2 * w * h
    stamp_ms = depth.get_timestamp()
    assert depth.get_frame_timestamp_domain() == rs.timestamp_domain.system_time
    assert depth.supports_frame_metadata(rs.frame_metadata_value.frame_timestamp)
    assert depth.get_frame_metadata(rs.frame_metadata_value.frame_counter) == depth.get_frame_number()
    arrival_ms = depth.get_frame_metadata(rs.frame_metadata_value.time_of_arrival)
    assert arrival_ms >= stamp_ms - 1
    assert depth.get_profile().stream_type() == rs.stream.depth

    # ---- distance and projection
    cx, cy = w // 2, h // 2
    distance = depth.get_distance(cx, cy)
    centre_m = float(np.median(depth_image[cy - 2 : cy + 3, cx - 2 : cx + 3])) * depth_scale
    # The test's 64 x 48 Kinect has coarse disparity steps (4 cm at 1.5 m) and one pixel carries its noise too.
    assert abs(distance - WALL_M) < 0.1 * WALL_M and abs(centre_m - WALL_M) < 0.05 * WALL_M, (distance, centre_m)
    try:
        depth.get_distance(w, h)
        raise AssertionError("get_distance outside the image did not raise")
    except RuntimeError:
        pass
    point = rs.rs2_deproject_pixel_to_point(intr, [cx, cy], distance)
    pixel = rs.rs2_project_point_to_pixel(intr, point)
    assert abs(pixel[0] - cx) < 1e-3 and abs(pixel[1] - cy) < 1e-3 and point[2] == distance
    # A reprojection loop meets holes: a hole deprojects to (0, 0, 0), which projects to [nan, nan].
    hole = rs.rs2_deproject_pixel_to_point(intr, [0, 0], 0.0)
    assert all(np.isnan(rs.rs2_project_point_to_pixel(intr, hole)))
    ir_point = rs.rs2_transform_point_to_point(extrinsics, point)
    assert np.allclose(ir_point, point)

    # ---- align and point cloud
    align = rs.align(rs.stream.depth)
    aligned = align.process(frames)
    aligned_depth = aligned.get_depth_frame()
    aligned_ir = aligned.get_infrared_frame(1)
    assert np.array_equal(np.asanyarray(aligned_depth.get_data()), depth_image)
    valid = depth_image > 0
    assert np.array_equal(np.asanyarray(aligned_ir.get_data())[valid], ir_image[valid])
    to_ir = rs.align(rs.stream.infrared).process(frames)
    assert np.array_equal(np.asanyarray(to_ir.get_depth_frame().get_data()), depth_image)
    pc = rs.pointcloud()
    pc.map_to(ir)
    points = pc.calculate(depth)
    vertices = np.asanyarray(points.get_vertices()).view(np.float32).reshape(-1, 3)
    tex = np.asanyarray(points.get_texture_coordinates()).view(np.float32).reshape(-1, 2)
    assert points.size() == w * h and vertices.shape == (w * h, 3) and tex.shape == (w * h, 2)
    assert abs(vertices[cy * w + cx][2] - distance) < 1e-4

    # ---- post-processing, the order librealsense recommends
    decimation = rs.decimation_filter()
    decimation.set_option(rs.option.filter_magnitude, 2)
    threshold = rs.threshold_filter()
    threshold.set_option(rs.option.min_distance, 0.3)
    threshold.set_option(rs.option.max_distance, 4.0)
    depth_to_disparity = rs.disparity_transform(True)
    spatial = rs.spatial_filter()
    spatial.set_option(rs.option.filter_magnitude, 2)
    spatial.set_option(rs.option.filter_smooth_alpha, 0.5)
    spatial.set_option(rs.option.filter_smooth_delta, 20)
    spatial.set_option(rs.option.holes_fill, 1)
    temporal = rs.temporal_filter()
    temporal.set_option(rs.option.filter_smooth_alpha, 0.4)
    temporal.set_option(rs.option.filter_smooth_delta, 20)
    disparity_to_depth = rs.disparity_transform(False)
    hole_filling = rs.hole_filling_filter()
    hole_filling.set_option(rs.option.holes_fill, 1)
    magnitude_range = decimation.get_option_range(rs.option.filter_magnitude)
    assert (magnitude_range.min, magnitude_range.max) == (1, 8)
    filtered = None
    for _ in range(3):
        f = pipeline.wait_for_frames().get_depth_frame()
        f = decimation.process(f)
        f = threshold.process(f)
        f = depth_to_disparity.process(f)
        f = spatial.process(f)
        f = temporal.process(f)
        f = disparity_to_depth.process(f)
        filtered = hole_filling.process(f).as_depth_frame()
    filtered_image = np.asanyarray(filtered.get_data())
    assert (filtered.get_width(), filtered.get_height()) == (w // 2, h // 2)
    filtered_distance = filtered.get_distance(w // 4, h // 4)
    assert abs(filtered_distance - WALL_M) < 0.1 * WALL_M, filtered_distance

    colorizer = rs.colorizer()
    colorizer.set_option(rs.option.color_scheme, 2)
    colored = np.asanyarray(colorizer.colorize(depth).get_data())
    assert colored.shape == (h, w, 3)

    # ---- the pipeline's other calls
    ok, more = pipeline.try_wait_for_frames(10000)
    assert ok and more.get_depth_frame()
    polled = pipeline.poll_for_frames()
    if polled:
        assert polled.get_depth_frame()
    active = pipeline.get_active_profile()
    assert len(active.get_streams()) == 2
    pipeline.stop()
    return {"device": name, "devices": listed, "product_line": product_line, "sensor": sensor_name,
            "streams": kinds, "size": [w, h], "distance_m": distance,
            "centre_m": centre_m, "filtered_m": filtered_distance, "depth_valid": float(valid.mean()),
            "filtered_valid": float((filtered_image > 0).mean()),
            "colored_max": int(colored.max())}  # fmt: skip


def opencv_viewer() -> dict:
    # ---- opencv_viewer_example.py: configure depth and color streams
    pipeline = rs.pipeline(endpoint=ENDPOINT)  # with a RealSense: rs.pipeline()
    config = rs.config()

    # Get device product line for setting a supporting resolution
    pipeline_wrapper = rs.pipeline_wrapper(pipeline)
    pipeline_profile = config.resolve(pipeline_wrapper)
    device = pipeline_profile.get_device()
    device_product_line = str(device.get_info(rs.camera_info.product_line))

    found_rgb = False
    for s in device.sensors:
        if s.get_info(rs.camera_info.name) == "RGB Camera":
            found_rgb = True
            break
    if not found_rgb:
        raise SystemExit("The connected device does not support RGB stream")

    config.enable_stream(rs.stream.depth, 0, 0, rs.format.z16, 30)  # the example's 640 x 480: 0 x 0 is any size
    if device_product_line == "L500":
        config.enable_stream(rs.stream.color, 960, 540, rs.format.bgr8, 30)
    else:
        config.enable_stream(rs.stream.color, 0, 0, rs.format.bgr8, 30)
    pipeline.start(config)
    try:
        for _ in range(3):
            # Wait for a coherent pair of frames: depth and color
            frames = pipeline.wait_for_frames()
            depth_frame = frames.get_depth_frame()
            color_frame = frames.get_color_frame()
            if not depth_frame or not color_frame:
                continue
            # Convert images to numpy arrays
            depth_image = np.asanyarray(depth_frame.get_data())
            color_image = np.asanyarray(color_frame.get_data())
            # Apply colormap on depth image (image must be converted to 8-bit per pixel first)
            depth_colormap = cv2.applyColorMap(cv2.convertScaleAbs(depth_image, alpha=0.03), cv2.COLORMAP_JET)
            depth_colormap_dim = depth_colormap.shape
            color_colormap_dim = color_image.shape
            # If depth and color resolutions are different, resize color image to match depth image for display
            if depth_colormap_dim != color_colormap_dim:
                resized_color_image = cv2.resize(color_image, dsize=(depth_colormap_dim[1], depth_colormap_dim[0]),
                                                 interpolation=cv2.INTER_AREA)  # fmt: skip
                images = np.hstack((resized_color_image, depth_colormap))
            else:
                images = np.hstack((color_image, depth_colormap))
    finally:
        pipeline.stop()
    return {"viewer": list(images.shape), "viewer_color": list(color_image.shape), "product_line": device_product_line}


def align_depth2color(out_path: str) -> dict:
    # ---- align-depth2color.py
    pipeline = rs.pipeline(endpoint=ENDPOINT)  # with a RealSense: rs.pipeline()
    config = rs.config()
    config.enable_stream(rs.stream.depth, 0, 0, rs.format.z16, 30)
    config.enable_stream(rs.stream.color, 0, 0, rs.format.bgr8, 30)
    profile = pipeline.start(config)

    # Getting the depth sensor's depth scale
    depth_sensor = profile.get_device().first_depth_sensor()
    depth_scale = depth_sensor.get_depth_scale()

    # We will be removing the background of objects more than clipping_distance_in_meters meters away
    clipping_distance_in_meters = 1  # 1 meter
    clipping_distance = clipping_distance_in_meters / depth_scale

    # Create an align object: the "align_to" is the stream type to which we plan to align depth frames.
    align_to = rs.stream.color
    align = rs.align(align_to)
    depth_profile = profile.get_stream(rs.stream.depth).as_video_stream_profile()
    color_profile = profile.get_stream(rs.stream.color).as_video_stream_profile()
    extrinsics = depth_profile.get_extrinsics_to(color_profile)
    try:
        for _ in range(3):
            # Get frameset of color and depth
            frames = pipeline.wait_for_frames()
            # Align the depth frame to color frame
            aligned_frames = align.process(frames)
            # Get aligned frames
            aligned_depth_frame = aligned_frames.get_depth_frame()
            color_frame = aligned_frames.get_color_frame()
            # Validate that both frames are valid
            if not aligned_depth_frame or not color_frame:
                continue
            depth_image = np.asanyarray(aligned_depth_frame.get_data())
            color_image = np.asanyarray(color_frame.get_data())
            # Remove background - Set pixels further than clipping_distance to grey
            grey_color = 153
            depth_image_3d = np.dstack((depth_image, depth_image, depth_image))
            bg_removed = np.where((depth_image_3d > clipping_distance) | (depth_image_3d <= 0), grey_color, color_image)
            # Render images
            depth_colormap = cv2.applyColorMap(cv2.convertScaleAbs(depth_image, None, 0.5, 0), cv2.COLORMAP_JET)
            images = np.hstack((bg_removed, depth_colormap))
    finally:
        pipeline.stop()
    np.savez(out_path, aligned=depth_image, stamp_ns=aligned_depth_frame.get_stamp_ns(), color=color_image,
             rotation=np.array(extrinsics.rotation), translation=np.array(extrinsics.translation),
             fps=depth_profile.fps())  # fmt: skip
    return {"aligned": list(depth_image.shape), "images": list(images.shape), "color_fps": color_profile.fps()}


if __name__ == "__main__":
    if len(sys.argv) > 3 and sys.argv[3] == "color":
        print(json.dumps({**opencv_viewer(), **align_depth2color(sys.argv[4])}))
    else:
        print(json.dumps(main()))
