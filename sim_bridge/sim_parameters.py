"""The sim node's parameters as one table: name, default, description, range and check of each.

The node declares every entry (its own settings, then one per fault knob of sim_bridge.faults.KNOBS),
checks a value with the entry's check at start-up and on every set, and re-makes its timers when an
entry marked `retimes` changes. config/sim.yaml and docs/nodes.md list the same parameters.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.node import Node
from rclpy.parameter import Parameter

from sim_bridge.faults import KNOBS

MODES = ("lockstep", "realtime")


@dataclass(frozen=True)
class SimParameter:
    """One parameter of reacher_sim: its declaration (default, descriptor) and what a new value must pass."""

    name: str
    default: object  # an empty list is declared as an empty double array (the unlimited joint0's range)
    description: str
    constraints: str = ""
    floats: tuple[float, float] | None = None  # the descriptor's range, enforced by rclpy on every set
    ints: tuple[int, int] | None = None
    check: Callable[[object], object] | None = None  # raises ValueError with the reason for a value it refuses
    retimes: bool = False  # a new value re-makes the node's timers

    def descriptor(self) -> ParameterDescriptor:
        result = ParameterDescriptor(description=self.description, additional_constraints=self.constraints)
        if self.floats is not None:
            result.floating_point_range = [FloatingPointRange(from_value=self.floats[0], to_value=self.floats[1])]
        if self.ints is not None:
            result.integer_range = [IntegerRange(from_value=self.ints[0], to_value=self.ints[1], step=1)]
        return result

    def declare(self, node: Node) -> None:
        if self.default != []:
            node.declare_parameter(self.name, self.default, self.descriptor())
            return
        # An empty default would be typed as a byte array; declare the type, then set [].
        declared = node.declare_parameter(self.name, Parameter.Type.DOUBLE_ARRAY, self.descriptor())
        if declared.type_ == Parameter.Type.NOT_SET:
            node.set_parameters([Parameter(self.name, Parameter.Type.DOUBLE_ARRAY, [])])


def check_mode(value: object) -> None:
    if value not in MODES:
        raise ValueError(f"mode {value!r} is not one of {', '.join(MODES)}")


SETTINGS = (
    SimParameter("mode", "lockstep",
                 "lockstep: one control step per valid command; realtime: a timer steps at rate_hz, last command held",
                 constraints="lockstep or realtime", check=check_mode, retimes=True),
    SimParameter("rate_hz", 50.0,
                 "realtime mode: control steps per wall second (50 = real time, one step is 0.02 s of sim time)",
                 floats=(1.0, 1000.0), retimes=True),
    SimParameter("seed", 0,
                 "seed of the arm pose and target; setting it (even to the same value) reseeds the next ~/reset",
                 ints=(0, 2**31 - 1)),
    SimParameter("command_timeout", 0.5,
                 "realtime mode watchdog: zero torque once no valid command came for this many wall seconds",
                 floats=(0.01, 60.0)),
    SimParameter("republish_period", 0.5,
                 "lockstep mode heartbeat: while no command arrives the current state is re-published (same stamp) "
                 "about this often, in wall seconds", floats=(0.01, 60.0), retimes=True),
    SimParameter("marker_rate_hz", 5.0,
                 "arm_markers (visualization_msgs/MarkerArray of the current state for RViz and Foxglove) per wall "
                 "second; 0 publishes none", floats=(0.0, 100.0), retimes=True),
)
# The fault knobs of the arm, one parameter each (FaultError, a ValueError, for a value the physics refuses).
KNOB_PARAMETERS = tuple(
    SimParameter(knob.name, list(knob.neutral), knob.description, constraints=knob.constraints,
                 check=lambda value, knob=knob: knob.check(list(value)))
    for knob in KNOBS.values())
PARAMETERS = {parameter.name: parameter for parameter in SETTINGS + KNOB_PARAMETERS}
