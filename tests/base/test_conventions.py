"""Conventions: millimetre rounding, invalid values, rotations and quaternions."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dds_model.base.conventions import (
    depth_m_to_mm_u16,
    depth_mm_u16_to_m,
    disparity_to_depth,
    is_rotation,
    matrix_to_quaternion_xyzw,
    quaternion_xyzw_to_matrix,
    rpy_deg_to_matrix,
)


def test_depth_to_mm_rounds_then_clamps_and_marks_invalid_zero():
    d = np.array([[0.0004, 1.2345, 1.2355, np.nan, 70.0, -1.0]])
    mm = depth_m_to_mm_u16(d)
    assert mm.dtype == np.uint16
    assert mm.tolist() == [[0, 1234, 1236, 0, 65535, 0]]
    back = depth_mm_u16_to_m(mm)
    assert np.isnan(back[0, 0]) and back[0, 1] == pytest.approx(1.234)


def test_disparity_to_depth_is_fb_over_d_and_zero_for_invalid():
    d = torch.tensor([42.93075, 0.0, -3.0])
    z = disparity_to_depth(d, 572.41 * 0.075)
    assert z.tolist() == pytest.approx([1.0, 0.0, 0.0], abs=1e-6)


def test_rotation_conventions():
    r = rpy_deg_to_matrix((0.0, 0.0, 90.0))  # yaw 90: x -> y
    assert np.allclose(r @ [1, 0, 0], [0, 1, 0])
    r = rpy_deg_to_matrix((10.0, 20.0, 30.0))
    assert is_rotation(r)
    q = matrix_to_quaternion_xyzw(r)
    assert np.allclose(quaternion_xyzw_to_matrix(q), r)
    with pytest.raises(ValueError, match="norm"):
        quaternion_xyzw_to_matrix([0, 0, 0, 2])
