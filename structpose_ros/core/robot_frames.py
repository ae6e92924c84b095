"""From the model's camera-to-scene pose to the poses a robot uses (pure numpy, no rclpy).

Frames (all right-handed, metres):

* ``scene``: the frame the model was trained in (7-Scenes' world frame, or the synthetic
  room's). :attr:`Prediction.pose_cam_to_world` maps camera points into it.
* ``map``: the robot's z-up map frame. ``scene_to_map`` (4x4) maps scene points into map
  points, ``X_map = scene_to_map @ X_scene``: it is the pose of the scene frame in the map.
* ``camera``: the image's OpenCV optical frame (x right, y down, z forward).
* ``base``: the robot's base frame. ``camera_to_base`` (4x4) is the pose of the camera
  optical frame in the base frame, ``X_base = camera_to_base @ X_cam`` (what
  ``tf2_echo base_link camera_color_optical_frame`` prints).

Hence the camera's pose in the map is ``scene_to_map @ pose_cam_to_scene`` and the base's
``scene_to_map @ pose_cam_to_scene @ inv(camera_to_base)``.

ROS parameters give a transform as 7 numbers ``[x, y, z, qx, qy, qz, qw]`` (translation in
metres, then a unit quaternion), the order of tf2's ``static_transform_publisher``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from structpose_ros.core.covariance import (
    CovarianceScale,
    RawCovariance,
    finish_covariance,
    propagate_covariance,
)
from structpose_ros.core.geometry import (
    invert_pose,
    make_pose,
    project_to_rotation,
    quaternion_to_rotation,
    rotation_to_quaternion,
)

#: How far from 1 the norm of a parameter quaternion may be; within it, it is normalised.
QUATERNION_NORM_TOLERANCE = 1e-3


def transform_from_list(values: Sequence[float], name: str = "transform") -> np.ndarray:
    """4x4 transform of ``[x, y, z, qx, qy, qz, qw]``; ValueError naming ``name`` otherwise.

    The quaternion must have norm 1 within :data:`QUATERNION_NORM_TOLERANCE` (it is then
    normalised); all values must be finite.
    """
    try:
        v = np.asarray([float(x) for x in values], dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be 7 numbers [x, y, z, qx, qy, qz, qw], "
                         f"got {list(values)!r}") from None
    if v.shape != (7,):
        raise ValueError(f"{name} must be 7 numbers [x, y, z, qx, qy, qz, qw], got "
                         f"{v.size}: {v.tolist()}")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{name} has non-finite values: {v.tolist()}")
    norm = float(np.linalg.norm(v[3:]))
    if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
        raise ValueError(f"{name} quaternion {v[3:].tolist()} has norm {norm:.6g}, not 1 "
                         f"(tolerance {QUATERNION_NORM_TOLERANCE:g})")
    return make_pose(quaternion_to_rotation(v[3:] / norm), v[:3])


def transform_to_list(T: np.ndarray) -> list[float]:
    """``[x, y, z, qx, qy, qz, qw]`` of a 4x4 rigid transform (inverse of transform_from_list)."""
    T = np.asarray(T, dtype=np.float64)
    q = rotation_to_quaternion(project_to_rotation(T[:3, :3]))
    return [float(x) for x in T[:3, 3]] + [float(x) for x in q]


def position_quaternion(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(position (3,), unit quaternion (x, y, z, w) with w >= 0) of a 4x4 pose.

    Raises ValueError for a non-finite pose or a rotation block that is not a rotation.
    """
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        raise ValueError(f"pose must be a finite 4x4 matrix, got {pose!r}")
    return pose[:3, 3].copy(), rotation_to_quaternion(project_to_rotation(pose[:3, :3]))


@dataclass(frozen=True)
class RobotFrames:
    """The fixed transforms between the model's scene frame and the robot's frames.

    ``scene_to_map``: pose of the scene frame in the map (4x4). ``camera_to_base``: pose of
    the camera optical frame in the base frame (4x4), or None when the base is the camera.
    """

    scene_to_map: np.ndarray
    camera_to_base: np.ndarray | None = None

    @classmethod
    def identity(cls) -> "RobotFrames":
        """Scene frame = map frame, no base frame."""
        return cls(np.eye(4), None)

    def camera_in_map(self, pose_cam_to_scene: np.ndarray) -> np.ndarray:
        """4x4 pose of the camera optical frame in the map."""
        return np.asarray(self.scene_to_map) @ np.asarray(pose_cam_to_scene, dtype=np.float64)

    def base_in_map(self, pose_cam_to_scene: np.ndarray) -> np.ndarray:
        """4x4 pose of the base frame (the camera's without ``camera_to_base``) in the map."""
        cam = self.camera_in_map(pose_cam_to_scene)
        return cam if self.camera_to_base is None else cam @ invert_pose(self.camera_to_base)


@dataclass(frozen=True)
class RobotPose:
    """What the node publishes for one frame (map frame, metres, radians).

    ``camera_in_map``: pose of the camera optical frame; ``base_in_map``: pose of the base
    frame (= camera's without ``camera_to_base``); ``covariance``: 6x6 of ``base_in_map``,
    (x, y, z, rotation about map X, Y, Z), see :mod:`structpose_ros.core.covariance`.
    """

    camera_in_map: np.ndarray
    base_in_map: np.ndarray
    covariance: np.ndarray
    quality: float


def robot_pose(pose_cam_to_scene: np.ndarray, raw: RawCovariance, quality: float,
               frames: RobotFrames, covariance_scale: CovarianceScale) -> RobotPose:
    """The published poses and covariance of an aligned camera pose in the scene.

    ``raw``: the uncalibrated covariance blocks of that alignment
    (:func:`~structpose_ros.core.covariance.raw_covariance`).
    """
    pose = np.asarray(pose_cam_to_scene, dtype=np.float64)
    cov = propagate_covariance(finish_covariance(raw, covariance_scale), pose,
                               frames.scene_to_map, frames.camera_to_base)
    return RobotPose(frames.camera_in_map(pose), frames.base_in_map(pose), cov, float(quality))
