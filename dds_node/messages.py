"""ROS 2 messages of the virtual camera, built from numpy frames: pure functions, no transport.

Every builder returns a rosbags message object; ``dds_node.wire.serialize`` turns it into ROS 2 CDR (little endian,
with the 4-byte encapsulation header), exactly what ``ros2 bag`` and rmw implementations exchange, and ``schema_text``
gives the ``ros2msg`` definition that MCAP and Foxglove want beside it. The type names, topics and the decoding the
client shares are in ``dds_node.wire``.

Conventions (docs/formats.md): depth images are ``16UC1`` millimetres with 0 = invalid (REP 118); camera info shares
the image's stamp and frame_id (``camera_depth_optical_frame``), ``plumb_bob`` with the sensor's K and P. Point clouds
are organised (H x W), x, y, z float32 metres in the optical frame, NaN where the depth is invalid. The colour camera's
image is ``rgb8`` with its own camera_info (``ColorConfig``'s intrinsics) in its own optical frame, and the depth
registered to it is ``16UC1`` in that frame with that camera_info.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dds_model.base.conventions import DEPTH_FRAME_ID, MM_PER_M, matrix_to_quaternion_xyzw, rpy_deg_to_matrix
from dds_model.config import ColorConfig, SensorConfig
from dds_model.data.io import ir_to_u16
from dds_node.wire import (
    BYTES_PER_RGB,
    BYTES_PER_U16,
    CAMERA_INFO,
    COLOR_ENCODING,
    DEPTH_ENCODING,
    DIAGNOSTIC_ARRAY,
    IMAGE,
    IR_ENCODING,
    MONO8_ENCODING,
    POINT_CLOUD2,
    TF_MESSAGE,
    TF_TOPIC,
    TOPIC_LAYOUTS,
    TYPESTORE,
    TopicLayout,
    body_frame,
    ir_to_y8,
    resolve_topic,
    serialize,
)

_T = TYPESTORE.types

DISTORTION_MODEL = "plumb_bob"
PLUMB_BOB_COEFFS = 5  # k1, k2, t1, t2, k3
CAMERA_LINK_FRAME_ID = "camera_link"  # the device body: x forward, y left, z up (REP 103)
# The depth (IR) camera's body frame, at camera_link's origin (realsense2_camera's and openni_launch's layout:
# camera_link -> camera_depth_frame -> camera_depth_optical_frame; depthimage_to_laserscan's default output frame).
DEPTH_BODY_FRAME_ID = "camera_depth_frame"
WORLD_FRAME_ID = "world"  # REP 103: x forward, y left, z up (with world_z_up: false, the scene file's frame)
SCENE_FRAME_ID = "scene"  # the scene file's frame: y down (docs/formats.md), x right, z forward: a camera at the origin
# camera_link -> optical frame (x right, y down, z forward): the fixed REP 103 rotation, quaternion (x, y, z, w).
LINK_TO_OPTICAL_XYZW = (-0.5, 0.5, -0.5, 0.5)
# world (z up) -> scene (y down): the same rotation, since the scene's axes are an optical frame's (scene z = world x,
# scene x = world -y, scene y = world -z).
WORLD_TO_SCENE_XYZW = LINK_TO_OPTICAL_XYZW
NS_PER_S = 1_000_000_000


def stamp(stamp_ns: int):
    """builtin_interfaces/Time from integer nanoseconds (>= 0)."""
    sec, nanosec = divmod(int(stamp_ns), NS_PER_S)
    return _T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)


def stamp_to_ns(time) -> int:
    """Integer nanoseconds from a builtin_interfaces/Time."""
    return int(time.sec) * NS_PER_S + int(time.nanosec)


def header(stamp_ns: int, frame_id: str = DEPTH_FRAME_ID):
    """std_msgs/Header with the given stamp (ns) and frame_id."""
    return _T["std_msgs/msg/Header"](stamp=stamp(stamp_ns), frame_id=frame_id)


def _u16_image(image: np.ndarray, encoding: str, stamp_ns: int, frame_id: str):
    if image.ndim != 2 or image.dtype != np.uint16:
        raise ValueError(f"expected a (H, W) uint16 image, got {image.dtype} {image.shape}")
    h, w = image.shape
    data = np.ascontiguousarray(image, dtype="<u2").view(np.uint8).reshape(-1)
    return _T[IMAGE](
        header=header(stamp_ns, frame_id),
        height=h,
        width=w,
        encoding=encoding,
        is_bigendian=0,
        step=w * BYTES_PER_U16,
        data=data,
    )


def depth_image(depth_mm: np.ndarray, stamp_ns: int, frame_id: str = DEPTH_FRAME_ID):
    """sensor_msgs/Image ``16UC1`` from depth (H, W) uint16 mm, 0 = invalid; step = 2 W, little endian.

    Raises:
        ValueError: if ``depth_mm`` is not a (H, W) uint16 array.
    """
    return _u16_image(depth_mm, DEPTH_ENCODING, stamp_ns, frame_id)


def ir_image(ir: np.ndarray, stamp_ns: int, frame_id: str = DEPTH_FRAME_ID):
    """sensor_msgs/Image ``mono16`` from the IR image (H, W) float intensity, stored as round(I * IR_PNG_SCALE).

    The structured-light depth is computed in the IR camera, so the IR image shares the depth's frame and intrinsics.
    """
    return _u16_image(ir_to_u16(np.asarray(ir, dtype=np.float32)), IR_ENCODING, stamp_ns, frame_id)


def ir_image_mono8(ir: np.ndarray, stamp_ns: int, frame_id: str):
    """sensor_msgs/Image ``mono8`` from the IR image (H, W) float intensity: ``wire.ir_to_y8`` of its mono16 (the
    device's 10-bit counts / 4, clamped; the client's y8 of the mono16 image, byte for byte)."""
    image = ir_to_y8(ir_to_u16(np.asarray(ir, dtype=np.float32)))
    h, w = image.shape
    return _T[IMAGE](header=header(stamp_ns, frame_id), height=h, width=w, encoding=MONO8_ENCODING, is_bigendian=0,
                     step=w, data=np.ascontiguousarray(image).reshape(-1))  # fmt: skip


def rgb_image(rgb: np.ndarray, stamp_ns: int, frame_id: str):
    """sensor_msgs/Image ``rgb8`` from the colour image (H, W, 3) uint8 R G B; step = 3 W.

    Raises:
        ValueError: if ``rgb`` is not a (H, W, 3) uint8 array.
    """
    if rgb.ndim != 3 or rgb.shape[2] != BYTES_PER_RGB or rgb.dtype != np.uint8:
        raise ValueError(f"expected a (H, W, 3) uint8 image, got {rgb.dtype} {rgb.shape}")
    h, w = rgb.shape[:2]
    return _T[IMAGE](header=header(stamp_ns, frame_id), height=h, width=w, encoding=COLOR_ENCODING, is_bigendian=0,
                     step=w * BYTES_PER_RGB, data=np.ascontiguousarray(rgb).reshape(-1))  # fmt: skip


def camera_info(sensor: SensorConfig, stamp_ns: int, frame_id: str = DEPTH_FRAME_ID):
    """sensor_msgs/CameraInfo of the depth (IR) camera: plumb_bob with zero distortion, K and P from the sensor.

    The sensor's images are what a calibrated device reports as rectified, so D = 0, R = I and P = [K | 0].
    """
    s = sensor
    return _pinhole_info(s.width_px, s.height_px, s.fx_px, s.fy_px, s.cx_px, s.cy_px, stamp_ns, frame_id)


def color_camera_info(color: ColorConfig, stamp_ns: int, frame_id: str):
    """sensor_msgs/CameraInfo of the colour camera (in its own optical frame): plumb_bob, D = 0, K and P = [K | 0]
    from ``ColorConfig`` (the simulated colour image has no lens distortion)."""
    c = color
    return _pinhole_info(c.width_px, c.height_px, c.fx_px, c.fy_px, c.cx_px, c.cy_px, stamp_ns, frame_id)


def _pinhole_info(width: int, height: int, fx: float, fy: float, cx: float, cy: float, stamp_ns: int, frame_id: str):
    return _T[CAMERA_INFO](
        header=header(stamp_ns, frame_id),
        height=height,
        width=width,
        distortion_model=DISTORTION_MODEL,
        d=np.zeros(PLUMB_BOB_COEFFS, dtype=np.float64),
        k=np.array([fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0], dtype=np.float64),
        r=np.eye(3, dtype=np.float64).reshape(-1),
        p=np.array([fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0], dtype=np.float64),
        binning_x=0,
        binning_y=0,
        roi=_T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
    )


def point_cloud(depth_mm: np.ndarray, sensor: SensorConfig, stamp_ns: int, frame_id: str = DEPTH_FRAME_ID):
    """Organised sensor_msgs/PointCloud2 (height H, width W) of x, y, z float32 metres in the optical frame.

    Pixel (u, v) with depth z gives ((u - cx) z / fx, (v - cy) z / fy, z); invalid pixels (0 mm) are NaN, so
    ``is_dense`` is False whenever one is present.
    """
    if depth_mm.ndim != 2 or depth_mm.dtype != np.uint16:
        raise ValueError(f"expected a (H, W) uint16 depth image, got {depth_mm.dtype} {depth_mm.shape}")
    h, w = depth_mm.shape
    z = depth_mm.astype(np.float32) / np.float32(MM_PER_M)
    z[depth_mm == 0] = np.nan
    u = (np.arange(w, dtype=np.float32) - np.float32(sensor.cx_px)) / np.float32(sensor.fx_px)
    v = (np.arange(h, dtype=np.float32) - np.float32(sensor.cy_px)) / np.float32(sensor.fy_px)
    xyz = np.stack([z * u[None, :], z * v[:, None], z], axis=-1).astype("<f4")
    field = _T["sensor_msgs/msg/PointField"]
    fields = [field(name=n, offset=4 * i, datatype=field.FLOAT32, count=1) for i, n in enumerate("xyz")]
    point_step = xyz.itemsize * 3
    return _T[POINT_CLOUD2](
        header=header(stamp_ns, frame_id),
        height=h,
        width=w,
        fields=fields,
        is_bigendian=False,
        point_step=point_step,
        row_step=point_step * w,
        data=np.ascontiguousarray(xyz).view(np.uint8).reshape(-1),
        is_dense=bool(np.all(depth_mm > 0)),
    )


def point_cloud_to_xyz(msg) -> np.ndarray:
    """(H, W, 3) float32 from a PointCloud2 written by ``point_cloud``."""
    arr = np.frombuffer(np.asarray(msg.data, dtype=np.uint8).tobytes(), dtype="<f4")
    return arr.reshape(msg.height, msg.width, 3)


def _transform(parent: str, child: str, stamp_ns: int, translation, quaternion_xyzw):
    g = _T
    q = [float(v) for v in quaternion_xyzw]
    t = [float(v) for v in translation]
    return g["geometry_msgs/msg/TransformStamped"](
        header=header(stamp_ns, parent),
        child_frame_id=child,
        transform=g["geometry_msgs/msg/Transform"](
            translation=g["geometry_msgs/msg/Vector3"](x=t[0], y=t[1], z=t[2]),
            rotation=g["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
        ),
    )


def color_body_transform(color: ColorConfig) -> tuple[np.ndarray, np.ndarray]:
    """camera_link -> the colour camera's body frame: (translation (3,) metres, quaternion (x, y, z, w)).

    realsense2_camera's construction (base_realsense_node's calcAndAppendTransformMsgs, the depth camera at
    camera_link): the colour-to-depth extrinsics (p_ir = R p_color + t, ``ColorConfig``) moved from optical axes (x
    right, y down, z forward) to camera_link's (x forward, y left, z up) with the fixed rotation O whose columns are
    the optical axes in camera_link: translation O t = (t_z, -t_x, -t_y), rotation O R O^T. The body frame ->
    optical frame is then O, so camera_link -> the colour optical frame is (O t, O R), the colour camera's pose.
    """
    o = link_to_optical_matrix()
    t = o @ np.asarray(color.translation_m, dtype=np.float64)
    if not any(color.rotation_rpy_deg):
        return t, np.array([0.0, 0.0, 0.0, 1.0])
    return t, matrix_to_quaternion_xyzw(o @ rpy_deg_to_matrix(color.rotation_rpy_deg) @ o.T)


def tf_static(stamp_ns: int, world_z_up: bool = True, layout: TopicLayout = TOPIC_LAYOUTS["openni"],
              color: ColorConfig | None = None):  # fmt: skip
    """tf2_msgs/TFMessage for ``/tf_static``: camera_link -> camera_depth_frame (the same place and axes) ->
    camera_depth_optical_frame (the REP 103 rotation); when the layout puts the IR image in a frame of its own
    (realsense's infra1), camera_link -> camera_infra1_frame -> camera_infra1_optical_frame the same way (the IR
    camera is the depth camera); with ``color`` (the colour stream on), camera_link -> the colour body frame
    (``color_body_transform``) -> the layout's colour optical frame (the REP 103 rotation); and with ``world_z_up``
    world (z up) -> scene (y down), so that ``world`` is REP 103's and the scene hangs below it."""
    zero, same = (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)
    transforms = [_transform(CAMERA_LINK_FRAME_ID, DEPTH_BODY_FRAME_ID, stamp_ns, zero, same),
                  _transform(DEPTH_BODY_FRAME_ID, DEPTH_FRAME_ID, stamp_ns, zero, LINK_TO_OPTICAL_XYZW)]  # fmt: skip
    if layout.ir_frame != DEPTH_FRAME_ID:
        body = body_frame(layout.ir_frame)
        transforms += [_transform(CAMERA_LINK_FRAME_ID, body, stamp_ns, zero, same),
                       _transform(body, layout.ir_frame, stamp_ns, zero, LINK_TO_OPTICAL_XYZW)]  # fmt: skip
    if color is not None:
        body = body_frame(layout.color_frame)
        transforms += [_transform(CAMERA_LINK_FRAME_ID, body, stamp_ns, *color_body_transform(color)),
                       _transform(body, layout.color_frame, stamp_ns, zero, LINK_TO_OPTICAL_XYZW)]  # fmt: skip
    if world_z_up:
        transforms.append(_transform(WORLD_FRAME_ID, SCENE_FRAME_ID, stamp_ns, zero, WORLD_TO_SCENE_XYZW))
    return _T[TF_MESSAGE](transforms=transforms)


def pose_parent_frame(world_z_up: bool = True) -> str:
    """The frame ``/tf`` gives the camera in: the scene's own (below a z-up world), or ``world`` when that is the
    scene's frame (``world_z_up: false``, the behaviour before REP 103)."""
    return SCENE_FRAME_ID if world_z_up else WORLD_FRAME_ID


def link_to_optical_matrix() -> np.ndarray:
    """(3, 3) rotation of the optical frame in camera_link (columns: optical x, y, z in link coordinates)."""
    return np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def tf_pose(rotation: np.ndarray, translation: np.ndarray, stamp_ns: int, parent: str = SCENE_FRAME_ID):
    """tf2_msgs/TFMessage for ``/tf``: parent (the scene's frame) -> camera_link, from the camera pose.

    Args:
        rotation: (3, 3) optical frame to scene.
        translation: (3,) camera position in the scene, metres.
        stamp_ns: the frame's stamp.
        parent: the frame the pose is in (``pose_parent_frame``).
    """
    r_link = np.asarray(rotation, dtype=np.float64) @ link_to_optical_matrix().T
    q = matrix_to_quaternion_xyzw(r_link)
    return _T[TF_MESSAGE](transforms=[_transform(parent, CAMERA_LINK_FRAME_ID, stamp_ns, translation, q)])


@dataclass(frozen=True)
class RateReport:
    """What the node measured over its last reporting window."""

    target_fps: float | None  # configured rate (None when a poses file sets the pace)
    achieved_fps: float  # frames published per second over the window
    frames: int  # frames published since start
    late_frames: int  # frames that started after their scheduled time since start


def diagnostics(report: RateReport, stamp_ns: int, name: str = "dds_node: depth"):
    """diagnostic_msgs/DiagnosticArray for ``/diagnostics``: WARN when the achieved rate is below 95 % of the target."""
    status_t = _T["diagnostic_msgs/msg/DiagnosticStatus"]
    kv = _T["diagnostic_msgs/msg/KeyValue"]
    slow = report.target_fps is not None and report.achieved_fps < 0.95 * report.target_fps
    target = "stamps" if report.target_fps is None else f"{report.target_fps:.3f}"
    values = [
        kv(key="achieved_fps", value=f"{report.achieved_fps:.3f}"),
        kv(key="target_fps", value=target),
        kv(key="frames", value=str(report.frames)),
        kv(key="late_frames", value=str(report.late_frames)),
    ]
    status = status_t(
        level=status_t.WARN if slow else status_t.OK,
        name=name,
        message="rendering slower than the configured rate" if slow else "ok",
        hardware_id="dds virtual depth camera",
        values=values,
    )
    return _T[DIAGNOSTIC_ARRAY](header=header(stamp_ns, ""), status=[status])


@dataclass(frozen=True)
class Outgoing:
    """One message ready for the sinks."""

    topic: str  # full topic name, e.g. /camera/depth/image_rect_raw
    typename: str  # e.g. sensor_msgs/msg/Image
    data: bytes  # ROS 2 CDR


def frame_messages(
    depth_mm: np.ndarray,
    ir: np.ndarray | None,
    sensor: SensorConfig,
    stamp_ns: int,
    namespace: str,
    *,
    pointcloud: bool = False,
    pose: tuple[np.ndarray, np.ndarray] | None = None,
    pose_parent: str = SCENE_FRAME_ID,
    layout: TopicLayout = TOPIC_LAYOUTS["openni"],
    rgb: np.ndarray | None = None,
    registered_mm: np.ndarray | None = None,
) -> list[Outgoing]:
    """Every message of one frame, serialised, in publishing order (camera info first, so that a subscriber that gets
    an image already holds its calibration).

    Args:
        depth_mm: (H, W) uint16 millimetres, 0 = invalid.
        ir: (H, W) float IR intensity, or None for no IR image.
        sensor: the sensor (intrinsics for camera info and the point cloud).
        stamp_ns: the frame's stamp, shared by all its messages.
        namespace: e.g. "/camera".
        pointcloud: also build ``depth/points``.
        pose: optional camera pose ((3, 3) optical frame to scene, (3,) metres) for ``/tf``.
        pose_parent: the frame ``/tf`` gives the pose in (``pose_parent_frame``).
        layout: the topic names, IR encoding and IR frame (the launch file's ``topic_profile``).
        rgb: (H_c, W_c, 3) uint8 colour image, or None for no colour stream (its calibration: ``sensor.color``).
        registered_mm: (H_c, W_c) uint16 mm, the depth registered to the colour camera (with ``rgb``).
    Returns:
        Outgoing messages.
    """
    out = [
        Outgoing(
            resolve_topic(namespace, layout.depth_info),
            CAMERA_INFO,
            serialize(camera_info(sensor, stamp_ns), CAMERA_INFO),
        ),
        Outgoing(resolve_topic(namespace, layout.depth), IMAGE, serialize(depth_image(depth_mm, stamp_ns), IMAGE)),
    ]
    if ir is not None:
        # The depth image is the IR camera's (a structured-light sensor matches in its IR image): one calibration.
        same_frame = layout.ir_frame == DEPTH_FRAME_ID
        info = out[0].data if same_frame else serialize(camera_info(sensor, stamp_ns, layout.ir_frame), CAMERA_INFO)
        if layout.ir_encoding == MONO8_ENCODING:
            image = ir_image_mono8(ir, stamp_ns, layout.ir_frame)
        else:
            image = ir_image(ir, stamp_ns, layout.ir_frame)
        out.append(Outgoing(resolve_topic(namespace, layout.ir_info), CAMERA_INFO, info))
        out.append(Outgoing(resolve_topic(namespace, layout.ir), IMAGE, serialize(image, IMAGE)))
    if rgb is not None:
        # The colour image and the depth registered to it share the colour camera's calibration and frame.
        info = serialize(color_camera_info(sensor.color, stamp_ns, layout.color_frame), CAMERA_INFO)
        out.append(Outgoing(resolve_topic(namespace, layout.color_info), CAMERA_INFO, info))
        out.append(Outgoing(resolve_topic(namespace, layout.color), IMAGE,
                            serialize(rgb_image(rgb, stamp_ns, layout.color_frame), IMAGE)))  # fmt: skip
        if registered_mm is not None:
            image = depth_image(registered_mm, stamp_ns, layout.color_frame)
            out.append(Outgoing(resolve_topic(namespace, layout.registered_info), CAMERA_INFO, info))
            out.append(Outgoing(resolve_topic(namespace, layout.registered), IMAGE, serialize(image, IMAGE)))
    if pointcloud:
        msg = point_cloud(depth_mm, sensor, stamp_ns)
        out.append(Outgoing(resolve_topic(namespace, layout.points), POINT_CLOUD2, serialize(msg, POINT_CLOUD2)))
    if pose is not None:
        out.append(Outgoing(TF_TOPIC, TF_MESSAGE, serialize(tf_pose(*pose, stamp_ns, pose_parent), TF_MESSAGE)))
    return out


def schema_text(typename: str) -> str:
    """The ``ros2msg`` schema text (the message definition with its dependencies) of a type, as ros2 bag writes it."""
    return TYPESTORE.generate_msgdef(typename, ros_version=2)[0]
