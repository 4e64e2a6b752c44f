"""ROS 2 node `winflow_policy`: controls the Reacher sim with WINFlowNets and trains it online.

A thin wrapper: states in (joint_states, target, fingertip with one stamp), commands out
(joint_commands), observation and reward from winflow_ros.task, acting and learning in
winflow_ros.flownets. Episodes belong to this node: after task.EPISODE_STEPS steps it calls the
sim's ~/reset asynchronously and starts the next episode from the state the reset publishes.

Threads: one SingleThreadedExecutor runs every callback (states, the watchdog, the reset answer,
parameters, services, diagnostics); nothing in a callback waits on a future. A MultiThreadedExecutor
is avoided on purpose: with Fast DDS its wait returns at once while a callback group is busy
(ros2/rclpy#1223), and that busy loop holds the GIL and slowed lockstep control to 4 steps/s.
Lockstep mode trains at each episode end inside the control callback (the sim waits for the next
command anyway). Realtime mode never trains in the control path: finished episodes go to a
training thread that owns the agent; control acts with actor copies (agent.make_actor()) that take
the new weights and phase at the next episode start after each update. Every eval_every_episodes-th
dual-phase episode is an evaluation episode: argmax actions, reported but never given to the agent.
In realtime mode a checkpoint service call or a learning-parameter set needs the agent, so it
waits for the update in progress (control pauses that long); periodic checkpoints are written by
the training thread and never pause control.
Reference: docs/policy.md.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import queue
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PointStamped
from rcl_interfaces.msg import IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.task import Future
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray, String
from std_srvs.srv import Trigger

from winflow_ros import task
from winflow_ros.flownets import RUNTIME_FIELDS, CheckpointError, FlowActor, WINFlowNetsAgent, WINFlowNetsConfig
from winflow_ros.node_main import InvalidParameterError, spin_node

NODE_NAME = "winflow_policy"
MODES = ("lockstep", "realtime")
ACTION_SIZE = 2
CHECKPOINT_FILE = "winflow_policy.ckpt"
CONFIG_FIELDS = tuple(f.name for f in dataclasses.fields(WINFlowNetsConfig))
PHASE_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
STATE_PARTS = ("joint_states", "target", "fingertip")
WATCHDOG_PERIOD = 0.25  # s (wall)
DIAGNOSTICS_PERIOD = 1.0  # s (wall)
WARNING_PERIOD = 5.0  # s (wall) between two repeats of one warning
LATENCY_WINDOW = 2000  # control latencies kept for the diagnostics percentiles
MAX_PENDING_STAMPS = 16  # incomplete states kept while their other parts are on the way
# A re-published state (same stamp) after this long means the sim did not get our command (lost,
# or the sim was paused): send it again. The sim re-publishes only after republish_period (0.5 s)
# without publishing, so a command merely on its way is never doubled.
RESEND_AFTER = 0.25  # s (wall)


def checkpoint_directory(value: str, node_name: str) -> Path:
    """The folder a checkpoint_dir value names. "" is $ROS_HOME/<the node's fully qualified name>
    (ROS_HOME defaults to ~/.ros, where ROS keeps its logs): ~/.ros/winflow_policy, or
    ~/.ros/robot1/winflow_policy for a policy in namespace /robot1, so two policies never share a
    file. ~ and $VARIABLES are expanded."""
    if not value:
        return Path(os.environ.get("ROS_HOME") or "~/.ros").expanduser() / node_name.lstrip("/")
    return Path(os.path.expandvars(value)).expanduser()


def stamp_ns(msg: JointState | PointStamped) -> int:
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


@dataclass(frozen=True)
class State:
    """One control step's state: observation, the points the reward needs, when it was complete."""

    stamp: int
    obs: np.ndarray
    fingertip: np.ndarray
    target: np.ndarray
    received: float  # time.monotonic() when its last part arrived


@dataclass(frozen=True)
class Transition:
    obs: np.ndarray
    action: np.ndarray
    reward: float
    next_obs: np.ndarray
    episode_end: bool
    distance: float


@dataclass
class Episode:
    """An episode in progress; its transitions reach the agent only once it is complete."""

    phase: str
    state: State
    agent_generation: int  # which agent collected it: a checkpoint load starts a new generation
    evaluation: bool = False  # deterministic actions, never stored or trained on
    training: bool = True  # `training` at the episode's start; False: act-only (argmax, never stored)
    action: np.ndarray | None = None
    transitions: list[Transition] = field(default_factory=list)
    episode_return: float = 0.0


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
        self._realtime = self._param("mode") == "realtime"
        self._sim_timeout = self._param("sim_timeout")

        # Locks, against the realtime training thread only (every callback runs on the one executor
        # thread): _agent_lock (the agent) before _actor_lock (realtime actor swap) when both are held.
        self._agent_lock = threading.Lock()
        self._agent = self._initial_agent()
        self._agent_generation = 0
        # Realtime: control acts with _actor; the trainer refreshes _staged_actor and flags it, and
        # the next episode start swaps the two (under _actor_lock, a reference swap).
        self._actor_lock = threading.Lock()
        self._actor: FlowActor | None = None
        self._staged_actor: FlowActor | None = None
        self._staged_phase = self._agent.phase
        self._staged_fresh = False
        if self._realtime:
            self._actor, self._staged_actor = self._agent.make_actor(), self._agent.make_actor()

        # Episode state machine (executor thread only).
        self._parts: dict[int, dict[str, object]] = {}
        self._last_stamp: int | None = None
        self._latest: State | None = None  # the last valid complete state
        self._last_heard: float | None = None
        self._sim_lost = False
        self._lost_logged_at = -math.inf
        self._episode: Episode | None = None
        self._reset_future: Future | None = None
        self._reset_requested_at = 0.0
        self._reset_stamp: int | None = None  # stamp of the state the last completed reset published
        self._waiting_since = time.monotonic()

        # Counters for diagnostics and logs.
        self._dropped_states = 0
        self._last_drop_reason = ""
        self._discarded_episodes = 0
        self._resent_commands = 0
        self._last_command_at = -math.inf
        self._finished_episodes = 0  # all episodes this node completed (pretrain ones too)
        self._reported_episodes = 0  # training and act-only episodes: the progress-line cadence (not evaluations)
        self._dual_episodes = 0  # dual-phase episodes completed (training and evaluation): the evaluation cadence
        self._recent_returns: deque[float] = deque(maxlen=10)  # of training episodes
        self._last_eval_return: float | None = None
        self._latencies: deque[float] = deque(maxlen=LATENCY_WINDOW)
        self._reset_times: deque[float] = deque(maxlen=100)  # reset request -> first command of the episode
        self._last_losses: dict[str, float | None] = {}
        self._published_phase: str | None = None
        self._step_times: deque[float] = deque(maxlen=500)

        self._command_pub = self.create_publisher(Float64MultiArray, "joint_commands", 10)
        self._episode_pub = self.create_publisher(String, "learning/episode", 10)
        self._return_pub = self.create_publisher(Float64, "learning/episode_return", 10)
        self._phase_pub = self.create_publisher(String, "learning/phase", PHASE_QOS)
        self._diagnostics_pub = self.create_publisher(DiagnosticArray, "diagnostics", 10)
        for part, msg_type in zip(STATE_PARTS, (JointState, PointStamped, PointStamped)):
            self.create_subscription(msg_type, part, lambda msg, p=part: self._on_part(p, msg), 10)
        self.create_timer(WATCHDOG_PERIOD, self._watchdog)
        self._reset_client = self.create_client(Trigger, f"{self._param('sim_node')}/reset")
        self.create_service(Trigger, "~/save_checkpoint", self._on_save)
        self.create_service(Trigger, "~/load_checkpoint", self._on_load)
        self.create_timer(DIAGNOSTICS_PERIOD, self._publish_diagnostics)
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)

        self._training_queue: queue.Queue[Episode | None] = queue.Queue()
        self._trainer = threading.Thread(target=self._train_loop, name="winflow_trainer", daemon=True)
        if self._realtime:
            self._trainer.start()
        self._publish_phase(self._agent.phase)
        self.get_logger().info(
            f"{self._param('mode')} mode, variant {self._config.variant}, seed {self._config.seed}, "
            f"phase {self._agent.phase}, training {self._agent.training}; "
            f"resets via {self._reset_client.srv_name}")

    # ---- parameters -------------------------------------------------------------------------

    def _declare_parameters(self) -> None:
        rules = WINFlowNetsConfig.field_rules()
        for config_field in dataclasses.fields(WINFlowNetsConfig):
            name = config_field.name
            fixed = name not in RUNTIME_FIELDS
            self.declare_parameter(name, config_field.default, ParameterDescriptor(
                description=f"WINFlowNets {name} (docs/learning.md)"
                            + (" - fixed once the node runs" if fixed else " - takes effect at the next update"),
                additional_constraints=rules[name], read_only=fixed))
        self.declare_parameter("mode", "lockstep", ParameterDescriptor(
            description="lockstep: train at episode ends between commands; realtime: train in a thread, "
                        "act with an actor copy", additional_constraints=" | ".join(MODES), read_only=True))
        self.declare_parameter("training", True, ParameterDescriptor(
            description="store transitions and train; false: act only, deterministically (argmax of F)"))
        self.declare_parameter("checkpoint_dir", "", ParameterDescriptor(
            description=f"directory of {CHECKPOINT_FILE} for ~/save_checkpoint, ~/load_checkpoint, periodic "
                        "checkpoints and resuming; empty: $ROS_HOME/<namespace>/<node name> (~/.ros/winflow_policy)"))
        self.declare_parameter("resume", True, ParameterDescriptor(
            description=f"at start, continue from {CHECKPOINT_FILE} in checkpoint_dir when there is one; "
                        "false: always start a new agent", read_only=True))
        self.declare_parameter("checkpoint_every_episodes", 0, ParameterDescriptor(
            description="write a checkpoint every this many trained episodes; 0: only on ~/save_checkpoint",
            integer_range=[IntegerRange(from_value=0, to_value=1_000_000, step=1)]))
        self.declare_parameter("eval_every_episodes", 10, ParameterDescriptor(
            description="every Nth dual-phase episode (with training on) is an evaluation episode: argmax of F, "
                        "not stored, no update after it; 0: never",
            integer_range=[IntegerRange(from_value=0, to_value=1_000_000, step=1)]))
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

    def _param(self, name: str):
        return self.get_parameter(name).value

    def _initial_agent(self) -> WINFlowNetsAgent:
        """The checkpoint's agent when resume is on and checkpoint_dir holds one, else a new agent.

        A checkpoint that cannot be read or does not fit the fixed parameters stops the start-up
        (it is never overwritten by a fresh agent's periodic checkpoints).
        """
        path = self._checkpoint_path()
        if not (self._param("resume") and path.exists()):
            agent = WINFlowNetsAgent(self._config, task.OBSERVATION_SIZE, ACTION_SIZE)
            agent.set_training(self._param("training"))
            return agent
        try:
            agent = self._fitting_checkpoint(path)
        except CheckpointError as error:
            raise InvalidParameterError(
                f"cannot resume: {error}. Move the file away, set another checkpoint_dir or resume:=false") from None
        self.get_logger().info(f"resumed from {path}: {self._agent_summary(agent)}")
        return agent

    def _fitting_checkpoint(self, path: Path) -> WINFlowNetsAgent:
        """The agent saved at path, with this node's runtime fields and `training` (CheckpointError if it
        cannot be read or its fixed fields differ from this node's parameters)."""
        loaded = WINFlowNetsAgent.load(path)
        mismatched = [f"{name}: checkpoint {getattr(loaded.config, name)!r}, node {getattr(self._config, name)!r}"
                      for name in CONFIG_FIELDS
                      if name not in RUNTIME_FIELDS and getattr(loaded.config, name) != getattr(self._config, name)]
        if mismatched:
            raise CheckpointError(f"{path} does not fit this node's fixed parameters: " + "; ".join(mismatched))
        loaded.config = self._config
        loaded.set_training(self._param("training"))
        return loaded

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
        """Post-set: hand validated values to the agent."""
        changes = {p.name: p.value for p in parameters if p.name in CONFIG_FIELDS}
        training = [p.value for p in parameters if p.name == "training"]
        if not changes and not training:
            return
        with self._agent_lock:
            if changes:
                self._config = self._config.replace(**changes)
                self._agent.config = self._config
            if training:
                self._agent.set_training(training[0])
        self.get_logger().info(f"applied {', '.join(f'{p.name}={p.value}' for p in parameters)}")

    # ---- states and the episode state machine -----------------------------------------------

    def _on_part(self, part: str, msg: JointState | PointStamped) -> None:
        """Collect the three messages of one stamp; a complete new stamp is one control step."""
        now = time.monotonic()
        stamp = stamp_ns(msg)
        self._last_heard = now
        if self._sim_lost:
            self._sim_lost = False
            self.get_logger().info(f"sim is back (buffer kept: {self._agent.buffer_size} transitions)"
                                   if self._last_stamp is not None else "sim found")
        if stamp == self._last_stamp:
            self._on_republished(stamp, now)
            return
        parts = self._parts.setdefault(stamp, {})
        parts[part] = msg
        if len(parts) < len(STATE_PARTS):
            while len(self._parts) > MAX_PENDING_STAMPS:
                del self._parts[min(self._parts)]
            return
        self._parts = {s: p for s, p in self._parts.items() if s > stamp}
        self._last_stamp = stamp
        self._on_state(stamp, parts, now)

    def _on_republished(self, stamp: int, now: float) -> None:
        """The sim's heartbeat re-published a state already handled: re-send its command if it got lost."""
        episode = self._episode
        if episode is None or episode.state.stamp != stamp or episode.action is None:
            return
        if now - self._last_command_at < RESEND_AFTER:
            return
        self._resent_commands += 1
        self.get_logger().warning(f"the sim re-published a state it has our command for; sending it again "
                                  f"({self._resent_commands} so far)", throttle_duration_sec=WARNING_PERIOD)
        self._publish_command(episode.action)

    def _publish_command(self, action: np.ndarray) -> None:
        self._command_pub.publish(Float64MultiArray(data=[float(a) for a in action]))
        self._last_command_at = time.monotonic()

    def _on_state(self, stamp: int, parts: dict[str, object], received: float) -> None:
        try:
            obs = task.observation_from_messages(parts["joint_states"], parts["target"], parts["fingertip"])
        except ValueError as error:
            self._dropped_states += 1
            self._last_drop_reason = str(error)
            self.get_logger().warning(f"dropped invalid state ({error}); {self._dropped_states} dropped so far",
                                      throttle_duration_sec=WARNING_PERIOD)
            if self._episode is not None:
                self._discard_episode("an invalid state")
            return
        state = State(stamp, obs, _point(parts["fingertip"]), _point(parts["target"]), received)
        self._latest = state
        episode = self._episode
        if episode is None:
            self._maybe_start_episode(state)
        elif stamp < episode.state.stamp:
            self.get_logger().warning("sim time went back (sim restarted?)")
            self._discard_episode("a sim restart")
        else:
            self._step(episode, state)

    def _step(self, episode: Episode, state: State) -> None:
        """Close the transition the last command began; act again or end the episode."""
        reward, distance = task.reward(state.fingertip, state.target, episode.action)
        done = len(episode.transitions) + 1 >= task.EPISODE_STEPS
        episode.transitions.append(Transition(episode.state.obs, episode.action, reward, state.obs, done, distance))
        episode.episode_return += reward
        episode.state = state
        self._step_times.append(state.received)
        if not done:
            self._act(episode)
            return
        self._episode = None
        self._waiting_since = time.monotonic()
        if episode.phase == "dual":
            self._dual_episodes += 1
        if self._realtime:
            self._request_reset()
            self._training_queue.put(episode)
        else:
            self._train_and_report(episode)
            self._waiting_since = self._last_heard = time.monotonic()  # training is not the sim being silent
            self._request_reset()

    def _maybe_start_episode(self, state: State | None) -> None:
        """Start an episode from the state the last reset published, or ask for a reset first."""
        if self._reset_stamp is None:
            self._request_reset()
            return
        if state is None or state.stamp < self._reset_stamp:
            return
        self._reset_stamp = None
        phase = self._agent.phase
        if self._realtime:
            with self._actor_lock:
                if self._staged_fresh:
                    self._actor, self._staged_actor = self._staged_actor, self._actor
                    self._staged_fresh = False
                phase = self._staged_phase
        every_eval = self._param("eval_every_episodes")
        training = self._param("training")
        # Warm-up and pretrain act uniformly by design: only a dual-phase policy is worth evaluating.
        evaluation = (phase == "dual" and training and every_eval > 0
                      and (self._dual_episodes + 1) % every_eval == 0)
        self._episode = Episode(phase=phase, state=state, agent_generation=self._agent_generation,
                                evaluation=evaluation, training=training)
        self._act(self._episode)
        self._reset_times.append(self._last_command_at - self._reset_requested_at)

    def _act(self, episode: Episode) -> None:
        deterministic = episode.evaluation or not episode.training
        if self._realtime:
            action = self._actor.act(episode.state.obs, deterministic)
        else:
            with self._agent_lock:
                action = self._agent.act(episode.state.obs, deterministic)
        episode.action = action
        self._publish_command(action)
        self._latencies.append(self._last_command_at - episode.state.received)

    def _discard_episode(self, reason: str) -> None:
        """Drop the episode in progress (never learned from) and start over from a reset."""
        if self._episode is not None:
            self._discarded_episodes += 1
            self.get_logger().warning(
                f"discarded the episode in progress ({len(self._episode.transitions)} steps) after {reason}")
        self._episode = None
        self._reset_stamp = None
        self._waiting_since = time.monotonic()

    def _request_reset(self) -> None:
        """Call <sim_node>/reset without waiting; _on_reset_done goes on from its answer."""
        if self._reset_future is not None:
            return
        if not self._reset_client.service_is_ready():
            self.get_logger().warning(f"waiting for {self._reset_client.srv_name}",
                                      throttle_duration_sec=WARNING_PERIOD)
            return
        self._reset_requested_at = time.monotonic()
        self._reset_future = self._reset_client.call_async(Trigger.Request())
        self._reset_future.add_done_callback(self._on_reset_done)

    def _on_reset_done(self, future: Future) -> None:
        if future is not self._reset_future:
            return  # abandoned (timed out or the sim went away)
        self._reset_future = None
        response = future.result()
        if response is None or not response.success:
            self.get_logger().warning(f"reset refused: {getattr(response, 'message', 'no answer')}")
            return
        try:
            stamp = json.loads(response.message)["stamp"]
            self._reset_stamp = int(stamp["sec"]) * 1_000_000_000 + int(stamp["nanosec"])
        except (ValueError, KeyError, TypeError) as error:
            self.get_logger().error(f"reset answer without a state stamp ({error!r}): {response.message!r}")
            return
        if self._episode is None:
            # The reset's state may have arrived before its answer.
            self._maybe_start_episode(self._latest)

    def _watchdog(self) -> None:
        """Notice a silent sim (discard the partial episode, wait) and retry resets that got no answer."""
        now = time.monotonic()
        silent = now - (self._last_heard if self._last_heard is not None else self._waiting_since)
        if silent > self._sim_timeout:
            if not self._sim_lost:
                self._sim_lost = True
                self.get_logger().warning(
                    f"no state from the sim for {silent:.1f} s; waiting for it "
                    f"(buffer kept: {self._agent.buffer_size} transitions)")
                self._discard_episode("the sim went silent")
                self._abandon_reset()
                self._parts.clear()
            elif now - self._lost_logged_at >= 2 * WARNING_PERIOD:
                self.get_logger().warning(f"still waiting for the sim ({silent:.0f} s)")
            else:
                return
            self._lost_logged_at = now
            return
        if self._episode is not None:
            return
        if self._reset_future is not None and now - self._reset_requested_at > self._sim_timeout:
            self.get_logger().warning("reset got no answer in time; asking again")
            self._abandon_reset()
        if now - self._waiting_since > self._sim_timeout and self._reset_stamp is not None:
            self._reset_stamp = None  # its state never came (the sim restarted); reset again
        if self._reset_future is None and self._reset_stamp is None:
            self._request_reset()

    def _abandon_reset(self) -> None:
        if self._reset_future is not None:
            self._reset_client.remove_pending_request(self._reset_future)
            self._reset_future = None
        self._reset_stamp = None
        self._waiting_since = time.monotonic()

    # ---- training and reporting -------------------------------------------------------------

    def _train_loop(self) -> None:
        """Realtime mode: train on finished episodes as they come, off the control path."""
        while True:
            episode = self._training_queue.get()
            if episode is None:
                return
            self._train_and_report(episode)

    def _train_and_report(self, episode: Episode) -> None:
        """Give a complete episode to the agent, run its updates, publish and log the outcome.

        An evaluation episode never reaches the agent (the paper evaluates apart from training): no
        observe(), no end_episode(), so the buffer, the counters and the networks stay as they were.
        Nor does an act-only one (begun with `training` off), whatever `training` is by now.
        """
        with self._agent_lock:
            agent = self._agent
            if episode.agent_generation != self._agent_generation:
                self._discarded_episodes += 1  # collected before a checkpoint load: not the loaded agent's
                return
            if episode.evaluation or not episode.training:
                losses = {"flow_loss": None, "retrieval_loss": None, "retrieval_lr": agent.retrieval_lr}
            else:
                for t in episode.transitions:
                    agent.observe(t.obs, t.action, t.reward, t.next_obs, t.episode_end, t.distance)
                losses = agent.end_episode()
            record = {
                "episode": agent.episodes, "env_steps": agent.env_steps, "return": episode.episode_return,
                "phase": episode.phase, "evaluation": episode.evaluation, "losses": losses,
                "buffer_size": agent.buffer_size, "sim_time": episode.state.stamp * 1e-9,
                "training": episode.training, "wall_time": time.time(),
            }
            if agent.phase == "pretrain" or episode.phase == "pretrain":
                record["pretrain_env_steps"] = agent.pretrain_env_steps
            if self._realtime and not episode.evaluation and episode.training:
                with self._actor_lock:
                    self._staged_actor.sync_from(agent)
                    self._staged_phase, self._staged_fresh = agent.phase, True
            phase = agent.phase
            every = self._param("checkpoint_every_episodes")
            checkpoint = (every > 0 and agent.training and episode.training and not episode.evaluation
                          and agent.episodes % every == 0)
            if checkpoint:
                self._periodic_checkpoint(agent)
        self._finished_episodes += 1
        if episode.evaluation:
            self._last_eval_return = episode.episode_return
        elif episode.training:
            self._last_losses = losses
            self._recent_returns.append(episode.episode_return)
            self._return_pub.publish(Float64(data=episode.episode_return))  # training returns only
        # The episode record last: whoever waits for it (the main job) has the return and the phase by then.
        self._publish_phase(phase)
        self._episode_pub.publish(String(data=json.dumps(record)))
        self._log_progress(record)

    def _log_progress(self, record: dict) -> None:
        if record["evaluation"]:  # rare and the figure users look for: always logged
            self.get_logger().info(f"evaluation episode after {record['env_steps']} env steps | "
                                   f"return {record['return']:.2f} (argmax of F, not stored)")
            return
        # Evaluations are not counted here, so a progress line falls on no evaluation's turn.
        self._reported_episodes += 1
        if self._reported_episodes % self._param("log_every_episodes"):
            return
        if not record["training"]:
            self.get_logger().info(
                f"act-only episode | return {record['return']:.2f} (argmax of F) | training is off: nothing "
                f"stored or trained, agent at {record['episode']} episodes, {record['env_steps']} env steps")
            return
        count = len(self._recent_returns)
        losses = " ".join(f"{k} {'n/a' if v is None else f'{v:.4g}'}" for k, v in record["losses"].items())
        rate = ""
        if len(self._step_times) > 1:
            span = self._step_times[-1] - self._step_times[0]
            rate = f" | {(len(self._step_times) - 1) / span:.0f} steps/s" if span > 0 else ""
        self.get_logger().info(
            f"episode {record['episode']} | env steps {record['env_steps']} | phase {record['phase']} | "
            f"return {record['return']:.2f} (mean of last {count}: {float(np.mean(self._recent_returns)):.2f}) | "
            f"{losses} | buffer {record['buffer_size']}{rate}")

    def _publish_phase(self, phase: str) -> None:
        if phase != self._published_phase:
            self._published_phase = phase
            self._phase_pub.publish(String(data=phase))
            self.get_logger().info(f"phase: {phase}")

    # ---- checkpoints ------------------------------------------------------------------------

    def _checkpoint_path(self) -> Path:
        return checkpoint_directory(self._param("checkpoint_dir"), self.get_fully_qualified_name()) / CHECKPOINT_FILE

    def _periodic_checkpoint(self, agent: WINFlowNetsAgent) -> None:
        """Write the periodic checkpoint and log it; a failed write is logged, training goes on."""
        try:
            path = self._save_checkpoint(agent)
        except (CheckpointError, OSError) as error:
            self.get_logger().error(f"periodic checkpoint not written: {error}")
            return
        self.get_logger().info(f"checkpoint {path} | {agent.episodes} episodes, {agent.env_steps} env steps")

    def _save_checkpoint(self, agent: WINFlowNetsAgent) -> Path:
        path = self._checkpoint_path()
        path.parent.mkdir(parents=True, exist_ok=True)
        agent.save(path)
        return path

    def _on_save(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        try:
            with self._agent_lock:
                path = self._save_checkpoint(self._agent)
                summary = self._agent_summary(self._agent)
        except (CheckpointError, OSError) as error:
            response.success, response.message = False, f"not saved: {error}"
            return response
        response.success, response.message = True, f"saved {path} ({summary})"
        self.get_logger().info(response.message)
        return response

    def _on_load(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        """Replace the agent by the checkpoint's (networks, optimisers, buffer, phase, counters, RNG).

        Under a new fault this is the paper's transfer protocol. The fixed fields must match this
        node's parameters; the runtime ones and `training` keep the node's current values. A bad
        file or a mismatch leaves the running agent untouched.
        """
        path = self._checkpoint_path()
        try:  # reading and checking the file needs no lock: the running agent goes on meanwhile
            loaded = self._fitting_checkpoint(path)
        except CheckpointError as error:
            response.success, response.message = False, f"not loaded, agent unchanged: {error}"
            self.get_logger().error(response.message)
            return response
        with self._agent_lock:
            self._agent = loaded
            self._agent_generation += 1
            if self._realtime:
                with self._actor_lock:
                    self._actor, self._staged_actor = loaded.make_actor(), loaded.make_actor()
                    self._staged_phase, self._staged_fresh = loaded.phase, False
            summary = self._agent_summary(loaded)
        self._discard_episode("loading a checkpoint")
        self._publish_phase(loaded.phase)
        response.success, response.message = True, f"loaded {path} ({summary})"
        self.get_logger().info(response.message)
        return response

    @staticmethod
    def _agent_summary(agent: WINFlowNetsAgent) -> str:
        return (f"phase {agent.phase}, {agent.episodes} episodes, {agent.env_steps} env steps, "
                f"buffer {agent.buffer_size}")

    # ---- diagnostics ------------------------------------------------------------------------

    def _publish_diagnostics(self) -> None:
        # list() copies a deque in one step; other threads append to these while this runs.
        latencies = np.array(list(self._latencies)) * 1e3
        reset_times = list(self._reset_times)
        problems = []
        if self._sim_lost or self._last_heard is None:
            problems.append("no state from the sim")
        if self._dropped_states:
            problems.append(f"{self._dropped_states} invalid states dropped (last: {self._last_drop_reason})")
        agent = self._agent
        status = DiagnosticStatus(
            level=DiagnosticStatus.WARN if problems else DiagnosticStatus.OK,
            name=f"{self.get_name()}: policy", hardware_id="winflownets",
            message="; ".join(problems) or f"{agent.phase}, {'training' if agent.training else 'acting only'}")
        values = {
            "mode": "realtime" if self._realtime else "lockstep",
            "variant": self._config.variant,
            "phase": agent.phase,
            "training": str(agent.training).lower(),
            "episodes": str(agent.episodes),
            "env_steps": str(agent.env_steps),
            "buffer_size": str(agent.buffer_size),
            "last_return": f"{self._recent_returns[-1]:.4f}" if self._recent_returns else "",
            "last_eval_return": "" if self._last_eval_return is None else f"{self._last_eval_return:.4f}",
            "dropped_states": str(self._dropped_states),
            "last_drop_reason": self._last_drop_reason,
            "discarded_episodes": str(self._discarded_episodes),
            "resent_commands": str(self._resent_commands),
            "sim_connected": str(not self._sim_lost and self._last_heard is not None).lower(),
            "training_backlog": str(self._training_queue.qsize()),
            "latency_p50_ms": f"{np.percentile(latencies, 50):.3f}" if latencies.size else "",
            "latency_p99_ms": f"{np.percentile(latencies, 99):.3f}" if latencies.size else "",
            "latency_samples": str(latencies.size),
            "reset_p50_ms": f"{np.percentile(reset_times, 50) * 1e3:.1f}" if reset_times else "",
            **{k: "" if v is None else f"{v:.6g}" for k, v in self._last_losses.items()},
        }
        status.values = [KeyValue(key=key, value=value) for key, value in values.items()]
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.get_clock().now().to_msg()
        self._diagnostics_pub.publish(array)

    def stop_training(self) -> None:
        """Let the realtime training thread finish its current episode and exit."""
        if self._trainer.is_alive():
            self._training_queue.put(None)
            self._trainer.join(timeout=30.0)


def _point(msg: PointStamped) -> np.ndarray:
    return np.array([msg.point.x, msg.point.y, msg.point.z])


def main(args: list[str] | None = None) -> None:
    spin_node(NODE_NAME, PolicyNode, before_destroy=lambda node, _executor: node.stop_training(), args=args)


if __name__ == "__main__":
    main()
