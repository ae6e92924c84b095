"""Plain stand-ins for the ROS 2 messages structpose_ros writes (no rclpy).

The dataclasses carry the same field names and types as the ROS 2 Jazzy messages
(``sensor_msgs/msg/Image``, ``CameraInfo``, ``geometry_msgs/msg/PoseStamped`` ...), so the
MCAP CDR encoder and the builders of :mod:`structpose_ros.msgs.builders` treat them, rclpy
messages and messages decoded from a bag alike (duck typing).

Builders take ``msg_factory``: a message class called with no arguments (e.g.
``sensor_msgs.msg.CameraInfo``), an existing message object to fill, or None for the
dataclass here (:func:`make_message`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol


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
class CompressedImage:
    """sensor_msgs/msg/CompressedImage; ``format`` e.g. ``bgr8; jpeg compressed bgr8``."""

    header: Header = field(default_factory=Header)
    format: str = ""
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


@dataclass
class PoseWithCovariance:
    """geometry_msgs/msg/PoseWithCovariance: 6x6 row-major covariance of x y z rx ry rz."""

    pose: Pose = field(default_factory=Pose)
    covariance: list[float] = field(default_factory=lambda: [0.0] * 36)


@dataclass
class PoseWithCovarianceStamped:
    """geometry_msgs/msg/PoseWithCovarianceStamped."""

    header: Header = field(default_factory=Header)
    pose: PoseWithCovariance = field(default_factory=PoseWithCovariance)


def make_message(msg_factory: Any, default: type) -> Any:
    """A message to fill: ``msg_factory()`` if callable, else ``msg_factory`` or ``default()``."""
    if msg_factory is None:
        return default()
    return msg_factory() if callable(msg_factory) else msg_factory


# -- the shapes of messages as the project's functions read them (rclpy messages, messages
# -- decoded from bags and the dataclasses above all have them)
class StampLike(Protocol):
    """``builtin_interfaces/Time``."""

    sec: int
    nanosec: int


class HeaderLike(Protocol):
    """``std_msgs/Header``."""

    stamp: StampLike
    frame_id: str


class ImageLike(Protocol):
    """``sensor_msgs/Image`` as the checks read it (``data``: any bytes-like or int list)."""

    header: HeaderLike
    height: int
    width: int
    encoding: str
    is_bigendian: int
    step: int
    data: Any


class CompressedImageLike(Protocol):
    """``sensor_msgs/CompressedImage``: ``format`` as image_transport writes it."""

    header: HeaderLike
    format: str
    data: Any


class CameraInfoLike(Protocol):
    """``sensor_msgs/CameraInfo`` as the checks read it."""

    header: HeaderLike
    height: int
    width: int
    distortion_model: str
    d: Any
    k: Any


class PointLike(Protocol):
    """``geometry_msgs/Point`` or ``Vector3`` (metres)."""

    x: float
    y: float
    z: float


class QuaternionLike(Protocol):
    """``geometry_msgs/Quaternion`` (x, y, z, w)."""

    x: float
    y: float
    z: float
    w: float


class PoseLike(Protocol):
    """``geometry_msgs/Pose``."""

    position: PointLike
    orientation: QuaternionLike


class TransformLike(Protocol):
    """``geometry_msgs/Transform``."""

    translation: PointLike
    rotation: QuaternionLike
