"""What the client learns from a node besides its images: the camera_info of the depth and colour cameras (by stamp),
the static tf tree (``/tf_static``: where each stream's optical frame is, for ``get_extrinsics_to``) and the node's
configured and achieved rates (``/diagnostics``: ``target_fps`` and ``achieved_fps``).

The node publishes ``/tf_static`` once at its start and again with ``/diagnostics`` every ``status_period_s`` (Zenoh
keeps nothing for a late subscriber), so a client that connects learns both within a status period or a frame,
whichever is longer. The pipeline's ``start`` and ``config.resolve`` wait for them as a RealSense's open reads its
calibration: a profile's ``fps()`` is the rate the node runs at, its extrinsics the published transforms.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict

import numpy as np

from dds_model.base.conventions import quaternion_xyzw_to_matrix
from dds_node.client.rs_types import extrinsics, stream
from dds_node.wire import (
    CAMERA_INFO,
    DIAGNOSTIC_ARRAY,
    DIAGNOSTICS_TOPIC,
    TF_MESSAGE,
    TF_STATIC_TOPIC,
    TopicLayout,
    deserialize,
    resolve_topic,
    unpack_attachment,
)

CAMERA_INFOS_KEPT = 8  # recent camera_info messages kept per camera, to pair with images by stamp
NOT_AVAILABLE = "Requested extrinsics are not available!"  # librealsense's message
# A frame's pose in the root of its tf chain: (root frame, (3, 3) rotation, (3,) translation in metres).
FramePose = tuple[str, np.ndarray, np.ndarray]


def frame_tree(msg) -> dict[str, FramePose]:
    """Every frame of a tf2_msgs/TFMessage with its pose in the root of its chain (a frame with no parent in the
    message: camera_link, world), composed along the parent links. A frame that is its own ancestor is left out."""
    links = {}
    for tf in msg.transforms:
        q, t = tf.transform.rotation, tf.transform.translation
        links[tf.child_frame_id] = (tf.header.frame_id, quaternion_xyzw_to_matrix([q.x, q.y, q.z, q.w]),
                                    np.array([t.x, t.y, t.z], dtype=np.float64))  # fmt: skip
    poses: dict[str, FramePose] = {}

    def pose(frame: str, seen: tuple[str, ...]) -> FramePose | None:
        if frame in poses:
            return poses[frame]
        if frame not in links:
            return frame, np.eye(3), np.zeros(3)  # a root
        if frame in seen:
            return None
        parent, r, t = links[frame]
        up = pose(parent, (*seen, frame))
        if up is None:
            return None
        root, r_up, t_up = up
        poses[frame] = (root, r_up @ r, r_up @ t + t_up)
        return poses[frame]

    for child in links:
        pose(child, ())
    roots = {p[0] for p in poses.values()}
    poses.update({r: (r, np.eye(3), np.zeros(3)) for r in roots})
    return poses


def extrinsics_between(tree: dict[str, FramePose] | None, from_frame: str | None, to_frame: str | None) -> extrinsics:
    """librealsense's extrinsics from one optical frame to another: p_to = R p_from + t, ``rotation`` column-major,
    ``translation`` in metres. The identity for one frame.

    Raises:
        RuntimeError: "Requested extrinsics are not available!" when a frame is not in the tree (or in another one).
    """
    if from_frame == to_frame:
        return extrinsics()
    if tree is None or from_frame not in tree or to_frame not in tree or tree[from_frame][0] != tree[to_frame][0]:
        raise RuntimeError(f"{NOT_AVAILABLE} ({from_frame} -> {to_frame} is not in /tf_static)")
    _, r_a, t_a = tree[from_frame]
    _, r_b, t_b = tree[to_frame]
    # p_root = R_a p_from + t_a = R_b p_to + t_b  =>  p_to = R_b^T R_a p_from + R_b^T (t_a - t_b)
    r = r_b.T @ r_a
    t = r_b.T @ (t_a - t_b)
    return extrinsics([float(v) for v in r.flatten(order="F")], [float(v) for v in t])


class NodeState:
    """The node's calibration, tf tree and rates as they arrive over Zenoh (callbacks on Zenoh's thread).

    Args:
        namespace: the node's namespace.
        layout: its topic names (``topic_profile``).
    """

    def __init__(self, namespace: str, layout: TopicLayout):
        self.namespace, self.layout = namespace, layout
        self.cond = threading.Condition()
        self.infos: dict[stream, OrderedDict[int, bytes]] = {stream.depth: OrderedDict(), stream.color: OrderedDict()}
        self.tree: dict[str, FramePose] | None = None
        self.target_fps: float | None = None  # the launch file's fps; 0.0 when a poses file's stamps set the pace
        self.achieved_fps: float | None = None

    def topics(self) -> list[tuple[str, object]]:
        """(topic, callback) of everything to subscribe to."""
        ns, lay = self.namespace, self.layout
        return [(resolve_topic(ns, lay.depth_info), lambda s: self.on_info(stream.depth, s)),
                (resolve_topic(ns, lay.color_info), lambda s: self.on_info(stream.color, s)),
                (TF_STATIC_TOPIC, self.on_tf_static), (DIAGNOSTICS_TOPIC, self.on_diagnostics)]  # fmt: skip

    @property
    def has_color(self) -> bool:
        """Whether the node publishes a colour stream (its optical frame is in /tf_static)."""
        return self.tree is not None and self.layout.color_frame in self.tree

    def on_info(self, kind: stream, sample) -> None:
        att = sample.attachment
        info = unpack_attachment(None if att is None else att.to_bytes())
        with self.cond:
            infos = self.infos[kind]
            infos[info.stamp_ns if info is not None else 0] = sample.payload.to_bytes()
            while len(infos) > CAMERA_INFOS_KEPT:
                infos.popitem(last=False)
            self.cond.notify_all()

    def on_tf_static(self, sample) -> None:
        tree = frame_tree(deserialize(sample.payload.to_bytes(), TF_MESSAGE))
        with self.cond:
            self.tree = tree
            self.cond.notify_all()

    def on_diagnostics(self, sample) -> None:
        msg = deserialize(sample.payload.to_bytes(), DIAGNOSTIC_ARRAY)
        values = {kv.key: kv.value for status in msg.status for kv in status.values}
        with self.cond:
            if "achieved_fps" in values:
                self.achieved_fps = float(values["achieved_fps"])
            if "target_fps" in values:  # "stamps" when a poses file sets the pace
                target = values["target_fps"]
                self.target_fps = 0.0 if target == "stamps" else float(target)
            self.cond.notify_all()

    def info_at(self, kind: stream, stamp_ns: int):
        """The CameraInfo bytes of ``kind`` published with the frame of ``stamp_ns``, or None (call with the lock)."""
        return self.infos[kind].get(stamp_ns)

    def newest_info(self, kind: stream):
        """The newest CameraInfo of ``kind`` (a message), or None."""
        with self.cond:
            infos = self.infos[kind]
            return deserialize(next(reversed(infos.values())), CAMERA_INFO) if infos else None

    def wait(self, endpoint: str, timeout_ms: int, color: bool) -> None:
        """Wait for the depth camera_info, /tf_static and /diagnostics (and, with ``color`` on a node that has a
        colour stream, its camera_info).

        Raises:
            RuntimeError: "No device connected: ..." naming what did not arrive within ``timeout_ms``.
        """
        deadline = time.monotonic() + timeout_ms / 1000.0
        ns, lay = self.namespace, self.layout

        def missing() -> list[str]:
            out = [] if self.infos[stream.depth] else [resolve_topic(ns, lay.depth_info)]
            out += [] if self.tree is not None else [TF_STATIC_TOPIC]
            out += [] if self.target_fps is not None else [DIAGNOSTICS_TOPIC]
            if not out and color and self.has_color and not self.infos[stream.color]:
                out.append(resolve_topic(ns, lay.color_info))
            return out

        with self.cond:
            while (lost := missing()) and (left := deadline - time.monotonic()) > 0:
                self.cond.wait(left)
        if lost:
            raise RuntimeError(f"No device connected: no {' or '.join(lost)} from {endpoint} within {timeout_ms} ms")
