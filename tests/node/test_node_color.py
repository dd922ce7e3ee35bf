"""The colour stream as a stock ROS 2 and a recording see it: a node (``topic_profile: realsense``, ``outputs.color``)
looks at a red plane left of x = 0 and a blue one right of it, both 1 m in front of the camera; an independent Cyclone
DDS reader (its own IDL, tests/node/ros2_idl.py) on a reliable and on a best-effort subscription receives the colour
image, its camera_info and the depth aligned to it; the MCAP's /tf_static is realsense2_camera's tree for the colour
frames; the colours are where the pinhole geometry written out here puts them; the registered depth is the plane's
depth seen from the RGB camera, with holes only where the depth camera does not see.

Everything expected is computed here from the colour camera's calibration (the sensor file's ``color:``), not with
dds_model's colour code.
"""

import math
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from cyclonedds.domain import Domain, DomainParticipant
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from mcap.reader import make_reader

from dds_model.base.conventions import quaternion_xyzw_to_matrix
from dds_model.config import load_sensor, save_sensor
from dds_node import wire as w
from tests.conftest import KINECT, ROOT, small_kinect
from tests.node.ros2_idl import CameraInfo, Image
from tests.node.test_node_ros2 import DEFAULT_QOS, LOOPBACK_XML, SENSOR_QOS, stamp_ns
from tests.node.test_node_ros2 import DOMAIN_ID as ROS2_TEST_DOMAIN_ID

DDS = Path(sys.executable).with_name("dds")
STARTUP_S = 90.0  # the node imports torch and Mitsuba and builds its renderer first; the machine is shared
PLANE_M = 1.0  # both planes' depth: the colour camera's 25 mm offset is 3 colour pixels there at 160 x 120
DOMAIN_ID = 200 + random.Random(os.getpid()).randrange(0, 30)  # apart from test_node_ros2's domains (40 .. 199)
XML = LOOPBACK_XML.replace(f'<Domain id="{ROS2_TEST_DOMAIN_ID}"', f'<Domain id="{DOMAIN_ID}"')
TOPICS = {"color": ("rt/camera/camera/color/image_raw", Image),
          "info": ("rt/camera/camera/color/camera_info", CameraInfo),
          "registered": ("rt/camera/camera/aligned_depth_to_color/image_raw", Image),
          "registered_info": ("rt/camera/camera/aligned_depth_to_color/camera_info", CameraInfo)}  # fmt: skip
RED, BLUE = (1.0, 0.0, 0.0), (0.0, 0.0, 1.0)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A 160 x 120 Kinect with its RGB camera (scaled with it) before the two planes, 4 fps, ROS 2 DDS + MCAP: what a
    reliable and a best-effort reader got, and the recording."""
    d = tmp_path_factory.mktemp("color")
    sensor = small_kinect(load_sensor(KINECT), 4, z_min_m=0.6, z_max_m=2.0)
    save_sensor(sensor, d / "small.yaml")
    planes = [{"name": name, "primitive": "plane", "size": [10.0, 20.0], "pose": {"translation": [x, 0.0, PLANE_M]},
               "material": {"color": list(rgb)}}
              for name, x, rgb in (("red", -5.0, RED), ("blue", 5.0, BLUE))]  # fmt: skip
    (d / "planes.yaml").write_text(yaml.safe_dump({"objects": planes}))
    launch = {"sensor": str(d / "small.yaml"), "scene": str(d / "planes.yaml"), "fps": 4.0, "status_period_s": 0.5,
              "topic_profile": "realsense", "trajectory": {"kind": "static"},
              "outputs": {"ir": False, "color": True, "zenoh": {"enabled": False},
                          "ros2": {"domain_id": DOMAIN_ID, "peers": ["127.0.0.1"]},
                          "mcap": {"path": str(d / "rec.mcap")}}}  # fmt: skip
    (d / "launch.yaml").write_text(yaml.safe_dump(launch))
    domain = Domain(DOMAIN_ID, XML)
    dp = DomainParticipant(DOMAIN_ID)
    readers = {}
    for key, (name, idl) in TOPICS.items():
        topic = Topic(dp, name, idl, qos=SENSOR_QOS)  # one Topic per name; each reader asks its own QoS
        for qos_name, qos in (("best_effort", SENSOR_QOS), ("reliable", DEFAULT_QOS)):
            readers[key, qos_name] = DataReader(dp, topic, qos=qos)
    got = {k: [] for k in readers}
    log = open(d / "node.log", "w")  # noqa: SIM115 - closed below
    node = subprocess.Popen([str(DDS), "node", "--launch", str(d / "launch.yaml")], cwd=ROOT, stdout=log,
                            stderr=subprocess.STDOUT, start_new_session=True)  # fmt: skip
    try:
        deadline = time.monotonic() + STARTUP_S
        while min(len(v) for v in got.values()) < 3:
            assert node.poll() is None, (d / "node.log").read_text()
            assert time.monotonic() < deadline, ({k: len(v) for k, v in got.items()}, (d / "node.log").read_text())
            for k, r in readers.items():
                got[k] += [s for s in r.take(16) if type(s).__name__ != "InvalidSample"]
            time.sleep(0.02)
    finally:
        if node.poll() is None:
            node.send_signal(signal.SIGTERM)
        rc = node.wait(60)
        log.close()
        dp.__del__()
        domain.__del__()
    return {"dir": d, "rc": rc, "got": got, "sensor": sensor, "log": (d / "node.log").read_text()}


def recorded(run) -> dict[str, dict[int, object]]:
    """The MCAP's messages by topic and stamp (the last /tf_static under stamp 0)."""
    out: dict[str, dict[int, object]] = {}
    with open(run["dir"] / "rec.mcap", "rb") as fh:
        for schema, channel, rec in make_reader(fh).iter_messages():
            msg = w.deserialize(rec.data, schema.name)
            if channel.topic == "/tf_static":
                st = 0
            else:
                st = stamp_ns(msg.transforms[0].header if schema.name == w.TF_MESSAGE else msg.header)
            out.setdefault(channel.topic, {})[st] = msg
    return out


def test_reliable_and_best_effort_readers_get_colour_its_camera_info_and_the_aligned_depth(run):
    assert run["rc"] == 0, run["log"]
    c = run["sensor"].color
    for qos in ("best_effort", "reliable"):
        by = {k: {stamp_ns(s.header): s for s in run["got"][k, qos]} for k in TOPICS}
        common = set.intersection(*(set(v) for v in by.values()))
        assert common, (qos, {k: sorted(v) for k, v in by.items()})
        for st in common:
            img, info, reg, reg_info = (by[k][st] for k in TOPICS)
            assert (img.width, img.height, img.encoding, img.step) == (c.width_px, c.height_px, "rgb8", 3 * c.width_px)
            assert (reg.width, reg.height, reg.encoding, reg.step) == (c.width_px, c.height_px, "16UC1", 2 * c.width_px)
            frames = {m.header.frame_id for m in (img, info, reg, reg_info)}
            assert frames == {"camera_color_optical_frame"}
            for cam in (info, reg_info):  # the colour camera's calibration, not the depth camera's
                assert list(cam.k) == [c.fx_px, 0.0, c.cx_px, 0.0, c.fy_px, c.cy_px, 0.0, 0.0, 1.0]
                assert (cam.width, cam.height, cam.distortion_model) == (c.width_px, c.height_px, "plumb_bob")
            assert len(bytes(img.data)) == 3 * c.width_px * c.height_px


def rpy_quaternion_xyzw(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """tf2's Quaternion::setRPY (fixed axes x, y, z)."""
    cr, sr, cp, sp, cy, sy = (f(a / 2) for a in (roll, pitch, yaw) for f in (math.cos, math.sin))
    return np.array([sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy,
                     cr * cp * cy + sr * sp * sy])  # fmt: skip


def test_the_recorded_tf_tree_is_realsense2_cameras_for_the_colour_frames(run):
    """realsense2_camera 4.x (base_realsense_node.cpp, calcAndAppendTransformMsgs): camera_link -> camera_color_frame
    with the colour-to-depth extrinsics' translation in camera_link's axes (optical (x, y, z) -> (z, -x, -y)) and
    the rotation O R O^-1 (identity here), then camera_color_frame -> camera_color_optical_frame with
    setRPY(-pi/2, 0, -pi/2)."""
    (static,) = recorded(run)["/tf_static"].values()
    links = {(x.header.frame_id, x.child_frame_id): x.transform for x in static.transforms}
    assert {
        ("camera_link", "camera_color_frame"),
        ("camera_color_frame", "camera_color_optical_frame"),
        ("camera_link", "camera_depth_frame"),
        ("camera_depth_frame", "camera_depth_optical_frame"),
    } <= set(links)
    tx, ty, tz = run["sensor"].color.translation_m  # the colour camera's centre in the depth optical frame
    body = links["camera_link", "camera_color_frame"]
    assert np.allclose([body.translation.x, body.translation.y, body.translation.z], [tz, -tx, -ty])
    assert np.allclose([body.rotation.x, body.rotation.y, body.rotation.z, body.rotation.w], [0, 0, 0, 1])
    optical = links["camera_color_frame", "camera_color_optical_frame"]
    q = [optical.rotation.x, optical.rotation.y, optical.rotation.z, optical.rotation.w]
    assert np.allclose(q, rpy_quaternion_xyzw(-math.pi / 2, 0.0, -math.pi / 2)) and not any(
        (optical.translation.x, optical.translation.y, optical.translation.z))  # fmt: skip
    # The colour optical frame's z axis is camera_link's x (both look forward), its origin 25 mm to camera_link's right.
    r = quaternion_xyzw_to_matrix(q)
    assert np.allclose(r @ [0, 0, 1], [1, 0, 0]) and np.allclose(r @ [1, 0, 0], [0, -1, 0])


def colour_pixels_on_the_planes(run):
    """(u, v) grids of the colour image, and where each pixel's ray meets the planes (z = PLANE_M) in the depth
    camera's optical frame: the colour camera sits at its translation there (no rotation in this sensor)."""
    c = run["sensor"].color
    assert not any(c.rotation_rpy_deg)
    v, u = np.indices((c.height_px, c.width_px), dtype=np.float64)
    tx, ty, tz = c.translation_m
    x = (u - c.cx_px) / c.fx_px * (PLANE_M - tz) + tx
    y = (v - c.cy_px) / c.fy_px * (PLANE_M - tz) + ty
    return u, v, x, y


def test_the_colour_image_has_each_planes_colour_where_the_geometry_puts_it(run):
    msgs = recorded(run)
    st = max(msgs["/camera/camera/color/image_raw"])
    rgb = w.image_to_array(msgs["/camera/camera/color/image_raw"][st]).astype(int)
    u, v, x, _ = colour_pixels_on_the_planes(run)
    red, blue = x < -0.004, x > 0.004  # 4 mm (half a colour pixel at 1 m) either side of the seam at x = 0
    assert red.sum() > 0.3 * x.size and blue.sum() > 0.3 * x.size
    # The seam is not at the principal point: the camera is 25 mm right of the depth camera, 3 pixels.
    c = run["sensor"].color
    assert (blue & (u < c.cx_px - 2)).any()
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    assert (g == 0).all()  # neither plane reflects green
    assert (r[red] > 100).all() and (b[red] == 0).all(), np.argwhere(red & ((r <= 100) | (b > 0)))[:5]
    assert (b[blue] > 100).all() and (r[blue] == 0).all(), np.argwhere(blue & ((b <= 100) | (r > 0)))[:5]


def test_the_registered_depth_is_the_planes_depth_from_the_rgb_camera_with_holes_only_outside_the_depth_view(run):
    msgs = recorded(run)
    s, c = run["sensor"], run["sensor"].color
    st = max(msgs["/camera/camera/aligned_depth_to_color/image_raw"])
    reg = w.image_to_array(msgs["/camera/camera/aligned_depth_to_color/image_raw"][st]).astype(np.int64)
    depth = w.image_to_array(msgs["/camera/camera/depth/image_rect_raw"][st])
    assert reg.shape == (c.height_px, c.width_px) and depth.shape == (s.height_px, s.width_px)
    # The plane's depth from the RGB camera: PLANE_M less its z offset (0 here), to the Kinect's disparity lattice
    # (2 to 3 mm steps at 1 m) in the median; single pixels carry the depth image's own noise, no more.
    want_mm = (PLANE_M - c.translation_m[2]) * 1000.0
    valid = reg > 0
    noise_mm = np.abs(depth[depth > 0].astype(np.int64) - want_mm).max()
    assert valid.mean() > 0.5 and abs(np.median(reg[valid]) - want_mm) <= 3, np.median(reg[valid])
    assert np.abs(reg[valid] - want_mm).max() <= noise_mm < 0.05 * want_mm
    # Where the depth camera sees each colour pixel's point (pinhole, written out): the depth at that pixel and its
    # 8 neighbours decides, so that the rounding at a valid region's edge is not graded.
    u, v, x, y = colour_pixels_on_the_planes(run)
    ui = np.rint(x / PLANE_M * s.fx_px + s.cx_px).astype(int)
    vi = np.rint(y / PLANE_M * s.fy_px + s.cy_px).astype(int)
    pad = 2  # outside the image is "not seen"; a point far outside lands on the padding
    padded = np.pad(depth > 0, pad, constant_values=False)
    rows, cols = (np.clip(i + pad, 1, n + 2 * pad - 2) for i, n in ((vi, s.height_px), (ui, s.width_px)))
    near = np.stack([padded[rows + dv, cols + du] for dv in (-1, 0, 1) for du in (-1, 0, 1)])
    seen, unseen = near.all(axis=0), ~near.any(axis=0)
    assert seen.sum() > 0.5 * seen.size and unseen.any()  # the colour camera sees wider than the depth camera
    assert valid[seen].all(), np.argwhere(seen & ~valid)[:5]
    # ... and its value is the depth of one of those pixels: the right depth went to the right place.
    padded_mm = np.pad(depth, pad)
    around = np.stack([padded_mm[rows + dv, cols + du] for dv in (-1, 0, 1) for du in (-1, 0, 1)])
    assert (around == reg[None]).any(axis=0)[seen].all()
    assert not valid[unseen].any(), np.argwhere(unseen & valid)[:5]
