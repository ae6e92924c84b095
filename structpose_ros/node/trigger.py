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


#: How long the helper's executor waits for work before looking at its stop flag (s).
SPIN_PERIOD_S = 0.1
#: How long destroy() waits for the helper's thread (a Trigger call in flight is answered
#: at once when the node stops, see Relocalization.deactivate).
STOP_TIMEOUT_S = 5.0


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
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, name="relocalize-trigger",
                                        daemon=True)
        self._thread.start()

    @property
    def name(self) -> str:
        """The service's name."""
        return str(self.service.srv_name)

    def _spin(self) -> None:
        """Serve until :meth:`destroy` or shutdown (Ctrl-C, SIGTERM), without a traceback."""
        try:
            while not self._stop.is_set() and self.node.context.ok():
                self.executor.spin_once(timeout_sec=SPIN_PERIOD_S)
        except ExternalShutdownException:
            pass

    def destroy(self) -> None:
        """Stop the thread, then the executor and the helper node, in that order.

        Jazzy's ``Executor.shutdown`` does not wait for a spin in another thread, and
        destroying what that thread waits on crashed the process at exit (a segmentation
        fault, now and then, on a loaded host); so the thread ends first.
        """
        self._stop.set()
        self.executor.wake()
        self._thread.join(timeout=STOP_TIMEOUT_S)
        if self._thread.is_alive():   # inside a callback still: the process's exit frees them
            return
        self.executor.shutdown(timeout_sec=0.0)
        self.node.destroy_node()
