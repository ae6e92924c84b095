"""Shared set-up of the tests that talk over real DDS (imported by the node/player tests).

One ROS domain per pytest process, picked at random in 1..100, with discovery restricted to
localhost; rclpy is initialised once for the process and shut down at exit.
"""

import atexit
import os
import random
import uuid
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
_STATE: dict = {}


def ros_env() -> dict:
    """The environment (also set in os.environ) for this process and the nodes it starts."""
    if "env" not in _STATE:
        from structpose_ros.tools.processes import ros_environment

        env = ros_environment(int(os.environ.get("STRUCTPOSE_TEST_DOMAIN",
                                                 random.randint(1, 100))))
        for key in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE", "OMP_WAIT_POLICY",
                    "FASTRTPS_DEFAULT_PROFILES_FILE"):
            os.environ[key] = env[key]
        os.environ.pop("ROS_LOCALHOST_ONLY", None)
        env["PYTHONPATH"] = os.pathsep.join(
            [str(REPO)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
        import rclpy

        rclpy.init()
        atexit.register(rclpy.try_shutdown)
        _STATE["env"] = env
    return _STATE["env"]


def unique_namespace(prefix: str) -> str:
    """A namespace no other test (or concurrent run in the same domain) uses."""
    return f"/{prefix}_{uuid.uuid4().hex[:8]}"
