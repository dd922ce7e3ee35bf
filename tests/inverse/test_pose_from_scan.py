"""pose-from-scan on scans made by ``dds simulate`` (the shipped Kinect preset, its own noise seed): the issue's six
cases against open3d's ICP at 320 x 240; at 160 x 120 a start built to fail, several objects at once, and the gradients
(the surrogate's against finite differences; the ray-traced loss's AD against its finite differences, which shows
why the old descent went astray)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import yaml

from dds_model.cli import main
from dds_model.inverse.optimize import load_problem
from dds_model.inverse.scan_fit import Poses, ScanFit
from dds_model.sim.scene import MitsubaScene
from tests.inverse import scan_cases as sc


@pytest.fixture(scope="module")
def sensor_file(tmp_path_factory):
    return sc.small_sensor_file(tmp_path_factory.mktemp("sensor") / "small.yaml")


def _score(errors) -> float:
    """One number per pose: the larger of cm / 1 cm and deg / 2 deg (the issue's tolerance is 1)."""
    return max(errors[0] / 1.0, errors[1] / 2.0)


def test_pose_from_scan_recovers_the_six_cases_within_1_cm_and_2_deg_and_beats_icp(tmp_path):
    """The issue's six cases (a box and an asymmetric bracket mesh, on a wall and on a table seen from above), 8 ..
    10 cm and 15 .. 20 deg off at the start, scans by ``dds simulate`` with the shipped preset at 320 x 240, every
    pixel compared (--max-pixels 76800). Measured (docs/inverse.md, scan seeds 7, 8 and 9): 0.07 .. 0.55 cm and
    0.12 .. 1.01 deg, 18 of 18 within the bound; open3d's point-to-plane ICP from the same start meets it in 2 of
    those 18. One test, so that one xdist worker fits the six (about 80 s of CPU)."""
    sensor = sc.small_sensor_file(tmp_path / "half.yaml", scale=2)
    rows = {c.name: sc.run_case(c, tmp_path / c.name, sensor, ["--max-pixels", "76800"]) for c in sc.CASES}
    print("\n| case | start cm / deg | DDS cm / deg | ICP cm / deg |")
    for r in rows.values():
        print(f"| {r['case']} | {r['start'][0]:.2f} / {r['start'][1]:.2f} | {r['dds'][0]:.2f} / {r['dds'][1]:.2f} "
              f"| {r['icp'][0]:.2f} / {r['icp'][1]:.2f} |")  # fmt: skip
    for name, r in rows.items():
        assert r["start"][0] > 7.99 and r["start"][1] > 14.99, (name, r)
        assert r["dds"][0] < 1.0 and r["dds"][1] < 2.0, (name, r)
        assert r["result"]["converged"] is True, (name, r["result"])
        assert r["result"]["loss_after"] < r["result"]["loss_before"], (name, r["result"])
    dds_better = sum(_score(r["dds"]) < _score(r["icp"]) for r in rows.values())
    assert dds_better >= len(rows) - dds_better, rows


def test_a_start_60_deg_off_without_the_global_stage_is_reported_and_not_made_worse(sensor_file, tmp_path, capsys):
    """A box (symmetric) turned 60 deg about its own z axis, no global stage: the local descent goes to the box
    turned by 90 (its 0.3 x 0.25 face on the 0.25 x 0.3 one: 96 % of its pixels fit within 3 cm). result.json says
    converged false (the object's loss 0.133 where the simulator says a correct pose gives 0.016), stderr says so
    in one line, and the written pose's loss is no worse than the start's."""
    case = sc.Case("box-60", "box", "wall", (10.0, 30.0, 5.0), (0.05, 0.85), 11, 0.02, 60.0, (0.0, 0.0, 1.0))
    root = tmp_path / "c"
    sc.build(case, root, sensor_file)
    out = root / "fit"
    capsys.readouterr()
    assert main(["optimize", "--sensor", str(sensor_file), "--scene", str(root / "start.yaml"), "--task",
                 "pose-from-scan", "--capture", str(root / "cap"), "--object", "object", "--out", str(out),
                 "--no-global", "--steps", "15"]) == 0  # fmt: skip
    err = capsys.readouterr().err
    r = json.loads((out / "result.json").read_text())
    assert r["converged"] is False, r
    assert r["loss_after"] <= r["loss_before"], r
    lines = [line for line in err.splitlines() if "did not converge" in line]
    assert len(lines) == 1 and "object 'object'" in lines[0], err
    assert sc.pose_errors(case, *sc.fitted_pose(out))[1] > 10.0  # not found (so the flag is the truth)


def test_an_icp_start_is_a_candidate_not_the_answer(tmp_path):
    """A box 5 cm and 35 deg off, local descent only (``--no-global``), where open3d's ICP from the start lands
    near (measured at 320 x 240: 0.13 cm / 5.3 deg; the descent from the file's start alone 0.62 / 1.44). With
    ``--initial icp`` the ICP start wins the candidates by the loss (result.json's ``start_won``), the fit from it
    is at least as good as without it (measured 0.10 / 0.56), and the answer is the descent's, not ICP's pose. At
    160 x 120 the ICP start also wins by the loss, but the rotation there is noise (1.8 .. 2.3 deg against the
    plain fit's 0.7 .. 1.0 on scan seeds 7, 8, 9), so the comparison runs at 320 x 240."""
    sensor = sc.small_sensor_file(tmp_path / "half.yaml", scale=2)
    case = sc.Case("box-35", "box", "wall", (10.0, 30.0, 5.0), (0.05, 0.85), 14, 0.05, 35.0)
    whole = ["--no-global", "--max-pixels", "76800"]
    plain = sc.run_case(case, tmp_path / "plain", sensor, whole)
    icp = sc.run_case(case, tmp_path / "icp", sensor, [*whole, "--initial", "icp"])
    r = icp["result"]
    assert r["initial"] == "icp" and r["start_won"] == {"object": "icp"}, r
    assert [g["start"] for g in r["global_stage"]] == ["file", "icp"], r["global_stage"]
    assert plain["result"]["start_won"] == {} and plain["result"]["initial"] == "file"
    assert icp["icp"][0] < 1.0 and icp["icp"][1] < 8.0, icp  # ICP's own start is near here
    assert r["loss_after"] <= plain["result"]["loss_after"] * 1.001, (r, plain["result"])
    assert icp["dds"][0] <= plain["dds"][0] + 0.1 and icp["dds"][1] <= plain["dds"][1] + 0.2, (icp, plain)
    assert icp["dds"][0] < 1.0 and icp["dds"][1] < 2.0, icp
    r_icp, t_icp = sc.icp(case, tmp_path / "icp")
    assert np.linalg.norm(sc.fitted_pose(tmp_path / "icp" / "fit")[1] - t_icp) > 1e-3  # refined, not ICP's


@pytest.mark.parametrize("objects", [["--object", "box", "--object", "bracket"], ["--object", "all"]])
def test_two_objects_at_once(sensor_file, tmp_path, objects):
    """A box and the bracket on one wall, both started off (5 cm / 10 deg): each gets its own pose, named one by
    one or as ``--object all`` (every object but the wall, a plane)."""
    rb, tb = sc.rpy_matrix((10.0, 30.0, 5.0)), np.array([-0.17, -0.02, 0.85])
    rk, tk = sc.rpy_matrix((15.0, -30.0, 10.0)), np.array([0.17, 0.0, 0.8])
    mesh = tmp_path / "bracket.ply"
    import open3d as o3d

    o3d.io.write_triangle_mesh(str(mesh), sc.bracket_mesh())

    def scene(off: float) -> dict:
        turn = sc.axis_angle((1.0, 2.0, 0.5), 10.0 * off)
        box = {"name": "box", "primitive": "box", "size": list(sc.BOX_SIZE),
               "pose": {"translation": (tb + off * np.array([0.04, -0.03, 0.0])).tolist(),
                        "rotation_rpy_deg": sc.matrix_rpy(turn @ rb)}}  # fmt: skip
        bracket = {"name": "bracket", "mesh": mesh.name, "material": {"reflectance": 0.7},
                   "pose": {"translation": (tk + off * np.array([-0.03, 0.0, 0.04])).tolist(),
                            "rotation_rpy_deg": sc.matrix_rpy(turn.T @ rk)}}  # fmt: skip
        return {"objects": [sc.WALL, box, bracket]}

    (tmp_path / "truth.yaml").write_text(yaml.safe_dump(scene(0.0)))
    (tmp_path / "start.yaml").write_text(yaml.safe_dump(scene(1.0)))
    assert main(["simulate", "--sensor", str(sensor_file), "--scene", str(tmp_path / "truth.yaml"),
                 "--out", str(tmp_path / "cap"), "--seed", str(sc.SCAN_SEED)]) == 0  # fmt: skip
    out = tmp_path / "fit"
    assert main(["optimize", "--sensor", str(sensor_file), "--scene", str(tmp_path / "start.yaml"), "--task",
                 "pose-from-scan", "--capture", str(tmp_path / "cap"), *objects, "--out", str(out),
                 "--no-global"]) == 0  # fmt: skip
    r = json.loads((out / "result.json").read_text())
    assert set(r["objects"]) == {"box", "bracket"}
    for name, e in r["objects"].items():
        assert e["translation_error_before_m"] > 0.04 and e["rotation_error_before_deg"] > 9.0, (name, e)
        assert e["translation_error_after_m"] < 0.02 and e["rotation_error_after_deg"] < 4.0, (name, e)
    fitted = {o["name"]: o for o in yaml.safe_load((out / "scene.yaml").read_text())["objects"]}
    assert np.allclose(fitted["box"]["pose"]["translation"], tb, atol=0.02)
    assert np.allclose(fitted["bracket"]["pose"]["translation"], tk, atol=0.02)


@pytest.fixture(scope="module")
def start_fit(sensor_file, tmp_path_factory):
    """The first case's scan and start as a ScanFit, and its start render."""
    case = sc.CASES[0]
    root = sc.build(case, tmp_path_factory.mktemp("grad"), sensor_file)
    p = load_problem("pose-from-scan", sensor_file, root / "start.yaml", root / "cap", "object")
    fit = ScanFit(p.sensor, MitsubaScene(p.scene), [p.index], p.rotation, p.translation, p.measured)
    poses = Poses.identity([p.index])
    return fit, poses, p.index


def test_the_descents_gradient_matches_finite_differences_along_each_coordinate(start_fit):
    """The Gauss-Newton gradient (normal_equations' g: d energy / d xi = 2 g) against central differences of the
    energy at the start, along each of the 6 coordinates (rotation in radians about the object's origin, then
    translation in metres), the correspondences held (as within a step). float64 throughout: 1e-5 relative."""
    fit, poses, i = start_fit
    _, render = fit.loss(poses)
    origin, rows = fit.pairs(poses, render, 0.1)[i]
    _, g = fit.normal_equations(origin, rows)
    h = np.array([1e-5] * 3 + [1e-6] * 3)
    fd = [(fit.energy(origin, rows, e) - fit.energy(origin, rows, -e)) / (2 * e.sum()) / 2 for e in np.diag(h)]
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-9 * np.abs(g).max())
    assert np.abs(g).min() > 0  # every coordinate is pulled at this start


def test_the_ray_traced_losss_ad_gradient_misses_what_silhouettes_carry(start_fit):
    """Why the old descent (Adam on the ray-traced depth loss) walked away: Mitsuba's AD of the per-pixel loss
    matches its finite differences on the pixels that keep their surface (the interior, within 5 % of the largest
    component), but the full finite difference, which has the pixels that change surface at the silhouettes and
    face edges, is another vector (measured at this start: translation AD (0.667, 0.112, 0.805) per m against the
    full difference's (0.950, 0.863, 0.502), cosine 0.78, d/d ty an eighth; d/d roll of the other sign)."""
    fit, poses, i = start_fit
    motion, leaves = fit.motion(poses, grad=True)
    render = fit.render(None, motion=motion)
    rpy, trans = leaves[i]
    loss = fit.pixel_loss(render)
    loss.backward()
    ad = np.concatenate([rpy.grad.numpy(), trans.grad.numpy()]).astype(np.float64)  # per degree, per metre
    h = np.array([0.1] * 3 + [0.001] * 3)

    def per_pixel(p: Poses):
        with torch.no_grad():
            r = fit.render(p)
        z = r.points[:, 2].numpy().astype(np.float64)
        ok = fit.valid & r.hit & ~r.shadowed
        res = z - fit.z_m
        rho = np.where(ok, res**2 / (res**2 + 0.03**2), 1.0)
        return rho, r.object_id, ok

    base = per_pixel(poses)
    interior, full = np.zeros(6), np.zeros(6)
    n = fit.valid.sum()
    for k in range(6):
        ends = []
        for sign in (1.0, -1.0):
            p = poses.copy()
            if k < 3:
                from dds_model.base.conventions import rpy_deg_to_matrix

                d = np.zeros(3)
                d[k] = sign * h[k]
                p.rotation[i] = rpy_deg_to_matrix(d)
            else:
                p.translation[i] = p.translation[i] + sign * h[k] * np.eye(3)[k - 3]
            ends.append(per_pixel(p))
        (rp, ip, okp), (rm, im, okm) = ends
        keep = fit.valid & (ip == base[1]) & (im == base[1]) & (okp == base[2]) & (okm == base[2])
        interior[k] = ((rp - rm) * keep).sum() / n / (2 * h[k])
        full[k] = ((rp - rm) * fit.valid).sum() / n / (2 * h[k])
    # AD as the interior: the same pixel set as the finite difference (pixels that switch have no AD gradient).
    for block in (slice(0, 3), slice(3, 6)):
        np.testing.assert_allclose(ad[block], interior[block], atol=0.05 * np.abs(interior[block]).max())
    cosine = float(ad[3:] @ full[3:] / np.linalg.norm(ad[3:]) / np.linalg.norm(full[3:]))
    assert cosine < 0.9, (ad, full)
