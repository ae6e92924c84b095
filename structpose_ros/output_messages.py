"""The messages the relocalizer publishes, built for rclpy and for bags alike (no rclpy).

Builders take ``msg_factory`` like :mod:`structpose_ros.data.ros_messages`: an rclpy message
class, a message object to fill, or None for the dataclasses here (which the bag writer
encodes). Stamps are integer nanoseconds.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from structpose_ros.data import ros_messages as rm
from structpose_ros.data.image_conv import numpy_to_image
from structpose_ros.debug_images import depth_image, endpoint_error_image, weights_image
from structpose_ros.pose_output import position_quaternion

#: Debug topics (relative to the node's private namespace) and their image builders.
DEBUG_TOPICS = ("depth", "weights", "endpoint_error")


@dataclass
class PoseWithCovariance:
    """geometry_msgs/msg/PoseWithCovariance: 6x6 row-major covariance of x y z rx ry rz."""

    pose: rm.Pose = field(default_factory=rm.Pose)
    covariance: list[float] = field(default_factory=lambda: [0.0] * 36)


@dataclass
class PoseWithCovarianceStamped:
    """geometry_msgs/msg/PoseWithCovarianceStamped."""

    header: rm.Header = field(default_factory=rm.Header)
    pose: PoseWithCovariance = field(default_factory=PoseWithCovariance)


def fill_pose(pose_msg: Any, pose: np.ndarray) -> None:
    """Write a 4x4 pose into a geometry_msgs/Pose-like object (unit quaternion, w >= 0)."""
    t, q = position_quaternion(pose)
    p, o = pose_msg.position, pose_msg.orientation
    p.x, p.y, p.z = (float(v) for v in t)
    o.x, o.y, o.z, o.w = (float(v) for v in q)


def pose_stamped(pose: np.ndarray, stamp_ns: int, frame_id: str, msg_factory: Any = None
                 ) -> Any:
    """PoseStamped of a 4x4 pose expressed in ``frame_id``."""
    msg = rm.make_message(msg_factory, rm.PoseStamped)
    rm.set_header(msg.header, stamp_ns, frame_id)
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
    msg = rm.make_message(msg_factory, PoseWithCovarianceStamped)
    rm.set_header(msg.header, stamp_ns, frame_id)
    fill_pose(msg.pose.pose, pose)
    msg.pose.covariance = [float(v) for v in cov.ravel()]
    return msg


def debug_images(prediction: Any, max_depth_m: float) -> dict[str, np.ndarray]:
    """Colour (bgr8) debug images of a prediction, keyed by :data:`DEBUG_TOPICS` names."""
    return {"depth": depth_image(prediction.depth_m, max_depth_m),
            "weights": weights_image(prediction.weights),
            "endpoint_error": endpoint_error_image(prediction.endpoint_error_m)}


def debug_raw(prediction: Any) -> dict[str, np.ndarray]:
    """The raw float32 maps (metres, weights in [0, 1]) keyed like :func:`debug_images`."""
    return {"depth": np.asarray(prediction.depth_m, dtype=np.float32),
            "weights": np.asarray(prediction.weights, dtype=np.float32),
            "endpoint_error": np.asarray(prediction.endpoint_error_m, dtype=np.float32)}


def image_message(arr: np.ndarray, encoding: str, stamp_ns: int, frame_id: str,
                  msg_factory: Any = None) -> Any:
    """sensor_msgs/Image of an array (see :func:`structpose_ros.data.image_conv.numpy_to_image`)."""
    return numpy_to_image(arr, encoding, msg_factory, stamp=stamp_ns, frame_id=frame_id)
