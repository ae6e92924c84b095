"""The node's ``~/trigger_initial_pose`` service (std_srvs/Trigger), on a helper node.

A Trigger call waits for the next good frame while the images keep arriving. On the node's
single-threaded executor the waiting callback would block the image subscription (a
deadlock); rclpy's multi-threaded executor handled only half of a 250 Hz burst of messages
that the single-threaded one handles whole, and an awaiting coroutine callback keeps the
executor spinning. So the service lives on a helper node (``<name>_trigger``, no parameters,
no rosout) under the node's own service name, with its own executor thread.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from std_srvs.srv import Trigger

from structpose_ros.msgs import topics as tp

Handler = Callable[[Trigger.Request, Trigger.Response], Trigger.Response]


def spin_quietly(executor: SingleThreadedExecutor) -> None:
    """Spin until shutdown (Ctrl-C, SIGTERM or the executor's own) without a traceback."""
    try:
        executor.spin()
    except ExternalShutdownException:
        pass


class TriggerService:
    """``<node>/trigger_initial_pose`` served by ``handler`` from a thread of its own."""

    def __init__(self, node: Node, handler: Handler) -> None:
        self.node = rclpy.create_node(f"{node.get_name()}_trigger",
                                      namespace=node.get_namespace(), context=node.context,
                                      use_global_arguments=False, enable_rosout=False,
                                      start_parameter_services=False)
        self.service = self.node.create_service(
            Trigger, f"{node.get_fully_qualified_name()}/{tp.TRIGGER_INITIAL_POSE}", handler)
        self.executor = SingleThreadedExecutor(context=node.context)
        self.executor.add_node(self.node)
        threading.Thread(target=spin_quietly, args=(self.executor,),
                         name="relocalize-trigger", daemon=True).start()

    @property
    def name(self) -> str:
        """The service's name."""
        return str(self.service.srv_name)

    def destroy(self) -> None:
        """Stop the thread and the helper node."""
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
