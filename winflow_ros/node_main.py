"""The one `main()` body of the nodes: init, spin, refuse a bad start-up with exit code 2, shut down cleanly."""
from __future__ import annotations

from typing import Callable, TypeVar

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.logging import get_logger
from rclpy.node import Node

NodeT = TypeVar("NodeT", bound=Node)


class InvalidParameterError(ValueError):
    """A start-up parameter value the node refuses (the same reason a runtime set would get)."""


def spin_node(name: str, make_node: Callable[[], NodeT], *,
              startup_errors: tuple[type[Exception], ...] = (InvalidParameterError,),
              before_destroy: Callable[[NodeT], None] | None = None, args: list[str] | None = None) -> None:
    """Run one node until Ctrl-C or an external shutdown.

    A start-up error of `startup_errors` (a parameter out of range, a bad fault) is logged as the
    reason and exits with code 2, so `ros2 run` and launch files show why the node did not start.
    One SingleThreadedExecutor: no node callback waits on a future (service calls are call_async
    with a done callback), and rclpy's MultiThreadedExecutor busy-loops with Fast DDS while a
    callback group is busy (ros2/rclpy#1223).
    """
    rclpy.init(args=args)
    node = None
    executor = SingleThreadedExecutor()
    try:
        node = make_node()
        executor.add_node(node)
        executor.spin()
    except startup_errors as error:
        get_logger(name).fatal(f"refusing to start: {error}")
        raise SystemExit(2) from None
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None and before_destroy is not None:
            before_destroy(node)
        executor.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
