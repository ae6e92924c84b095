"""Plain stand-ins for the ROS 2 messages structpose_ros writes, and numpy <-> message helpers.

The dataclasses carry the same field names and types as the ROS 2 Jazzy messages
(``sensor_msgs/msg/Image``, ``CameraInfo``, ``geometry_msgs/msg/PoseStamped`` ...), so the
MCAP CDR encoder, :mod:`structpose_ros.data.image_conv` and the helpers below treat them,
rclpy messages and messages decoded from a bag alike (duck typing; no rclpy import here).

Helpers that build a message take ``msg_factory``: a message class called with no arguments
(e.g. ``sensor_msgs.msg.CameraInfo``), an existing message object to fill, or None for the
dataclass here. Stamps are integer nanoseconds since the epoch of the clock used
(``builtin_interfaces/Time`` sec + nanosec).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from structpose_ros.geometry import (
    make_pose,
    project_to_rotation,
    quaternion_to_rotation,
    rotation_to_quaternion,
)


@dataclass
class Time:
    """builtin_interfaces/msg/Time."""

    sec: int = 0
    nanosec: int = 0


@dataclass
class Header:
    """std_msgs/msg/Header."""

    stamp: Time = field(default_factory=Time)
    frame_id: str = ""


@dataclass
class Image:
    """sensor_msgs/msg/Image: ``data`` holds ``step * height`` bytes, row after row."""

    header: Header = field(default_factory=Header)
    height: int = 0
    width: int = 0
    encoding: str = ""
    is_bigendian: int = 0
    step: int = 0
    data: bytes = b""


@dataclass
class RegionOfInterest:
    """sensor_msgs/msg/RegionOfInterest."""

    x_offset: int = 0
    y_offset: int = 0
    height: int = 0
    width: int = 0
    do_rectify: bool = False


@dataclass
class CameraInfo:
    """sensor_msgs/msg/CameraInfo; ``k``, ``r`` row-major 3x3, ``p`` row-major 3x4."""

    header: Header = field(default_factory=Header)
    height: int = 0
    width: int = 0
    distortion_model: str = ""
    d: list[float] = field(default_factory=list)
    k: list[float] = field(default_factory=lambda: [0.0] * 9)
    r: list[float] = field(default_factory=lambda: [0.0] * 9)
    p: list[float] = field(default_factory=lambda: [0.0] * 12)
    binning_x: int = 0
    binning_y: int = 0
    roi: RegionOfInterest = field(default_factory=RegionOfInterest)


@dataclass
class Point:
    """geometry_msgs/msg/Point (metres)."""

    x: float = 0.0
    y: float = 0.0
    z: float = 0.0


@dataclass
class Quaternion:
    """geometry_msgs/msg/Quaternion (x, y, z, w)."""

    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    w: float = 1.0


@dataclass
class Pose:
    """geometry_msgs/msg/Pose."""

    position: Point = field(default_factory=Point)
    orientation: Quaternion = field(default_factory=Quaternion)


@dataclass
class PoseStamped:
    """geometry_msgs/msg/PoseStamped."""

    header: Header = field(default_factory=Header)
    pose: Pose = field(default_factory=Pose)


def make_message(msg_factory: Any, default: type) -> Any:
    """A message to fill: ``msg_factory()`` if callable, else ``msg_factory`` or ``default()``."""
    if msg_factory is None:
        return default()
    return msg_factory() if callable(msg_factory) else msg_factory


def stamp_to_ns(stamp: Any) -> int:
    """Nanoseconds of a ``builtin_interfaces/Time``-like object (``sec``, ``nanosec``)."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def set_header(header: Any, stamp_ns: int, frame_id: str) -> None:
    """Fill a ``std_msgs/Header``-like object in place; ``stamp_ns`` must be >= 0."""
    if stamp_ns < 0:
        raise ValueError(f"Header.stamp {stamp_ns} ns is negative")
    header.stamp.sec, header.stamp.nanosec = divmod(int(stamp_ns), 1_000_000_000)
    header.frame_id = str(frame_id)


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
    msg = make_message(msg_factory, CameraInfo)
    set_header(msg.header, stamp_ns, frame_id)
    msg.width, msg.height = int(width), int(height)
    msg.distortion_model = distortion_model
    msg.d = [float(x) for x in (np.zeros(5) if D is None else np.ravel(D))]
    msg.k = [float(x) for x in K.ravel()]
    msg.r = [float(x) for x in np.eye(3).ravel()]
    msg.p = [float(x) for x in np.hstack([K, np.zeros((3, 1))]).ravel()]
    return msg


def camera_info_K(msg: Any) -> np.ndarray:
    """The 3x3 intrinsics of a CameraInfo-like message; refuses a non-finite or zero focal K."""
    K = np.asarray(list(msg.k), dtype=np.float64)
    if K.size != 9 or not np.all(np.isfinite(K)) or K[0] <= 0 or K[4] <= 0:
        raise ValueError(f"CameraInfo.k {K.tolist()} is not a pinhole matrix "
                         "(needs 9 finite values with fx, fy > 0)")
    return K.reshape(3, 3)


def pose_stamped(pose: np.ndarray, stamp_ns: int, frame_id: str, msg_factory: Any = None) -> Any:
    """PoseStamped of a 4x4 pose; ``frame_id`` is the frame the pose is expressed in."""
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        raise ValueError(f"PoseStamped.pose needs a finite 4x4 matrix, got {pose!r}")
    msg = make_message(msg_factory, PoseStamped)
    set_header(msg.header, stamp_ns, frame_id)
    q = rotation_to_quaternion(project_to_rotation(pose[:3, :3]))
    p, o = msg.pose.position, msg.pose.orientation
    p.x, p.y, p.z = (float(v) for v in pose[:3, 3])
    o.x, o.y, o.z, o.w = (float(v) for v in q)
    return msg


def rigid_matrix(position: Any, orientation: Any, what: str = "Pose") -> np.ndarray:
    """4x4 matrix from x/y/z and x/y/z/w attributes (Pose or Transform fields).

    Refuses a zero or non-finite quaternion and a non-finite position, naming ``what``.
    """
    q = np.array([orientation.x, orientation.y, orientation.z, orientation.w], dtype=np.float64)
    t = np.array([position.x, position.y, position.z], dtype=np.float64)
    if not np.all(np.isfinite(q)) or np.linalg.norm(q) < 1e-9 or not np.all(np.isfinite(t)):
        raise ValueError(f"{what} rotation {q.tolist()} / translation {t.tolist()} is not a "
                         "rigid transform (needs a finite, non-zero quaternion)")
    return make_pose(quaternion_to_rotation(q), t)


def pose_matrix(pose_msg: Any) -> np.ndarray:
    """4x4 matrix of a ``geometry_msgs/Pose``-like object; refuses a zero or NaN quaternion."""
    return rigid_matrix(pose_msg.position, pose_msg.orientation, "Pose")
