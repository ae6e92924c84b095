"""The rclpy relocalize node, by composition: its behaviour, the two nodes, inputs, outputs.

``relocalize`` (the behaviour, holding the frame processor), ``nodes`` (plain and lifecycle),
``intake``, ``outputs``, ``trigger``, ``config``, ``runtime``, ``health``, ``initial_pose``,
``qos``, ``main`` (the entry points).

Builds on the layers below it (in practice pipeline, model, msgs and core); never bench (its
sibling) or tools; no torch in config, runtime, health, initial_pose or qos.
"""
