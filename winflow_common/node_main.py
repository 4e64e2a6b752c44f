"""The one `main()` body of the nodes: init, spin, refuse a bad start-up with exit code 2, stop cleanly.

SIGINT and SIGTERM only set a flag (winflow_common.processes.catch_stop_signals) that the spin loop
checks between callbacks, so a node always stops between two callbacks with exit code 0; rclpy's
own handlers are not used (docs/nodes.md, "Stopping", says what they broke).
"""
from __future__ import annotations

from typing import Callable, TypeVar

import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.logging import get_logger
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions

from winflow_common.processes import catch_stop_signals

NodeT = TypeVar("NodeT", bound=Node)
STOP_POLL_PERIOD = 0.1  # s: the longest an idle node takes to notice a stop signal


class InvalidParameterError(ValueError):
    """A start-up parameter value the node refuses (the same reason a runtime set would get)."""


def spin_node(name: str, make_node: Callable[[], NodeT], *,
              startup_errors: tuple[type[Exception], ...] = (InvalidParameterError,),
              before_destroy: Callable[[NodeT, SingleThreadedExecutor], None] | None = None,
              args: list[str] | None = None) -> None:
    """Run one node until SIGINT or SIGTERM.

    A start-up error of `startup_errors` (a parameter out of range, a bad fault) is logged as the
    reason and exits with code 2, so `ros2 run` and launch files show why the node did not start.
    `before_destroy(node, executor)` runs after the stop (or a callback's exception), with the node
    still on the executor: the recorder spins it to write what is still queued.
    One SingleThreadedExecutor: no node callback waits on a future (service calls are call_async
    with a done callback), and rclpy's MultiThreadedExecutor busy-loops with Fast DDS while a
    callback group is busy (ros2/rclpy#1223).
    """
    with catch_stop_signals() as stop_requested:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
        node = None
        executor = SingleThreadedExecutor()
        try:
            node = make_node()
            executor.add_node(node)
            while not stop_requested:
                executor.spin_once(timeout_sec=STOP_POLL_PERIOD)
        except startup_errors as error:
            get_logger(name).fatal(f"refusing to start: {error}")
            raise SystemExit(2) from None
        finally:
            if node is not None and before_destroy is not None:
                before_destroy(node, executor)
            executor.shutdown()
            if node is not None:
                node.destroy_node()
            rclpy.try_shutdown()
