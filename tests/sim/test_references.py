"""Stage checks for the references of sub-pixel refinement (dds_model/sim/references.py): smoke and shapes, bad input,
known answers (the depths, the sub-pixel shift measured by an independent correlation), the cache, gradients."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dds_model.sim.capture import Capture
from dds_model.sim.references import References, reference_depths, render_references
from tests.conftest import small_kinect


@pytest.fixture(scope="module")
def sensor(kinect_paper):
    return small_kinect(kinect_paper, 4)  # 160 x 120, the paper's A.3 values (n_sub 2)


def test_reference_depths_are_f_b_over_each_sub_pixel_disparity(sensor):
    d_min = 20
    fb = sensor.fx_px * sensor.baseline_m
    expected = [fb / (d_min + i / sensor.n_sub) for i in range(sensor.n_sub)]
    assert reference_depths(sensor, d_min) == pytest.approx(expected, rel=1e-12)


def test_references_have_the_padded_shape_and_unit_mean(sensor):
    d_min, n_d = 20, 30
    with torch.no_grad():
        refs = render_references(sensor, Capture(sensor), d_min, n_d)
    pad = n_d - 1 + sensor.block_size_px // 2  # the largest shift plus half a block, to the left
    assert refs.shape == (sensor.n_sub, sensor.height_px, sensor.width_px + pad)
    assert torch.isfinite(refs).all() and float(refs.mean()) == pytest.approx(1.0, rel=1e-5)
    assert float(refs.std()) > 0.1  # the dots are there


def _row_shift(a: np.ndarray, b: np.ndarray, grid: np.ndarray) -> float:
    """The shift s (px, along rows) that best maps a onto b: b(u) ~ a(u - s), by linear interpolation, brute force."""
    u = np.arange(a.shape[1], dtype=np.float64)
    inner = slice(8, a.shape[1] - 8)
    scores = []
    for s in grid:
        moved = np.stack([np.interp(u - s, u, row) for row in a])
        x, y = moved[:, inner].ravel(), b[:, inner].ravel()
        scores.append(np.corrcoef(x, y)[0, 1])
    return float(grid[int(np.argmax(scores))])


def test_reference_i_is_reference_0_shifted_by_i_over_n_sub_px(sensor):
    # Measured independently of the renderer: a brute-force sub-pixel correlation of the rendered images.
    cfg = sensor.replace(n_sub=4)
    with torch.no_grad():
        refs = render_references(cfg, Capture(cfg), 20, 8).double().numpy()
    grid = np.linspace(-1.0, 1.0, 161)  # 1/80 px steps
    shifts = [_row_shift(refs[0], refs[i], grid) for i in range(1, 4)]
    sign = np.sign(shifts[0])
    assert sign != 0
    for i, s in enumerate(shifts, start=1):
        assert sign * s == pytest.approx(i / 4, abs=0.04), shifts  # within half a grid step plus interpolation bias


@pytest.mark.parametrize("d_min, n_d", [(0, 10), (-3, 10), (5, 0), (2.5, 10)])
def test_a_search_that_reaches_infinity_or_is_empty_is_refused(sensor, d_min, n_d):
    with pytest.raises(ValueError, match="d_min|n_d"):
        References(sensor, d_min, n_d)
    with pytest.raises(ValueError, match="d_min|n_d"):
        render_references(sensor, Capture(sensor), d_min, n_d)


def test_references_are_cached_until_a_capture_parameter_changes(sensor):
    capture = Capture(sensor)
    refs = References(sensor, 20, 10)
    with torch.no_grad():
        first = refs(capture)
        assert refs(capture) is first  # cached
        capture.eta_c.mul_(1.5)  # an in-place change bumps the parameter's version
        second = refs(capture)
    assert second is not first
    torch.testing.assert_close(second, first)  # unit mean: eta_c's global scale does not change the references


def test_reference_gradients_in_the_pattern_match_finite_differences(sensor):
    # A directional derivative in float64 (a full gradcheck over a pattern's pixels would take minutes).
    capture = Capture(sensor).double()
    d_min, n_d = 20, 4
    weights = torch.randn(sensor.n_sub, sensor.height_px, sensor.width_px + n_d - 1 + sensor.block_size_px // 2,
                          generator=torch.Generator().manual_seed(3), dtype=torch.float64)  # fmt: skip
    image = capture.pattern.image
    direction = torch.randn(image.shape, generator=torch.Generator().manual_seed(4), dtype=torch.float64)

    def loss() -> torch.Tensor:
        return (render_references(sensor, capture, d_min, n_d) * weights).sum()

    image.grad = None
    loss().backward()
    analytic = float((image.grad * direction).sum())
    h = 1e-4
    with torch.no_grad():
        image.add_(h * direction)
        up = float(loss())
        image.sub_(2 * h * direction)
        down = float(loss())
        image.add_(h * direction)
    assert analytic == pytest.approx((up - down) / (2 * h), rel=1e-5, abs=1e-8)
    assert abs(analytic) > 1e-3
