"""dds stereo-eval: reading the Middlebury pairs, the bad-pixel metric, the soft matcher's code path, the command.

The real pairs are the package's own copy (dds_model/resources/middlebury, see its NOTICE.md).
"""

from __future__ import annotations

import argparse
import json
import shutil

import cv2
import numpy as np
import pytest

from dds_model.base.errors import ConfigError, DDSError, ShapeError
from dds_model.cli.stereo_eval import DEFAULT_DATA, add_arguments, stereo_eval_options
from dds_model.studies.stereo_eval import (
    BLOCK_PX,
    FIGURE_COLUMNS,
    FIGURE_TILE_W,
    PAIRS,
    StereoEvalOptions,
    StereoPair,
    bad_pixel_rates,
    evaluate,
    load_pair,
    methods,
    run_stereo_eval,
)
from tests.conftest import MIDDLEBURY

# NOTICE.md: size (W, H), GT range (px), share of pixels with unknown GT (0).
DOCUMENTED = {
    "tsukuba": ((384, 288), (5.0, 14.0), 0.207),
    "venus": ((434, 383), (3.0, 19.75), 0.0),
    "teddy": ((450, 375), (12.5, 52.75), 0.020),
    "cones": ((450, 375), (5.5, 55.0), 0.032),
}


def parse(*argv: str) -> StereoEvalOptions:
    p = argparse.ArgumentParser()
    add_arguments(p)
    return stereo_eval_options(p.parse_args(list(argv)))


def test_default_data_is_the_packaged_folder():
    assert DEFAULT_DATA.resolve() == MIDDLEBURY.resolve()


@pytest.mark.parametrize("name", list(DOCUMENTED))
def test_pairs_load_with_the_documented_gt_scale(name):
    (w, h), (lo, hi), unknown = DOCUMENTED[name]
    pair = load_pair(MIDDLEBURY, name)
    assert pair.left.shape == pair.right.shape == (h, w, 3) and pair.left.dtype == np.uint8
    assert pair.gt.shape == (h, w)
    known = pair.gt[pair.gt > 0]
    assert known.min() == pytest.approx(lo) and known.max() == pytest.approx(hi)
    assert 1 - known.size / pair.gt.size == pytest.approx(unknown, abs=5e-4)
    # The search range covers every GT disparity, and StereoBM / StereoSGBM accept it.
    assert pair.num_disparities > hi and pair.num_disparities % 16 == 0


def test_unknown_pair_names_the_allowed_ones():
    with pytest.raises(ConfigError, match="--pairs: unknown pair 'kitti'; allowed: tsukuba, venus, teddy, cones"):
        load_pair(MIDDLEBURY, "kitti")


def test_missing_file_is_named(tmp_path):
    shutil.copytree(MIDDLEBURY / "tsukuba", tmp_path / "tsukuba")
    (tmp_path / "tsukuba" / PAIRS["tsukuba"].gt).unlink()
    with pytest.raises(ConfigError, match=r"disp3\.pgm: missing"):
        load_pair(tmp_path, "tsukuba")


def test_bad_option_value_is_named(tmp_path):
    with pytest.raises(ConfigError, match="--repeats: must be >= 1"):
        run_stereo_eval(parse("--out", str(tmp_path), "--repeats", "0"))
    with pytest.raises(ConfigError, match="--min-zncc: must be in"):
        run_stereo_eval(parse("--out", str(tmp_path), "--min-zncc", "2"))
    assert not any(tmp_path.iterdir())
    (tmp_path / "file").write_text("")
    with pytest.raises(ConfigError, match="--out: exists and is not a folder"):
        run_stereo_eval(parse("--out", str(tmp_path / "file"), "--pairs", "tsukuba"))


def test_bad_pixel_rates_known_answer():
    # 4 x 5 pixels; row 3 has no GT (not scored): 15 scored pixels. Errors by column: 0, 1 (not bad: the threshold
    # is > 1 px), 1.5, 2.5, -3 px. Pixel (0, 0) is exact but invalid: it counts as bad.
    gt = np.full((4, 5), 10.0, np.float32)
    gt[3] = 0
    est = gt + np.array([0.0, 1.0, 1.5, 2.5, -3.0], np.float32)
    valid = np.ones((4, 5), bool)
    valid[0, 0] = False
    valid[3, 1] = False  # unscored: changes nothing
    r = bad_pixel_rates(est, valid, gt)
    assert r["bad_1"] == pytest.approx(1 - 5 / 15)
    assert r["bad_2"] == pytest.approx(1 - 8 / 15)
    assert r["density"] == pytest.approx(14 / 15)
    assert r["bad_1_valid"] == pytest.approx(1 - 5 / 14)
    assert r["bad_2_valid"] == pytest.approx(1 - 8 / 14)
    none = bad_pixel_rates(est, np.zeros_like(valid), gt)
    assert none["bad_1"] == none["bad_2"] == 1.0 and none["density"] == 0.0 and none["bad_1_valid"] is None
    with pytest.raises(DDSError, match="no pixel has ground truth"):
        bad_pixel_rates(est, valid, np.zeros_like(gt))
    with pytest.raises(ShapeError, match="shapes differ"):
        bad_pixel_rates(est[:3], valid, gt)


def synthetic_pair(d: int = 7, h: int = 40, w: int = 96, num_disparities: int = 16) -> StereoPair:
    """A random texture T; left = T[:, :w], right = T[:, d : d + w], so left(u) = right(u - d): x_right = x_left - d.

    GT is d wherever the whole block of left(u) has its match inside the right image (u >= d + block // 2) and the
    block lies inside the image; 0 (unknown) elsewhere.
    """
    rng = np.random.default_rng(0)
    tex = cv2.GaussianBlur(rng.uniform(0, 255, (h, w + d)).astype(np.float32), (0, 0), 0.8)
    tex = np.clip(tex, 0, 255).astype(np.uint8)
    left, right = tex[:, :w], tex[:, d : d + w]
    r = BLOCK_PX // 2
    gt = np.zeros((h, w), np.float32)
    gt[r : h - r, d + r : w - r] = d
    colour = lambda x: np.ascontiguousarray(np.repeat(x[:, :, None], 3, axis=2))  # noqa: E731
    return StereoPair("synthetic", colour(left), colour(right), gt, num_disparities)


def test_synthetic_shift_is_matched_exactly():
    pair = synthetic_pair()
    results, maps = evaluate([pair], methods(beta=15.0, min_zncc=0.6), repeats=1)
    res = results["synthetic"]["methods"]
    inside = pair.gt > 0
    # Max |error|, px: the full-range softargmax is pulled towards the middle of the range by the many poor
    # candidates' small weights (see matching_torch.soft_argmax); the local one is not.
    tolerance = {"soft_full": 0.25, "soft_full_dense": 0.25, "soft_local": 0.1, "soft_local_dense": 0.1}
    for key, tol in tolerance.items():
        assert res[key]["bad_1"] == 0.0, key
        disp, valid = maps["synthetic"][key]
        assert valid[inside].all() and np.abs(disp[inside] - 7).max() < tol, key
    # OpenCV's matchers read the same arrays the same way: wherever they answer, they answer 7 px, and they answer
    # everywhere from column P = reference_padding(16, 9) = 19 on. StereoBM answers nothing left of P: of the GT
    # columns 11 .. 91, the 8 columns 11 .. 18 are missing.
    for key in ("stereobm", "stereosgbm"):
        assert res[key]["bad_1_valid"] == 0.0 and res[key]["bad_1_inner"] == 0.0, key
        assert res[key]["density_inner"] == 1.0, key
    assert results["synthetic"]["inner_first_col"] == 19
    assert results["synthetic"]["gt_share_left_of_inner"] == pytest.approx(8 / 81)
    assert res["stereobm"]["density"] == pytest.approx(73 / 81)


def test_command_on_tsukuba(tmp_path):
    assert run_stereo_eval(parse("--out", str(tmp_path), "--pairs", "tsukuba", "--repeats", "1")) == 0
    result = json.loads((tmp_path / "stereo_eval.json").read_text())
    table = (tmp_path / "stereo_eval.md").read_text()
    got = result["results"]["tsukuba"]["methods"]
    assert list(got) == [m.key for m in methods(15.0, 0.6)]
    for key, r in got.items():
        for k in ("bad_1", "bad_2", "density", "bad_1_valid", "bad_2_valid", "bad_1_inner", "bad_2_inner"):
            assert 0.0 <= r[k] <= 1.0, (key, k)
        assert r["bad_2"] <= r["bad_1"] and r["ms"] > 0, key
        assert f"| tsukuba | 0 .. 15 | {r['label']} | {100 * r['bad_1']:.1f} |" in table
    assert got["stereobm"]["bad_2"] < 0.5 and got["stereosgbm"]["bad_2"] < 0.5
    assert got["stereobm"]["density_inner"] > got["stereobm"]["density"]
    # Dense: every pixel inside the block border is valid, and tsukuba's 18 px GT border lies beyond it.
    assert got["soft_full_dense"]["density"] == 1.0
    assert got["soft_full"]["density"] < 1.0
    fig = cv2.imread(str(tmp_path / "stereo_eval.png"))
    assert fig.shape == (22 + round(288 * FIGURE_TILE_W / 384), len(FIGURE_COLUMNS) * FIGURE_TILE_W, 3)
