"""Entry point of the ``relocalize`` executable: process set-up first, then the node.

Importing this module imports neither torch nor rclpy, so :func:`main` can set the process
environment (:mod:`structpose_ros.core.environment`) before either loads.
"""

from __future__ import annotations

import sys


def main(args: list[str] | None = None) -> int:
    """Run the relocalize node (see :mod:`structpose_ros.node.relocalize`)."""
    from structpose_ros.core.environment import prepare_process

    prepare_process()
    from structpose_ros.node.relocalize import run

    return run(args)


if __name__ == "__main__":
    sys.exit(main())
