"""The messages structpose_ros publishes and writes, built for rclpy and for bags alike.

Builders take ``msg_factory`` (:func:`structpose_ros.msgs.types.make_message`): an rclpy
message class, a message object to fill, or None for the dataclasses of
:mod:`structpose_ros.msgs.types` (which the bag writer encodes). Stamps are integer
nanoseconds; poses 4x4 matrices in metres.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from structpose_ros.core.robot_frames import position_quaternion
from structpose_ros.msgs import types as rm
from structpose_ros.msgs.images import numpy_to_image
from structpose_ros.msgs.stamps import set_header


def camera_info(K: np.ndarray, width: int, height: int, stamp_ns: int, frame_id: str,
                D: np.ndarray | None = None, distortion_model: str = "plumb_bob",
                msg_factory: Any = None) -> Any:
    """CameraInfo of a pinhole camera with intrinsics ``K`` (3x3, pixels) and image size.

    ``R`` is the identity and ``P = [K | 0]`` (a monocular camera whose images are already
    rectified); ``D`` defaults to five zeros (plumb_bob without distortion).
    """
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise ValueError(f"CameraInfo.k must come from a finite 3x3 matrix, got {K!r}")
    msg = rm.make_message(msg_factory, rm.CameraInfo)
    set_header(msg.header, stamp_ns, frame_id)
    msg.width, msg.height = int(width), int(height)
    msg.distortion_model = distortion_model
    msg.d = [float(x) for x in (np.zeros(5) if D is None else np.ravel(D))]
    msg.k = [float(x) for x in K.ravel()]
    msg.r = [float(x) for x in np.eye(3).ravel()]
    msg.p = [float(x) for x in np.hstack([K, np.zeros((3, 1))]).ravel()]
    return msg


def fill_pose(pose_msg: rm.PoseLike, pose: np.ndarray) -> None:
    """Write a 4x4 pose into a geometry_msgs/Pose-like object (unit quaternion, w >= 0).

    Raises ValueError for a non-finite pose.
    """
    t, q = position_quaternion(pose)
    p, o = pose_msg.position, pose_msg.orientation
    p.x, p.y, p.z = (float(v) for v in t)
    o.x, o.y, o.z, o.w = (float(v) for v in q)


def pose_stamped(pose: np.ndarray, stamp_ns: int, frame_id: str, msg_factory: Any = None
                 ) -> Any:
    """PoseStamped of a 4x4 pose expressed in ``frame_id``."""
    msg = rm.make_message(msg_factory, rm.PoseStamped)
    set_header(msg.header, stamp_ns, frame_id)
    fill_pose(msg.pose, pose)
    return msg


def check_covariance(cov: np.ndarray) -> np.ndarray:
    """``cov`` as a finite, symmetric, positive definite 6x6 array, or ValueError."""
    cov = np.asarray(cov, dtype=np.float64)
    if cov.shape != (6, 6) or not np.all(np.isfinite(cov)):
        raise ValueError(f"covariance must be a finite 6x6 matrix, got shape {cov.shape}")
    if not np.allclose(cov, cov.T, rtol=0, atol=1e-12 * max(1.0, float(np.abs(cov).max()))):
        raise ValueError("covariance is not symmetric")
    if np.linalg.eigvalsh(cov).min() <= 0:
        raise ValueError("covariance is not positive definite")
    return cov


def pose_with_covariance_stamped(pose: np.ndarray, cov: np.ndarray, stamp_ns: int,
                                 frame_id: str, msg_factory: Any = None) -> Any:
    """PoseWithCovarianceStamped (what Nav2's AMCL takes as /initialpose).

    ``cov``: 6x6 (x, y, z, rotation about the frame's X, Y, Z), written row-major.
    """
    cov = check_covariance(cov)
    msg = rm.make_message(msg_factory, rm.PoseWithCovarianceStamped)
    set_header(msg.header, stamp_ns, frame_id)
    fill_pose(msg.pose.pose, pose)
    msg.pose.covariance = [float(v) for v in cov.ravel()]
    return msg


def image_message(arr: np.ndarray, encoding: str, stamp_ns: int, frame_id: str,
                  msg_factory: Any = None) -> Any:
    """sensor_msgs/Image of an array (see :func:`structpose_ros.msgs.images.numpy_to_image`)."""
    return numpy_to_image(arr, encoding, msg_factory, stamp=stamp_ns, frame_id=frame_id)
