"""Pattern generator statistics and the loader on the real Kinect pattern."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dds_model.base.errors import ConfigError
from dds_model.sim.pattern import generate_pattern, load_pattern_image
from tests.conftest import REAL_PATTERN


def test_generated_pattern_has_kinect_statistics():
    p = generate_pattern(633, 495, (3, 3), 0.11, seed=0)
    assert p.shape == (495, 633)
    assert set(p.unique().tolist()) == {0.0, 1.0}
    assert abs(p.mean().item() - 0.11) < 0.002
    # 3 x 3 identical tiles of 211 x 165 cells.
    tile = p[:165, :211]
    assert torch.equal(p[165:330, 211:422], tile) and torch.equal(p[330:495, 422:633], tile)
    # Pseudo-random inside a tile: no row or column repeats the tile's first one.
    assert not torch.equal(tile[0], tile[1]) and not torch.equal(tile[:, 0], tile[:, 1])
    assert torch.equal(generate_pattern(seed=0), p) and not torch.equal(generate_pattern(seed=1), p)


def test_real_kinect_pattern_loads_with_its_known_statistics():
    p = load_pattern_image(REAL_PATTERN)
    assert p.shape == (495, 633)
    assert int((p > 0.5).sum()) == 34749  # SOURCE.md: 34,749 spots in 3 x 3 tiles of 3,861
    assert torch.equal(p[:165, :211], p[165:330, 211:422])


def test_generated_pattern_with_a_gap_has_the_real_patterns_spacing():
    """The real pattern has no two spots touching (not even diagonally); ``min_gap`` 1 gives the same, at the same
    fill, and the spots per 7 x 7 window spread less than without the gap (real 1.1, gap 1 ~1.4, none ~2.2)."""
    import cv2

    from tests.conftest import REAL_PATTERN

    def neighbours(p):
        q = np.pad(p, 1)
        return sum(q[1 + dy : q.shape[0] - 1 + dy, 1 + dx : q.shape[1] - 1 + dx] * p
                   for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dy, dx) != (0, 0)).sum()  # fmt: skip

    def window_std(p):
        return float(cv2.boxFilter(p.astype(np.float32), -1, (7, 7), normalize=False)[8:-8, 8:-8].std())

    real = (cv2.imread(str(REAL_PATTERN), cv2.IMREAD_GRAYSCALE) > 127).astype(np.float32)
    gap = generate_pattern(min_gap=1).numpy()
    plain = generate_pattern().numpy()
    assert neighbours(real) == 0 and neighbours(gap) == 0 and neighbours(plain) > 1000
    assert gap.mean() == pytest.approx(real.mean(), abs=0.001)
    assert window_std(real) < window_std(gap) < 0.75 * window_std(plain)
    assert torch.equal(generate_pattern(min_gap=1, seed=3), generate_pattern(min_gap=1, seed=3))


def test_a_fill_the_gap_leaves_no_room_for_is_refused(tmp_path):
    import yaml

    from dds_model.config import load_sensor
    from tests.conftest import KINECT

    data = yaml.safe_load(KINECT.read_text())
    data["pattern"]["fill"] = 0.2
    (tmp_path / "s.yaml").write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match="min_gap_cells 1") as info:
        load_sensor(tmp_path / "s.yaml")
    assert info.value.field == "pattern.fill"
