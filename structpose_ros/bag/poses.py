"""Camera poses from a bag (pose topic or /tf), interpolated to the frames' stamps.

:func:`structpose_ros.bag.frames.read_frames` gives each frame (a colour image with its
depth and CameraInfo) the camera's pose in the world, interpolated to the image's header
stamp from either

* a pose topic: ``geometry_msgs/PoseStamped``, ``PoseWithCovarianceStamped`` or
  ``nav_msgs/Odometry``, whose pose is the camera's (its optical frame's) pose in the
  message's ``header.frame_id``; or
* ``/tf`` + ``/tf_static``: the transform chain from a named camera frame (default: the
  image's ``header.frame_id``) to a named world frame, composed through the tree like tf2's
  ``lookup_transform(world, camera, stamp)``, decoded from the bag's own message schemas
  (no tf2 needed).

Interpolation is spherical-linear for the rotation and linear for the translation between
the two samples around the stamp (per tf edge for ``/tf``); a stamp outside the samples'
time span, or between two samples further apart than ``max_pose_gap_s``, has no pose (tf2
also refuses to extrapolate), and the frame is skipped and counted.
Stamps are integer nanoseconds; poses 4x4 camera-to-world, metres.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from structpose_ros.bag.config import BagSourceConfig
from structpose_ros.bag.reader import BagError, DamagedBag, iter_messages
from structpose_ros.core.geometry import (
    invert_pose,
    make_pose,
    quaternion_to_rotation,
    rotation_to_quaternion,
)
from structpose_ros.msgs.poses import rigid_matrix, transform_matrix
from structpose_ros.msgs.stamps import stamp_to_ns

log = logging.getLogger(__name__)

POSE_TYPES = ("geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped",
              "nav_msgs/msg/Odometry")


# ----------------------------------------------------------------------------- interpolation
def slerp(q0: np.ndarray, q1: np.ndarray, f: float) -> np.ndarray:
    """Spherical linear interpolation of unit quaternions (x, y, z, w), shortest arc."""
    q0 = np.asarray(q0, dtype=np.float64) / np.linalg.norm(q0)
    q1 = np.asarray(q1, dtype=np.float64) / np.linalg.norm(q1)
    dot = float(np.dot(q0, q1))
    if dot < 0:
        q1, dot = -q1, -dot
    if dot > 1.0 - 1e-10:  # angle < 1.4e-5 rad: normalised lerp is exact to ~1e-15 rad
        q = q0 + f * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = np.arccos(min(dot, 1.0))
    return (np.sin((1 - f) * theta) * q0 + np.sin(f * theta) * q1) / np.sin(theta)


def interpolate_pose(pose0: np.ndarray, pose1: np.ndarray, f: float) -> np.ndarray:
    """Pose a fraction ``f`` in [0, 1] of the way from ``pose0`` to ``pose1`` (slerp + lerp)."""
    if f <= 0.0:
        return np.array(pose0, dtype=np.float64)
    if f >= 1.0:
        return np.array(pose1, dtype=np.float64)
    q = slerp(rotation_to_quaternion(pose0[:3, :3]), rotation_to_quaternion(pose1[:3, :3]), f)
    t = (1 - f) * np.asarray(pose0[:3, 3]) + f * np.asarray(pose1[:3, 3])
    return make_pose(quaternion_to_rotation(q), t)


@dataclass
class PoseTrack:
    """Time-stamped 4x4 transforms of one frame pair, interpolated on request."""

    stamps_ns: list[int] = field(default_factory=list)
    poses: list[np.ndarray] = field(default_factory=list)
    _sorted: bool = True

    def add(self, stamp_ns: int, pose: np.ndarray) -> None:
        """Add a sample; a later sample with the same stamp replaces the earlier one."""
        if self.stamps_ns and stamp_ns <= self.stamps_ns[-1]:
            self._sorted = False
        self.stamps_ns.append(int(stamp_ns))
        self.poses.append(np.asarray(pose, dtype=np.float64))

    def _sort(self) -> None:
        if self._sorted:
            return
        latest: dict[int, np.ndarray] = {}
        for s, p in zip(self.stamps_ns, self.poses, strict=True):
            latest[s] = p
        self.stamps_ns = sorted(latest)
        self.poses = [latest[s] for s in self.stamps_ns]
        self._sorted = True

    def __len__(self) -> int:
        return len(self.stamps_ns)

    def at(self, stamp_ns: int, max_gap_ns: int) -> np.ndarray | None:
        """Transform at ``stamp_ns``: exact sample, interpolation, or None (no extrapolation)."""
        self._sort()
        stamps = self.stamps_ns
        if not stamps:
            return None
        i = int(np.searchsorted(stamps, stamp_ns, side="left"))
        if i < len(stamps) and stamps[i] == stamp_ns:
            return self.poses[i].copy()
        if i == 0 or i == len(stamps):
            return None
        s0, s1 = stamps[i - 1], stamps[i]
        if s1 - s0 > max_gap_ns:
            return None
        return interpolate_pose(self.poses[i - 1], self.poses[i], (stamp_ns - s0) / (s1 - s0))


def _pose_msg_matrix(msg: Any, schema: str) -> np.ndarray:
    """Camera-to-frame 4x4 of a pose message of one of :data:`POSE_TYPES`."""
    pose = msg.pose if schema == "geometry_msgs/msg/PoseStamped" else msg.pose.pose
    return rigid_matrix(pose.position, pose.orientation, schema)


class TfTree:
    """The tf tree of a bag: per child frame its parent and its transform over time.

    Static transforms (``/tf_static``) hold for all stamps. Each edge stores
    T_parent_child (child coordinates to parent coordinates), as tf2 does.
    """

    def __init__(self) -> None:
        self.parent: dict[str, str] = {}
        self.static: dict[str, np.ndarray] = {}
        self.dynamic: dict[str, PoseTrack] = {}

    def add(self, parent: str, child: str, stamp_ns: int, T: np.ndarray, static: bool) -> None:
        """Add one TransformStamped; a child with two different parents is an error."""
        parent, child = parent.lstrip("/"), child.lstrip("/")
        known = self.parent.get(child)
        if known is not None and known != parent:
            raise BagError(f"tf: frame {child!r} has two parents, {known!r} and {parent!r}")
        self.parent[child] = parent
        if static:
            self.static[child] = T
        else:
            self.dynamic.setdefault(child, PoseTrack()).add(stamp_ns, T)

    def _chain(self, frame: str) -> list[str]:
        chain = [frame]
        while chain[-1] in self.parent:
            chain.append(self.parent[chain[-1]])
            if len(chain) > 1000:
                raise BagError(f"tf: loop in the tree above {frame!r}")
        return chain

    def _edge(self, child: str, stamp_ns: int, max_gap_ns: int) -> np.ndarray | None:
        if child in self.static:
            return self.static[child]
        return self.dynamic[child].at(stamp_ns, max_gap_ns)

    def lookup(self, target: str, source: str, stamp_ns: int, max_gap_ns: int
               ) -> np.ndarray | None:
        """T_target_source at ``stamp_ns`` (source coordinates to target), None if unknown.

        Raises BagError when the two frames are not connected in the tree at all.
        """
        target, source = target.lstrip("/"), source.lstrip("/")
        up_src, up_tgt = self._chain(source), self._chain(target)
        common = next((f for f in up_src if f in set(up_tgt)), None)
        if common is None:
            raise BagError(f"tf: frames {source!r} and {target!r} are not connected (roots "
                           f"{up_src[-1]!r} and {up_tgt[-1]!r}); frames known: "
                           f"{sorted(set(self.parent) | set(self.parent.values()))}")
        T_common_src = self._compose(up_src[:up_src.index(common)], stamp_ns, max_gap_ns)
        T_common_tgt = self._compose(up_tgt[:up_tgt.index(common)], stamp_ns, max_gap_ns)
        if T_common_src is None or T_common_tgt is None:
            return None
        return invert_pose(T_common_tgt) @ T_common_src

    def _compose(self, children: list[str], stamp_ns: int, max_gap_ns: int) -> np.ndarray | None:
        """Pose of ``children[0]`` in the parent of ``children[-1]``, or None.

        Each child's parent is the next child; None where an edge has no transform near the
        stamp.
        """
        T = np.eye(4)
        for child in children:
            edge = self._edge(child, stamp_ns, max_gap_ns)
            if edge is None:
                return None
            T = edge @ T
        return T


# ----------------------------------------------------------------------------- pose reading
@dataclass
class BagPoses:
    """Pose lookup of one bag: a pose track or a tf tree, plus what was read.

    ``damage``: why reading stopped early ("" when the bag was read to its end).
    """

    config: BagSourceConfig
    track: PoseTrack | None = None
    tree: TfTree | None = None
    frame_id: str | None = None
    messages: int = 0
    damage: str = ""

    def pose_at(self, stamp_ns: int, camera_frame: str) -> np.ndarray | None:
        """Camera-to-world pose at ``stamp_ns``, None where it cannot be interpolated."""
        gap = int(self.config.max_pose_gap_s * 1e9)
        if self.tree is not None:
            cam = self.config.tf_camera_frame or camera_frame
            return self.tree.lookup(self.config.tf_world_frame, cam, stamp_ns, gap)
        assert self.track is not None
        return self.track.at(stamp_ns, gap)

    def describe(self) -> str:
        """Where the poses came from and how many samples, in words."""
        if self.tree is not None:
            return (f"{self.config.describe()} ({self.messages} tf messages, "
                    f"{len(self.tree.parent)} frames)")
        return f"{self.config.describe()} ({self.messages} poses in {self.frame_id!r})"


def read_poses(path: str | Path, config: BagSourceConfig, keep_damaged: bool = False
               ) -> BagPoses:
    """All pose samples of a bag (pose topic or tf), decoded with the bag's schemas.

    With ``keep_damaged`` a damaged bag gives the samples before the damage (``damage``
    says where it stopped); otherwise its :class:`DamagedBag` error is raised.
    """
    path = Path(path)
    out = BagPoses(config)
    try:
        if config.tf_world_frame:
            _read_tf(path, config, out)
        else:
            _read_pose_topic(path, config, out)
    except DamagedBag as err:
        if not keep_damaged or (out.tree is not None and not out.tree.parent) or (
                out.track is not None and not len(out.track)):
            raise  # nothing readable before the damage
        out.damage = str(err)
    if out.tree is not None and not out.tree.parent:
        raise BagError(f"{path}: no transforms on {config.tf_topic} / {config.tf_static_topic}")
    if out.track is not None and not len(out.track):
        raise BagError(f"{path}: no messages on pose topic {config.pose_topic} (use "
                       "--pose-topic, or --tf-world-frame for poses from /tf)")
    return out


def _read_tf(path: Path, config: BagSourceConfig, out: BagPoses) -> None:
    out.tree = TfTree()
    for topic, schema, _, msg in iter_messages(path, {config.tf_topic, config.tf_static_topic}):
        if schema != "tf2_msgs/msg/TFMessage":
            raise BagError(f"{path}: {topic} carries {schema}, not tf2_msgs/msg/TFMessage")
        for tf in msg.transforms:
            try:
                T = transform_matrix(tf.transform)
            except ValueError as err:
                raise BagError(f"{path}: {topic} {tf.header.frame_id} -> "
                               f"{tf.child_frame_id}: {err}") from None
            out.tree.add(tf.header.frame_id, tf.child_frame_id, stamp_to_ns(tf.header.stamp),
                         T, static=topic == config.tf_static_topic)
        out.messages += 1


def _read_pose_topic(path: Path, config: BagSourceConfig, out: BagPoses) -> None:
    out.track = PoseTrack()
    for topic, schema, _, msg in iter_messages(path, {config.pose_topic}):
        if schema not in POSE_TYPES:
            raise BagError(f"{path}: pose topic {topic} carries {schema}; expected one of "
                           f"{list(POSE_TYPES)}")
        frame = msg.header.frame_id
        if out.frame_id is not None and frame != out.frame_id:
            raise BagError(f"{path}: {topic} changes frame from {out.frame_id!r} to {frame!r}")
        out.frame_id = frame
        try:
            out.track.add(stamp_to_ns(msg.header.stamp), _pose_msg_matrix(msg, schema))
        except ValueError as err:
            raise BagError(f"{path}: {topic} message {out.messages + 1}: {err}") from None
        out.messages += 1
