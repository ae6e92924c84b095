"""The structpose network and what runs it, up to the ``Relocalizer``.

Trunk, Kabsch, solvers, confidence, precision, int8, the checkpoint and what it stores.
Builds on msgs and core; never bag or datasets (its siblings) or anything above; no rclpy.
"""
