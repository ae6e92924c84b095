"""Bags as a robot records them, written with rosbags' writer (not the project's).

A RealSense-style camera on a robot base in a synthetic room: colour (bgr8 raw, or jpeg
CompressedImage on ``.../image_raw/compressed``), CameraInfo with every image, depth aligned
to the colour camera but stamped 5 ms later, and the poses only in ``/tf`` (``map -> odom``
at 10 Hz, ``odom -> base_link`` at 50 Hz) plus a 3-link ``/tf_static`` chain ``base_link ->
camera_link -> camera_color_frame -> camera_color_optical_frame``. The base moves along a
geodesic between key poses every 100 ms, so the tf samples at 50 Hz interpolate it exactly,
and the camera's true pose at any stamp is :func:`RobotRecording.truth`, computed here with
an interpolation of its own.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from structpose_ros.datasets.synthetic import camera_path, make_room, render_view

STORE = get_typestore(Stores.ROS2_JAZZY)
T = STORE.types
T0 = 1_700_000_000 * 10**9
KEY_NS = 100_000_000        # base key poses every 100 ms
FRAME_NS = 33_333_333       # colour at 30 Hz
FRAME_OFFSET_NS = 7_000_000  # colour stamps fall between tf samples
DEPTH_DELAY_NS = 5_000_000  # depth stamped 5 ms after its colour image
OPTICAL = "camera_color_optical_frame"
SIZE = (160, 120)
K = np.array([[131.25, 0, 79.5], [0, 131.25, 59.5], [0, 0, 1]])


def _quat(R: np.ndarray) -> np.ndarray:
    """(x, y, z, w) of a rotation matrix (w >= 0)."""
    w = np.sqrt(max(0.0, 1 + np.trace(R))) / 2
    if w > 1e-6:
        q = np.array([(R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w),
                      (R[1, 0] - R[0, 1]) / (4 * w), w])
    else:  # 180 degrees: take the largest diagonal axis
        i = int(np.argmax(np.diag(R)))
        axis = np.sqrt(np.clip((np.diag(R) + 1) / 2, 0, None))
        axis[np.arange(3) != i] *= np.sign(R[i, np.arange(3) != i] + R[np.arange(3) != i, i])
        q = np.array([*axis, 0.0])
    return q / np.linalg.norm(q)


def _matrix(q: np.ndarray, t: np.ndarray) -> np.ndarray:
    x, y, z, w = q / np.linalg.norm(q)
    M = np.eye(4)
    M[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                 [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                 [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]
    M[:3, 3] = t
    return M


def _slerp(a: np.ndarray, b: np.ndarray, f: float) -> np.ndarray:
    qa, qb = _quat(a[:3, :3]), _quat(b[:3, :3])
    if qa @ qb < 0:
        qb = -qb
    angle = np.arccos(np.clip(qa @ qb, -1, 1))
    q = qa if angle < 1e-12 else (np.sin((1 - f) * angle) * qa + np.sin(f * angle) * qb) \
        / np.sin(angle)
    return _matrix(q, (1 - f) * a[:3, 3] + f * b[:3, 3])


def _static_chain() -> list[tuple[str, str, np.ndarray]]:
    optical = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)  # optical -> body axes
    return [("base_link", "camera_link", _matrix(np.array([0, 0, 0, 1.0]), [0.12, 0.0, 1.25])),
            ("camera_link", "camera_color_frame", _matrix(np.array([0, 0, 0, 1.0]),
                                                          [0.0, 0.015, 0.0])),
            ("camera_color_frame", OPTICAL, _matrix(_quat(optical), [0, 0, 0]))]


@dataclass
class RobotRecording:
    """The trajectory of one recording: base key poses in odom and the fixed transforms."""

    map_T_odom: np.ndarray
    odom_T_base_keys: np.ndarray  # (k, 4, 4), one every KEY_NS from T0
    base_T_optical: np.ndarray
    frame_stamps: list[int]

    def odom_T_base(self, stamp_ns: int) -> np.ndarray:
        i, rest = divmod(stamp_ns - T0, KEY_NS)
        if i >= len(self.odom_T_base_keys) - 1:
            return self.odom_T_base_keys[-1]
        return _slerp(self.odom_T_base_keys[i], self.odom_T_base_keys[i + 1], rest / KEY_NS)

    def truth(self, stamp_ns: int) -> np.ndarray:
        """The colour camera's pose (optical frame) in ``map`` at ``stamp_ns``."""
        return self.map_T_odom @ self.odom_T_base(stamp_ns) @ self.base_T_optical


def plan(frames: int = 16, seed: int = 0) -> tuple[object, RobotRecording]:
    """A room and a recording of ``frames`` colour images along a camera path through it."""
    room = make_room(seed)
    base_T_optical = np.eye(4)
    for _, _, T_link in _static_chain():
        base_T_optical = base_T_optical @ T_link
    duration = frames * FRAME_NS + FRAME_OFFSET_NS
    keys = int(np.ceil(duration / KEY_NS)) + 2
    cams = camera_path(room, np.random.default_rng([seed, 7]), keys)
    map_T_odom = _matrix(np.array([0, 0, np.sin(0.04), np.cos(0.04)]), [0.3, -0.2, 0.0])
    odom_T_base = np.stack([np.linalg.inv(map_T_odom) @ c @ np.linalg.inv(base_T_optical)
                            for c in cams])
    stamps = [T0 + FRAME_OFFSET_NS + i * FRAME_NS for i in range(frames)]
    return room, RobotRecording(map_T_odom, odom_T_base, base_T_optical, stamps)


def _header(stamp_ns: int, frame_id: str) -> object:
    sec, nanosec = divmod(stamp_ns, 10**9)
    return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec,
                                                                          nanosec=nanosec),
                                    frame_id=frame_id)


def _transform(stamp_ns: int, parent: str, child: str, M: np.ndarray) -> object:
    q = _quat(M[:3, :3])
    return T["geometry_msgs/msg/TransformStamped"](
        header=_header(stamp_ns, parent), child_frame_id=child,
        transform=T["geometry_msgs/msg/Transform"](
            translation=T["geometry_msgs/msg/Vector3"](x=M[0, 3], y=M[1, 3], z=M[2, 3]),
            rotation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3])))


def _camera_info(stamp_ns: int) -> object:
    return T["sensor_msgs/msg/CameraInfo"](
        header=_header(stamp_ns, OPTICAL), height=SIZE[1], width=SIZE[0],
        distortion_model="plumb_bob", d=np.zeros(5), k=K.ravel(), r=np.eye(3).ravel(),
        p=np.hstack([K, np.zeros((3, 1))]).ravel(), binning_x=0, binning_y=0,
        roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0,
                                                  do_rectify=False))


def _colour(stamp_ns: int, rgb: np.ndarray, compressed: bool) -> tuple[str, str, object]:
    if compressed:
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                               [cv2.IMWRITE_JPEG_QUALITY, 95])
        assert ok
        return ("/camera/color/image_raw/compressed", "sensor_msgs/msg/CompressedImage",
                T["sensor_msgs/msg/CompressedImage"](header=_header(stamp_ns, OPTICAL),
                                                     format="rgb8; jpeg compressed bgr8",
                                                     data=buf.ravel()))
    bgr = np.ascontiguousarray(rgb[..., ::-1])
    return ("/camera/color/image_raw", "sensor_msgs/msg/Image",
            T["sensor_msgs/msg/Image"](header=_header(stamp_ns, OPTICAL), height=SIZE[1],
                                       width=SIZE[0], encoding="bgr8", is_bigendian=0,
                                       step=SIZE[0] * 3, data=bgr.ravel()))


def _depth(stamp_ns: int, depth_m: np.ndarray) -> object:
    mm = np.where(np.isfinite(depth_m), np.round(depth_m * 1000), 0).astype("<u2")
    return T["sensor_msgs/msg/Image"](header=_header(stamp_ns, OPTICAL), height=SIZE[1],
                                      width=SIZE[0], encoding="16UC1", is_bigendian=0,
                                      step=SIZE[0] * 2, data=mm.view(np.uint8).ravel())


def write_robot_bag(out: Path, storage: str, compressed: bool, frames: int = 16,
                    seed: int = 0) -> RobotRecording:
    """A rosbag2 folder at ``out`` (``storage``: ``mcap`` or ``sqlite3``); its trajectory."""
    room, rec = plan(frames, seed)
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    messages: list[tuple[int, str, str, object]] = []
    for parent, child, M in _static_chain():
        messages.append((T0, "/tf_static", "tf2_msgs/msg/TFMessage",
                         T["tf2_msgs/msg/TFMessage"](transforms=[_transform(T0, parent, child,
                                                                            M)])))
    end = rec.frame_stamps[-1] + KEY_NS
    for t in range(T0, end, 20_000_000):  # odom -> base_link at 50 Hz
        messages.append((t, "/tf", "tf2_msgs/msg/TFMessage", T["tf2_msgs/msg/TFMessage"](
            transforms=[_transform(t, "odom", "base_link", rec.odom_T_base(t))])))
    for t in range(T0, end, 100_000_000):  # map -> odom at 10 Hz
        messages.append((t + 1, "/tf", "tf2_msgs/msg/TFMessage", T["tf2_msgs/msg/TFMessage"](
            transforms=[_transform(t, "map", "odom", rec.map_T_odom)])))
    for s in rec.frame_stamps:
        rgb, depth = render_view(room, rec.truth(s), K, SIZE)
        topic, kind, msg = _colour(s, rgb, compressed)
        messages.append((s, topic, kind, msg))
        messages.append((s, "/camera/color/camera_info", "sensor_msgs/msg/CameraInfo",
                         _camera_info(s)))
        messages.append((s + DEPTH_DELAY_NS, "/camera/aligned_depth_to_color/image_raw",
                         "sensor_msgs/msg/Image", _depth(s + DEPTH_DELAY_NS, depth)))
    messages.sort(key=lambda m: m[0])
    with Writer(out, version=9, storage_plugin=plugin) as writer:
        conns: dict[str, object] = {}
        for stamp, topic, kind, msg in messages:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, kind, typestore=STORE)
            writer.write(conns[topic], stamp, STORE.serialize_cdr(msg, kind))
    return rec
