"""librealsense's projection helpers (``rsutil.h``) in Python: pixel <-> point for the distortion models a D400
reports, point transforms between streams, and the field of view.

The formulas are librealsense's, including its fixed 10 undistortion iterations (determined empirically there): the
tests compare them with pyrealsense2's own functions. They take this package's ``intrinsics`` or pyrealsense2's.
"""

from __future__ import annotations

import math

import numpy as np

from dds_node.client.rs_types import check_enum, distortion, extrinsics, intrinsics

UNDISTORT_ITERATIONS = 10  # librealsense's fixed iteration count for the Brown-Conrady inverses


def _model(intrin) -> distortion:
    return check_enum(intrin.model, distortion, "intrinsics.model")


def _coeffs(intrin) -> list[float]:
    c = [float(v) for v in intrin.coeffs]
    if len(c) != 5:
        raise RuntimeError(f"intrinsics.coeffs must hold 5 values (k1 k2 p1 p2 k3), got {len(c)}")
    return c


def _check_len(values, n: int, what: str) -> list[float]:
    try:
        out = [float(v) for v in values]
    except TypeError as exc:
        raise TypeError(f"{what} must be a sequence of {n} numbers") from exc
    if len(out) != n:
        raise TypeError(f"{what} must be a sequence of {n} numbers, got {len(out)}")
    return out


def _unsupported(model: distortion) -> RuntimeError:
    return RuntimeError(f"distortion model {model.name} is not supported here (none, brown_conrady, "
                        "modified_brown_conrady and inverse_brown_conrady are)")  # fmt: skip


def _distort(model: distortion, coeffs: list[float], x, y):
    """Normalised coordinates through the forward distortion (floats or numpy arrays alike)."""
    if model in (distortion.modified_brown_conrady, distortion.inverse_brown_conrady, distortion.brown_conrady):
        k1, k2, p1, p2, k3 = coeffs
        r2 = x * x + y * y
        f = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
        # modified / inverse: the tangential terms use the radially scaled coordinates; brown_conrady: the raw ones.
        xd, yd = x * f, y * f
        xt, yt = (xd, yd) if model is not distortion.brown_conrady else (x, y)
        return xd + 2 * p1 * xt * yt + p2 * (r2 + 2 * xt * xt), yd + 2 * p2 * xt * yt + p1 * (r2 + 2 * yt * yt)
    if model is not distortion.none:
        raise _unsupported(model)
    return x, y


def _undistort(model: distortion, coeffs: list[float], x, y):
    """Distorted normalised coordinates back to undistorted ones (floats or numpy arrays alike)."""
    if model in (distortion.brown_conrady, distortion.inverse_brown_conrady):
        k1, k2, p1, p2, k3 = coeffs
        xo, yo = x, y
        for _ in range(UNDISTORT_ITERATIONS):
            r2 = x * x + y * y
            icdist = 1.0 / (1 + ((k3 * r2 + k2) * r2 + k1) * r2)
            # inverse_brown_conrady: the tangential terms at the radially scaled point; brown_conrady: at the point.
            xq, yq = (x / icdist, y / icdist) if model is distortion.inverse_brown_conrady else (x, y)
            dx = 2 * p1 * xq * yq + p2 * (r2 + 2 * xq * xq)
            dy = 2 * p2 * xq * yq + p1 * (r2 + 2 * yq * yq)
            x, y = (xo - dx) * icdist, (yo - dy) * icdist
        return x, y
    if model not in (distortion.none, distortion.modified_brown_conrady):
        raise _unsupported(model)
    return x, y


def project(intrin: intrinsics, x, y, z):
    """Pixels (u, v) of points (x, y, z) in metres; floats or numpy arrays (rs2_project_point_to_pixel's maths)."""
    xd, yd = _distort(_model(intrin), _coeffs(intrin), x / z, y / z)
    return xd * float(intrin.fx) + float(intrin.ppx), yd * float(intrin.fy) + float(intrin.ppy)


def deproject(intrin: intrinsics, u, v, depth):
    """Points (x, y, z) seen at pixels (u, v) with depth z (metres); floats or numpy arrays."""
    x = (u - float(intrin.ppx)) / float(intrin.fx)
    y = (v - float(intrin.ppy)) / float(intrin.fy)
    x, y = _undistort(_model(intrin), _coeffs(intrin), x, y)
    return depth * x, depth * y, depth


def rs2_project_point_to_pixel(intrin: intrinsics, point) -> list[float]:
    """The pixel [u, v] where a point [x, y, z] (metres, the stream's optical frame, z > 0) is seen.

    Forward distortion for brown_conrady, modified_brown_conrady and inverse_brown_conrady (librealsense applies the
    forward polynomial for the inverse model too: its coefficients map distorted to undistorted pixels). A point at
    z = 0 (a hole's deprojection) gives what librealsense's C division gives, [nan, nan] or infinities, not an error.
    """
    x, y, z = (np.float64(c) for c in _check_len(point, 3, "point"))
    with np.errstate(divide="ignore", invalid="ignore"):
        return [float(c) for c in project(intrin, x, y, z)]


def rs2_deproject_pixel_to_point(intrin: intrinsics, pixel, depth: float) -> list[float]:
    """The point [x, y, z] (metres) seen at pixel [u, v] with depth ``depth`` (metres, along the optical axis).

    brown_conrady and inverse_brown_conrady are undone iteratively (librealsense's 10 iterations); none and
    modified_brown_conrady are deprojected as a pinhole, as librealsense does.
    """
    u, v = _check_len(pixel, 2, "pixel")
    return [float(c) for c in deproject(intrin, u, v, float(depth))]


def transform(extrin: extrinsics, x, y, z):
    """R p + t for points (x, y, z), floats or numpy arrays, with librealsense's column-major rotation."""
    r = _check_len(extrin.rotation, 9, "extrinsics.rotation")
    t = _check_len(extrin.translation, 3, "extrinsics.translation")
    return (r[0] * x + r[3] * y + r[6] * z + t[0],
            r[1] * x + r[4] * y + r[7] * z + t[1],
            r[2] * x + r[5] * y + r[8] * z + t[2])  # fmt: skip


def rs2_transform_point_to_point(extrin: extrinsics, from_point) -> list[float]:
    """R p + t, with librealsense's column-major rotation."""
    return [float(c) for c in transform(extrin, *_check_len(from_point, 3, "from_point"))]


def rs2_fov(intrin: intrinsics) -> list[float]:
    """Horizontal and vertical field of view in degrees (librealsense's: the two edges' angles summed)."""
    w, h = float(intrin.width), float(intrin.height)
    fx, fy, ppx, ppy = float(intrin.fx), float(intrin.fy), float(intrin.ppx), float(intrin.ppy)
    return [math.degrees(math.atan2(ppx + 0.5, fx) + math.atan2(w - (ppx + 0.5), fx)),
            math.degrees(math.atan2(ppy + 0.5, fy) + math.atan2(h - (ppy + 0.5), fy))]  # fmt: skip
