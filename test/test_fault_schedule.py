"""Fault schedule parsing and stepping (pure, no ROS graph)."""
import pytest

from sim_bridge.faults import FaultError
from winflow_ros.control.fault_schedule import FaultSchedule, ScheduledSwitch, parse_entry, parse_schedule

DT = 0.02


def test_entries_parse_to_sim_times_in_order():
    switches = parse_schedule(["step=2500:none", "t=12.5:actuator_damage", " t = 0 : reduced_rom "], DT)
    assert [(s.sim_time, s.fault) for s in switches] == [(0.0, "reduced_rom"), (12.5, "actuator_damage"),
                                                         (50.0, "none")]
    assert switches[2].entry == "step=2500:none"
    assert parse_entry("t=3:actuator_damage+reduced_rom", DT).fault == "actuator_damage+reduced_rom"


@pytest.mark.parametrize("entry, reason", [
    ("actuator_damage", "is not 't=<sim seconds>:<fault>'"),
    ("t=12.5", "is not"),
    ("t=abc:none", "not a number"),
    ("t=-1:none", ">= 0"),
    ("t=nan:none", "finite"),
    ("t=inf:none", "finite"),
    ("step=1.5:none", "whole number"),
    ("step=-3:none", "whole number"),
    ("time=3:none", "neither 't' nor 'step'"),
    ("t=3:broken", "unknown fault 'broken'"),
])
def test_malformed_entries_are_refused_with_the_reason(entry, reason):
    with pytest.raises(FaultError) as error:
        parse_entry(entry, DT)
    assert reason in str(error.value)


def test_two_switches_at_one_time_are_refused():
    with pytest.raises(FaultError, match="same time"):
        parse_schedule(["t=1.0:none", "step=50:actuator_damage"], DT)


def test_each_switch_fires_once_and_only_the_latest_of_several_due():
    schedule = FaultSchedule(parse_schedule(["t=1:actuator_damage", "t=2:reduced_rom", "t=3:none"], DT))
    assert schedule.due(0.5) is None
    assert schedule.due(1.0).fault == "actuator_damage"
    assert schedule.due(1.5) is None
    assert schedule.due(3.2) == ScheduledSwitch(3.0, "none", "t=3:none")  # 2 s was skipped over
    assert schedule.due(10.0) is None and schedule.pending == ()


def test_step_triggers_fire_at_their_exact_stamp_despite_float_rounding():
    schedule = FaultSchedule(parse_schedule(["step=1234:none"], DT))
    stamp_ns = 1234 * 20_000_000
    assert schedule.due((stamp_ns - 20_000_000) * 1e-9) is None
    assert schedule.due(stamp_ns // 10**9 + (stamp_ns % 10**9) * 1e-9).fault == "none"
