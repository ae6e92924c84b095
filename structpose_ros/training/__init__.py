"""Training: the paper's geometry and pose stages, their data, targets, losses and trainer.

Builds on model, bag, datasets, msgs and core; nothing of pipeline (its sibling), evaluation
or above; no rclpy.
"""
