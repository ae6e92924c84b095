"""Benchmarks that print numbers: accuracy, off-path, latency and GPU throughput.

Builds on baselines and every layer below them; never node (its sibling) or tools (which
run them as ``structpose bench ...``); no rclpy.
"""
