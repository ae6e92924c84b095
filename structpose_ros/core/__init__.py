"""The numpy (+ OpenCV) foundation: geometry, cameras, frames, covariance, publish decision.

Also the consistency gate, output grids and process set-up. Imports nothing of the
project; no torch, no rclpy.
"""
