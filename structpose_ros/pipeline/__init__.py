"""The per-frame work shared by the node and the offline tools (no rclpy).

``processor``: one frame's messages (colour, CameraInfo, optional depth, odometry) in, the
decision, the prediction and the published poses out; ``config``: its settings (no torch).
Builds on ``core``, ``msgs`` and ``model``; ``evaluation``, ``bench``, ``node`` and
``tools`` use it.
"""
