"""Helpers for tests that run nodes as real processes over real DDS (no mocked ROS)."""
from __future__ import annotations

import os
import subprocess
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator, Sequence

from winflow_common.graph import call_service
from winflow_common.processes import start_process_group, stop_process_group

REPO_ROOT = Path(__file__).resolve().parents[1]


def ros_env(extra: dict[str, str] | None = None) -> dict[str, str]:
    """The full environment (the ROS wheels need it) with the repo importable and DDS on loopback."""
    env = dict(os.environ)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO_ROOT), env.get("PYTHONPATH", "")) if p)
    env["PYTHONUNBUFFERED"] = "1"
    if extra:
        env.update(extra)
    return env


@contextmanager
def node_process(module: str, args: Sequence[str] = (), *, log_path: Path | None = None,
                 env: dict[str, str] | None = None) -> Iterator[subprocess.Popen]:
    """Run `python -m module args...` in its own process group; stop it (SIGINT, then SIGKILL) on exit."""
    log = open(log_path, "wb") if log_path else subprocess.DEVNULL
    proc = start_process_group([sys.executable, "-m", module, *args], env or ros_env(), log)
    try:
        yield proc
    finally:
        stop_process(proc)
        if log_path:
            log.close()


def stop_process(proc: subprocess.Popen, timeout: float = 10.0) -> int | None:
    """SIGINT the process group (a clean rclpy shutdown), SIGKILL it if it does not exit in time."""
    return stop_process_group(proc, timeout)


def wait_until(predicate: Callable[[], bool], timeout: float, spin: Callable[[], None] | None = None,
               what: str = "condition") -> None:
    """Poll `predicate` (spinning `spin` between polls) until true; fail with `what` after `timeout` s."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        if spin is not None:
            spin()
        else:
            time.sleep(0.02)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


NODE_LAUNCHES = (b"\0-m\0winflow_ros.", b"\0-m\0sim_bridge.")  # how the tests and the main job start nodes


TEST_SESSION_VARIABLE = "WINFLOW_TEST_SESSION"  # set by conftest: marks the processes a test session started


def node_processes_on_domain(domain: str, session: str | None = None) -> list[tuple[int, str]]:
    """(pid, command line) of `python -m` node processes of this project whose ROS_DOMAIN_ID is `domain`;
    with `session`, only those started by that test session (a user's run on the same domain is not ours)."""
    found = []
    marker = f"ROS_DOMAIN_ID={domain}".encode()
    session_marker = None if session is None else f"{TEST_SESSION_VARIABLE}={session}".encode()
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            cmdline = (proc / "cmdline").read_bytes()
            environ = (proc / "environ").read_bytes().split(b"\0")
        except OSError:  # gone meanwhile, or not ours to read
            continue
        if marker in environ and (session_marker is None or session_marker in environ) and any(
                launch in cmdline for launch in NODE_LAUNCHES):
            found.append((int(proc.name), cmdline.replace(b"\0", b" ").decode(errors="replace").strip()))
    return found


def alive(pid: int) -> bool:
    """True while `pid` runs (a zombie counts as gone)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (FileNotFoundError, ProcessLookupError):
        return False


def child_pids(parent: int) -> list[int]:
    """Pids of the running processes whose parent is `parent` (Linux /proc)."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            state, parent_pid = stat.read_text().rsplit(")", 1)[1].split()[:2]
        except (FileNotFoundError, ProcessLookupError):  # gone meanwhile
            continue
        if int(parent_pid) == parent and state != "Z":
            found.append(int(stat.parent.name))
    return found


def pool_workers(parent: int) -> list[int]:
    """Pids of the multiprocessing spawn workers `parent` runs (not its resource tracker)."""
    found = []
    for pid in child_pids(parent):
        try:
            if b"spawn_main" in Path(f"/proc/{pid}/cmdline").read_bytes():
                found.append(pid)
        except (FileNotFoundError, ProcessLookupError):  # gone meanwhile
            continue
    return found


# ---- rclpy side of the tests (imported lazily: the helpers above need no ROS) ----------------

@dataclass(frozen=True)
class SimState:
    """One published state of the sim: the three state topics with one stamp, as plain tuples."""

    stamp_ns: int
    position: tuple[float, ...]
    velocity: tuple[float, ...]
    effort: tuple[float, ...]
    target: tuple[float, float, float]
    fingertip: tuple[float, float, float]

    @property
    def sim_time(self) -> float:
        return self.stamp_ns * 1e-9

    def physics(self) -> tuple:
        """Everything but the stamp, for bitwise comparisons of trajectories."""
        return self.position, self.velocity, self.effort, self.target, self.fingertip


def _stamp_ns(header) -> int:
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


@contextmanager
def ros_node(name: str) -> Iterator:
    """An rclpy node in a context of its own (independent of any other test module's rclpy use)."""
    import rclpy
    from rclpy.node import Node

    context = rclpy.Context()
    rclpy.init(context=context)
    node = Node(name, context=context)
    try:
        yield node
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=context)


class SimDriver:
    """Drives a lockstep reacher_sim from a test or bench process: publish a command, await its state.

    Also calls the sim's services and any node's parameter services, as `ros2 service call` and
    `ros2 param set` would.
    """

    def __init__(self, node, sim_name: str = "reacher_sim") -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PointStamped
        from rclpy.executors import SingleThreadedExecutor
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64MultiArray
        from std_srvs.srv import SetBool, Trigger

        self.node = node
        self.sim_name = sim_name
        self.executor = SingleThreadedExecutor(context=node.context)
        self.executor.add_node(node)
        self._command_type = Float64MultiArray
        self.commands = node.create_publisher(Float64MultiArray, "joint_commands", 10)
        self._messages: dict[str, dict[int, object]] = {"joint_states": {}, "target": {}, "fingertip": {}}
        node.create_subscription(JointState, "joint_states", lambda m: self._store("joint_states", m), 10)
        node.create_subscription(PointStamped, "target", lambda m: self._store("target", m), 10)
        node.create_subscription(PointStamped, "fingertip", lambda m: self._store("fingertip", m), 10)
        self.diagnostics: list[dict[str, str]] = []
        node.create_subscription(DiagnosticArray, "diagnostics", self._on_diagnostics, 10)
        self._latest_ns = -1
        self.received = {topic: 0 for topic in self._messages}  # messages taken per topic, heartbeats included
        self.reset_client = node.create_client(Trigger, f"{sim_name}/reset")
        self.pause_client = node.create_client(SetBool, f"{sim_name}/pause")
        self._parameter_clients: dict[tuple[str, str], object] = {}

    # -- topics
    def _store(self, topic: str, msg) -> None:
        stamp = _stamp_ns(msg.header)
        self.received[topic] += 1
        messages = self._messages[topic]
        messages[stamp] = msg
        if len(messages) > 256:
            for old in sorted(messages)[:128]:
                del messages[old]
        if all(stamp in m for m in self._messages.values()):
            self._latest_ns = max(self._latest_ns, stamp)

    def _on_diagnostics(self, msg) -> None:
        for status in msg.status:
            if status.name.startswith(f"{self.sim_name}:"):
                self.diagnostics.append({kv.key: kv.value for kv in status.values})

    def spin(self, timeout: float = 0.01) -> None:
        self.executor.spin_once(timeout_sec=timeout)

    def spin_for(self, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.spin(0.01)

    @property
    def latest_stamp_ns(self) -> int:
        """Stamp of the newest state whose three topics have all arrived (-1 before the first)."""
        return self._latest_ns

    def messages(self, stamp_ns: int | None = None) -> tuple:
        """The raw (JointState, target PointStamped, fingertip PointStamped) of a stamp (default: latest)."""
        stamp = self._latest_ns if stamp_ns is None else stamp_ns
        return tuple(self._messages[topic][stamp] for topic in ("joint_states", "target", "fingertip"))

    def state(self, stamp_ns: int | None = None) -> SimState:
        stamp = self._latest_ns if stamp_ns is None else stamp_ns
        joints, target, fingertip = self.messages(stamp)
        target, fingertip = target.point, fingertip.point
        return SimState(stamp, tuple(joints.position), tuple(joints.velocity), tuple(joints.effort),
                        (target.x, target.y, target.z), (fingertip.x, fingertip.y, fingertip.z))

    def wait_for_sim(self, timeout: float = 30.0) -> SimState:
        """Until the sim subscribes our commands, serves reset/pause and a full state has arrived."""
        wait_until(lambda: self.commands.get_subscription_count() > 0 and self._latest_ns >= 0
                   and self.reset_client.service_is_ready() and self.pause_client.service_is_ready(),
                   timeout, self.spin, what=f"{self.sim_name} to come up")
        return self.state()

    def publish(self, command: Sequence[float]) -> None:
        self.commands.publish(self._command_type(data=[float(v) for v in command]))

    def step(self, command: Sequence[float], timeout: float = 5.0) -> SimState:
        """One lockstep control step: publish `command`, return the state with the next new stamp."""
        before = self._latest_ns
        self.publish(command)
        wait_until(lambda: self._latest_ns > before, timeout, self.spin, what="the state after a command")
        return self.state()

    def no_new_state(self, seconds: float) -> bool:
        """True if no state with a new stamp arrives within `seconds` (for commands that must not step)."""
        before = self._latest_ns
        self.spin_for(seconds)
        return self._latest_ns == before

    # -- services
    def call(self, client, request, timeout: float = 10.0, resend_every: float | None = None):
        return call_service(client, request, self.spin, timeout, resend_every)

    def reset(self, timeout: float = 10.0) -> tuple[dict, SimState]:
        """Call ~/reset; returns the JSON state it answered and the state it published."""
        import json

        from std_srvs.srv import Trigger

        before = self._latest_ns
        response = self.call(self.reset_client, Trigger.Request(), timeout)
        assert response.success, response.message
        wait_until(lambda: self._latest_ns > before, timeout, self.spin, what="the state after a reset")
        return json.loads(response.message), self.state()

    def seeded_run(self, seed: int, commands: Sequence[Sequence[float]]) -> list[SimState]:
        """Reseed the sim (its seed parameter), reset, play `commands`: the reset state and each step's."""
        [result] = self.set_parameters(self.sim_name, {"seed": seed})
        assert result.successful, result.reason
        _, first = self.reset()
        return [first, *(self.step(command) for command in commands)]

    def pause(self, paused: bool) -> str:
        from std_srvs.srv import SetBool

        response = self.call(self.pause_client, SetBool.Request(data=paused))
        assert response.success
        return response.message

    def _parameter_client(self, node_name: str, service: str):
        key = (node_name, service)
        if key not in self._parameter_clients:
            from rcl_interfaces.srv import GetParameters, SetParameters

            srv_type = {"set_parameters": SetParameters, "get_parameters": GetParameters}[service]
            self._parameter_clients[key] = self.node.create_client(srv_type, f"{node_name}/{service}")
        return self._parameter_clients[key]

    def set_parameters(self, node_name: str, values: dict[str, object]) -> list:
        """What `ros2 param set node name value` does: a SetParameters call; returns the results.

        A value may be an rclpy Parameter, for types its value does not tell (an empty double array).
        """
        from rcl_interfaces.srv import SetParameters
        from rclpy.parameter import Parameter

        request = SetParameters.Request(parameters=[
            (value if isinstance(value, Parameter) else Parameter(name, value=value)).to_parameter_msg()
            for name, value in values.items()])
        return list(self.call(self._parameter_client(node_name, "set_parameters"), request).results)

    def get_parameters(self, node_name: str, names: Sequence[str], timeout: float = 10.0,
                       resend_every: float = 2.0) -> dict[str, object]:
        """GetParameters, sent again every resend_every s while unanswered: a reading is idempotent, and a
        node that has just appeared can drop the reply to a request its reply writer had not yet matched."""
        from rcl_interfaces.srv import GetParameters
        from rclpy.parameter import parameter_value_to_python

        client = self._parameter_client(node_name, "get_parameters")
        response = self.call(client, GetParameters.Request(names=list(names)), timeout, resend_every)
        return {name: _plain(parameter_value_to_python(value)) for name, value in zip(names, response.values)}

    def next_diagnostics(self, timeout: float = 5.0) -> dict[str, str]:
        """The sim's diagnostics values from the next DiagnosticArray that arrives from now on."""
        seen = len(self.diagnostics)
        wait_until(lambda: len(self.diagnostics) > seen, timeout, self.spin, what="sim diagnostics")
        return self.diagnostics[-1]


def _plain(value):
    """Arrays from parameter messages as lists, so they compare with ==."""
    return list(value) if not isinstance(value, (str, bytes)) and hasattr(value, "__len__") else value
