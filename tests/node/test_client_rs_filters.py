"""``dds_node.client`` as pyrealsense2 without a node: the processing blocks on known images (decimation, hole filling,
threshold, disparity round trip, spatial, temporal, point cloud, align), projection against pyrealsense2's own
functions, frames and framesets, and bad arguments.

Known answers are worked out by hand from librealsense's documented behaviour (post-processing-filters.md), not read
back from the code under test. Where only librealsense can say (the spatial filter's edge-preserving smoothing), the
test feeds the same image to pyrealsense2 through a software sensor it builds itself.
"""

from __future__ import annotations

import numpy as np
import pyrealsense2 as rs2
import pytest

import dds_node.client as rs
from dds_node.wire import SampleInfo

W, H, F = 16, 12, 20.0
INTR = rs.intrinsics(W, H, (W - 1) / 2, (H - 1) / 2, F, F, rs.distortion.brown_conrady, [0.0] * 5)
T0_NS = 1_700_000_000_000_000_000


def profile(s=rs.stream.depth, fmt=rs.format.z16, intr=INTR, index=0):
    return rs.video_stream_profile(s, fmt, 30, intr, index, int(s))


def depth(img, n: int = 0, intr=INTR) -> rs.depth_frame:
    img = np.asarray(img, dtype=np.uint16)
    if intr.width != img.shape[1]:
        intr = rs.intrinsics(img.shape[1], img.shape[0], (img.shape[1] - 1) / 2, (img.shape[0] - 1) / 2, F, F)
    return rs.depth_frame(img, SampleInfo(n, T0_NS + n * 10**8, 7), profile(intr=intr))


def infrared(img, n: int = 0) -> rs.video_frame:
    return rs.video_frame(np.asarray(img, np.uint16), SampleInfo(n, T0_NS + n * 10**8, 7),
                          profile(rs.stream.infrared, rs.format.y16, index=1))  # fmt: skip


# ---- decimation: median of the non-zero pixels for magnitude 2 and 3, their mean for 4 and up


def test_decimation_by_2_takes_the_median_of_the_non_zero_pixels():
    img = np.zeros((16, 16), np.uint16)
    img[0, 0], img[0, 1], img[1, 0] = 1000, 1010, 1020  # block (0, 0): three valid, one zero -> 1010
    img[0:2, 2:4] = 1500  # block (0, 1): constant
    img[2:4, 2:4] = [[1000, 1010], [1020, 1030]]  # block (1, 1): four valid; the lower middle one
    out = rs.decimation_filter(2).process(depth(img))
    assert isinstance(out, rs.depth_frame) and (out.get_width(), out.get_height()) == (8, 8)
    data = out.get_data()
    assert (data[0, 0], data[0, 1], data[0, 2], data[1, 1]) == (1010, 1500, 0, 1010)
    intr = out.get_profile().get_intrinsics()
    assert (intr.width, intr.fx, intr.fy) == (8, F / 2, F / 2)
    assert out.get_frame_number() == 0 and out.get_timestamp() == T0_NS / 1e6


def test_decimation_by_4_takes_the_mean_of_the_non_zero_pixels():
    img = np.zeros((16, 16), np.uint16)
    img[0:4, 0:4] = [[1000, 1100, 0, 0]] * 4  # mean of the valid ones: 1050 (the zeros do not count)
    img[4:8, 0:4] = 1234
    dec = rs.decimation_filter()
    dec.set_option(rs.option.filter_magnitude, 4)
    out = dec.process(depth(img)).get_data()
    assert out.shape == (4, 4) and (out[0, 0], out[1, 0], out[2, 0]) == (1050, 1234, 0)


# ---- hole filling: 0 fill_from_left, 1 farest_from_around, 2 nearest_from_around


@pytest.mark.parametrize(("mode", "expected"), [(0, 1000), (1, 2000), (2, 1000)])
def test_hole_filling_of_a_known_hole(mode, expected):
    img = np.full((8, 8), 1000, np.uint16)
    img[:, 4:] = 2000
    img[3, 4] = 0  # left neighbour 1000, the others 2000
    out = rs.hole_filling_filter(mode).process(depth(img)).get_data()
    assert out[3, 4] == expected
    assert np.array_equal(np.delete(out.ravel(), 3 * 8 + 4), np.delete(img.ravel(), 3 * 8 + 4))


def test_threshold_zeroes_what_is_outside_the_range():
    img = np.array([[400, 500, 1000, 2000, 2001, 0]] * 2, np.uint16)
    out = rs.threshold_filter(0.5, 2.0).process(depth(img)).get_data()
    assert out.tolist() == [[0, 500, 1000, 2000, 0, 0]] * 2
    th = rs.threshold_filter()
    assert (th.get_option(rs.option.min_distance), th.get_option(rs.option.max_distance)) == pytest.approx((0.15, 4.0))


def test_disparity_transform_round_trip_and_scale():
    img = np.linspace(600, 3000, W * H).reshape(H, W).astype(np.uint16)
    img[2, 3] = 0
    disp = rs.disparity_transform(True).process(depth(img))
    assert isinstance(disp, rs.disparity_frame) and disp.get_profile().format() == rs.format.disparity32
    baseline_mm = rs.depth_sensor([]).get_option(rs.option.stereo_baseline)
    assert disp.get_baseline() == pytest.approx(baseline_mm)
    # librealsense's disparity32: f x B / z with 5 fractional bits (x 32), 0 where the depth is invalid.
    valid = img > 0
    d = disp.get_data()
    assert np.allclose(d[valid], 32 * F * baseline_mm / img[valid], rtol=1e-5) and d[2, 3] == 0
    back = rs.disparity_transform(False).process(disp)
    assert isinstance(back, rs.depth_frame) and back.get_profile().format() == rs.format.z16
    assert np.abs(back.get_data().astype(int) - img).max() <= 1


# ---- spatial and temporal


def test_spatial_keeps_a_plane_and_an_edge_and_fills_a_hole_when_asked():
    plane = np.full((H, W), 1500, np.uint16)
    plane[5, 5] = 0
    sp = rs.spatial_filter()
    assert sp.get_option(rs.option.holes_fill) == 0
    assert rs.spatial_filter().process(depth(plane)).get_data()[5, 5] == 0  # no hole filling by default
    sp.set_option(rs.option.holes_fill, 5)  # unlimited
    assert np.all(sp.process(depth(plane)).get_data() == 1500)
    step = np.full((H, W), 1000, np.uint16)
    step[:, 8:] = 2000  # a 1 m step is far above filter_smooth_delta (20): an edge, kept
    out = rs.spatial_filter().process(depth(step)).get_data()
    assert np.array_equal(out, step)


def test_spatial_matches_pyrealsense2_on_a_noisy_surface():
    rng = np.random.default_rng(0)
    img = (1500 + rng.normal(0, 5, (H, W))).astype(np.uint16)
    ours = rs.spatial_filter(0.5, 20, 2, 0).process(depth(img)).get_data()
    assert np.array_equal(ours, _pyrealsense2_process(rs2.spatial_filter(0.5, 20, 2, 0), img))
    assert ours.std() < img.std()  # it smoothed


def test_temporal_smooths_with_alpha_and_keeps_a_hole_from_history():
    t = rs.temporal_filter(0.4, 20, 3)
    assert t.process(depth(np.full((H, W), 1000), 0)).get_data()[0, 0] == 1000
    # A change below filter_smooth_delta blends: 0.4 x 1010 + 0.6 x 1000.
    assert t.process(depth(np.full((H, W), 1010), 1)).get_data()[0, 0] == 1004
    hole = np.full((H, W), 1010)
    hole[5, 5] = 0
    assert t.process(depth(hole, 2)).get_data()[5, 5] == 1004  # persistence: valid in the last frames
    off = rs.temporal_filter(0.4, 20, 0)  # persistence 0: disabled, a hole stays a hole
    for n in range(3):
        off.process(depth(np.full((H, W), 1000), n))
    assert off.process(depth(hole, 3)).get_data()[5, 5] == 0


def _pyrealsense2_process(block, img: np.ndarray) -> np.ndarray:
    """``img`` through a pyrealsense2 block, injected by a software sensor built here (not the client's bridge)."""
    dev = rs2.software_device()
    sensor = dev.add_sensor("Depth")
    intr = rs2.intrinsics()
    intr.width, intr.height, intr.ppx, intr.ppy, intr.fx, intr.fy = W, H, INTR.ppx, INTR.ppy, F, F
    intr.model, intr.coeffs = rs2.distortion.brown_conrady, [0.0] * 5
    vs = rs2.video_stream()
    vs.type, vs.index, vs.uid, vs.width, vs.height, vs.fps, vs.bpp = rs2.stream.depth, 0, 0, W, H, 30, 2
    vs.fmt, vs.intrinsics = rs2.format.z16, intr
    prof = sensor.add_video_stream(vs)
    sensor.add_read_only_option(rs2.option.depth_units, 0.001)
    queue = rs2.frame_queue(2, keep_frames=True)
    sensor.open(prof)
    sensor.start(queue)
    f = rs2.software_video_frame()
    f.pixels, f.stride, f.bpp, f.timestamp, f.frame_number = np.ascontiguousarray(img), W * 2, 2, 0.0, 0
    f.domain, f.profile = rs2.timestamp_domain.system_time, prof.as_video_stream_profile()
    sensor.on_video_frame(f)
    out = np.array(np.asanyarray(block.process(queue.wait_for_frame(1000)).get_data()))
    sensor.stop()
    sensor.close()
    return out


# ---- point cloud, align, colorizer


def test_pointcloud_vertices_of_a_plane_and_texture_coordinates():
    img = np.full((H, W), 2000, np.uint16)
    img[0, 0] = 0
    pc = rs.pointcloud()
    ir = infrared(np.arange(W * H).reshape(H, W))
    pc.map_to(ir)
    pts = pc.calculate(depth(img))
    assert isinstance(pts, rs.points) and pts.size() == W * H
    v = np.asanyarray(pts.get_vertices()).view(np.float32).reshape(-1, 3)
    assert pts.get_vertices().dtype.names == ("f0", "f1", "f2") and pts.get_vertices(2).shape == (H, W)
    u, r = np.meshgrid(np.arange(W), np.arange(H))
    z = np.full(H * W, 2.0)
    z[0] = 0.0  # an invalid pixel is the origin
    expected = np.stack([(u.ravel() - INTR.ppx) / F * z, (r.ravel() - INTR.ppy) / F * z, z], axis=1)
    assert np.allclose(v, expected, atol=1e-6)
    tc = np.asanyarray(pts.get_texture_coordinates()).view(np.float32).reshape(-1, 2)
    assert np.allclose(tc[1:], np.stack([u.ravel() / W, r.ravel() / H], axis=1)[1:], atol=1e-6)


@pytest.mark.parametrize("target", [rs.stream.depth, rs.stream.infrared])
def test_align_between_depth_and_ir_is_the_identity(target):
    img = np.full((H, W), 1500, np.uint16)
    img[3, 4] = 0
    ir_img = np.arange(W * H).reshape(H, W)
    fs = rs.composite_frame([depth(img), infrared(ir_img)])
    out = rs.align(target).process(fs)
    assert len(out) == 2 and np.array_equal(out.get_depth_frame().get_data(), img)
    aligned_ir = out.get_infrared_frame(1).get_data()
    if target is rs.stream.depth:  # IR sampled at each valid depth pixel, 0 where the depth is invalid
        assert np.array_equal(aligned_ir, np.where(img > 0, ir_img, 0))
    else:
        assert np.array_equal(aligned_ir, ir_img)


def test_align_follows_the_extrinsics():
    from dds_node.client.rs_align import depth_to_other

    img = np.full((H, W), 2000, np.uint16)
    shifted = rs.extrinsics(translation=[-0.2, 0.0, 0.0])  # the other camera 0.2 m to the right
    out = depth_to_other(img, INTR, INTR, shifted)
    shift = int(round(F * 0.2 / 2.0))  # f t / z = 2 pixels to the left
    assert np.all(out[:, : W - shift] == 2000) and np.all(out[:, W - shift :] == 0)


def test_colorizer_gives_rgb8():
    out = rs.colorizer().colorize(depth(np.linspace(500, 4000, W * H).reshape(H, W)))
    assert out.get_profile().format() == rs.format.rgb8 and out.get_data().shape == (H, W, 3)
    assert out.get_bytes_per_pixel() == 3 and out.get_stride_in_bytes() == 3 * W


# ---- projection: librealsense's formulas, checked against pyrealsense2's own functions


def test_deprojection_of_a_known_pixel():
    p = rs.rs2_deproject_pixel_to_point(INTR, [INTR.ppx + 10.0, INTR.ppy - 5.0], 2.0)
    assert p == pytest.approx([1.0, -0.5, 2.0])
    assert rs.rs2_project_point_to_pixel(INTR, p) == pytest.approx([INTR.ppx + 10.0, INTR.ppy - 5.0])


@pytest.mark.parametrize("model", ["none", "brown_conrady", "modified_brown_conrady", "inverse_brown_conrady"])
def test_projection_matches_pyrealsense2(model):
    coeffs = [0.1, -0.05, 0.001, 0.002, 0.01]
    ours = rs.intrinsics(64, 48, 31.5, 23.5, 50.0, 52.0, rs.distortion[model], coeffs)
    ref = rs2.intrinsics()
    ref.width, ref.height, ref.ppx, ref.ppy, ref.fx, ref.fy = 64, 48, 31.5, 23.5, 50.0, 52.0
    ref.model, ref.coeffs = getattr(rs2.distortion, model), coeffs
    rng = np.random.default_rng(1)
    for _ in range(20):
        px, z = [float(rng.uniform(0, 64)), float(rng.uniform(0, 48))], float(rng.uniform(0.3, 5))
        pt = [float(rng.uniform(-1, 1)), float(rng.uniform(-1, 1)), float(rng.uniform(1, 4))]
        assert rs.rs2_deproject_pixel_to_point(ours, px, z) == pytest.approx(
            rs2.rs2_deproject_pixel_to_point(ref, px, z), abs=1e-4)  # fmt: skip
        assert rs.rs2_project_point_to_pixel(ours, pt) == pytest.approx(rs2.rs2_project_point_to_pixel(ref, pt),
                                                                         abs=1e-3)  # fmt: skip
    # A hole (a point at z = 0, what a reprojection loop meets first) and points on the image plane: IEEE
    # division as librealsense's C, nan or inf, never an exception.
    for pt in ([0.0, 0.0, 0.0], [1.0, 2.0, 0.0], [-0.5, 0.0, 0.0], [0.0, 0.0, -0.0]):
        want = rs2.rs2_project_point_to_pixel(ref, pt)
        assert np.array_equal(rs.rs2_project_point_to_pixel(ours, pt), want, equal_nan=True), (model, pt, want)
    assert rs.rs2_fov(ours) == pytest.approx(rs2.rs2_fov(ref), abs=1e-4)


# ---- frames and framesets


def test_frameset_access_and_empty_frames():
    d, ir = depth(np.full((H, W), 1000)), infrared(np.zeros((H, W)))
    fs = rs.composite_frame([d, ir])
    assert len(fs) == fs.size() == 2 and list(fs) == [d, ir] and fs.is_frameset()
    assert fs.first(rs.stream.depth) is d and fs.get_infrared_frame(1) is ir and fs.get_infrared_frame() is ir
    for empty in (fs.get_infrared_frame(2), fs.get_color_frame(), fs.first_or_default(rs.stream.color)):
        assert not empty and not empty.is_video_frame()
    with pytest.raises(RuntimeError, match="Frame of requested stream type was not found"):
        fs.first(rs.stream.color)
    with pytest.raises(RuntimeError, match="null pointer"):
        fs.get_infrared_frame(2).get_data()
    assert not rs.composite_frame() and not rs.composite_frame().get_depth_frame()
    assert ir.as_depth_frame().is_depth_frame() is False and d.as_depth_frame() is d


def test_frame_accessors_and_metadata():
    d = depth(np.full((H, W), 1000), n=5)
    assert (d.get_width(), d.get_height(), d.width, d.height) == (W, H, W, H)
    assert (d.get_bytes_per_pixel(), d.get_stride_in_bytes(), d.get_data_size()) == (2, 2 * W, 2 * W * H)
    md = rs.frame_metadata_value
    assert d.supports_frame_metadata(md.frame_timestamp) and not d.supports_frame_metadata(md.actual_exposure)
    assert d.get_frame_metadata(md.frame_counter) == 5
    assert d.get_frame_metadata(md.frame_timestamp) == (T0_NS + 5 * 10**8) // 1000
    with pytest.raises(RuntimeError, match="actual_exposure"):
        d.get_frame_metadata(md.actual_exposure)
    assert d.get_distance(W - 1, H - 1) == pytest.approx(1.0)
    for x, y, name in ((-1, 0, "x"), (W, 0, "x"), (0, -1, "y"), (0, H, "y")):
        with pytest.raises(RuntimeError, match=f'out of range value for argument "{name}"'):
            d.get_distance(x, y)


# ---- bad arguments: pyrealsense2's errors


def test_bad_arguments():
    dec = rs.decimation_filter()
    with pytest.raises(RuntimeError, match="out of range value"):
        dec.set_option(rs.option.filter_magnitude, 99)
    with pytest.raises(RuntimeError, match="doesn't support option"):
        dec.set_option(rs.option.laser_power, 1)
    with pytest.raises(TypeError, match="expected a frame"):
        dec.process(5)
    with pytest.raises(TypeError, match="rs.option"):
        dec.get_option("filter_magnitude")
    with pytest.raises(TypeError, match="pixel"):
        rs.rs2_deproject_pixel_to_point(INTR, [1.0], 1.0)
    with pytest.raises(RuntimeError, match="not supported"):
        rs.rs2_project_point_to_pixel(rs.intrinsics(4, 4, 2, 2, 1, 1, rs.distortion.ftheta), [0, 0, 1])
    cfg = rs.config()
    with pytest.raises(TypeError, match="incompatible"):
        cfg.enable_stream(rs.stream.depth, 1, 2, 3, 4, 5, 6)
    with pytest.raises(TypeError, match="width must be an int"):
        cfg.enable_stream(rs.stream.depth, 64.5, 48, rs.format.z16, 30)
    with pytest.raises(TypeError, match="rs.stream"):
        cfg.enable_stream("depth")
    sensor = rs.depth_sensor([])
    with pytest.raises(RuntimeError, match="read-only"):
        sensor.set_option(rs.option.depth_units, 0.0001)


# ---- save_to_ply, frame_queue


def read_ascii_ply(path):
    """(vertex rows, face count) of an ASCII PLY, parsed here (not by librealsense)."""
    lines = path.read_text().splitlines()
    end = lines.index("end_header")
    n_vertex = next(int(ln.split()[2]) for ln in lines[:end] if ln.startswith("element vertex"))
    n_face = next(int(ln.split()[2]) for ln in lines[:end] if ln.startswith("element face"))
    rows = np.array([[float(v) for v in ln.split()[:3]] for ln in lines[end + 1 : end + 1 + n_vertex]])
    return rows, n_face


def test_save_to_ply_writes_the_points_of_a_plane(tmp_path):
    img = np.full((H, W), 2000, np.uint16)
    ply = rs.save_to_ply(str(tmp_path / "plane.ply"))
    ply.set_option(rs.save_to_ply.option_ignore_color, True)
    ply.set_option(rs.save_to_ply.option_ply_binary, False)
    assert ply.get_option(rs.save_to_ply.option_ply_binary) == 0.0
    out = ply.process(rs.composite_frame([depth(img), infrared(np.zeros((H, W)))]))
    assert out.get_depth_frame()  # the frameset comes back
    rows, faces = read_ascii_ply(tmp_path / "plane.ply")
    # librealsense's writer flips y and z (its viewer's convention): a plane 2 m ahead is at z = -2.
    assert rows.shape == (W * H, 3) and np.allclose(rows[:, 2], -2.0)
    u, r = np.meshgrid(np.arange(W), np.arange(H))
    assert np.allclose(rows[:, 0], ((u.ravel() - INTR.ppx) / F * 2.0), atol=1e-4)
    assert np.allclose(rows[:, 1], -((r.ravel() - INTR.ppy) / F * 2.0), atol=1e-4)
    assert faces == 2 * (W - 1) * (H - 1)  # the organised cloud's mesh: two triangles per pixel quad
    with pytest.raises(TypeError, match="filename"):
        rs.save_to_ply(3)


def test_frame_queue_keeps_the_newest_and_times_out():
    q = rs.frame_queue(2)
    assert (q.capacity(), q.size(), q.keep_frames()) == (2, 0, False) and not q.poll_for_frame()
    for n in range(3):
        q.enqueue(depth(np.full((H, W), 1000 + n, np.uint16), n))
    assert q.size() == 2  # the oldest was dropped
    assert q.wait_for_frame(10).get_frame_number() == 1 and q.poll_for_frame().get_frame_number() == 2
    ok, empty = q.try_wait_for_frame(10)
    assert not ok and not empty
    with pytest.raises(RuntimeError, match="Frame didn't arrive within 10"):
        q.wait_for_frame(10)
    q(depth(np.zeros((H, W)), 7))  # a queue is a frame callback
    assert q.wait_for_frame().get_frame_number() == 7
    with pytest.raises(ValueError, match="capacity"):
        rs.frame_queue(0)
    with pytest.raises(TypeError, match="expected a frame"):
        q.enqueue("not a frame")
