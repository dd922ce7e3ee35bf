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
    rgb = m._T[w.IMAGE](header=msg.header, height=4, width=6, encoding="rgb8", is_bigendian=0, step=18,
                        data=np.zeros(72, np.uint8))  # fmt: skip
    with pytest.raises(ValueError, match="encoding"):
        w.image_to_array(rgb)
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
    ir = np.linspace(0.0, 1.2, d.size, dtype=np.float32).reshape(d.shape)  # past 1: clamped at 255
    layout = w.TOPIC_LAYOUTS["realsense"]
    out = m.frame_messages(d, ir, sensor, STAMP, "/camera", pointcloud=True, layout=layout)
    assert [o.topic for o in out] == ["/camera/camera/depth/camera_info", "/camera/camera/depth/image_rect_raw",
                                      "/camera/camera/infra1/camera_info", "/camera/camera/infra1/image_rect_raw",
                                      "/camera/camera/depth/color/points"]  # fmt: skip
    img = w.deserialize(out[3].data, w.IMAGE)
    assert (img.encoding, img.step, img.header.frame_id) == ("mono8", d.shape[1], "camera_infra1_optical_frame")
    # round(I x 255) of the mono16 image's round(I x 1000): what the openni layout's client y8 gives.
    want = np.clip(np.rint(np.rint(ir.astype(np.float64) * IR_PNG_SCALE) * 255.0 / IR_PNG_SCALE), 0, 255)
    assert np.array_equal(w.image_to_array(img), want.astype(np.uint8))
    info = w.deserialize(out[2].data, w.CAMERA_INFO)
    assert info.header.frame_id == "camera_infra1_optical_frame" and list(info.k) == list(
        w.deserialize(out[0].data, w.CAMERA_INFO).k)  # fmt: skip
    frames = {(t.header.frame_id, t.child_frame_id) for t in m.tf_static(STAMP, False, layout).transforms}
    assert frames == {("camera_link", "camera_depth_frame"), ("camera_depth_frame", "camera_depth_optical_frame"),
                      ("camera_link", "camera_infra1_frame"),
                      ("camera_infra1_frame", "camera_infra1_optical_frame")}  # fmt: skip


def test_schema_text_is_the_ros2msg_definition_with_dependencies():
    text = m.schema_text(w.IMAGE)
    assert text.startswith("std_msgs/Header header\n") and "string encoding" in text and "uint8[] data" in text
    assert "MSG: std_msgs/Header" in text and "MSG: builtin_interfaces/Time" in text
    assert "MSG: sensor_msgs/RegionOfInterest" in m.schema_text(w.CAMERA_INFO)
