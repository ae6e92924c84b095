"""Baselines evaluated in the same harness: PoseNet-style regression and PnP-RANSAC."""
