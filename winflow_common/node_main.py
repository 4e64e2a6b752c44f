"""The one `main()` body of the nodes: init, spin, refuse a bad start-up with exit code 2, stop cleanly.

Stopping: SIGINT (Ctrl-C, `ros2 launch`) and SIGTERM (`ros2 launch` after its grace period, or the
death of a launching process) only set a flag (winflow_common.processes.catch_stop_signals); the spin
loop sees it between two callbacks and the node shuts down in order, exit code 0. rclpy's own
handlers are not used: they raise KeyboardInterrupt wherever the main thread happens to be and
shut the context down from another thread. Inside a subscription's take_message the
KeyboardInterrupt surfaces as "RuntimeError: Unable to convert call argument '0' to Python
object" (exit code 1 for the policy node in 1 of 12 and 4 of 29 short main jobs on loaded cores,
bench/bench_stops.py), and a context shut down under a running spin fails it with an RCLError.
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
