"""The QoS profiles of the project's ROS endpoints, in one place (rclpy).

The node's outputs, the player (as ``ros2 bag play`` offers), the recorder and the test
client use these; the node's input QoS is its ``qos`` parameter
(:data:`~structpose_ros.node.config.QOS_CHOICES`).
"""

from __future__ import annotations

from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data

#: Reliable, keep last 10: rclcpp's default, what ``ros2 bag play`` offers, the node's poses.
RELIABLE_10 = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
#: Debug images: reliable, keep last 2 (a slow viewer holds back at most two frames).
DEBUG_IMAGES = QoSProfile(depth=2, reliability=ReliabilityPolicy.RELIABLE)
#: Best effort, keep last 5: what most camera drivers offer.
SENSOR_DATA = qos_profile_sensor_data


def reliable(depth: int) -> QoSProfile:
    """Reliable, keep last ``depth`` (recorders and test clients that must not lose samples)."""
    return QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE)


def input_qos(name: str) -> QoSProfile:
    """The input subscriptions' QoS of the node's ``qos`` parameter value."""
    return SENSOR_DATA if name == "sensor_data" else RELIABLE_10
