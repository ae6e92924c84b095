"""rosbag2 bags (MCAP, sqlite3): reading and damage, frames and poses, MCAP writing.

Builds on msgs and core; the one layer that imports mcap, mcap_ros2 and rosbags. No torch,
no rclpy, nothing of datasets or model (its siblings) or above.
"""
