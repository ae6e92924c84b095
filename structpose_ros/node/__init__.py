"""The rclpy relocalize node: node, parameters, runtime, health, initial pose, QoS, entry points.

Builds on the layers below it (in practice pipeline, model, msgs and core); never bench (its
sibling) or tools; no torch in config, runtime, health, initial_pose or qos.
"""
