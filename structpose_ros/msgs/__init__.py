"""ROS message data without rclpy: shapes, validation, decoders, builders, stamps, topics.

Builds on core only; no rclpy, no torch.
"""
