"""What to read from a bag as frames: topics, where the poses come from, pairing tolerances.

One :class:`BagSourceConfig` serves every command that reads frames (train, evaluate,
calibrate, replay); ``structpose COMMAND --help`` shows its flags (:mod:`structpose_ros.tools.
options`). Defaults are the topics of the bags the project writes.
"""

from __future__ import annotations

from dataclasses import dataclass

from structpose_ros.msgs import topics as tp

#: Default largest stamp difference between a colour image and the depth image paired with it.
DEPTH_TOLERANCE_S = 0.02


@dataclass(frozen=True)
class BagSourceConfig:
    """Topics, pose source and tolerances of reading frames from a bag.

    Attributes:
        image_topic: colour image: ``sensor_msgs/Image`` or ``CompressedImage`` (jpeg, png);
            when the bag lacks it but has ``<image_topic>/compressed``, that is read.
        camera_info_topic: the colour camera's CameraInfo (the latest one stamped at or
            before an image is used, so 1 Hz or latched info works).
        depth_topic: depth registered to the colour camera (16UC1 mm, 32FC1 m or
            compressedDepth); "" = none. Paired with the nearest colour stamp.
        depth_tolerance_s: largest stamp difference between an image and its depth; each
            depth image is used once.
        pose_topic: camera pose topic (PoseStamped, PoseWithCovarianceStamped or Odometry),
            used when ``tf_world_frame`` is empty; "" = none.
        tf_world_frame: non-empty: take poses from ``/tf`` + ``/tf_static`` as the transform
            from ``tf_camera_frame`` to this frame.
        tf_camera_frame: camera frame of the tf lookup; "" = the image's header.frame_id.
        tf_topic, tf_static_topic: the tf topics.
        max_pose_gap_s: largest time between two pose samples a stamp is interpolated
            between (seconds).
    """

    image_topic: str = tp.IMAGE_TOPIC
    camera_info_topic: str = tp.CAMERA_INFO_TOPIC
    depth_topic: str = tp.DEPTH_TOPIC
    depth_tolerance_s: float = DEPTH_TOLERANCE_S
    pose_topic: str = tp.GROUND_TRUTH_POSE_TOPIC
    tf_world_frame: str = ""
    tf_camera_frame: str = ""
    tf_topic: str = tp.TF_TOPIC
    tf_static_topic: str = tp.TF_STATIC_TOPIC
    max_pose_gap_s: float = 0.5

    def __post_init__(self) -> None:
        if not self.depth_tolerance_s >= 0 or not self.max_pose_gap_s >= 0:
            raise ValueError(f"depth tolerance {self.depth_tolerance_s} s and pose gap "
                             f"{self.max_pose_gap_s} s must be >= 0")

    @property
    def has_pose_source(self) -> bool:
        """Whether poses are asked for (a pose topic or a tf world frame)."""
        return bool(self.tf_world_frame or self.pose_topic)

    def describe(self) -> str:
        """Where the poses come from, in words."""
        if self.tf_world_frame:
            cam = self.tf_camera_frame or "<image frame_id>"
            return f"{self.tf_topic}+{self.tf_static_topic}: {cam} -> {self.tf_world_frame}"
        return f"pose topic {self.pose_topic}" if self.pose_topic else "no pose source"


#: The configuration of the bags the project writes.
DEFAULT_SOURCE = BagSourceConfig()
