"""ROS 2 node `winflow_policy`: controls the Reacher sim with WINFlowNets and trains it online.

A thin adapter around winflow_ros.control.online.OnlineLoop: it declares the parameters, moves state
messages in and commands, episode records and diagnostics out, and calls the sim's ~/reset for
the loop (SimResetClient). One SingleThreadedExecutor runs every callback and none waits on a future
(docs/nodes.md says why). Reference: docs/policy.md.
"""
from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PointStamped
from rcl_interfaces.msg import IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.task import Future
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray, String
from rcl_interfaces.srv import SetParameters
from std_srvs.srv import Trigger

from winflow_common import graph
from winflow_common.graph import AdaptationRecord, EpisodeRecord, FaultEventRecord, RecordError, qos
from winflow_common.node_main import InvalidParameterError, spin_node
from winflow_ros.env import task
from winflow_ros.flownets import CheckpointError, WINFlowNetsAgent, WINFlowNetsConfig
from winflow_ros.control.checkpoints import CONFIG_FIELDS, agent_summary, fitting_agent
from winflow_ros.control.online import OnlineLoop
from winflow_ros.control.ports import OnlineSettings
from winflow_ros.control.telemetry import RunTelemetry
from winflow_ros.nodes import policy_params

NODE_NAME = graph.NODE["policy"].name
MODES = ("lockstep", "realtime")
CHECKPOINT_FILE = "winflow_policy.ckpt"
STATE_TOPICS = (graph.JOINT_STATES, graph.TARGET, graph.FINGERTIP)
WATCHDOG_PERIOD = 0.25  # s (wall)
DIAGNOSTICS_PERIOD = 1.0  # s (wall)
WARNING_PERIOD = 5.0  # s (wall) between two repeats of one warning
RUNTIME_NODE_FIELDS = ("eval_every_episodes", "eval_episodes", "eval_seed", "log_every_episodes",
                       "checkpoint_every_episodes")


def checkpoint_directory(value: str, node_name: str) -> Path:
    """The folder a checkpoint_dir value names. "" is $ROS_HOME/<the node's fully qualified name>
    (ROS_HOME defaults to ~/.ros, where ROS keeps its logs): ~/.ros/winflow_policy, or
    ~/.ros/robot1/winflow_policy for a policy in namespace /robot1, so two policies never share a
    file. ~ and $VARIABLES are expanded."""
    if not value:
        return Path(os.environ.get("ROS_HOME") or "~/.ros").expanduser() / node_name.lstrip("/")
    return Path(os.path.expandvars(value)).expanduser()


class SimResetClient:
    """The sim's ~/reset for the loop, seeded through the sim's ~/set_parameters first when asked.

    One request at a time, never waited on: the answer comes to on_done(success, message).
    """

    def __init__(self, node: Node, sim_node: str, on_done: Callable[[bool, str], None]) -> None:
        self._logger = node.get_logger()
        self._reset_client = node.create_client(Trigger, f"{sim_node}/reset")
        # A seeded reset (an evaluation episode's fixed target) sets the sim's seed parameter first.
        self._sim_parameters_client = node.create_client(SetParameters, f"{sim_node}/set_parameters")
        self._on_done = on_done
        self._reset_future: Future | None = None

    @property
    def srv_name(self) -> str:
        return self._reset_client.srv_name

    def request(self, seed: int | None = None) -> bool:
        clients = [self._reset_client] + ([self._sim_parameters_client] if seed is not None else [])
        for client in clients:
            if not client.service_is_ready():
                self._logger.warning(f"waiting for {client.srv_name}", throttle_duration_sec=WARNING_PERIOD)
                return False
        if seed is None:
            self._call_reset()
        else:
            request = SetParameters.Request(parameters=[Parameter("seed", value=seed).to_parameter_msg()])
            self._reset_future = self._sim_parameters_client.call_async(request)
            self._reset_future.add_done_callback(self._on_seed_set)
        return True

    def _call_reset(self) -> None:
        self._reset_future = self._reset_client.call_async(Trigger.Request())
        self._reset_future.add_done_callback(self._on_reset_done)

    def _on_seed_set(self, future: Future) -> None:
        if future is not self._reset_future:
            return  # abandoned
        response = future.result()
        results = [] if response is None else list(response.results)
        if not results or not results[0].successful:
            self._reset_future = None
            reason = "no answer" if response is None else (results[0].reason if results else "no result")
            self._on_done(False, f"setting the sim's seed failed: {reason}")
            return
        self._call_reset()

    def _on_reset_done(self, future: Future) -> None:
        if future is not self._reset_future:
            return  # abandoned (timed out or the sim went away)
        self._reset_future = None
        response = future.result()
        self._on_done(response is not None and response.success, "no answer" if response is None else response.message)

    def abandon(self) -> None:
        if self._reset_future is not None:
            for client in (self._reset_client, self._sim_parameters_client):
                client.remove_pending_request(self._reset_future)
            self._reset_future = None


class PolicyNode(Node):
    """WINFlowNets policy: acts once per new sim state, trains at episode ends, publishes its progress."""

    def __init__(self) -> None:
        super().__init__(NODE_NAME)
        self._declare_parameters()
        try:
            self._config = WINFlowNetsConfig.from_dict({name: self._param(name) for name in CONFIG_FIELDS})
        except ValueError as error:
            raise InvalidParameterError(str(error)) from None
        checked = self._validate_parameters(
            self.get_parameters(["mode", "checkpoint_every_episodes", "eval_every_episodes"]))
        if not checked.successful:
            raise InvalidParameterError(checked.reason)
        torch.set_num_threads(self._param("torch_threads"))
        settings = OnlineSettings(
            realtime=self._param("mode") == "realtime", sim_timeout=self._param("sim_timeout"),
            checkpoint_path=self._checkpoint_path(),
            **{name: self._param(name) for name in RUNTIME_NODE_FIELDS})

        self._command_pub = self.create_publisher(Float64MultiArray, graph.JOINT_COMMANDS.name, qos(graph.JOINT_COMMANDS))
        self._episode_pub = self.create_publisher(String, graph.EPISODES.name, qos(graph.EPISODES))
        self._return_pub = self.create_publisher(Float64, graph.EPISODE_RETURNS.name, qos(graph.EPISODE_RETURNS))
        self._phase_pub = self.create_publisher(String, graph.PHASE.name, qos(graph.PHASE))
        self._adaptation_pub = self.create_publisher(String, graph.ADAPTATION.name, qos(graph.ADAPTATION))
        self._diagnostics_pub = self.create_publisher(DiagnosticArray, graph.DIAGNOSTICS.name, qos(graph.DIAGNOSTICS))
        self._resets = SimResetClient(self, self._param("sim_node"),
                                      lambda success, message: self._loop.on_reset_done(success, message))
        self._telemetry: RunTelemetry | None = None
        if self._param("tensorboard_dir"):
            self._telemetry = RunTelemetry(Path(os.path.expandvars(self._param("tensorboard_dir"))).expanduser())
            self.create_subscription(String, graph.FAULT_EVENTS.name, self._on_fault_event, qos(graph.FAULT_EVENTS))
            self.get_logger().info(f"TensorBoard scalars to {self._telemetry.log_dir}")
        self._loop = OnlineLoop(self._initial_agent(settings.checkpoint_path), settings, self)

        for topic, msg_type in zip(STATE_TOPICS, (JointState, PointStamped, PointStamped)):
            self.create_subscription(msg_type, topic.name, lambda msg, p=topic.name: self._loop.on_message(p, msg),
                                     qos(topic))
        self.create_timer(WATCHDOG_PERIOD, self._loop.watchdog)
        self.create_service(Trigger, "~/save_checkpoint", self._on_save)
        self.create_service(Trigger, "~/load_checkpoint", self._on_load)
        self.create_timer(DIAGNOSTICS_PERIOD, self._publish_diagnostics)
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        agent = self._loop.agent
        self.get_logger().info(
            f"{self._param('mode')} mode, variant {self._config.variant}, seed {self._config.seed}, "
            f"phase {agent.phase}, training {agent.training}, matmul precision {agent.precision} "
            f"({self._config.matmul_precision}); resets via {self._resets.srv_name}")

    # ---- parameters -------------------------------------------------------------------------

    def _declare_parameters(self) -> None:
        policy_params.declare_learning_parameters(self)
        self.declare_parameter("mode", "lockstep", ParameterDescriptor(
            description="lockstep: train at episode ends between commands; realtime: train in a thread, "
                        "act with an actor copy", additional_constraints=" | ".join(MODES), read_only=True))
        self.declare_parameter("training", True, ParameterDescriptor(
            description="store transitions and train; false: act only, deterministically (argmax of F)"))
        self.declare_parameter("checkpoint_dir", "", ParameterDescriptor(
            description=f"directory of {CHECKPOINT_FILE} for ~/save_checkpoint, ~/load_checkpoint, periodic "
                        "checkpoints and resuming; empty: $ROS_HOME/<namespace>/<node name> (~/.ros/winflow_policy)"))
        self.declare_parameter("tensorboard_dir", "", ParameterDescriptor(
            description="write TensorBoard scalars (returns, losses, learning rate, phase, faults, detections; "
                        "winflow_ros/control/telemetry.py) into this directory; empty: none", read_only=True))
        self.declare_parameter("resume", True, ParameterDescriptor(
            description=f"at start, continue from {CHECKPOINT_FILE} in checkpoint_dir when there is one; "
                        "false: always start a new agent", read_only=True))
        self.declare_parameter("checkpoint_every_episodes", 0, ParameterDescriptor(
            description="write a checkpoint every this many trained episodes; 0: only on ~/save_checkpoint",
            integer_range=[IntegerRange(from_value=0, to_value=1_000_000, step=1)]))
        self.declare_parameter("eval_every_episodes", 20, ParameterDescriptor(
            description="after every N dual-phase training episodes (with training on), an evaluation round: "
                        "eval_episodes episodes with the argmax of F, not stored, no update after them; 0: never",
            integer_range=[IntegerRange(from_value=0, to_value=1_000_000, step=1)]))
        self.declare_parameter("eval_episodes", 5, ParameterDescriptor(
            description="episodes of an evaluation round; episode i resets the sim with seed eval_seed + i "
                        "(fixed targets, the benchmark's first evaluation episodes)",
            integer_range=[IntegerRange(from_value=1, to_value=1_000, step=1)]))
        self.declare_parameter("eval_seed", task.EVAL_SEED, ParameterDescriptor(
            description="sim reset seed of a round's first evaluation episode (the benchmark's: 1000000)",
            integer_range=[IntegerRange(from_value=0, to_value=2**31 - 2_000, step=1)]))
        self.declare_parameter("log_every_episodes", 10, ParameterDescriptor(
            description="one progress log line every this many episodes",
            integer_range=[IntegerRange(from_value=1, to_value=1_000_000, step=1)]))
        self.declare_parameter("sim_node", "reacher_sim", ParameterDescriptor(
            description="sim node whose ~/reset ends an episode (relative names follow the namespace)",
            read_only=True))
        self.declare_parameter("sim_timeout", 3.0, ParameterDescriptor(
            description="wall s without any state message before the sim counts as gone (its heartbeat is 0.5 s)",
            read_only=True))
        self.declare_parameter("torch_threads", 1, ParameterDescriptor(
            description="torch CPU threads (one is fastest on 2 cores)", read_only=True,
            integer_range=[IntegerRange(from_value=1, to_value=256, step=1)]))

    def _param(self, name: str) -> Any:
        return self.get_parameter(name).value

    def _checkpoint_path(self, checkpoint_dir: str | None = None) -> Path:
        value = self._param("checkpoint_dir") if checkpoint_dir is None else checkpoint_dir
        return checkpoint_directory(value, self.get_fully_qualified_name()) / CHECKPOINT_FILE

    def _initial_agent(self, path: Path) -> WINFlowNetsAgent:
        """The checkpoint's agent when resume is on and checkpoint_dir holds one, else a new agent.

        A checkpoint that cannot be read or does not fit the fixed parameters stops the start-up
        (it is never overwritten by a fresh agent's periodic checkpoints).
        """
        if not (self._param("resume") and path.exists()):
            agent = WINFlowNetsAgent(self._config, task.OBSERVATION_SIZE, task.ACTION_SIZE)
            agent.set_training(self._param("training"))
            return agent
        try:
            agent = fitting_agent(path, self._config, self._param("training"))
        except CheckpointError as error:
            raise InvalidParameterError(
                f"cannot resume: {error}. Move the file away, set another checkpoint_dir or resume:=false") from None
        self.get_logger().info(f"resumed from {path}: {agent_summary(agent)}")
        return agent

    def _validate_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        """On-set: the config's validation for learning fields, the node's for the rest; a refusal changes nothing."""
        changes = {p.name: p.value for p in parameters if p.name in CONFIG_FIELDS}
        values = {p.name: p.value for p in parameters}
        try:
            if changes:
                self._config.replace(**changes)
            if values.get("mode", "lockstep") not in MODES:
                raise ValueError(f"mode must be one of {', '.join(MODES)}, got {values['mode']!r}")
            every_eval = values.get("eval_every_episodes", 0)
            if isinstance(every_eval, bool) or not isinstance(every_eval, int) or every_eval < 0:
                raise ValueError(f"eval_every_episodes must be an int >= 0, got {every_eval!r}")
        except ValueError as error:
            return SetParametersResult(successful=False, reason=str(error))
        return SetParametersResult(successful=True)

    def _apply_parameters(self, parameters: list[Parameter]) -> None:
        """Post-set: hand validated values to the loop and the agent."""
        values = {p.name: p.value for p in parameters}
        settings = self._loop.settings
        for name in RUNTIME_NODE_FIELDS:
            if name in values:
                setattr(settings, name, values[name])
        if "checkpoint_dir" in values:
            settings.checkpoint_path = self._checkpoint_path(values["checkpoint_dir"])
        changes = {name: value for name, value in values.items() if name in CONFIG_FIELDS}
        if not changes and "training" not in values:
            return
        if changes:
            self._config = self._config.replace(**changes)
        self._loop.apply(self._config if changes else None, values.get("training"))
        self.get_logger().info(f"applied {', '.join(f'{p.name}={p.value}' for p in parameters)}")

    # ---- ControlPorts: what the loop sends to the graph --------------------------------------

    def send_command(self, action: np.ndarray) -> None:
        self._command_pub.publish(Float64MultiArray(data=[float(a) for a in action]))

    def request_reset(self, seed: int | None = None) -> bool:
        return self._resets.request(seed)

    def abandon_reset(self) -> None:
        self._resets.abandon()

    def publish_episode(self, record: EpisodeRecord, training_return: float | None) -> None:
        if training_return is not None:
            self._return_pub.publish(Float64(data=training_return))  # training returns only
        self._episode_pub.publish(String(data=record.to_json()))
        if self._telemetry is not None:
            self._telemetry.episode(record)

    def publish_phase(self, phase: str) -> None:
        self._phase_pub.publish(String(data=phase))
        if self._telemetry is not None:
            self._telemetry.phase(phase)

    def publish_adaptation(self, record: AdaptationRecord) -> None:
        self._adaptation_pub.publish(String(data=record.to_json()))
        if self._telemetry is not None:
            self._telemetry.adaptation(record)

    def _on_fault_event(self, msg: String) -> None:
        """Fault switches (the fault injector's) into the TensorBoard log, at the agent's env steps."""
        try:
            self._telemetry.fault_event(FaultEventRecord.from_json(msg.data))
        except RecordError as error:
            self.get_logger().warning(f"malformed fault event not logged to TensorBoard: {error}")

    def log(self, level: str, message: str) -> None:
        # One call site per severity: rclpy's logger refuses a call site whose severity changes.
        if level == "info":
            self.get_logger().info(message)
        elif level == "warning":
            self.get_logger().warning(message)
        else:
            self.get_logger().error(message)

    # ---- services and diagnostics -----------------------------------------------------------

    def _on_save(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        try:
            response.message = self._loop.save_checkpoint()
        except (CheckpointError, OSError) as error:
            response.success, response.message = False, f"not saved: {error}"
            return response
        response.success = True
        self.get_logger().info(response.message)
        return response

    def _on_load(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        """Replace the agent by the checkpoint's (OnlineLoop.load_checkpoint); a bad file changes nothing."""
        try:
            response.message = self._loop.load_checkpoint(self._config)
        except CheckpointError as error:
            response.success, response.message = False, f"not loaded, agent unchanged: {error}"
            self.get_logger().error(response.message)
            return response
        response.success = True
        self.get_logger().info(response.message)
        return response

    def _publish_diagnostics(self) -> None:
        problems, values = self._loop.diagnostics()
        agent = self._loop.agent
        status = DiagnosticStatus(
            level=DiagnosticStatus.WARN if problems else DiagnosticStatus.OK,
            name=f"{self.get_name()}: policy", hardware_id="winflownets",
            message="; ".join(problems) or f"{agent.phase}, {'training' if agent.training else 'acting only'}")
        status.values = [KeyValue(key=key, value=value) for key, value in values.items()]
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.get_clock().now().to_msg()
        self._diagnostics_pub.publish(array)

    def stop_training(self) -> None:
        """Before the node goes: the training thread stops, the TensorBoard log is written out."""
        self._loop.stop()
        if self._telemetry is not None:
            self._telemetry.close()


def main(args: list[str] | None = None) -> None:
    spin_node(NODE_NAME, PolicyNode, before_destroy=lambda node, _executor: node.stop_training(), args=args)


if __name__ == "__main__":
    main()
