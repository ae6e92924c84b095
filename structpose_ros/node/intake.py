"""The relocalize node's input side: subscriptions, CameraInfo matching, depth and odometry.

:class:`Intake` subscribes to what the parameters ask for (``image`` or ``<image>/compressed``,
``camera_info``, ``depth`` or ``<depth>/compressedDepth``, ``odom``, the robot's own pose),
keeps the latest CameraInfo per frame_id (bounded), lets an image that arrives before its
CameraInfo wait ``camera_info_wait_s``, admits each image through the frame processor's
cheap checks and hands it on; depth and odometry wait in stores for the worker to pair by
stamp. Everything runs on the node's executor thread except the stores' look-ups.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from typing import TypeAlias

import numpy as np
from geometry_msgs.msg import PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from rclpy.node import Node
from rclpy.subscription import Subscription
from sensor_msgs.msg import CameraInfo, CompressedImage, Image

from structpose_ros.msgs.checks import FrameRejected
from structpose_ros.msgs.poses import pose_matrix
from structpose_ros.msgs.stamps import stamp_to_ns
from structpose_ros.node import qos
from structpose_ros.node.config import NodeConfig
from structpose_ros.node.runtime import BoundedCache, NodeStats, ReasonThrottle, StampedStore
from structpose_ros.pipeline.processor import Admitted, FrameProcessor, check_message

#: Images kept while they wait for their first CameraInfo.
WAITING_IMAGES = 4
#: Seconds the worker waits for a frame's depth image to arrive after the colour image.
DEPTH_WAIT_S = 0.1

ColourMsg: TypeAlias = Image | CompressedImage
#: (reason, detail, frame_id) of a refused frame.
Reject = Callable[[str, str, str], None]
#: (admitted frame, arrival time) of a frame for the worker.
HandOver = Callable[[Admitted, float], None]


class Intake:
    """The node's subscriptions and what they keep (module docstring)."""

    def __init__(self, node: Node, config: NodeConfig, processor: FrameProcessor,
                 stats: NodeStats, throttle: ReasonThrottle, reject: Reject,
                 hand_over: HandOver) -> None:
        self.node, self.config, self.processor = node, config, processor
        self.stats, self.throttle, self.reject, self.hand_over = (stats, throttle, reject,
                                                                  hand_over)
        self.infos: BoundedCache[str, CameraInfo] = BoundedCache(config.camera_info_cache_size)
        self.waiting: deque[tuple[ColourMsg, float]] = deque()
        self.depths: StampedStore[ColourMsg] = StampedStore()
        self.odoms: StampedStore[np.ndarray] = StampedStore(100)
        #: The robot's latest own estimate: (arrival, base pose, its frame; empty: map_frame).
        self.robot_pose: tuple[float, np.ndarray, str] | None = None
        self.subs: dict[str, Subscription] = {}

    def subscribe(self) -> None:
        """Create the subscriptions the parameters ask for."""
        config, node, sub = self.config, self.node, self.node.create_subscription
        input_qos = qos.input_qos(config.qos)
        self.subs["camera_info"] = sub(CameraInfo, "camera_info", self._on_camera_info,
                                       input_qos)
        if config.image_transport == "compressed":
            self.subs["image"] = sub(CompressedImage,
                                     f"{node.resolve_topic_name('image')}/compressed",
                                     self._on_image, input_qos)
        else:
            self.subs["image"] = sub(Image, "image", self._on_image, input_qos)
        if config.depth and config.depth_transport == "compressedDepth":
            self.subs["depth"] = sub(CompressedImage,
                                     f"{node.resolve_topic_name('depth')}/compressedDepth",
                                     self._on_depth, input_qos)
        elif config.depth:
            self.subs["depth"] = sub(Image, "depth", self._on_depth, input_qos)
        if config.gate == "odom":
            self.subs["odom"] = sub(Odometry, "odom", self._on_odom, qos.RELIABLE_10)
        if config.initial_pose_auto:
            self.subs["robot_pose"] = sub(PoseWithCovarianceStamped, config.robot_pose_topic,
                                          self._on_robot_pose, qos.RELIABLE_10)

    def unsubscribe(self) -> None:
        """Destroy every subscription."""
        for s in self.subs.values():
            self.node.destroy_subscription(s)
        self.subs = {}

    def depth_for(self, stamp_ns: int) -> ColourMsg | None:
        """The depth image nearest the stamp within the tolerance (taken: used once)."""
        found = self.depths.nearest(stamp_ns, int(self.config.depth_tolerance_s * 1e9),
                                    DEPTH_WAIT_S, take=True)
        return None if found is None else found[1]

    def odom_for(self, stamp_ns: int) -> np.ndarray | None:
        """The odometry pose at the stamp (the gate's odom mode), or None."""
        if self.config.gate != "odom":
            return None
        found = self.odoms.nearest(stamp_ns, int(self.config.odom_tolerance_s * 1e9))
        return None if found is None else found[1]

    def expire_waiting(self, now: float) -> None:
        """Refuse the images that waited for a CameraInfo longer than camera_info_wait_s."""
        wait = self.config.camera_info_wait_s
        while self.waiting and (now - self.waiting[0][1] > wait
                                or len(self.waiting) > WAITING_IMAGES):
            image, _ = self.waiting.popleft()
            frame_id = image.header.frame_id
            self.reject("no_camera_info", f"no CameraInfo with frame_id {frame_id!r} on "
                        f"{self.subs['camera_info'].topic_name} within {wait:g} s", frame_id)

    def _on_camera_info(self, msg: CameraInfo) -> None:
        evicted = self.infos.evicted
        self.infos.put(msg.header.frame_id, msg)
        if self.infos.evicted > evicted:
            self.stats.count("camera_info_evicted")
        now = time.monotonic()
        self.expire_waiting(now)
        still: deque[tuple[ColourMsg, float]] = deque()
        while self.waiting:
            image, arrival = self.waiting.popleft()
            if image.header.frame_id == msg.header.frame_id:
                self._admit(image, msg, arrival)
            else:
                still.append((image, arrival))
        self.waiting = still

    def _on_image(self, msg: ColourMsg) -> None:
        now = time.monotonic()
        self.stats.count_received(now)
        self.expire_waiting(now)
        try:
            check_message(msg)
        except FrameRejected as err:
            self.reject(err.reason, str(err), msg.header.frame_id)
            return
        info = self.infos.get(msg.header.frame_id)
        if info is None:
            self.waiting.append((msg, now))
            self.expire_waiting(now)
            return
        self._admit(msg, info, now)

    def _admit(self, msg: ColourMsg, info: CameraInfo, arrival: float) -> None:
        try:
            admitted = self.processor.admit(msg, info)
        except FrameRejected as err:
            self.reject(err.reason, str(err), msg.header.frame_id)
            return
        self.hand_over(admitted, arrival)

    def _on_depth(self, msg: ColourMsg) -> None:
        self.depths.add(stamp_to_ns(msg.header.stamp), msg)

    def _on_odom(self, msg: Odometry) -> None:
        try:
            self.odoms.add(stamp_to_ns(msg.header.stamp), pose_matrix(msg.pose.pose))
        except ValueError as err:
            self.stats.count("odom_rejected")
            if self.throttle.allow("odom"):
                self.node.get_logger().warning(
                    f"odometry on {self.subs['odom'].topic_name} refused: {err}")

    def _on_robot_pose(self, msg: PoseWithCovarianceStamped) -> None:
        try:
            self.robot_pose = (time.monotonic(), pose_matrix(msg.pose.pose),
                               msg.header.frame_id or self.config.map_frame)
        except ValueError:
            self.stats.count("robot_pose_rejected")
