"""What the relocalize node publishes: its publishers and the messages it builds for them.

Every topic is stamped with the image's stamp (``/diagnostics`` with the node's clock):
``~/pose`` (the camera optical frame in ``map_frame``), ``~/pose_with_covariance`` (the base
frame, the covariance of :mod:`structpose_ros.core.covariance`), the initial-pose topic, the
debug images (built only for subscribers or with ``debug_images``) and ``/diagnostics``.
"""

from __future__ import annotations

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from rclpy.node import Node
from sensor_msgs.msg import Image

from structpose_ros.core.publish import PosePrediction
from structpose_ros.core.robot_frames import RobotPose
from structpose_ros.msgs import topics as tp
from structpose_ros.msgs.builders import (
    image_message,
    pose_stamped,
    pose_with_covariance_stamped,
)
from structpose_ros.msgs.debug_images import debug_images, debug_raw
from structpose_ros.node import qos
from structpose_ros.node.config import NodeConfig


class Outputs:
    """The node's publishers (created on configure, destroyed on cleanup)."""

    def __init__(self, node: Node, config: NodeConfig) -> None:
        self.node = node
        pub = node.create_publisher
        self.pose = pub(PoseStamped, f"~/{tp.POSE_OUTPUT}", qos.RELIABLE_10)
        self.pose_cov = pub(PoseWithCovarianceStamped, f"~/{tp.POSE_WITH_COVARIANCE_OUTPUT}",
                            qos.RELIABLE_10)
        self.initial_pose = pub(PoseWithCovarianceStamped, config.initial_pose_topic,
                                qos.RELIABLE_10)
        self.debug = {k: pub(Image, f"~/debug/{k}", qos.DEBUG_IMAGES)
                      for k in tp.DEBUG_OUTPUTS}
        self.debug_raw = {k: pub(Image, f"~/debug/{k}_raw", qos.DEBUG_IMAGES)
                          for k in tp.DEBUG_OUTPUTS}
        self.diagnostics = pub(DiagnosticArray, tp.DIAGNOSTICS_TOPIC, qos.RELIABLE_10)
        #: Frames whose debug images were published.
        self.debug_published = 0

    def publish_pose(self, out: RobotPose, stamp_ns: int, map_frame: str) -> None:
        """``~/pose`` and ``~/pose_with_covariance`` of one frame."""
        self.pose.publish(pose_stamped(out.camera_in_map, stamp_ns, map_frame, PoseStamped))
        self.pose_cov.publish(pose_with_covariance_stamped(
            out.base_in_map, out.covariance, stamp_ns, map_frame, PoseWithCovarianceStamped))

    def publish_initial_pose(self, out: RobotPose, stamp_ns: int, map_frame: str) -> None:
        """One message on the initial-pose topic (the base pose, with its covariance)."""
        self.initial_pose.publish(pose_with_covariance_stamped(
            out.base_in_map, out.covariance, stamp_ns, map_frame, PoseWithCovarianceStamped))

    def publish_debug(self, pred: PosePrediction, stamp_ns: int, frame_id: str,
                      config: NodeConfig) -> None:
        """The debug images wanted (subscribed, or all with ``debug_images``)."""
        force = config.debug_images
        wanted = [k for k in tp.DEBUG_OUTPUTS
                  if force or self.debug[k].get_subscription_count() > 0]
        if wanted:
            images = debug_images(pred, config.debug_max_depth)
            for k in wanted:
                self.debug[k].publish(image_message(images[k], "bgr8", stamp_ns, frame_id,
                                                    Image))
            self.debug_published += 1
        if config.debug_raw:
            raw_wanted = [k for k in tp.DEBUG_OUTPUTS
                          if force or self.debug_raw[k].get_subscription_count() > 0]
            if raw_wanted:
                raw = debug_raw(pred)
                for k in raw_wanted:
                    self.debug_raw[k].publish(image_message(raw[k], "32FC1", stamp_ns,
                                                            frame_id, Image))

    def publish_diagnostics(self, level: int, message: str, hardware_id: str,
                            values: dict[str, str]) -> None:
        """One DiagnosticArray with the node's status."""
        status = DiagnosticStatus()
        status.name = f"{self.node.get_fully_qualified_name()}: relocalization"
        status.hardware_id = hardware_id
        status.level = bytes([level])
        status.message = message
        status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        array = DiagnosticArray()
        array.header.stamp = self.node.get_clock().now().to_msg()
        array.status = [status]
        self.diagnostics.publish(array)

    def destroy(self) -> None:
        """Destroy every publisher."""
        for pub in [self.pose, self.pose_cov, self.initial_pose, self.diagnostics,
                    *self.debug.values(), *self.debug_raw.values()]:
            self.node.destroy_publisher(pub)
