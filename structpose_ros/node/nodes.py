"""The two rclpy nodes of the relocalize executables, and :func:`run`.

:class:`RelocalizeNode` configures and activates at once; :class:`RelocalizeLifecycleNode`
follows the managed life cycle (configure loads the checkpoint and checks the parameters,
activate subscribes and publishes, deactivate stops both, cleanup frees the model); a
transition its current state does not have fails and the node stays in its state. Both hold
their behaviour as a :class:`~structpose_ros.node.relocalize.Relocalization`.
"""

from __future__ import annotations

import sys
from typing import Any

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.node import Node

from structpose_ros.model.checkpoint import CheckpointError
from structpose_ros.node.config import ConfigError
from structpose_ros.node.relocalize import Relocalization, declare_parameters


def _log(node: Node) -> Any:
    """The node's logger."""
    return node.get_logger()


#: rclpy's (name-mangled) method that runs a lifecycle transition.
_CHANGE_STATE = "_LifecycleNodeMixin__change_state"
#: What configure may raise for a bad parameter or checkpoint (PrecisionError included).
SETUP_ERRORS = (ConfigError, CheckpointError, ValueError)


class RelocalizeNode(Node):
    """The relocalize node; parameters as in :data:`structpose_ros.node.config.PARAMETERS`.

    Raises ConfigError or CheckpointError from the constructor when a parameter or the
    checkpoint is unusable.
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("relocalize", **kwargs)
        declare_parameters(self)
        self.relocalization: Relocalization | None = Relocalization(
            self, self._parameter_overrides)
        self.relocalization.activate()

    def destroy_node(self) -> None:
        """Stop the worker thread, then the node."""
        if self.relocalization is not None:
            self.relocalization.cleanup()
            self.relocalization = None
        Node.destroy_node(self)


class RelocalizeLifecycleNode(LifecycleNode):
    """The relocalize node as a managed lifecycle node (``relocalize_lifecycle``)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("relocalize", **kwargs)
        declare_parameters(self)
        self.relocalization: Relocalization | None = None
        _log(self).info("relocalize (lifecycle) unconfigured: call configure")

    def _LifecycleNodeMixin__change_state(self, transition_id: int  # noqa: N802
                                          ) -> TransitionCallbackReturn:
        """Run a transition as rclpy does, or fail one the current state does not have.

        rclpy raises for those (``Transition is not registered``), which ends the executor.
        """
        state = self._state_machine.current_state
        if all(t[0] != transition_id or t[2] != state[0]
               for t in self._state_machine.available_transitions):
            _log(self).error(f"transition {transition_id} is not available in state "
                                    f"{state[1]!r}: refused")
            return TransitionCallbackReturn.FAILURE
        change: Any = getattr(super(), _CHANGE_STATE)
        result: TransitionCallbackReturn = change(transition_id)
        return result

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Validate the parameters and load the checkpoint."""
        try:
            self.relocalization = Relocalization(self, self._parameter_overrides)
        except SETUP_ERRORS as err:
            _log(self).error(f"configure failed: {err}")
            return TransitionCallbackReturn.FAILURE
        _log(self).info("configured")
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Subscribe and publish."""
        assert self.relocalization is not None  # the state machine configured it
        self.relocalization.activate()
        return super().on_activate(state)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Stop subscribing and publishing."""
        assert self.relocalization is not None
        self.relocalization.deactivate()
        _log(self).info("deactivated")
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Free the model."""
        self._release()
        _log(self).info("cleaned up")
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Stop everything (from any state)."""
        self._release()
        return TransitionCallbackReturn.SUCCESS

    def _release(self) -> None:
        if self.relocalization is not None:
            self.relocalization.cleanup()
            self.relocalization = None

    def destroy_node(self) -> None:
        """Stop the worker thread, then the node."""
        self._release()
        LifecycleNode.destroy_node(self)


def run(args: list[str] | None = None, lifecycle: bool = False) -> int:
    """Run the node until Ctrl-C, SIGTERM or shutdown; 1 for a bad parameter or checkpoint.

    The ``relocalize`` and ``relocalize_lifecycle`` executables call this through
    :mod:`structpose_ros.node.main`, which prepares the process first.
    """
    from rclpy._rclpy_pybind11 import RCLError

    # The executor threads and the worker share the GIL; a shorter switch interval hands
    # a frame to the worker (and a pose back to DDS) sooner than the default 5 ms.
    sys.setswitchinterval(0.0005)
    log = rclpy.logging.get_logger("relocalize")
    try:
        rclpy.init(args=args)
    except RCLError as err:
        log.fatal(f"cannot start: the ROS arguments do not parse ({str(err).split(', at ')[0]});"
                  " give every -p a value, e.g. -p model_path:=/path/model.pt")
        return 1
    node: Node | None = None
    code = 0
    executor = SingleThreadedExecutor()
    try:
        node = RelocalizeLifecycleNode() if lifecycle else RelocalizeNode()
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RCLError:
        if rclpy.ok():
            raise
        # a signal shut the context down while a callback was publishing: a clean stop
    except SETUP_ERRORS as err:
        log.fatal(f"cannot start: {err}")
        code = 1
    finally:
        if node is not None:
            node.destroy_node()
        executor.shutdown(timeout_sec=1.0)
        rclpy.try_shutdown()
    return code
