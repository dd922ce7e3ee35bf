"""The noise study's measurements (``studies/noise_measures.py``) on numpy-made data with known answers: what the
core tests' oracles (a tilt row's band, an edge's column, a residual's parts) rest on. The published models, the
robust spread and the local residual have their tests beside the study's (tests/studies/test_noise_study.py) and the
preset's (tests/sim/test_kinect_preset.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dds_model.config import load_sensor
from dds_model.studies.noise_measures import (
    MISMATCH_PX,
    edge_columns,
    half_correlation_lag_px,
    mismatch_floor_m,
    nguyen_lateral_px,
    phase_offsets_m,
    plane_residual,
    smooth_part,
)
from tests.conftest import KINECT


def test_edge_columns_finds_each_rows_last_target_pixel_within_its_window():
    on = np.zeros((4, 12), bool)
    on[0, 2:7] = True  # last at 6
    on[1, 2:5] = True
    on[1, 8] = True  # a pixel after a hole still counts: last at 8
    on[2, 9:] = True  # beyond the stop: none inside [start, stop)
    start = np.array([1, 1, 1, 1])
    stop = np.array([10, 10, 5, 10])
    assert edge_columns(on, start, stop).tolist() == [6, 8, -1, -1]
    assert edge_columns(on, start).tolist() == [6, 8, 11, -1]  # without a stop: the whole row from start
    assert edge_columns(on, np.array([7, 7, 7, 7]), stop).tolist() == [-1, 8, -1, -1]  # stop before start: empty


def test_phase_offsets_spread_the_disparity_evenly_over_one_reference_period():
    cfg = load_sensor(KINECT)
    fb = cfg.focal_baseline
    z = phase_offsets_m(cfg, 2.0, phases=4)
    d = np.array([fb / zk for zk in z])
    period = 1.0 / cfg.n_sub
    assert np.allclose(np.diff(d), period / 4)
    assert np.mean(d) == pytest.approx(fb / 2.0)  # centred on the distance's disparity
    assert mismatch_floor_m(2.0, fb) == pytest.approx(MISMATCH_PX * 4.0 / fb)


def test_nguyen_lateral_noise_known_values():
    assert nguyen_lateral_px(0.0) == pytest.approx(0.8)
    assert nguyen_lateral_px(math.radians(45)) == pytest.approx(0.8 + 0.035)


def test_plane_residual_takes_away_an_affine_plane_and_its_outliers():
    rng = np.random.default_rng(1)
    v, u = np.mgrid[0:120, 0:160].astype(float)
    noise = rng.normal(0.0, 0.01, u.shape)
    value = 3.0 + 0.02 * u - 0.05 * v + noise
    value[10:14, 10:14] += 5.0  # outliers: left out of the refit
    mask = np.ones(u.shape, bool)
    mask[:, :5] = False
    out = plane_residual(value, mask)
    assert np.isnan(out[:, :5]).all()
    clean = mask.copy()
    clean[10:14, 10:14] = False
    assert np.allclose(out[clean], noise[clean] - noise[clean].mean(), atol=0.002)
    assert out[12, 12] == pytest.approx(5.0, abs=0.05)


def test_smooth_part_and_local_residual_add_up_to_the_residual():
    rng = np.random.default_rng(2)
    v, u = np.mgrid[0:80, 0:100].astype(float)
    residual = 0.01 * np.sin(u / 15.0) + rng.normal(0.0, 0.002, u.shape)
    mask = rng.random(u.shape) > 0.2
    smooth = smooth_part(residual, mask, size=15)
    from dds_model.studies.noise_measures import local_residual

    local = local_residual(residual, mask, size=15)
    assert np.allclose((smooth + local)[mask], residual[mask])
    assert np.isnan(smooth[~mask]).all()
    inner = mask.copy()
    inner[:, :10] = inner[:, -10:] = False
    assert np.corrcoef(smooth[inner], (0.01 * np.sin(u / 15.0))[inner])[0, 1] > 0.95


@pytest.mark.parametrize("width", [6, 16])
def test_the_correlation_length_of_a_box_filtered_noise_is_half_its_width(width):
    """White noise averaged over ``width`` px along both axes: its autocorrelation falls linearly, 1 - lag / width,
    and is 1/2 at width / 2."""
    rng = np.random.default_rng(3)
    white = rng.normal(size=(400 + width, 400 + width))
    c = np.cumsum(np.cumsum(white, 0), 1)
    c = np.pad(c, ((1, 0), (1, 0)))
    box = c[width:, width:] - c[:-width, width:] - c[width:, :-width] + c[:-width, :-width]
    mask = np.ones(box.shape, bool)
    assert half_correlation_lag_px(box, mask, max_lag=40) == pytest.approx(width / 2, rel=0.1)
    assert half_correlation_lag_px(white, np.ones(white.shape, bool), max_lag=40) < 1.0
