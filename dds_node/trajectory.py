"""Camera trajectories of a launch file: when each frame is due and where the camera is then.

Poses are camera optical frame to world ((3, 3) rotation, (3,) translation in metres), as in capture folders.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dds_model.base.conventions import rpy_deg_to_matrix
from dds_model.base.errors import ConfigError
from dds_model.data.io import read_frames_csv
from dds_node.launch import OrbitTrajectory, PosesFileTrajectory, StaticTrajectory, Trajectory

Pose = tuple[np.ndarray, np.ndarray]  # (rotation (3, 3), translation (3,) m)
WORLD_DOWN = np.array([0.0, 1.0, 0.0])  # scene files have the optical frame's y (down) as the world's down
NS_PER_S = 1e9


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(3, 3) optical-to-world rotation of a camera at ``eye`` looking at ``target`` with its y axis towards world down.

    Raises:
        ValueError: if the camera would look straight up or down (the roll is then undefined).
    """
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    x = np.cross(WORLD_DOWN, z)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: the viewing direction is vertical")
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def orbit_pose(traj: OrbitTrajectory, t_s: float) -> Pose:
    """The orbiting camera's pose ``t_s`` seconds after the start."""
    phase = 2.0 * math.pi * t_s / traj.period_s
    if traj.arc_deg >= 360.0:
        angle = math.radians(traj.start_deg) + phase
    else:
        angle = math.radians(traj.start_deg) + math.radians(traj.arc_deg / 2.0) * math.sin(phase)
    c = np.asarray(traj.centre_m, float)
    eye = c + np.array([traj.radius_m * math.sin(angle), -traj.height_m, -traj.radius_m * math.cos(angle)])
    return look_at(eye, c), eye


@dataclass(frozen=True)
class PosesFile:
    """The stamps and poses of a frames.csv."""

    stamps_ns: np.ndarray  # (N,) int64, strictly increasing
    rotations: np.ndarray  # (N, 3, 3)
    translations: np.ndarray  # (N, 3) metres


def read_poses_file(path: str | Path) -> PosesFile:
    """Read the stamp and pose columns of a capture folder's frames.csv (the depth column is not needed here).

    Raises:
        ConfigError: naming the file and the line at fault.
    """
    path = Path(path)
    stamps, rots, trans = [], [], []
    for line_no, rec in read_frames_csv(path):
        if stamps and rec.stamp_ns <= stamps[-1]:
            raise ConfigError(path, f"line {line_no}.stamp_ns", f"stamps must increase, {rec.stamp_ns} <= {stamps[-1]}")
        stamps.append(rec.stamp_ns)
        rots.append(rec.rotation)
        trans.append(rec.translation)
    if not stamps:
        raise ConfigError(path, "", "no frames")
    return PosesFile(np.array(stamps, dtype=np.int64), np.stack(rots), np.stack(trans))


class Schedule:
    """When frame ``i`` is due (seconds after the start) and the camera pose for it.

    Args:
        trajectory: the launch file's trajectory.
        fps: frames per second (static and orbit trajectories).
    Raises:
        ConfigError: for a poses file that cannot be read, or one that should loop with a single pose.
    """

    def __init__(self, trajectory: Trajectory, fps: float | None, source: str = ""):
        self.trajectory = trajectory
        self.fps = fps
        self.poses: PosesFile | None = None
        if isinstance(trajectory, PosesFileTrajectory):
            self.poses = read_poses_file(trajectory.path)
            n = len(self.poses.stamps_ns)
            if trajectory.loop and n < 2:
                raise ConfigError(source, "trajectory.loop", "a poses file needs at least 2 poses to loop")
            rel = (self.poses.stamps_ns - self.poses.stamps_ns[0]) / NS_PER_S
            self._offsets_s = rel / trajectory.speed
            # The gap between the last pose and the first of the next loop is the file's median period.
            period = float(np.median(np.diff(rel))) if n > 1 else 0.0
            self._loop_s = (rel[-1] + period) / trajectory.speed
        elif fps is None:
            raise ValueError("fps is required for static and orbit trajectories")
        elif isinstance(trajectory, StaticTrajectory):
            self._static = (rpy_deg_to_matrix(trajectory.rotation_rpy_deg), np.asarray(trajectory.translation, float))

    @property
    def length(self) -> int | None:
        """Number of frames, or None for an endless trajectory."""
        if self.poses is not None and not self.trajectory.loop:
            return len(self.poses.stamps_ns)
        return None

    def due_s(self, i: int) -> float:
        """Seconds after the start at which frame ``i`` (0-based) is due."""
        if self.poses is None:
            return i / self.fps
        n = len(self.poses.stamps_ns)
        return (i // n) * self._loop_s + float(self._offsets_s[i % n])

    def pose(self, i: int, t_s: float) -> Pose:
        """Pose for frame ``i`` captured ``t_s`` seconds after the start (the orbit follows the capture time, so a
        frame's pose always matches its stamp, even when rendering falls behind)."""
        traj = self.trajectory
        if isinstance(traj, StaticTrajectory):
            return self._static
        if isinstance(traj, OrbitTrajectory):
            return orbit_pose(traj, t_s)
        k = i % len(self.poses.stamps_ns)
        return self.poses.rotations[k], self.poses.translations[k]
