"""ROS 2 node `reacher_sim`: the Reacher-v5 arm of sim_bridge.physics on topics, services and parameters.

The node is a thin wrapper: parameters in, messages in and out, calls into ReacherPhysics. It is the
clock source of the graph (it publishes /clock from sim time and never uses sim time itself). In
lockstep mode each valid command is one control step; in realtime mode a timer steps at rate_hz
with the last command held, and a watchdog zeroes the torque when commands stop. See docs/nodes.md.
"""
from __future__ import annotations

import json
import math
import time

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point, PointStamped
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import SetBool, Trigger
from visualization_msgs.msg import Marker, MarkerArray

from sim_bridge.arm import JOINT_NAMES, link_points
from sim_bridge.faults import KNOBS
from sim_bridge.physics import ArmState, ReacherPhysics, validate_action
from sim_bridge.sim_parameters import PARAMETERS
from winflow_common import graph
from winflow_common.graph import qos
from winflow_common.node_main import InvalidParameterError, spin_node

NODE_NAME = graph.NODE["sim"].name
WORLD_FRAME = "world"
DIAGNOSTICS_PERIOD = 1.0  # s (wall)
DROP_WARNING_PERIOD = 2.0  # s (wall) between two warnings about dropped commands
ARENA_HALF_WIDTH = 0.3  # m, the arena's walls in reacher.xml (for the markers' outline)
# Marker namespaces and colours (reacher.xml's rgba): what an RViz or Foxglove user toggles.
MARKER_COLOURS = {"links": (0.0, 0.4, 0.6), "joints": (0.9, 0.4, 0.6), "fingertip": (0.0, 0.8, 0.6),
                  "target": (0.9, 0.2, 0.2), "arena": (0.9, 0.4, 0.6)}


def _stamp(sim_time: float) -> Time:
    nanoseconds = round(sim_time * 1e9)
    return Time(sec=nanoseconds // 1_000_000_000, nanosec=nanoseconds % 1_000_000_000)


class ReacherSimNode(Node):
    """Publishes the arm's state, steps it on commands (lockstep) or a timer (realtime), holds its faults."""

    def __init__(self) -> None:
        # The sim is the clock source: it must never wait for /clock itself.
        super().__init__(NODE_NAME, parameter_overrides=[Parameter("use_sim_time", value=False)])
        self._declare_parameters()
        self._physics = ReacherPhysics(seed=self._param("seed"))
        self._apply_fault_parameters(list(KNOBS))
        self._pending_seed: int | None = None
        self._paused = False
        self._action = np.zeros(self._physics.n_actuators)
        self._last_command_wall = -math.inf
        self._watchdog_engaged = False
        self._steps = 0
        self._resets = 0
        self._dropped = 0
        self._clamped = 0  # valid commands outside [-1, 1], applied clamped
        self._dropped_at_last_diagnostics = 0
        self._last_drop_reason = ""
        self._ignored_while_paused = 0
        self._published_since_heartbeat = False

        self._clock_pub = self.create_publisher(Clock, graph.CLOCK.name, qos(graph.CLOCK))
        self._joint_pub = self.create_publisher(JointState, graph.JOINT_STATES.name, qos(graph.JOINT_STATES))
        self._target_pub = self.create_publisher(PointStamped, graph.TARGET.name, qos(graph.TARGET))
        self._fingertip_pub = self.create_publisher(PointStamped, graph.FINGERTIP.name, qos(graph.FINGERTIP))
        self._diagnostics_pub = self.create_publisher(DiagnosticArray, graph.DIAGNOSTICS.name, qos(graph.DIAGNOSTICS))
        self._marker_pub = self.create_publisher(MarkerArray, graph.ARM_MARKERS.name,
                                                 qos(graph.ARM_MARKERS))
        self._last_messages = state_messages(self._physics.state())
        self.create_subscription(Float64MultiArray, graph.JOINT_COMMANDS.name, self._on_command, qos(graph.JOINT_COMMANDS))
        self.create_service(Trigger, "~/reset", self._on_reset)
        self.create_service(SetBool, "~/pause", self._on_pause)
        self.create_timer(DIAGNOSTICS_PERIOD, self._publish_diagnostics)
        self._step_timer = None
        self._heartbeat_timer = None
        self._marker_timer = None
        self._configure_timers()

        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        self._publish(*self._last_messages)
        self.get_logger().info(
            f"{self._param('mode')} mode, seed {self._param('seed')}; "
            f"commands on {self.resolve_topic_name('joint_commands')}"
        )

    # ---- parameters -------------------------------------------------------------------------

    def _declare_parameters(self) -> None:
        for parameter in PARAMETERS.values():
            parameter.declare(self)
        # Start-up values (parameter file, command line) pass the same checks as runtime sets.
        checked = self._validate_parameters(self.get_parameters([p.name for p in PARAMETERS.values() if p.check]))
        if not checked.successful:
            raise InvalidParameterError(checked.reason)

    def _param(self, name: str):
        return self.get_parameter(name).value

    def _validate_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        """On-set: refuse anything the physics or the node cannot take, with the reason; nothing changes then."""
        for parameter in parameters:
            try:
                if parameter.name == "use_sim_time" and parameter.value:
                    raise ValueError("reacher_sim is the clock source (/clock); use_sim_time must stay false")
                declared = PARAMETERS.get(parameter.name)
                if declared is not None and declared.check is not None:
                    declared.check(parameter.value)
            except ValueError as error:  # FaultError is a ValueError
                return SetParametersResult(successful=False, reason=str(error))
        return SetParametersResult(successful=True)

    def _apply_parameters(self, parameters: list[Parameter]) -> None:
        """Post-set: the values are validated and stored; hand them to the physics and the timers."""
        names = {parameter.name for parameter in parameters}
        self._apply_fault_parameters([name for name in KNOBS if name in names])
        if "seed" in names:
            self._pending_seed = self._param("seed")
        if any(PARAMETERS[name].retimes for name in names if name in PARAMETERS):
            self._configure_timers()

    def _apply_fault_parameters(self, names: list[str]) -> None:
        for name in names:
            self._physics.set_knob(name, list(self._param(name)))

    def _configure_timers(self) -> None:
        for timer in (self._step_timer, self._heartbeat_timer, self._marker_timer):
            if timer is not None:
                self.destroy_timer(timer)
        self._step_timer = self._marker_timer = None
        if self._param("mode") == "realtime":
            self._step_timer = self.create_timer(1.0 / self._param("rate_hz"), self._on_tick)
        self._heartbeat_timer = self.create_timer(self._param("republish_period"), self._on_heartbeat)
        if self._param("marker_rate_hz") > 0:
            self._marker_timer = self.create_timer(1.0 / self._param("marker_rate_hz"), self._publish_markers)

    # ---- stepping ---------------------------------------------------------------------------

    def _on_command(self, msg: Float64MultiArray) -> None:
        try:
            action = validate_action(msg.data, self._physics.n_actuators)
        except ValueError as error:
            self._dropped += 1
            self._last_drop_reason = str(error)
            self.get_logger().warning(
                f"dropped joint command ({error}); {self._dropped} dropped so far",
                throttle_duration_sec=DROP_WARNING_PERIOD)
            return
        if self._physics.exceeds_torque_limit(action):
            self._clamped += 1
            self.get_logger().warning(
                f"joint command {action.tolist()} clamped to the torque limit [-1, 1]; {self._clamped} clamped so far",
                throttle_duration_sec=DROP_WARNING_PERIOD)
        if self._param("mode") == "realtime":
            self._action = action
            self._last_command_wall = time.monotonic()
        elif self._paused:
            self._ignored_while_paused += 1
        else:
            self._step(action)

    def _on_tick(self) -> None:
        """Realtime mode: one control step with the held command, or zero torque if commands stopped."""
        if self._paused:
            return
        stale = time.monotonic() - self._last_command_wall > self._param("command_timeout")
        if stale != self._watchdog_engaged:
            self._watchdog_engaged = stale
            if stale:  # (rclpy refuses two severities from one call site)
                self.get_logger().warning("watchdog: no command within command_timeout, zero torque")
            else:
                self.get_logger().info("watchdog: commands back, torque applied again")
        self._step(np.zeros_like(self._action) if stale else self._action)

    def _step(self, action: np.ndarray) -> None:
        state = self._physics.step(action)
        self._steps += 1
        self._publish_state(state)

    def _on_heartbeat(self) -> None:
        if not self._published_since_heartbeat:
            self._publish(*self._last_messages)
        self._published_since_heartbeat = False

    # ---- publishing -------------------------------------------------------------------------

    def _publish_state(self, state: ArmState) -> None:
        self._last_messages = state_messages(state)
        self._publish(*self._last_messages)

    def _publish(self, clock: Clock, joints: JointState, target: PointStamped, fingertip: PointStamped) -> None:
        self._clock_pub.publish(clock)  # first: a node on sim time sees the time before the state stamped with it
        self._joint_pub.publish(joints)
        self._target_pub.publish(target)
        self._fingertip_pub.publish(fingertip)
        self._published_since_heartbeat = True

    def _publish_markers(self) -> None:
        """The arm of the last published state as markers, stamped with its sim time (a wall-clock timer:
        a few per second whatever the sim's speed, so a bag stays small and a viewer smooth enough)."""
        _, joints, target, _ = self._last_messages
        self._marker_pub.publish(arm_markers(joints, target.point))

    def _publish_diagnostics(self) -> None:
        new_drops = self._dropped - self._dropped_at_last_diagnostics
        self._dropped_at_last_diagnostics = self._dropped
        knob_values = self._physics.knob_values()
        fault_active = any(value != list(KNOBS[name].neutral) for name, value in knob_values.items())
        mode = self._param("mode")
        problems = []
        if new_drops:
            problems.append(f"{new_drops} invalid commands dropped ({self._last_drop_reason})")
        if self._watchdog_engaged:
            problems.append("watchdog: no commands, zero torque")
        status = DiagnosticStatus(
            level=DiagnosticStatus.WARN if problems else DiagnosticStatus.OK,
            name=f"{self.get_name()}: simulation",
            hardware_id="mujoco_reacher_v5",
            message="; ".join(problems) or f"{mode}{', paused' if self._paused else ''}",
        )
        values = {
            "mode": mode,
            "paused": str(self._paused).lower(),
            "sim_time": f"{self._physics.state().time:.6f}",
            "steps": str(self._steps),
            "resets": str(self._resets),
            "dropped_commands": str(self._dropped),
            "last_drop_reason": self._last_drop_reason,
            "clamped_commands": str(self._clamped),
            "ignored_while_paused": str(self._ignored_while_paused),
            "watchdog_engaged": str(self._watchdog_engaged).lower(),
            "fault_active": str(fault_active).lower(),
            **{name: json.dumps(value) for name, value in knob_values.items()},
        }
        status.values = [KeyValue(key=key, value=value) for key, value in values.items()]
        array = DiagnosticArray(status=[status])
        array.header.stamp = self._last_messages[0].clock
        self._diagnostics_pub.publish(array)

    # ---- services ---------------------------------------------------------------------------

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        """New target and arm pose (one control step of sim time); publishes and returns the new state."""
        state = self._physics.reset(seed=self._pending_seed)
        self._pending_seed = None
        self._resets += 1
        self._publish_state(state)
        response.success = True
        response.message = json.dumps({
            "sim_time": state.time,
            "stamp": {"sec": self._last_messages[0].clock.sec, "nanosec": self._last_messages[0].clock.nanosec},
            "qpos": state.qpos.tolist(),
            "qvel": state.qvel.tolist(),
            "joint_torque": state.joint_torque.tolist(),
            "target": state.target.tolist(),
            "fingertip": state.fingertip.tolist(),
        })
        return response

    def _on_pause(self, request: SetBool.Request, response: SetBool.Response) -> SetBool.Response:
        was_paused, self._paused = self._paused, bool(request.data)
        if was_paused and not self._paused:
            self._publish(*self._last_messages)  # a lockstep peer waiting for a state can go on at once
        response.success = True
        response.message = "paused" if self._paused else "running"
        return response


def state_messages(state: ArmState) -> tuple[Clock, JointState, PointStamped, PointStamped]:
    """The messages of one state: /clock first, then joint_states, target, fingertip, one stamp."""
    stamp = _stamp(state.time)
    joints = JointState()
    joints.header.stamp = stamp
    joints.name = list(JOINT_NAMES)
    joints.position = state.qpos.tolist()
    joints.velocity = state.qvel.tolist()
    joints.effort = state.joint_torque.tolist()
    target = _point(stamp, state.target)
    fingertip = _point(stamp, state.fingertip)
    return Clock(clock=stamp), joints, target, fingertip


def _point(stamp: Time, position: np.ndarray) -> PointStamped:
    point = PointStamped()
    point.header.stamp = stamp
    point.header.frame_id = WORLD_FRAME
    point.point.x, point.point.y, point.point.z = (float(v) for v in position)
    return point


def arm_markers(joints: JointState, target: Point) -> MarkerArray:
    """Links, joints, fingertip, target and arena of one state in the world frame, at the state's stamp.

    The pose is the forward kinematics of the joint angles (arm.link_points), what a URDF and
    robot_state_publisher would show from joint_states; the fingertip topic is MuJoCo's body position,
    computed one physics substep (0.01 s) before the step's end, as Reacher-v5's reward sees it.
    """
    base, elbow, tip = link_points(joints.position)
    wall = ARENA_HALF_WIDTH
    shapes = {  # namespace: (type, diameter or line width, points)
        "links": (Marker.LINE_STRIP, 0.02, [base, elbow, tip]),
        "joints": (Marker.SPHERE_LIST, 0.03, [base, elbow]),
        "fingertip": (Marker.SPHERE_LIST, 0.02, [tip]),
        "target": (Marker.SPHERE_LIST, 0.02, [(target.x, target.y, target.z)]),
        "arena": (Marker.LINE_STRIP, 0.01, [(-wall, -wall, 0.01), (wall, -wall, 0.01), (wall, wall, 0.01),
                                           (-wall, wall, 0.01), (-wall, -wall, 0.01)]),
    }
    markers = []
    for namespace, (marker_type, size, points) in shapes.items():
        marker = Marker(ns=namespace, id=0, type=marker_type, action=Marker.ADD)
        marker.header.stamp = joints.header.stamp
        marker.header.frame_id = WORLD_FRAME
        marker.pose.orientation.w = 1.0
        marker.scale.x = marker.scale.y = marker.scale.z = size
        marker.color.r, marker.color.g, marker.color.b = MARKER_COLOURS[namespace]
        marker.color.a = 1.0
        marker.points = [Point(x=float(x), y=float(y), z=float(z)) for x, y, z in points]
        markers.append(marker)
    return MarkerArray(markers=markers)


def main(args: list[str] | None = None) -> None:
    spin_node(NODE_NAME, ReacherSimNode, args=args)


if __name__ == "__main__":
    main()
