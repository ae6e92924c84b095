"""Pose and Transform messages -> 4x4 matrices (the reverse of the builders; no rclpy)."""

from __future__ import annotations

import numpy as np

from structpose_ros.core.geometry import make_pose, quaternion_to_rotation
from structpose_ros.msgs.types import PointLike, PoseLike, QuaternionLike, TransformLike


def rigid_matrix(position: PointLike, orientation: QuaternionLike, what: str = "Pose"
                 ) -> np.ndarray:
    """4x4 matrix from x/y/z and x/y/z/w attributes (Pose or Transform fields).

    Refuses a zero or non-finite quaternion and a non-finite position, naming ``what``.
    """
    q = np.array([orientation.x, orientation.y, orientation.z, orientation.w], dtype=np.float64)
    t = np.array([position.x, position.y, position.z], dtype=np.float64)
    if not np.all(np.isfinite(q)) or np.linalg.norm(q) < 1e-9 or not np.all(np.isfinite(t)):
        raise ValueError(f"{what} rotation {q.tolist()} / translation {t.tolist()} is not a "
                         "rigid transform (needs a finite, non-zero quaternion)")
    return make_pose(quaternion_to_rotation(q), t)


def pose_matrix(pose_msg: PoseLike) -> np.ndarray:
    """4x4 matrix of a ``geometry_msgs/Pose``-like object; refuses a zero or NaN quaternion."""
    return rigid_matrix(pose_msg.position, pose_msg.orientation, "Pose")


def transform_matrix(transform_msg: TransformLike) -> np.ndarray:
    """4x4 of a ``geometry_msgs/Transform``-like object (translation + rotation quaternion)."""
    return rigid_matrix(transform_msg.translation, transform_msg.rotation, "transform")
