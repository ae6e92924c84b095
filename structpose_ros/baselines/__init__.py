"""Baselines in the evaluation's harness: PoseNet regression and PnP-RANSAC, with estimators.

Builds on evaluation (the ``Estimate`` form) and every layer below it; never bench, node or
tools; no rclpy.
"""
