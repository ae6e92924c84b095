"""Entry points of the ``relocalize`` and ``relocalize_lifecycle`` executables.

Importing this module imports neither torch nor rclpy, so :func:`main` can answer ``--help``
at once and set the process environment (:mod:`structpose_ros.core.environment`) before
either loads.
"""

from __future__ import annotations

import sys


def _wants_help(args: list[str]) -> bool:
    """``-h`` / ``--help`` before any ``--ros-args``."""
    before = args[:args.index("--ros-args")] if "--ros-args" in args else args
    return any(a in ("-h", "--help") for a in before)


def main(args: list[str] | None = None, lifecycle: bool = False) -> int:
    """Run the relocalize node (see :mod:`structpose_ros.node.relocalize`); its exit code."""
    argv = sys.argv[1:] if args is None else args
    name = "relocalize_lifecycle" if lifecycle else "relocalize"
    if _wants_help(argv):
        from structpose_ros.node.config import help_text

        print(help_text(name))
        if lifecycle:
            print("\nA managed lifecycle node: configure loads the checkpoint and checks the "
                  "parameters, activate subscribes and publishes, deactivate stops both, "
                  "cleanup frees the model (lifecycle_msgs services ~/change_state, "
                  "~/get_state).")
        return 0
    import faulthandler

    from structpose_ros.core.environment import prepare_process

    prepare_process()
    # A crash in native code (Fast DDS, rcl, torch) then prints every thread's Python stack
    # to stderr before the process ends: the place to start a bug report from.
    faulthandler.enable()
    from structpose_ros.node.nodes import run

    code = run(args, lifecycle=lifecycle)
    # The node is destroyed and rclpy shut down. The interpreter's own finalisation (torch's
    # and Fast DDS's static state) takes ~1.7 s more on 2 cores; skip it so that Ctrl-C and
    # SIGTERM stop the process within 2 s.
    import logging
    import os

    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def main_lifecycle(args: list[str] | None = None) -> int:
    """Run the relocalize node as a managed lifecycle node."""
    return main(args, lifecycle=True)


if __name__ == "__main__":
    sys.exit(main())
