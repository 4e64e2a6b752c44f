"""The main job's own ROS node: it follows the run's records, calls the nodes' services and waits on the graph."""
from __future__ import annotations

import json
import time

import rclpy
from rcl_interfaces.srv import SetParameters
from rclpy.parameter import Parameter
from std_msgs.msg import String
from std_srvs.srv import SetBool, Trigger

from winflow_common import graph
from winflow_common.graph import EpisodeRecord, FaultEventRecord, ServiceError, call_service, qos
from winflow_common.processes import StopRequest
from winflow_ros.main_job.children import Child

START_TIMEOUT = 60.0  # s for a process to show up on the graph
# The services this job calls, on the nodes of graph.NODES.
FAULT_SERVICE = f"/{graph.NODE['fault_injector'].name}/set_parameters"
PAUSE_SERVICE = f"/{graph.NODE['sim'].name}/pause"
MATCHED_SERVICE = f"/{graph.NODE['recorder'].name}/matched_publishers"
SAVE_SERVICE = f"/{graph.NODE['policy'].name}/save_checkpoint"


class RunError(RuntimeError):
    """The run cannot go on; the message says which part failed."""


class Interrupted(Exception):
    """SIGINT or SIGTERM reached the job: stop the nodes in order and report what was recorded."""


class Monitor:
    """The job's own ROS node: follows learning/episode and fault_events, sets the fault, checks the graph."""

    def __init__(self, stop_request: StopRequest) -> None:
        self._stop_request = stop_request
        self.node = rclpy.create_node("winflow_main_job")
        self.episodes: list[EpisodeRecord] = []
        self.fault_events: list[FaultEventRecord] = []
        self.node.create_subscription(String, graph.EPISODES.name, self._on_episode, 100)
        self.node.create_subscription(String, graph.FAULT_EVENTS.name, self._on_fault_event, qos(graph.FAULT_EVENTS))
        self._set_parameters = self.node.create_client(SetParameters, FAULT_SERVICE)
        self._pause = self.node.create_client(SetBool, PAUSE_SERVICE)
        self._matched = self.node.create_client(Trigger, MATCHED_SERVICE)
        self._save = self.node.create_client(Trigger, SAVE_SERVICE)

    def _on_episode(self, msg) -> None:
        self.episodes.append(EpisodeRecord.from_json(msg.data))

    def _on_fault_event(self, msg) -> None:
        self.fault_events.append(FaultEventRecord.from_json(msg.data))

    def spin(self, seconds: float) -> None:
        """Handle what arrives within `seconds`; Interrupted once a stop signal came."""
        rclpy.spin_once(self.node, timeout_sec=seconds)
        if self._stop_request:
            raise Interrupted(self._stop_request.name)

    def service_ready(self, service: str) -> bool:
        return any(name == service for name, _ in self.node.get_service_names_and_types())

    def _call(self, client, request, timeout: float = 10.0, resend_every: float | None = None):
        try:
            return call_service(client, request, self.spin, timeout, resend_every)
        except ServiceError as error:
            raise RunError(str(error)) from None

    def set_fault(self, fault: str) -> None:
        """What `ros2 param set /fault_injector fault <fault>` does; RunError if refused."""
        request = SetParameters.Request(parameters=[Parameter("fault", value=fault).to_parameter_msg()])
        result = self._call(self._set_parameters, request).results[0]
        if not result.successful:
            raise RunError(f"the fault injector refused fault {fault!r}: {result.reason}")

    def pause_sim(self, paused: bool) -> None:
        # Idempotent: a reply lost to a late DDS match is asked for again (CI once lost one).
        if not self._call(self._pause, SetBool.Request(data=paused), timeout=30.0, resend_every=3.0).success:
            raise RunError(f"the sim refused pause={paused}")

    def save_checkpoint(self) -> str:
        """The policy's ~/save_checkpoint; its answer (RunError if it failed)."""
        response = self._call(self._save, Trigger.Request(), timeout=60.0)
        if not response.success:
            raise RunError(f"the policy did not save its checkpoint: {response.message}")
        return response.message

    def recorder_hears_everyone(self) -> bool:
        """True once the recorder has matched, on every topic it records, each publisher this node sees."""
        matched = json.loads(self._call(self._matched, Trigger.Request(), timeout=30.0, resend_every=3.0).message)
        return all(count >= self.node.count_publishers(topic) for topic, count in matched.items())

    def close(self) -> None:
        self.node.destroy_node()


def wait_for(what: str, predicate, monitor: Monitor, children: list[Child], timeout: float = START_TIMEOUT) -> None:
    """Spin until predicate() holds; RunError if a child dies or time runs out."""
    deadline = time.monotonic() + timeout
    while not predicate():
        for child in children:
            if not child.alive():
                raise RunError(f"{child.name} exited with code {child.process.returncode} while waiting for {what}:\n"
                               f"{child.log_tail()}")
        if time.monotonic() > deadline:
            raise RunError(f"timed out after {timeout:.0f} s waiting for {what}")
        monitor.spin(0.1)
