"""The node's ROS 2 messages: pure builders, checked field by field and through a CDR round trip."""

from __future__ import annotations

import numpy as np
import pytest

from dds_model.base.conventions import DEPTH_FRAME_ID, IR_PNG_SCALE, quaternion_xyzw_to_matrix, rpy_deg_to_matrix
from dds_model.config import load_sensor
from dds_node import messages as m
from dds_node import wire as w
from tests.conftest import KINECT, small_kinect

STAMP = 1_700_000_123_456_789_012


@pytest.fixture(scope="module")
def sensor():
    return small_kinect(load_sensor(KINECT), 4)


def depth_ramp(h=120, w=160):
    d = (np.arange(h * w, dtype=np.int64).reshape(h, w) % 4000 + 400).astype(np.uint16)
    d[0, :5] = 0
    d[-1, -1] = 65535
    return d


def round_trip(msg, typename):
    data = w.serialize(msg, typename)
    assert data[:4] == b"\x00\x01\x00\x00"  # CDR little-endian encapsulation header
    return w.deserialize(data, typename)


def test_depth_image_fields_and_round_trip():
    d = depth_ramp()
    back = round_trip(m.depth_image(d, STAMP), w.IMAGE)
    assert (back.height, back.width) == (120, 160)
    assert back.encoding == "16UC1" and back.is_bigendian == 0 and back.step == 2 * 160
    assert back.header.frame_id == DEPTH_FRAME_ID == "camera_depth_optical_frame"
    assert m.stamp_to_ns(back.header.stamp) == STAMP
    assert back.header.stamp.sec == STAMP // 10**9 and back.header.stamp.nanosec == STAMP % 10**9
    assert len(back.data) == 2 * d.size
    # Little-endian millimetres, row-major: the first pixel's two bytes, then the whole image.
    assert bytes(back.data[:2]) == int(d[0, 0]).to_bytes(2, "little")
    out = w.image_to_array(back)
    assert out.dtype == np.uint16 and np.array_equal(out, d)
    assert out[0, 0] == 0 and out[-1, -1] == 65535  # invalid stays 0, the top of the range survives


def test_image_to_array_reads_big_endian_and_rejects_other_encodings():
    d = depth_ramp(4, 6)
    msg = m.depth_image(d, 0)
    big = m._T[w.IMAGE](header=msg.header, height=4, width=6, encoding="16UC1", is_bigendian=1, step=12,
                        data=np.ascontiguousarray(d, dtype=">u2").view(np.uint8).reshape(-1))  # fmt: skip
    assert np.array_equal(w.image_to_array(big), d)
    bgr = m._T[w.IMAGE](header=msg.header, height=4, width=6, encoding="bgr8", is_bigendian=0, step=18,
                        data=np.zeros(72, np.uint8))  # fmt: skip
    with pytest.raises(ValueError, match="encoding"):
        w.image_to_array(bgr)
    short_rgb = m._T[w.IMAGE](header=msg.header, height=4, width=6, encoding="rgb8", is_bigendian=0, step=12,
                              data=np.zeros(48, np.uint8))  # fmt: skip
    with pytest.raises(ValueError, match="step 12"):
        w.image_to_array(short_rgb)
    bad_step = m._T[w.IMAGE](header=msg.header, height=4, width=6, encoding="16UC1", is_bigendian=0, step=10,
                             data=msg.data)  # fmt: skip
    with pytest.raises(ValueError, match="step"):
        w.image_to_array(bad_step)


def test_depth_image_rejects_float_or_3d_input():
    with pytest.raises(ValueError, match="uint16"):
        m.depth_image(np.zeros((4, 4), np.float32), 0)
    with pytest.raises(ValueError, match="uint16"):
        m.depth_image(np.zeros((1, 4, 4), np.uint16), 0)


def test_ir_image_is_mono16_of_the_scaled_intensity():
    ir = np.array([[0.0, 0.5], [1.25, 70.0]], dtype=np.float32)
    back = round_trip(m.ir_image(ir, STAMP), w.IMAGE)
    assert back.encoding == "mono16" and back.step == 4
    expect = np.clip(np.rint(ir * IR_PNG_SCALE), 0, 65535).astype(np.uint16)
    assert np.array_equal(w.image_to_array(back), expect)


def test_camera_info_matches_the_sensor_and_the_image(sensor):
    info = round_trip(m.camera_info(sensor, STAMP), w.CAMERA_INFO)
    img = m.depth_image(np.zeros((sensor.height_px, sensor.width_px), np.uint16), STAMP)
    assert info.header.frame_id == img.header.frame_id and info.header.stamp == img.header.stamp
    assert (info.width, info.height) == (img.width, img.height) == (160, 120)
    assert info.distortion_model == "plumb_bob" and np.array_equal(info.d, np.zeros(5))
    fx, fy, cx, cy = sensor.fx_px, sensor.fy_px, sensor.cx_px, sensor.cy_px
    assert np.allclose(info.k.reshape(3, 3), [[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    assert np.allclose(info.r.reshape(3, 3), np.eye(3))
    assert np.allclose(info.p.reshape(3, 4), [[fx, 0, cx, 0], [0, fy, cy, 0], [0, 0, 1, 0]])


def test_point_cloud_back_projects_through_the_intrinsics(sensor):
    d = np.zeros((sensor.height_px, sensor.width_px), np.uint16)
    d[10, 20] = 1500
    d[100, 150] = 800
    back = round_trip(m.point_cloud(d, sensor, STAMP), w.POINT_CLOUD2)
    assert (back.height, back.width, back.point_step, back.row_step) == (120, 160, 12, 12 * 160)
    assert [f.name for f in back.fields] == ["x", "y", "z"] and [f.offset for f in back.fields] == [0, 4, 8]
    assert all(f.datatype == m._T["sensor_msgs/msg/PointField"].FLOAT32 and f.count == 1 for f in back.fields)
    assert not back.is_dense
    xyz = m.point_cloud_to_xyz(back)
    for (v, u), z in (((10, 20), 1.5), ((100, 150), 0.8)):
        want = [(u - sensor.cx_px) * z / sensor.fx_px, (v - sensor.cy_px) * z / sensor.fy_px, z]
        assert np.allclose(xyz[v, u], want, atol=1e-6)
    assert np.isnan(xyz[0, 0]).all() and np.isfinite(xyz).all(axis=-1).sum() == 2


def test_tf_static_is_the_rep103_optical_rotation():
    msg = round_trip(m.tf_static(STAMP, world_z_up=False), w.TF_MESSAGE)
    body, t = msg.transforms
    # realsense2_camera's layout: camera_link -> camera_depth_frame (same place, same axes) -> the optical frame.
    assert (body.header.frame_id, body.child_frame_id) == ("camera_link", "camera_depth_frame")
    b, bt = body.transform.rotation, body.transform.translation
    assert (b.x, b.y, b.z, b.w, bt.x, bt.y, bt.z) == (0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)
    assert t.header.frame_id == "camera_depth_frame" and t.child_frame_id == DEPTH_FRAME_ID
    q = t.transform.rotation
    r = quaternion_xyzw_to_matrix([q.x, q.y, q.z, q.w])
    # Optical z (forward) is the link's x, optical x (right) the link's -y, optical y (down) the link's -z.
    assert np.allclose(r @ [0, 0, 1], [1, 0, 0]) and np.allclose(r @ [1, 0, 0], [0, -1, 0])
    assert np.allclose(r, m.link_to_optical_matrix())


def test_world_is_z_up_above_the_y_down_scene():
    _, link, world = round_trip(m.tf_static(STAMP), w.TF_MESSAGE).transforms
    assert link.child_frame_id == DEPTH_FRAME_ID
    assert (world.header.frame_id, world.child_frame_id) == ("world", "scene")
    q = world.transform.rotation
    r = quaternion_xyzw_to_matrix([q.x, q.y, q.z, q.w])  # scene axes in world coordinates
    # The scene's up (-y) is the world's +z (REP 103); its forward (+z, where a camera at the origin looks) is +x.
    assert np.allclose(r @ [0, -1, 0], [0, 0, 1]) and np.allclose(r @ [0, 0, 1], [1, 0, 0])
    assert np.allclose(np.linalg.det(r), 1.0)
    assert m.pose_parent_frame(True) == "scene" and m.pose_parent_frame(False) == "world"


def test_tf_pose_composes_back_to_the_camera_pose():
    rot, trans = rpy_deg_to_matrix([10.0, -20.0, 35.0]), np.array([0.3, -0.1, 1.2])
    (t,) = round_trip(m.tf_pose(rot, trans, STAMP), w.TF_MESSAGE).transforms
    assert t.header.frame_id == "scene" and t.child_frame_id == "camera_link"
    q = t.transform.rotation
    world_link = quaternion_xyzw_to_matrix([q.x, q.y, q.z, q.w])
    assert np.allclose(world_link @ m.link_to_optical_matrix(), rot, atol=1e-9)
    tr = t.transform.translation
    assert np.allclose([tr.x, tr.y, tr.z], trans)


def test_diagnostics_warn_when_slower_than_the_target():
    ok = round_trip(m.diagnostics(m.RateReport(30.0, 29.9, 100, 0), STAMP), w.DIAGNOSTIC_ARRAY).status[0]
    slow = round_trip(m.diagnostics(m.RateReport(30.0, 0.3, 100, 99), STAMP), w.DIAGNOSTIC_ARRAY).status[0]
    assert ok.level == 0 and slow.level == 1
    assert {kv.key: kv.value for kv in slow.values}["achieved_fps"] == "0.300"


def test_frame_messages_order_topics_and_shared_stamp(sensor):
    d = depth_ramp()
    ir = np.ones(d.shape, np.float32)
    out = m.frame_messages(d, ir, sensor, STAMP, "/robot/cam", pointcloud=True, pose=(np.eye(3), np.zeros(3)))
    assert [o.topic for o in out] == ["/robot/cam/depth/camera_info", "/robot/cam/depth/image_rect_raw",
                                      "/robot/cam/ir/camera_info", "/robot/cam/ir/image_raw",
                                      "/robot/cam/depth/points", "/tf"]  # fmt: skip
    ir_info = w.deserialize(out[2].data, w.CAMERA_INFO)  # the IR image's calibration is the depth image's
    assert (ir_info.width, ir_info.height) == (d.shape[1], d.shape[0]) and out[2].data == out[0].data
    for o in out:
        msg = w.deserialize(o.data, o.typename)
        stamp = msg.transforms[0].header.stamp if o.typename == w.TF_MESSAGE else msg.header.stamp
        assert m.stamp_to_ns(stamp) == STAMP
    bare = m.frame_messages(d, None, sensor, STAMP, "/")
    assert [o.topic for o in bare] == ["/depth/camera_info", "/depth/image_rect_raw"]


def test_the_realsense_layout_has_realsense2_cameras_names_mono8_infra1_and_its_frames(sensor):
    d = depth_ramp()
    ir = np.linspace(0.0, 0.2, d.size, dtype=np.float32).reshape(d.shape)  # past 0.1275: clamped at 255
    layout = w.TOPIC_LAYOUTS["realsense"]
    out = m.frame_messages(d, ir, sensor, STAMP, "/camera", pointcloud=True, layout=layout)
    assert [o.topic for o in out] == ["/camera/camera/depth/camera_info", "/camera/camera/depth/image_rect_raw",
                                      "/camera/camera/infra1/camera_info", "/camera/camera/infra1/image_rect_raw",
                                      "/camera/camera/depth/color/points"]  # fmt: skip
    img = w.deserialize(out[3].data, w.IMAGE)
    assert (img.encoding, img.step, img.header.frame_id) == ("mono8", d.shape[1], "camera_infra1_optical_frame")
    # The Kinect's 10-bit counts / 4 at the shipped preset's 8000 counts per unit, round(I x 2000), of the mono16
    # image's round(I x 1000): what the openni layout's client y8 gives.
    want = np.clip(np.rint(np.rint(ir.astype(np.float64) * IR_PNG_SCALE) * 8000 / 4 / IR_PNG_SCALE), 0, 255)
    assert np.array_equal(w.image_to_array(img), want.astype(np.uint8))
    assert 0 < (want == 255).mean() < 0.5  # the bright end saturates, as the device's spots do
    info = w.deserialize(out[2].data, w.CAMERA_INFO)
    assert info.header.frame_id == "camera_infra1_optical_frame" and list(info.k) == list(
        w.deserialize(out[0].data, w.CAMERA_INFO).k)  # fmt: skip
    frames = {(t.header.frame_id, t.child_frame_id) for t in m.tf_static(STAMP, False, layout).transforms}
    assert frames == {("camera_link", "camera_depth_frame"), ("camera_depth_frame", "camera_depth_optical_frame"),
                      ("camera_link", "camera_infra1_frame"),
                      ("camera_infra1_frame", "camera_infra1_optical_frame")}  # fmt: skip


def color_sensor(sensor, rpy=(0.0, 0.0, 0.0)):
    import dataclasses

    return sensor.replace(color=dataclasses.replace(sensor.color, enabled=True, rotation_rpy_deg=rpy))


def test_rgb_image_is_rgb8_with_three_bytes_a_pixel():
    rgb = np.zeros((3, 5, 3), np.uint8)
    rgb[0, 0] = (255, 0, 0)
    rgb[2, 4] = (1, 2, 3)
    back = round_trip(m.rgb_image(rgb, STAMP, "camera_rgb_optical_frame"), w.IMAGE)
    assert (back.encoding, back.step, back.height, back.width) == ("rgb8", 15, 3, 5)
    assert bytes(back.data[:3]) == b"\xff\x00\x00" and bytes(back.data[-3:]) == b"\x01\x02\x03"  # R G B, row-major
    assert np.array_equal(w.image_to_array(back), rgb)
    with pytest.raises(ValueError, match="uint8"):
        m.rgb_image(np.zeros((3, 5), np.uint8), 0, "f")


@pytest.mark.parametrize(("profile", "names"), [
    ("openni", ["rgb/camera_info", "rgb/image_raw", "depth_registered/camera_info", "depth_registered/image_raw",
                "camera_rgb_optical_frame"]),
    ("realsense", ["camera/color/camera_info", "camera/color/image_raw", "camera/aligned_depth_to_color/camera_info",
                   "camera/aligned_depth_to_color/image_raw", "camera_color_optical_frame"]),
])  # fmt: skip
def test_colour_and_registered_depth_follow_the_cameras_calibration_in_its_frame(sensor, profile, names):
    """openni_launch's and realsense2_camera's names; camera_info before each image; the colour camera's own K."""
    s = color_sensor(sensor)
    c = s.color
    d = depth_ramp()
    rgb = np.full((c.height_px, c.width_px, 3), 7, np.uint8)
    registered = np.full((c.height_px, c.width_px), 1234, np.uint16)
    layout = w.TOPIC_LAYOUTS[profile]
    out = m.frame_messages(d, None, s, STAMP, "/cam", layout=layout, rgb=rgb, registered_mm=registered)
    assert [o.topic for o in out[2:]] == [f"/cam/{n}" for n in names[:4]]
    info = w.deserialize(out[2].data, w.CAMERA_INFO)
    assert info.header.frame_id == names[4] and (info.width, info.height) == (c.width_px, c.height_px)
    assert list(info.k) == [c.fx_px, 0.0, c.cx_px, 0.0, c.fy_px, c.cy_px, 0.0, 0.0, 1.0]
    assert list(info.p) == [c.fx_px, 0.0, c.cx_px, 0.0, 0.0, c.fy_px, c.cy_px, 0.0, 0.0, 0.0, 1.0, 0.0]
    assert info.distortion_model == "plumb_bob" and not any(info.d)
    assert out[4].data == out[2].data  # the registered depth's calibration is the colour camera's
    color_img, reg_img = w.deserialize(out[3].data, w.IMAGE), w.deserialize(out[5].data, w.IMAGE)
    assert (color_img.encoding, reg_img.encoding) == ("rgb8", "16UC1")
    assert color_img.header.frame_id == reg_img.header.frame_id == names[4]
    assert np.array_equal(w.image_to_array(reg_img), registered) and np.array_equal(w.image_to_array(color_img), rgb)
    assert all(m.stamp_to_ns(w.deserialize(o.data, o.typename).header.stamp) == STAMP for o in out)


def chain_pose(tf_msg, frame: str, root: str = "camera_link"):
    """(R, t) of ``frame`` in ``root``, composed from the message's links by hand."""
    links = {x.child_frame_id: x for x in tf_msg.transforms}
    r, t = np.eye(3), np.zeros(3)
    while frame != root:
        x = links[frame]
        q, v = x.transform.rotation, x.transform.translation
        rq = quaternion_xyzw_to_matrix([q.x, q.y, q.z, q.w])
        r, t = rq @ r, rq @ t + np.array([v.x, v.y, v.z])
        frame = x.header.frame_id
    return r, t


@pytest.mark.parametrize("rpy", [(0.0, 0.0, 0.0), (1.5, -2.0, 3.0)])
def test_tf_static_places_the_colour_camera_at_its_extrinsics(sensor, rpy):
    """camera_link -> camera_color_frame -> camera_color_optical_frame (realsense2_camera's): a point p in the colour
    optical frame is, in camera_link, O (R p + t), O the optical axes in camera_link's (x forward, y left, z up)."""
    s = color_sensor(sensor, rpy)
    layout = w.TOPIC_LAYOUTS["realsense"]
    msg = m.tf_static(STAMP, True, layout, s.color)
    frames = {(x.header.frame_id, x.child_frame_id) for x in msg.transforms}
    assert {("camera_link", "camera_color_frame"), ("camera_color_frame", "camera_color_optical_frame")} <= frames
    optical_in_link = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # optical x = -y_link ...
    r_c, t_c = rpy_deg_to_matrix(rpy), np.array(s.color.translation_m)
    r, t = chain_pose(msg, "camera_color_optical_frame")
    for p in (np.zeros(3), np.array([0.1, -0.2, 1.5])):
        assert np.allclose(r @ p + t, optical_in_link @ (r_c @ p + t_c), atol=1e-12)
    # realsense2_camera's body frame: its translation is the extrinsics' in link axes, its axes the link's turned by
    # the colour camera's rotation (no rotation: camera_link's own); the body -> optical link is the fixed one.
    body = next(x for x in msg.transforms if x.child_frame_id == "camera_color_frame").transform
    assert np.allclose([body.translation.x, body.translation.y, body.translation.z], [0.0, -0.02503, 0.0])
    if not any(rpy):
        assert (body.rotation.x, body.rotation.y, body.rotation.z, body.rotation.w) == (0.0, 0.0, 0.0, 1.0)
    optical = next(x for x in msg.transforms if x.child_frame_id == "camera_color_optical_frame").transform.rotation
    assert (optical.x, optical.y, optical.z, optical.w) == m.LINK_TO_OPTICAL_XYZW
    assert not any("color" in x.child_frame_id for x in m.tf_static(STAMP, True, layout).transforms)  # colour off


def test_schema_text_is_the_ros2msg_definition_with_dependencies():
    text = m.schema_text(w.IMAGE)
    assert text.startswith("std_msgs/Header header\n") and "string encoding" in text and "uint8[] data" in text
    assert "MSG: std_msgs/Header" in text and "MSG: builtin_interfaces/Time" in text
    assert "MSG: sensor_msgs/RegionOfInterest" in m.schema_text(w.CAMERA_INFO)
