"""The ROS graph's shape in one place: the node line-up, topic names and QoS, and the JSON records.

Every node, the main job, the launch file, the recorder, the analysis and the tests take names from
here. The JSON records (`learning/episode`, `fault_events`, `learning/adaptation`) are dataclasses with one JSON round
trip, so what the policy and the fault injector write is what the analysis and the main job read.
Importing this module needs no ROS; qos() and call_service() import rclpy when called.
"""
from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

# ---- nodes -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class NodeSpec:
    """One node of the system: how ros2 run / launch and the main job start it."""

    key: str  # the main job's name for it (logs/<key>.log)
    name: str  # ROS node name
    executable: str  # console script (ros2 run winflow_ros <executable>)
    module: str  # python -m <module>
    params_file: str  # in config/ (share/winflow_ros/config when installed)


# Start order: the recorder first, so it hears every other node's first messages.
NODES: tuple[NodeSpec, ...] = (
    NodeSpec("recorder", "recorder", "recorder", "winflow_ros.nodes.recorder_node", "recorder.yaml"),
    NodeSpec("sim", "reacher_sim", "sim_node", "sim_bridge.sim_node", "sim.yaml"),
    NodeSpec("fault_injector", "fault_injector", "fault_injector", "winflow_ros.nodes.fault_injector_node",
             "fault_injector.yaml"),
    NodeSpec("policy", "winflow_policy", "policy_node", "winflow_ros.nodes.policy_node", "policy.yaml"),
)
NODE = {spec.key: spec for spec in NODES}

# ---- topics ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Topic:
    name: str  # relative names follow the node's namespace
    type_name: str  # as in bags: package/msg/Type
    latched: bool = False  # transient local: a late subscriber gets the last messages
    depth: int = 10


JOINT_STATES = Topic("joint_states", "sensor_msgs/msg/JointState")
TARGET = Topic("target", "geometry_msgs/msg/PointStamped")
FINGERTIP = Topic("fingertip", "geometry_msgs/msg/PointStamped")
CLOCK = Topic("/clock", "rosgraph_msgs/msg/Clock")
JOINT_COMMANDS = Topic("joint_commands", "std_msgs/msg/Float64MultiArray")
FAULT_EVENTS = Topic("fault_events", "std_msgs/msg/String", latched=True)
EPISODES = Topic("learning/episode", "std_msgs/msg/String")
EPISODE_RETURNS = Topic("learning/episode_return", "std_msgs/msg/Float64")
PHASE = Topic("learning/phase", "std_msgs/msg/String", latched=True, depth=1)
# The policy's fault detections (AdaptationRecord); latched, so a late recorder still gets the last ones.
ADAPTATION = Topic("learning/adaptation", "std_msgs/msg/String", latched=True, depth=100)
DIAGNOSTICS = Topic("diagnostics", "diagnostic_msgs/msg/DiagnosticArray")
# The arm as RViz / Foxglove markers (links, joints, fingertip, target; frame world), a few per wall second.
ARM_MARKERS = Topic("arm_markers", "visualization_msgs/msg/MarkerArray")
TOPICS: tuple[Topic, ...] = (JOINT_STATES, TARGET, FINGERTIP, CLOCK, JOINT_COMMANDS, FAULT_EVENTS, EPISODES,
                             EPISODE_RETURNS, PHASE, ADAPTATION, DIAGNOSTICS, ARM_MARKERS)


def qos(topic: Topic) -> Any:
    """The rclpy QoSProfile of a topic (reliable; transient local when latched)."""
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(depth=topic.depth, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if topic.latched else DurabilityPolicy.VOLATILE)


# ---- records ---------------------------------------------------------------------------------


class RecordError(ValueError):
    """A JSON record that is not one (the message says what is wrong)."""


def _object(text: str) -> dict[str, Any]:
    try:
        value = json.loads(text)
    except (json.JSONDecodeError, TypeError) as error:
        raise RecordError(f"not JSON: {error}") from None
    if not isinstance(value, dict):
        raise RecordError(f"not a JSON object: {text[:80]!r}")
    return value


def _finite(value: object) -> float | None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        return None
    return float(value)


def _finite_or_nan(value: object) -> float:
    number = _finite(value)
    return math.nan if number is None else number


def _int(value: object, default: int | None = None) -> int | None:
    return value if isinstance(value, int) and not isinstance(value, bool) else default


@dataclass(frozen=True)
class EpisodeRecord:
    """One finished episode of the policy, on learning/episode (docs/architecture.md, "Messages")."""

    episode: int  # training episodes the agent has completed
    env_steps: int  # the agent's env steps after the episode
    episode_return: float  # dense Reacher-v5 return ("return" in JSON)
    phase: str  # the phase the episode was collected in
    evaluation: bool = False  # greedy, neither stored nor trained on
    training: bool = True  # false: act-only (training was off when it began)
    losses: dict[str, float | None] = field(default_factory=dict)
    buffer_size: int | None = None
    sim_time: float | None = None
    wall_time: float = field(default_factory=time.time)
    pretrain_env_steps: int | None = None  # cflownets: only while or right after pretraining
    evaluation_round: int | None = None  # an evaluation episode's round (1, 2, ...) and index in it: the
    evaluation_index: int | None = None  # round's episode i runs on the fixed target of reset seed eval_seed + i

    def to_json(self) -> str:
        values = asdict(self)
        values["return"] = values.pop("episode_return")
        for optional in ("pretrain_env_steps", "evaluation_round", "evaluation_index"):
            if values[optional] is None:
                del values[optional]
        return json.dumps(values)

    @classmethod
    def from_json(cls, text: str) -> EpisodeRecord:
        """RecordError if env_steps or return is missing or not finite; other fields are optional (older bags)."""
        values = _object(text)
        steps, episode_return = _finite(values.get("env_steps")), _finite(values.get("return"))
        if steps is None or episode_return is None:
            raise RecordError("an episode record needs finite env_steps and return")
        losses = values.get("losses") if isinstance(values.get("losses"), dict) else {}
        wall_time = _finite(values.get("wall_time"))
        return cls(
            episode=_int(values.get("episode"), -1), env_steps=int(steps), episode_return=episode_return,
            phase=str(values.get("phase", "unknown")), evaluation=values.get("evaluation") is True,
            training=values.get("training") is not False,
            losses={key: _finite(value) for key, value in losses.items()},
            buffer_size=_int(values.get("buffer_size")),
            sim_time=_finite(values.get("sim_time")),
            wall_time=wall_time if wall_time is not None else math.nan,
            pretrain_env_steps=_int(values.get("pretrain_env_steps")),
            evaluation_round=_int(values.get("evaluation_round")),
            evaluation_index=_int(values.get("evaluation_index")),
        )


@dataclass(frozen=True)
class FaultEventRecord:
    """One fault switch the sim confirmed, on fault_events."""

    fault: str
    settings: dict[str, Any]  # the active fault's settings, under the injector's parameter names
    sim_time: float | None
    sim_step: int | None = None  # the sim clock in control periods (what step=n schedule entries count)
    wall_time: float = field(default_factory=time.time)
    source: str = "parameter"  # a parameter set or "schedule <entry>"
    sim_parameters: dict[str, list[float]] = field(default_factory=dict)  # the knob values sent to the sim

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_json(cls, text: str) -> FaultEventRecord:
        """RecordError if fault is missing; other fields are optional (older bags)."""
        values = _object(text)
        if not isinstance(values.get("fault"), str):
            raise RecordError("a fault event needs a fault name")
        wall_time = _finite(values.get("wall_time"))
        return cls(
            fault=values["fault"], settings=values.get("settings") if isinstance(values.get("settings"), dict) else {},
            sim_time=_finite(values.get("sim_time")),
            sim_step=_int(values.get("sim_step")),
            wall_time=wall_time if wall_time is not None else math.nan,
            source=str(values.get("source", "parameter")),
            sim_parameters=values.get("sim_parameters") if isinstance(values.get("sim_parameters"), Mapping) else {},
        )


@dataclass(frozen=True)
class AdaptationRecord:
    """One change of the arm the policy's fault monitor detected, on learning/adaptation.

    kind "change": G's error on fresh episodes rose (a fault); "revert": the error of G's copy from
    before the last change fell back (a repair). env_step is the agent's env steps at the detection,
    change_step Page's estimate of where the change began; reacting_until the env step the reaction
    ends at (env_step when the reaction is off); changed_share the share of the arm's transitions since the
    change that no longer do what G knew of the arm (nan: not measured, as in records written before it);
    flow_reset what of F the reaction re-initialised ("none", "last": its output layer, "all"); authority the
    actuators' fitted effect on the arm since the change against the arm's before the first change (1: as
    before, 0.25: a quarter of the torque; nan: not measured, as at a revert), which sets F's horizon.
    """

    kind: str
    env_step: int
    change_step: int
    signal: float  # the watched signal (the policy's detector_signal) of the episode that passed the threshold
    baseline: float  # the detector's baseline level of its signal before the change
    statistic: float  # the CUSUM statistic, in spreads
    reacting_until: int
    changed_share: float = math.nan
    flow_reset: str = "none"
    authority: float = math.nan
    sim_time: float | None = None
    wall_time: float = field(default_factory=time.time)

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_json(cls, text: str) -> AdaptationRecord:
        """RecordError if kind or env_step is missing; other fields are optional."""
        values = _object(text)
        steps = _int(values.get("env_step"))
        if not isinstance(values.get("kind"), str) or steps is None:
            raise RecordError("an adaptation record needs a kind and an integer env_step")
        return cls(
            kind=values["kind"], env_step=steps, change_step=_int(values.get("change_step"), steps),
            signal=_finite_or_nan(values.get("signal")), baseline=_finite_or_nan(values.get("baseline")),
            statistic=_finite_or_nan(values.get("statistic")),
            reacting_until=_int(values.get("reacting_until"), steps),
            changed_share=_finite_or_nan(values.get("changed_share")),
            flow_reset=values["flow_reset"] if isinstance(values.get("flow_reset"), str) else "none",
            authority=_finite_or_nan(values.get("authority")),
            sim_time=_finite(values.get("sim_time")),
            wall_time=_finite_or_nan(values.get("wall_time")),
        )


# ---- service calls from a probe node ---------------------------------------------------------


class ServiceError(RuntimeError):
    """A service that is not there or did not answer in time."""


def call_service(client: Any, request: Any, spin: Callable[[float], None], timeout: float = 10.0,
                 resend_every: float | None = None) -> Any:
    """Call a service from a node that spins itself (the main job, tests, benches) and return the answer.

    `spin(seconds)` handles the node's callbacks for up to that long. ServiceError when the service
    does not appear or answer within `timeout` s each (the request is then withdrawn).
    `resend_every` (s), for idempotent requests only: withdraw an unanswered request and send it again.
    A service can be on the graph before its server's reply writer has matched this client's reader;
    Fast DDS then drops the reply, and the request would wait for nothing until the timeout.
    """
    deadline = time.monotonic() + timeout
    while not client.service_is_ready():
        if time.monotonic() > deadline:
            raise ServiceError(f"{client.srv_name} is not available")
        spin(0.1)
    deadline = time.monotonic() + timeout
    while True:
        future = client.call_async(request)
        sent = time.monotonic()
        resend_at = deadline if resend_every is None else min(deadline, sent + resend_every)
        while not future.done() and time.monotonic() < resend_at:
            spin(0.1)
        if future.result() is not None:
            return future.result()
        client.remove_pending_request(future)
        if time.monotonic() >= deadline:
            raise ServiceError(f"{client.srv_name} did not answer within {timeout:.0f} s")
