"""Default topic names, in one place: the bags the project writes, the node, the tools.

The frame topics follow the RealSense driver's names; the node's outputs live in its private
namespace (``/relocalize/pose`` when it runs as ``/relocalize``).
"""

from __future__ import annotations

from dataclasses import dataclass

IMAGE_TOPIC = "/camera/color/image_raw"
CAMERA_INFO_TOPIC = "/camera/color/camera_info"
DEPTH_TOPIC = "/camera/depth/image_raw"
GROUND_TRUTH_POSE_TOPIC = "/ground_truth/pose"
TF_TOPIC = "/tf"
TF_STATIC_TOPIC = "/tf_static"
DIAGNOSTICS_TOPIC = "/diagnostics"
CLOCK_TOPIC = "/clock"

#: The relocalize node's name and its outputs relative to its private namespace.
NODE_NAME = "relocalize"
POSE_OUTPUT = "pose"
POSE_WITH_COVARIANCE_OUTPUT = "pose_with_covariance"
#: The std_srvs/Trigger service (private) that publishes one initial pose.
TRIGGER_INITIAL_POSE = "trigger_initial_pose"
#: Debug image outputs (under ``debug/``), one per map of a prediction.
DEBUG_OUTPUTS = ("depth", "weights", "endpoint_error")


@dataclass(frozen=True)
class FrameTopics:
    """Topic names of a frame bag; ``depth`` / ``pose`` None: not read (not written)."""

    image: str = IMAGE_TOPIC
    camera_info: str = CAMERA_INFO_TOPIC
    depth: str | None = DEPTH_TOPIC
    pose: str | None = GROUND_TRUTH_POSE_TOPIC
