"""Fault schedules: timed fault switches for experiments, parsed and stepped without ROS.

An entry is ``<trigger>:<fault>``, where the trigger is ``t=<seconds>`` (sim time) or
``step=<n>`` (n control periods of sim time, i.e. sim time n x control_dt; a reset takes one
period too, so this counts sim ticks, not policy steps) and the fault is one of FAULT_NAMES.
Examples: ``"t=12.5:actuator_damage"``, ``"step=2500:none"``. The fault injector owns the
ROS side; this module only turns entries into (sim time, fault) switches and says which are due.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from sim_bridge.faults import FAULT_NAMES, FaultError

ENTRY_FORMAT = "'t=<sim seconds>:<fault>' or 'step=<control periods>:<fault>'"


@dataclass(frozen=True)
class ScheduledSwitch:
    """One switch: at sim time `sim_time` (s), set the fault to `fault`; `entry` is the text it came from."""

    sim_time: float
    fault: str
    entry: str


def parse_entry(entry: str, control_dt: float) -> ScheduledSwitch:
    """Parse one schedule entry; FaultError with the reason if it is malformed."""
    trigger, separator, fault = entry.strip().partition(":")
    key, equals, value = trigger.partition("=")
    key, value, fault = key.strip(), value.strip(), fault.strip()
    if not separator or not equals:
        raise FaultError(f"schedule entry {entry!r} is not {ENTRY_FORMAT}")
    if fault not in FAULT_NAMES:
        raise FaultError(f"schedule entry {entry!r}: unknown fault {fault!r}; valid faults: {', '.join(FAULT_NAMES)}")
    if key == "t":
        try:
            sim_time = float(value)
        except ValueError:
            raise FaultError(f"schedule entry {entry!r}: t={value!r} is not a number of seconds") from None
        if not math.isfinite(sim_time) or sim_time < 0.0:
            raise FaultError(f"schedule entry {entry!r}: t must be a finite time >= 0 s")
    elif key == "step":
        if not value.isdigit():
            raise FaultError(f"schedule entry {entry!r}: step={value!r} is not a whole number >= 0")
        sim_time = int(value) * control_dt
    else:
        raise FaultError(f"schedule entry {entry!r}: trigger {key!r} is neither 't' nor 'step' ({ENTRY_FORMAT})")
    return ScheduledSwitch(sim_time=sim_time, fault=fault, entry=entry)


def parse_schedule(entries: Sequence[str], control_dt: float) -> tuple[ScheduledSwitch, ...]:
    """Parse all entries, sorted by sim time; two switches at the same time are refused (ambiguous)."""
    switches = sorted((parse_entry(entry, control_dt) for entry in entries), key=lambda s: s.sim_time)
    for earlier, later in zip(switches, switches[1:]):
        if math.isclose(earlier.sim_time, later.sim_time, rel_tol=0.0, abs_tol=1e-9):
            raise FaultError(f"schedule entries {earlier.entry!r} and {later.entry!r} switch at the same time")
    return tuple(switches)


class FaultSchedule:
    """Pending switches of a parsed schedule; each fires once, when sim time first reaches it."""

    def __init__(self, switches: Sequence[ScheduledSwitch] = ()) -> None:
        self._pending = sorted(switches, key=lambda s: s.sim_time)

    @property
    def pending(self) -> tuple[ScheduledSwitch, ...]:
        return tuple(self._pending)

    def due(self, sim_time: float) -> ScheduledSwitch | None:
        """The switch that should be in force at `sim_time`, removing every switch that is due.

        If several became due at once (the schedule was set late, or time jumped), only the latest
        matters: applying the earlier ones would flip the arm through faults for no sim time at all.
        """
        fired = [switch for switch in self._pending if switch.sim_time <= sim_time + 1e-9]
        if not fired:
            return None
        self._pending = self._pending[len(fired):]
        return fired[-1]
