"""Every node stops cleanly on SIGINT and SIGTERM while it is busy taking messages (exit code 0, no traceback).

A stop signal that arrives while rclpy converts a taken message used to surface as
"RuntimeError: Unable to convert call argument '0' to Python object" (exit code 1). A flood of
messages keeps each node's main thread in exactly that code, so the signal lands there often.
"""
from __future__ import annotations

import os
import random
import signal
import subprocess
import time
from pathlib import Path

import pytest
from geometry_msgs.msg import PointStamped
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from ros_helpers import node_process, ros_node, wait_until

pytestmark = pytest.mark.ros_graph

STOPS_PER_NODE = 4
STOP_TIMEOUT = 15.0  # s
FLOOD_AFTER_SIGNAL = 0.2  # s: the flood goes on while the signal is handled


def _joint_state(stamp_ns: int) -> JointState:
    msg = JointState(name=["joint0", "joint1"], position=[0.1, 0.2], velocity=[0.0, 0.0], effort=[0.0, 0.0])
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    return msg


def _point(stamp_ns: int) -> PointStamped:
    msg = PointStamped()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    msg.point.x, msg.point.y = 0.1, 0.1
    return msg


def _command(_stamp_ns: int) -> Float64MultiArray:
    return Float64MultiArray(data=[0.3, -0.3])


class Flood:
    """Publishes one message on every topic, as fast as it can, with a new stamp each round."""

    def __init__(self, publishers: dict) -> None:
        self._publishers = publishers
        self._stamp = time.time_ns()

    def until(self, deadline: float) -> None:
        while time.monotonic() < deadline:
            self._stamp += 20_000_000
            for publisher, factory in self._publishers.values():
                publisher.publish(factory(self._stamp))


# node module, its arguments, the topics to flood with one message factory each
NODES = {
    "sim": ("sim_bridge.sim_node", ["-p", "mode:=lockstep"], {"joint_commands": (Float64MultiArray, _command)}),
    "policy": ("winflow_ros.nodes.policy_node", [], {"joint_states": (JointState, _joint_state),
                                               "target": (PointStamped, _point),
                                               "fingertip": (PointStamped, _point)}),
    "recorder": ("winflow_ros.nodes.recorder_node", [], {"joint_states": (JointState, _joint_state),
                                                   "joint_commands": (Float64MultiArray, _command)}),
}


@pytest.mark.parametrize("stop_signal", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
@pytest.mark.parametrize("name", sorted(NODES))
def test_node_stops_cleanly_while_flooded(name: str, stop_signal: signal.Signals, tmp_path: Path) -> None:
    module, args, topics = NODES[name]
    rng = random.Random(f"{name}-{stop_signal}")
    with ros_node(f"flood_{name}") as node:
        publishers = {topic: (node.create_publisher(msg_type, topic, 10), factory)
                      for topic, (msg_type, factory) in topics.items()}
        for attempt in range(STOPS_PER_NODE):
            ros_args = list(args)
            if name == "recorder":
                ros_args += ["-p", f"output:={tmp_path / f'bag{attempt}'}"]
            log_path = tmp_path / f"{name}{attempt}.log"
            # The last attempt's node must have left the graph, or its match would count as the new one's.
            wait_until(lambda: all(pub.get_subscription_count() == 0 for pub, _ in publishers.values()),
                       30.0, what=f"the stopped {name} to leave the graph")
            with node_process(module, ["--ros-args", *ros_args], log_path=log_path) as proc:
                wait_until(lambda: all(pub.get_subscription_count() > 0 for pub, _ in publishers.values()),
                           60.0, what=f"{name} to subscribe")
                flood = Flood(publishers)
                flood.until(time.monotonic() + 0.3 + rng.random() * 0.7)
                os.killpg(proc.pid, stop_signal)
                signalled_at = time.monotonic()
                flood.until(signalled_at + FLOOD_AFTER_SIGNAL)
                # The recorder writes what is queued until its topics fall quiet, then closes the bag.
                try:
                    code = proc.wait(timeout=signalled_at + STOP_TIMEOUT - time.monotonic())
                except subprocess.TimeoutExpired:
                    pytest.fail(f"{name} did not stop within {STOP_TIMEOUT:.0f} s of {stop_signal.name}")
            log = log_path.read_text(errors="replace")
            assert code == 0 and "Traceback" not in log, \
                f"{name}, stop {attempt + 1}: exit code {code} after {stop_signal.name}:\n{log[-3000:]}"
