"""The shipped ``structpose`` command: ``cli`` and one module per subcommand.

Also what they start and talk to ROS processes with (``processes``, ``ros_client``);
argparse lives only here. The top layer: it may import every other layer.
"""
