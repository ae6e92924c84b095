"""Scenes on disk: the 7-Scenes reader, depth registration, synthetic rooms.

Builds on core only; nothing of bag or model (its siblings) or above; no torch, no rclpy.
"""
