"""``pose-from-scan``: the poses of known objects from one measured depth frame, through the simulator's ray trace.

The loss (``ScanFit.loss``) compares the scene's ray-traced depth with the measured one on every pixel the
measurement holds: Geman-McClure, rho(r) = r^2 / (r^2 + c^2) with c = ``LOSS_SCALE_M`` (about three times the
shipped preset's depth noise at a metre), a pixel where the model has no surface or predicts the projector's shadow
(so the device could not have measured it) counting as a full outlier (rho = 1). It is what the fit is judged by:
the loss before and after, the best iterate kept, the global stage's choice.

Its gradient is no way down (see docs/inverse.md): a ray trace's depth moves only along the pixel's ray, so a pixel
that changes surface (the object's silhouette, every face edge) carries no gradient, and those pixels are most of
the loss's change for a shift across the view (at the issue's start, d loss / d ty from Mitsuba's AD was a fifth of
its finite difference, two of the six coordinates had the wrong sign). The descent therefore works on what the
render tells (visibility) with correspondences that follow the surfaces: a symmetric robust point-to-plane
objective between the object's visible surface (the pixels the ray trace gives it, occlusions and self-occlusion
included) and the scan's points the static scene does not explain, solved by damped Gauss-Newton steps on a twist
of each object (rotation in radians about its current origin, translation in metres: the step has the problem's
units, where Adam's first steps moved every coordinate by the same amount). Correspondences are recomputed from a
fresh render at every step; the scale of the robust weights shrinks from ``C_START_M`` to ``C_END_M``.

A global stage runs short descents from the start turned about each of the object's axes (``GLOBAL_ANGLES_DEG``)
and keeps the start with the lowest loss (a near tie goes to the smaller turn: a box turned by 180 deg is the same
box), so a partial view that a local descent would fit with the wrong faces is settled first.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np
import torch

from dds_model.base.conventions import matrix_to_rpy_deg, pixel_rays_optical
from dds_model.config import SensorConfig
from dds_model.sim.scene import MitsubaScene, ObjectMotion, trace_object_index

LOSS_SCALE_M = 0.03  # Geman-McClure scale of the reported loss (the shipped preset: |noise| p90 17 mm at 1.1 .. 1.5 m)
SHADOW_MARGIN_M = 0.01  # a surface point is in the projector's shadow when its occluder is this much nearer
STATIC_MARGIN_M = 0.02  # a scan point nearer than the static scene by more than this belongs to a movable object
FIT_TOLERANCE_M = 0.03  # a pixel is explained when |model - scan| is below this (converged's test)
CONVERGED_SHARE = 0.8  # converged: the loss fell and this share of each object's pixels and of its scan points fit
C_START_M, C_END_M = 0.10, 0.02  # the correspondences' robust scale, shrinking geometrically over the steps
POINT_WEIGHT = 0.05  # weight of the point-to-point part (holds the slide along a face that point-to-plane leaves)
DAMPING = 1e-3  # Levenberg-Marquardt damping, share of the normal matrix's diagonal
GLOBAL_ANGLES_DEG = (-45.0, 45.0, 180.0)  # turns about each object axis tried by the global stage
GLOBAL_STEPS = 8  # descent steps per global candidate
GLOBAL_TIE = 0.03  # candidates within this share of the best loss count as tied (the smaller turn wins)
MAX_PIXELS = 20_000  # pixels compared at most (a stride over larger frames)
LOSS_TIE = 0.005  # a descent keeps its last iterate unless its loss is worse than the best by more than this share
GOF_SEED_OFFSET = 100  # goodness: the simulated scan's noise seed, past the model's draws
GOF_RATIO = 3.0  # converged: an object's loss at most this times the loss a correct fit would have (goodness)
SENSOR_DRAWS = 2  # noise draws averaged for the simulated sensor's depth
MIN_STEP_DEG, MIN_STEP_M = 0.005, 2e-5  # a step below both ends the descent
# polish: compass search on the ray-traced loss against the corrected measurement, from these steps (halved
# POLISH_LEVELS - 1 times: 8 .. 1 mm, 0.8 .. 0.1 deg); the Gauss-Newton fixed point can sit 1.5 to 2 cm from the
# loss's minimum when a slide along a face is held only by the silhouettes (bracket-wall-2, docs/inverse.md)
POLISH_STEP_M, POLISH_STEP_DEG, POLISH_LEVELS = 0.008, 0.8, 4
ICP_POINTS, ICP_DISTANCE_M, ICP_ITERATIONS = 5000, 0.1, 60  # icp_start: model points, correspondence distance, steps
ICP_MIN_FITNESS = 0.5  # icp_start: the share of scan points within ICP_DISTANCE_M of the model at ICP's end, at least
ICP_MIN_POINTS = 10  # icp_start: unexplained scan points near the object, at least


def rotation_exp(omega: np.ndarray) -> np.ndarray:
    """Rodrigues: the rotation matrix of the rotation vector ``omega`` (radians)."""
    theta = float(np.linalg.norm(omega))
    if theta < 1e-12:
        return np.eye(3)
    k = omega / theta
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(theta) * kx + (1 - math.cos(theta)) * kx @ kx


@dataclass
class Poses:
    """Each movable object's motion from its scene-file pose: rotation (3, 3) about its origin (world axes), then
    translation (3,) metres, world frame (ObjectMotion's convention)."""

    rotation: dict[int, np.ndarray]
    translation: dict[int, np.ndarray]

    @staticmethod
    def identity(indices) -> Poses:
        return Poses({i: np.eye(3) for i in indices}, {i: np.zeros(3) for i in indices})

    def copy(self) -> Poses:
        rotation = {i: r.copy() for i, r in self.rotation.items()}
        return Poses(rotation, {i: t.copy() for i, t in self.translation.items()})

    def rpy_deg(self, i: int) -> np.ndarray:
        return matrix_to_rpy_deg(self.rotation[i])


@dataclass
class Render:
    """The scene traced at some poses, flat over pixels, camera frame (``points`` may carry gradients)."""

    points: torch.Tensor  # (N, 3) metres
    normals: np.ndarray  # (N, 3)
    hit: np.ndarray  # (N,) bool
    shadowed: np.ndarray  # (N,) bool: the projector cannot light it
    object_id: np.ndarray  # (N,) int64, -1 where no hit


@dataclass
class Fit:
    """A descent's outcome: the best poses, their loss, the history rows, the objects in sight at those poses."""

    poses: Poses
    loss: float
    history: list[dict] = field(default_factory=list)
    in_sight: frozenset[int] = frozenset()  # object indices the render at ``poses`` hits (set by ``descend``)


def _fit(poses: Poses, loss: float, render: Render) -> Fit:
    return Fit(poses.copy(), loss, in_sight=frozenset(np.unique(render.object_id[render.object_id >= 0]).tolist()))


class ScanFit:
    """The measured frame, the scene and the movable objects: renders, the loss and the descent.

    Args:
        sensor: the sensor (image size, intrinsics, baseline).
        ms: the scene; ``indices`` the objects to fit (the others are static).
        rotation, translation: camera optical frame to world, (3, 3) and (3,).
        measured: (H, W) metres, 0 = no data.
        max_pixels: compare at most this many pixels (every k-th row and column of a larger frame).
    """

    def __init__(self, sensor: SensorConfig, ms: MitsubaScene, indices, rotation, translation, measured: np.ndarray,
                 pipe=None, seed: int = 0, max_pixels: int = MAX_PIXELS):  # fmt: skip
        self.sensor, self.ms, self.indices = sensor, ms, tuple(indices)
        self.pipe, self.seed = pipe, seed
        self._sensor_cache: dict = {}
        self.cam_r = torch.as_tensor(rotation, dtype=torch.float32)
        self.cam_t = torch.as_tensor(translation, dtype=torch.float32)
        self._r = self.cam_r.numpy().astype(np.float64)
        self._t = self.cam_t.numpy().astype(np.float64)
        rays = pixel_rays_optical(sensor.width_px, sensor.height_px, sensor.fx_px, sensor.fy_px, sensor.cx_px,
                                  sensor.cy_px)  # fmt: skip
        # Every stride-th pixel, so that at most max_pixels take part (MAX_PIXELS: a 640 x 480 frame every 4th).
        self.stride = s = max(1, math.ceil(math.sqrt(measured.size / max_pixels)))
        self.rays = rays[::s, ::s].reshape(-1, 3).to(torch.float32)
        measured = measured[::s, ::s]
        self.shape = measured.shape
        self.measured = measured.reshape(-1).astype(np.float64)
        self.valid = self.measured > 0
        self.retarget(self.measured)
        # What the static scene (every object but the fitted ones) explains: its depth, the fitted ones removed.
        static = self.render(None, removed=True)
        z_s = static.points[:, 2].detach().numpy().astype(np.float64)
        self.foreground = self.valid & (~static.hit | (self.z_m < z_s - STATIC_MARGIN_M))

    def retarget(self, z: np.ndarray) -> None:
        """Fit to depth ``z`` (N,) instead (the measurement less the sensor's predicted error); validity stays."""
        self.z_m = np.where(self.valid, z, 0.0)
        self.q_world = self.to_world(self.rays.numpy().astype(np.float64) * self.z_m[:, None])

    def retarget_to_sensor(self, poses: Poses) -> None:
        """Fit to the measurement less the simulated sensor's error at ``poses`` (its depth less the ray trace's)."""
        z, ray = self.sensor_depth(poses)
        self.retarget(self.measured - np.where(ray > 0, z - ray, 0.0))

    def sensor_depth(self, poses: Poses) -> tuple[np.ndarray, np.ndarray]:
        """What the simulated sensor measures at ``poses``: the mean over SENSOR_DRAWS noise draws (seed, seed + 1,
        the same at every pose) of its valid depth, the ray-traced depth where no draw is valid; and the ray-traced
        depth, both (N,) metres, 0 where nothing is hit."""
        key = tuple((i, tuple(np.round(poses.rotation[i], 12).ravel()), tuple(np.round(poses.translation[i], 12)))
                    for i in self.indices)  # fmt: skip
        if key in self._sensor_cache:
            return self._sensor_cache[key]
        motion = self.motion(poses)[0]
        total, count, ray = 0.0, 0.0, None
        with torch.no_grad():
            for k in range(SENSOR_DRAWS):
                res = self.pipe(self.ms, self.cam_r, self.cam_t, motion, torch.Generator().manual_seed(self.seed + k))
                st = self.stride
                ok = (res.valid & (res.depth > 0))[0, 0, ::st, ::st].reshape(-1).numpy()
                total = total + np.where(ok, res.depth[0, 0, ::st, ::st].reshape(-1).numpy(), 0.0)
                count = count + ok
                ray = res.depth_clean[0, 0, ::st, ::st].reshape(-1).numpy().astype(np.float64)
        z = np.where(count > 0, total / np.maximum(count, 1), ray)
        self._sensor_cache = {key: (z, ray)}
        return z, ray

    def sensor_loss(self, poses: Poses) -> float:
        """The loss of the simulated sensor's depth (``sensor_depth``) against the measurement (module doc)."""
        z, _ = self.sensor_depth(poses)
        with torch.no_grad():
            render = self.render(poses)
            saved, self.z_m = self.z_m, self.measured
            try:
                return float(self.pixel_loss(render, torch.from_numpy(z.astype(np.float32))))
            finally:
                self.z_m = saved

    def sensor_stage(self, poses: Poses, rounds: int, steps: int) -> tuple[Fit, list[dict]]:
        """Rounds of: the simulated sensor's error at the current poses (its depth less the ray trace's) taken off
        the measurement, Gauss-Newton steps against that (a fixed-point iteration: at the true poses the corrected
        measurement is the ray trace, up to the noise). The last round's end unless ``sensor_loss`` finds it worse
        than the start or another round's end by more than LOSS_TIE (that loss has the scan's noise in it: near the
        minimum it is flatter than the estimate's own spread)."""
        best = Fit(poses.copy(), self.sensor_loss(poses))
        rows = []
        for k in range(rounds):
            self.retarget_to_sensor(poses)
            fit = self.descend(poses, steps, label=f"sensor {k}")
            rows += fit.history
            poses = fit.poses
            loss = self.sensor_loss(poses)
            if loss < best.loss:
                best = Fit(poses.copy(), loss)
        self.retarget(self.measured)
        if loss <= best.loss * (1 + LOSS_TIE):
            best = Fit(poses.copy(), loss)
        return best, rows

    def polish(self, best: Fit) -> Fit:
        """A compass search from ``best`` on what the descent's correspondences only stand in for: the ray-traced
        loss (``loss``) against the measurement less the simulated sensor's error at ``best`` (as ``sensor_stage``
        corrects it). Each object's six coordinates (a turn about its origin, a shift) are tried by +- the step in
        turn, any lower loss taken at once; the steps halve when none is lower (POLISH_STEP_M / POLISH_STEP_DEG,
        POLISH_LEVELS). The end is kept unless ``sensor_loss`` finds it worse than ``best`` by more than LOSS_TIE."""
        poses = best.poses
        self.retarget_to_sensor(poses)
        try:
            loss = self.loss(poses)[0]
            for level in range(POLISH_LEVELS):
                steps = [math.radians(POLISH_STEP_DEG)] * 3 + [POLISH_STEP_M] * 3
                steps = [h / 2**level for h in steps]
                lowered = True
                while lowered:
                    lowered = False
                    for i, k, sign in itertools.product(self.indices, range(6), (1.0, -1.0)):
                        trial = _nudged(poses, i, k, sign * steps[k])
                        trial_loss = self.loss(trial)[0]
                        if trial_loss < loss:
                            poses, loss, lowered = trial, trial_loss, True
        finally:
            self.retarget(self.measured)
        end = self.sensor_loss(poses)
        if end <= best.loss * (1 + LOSS_TIE):
            return Fit(poses.copy(), end, [self.history_row(0, loss, poses, "polish")])
        return Fit(best.poses.copy(), best.loss, [self.history_row(0, loss, poses, "polish (not kept)")])

    def to_world(self, x: np.ndarray) -> np.ndarray:
        return x @ self._r.T + self._t

    def motion(self, poses: Poses | None, removed: bool = False, grad: bool = False):
        """The ObjectMotion of ``poses`` (None: the file poses); ``removed``: the fitted objects shrunk to a point.
        With ``grad``, also the (rpy, translation) leaf tensors of each fitted object."""
        n = self.ms.num_objects
        rpy, trans, scale = torch.zeros(n, 3), torch.zeros(n, 3), torch.ones(n)
        leaves = {}
        for i in self.indices:
            if removed:
                scale[i] = 0.0
            elif poses is not None:
                r = torch.tensor(poses.rpy_deg(i), dtype=torch.float32, requires_grad=grad)
                t = torch.tensor(poses.translation[i], dtype=torch.float32, requires_grad=grad)
                leaves[i] = (r, t)
        if leaves:
            one = torch.eye(n)
            rpy = rpy + sum(one[i][:, None] * r[None] for i, (r, _) in leaves.items())
            trans = trans + sum(one[i][:, None] * t[None] for i, (_, t) in leaves.items())
        return ObjectMotion(translation=trans, rotation_rpy_deg=rpy, scale=scale), leaves

    def render(self, poses: Poses | None, removed: bool = False, motion: ObjectMotion | None = None) -> Render:
        if motion is None:
            motion = self.motion(poses, removed)[0]
        hits = self.ms.trace_camera(self.rays, self.cam_r, self.cam_t, self.sensor.baseline_m, motion)
        hit = hits.hit.numpy()
        z = hits.points[:, 2].detach().numpy()
        shadowed = hit & (z - hits.occluder_z.detach().numpy() > SHADOW_MARGIN_M)
        ids = trace_object_index(self.ms, self.rays, self.cam_r, self.cam_t) if not removed else np.full(len(hit), -1)
        return Render(hits.points, hits.normals.detach().numpy().astype(np.float64), hit, shadowed, ids)

    def pixel_loss(self, render: Render, z: torch.Tensor | None = None) -> torch.Tensor:
        """The loss (module doc) as a tensor: the mean over measured pixels of rho, misses and shadows 1."""
        z = render.points[:, 2] if z is None else z
        m = torch.from_numpy(self.valid)
        ok = torch.from_numpy(render.hit & ~render.shadowed) & m
        r = torch.where(ok, z - torch.from_numpy(self.z_m.astype(np.float32)), torch.zeros_like(z))
        rho = torch.where(ok, r * r / (r * r + LOSS_SCALE_M**2), torch.ones_like(z))
        return (rho * m).sum() / m.sum().clamp_min(1)

    def loss(self, poses: Poses) -> tuple[float, Render]:
        with torch.no_grad():
            render = self.render(poses)
            return float(self.pixel_loss(render)), render

    def residual_map(self, render: Render) -> np.ndarray:
        """(H, W) model minus measured depth, metres, NaN where either has none (or the model predicts a shadow)."""
        z = render.points[:, 2].detach().numpy().astype(np.float64)
        ok = self.valid & render.hit & ~render.shadowed
        return np.where(ok, z - self.z_m, np.nan).reshape(self.shape)

    def fit_shares(self, render: Render) -> dict[int, tuple[float, float]]:
        """Per fitted object: (share of its lit, measured pixels the scan matches, share of the scan's points that
        the static scene does not explain, near the object, that the model matches), FIT_TOLERANCE_M."""
        z = render.points[:, 2].detach().numpy().astype(np.float64)
        close = self.valid & render.hit & (np.abs(z - self.z_m) < FIT_TOLERANCE_M)
        out = {}
        for i in self.indices:
            own = (render.object_id == i) & ~render.shadowed & self.valid
            support = float(close[own].mean()) if own.any() else 0.0
            near = self._near(render, i) & self.foreground
            coverage = float(close[near].mean()) if near.any() else 0.0
            out[i] = (support, coverage)
        return out

    def goodness(self, poses: Poses) -> dict[int, tuple[float, float]]:
        """Per fitted object: (its loss against the measurement, the loss a correct fit would have), both over the
        object's pixels and the unexplained scan points near it. The second is the simulator's answer: a scan
        simulated at ``poses`` with other noise draws (seed + GOF_SEED_OFFSET) against the same model depth, so the
        sensor's noise, lattice and holes are in both."""
        z, _ = self.sensor_depth(poses)
        with torch.no_grad():
            render = self.render(poses)
            res = self.pipe(self.ms, self.cam_r, self.cam_t, self.motion(poses)[0],
                            torch.Generator().manual_seed(self.seed + GOF_SEED_OFFSET))  # fmt: skip
        st = self.stride
        sim = np.where(res.valid[0, 0, ::st, ::st].reshape(-1).numpy(), res.depth[0, 0, ::st, ::st].reshape(-1).numpy(),
                       0.0)  # fmt: skip
        lit = render.hit & ~render.shadowed

        def rho(measured: np.ndarray, where: np.ndarray) -> float:
            use = where & (measured > 0)
            r = z - measured
            v = np.where(lit, r * r / (r * r + LOSS_SCALE_M**2), 1.0)
            return float(v[use].mean()) if use.any() else 1.0

        out = {}
        for i in self.indices:
            own = (render.object_id == i) | (self._near(render, i) & self.foreground)
            out[i] = (rho(self.measured, own), rho(sim, own))
        return out

    def _near(self, render: Render, i: int) -> np.ndarray:
        """Pixels within the object's image bounding box grown by half its size (its scan points, roughly)."""
        own = (render.object_id == i).reshape(self.shape)
        mask = np.zeros(self.shape, dtype=bool)
        if own.any():
            rows, cols = np.nonzero(own)
            h, w = (rows.max() - rows.min() + 1) // 2, (cols.max() - cols.min() + 1) // 2
            mask[max(0, rows.min() - h) : rows.max() + h + 1, max(0, cols.min() - w) : cols.max() + w + 1] = True
        return mask.reshape(-1)

    def pairs(self, poses: Poses, render: Render, c: float) -> dict[int, tuple[np.ndarray, list]]:
        """The descent's correspondences at ``render``, per fitted object: (its current origin (3,), world, and a
        list of (q, p, n, w, sign)): scan points q, model points p, model normals n (world frame, (K, 3)), robust
        weights w (K,) (Geman-McClure in the 3D distance, scale ``c``), sign -1 for scan -> model pairs (each
        unexplained scan point to its nearest visible model point, of any fitted object) and +1 for model -> scan
        pairs (each visible model point to its nearest unexplained scan point)."""
        p_world = self.to_world(render.points.detach().numpy().astype(np.float64))
        n_world = render.normals @ self._r.T
        fg = np.nonzero(self.foreground)[0]
        # Model points only where the device measured something: the block matcher leaves holes along an
        # object's edges (at 160 x 120, 29 % of a box's pixels on a table), and a model point there, paired with
        # the nearest scan point inside the face, pulls the object into its own holes (box-table-1 from its true
        # pose: 1.34 cm down into the table with them, 0.15 cm without).
        own = {i: np.nonzero((render.object_id == i) & render.hit & self.valid)[0] for i in self.indices}
        model = np.concatenate([own[i] for i in self.indices])
        out = {}
        if model.size == 0 or fg.size == 0:
            return out
        owner = np.concatenate([np.full(own[i].size, i) for i in self.indices])
        d_sm, j_sm = _nearest(self.q_world[fg], p_world[model])
        d_ms, j_ms = _nearest(p_world[model], self.q_world[fg])
        for i in self.indices:
            origin = np.asarray(self.ms.origins[i].numpy(), dtype=np.float64) + poses.translation[i]
            a = owner[j_sm] == i
            pm = model[j_sm[a]]
            b = owner == i
            rows = [(self.q_world[fg[a]], p_world[pm], n_world[pm], d_sm[a], -1.0),
                    (self.q_world[fg[j_ms[b]]], p_world[model[b]], n_world[model[b]], d_ms[b], 1.0)]  # fmt: skip
            out[i] = (origin, [(q, p, n, 1.0 / (1.0 + (d / c) ** 2) ** 2 / max(1, len(d)), sign)
                               for q, p, n, d, sign in rows if len(q)])  # fmt: skip
        return out

    @staticmethod
    def energy(origin: np.ndarray, rows: list, xi: np.ndarray) -> float:
        """The objective of ``pairs``' rows after the twist xi = (omega (rad), v (m)) of the object about
        ``origin``: sum of w ((n . (p' - q))^2 + POINT_WEIGHT |p' - q|^2), p' = o + R(omega) (p - o) + v."""
        rot = rotation_exp(np.asarray(xi[:3], dtype=np.float64))
        total = 0.0
        for q, p, n, w, _ in rows:
            moved = origin + (p - origin) @ rot.T + xi[3:]
            total += float(np.sum(w * np.sum(n * (moved - q), axis=1) ** 2))
            total += POINT_WEIGHT * float(np.sum(w[:, None] * (moved - q) ** 2))
        return total

    @staticmethod
    def normal_equations(origin: np.ndarray, rows: list) -> tuple[np.ndarray, np.ndarray]:
        """Gauss-Newton's (H, g) of ``energy`` at xi = 0: energy(xi) ~ E0 + 2 g . xi + xi . H xi."""
        h, g = np.zeros((6, 6)), np.zeros(6)
        for q, p, n, w, _ in rows:
            u = p - origin
            # n . (p' - q) with p' = p + omega x u + v: d/d(omega, v) = (u x n, n).
            jac = np.concatenate([np.cross(u, n), n], axis=1)
            r = np.sum(n * (p - q), axis=1)
            h += jac.T @ (jac * w[:, None])
            g += jac.T @ (w * r)
            for k in range(3):  # point-to-point, component k: d/d omega = u x e_k, d/dv = e_k
                e = np.zeros(3)
                e[k] = 1.0
                jk = np.concatenate([np.cross(u, np.broadcast_to(e, u.shape)), np.broadcast_to(e, u.shape)], axis=1)
                rk = p[:, k] - q[:, k]
                h += POINT_WEIGHT * jk.T @ (jk * w[:, None])
                g += POINT_WEIGHT * jk.T @ (w * rk)
        return h, g

    def step(self, poses: Poses, render: Render, c: float) -> Poses:
        """One damped Gauss-Newton step of the symmetric robust point-to-plane objective (module doc)."""
        new = poses.copy()
        for i, (origin, rows) in self.pairs(poses, render, c).items():
            h, g = self.normal_equations(origin, rows)
            if not h.any():
                continue
            xi = -np.linalg.solve(h + DAMPING * np.diag(np.diag(h)) + 1e-12 * np.eye(6), g)
            new.rotation[i] = rotation_exp(xi[:3]) @ poses.rotation[i]
            new.translation[i] = poses.translation[i] + xi[3:]
        return new

    def descend(self, poses: Poses, steps: int, label: str = "", history: bool = True) -> Fit:
        """``steps`` Gauss-Newton steps from ``poses``; the best iterate by the loss (the start included)."""
        loss, render = self.loss(poses)
        best = _fit(poses, loss, render)
        rows = []
        for k in range(steps):
            c = C_START_M * (C_END_M / C_START_M) ** (k / max(1, steps - 1))
            if history:
                rows.append(self.history_row(k, loss, poses, label, c))
            new = self.step(poses, render, c)
            moved = max(_turn_deg(new.rotation[i] @ poses.rotation[i].T) for i in self.indices)
            shift = max(float(np.linalg.norm(new.translation[i] - poses.translation[i])) for i in self.indices)
            poses = new
            loss, render = self.loss(poses)
            if loss < best.loss:
                best = _fit(poses, loss, render)
            if moved < MIN_STEP_DEG and shift < MIN_STEP_M:
                break
        if history:
            rows.append(self.history_row(len(rows), loss, poses, label))
        # The descent's own end unless the loss says it is worse: near the minimum the loss is as flat as the
        # scan's noise, and the Gauss-Newton fixed point is the better estimate there.
        if loss <= best.loss * (1 + LOSS_TIE):
            best = _fit(poses, loss, render)
        best.history = rows
        return best

    def history_row(self, step: int, loss: float, poses: Poses, label: str, c: float = C_END_M) -> dict:
        """A history.csv row: the step, the loss, the robust scale, the stage, each object's motion."""
        row = {"step": step, "loss": loss, "c_m": c, "stage": label}
        for i in self.indices:
            prefix = "" if len(self.indices) == 1 else f"{self.ms.config.objects[i].name}."
            r, t = poses.rpy_deg(i), poses.translation[i]
            row.update({f"{prefix}d_roll_deg": r[0], f"{prefix}d_pitch_deg": r[1], f"{prefix}d_yaw_deg": r[2],
                        f"{prefix}d_tx_m": t[0], f"{prefix}d_ty_m": t[1], f"{prefix}d_tz_m": t[2]})  # fmt: skip
        return row

    def global_stage(self, poses: Poses, turns: bool = True, icp: bool = False) -> tuple[Poses, list[dict], dict]:
        """Each fitted object in turn (the others held): a translation start, the file's or the one that puts the
        object's visible centroid on the centroid of the unexplained scan points near it, whichever a short descent
        fits better; then short descents from it turned about each of the object's axes by GLOBAL_ANGLES_DEG
        (``turns``); with ``icp``, one more from ``icp_start``. The lowest loss wins (among the candidates that
        leave the object in sight); a near tie (GLOBAL_TIE) goes to the smaller turn from the start. Without
        ``turns``: the file's start and ICP's only, and the winner's start (not its short descent) is returned.
        Returns the poses, a row per candidate and, per object name, the winning candidate's label ("file",
        "centroid", "turned y 45", "icp")."""
        rows, won = [], {}
        for i in self.indices:
            name = self.ms.config.objects[i].name
            starts = [poses]
            if turns:
                starts.append(poses.copy())
                starts[1].translation[i] = poses.translation[i] + self._centroid_shift(poses, i)
            fits = [self._descend_one(p, i) for p in starts]
            rows += [{"object": name, "start": s, "axis": "", "turn_deg": 0.0, "loss": f.loss}
                     for s, f in zip(("file", "centroid"), fits, strict=False)]  # fmt: skip
            k = min(range(len(fits)), key=lambda j: (fits[j].loss, j))
            base = starts[k]
            # (loss, turn, the short descent's end, label, its start, whether the end leaves the object in sight)
            tried = [(fits[k].loss, 0.0, fits[k].poses, ("file", "centroid")[k], base, i in fits[k].in_sight)]
            r_file = _file_rotation(self.ms, i)
            for axis in range(3 if turns else 0):
                for angle in GLOBAL_ANGLES_DEG:
                    start = base.copy()
                    start.rotation[i] = base.rotation[i] @ r_file @ rotation_exp(_axis(axis, angle)) @ r_file.T
                    fit = self._descend_one(start, i)
                    tried.append((fit.loss, abs(angle), fit.poses, f"turned {'xyz'[axis]} {angle:g}", start,
                                  i in fit.in_sight))  # fmt: skip
                    rows.append({"object": name, "start": "turned", "axis": "xyz"[axis], "turn_deg": angle,
                                 "loss": fit.loss})  # fmt: skip
            if icp:
                start, why = self.icp_start(poses, i)
                if start is None:
                    rows.append({"object": name, "start": "icp", "axis": "", "turn_deg": None, "loss": None,
                                 "rejected": why})  # fmt: skip
                else:
                    turn = _turn_deg(start.rotation[i] @ poses.rotation[i].T)
                    fit = self._descend_one(start, i)
                    tried.append((fit.loss, turn, fit.poses, "icp", start, i in fit.in_sight))
                    rows.append({"object": name, "start": "icp", "axis": "", "turn_deg": turn, "loss": fit.loss})
            # A candidate that moved the object out of sight explains nothing of it (its loss can still be lower
            # than a poor fit's: the object's scan pixels then cost what they cost anyway).
            tried = [t for t in tried if t[5]] or tried[:1]
            best = min(t[0] for t in tried)
            tied = [t for t in tried if t[0] <= best * (1 + GLOBAL_TIE) + 1e-4]
            _, _, end, won[name], begin, _ = min(tied, key=lambda t: (t[1], t[0]))
            # Without the turns (--no-global), the local descent starts from the winner's start: the file's start
            # winning gives the same fit as without ICP.
            poses = end if turns else begin
        return poses, rows, won

    def icp_start(self, poses: Poses, i: int) -> tuple[Poses | None, str]:
        """open3d's point-to-plane ICP of object ``i`` from ``poses``: the unexplained scan points near it (the
        source) against ICP_POINTS points sampled on its model at ``poses`` (the target, its faces' normals),
        ICP_DISTANCE_M correspondences, ICP_ITERATIONS iterations; the transform found, inverted, moves the model
        onto the scan. A start for the global stage, never the answer by itself. (None, why) when there is nothing
        to register or ICP ran off: fewer than ICP_MIN_FITNESS of the scan points within ICP_DISTANCE_M of the
        model at its end (on a partial view of flat faces the point-to-plane system can be singular along a face,
        and its first step then jumps by metres)."""
        import open3d as o3d

        _, render = self.loss(poses)
        near = self._near(render, i) & self.foreground
        if near.sum() < ICP_MIN_POINTS:
            return None, f"{int(near.sum())} unexplained scan points near the object"
        g = self.ms.geometry
        faces = g.faces[g.face_object == i].astype(np.int64)  # (its vertices at the file pose; the others unused)
        o = np.asarray(self.ms.origins[i].numpy(), dtype=np.float64)
        moved = o + (g.vertices.astype(np.float64) - o) @ poses.rotation[i].T + poses.translation[i]
        mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(moved), o3d.utility.Vector3iVector(faces))
        o3d.utility.random.seed(0)
        target = mesh.sample_points_uniformly(ICP_POINTS, use_triangle_normal=True)
        source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.q_world[near]))
        reg = o3d.pipelines.registration
        res = reg.registration_icp(source, target, ICP_DISTANCE_M, np.eye(4),
                                   reg.TransformationEstimationPointToPlane(),
                                   reg.ICPConvergenceCriteria(max_iteration=ICP_ITERATIONS))  # fmt: skip
        if res.fitness < ICP_MIN_FITNESS:
            return None, f"ICP ran off (fitness {res.fitness:.2f})"
        t = np.linalg.inv(np.asarray(res.transformation))  # x -> a x + b moves the model onto the scan
        a, b = t[:3, :3], t[:3, 3]
        out = poses.copy()
        out.rotation[i] = a @ poses.rotation[i]
        out.translation[i] = a @ (o + poses.translation[i]) + b - o
        return out, ""

    def _centroid_shift(self, poses: Poses, i: int) -> np.ndarray:
        """World translation from the object's visible centroid to that of the unexplained scan points near it."""
        _, render = self.loss(poses)
        own = render.object_id == i
        near = self._near(render, i) & self.foreground
        if not own.any() or not near.any():
            return np.zeros(3)
        p_world = self.to_world(render.points.detach().numpy().astype(np.float64)[own])
        return self.q_world[near].mean(axis=0) - p_world.mean(axis=0)

    def _descend_one(self, poses: Poses, i: int) -> Fit:
        held = ScanFitView(self, i)
        return held.descend(poses, GLOBAL_STEPS, history=False)


class ScanFitView(ScanFit):
    """The same fit with one object moving (the others held where they are)."""

    def __init__(self, parent: ScanFit, index: int):  # noqa: D107 - shares the parent's measured data and renders
        self.__dict__.update(parent.__dict__)
        self.indices = (index,)
        self._parent_indices = parent.indices

    def motion(self, poses, removed=False, grad=False):
        saved, self.indices = self.indices, self._parent_indices
        try:
            return ScanFit.motion(self, poses, removed, grad)
        finally:
            self.indices = saved


def _nudged(poses: Poses, i: int, k: int, h: float) -> Poses:
    """``poses`` with object ``i`` turned by ``h`` radians about world axis ``k`` (0 .. 2, about its current origin)
    or shifted by ``h`` metres along axis ``k`` - 3 (3 .. 5)."""
    new = poses.copy()
    if k < 3:
        new.rotation[i] = rotation_exp(h * np.eye(3)[k]) @ poses.rotation[i]
    else:
        new.translation[i] = poses.translation[i] + h * np.eye(3)[k - 3]
    return new


def _axis(axis: int, degrees: float) -> np.ndarray:
    e = np.zeros(3)
    e[axis] = math.radians(degrees)
    return e


def _file_rotation(ms: MitsubaScene, i: int) -> np.ndarray:
    from dds_model.base.conventions import rpy_deg_to_matrix

    return rpy_deg_to_matrix(ms.config.objects[i].pose.rotation_rpy_deg)


def _turn_deg(r: np.ndarray) -> float:
    return math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(r) - 1.0) / 2.0))))


def _nearest(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each row of ``a`` (N, 3), the distance to and index of its nearest row of ``b`` (M, 3) (open3d's
    nearest-neighbour search)."""
    import open3d as o3d

    nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(np.ascontiguousarray(b, dtype=np.float32)))
    nns.knn_index()
    idx, d2 = nns.knn_search(o3d.core.Tensor(np.ascontiguousarray(a, dtype=np.float32)), 1)
    return np.sqrt(d2.numpy()[:, 0].astype(np.float64)), idx.numpy()[:, 0].astype(np.int64)
