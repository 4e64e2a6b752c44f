"""ROS 2 node `fault_injector`: breaks the simulated arm at runtime through the sim node's parameters.

`ros2 param set /fault_injector fault actuator_damage` switches a fault. The on-set callback
validates (sim_bridge.faults, the same checks as the sim), the post-set callback sends the fault's
sim parameters (actuator_scale, joint_range.*) to the sim in one atomic SetParametersAtomically
request, and only when the sim confirms is the switch published on fault_events (transient local,
so a late recorder still gets the current fault). A restarted injector whose start-up fault is `none`
first reads the sim's fault parameters and adopts the fault the arm already has (`adopt_sim_fault`),
so a crash of the injector does not repair the arm. See docs/nodes.md.
"""
from __future__ import annotations

import time
from collections.abc import Sequence

from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor, SetParametersResult
from rcl_interfaces.srv import GetParameters, SetParametersAtomically
from rclpy.node import Node
from rclpy.parameter import Parameter, parameter_value_to_python
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.task import Future
from rosgraph_msgs.msg import Clock
from std_msgs.msg import String

from sim_bridge.arm import CONTROL_PERIOD, N_ACTUATORS
from sim_bridge.faults import EFFECTS, FAULT_NAMES, FAULT_PARAMETERS, KNOBS, FaultError, FaultSpec
from winflow_common import graph
from winflow_common.graph import FaultEventRecord, qos
from winflow_common.node_main import spin_node
from winflow_ros.control.fault_schedule import ENTRY_FORMAT, FaultSchedule, ScheduledSwitch, parse_schedule

NODE_NAME = graph.NODE["fault_injector"].name
SYNC_PERIOD = 0.5  # s (wall): how often a fault the sim has not confirmed yet is retried
APPLY_TIMEOUT = 5.0  # s (wall): a request the sim has not answered by then is abandoned and retried
WAITING_WARNING_PERIOD = 30.0  # s (wall): a sim absent this long is worth a warning (it may still be starting)


def _schedule_switches(schedule: Sequence[str]) -> tuple[ScheduledSwitch, ...]:
    """The `schedule` parameter's switches; `step=n` entries count control periods of the sim."""
    return parse_schedule(list(schedule), CONTROL_PERIOD)


def _same_switch(spec: FaultSpec, other: FaultSpec | None) -> bool:
    """Equal as the arm sees them: a setting of an inactive fault does not make another switch."""
    return other is not None and (spec.name, spec.settings()) == (other.name, other.settings())


class FaultInjectorNode(Node):
    """Holds the wanted fault as parameters and keeps the sim node's fault parameters in step with it."""

    def __init__(self) -> None:
        super().__init__(NODE_NAME)
        self._declare_parameters()
        sim_node = self.get_parameter("sim_node").value
        self._desired = self._fault_spec({})
        self._applied: FaultSpec | None = None  # what the sim last confirmed
        self._refused: FaultSpec | None = None  # what the sim last refused (not retried until set again)
        self._desired_source = "startup"  # what asked for the wanted fault: a parameter set or a schedule entry
        self._switch_source = "parameter"
        self._in_flight: tuple[FaultSpec, str, float, Future] | None = None
        self._waiting_since: float | None = None  # when _sync last found the sim absent (None: it is there)
        self._sim_time: float | None = None
        self._schedule = FaultSchedule(_schedule_switches(self.get_parameter("schedule").value))
        # Nothing asked for at start-up: the arm's own fault (a restart after a crash) is kept, not repaired.
        self._adopt_pending = bool(self.get_parameter("adopt_sim_fault").value) and self._desired.name == "none"
        self._adopt_request: tuple[float, Future] | None = None

        self._events_pub = self.create_publisher(String, graph.FAULT_EVENTS.name, qos(graph.FAULT_EVENTS))
        self._client = self.create_client(SetParametersAtomically, f"{sim_node}/set_parameters_atomically")
        self._knob_client = self.create_client(GetParameters, f"{sim_node}/get_parameters")
        self._clock_subscription = self.create_subscription(
            Clock, graph.CLOCK.name, self._on_clock, QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT))
        self._clock_publishers: set[bytes] | None = None  # /clock publishers seen on the graph (a new one: a new sim)
        self.create_timer(SYNC_PERIOD, self._sync)
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        self.get_logger().info(f"fault {self._desired.name!r}; sim parameters via {self._client.srv_name}")

    # ---- parameters -------------------------------------------------------------------------

    def _declare_parameters(self) -> None:
        def descriptor(description: str, constraints: str = "", **fields) -> ParameterDescriptor:
            return ParameterDescriptor(description=description, additional_constraints=constraints, **fields)

        defaults = FaultSpec().parameter_values()
        self.declare_parameter("fault", defaults["fault"], descriptor(
            "the fault the arm should have", " | ".join(FAULT_NAMES)))
        for effect in EFFECTS.values():  # one parameter per setting of each effect in the fault catalogue
            for setting in effect.settings:
                ranges = {"floating_point_range": [FloatingPointRange(from_value=0.0, to_value=1.0)]
                          } if setting.unit_interval else {}
                name = effect.parameter(setting)
                self.declare_parameter(name, defaults[name], descriptor(setting.description, setting.constraints, **ranges))
        self.declare_parameter("sim_node", "reacher_sim", descriptor(
            "name of the sim node whose parameters carry the fault (relative names follow the namespace)",
            read_only=True))
        self.declare_parameter("adopt_sim_fault", True, descriptor(
            "with fault none at start-up, first take over the fault the sim already has (a restarted injector "
            "keeps the arm as it is); false: apply the start-up parameters whatever the sim has", read_only=True))
        declared = self.declare_parameter("schedule", Parameter.Type.STRING_ARRAY, descriptor(
            "timed fault switches for experiments; each fires once when sim time reaches it", ENTRY_FORMAT))
        if declared.type_ == Parameter.Type.NOT_SET:  # an empty default would be typed as a byte array
            self.set_parameters([Parameter("schedule", Parameter.Type.STRING_ARRAY, [])])
        checked = self._validate_parameters(self.get_parameters([*FAULT_PARAMETERS, "schedule"]))
        if not checked.successful:
            raise FaultError(checked.reason)

    def _fault_spec(self, updates: dict[str, object]) -> FaultSpec:
        """The FaultSpec of the current parameters with `updates` (name -> value) laid over them."""
        return FaultSpec.from_parameters(
            {name: updates[name] if name in updates else self.get_parameter(name).value for name in FAULT_PARAMETERS})

    def _validate_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        """On-set: the fault with these values must be valid, and so must a new schedule; else nothing changes."""
        updates = {parameter.name: parameter.value for parameter in parameters}
        try:
            if "schedule" in updates:
                _schedule_switches(updates["schedule"])
            self._fault_spec(updates).validate(N_ACTUATORS)
        except FaultError as error:
            return SetParametersResult(successful=False, reason=str(error))
        return SetParametersResult(successful=True)

    def _apply_parameters(self, parameters: list[Parameter]) -> None:
        """Post-set: a new schedule replaces the old one; a fault change is sent to the sim (never waited for)."""
        names = {parameter.name for parameter in parameters}
        if "schedule" in names:
            # Due switches fire on the next /clock (the sim re-publishes it even when idle).
            self._schedule = FaultSchedule(_schedule_switches(self.get_parameter("schedule").value))
        if names & FAULT_PARAMETERS.keys():
            self._adopt_pending = False  # a fault asked for now wins over the one the sim had
            self._desired = self._fault_spec({})
            self._desired_source = self._switch_source
            self._refused = None  # setting it again is asking again
            if "fault" in names:
                self._applied = None  # setting `fault`, even to its value, re-applies it (e.g. after a sim restart)
            self._sync()

    # ---- schedule ---------------------------------------------------------------------------

    def _on_clock(self, msg: Clock) -> None:
        self._sim_time = msg.clock.sec + msg.clock.nanosec * 1e-9
        self._check_schedule()

    def _sim_restarted(self) -> None:
        """A sim that comes back starts healthy: the wanted fault is applied (and published) again."""
        if self._applied is not None:
            self.get_logger().info(f"the sim restarted: applying fault {self._desired.name!r} again")
        self._applied = None

    def _check_schedule(self) -> None:
        if self._adopt_pending:
            return  # the sim's own fault decides first whether past entries still apply
        switch = None if self._sim_time is None else self._schedule.due(self._sim_time)
        if switch is None:
            return
        self.get_logger().info(f"schedule {switch.entry!r} at sim time {self._sim_time:.3f} s")
        self._switch_source = f"schedule {switch.entry}"
        result = self.set_parameters([Parameter("fault", value=switch.fault)])[0]
        self._switch_source = "parameter"
        if not result.successful:
            self.get_logger().error(f"schedule {switch.entry!r} refused: {result.reason}")

    # ---- keeping the sim in step ------------------------------------------------------------

    def _sync(self) -> None:
        """Send the wanted fault to the sim unless it has it, refused it, or a request is on its way."""
        if self._in_flight is not None:
            spec, _, sent, future = self._in_flight
            if time.monotonic() - sent < APPLY_TIMEOUT:
                return
            self._client.remove_pending_request(future)
            self._in_flight = None
            self.get_logger().error(f"{self._client.srv_name} did not answer within {APPLY_TIMEOUT} s; "
                                    f"fault {spec.name!r} not applied, retrying")
        if not self._client.service_is_ready():
            self._sim_time = None  # a sim that comes back starts its clock anew: wait for its /clock
            self._sim_restarted()
        publishers = {bytes(info.endpoint_gid) for info in
                      self.get_publishers_info_by_topic(self._clock_subscription.topic_name)}
        if self._clock_publishers and publishers - self._clock_publishers:
            self._sim_time = None  # a killed sim's entry can linger on the graph while its successor is there
            self._sim_restarted()
        self._clock_publishers = publishers
        if any(_same_switch(self._desired, spec) for spec in (self._applied, self._refused)):
            return
        if self._sim_time is None:
            # Not a failure: the sim is starting (or restarting). The fault is applied, with its sim time,
            # once its parameter service and /clock are there.
            now = time.monotonic()
            if self._waiting_since is None:
                self._waiting_since = now
                self.get_logger().info(f"waiting for the sim ({self._client.srv_name} and /clock) "
                                       f"to apply fault {self._desired.name!r}")
            elif now - self._waiting_since >= WAITING_WARNING_PERIOD:
                self.get_logger().warning(
                    f"still no sim after {now - self._waiting_since:.0f} s: fault {self._desired.name!r} not applied "
                    "yet, nothing published", throttle_duration_sec=WAITING_WARNING_PERIOD)
            return
        if self._waiting_since is not None:
            self._waiting_since = None
            self.get_logger().info(f"sim found at sim time {self._sim_time:.3f} s")
        if self._adopt_pending:
            self._read_sim_fault()
            return
        request = SetParametersAtomically.Request(parameters=[
            Parameter(name, Parameter.Type.DOUBLE_ARRAY, value).to_parameter_msg()
            for name, value in self._desired.knob_values().items()
        ])
        future = self._client.call_async(request)
        self._in_flight = (self._desired, self._desired_source, time.monotonic(), future)
        future.add_done_callback(self._on_sim_answer)

    # ---- adopting the sim's fault at start-up ---------------------------------------------------

    def _read_sim_fault(self) -> None:
        """Ask the sim for its knob parameters once (again after a timeout); the answer decides the start-up fault."""
        if self._adopt_request is not None:
            sent, future = self._adopt_request
            if time.monotonic() - sent < APPLY_TIMEOUT:
                return
            self._knob_client.remove_pending_request(future)
            self.get_logger().error(f"{self._knob_client.srv_name} did not answer within {APPLY_TIMEOUT} s; retrying")
        if not self._knob_client.service_is_ready():
            return
        future = self._knob_client.call_async(GetParameters.Request(names=list(KNOBS)))
        self._adopt_request = (time.monotonic(), future)
        future.add_done_callback(self._on_sim_fault)

    def _on_sim_fault(self, future: Future) -> None:
        if self._adopt_request is None or self._adopt_request[1] is not future or not self._adopt_pending:
            return  # abandoned after a timeout, or a fault was set meanwhile
        self._adopt_request = None
        self._adopt_pending = False
        values = future.result().values
        try:
            if len(values) != len(KNOBS):
                raise FaultError(f"the sim declares {len(values)} of the {len(KNOBS)} fault parameters")
            spec = FaultSpec.from_knob_values(
                {name: parameter_value_to_python(value) for name, value in zip(KNOBS, values)}, self._desired)
        except FaultError as error:
            self.get_logger().warning(f"the sim's arm shows no fault of the catalogue ({error}); "
                                      f"applying the start-up fault {self._desired.name!r}")
            self._sync()
            return
        if spec.name == "none":
            self._sync()
            return
        passed = self._schedule.due(self._sim_time) if self._sim_time is not None else None
        if passed is not None and passed.fault != spec.name:
            self.get_logger().warning(f"schedule {passed.entry!r} is past; the sim's fault {spec.name!r} is kept")
        self.get_logger().info(f"the sim already has fault {spec.name!r} ({spec.settings()}): adopting it")
        self._switch_source = "sim"
        result = self.set_parameters_atomically([  # one switch, not one per setting
            Parameter(name, value=value) for name, value in spec.parameter_values().items()])
        self._switch_source = "parameter"
        if not result.successful:
            self.get_logger().error(f"adopting the sim's fault {spec.name!r} refused: {result.reason}")
            self._sync()

    def _on_sim_answer(self, future: Future) -> None:
        if self._in_flight is None or self._in_flight[3] is not future:
            return  # abandoned after a timeout
        spec, source, _, _ = self._in_flight
        self._in_flight = None
        result = future.result().result
        if result.successful:
            self._applied = spec
            self._publish_event(spec, source)
        else:
            self._refused = spec
            self.get_logger().error(f"sim refused fault {spec.name!r}: {result.reason}; nothing published")
        self._sync()  # the wanted fault may have changed while this one was on its way

    def _publish_event(self, spec: FaultSpec, source: str) -> None:
        sim_time = self._sim_time
        # sim_step: the sim's clock in control periods (resets advance it too), what `step=n` schedule
        # entries count; not the policy's env steps, which reports use as the fault step.
        event = FaultEventRecord(fault=spec.name, settings=spec.settings(), sim_time=sim_time,
                                 sim_step=round(sim_time / CONTROL_PERIOD), source=source,
                                 sim_parameters=spec.knob_values())
        self._events_pub.publish(String(data=event.to_json()))
        self.get_logger().info(f"fault {spec.name!r} applied at sim time {sim_time:.3f} s")


def main(args: list[str] | None = None) -> None:
    spin_node(NODE_NAME, FaultInjectorNode, startup_errors=(FaultError,), args=args)


if __name__ == "__main__":
    main()
