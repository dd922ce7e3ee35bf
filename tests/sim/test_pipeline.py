"""Known answers of the whole pipeline at the Kinect preset's full 640 x 480 resolution."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dds_model.config import load_sensor
from dds_model.sim.pipeline import DDSPipeline
from dds_model.sim.scene import MitsubaScene
from tests.conftest import KINECT, KINECT_PAPER, box_scene, wall_scene
from tests.diagnosis.indep.device import unit_disparity

BORDER_PX = 20  # "away from the image border": the block's half-width plus the emitter's field-of-view margin


def simulate(cfg, scene, seed=0):
    pipe = DDSPipeline(cfg)
    with torch.no_grad():
        return pipe(MitsubaScene(scene), torch.eye(3), torch.zeros(3), generator=torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("pattern", ["generated", "real"])
@pytest.mark.parametrize("z", [0.8, 1.5, 3.0])
def test_fronto_parallel_wall_depth(kinect, kinect_real_pattern, pattern, z):
    cfg = kinect if pattern == "generated" else kinect_real_pattern
    res = simulate(cfg, wall_scene(z))
    b = BORDER_PX
    valid = res.valid[0, 0, b:-b, b:-b]
    depth = res.depth[0, 0, b:-b, b:-b][valid]
    assert valid.float().mean() >= 0.95
    # The known answer is the preset's unit's response to a plane at z: f b / (f b / z + its disparity error), the
    # error drawn by the tests' independent simulator from unit_distortion's description.
    intr = {"width": cfg.width_px, "height": cfg.height_px, "cx": cfg.cx_px, "cy": cfg.cy_px}
    fb = cfg.focal_baseline
    expected = torch.from_numpy(fb / (fb / z + unit_disparity(cfg.extensions["unit_distortion"], intr)))
    assert (depth - expected[b:-b, b:-b][valid.numpy()].float()).abs().median() < 0.005 * z
    # Invalid pixels carry 0 (the uint16 convention's invalid value).
    assert torch.all(res.depth[~res.valid] == 0)


def test_tilted_wall_gives_the_right_plane(kinect):
    pitch = 35.0
    z0 = 1.6
    res = simulate(kinect, wall_scene(z0, rpy=(0.0, pitch, 0.0)))
    cfg = kinect
    v, u = torch.nonzero(res.valid[0, 0], as_tuple=True)
    z = res.depth[0, 0][v, u].double()
    x = (u.double() - cfg.cx_px) / cfg.fx_px * z
    y = (v.double() - cfg.cy_px) / cfg.fy_px * z
    assert len(z) > 0.8 * cfg.width_px * cfg.height_px
    # Fit z = a x + b y + c; the true plane through (0, 0, z0) with normal (sin p, 0, cos p) has a = -tan p, b = 0.
    a_mat = torch.stack([x, y, torch.ones_like(x)], 1)
    coef = torch.linalg.lstsq(a_mat, z[:, None]).solution[:, 0]
    normal = torch.tensor([-coef[0], -coef[1], 1.0], dtype=torch.float64)
    normal /= normal.norm()
    true = torch.tensor([np.sin(np.radians(pitch)), 0.0, np.cos(np.radians(pitch))], dtype=torch.float64)
    angle = torch.rad2deg(torch.arccos((normal @ true).clamp(-1, 1)))
    assert angle < 1.0, f"plane normal off by {angle:.2f} deg"
    assert abs(coef[2] - z0) < 0.005 * z0
    resid = z - a_mat @ coef
    assert resid.abs().median() < 0.005 * z0


@pytest.mark.parametrize("preset, erosion, box_share", [(KINECT_PAPER, 0, 0.9), (KINECT, 4, 0.8)])
def test_shadow_band_width_matches_geometry(preset, erosion, box_share):
    """``erosion``: pixels the device's matcher (ZNCC >= 0.82, fitted to the real frame's holes) loses beside each
    edge of the band, where its 9 px blocks straddle the edge: at most the block's half-width. ``box_share``: the
    device's speckle leaves a few more holes on the box's face near its edge."""
    z_wall, z_front, half = 1.5, 1.0, 0.15
    cfg = load_sensor(preset)
    res = simulate(cfg, box_scene(z_wall, z_front, half))
    # Emitter at +x: the box shadows the wall on its left (away from the emitter). Between the camera's silhouette
    # of the box's front-left edge and the emitter's, the band is f b (1/z_front - 1/z_wall) px wide.
    predicted = cfg.focal_baseline * (1 / z_front - 1 / z_wall)
    u_edge = cfg.cx_px - cfg.fx_px * half / z_front  # the box's left silhouette column
    rows = range(int(cfg.cy_px - 0.5 * cfg.fy_px * half / z_front), int(cfg.cy_px + 0.5 * cfg.fy_px * half / z_front))
    lo = int(round(u_edge - predicted)) - 15 - erosion  # the window holds the whole band and a margin of measured wall
    hi = int(round(u_edge)) + 3 + erosion
    widths = []
    for v in rows:
        valid = res.valid[0, 0, v].numpy()
        assert valid[hi : hi + 20].mean() > box_share, "the box itself should be measured"
        widths.append(int((~valid[lo:hi]).sum()))
        # Left of the band, the wall is measured again at its own depth.
        wall = res.depth[0, 0, v, lo - 15 : lo]
        assert (wall - z_wall).abs().median() < 0.01 * z_wall
    width = float(np.median(widths))
    assert predicted - 2.0 <= width <= predicted + 2.0 + 2 * erosion, f"band {width} px, geometry: {predicted:.2f} px"
    # And the band is on the left: right of the box the wall is valid straight away.
    u_right = int(round(cfg.cx_px + cfg.fx_px * half / z_front))
    assert res.valid[0, 0, int(cfg.cy_px), u_right + 3 : u_right + 20].float().mean() > 0.9


def test_simulation_is_deterministic_for_a_seed(kinect):
    from tests.conftest import small_kinect

    cfg = small_kinect(kinect)
    a = simulate(cfg, box_scene(), seed=3)
    b = simulate(cfg, box_scene(), seed=3)
    c = simulate(cfg, box_scene(), seed=4)
    assert torch.equal(a.depth, b.depth) and torch.equal(a.ir, b.ir)
    assert not torch.equal(a.ir, c.ir)


@pytest.mark.parametrize(("z_range", "z_wall"), [((5.0, 10.0), 1.5), ((0.4, 1.0), 3.0)])
def test_a_scene_wholly_outside_the_range_gives_holes_not_an_error(kinect, z_range, z_wall):
    """The z-buffer window of a frame whose every surface is nearer than the range (or beyond it) stays within the
    references: it once asked for shifts past them (a 5 .. 10 m sensor before a wall at 1.5 m stopped with "refs:
    expected ...")."""
    from dds_model.config import MatchingConfig
    from tests.conftest import small_kinect

    window = MatchingConfig(zbuffer_range=True)
    cfg = small_kinect(kinect).replace(z_min_m=z_range[0], z_max_m=z_range[1], matching=window)
    pipe = DDSPipeline(cfg)
    res = simulate(cfg, wall_scene(z_wall))
    first, count = pipe.search_window(res.depth_clean)
    assert first >= 0 and count >= 1 and first + count <= pipe.n_d
    assert res.depth_clean.gt(0).float().mean() > 0.9  # the wall fills the view
    assert res.valid.float().mean() < 0.05  # and the sensor cannot measure it


def test_zbuffer_range_restricts_the_search_and_keeps_the_answer(kinect):
    from dds_model.config import MatchingConfig
    from tests.conftest import small_kinect

    full = small_kinect(kinect)
    restricted = full.replace(matching=MatchingConfig(zbuffer_range=True))
    scene = box_scene(1.5, 1.0)
    a = simulate(full, scene)
    b = simulate(restricted, scene)
    pipe = DDSPipeline(restricted)
    first, count = pipe.search_window(a.depth_clean)
    fb = restricted.focal_baseline
    # The window covers f b / z over the scene's z-buffer (1.0 .. 1.5 m) with a pixel of margin, and no more.
    assert first + pipe.d_min <= fb / 1.5 and first + pipe.d_min + count - 1 >= fb / 1.0
    assert count < pipe.n_d / 2
    both = a.valid & b.valid
    assert both.float().mean() > 0.8
    assert (a.depth[both] - b.depth[both]).abs().median() < 1e-4


def test_each_pixels_search_span_keeps_the_frame_windows_answer(kinect):
    """``zbuffer_local_px`` (the shipped preset's 3 px): each pixel searches the z-buffer range of its own block, a
    cut of the frame's window. On a box before a wall it searches a fraction of the window's candidates and changes
    next to nothing: the same validity but for a few pixels, the same depth to a lattice step."""
    import dataclasses

    assert kinect.matching.zbuffer_range and kinect.matching.zbuffer_local_px == 3.0
    frame_only = kinect.replace(matching=dataclasses.replace(kinect.matching, zbuffer_local_px=0.0))
    scene = box_scene(1.5, 1.0)
    a, b = simulate(frame_only, scene), simulate(kinect, scene)
    pipe = DDSPipeline(kinect)
    spans = pipe.search_spans(b.depth_clean)
    assert DDSPipeline(frame_only).search_spans(b.depth_clean) is None
    first, count = pipe.search_window(b.depth_clean)
    cand = pipe.d_min + first + torch.arange(count * kinect.n_sub) / kinect.n_sub
    inside = (cand >= spans[..., :1]) & (cand <= spans[..., 1:])  # (1, 1, H, W, K)
    assert inside.sum(-1).float().mean() < 0.5 * cand.numel()
    assert (a.valid != b.valid).float().mean() < 1e-3
    both = a.valid & b.valid
    assert both.float().mean() > 0.8
    assert ((a.depth[both] - b.depth[both]).abs() > 1e-3).float().mean() < 2e-3


def test_a_cached_run_is_the_run_draw_for_draw_and_reuses_only_what_did_not_change(kinect):
    """``run(..., cache=, key=)`` (``StageCache``, what ``dds diagnose`` fits through): the frames and the generator's
    final state of an uncached run, whether the entry is new or found; a sensor that differs only after the matcher
    finds the entry, one that differs before it (its IR stage, a parameter changed in place) does not."""
    from dds_model.config import PostprocessConfig
    from dds_model.sim.pipeline import Captured, StageCache
    from tests.conftest import small_kinect

    cfg = small_kinect(kinect, 4, postprocess=PostprocessConfig(kind="normal", sigma_m=0.01))  # draws after it too
    rot = torch.eye(3).expand(2, 3, 3)
    trans = torch.tensor([[0.0, 0.0, 0.0], [0.04, 0.0, 0.0]])
    time_s = torch.tensor([0.0, 30.0])
    pipe = DDSPipeline(cfg).eval()
    with torch.no_grad():
        cap = pipe.capture_stage(MitsubaScene(box_scene()), rot, trans)
    cache = StageCache()

    def both(p, seed=5):
        """(uncached, cached) results of ``p`` and the generators' final states."""
        out = []
        for kw in ({}, {"cache": cache, "key": "box"}):
            gen = torch.Generator().manual_seed(seed)
            with torch.no_grad():
                out.append((p.run(Captured(cap.ir_clean, cap.depth_clean, cap.shadow), time_s, gen, **kw),
                            gen.get_state()))  # fmt: skip
        (a, sa), (b, sb) = out
        assert a.valid.float().mean() > 0.5
        for k in ("depth", "valid", "ir", "disparity", "peak"):
            assert torch.equal(getattr(a, k), getattr(b, k)), k
        assert torch.equal(sa, sb)  # the generator is left where the uncached run leaves it
        return a

    first = both(pipe)
    assert len(cache) == 1
    assert torch.equal(both(pipe).depth, first.depth) and len(cache) == 1  # found
    assert not torch.equal(both(pipe, seed=6).depth, first.depth) and len(cache) == 2  # another draw
    after = DDSPipeline(cfg.replace(extensions={**cfg.extensions, "depth_scale": {"scale": 1.02}})).eval()
    scaled = both(after)
    assert len(cache) == 2  # an after-matcher change reuses the matched frames
    on = first.valid & scaled.valid
    assert torch.allclose(scaled.depth[on], 1.02 * first.depth[on], atol=0.05)  # the normal noise, sigma 1 cm
    blurred = DDSPipeline(cfg.replace(extensions={**cfg.extensions, "pattern_blur": {"sigma_px": 0.3}})).eval()
    both(blurred)
    assert len(cache) == 3  # an IR-stage change does not
    with torch.no_grad():
        pipe.matcher.beta.mul_(0.5)  # in place: the same sensor file, another matcher
    both(pipe)
    assert len(cache) == 4

    # Gradients reach the after-matcher parameters, as in an uncached run; asking one of the stages before it for one
    # is an error, not a silent zero.
    grads = []
    for kw in ({}, {"cache": cache, "key": "box"}):
        p = DDSPipeline(cfg.replace(extensions={**cfg.extensions, "depth_scale": {"scale": 1.02}})).eval()
        for q in p.parameters():
            q.requires_grad_(False)
        coord = p.extensions["depth_scale"].coords["scale"]
        coord.requires_grad_(True)
        res = p.run(Captured(cap.ir_clean, cap.depth_clean, cap.shadow), time_s, torch.Generator().manual_seed(5), **kw)
        res.depth.sum().backward()
        grads.append(coord.grad.clone())
    assert float(grads[0].abs()) > 0 and torch.equal(grads[0], grads[1])
    with pytest.raises(ValueError, match="no gradient to the stages up to the matcher"):
        pipe.run(Captured(cap.ir_clean, cap.depth_clean, cap.shadow), time_s, torch.Generator(), cache=cache, key="b")
    with pytest.raises(ValueError, match="needs the key"):
        with torch.no_grad():
            pipe.run(Captured(cap.ir_clean, cap.depth_clean, cap.shadow), time_s, None, cache=cache, key="b")
