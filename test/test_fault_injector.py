"""fault_injector and reacher_sim in their own processes; this process switches faults as `ros2 param set` does
(SetParameters on /fault_injector/set_parameters) and checks the physics through the sim's topics."""
from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from ros_helpers import REPO_ROOT, SimDriver, node_process, ros_node, stop_process, wait_until

pytestmark = pytest.mark.ros_graph

SIM_CONFIG = REPO_ROOT / "config" / "sim.yaml"
INJECTOR_CONFIG = REPO_ROOT / "config" / "fault_injector.yaml"
INJECTOR = "fault_injector"
SIM_FAULT_PARAMETERS = ["actuator_scale", "joint_range.joint0", "joint_range.joint1"]
INJECTOR_PARAMETERS = ["fault", "actuator_damage.scale", "actuator_damage.actuators", "reduced_rom.joint",
                       "reduced_rom.range", "schedule"]
NOMINAL_SIM_PARAMETERS = {"actuator_scale": [1.0, 1.0], "joint_range.joint0": [], "joint_range.joint1": [-3.0, 3.0]}
# MuJoCo's joint limits are soft: a joint reaching its limit at speed passes it briefly. docs/sim.md measured
# at most 0.32 rad for joint1 at [-1.5, 1.5] under random full torque (250 000 steps) and states 0.35 rad.
SOFT_LIMIT_OVERSHOOT = 0.35
COMMANDS = [(0.6, -0.4), (1.0, 1.0), (1.0, 1.0), (-1.0, 0.5), (0.2, -1.0), (0.0, 1.0)] * 5


class FaultEvents:
    """fault_events as a transient-local subscriber receives them (parsed JSON, in arrival order)."""

    def __init__(self, node, topic: str = "fault_events") -> None:
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from std_msgs.msg import String

        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.events: list[dict] = []
        node.create_subscription(String, topic, lambda m: self.events.append(json.loads(m.data)), qos)


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fault_injector")


@pytest.fixture(scope="module")
def graph(logs):
    """One sim + one injector for the module, and this process's driver and fault_events subscriber."""
    sim_args = ["--ros-args", "--params-file", str(SIM_CONFIG), "-p", "republish_period:=0.2"]
    injector_args = ["--ros-args", "--params-file", str(INJECTOR_CONFIG)]
    with node_process("sim_bridge.sim_node", sim_args, log_path=logs / "sim.log") as sim_process, \
            node_process("winflow_ros.nodes.fault_injector_node", injector_args,
                         log_path=logs / "injector.log") as injector, \
            ros_node("test_fault_injector") as node:
        driver = SimDriver(node)
        events = FaultEvents(node)
        driver.wait_for_sim()
        wait_until(lambda: events.events, 30, driver.spin, what="the injector's start-up fault event")
        assert events.events[-1]["fault"] == "none"
        yield driver, events
        assert sim_process.poll() is None and injector.poll() is None, "a node died"


def switch(graph, **values) -> dict:
    """Set injector parameters (dots spelled as __); return the fault event of the resulting state.

    Several values in one SetParameters call are set one by one (as rclpy does), so each may publish
    its own event; the one returned is the first whose fault and settings match all of `values`.
    """
    driver, events = graph
    values = {name.replace("__", "."): value for name, value in values.items()}
    seen = len(events.events)
    results = driver.set_parameters(INJECTOR, values)
    assert all(r.successful for r in results), [r.reason for r in results]

    def matching() -> dict | None:
        for event in events.events[seen:]:
            if event["fault"] == values.get("fault", event["fault"]) and all(
                    event["settings"].get(name, value) == value for name, value in values.items() if name != "fault"):
                return event
        return None

    wait_until(lambda: matching() is not None, 10, driver.spin, what=f"the fault event of {values}")
    return matching()


def parameters_after_a_restart(driver, node_name: str, names: list[str]) -> dict:
    """A restarted node's parameters. The killed process's service can linger on the graph: a request sent
    before the new one is matched reaches only the dead one and is never answered, so it is sent again
    (every 10 s, 5 times at most)."""
    return driver.get_parameters(node_name, names, timeout=50.0, resend_every=10.0)


def sim_fault_parameters(driver) -> dict:
    return driver.get_parameters("reacher_sim", SIM_FAULT_PARAMETERS)


def test_actuator_damage_gives_a_quarter_of_the_joint_torque(graph):
    driver, _ = graph
    nominal = driver.seeded_run(21, COMMANDS[:1])
    assert all(abs(e) > 1.0 for e in nominal[1].effort)
    event = switch(graph, fault="actuator_damage")
    assert event["fault"] == "actuator_damage"
    assert event["settings"] == {"actuator_damage.scale": 0.25, "actuator_damage.actuators": [0, 1]}
    assert isinstance(event["sim_time"], float) and event["sim_step"] == round(event["sim_time"] / 0.02)
    assert sim_fault_parameters(driver)["actuator_scale"] == [0.25, 0.25]
    damaged = driver.seeded_run(21, COMMANDS[:1])
    assert damaged[0].physics() == nominal[0].physics()  # the same reset state, then the same command
    assert damaged[1].effort == pytest.approx([0.25 * e for e in nominal[1].effort], rel=1e-12)
    one_actuator = switch(graph, actuator_damage__actuators=[1])  # a setting change while active re-applies
    assert one_actuator["settings"]["actuator_damage.actuators"] == [1]
    assert driver.seeded_run(21, COMMANDS[:1])[1].effort == pytest.approx(
        (nominal[1].effort[0], 0.25 * nominal[1].effort[1]), rel=1e-12)
    switch(graph, actuator_damage__actuators=[0, 1])
    assert switch(graph, fault="none")["settings"] == {}
    assert sim_fault_parameters(driver) == NOMINAL_SIM_PARAMETERS


def test_reduced_rom_holds_joint1_in_range_under_full_torque(graph):
    driver, _ = graph
    free = driver.seeded_run(22, [(0.0, 1.0)] * 60)
    assert max(s.position[1] for s in free) > 1.5 + SOFT_LIMIT_OVERSHOOT  # the arm alone goes well beyond
    event = switch(graph, fault="reduced_rom")  # joint1 is now outside [-1.5, 1.5]: clamped, not kicked
    assert event["settings"] == {"reduced_rom.joint": "joint1", "reduced_rom.range": [-1.5, 1.5]}
    assert sim_fault_parameters(driver)["joint_range.joint1"] == [-1.5, 1.5]
    after_switch = [driver.step((0.0, 1.0)) for _ in range(60)] + [driver.step((0.0, -1.0)) for _ in range(60)]
    reduced = after_switch + driver.seeded_run(22, [(1.0, 1.0)] * 40 + [(-1.0, -1.0)] * 40)
    assert max(s.position[1] for s in reduced) <= 1.5 + SOFT_LIMIT_OVERSHOOT
    assert min(s.position[1] for s in reduced) >= -1.5 - SOFT_LIMIT_OVERSHOOT
    assert max(s.position[1] for s in reduced) > 1.4 and min(s.position[1] for s in reduced) < -1.4  # pushed to it
    switch(graph, fault="none")
    assert sim_fault_parameters(driver) == NOMINAL_SIM_PARAMETERS


def test_both_faults_then_none_restore_the_original_trajectory_bit_for_bit(graph):
    driver, _ = graph
    original = driver.seeded_run(23, COMMANDS)
    event = switch(graph, fault="actuator_damage+reduced_rom")
    assert set(event["settings"]) == {"actuator_damage.scale", "actuator_damage.actuators",
                                      "reduced_rom.joint", "reduced_rom.range"}
    assert event["sim_parameters"] == {"actuator_scale": [0.25, 0.25], "joint_range.joint0": [],
                                       "joint_range.joint1": [-1.5, 1.5]}
    faulty = driver.seeded_run(23, [(1.0, 1.0)] * 80)
    assert faulty[1].effort == (50.0, 50.0)
    assert max(abs(s.position[1]) for s in faulty) <= 1.5 + SOFT_LIMIT_OVERSHOOT
    switch(graph, fault="none")
    restored = driver.seeded_run(23, COMMANDS)
    assert [s.physics() for s in restored] == [s.physics() for s in original]


def test_refused_values_return_the_reason_and_change_nothing(graph):
    driver, events = graph
    injector_before = driver.get_parameters(INJECTOR, INJECTOR_PARAMETERS)
    sim_before = sim_fault_parameters(driver)
    seen = len(events.events)
    refused = [
        ({"fault": "broken_arm"}, "unknown fault 'broken_arm'"),
        ({"actuator_damage.scale": 0.0}, "outside (0, 1]"),
        ({"actuator_damage.scale": 1.5}, "out of range"),
        ({"actuator_damage.actuators": [2]}, "not an actuator index"),
        ({"reduced_rom.range": [1.0, -1.0]}, "empty or inverted"),
        ({"reduced_rom.range": [0.5, 0.5]}, "empty or inverted"),
        ({"reduced_rom.joint": "joint7"}, "unknown joint"),
        ({"schedule": ["t=abc:none"]}, "not a number"),
        ({"schedule": ["x=3:none"]}, "neither 't' nor 'step'"),
        ({"schedule": ["t=1:broken_arm"]}, "unknown fault"),
        ({"schedule": ["t=1:none", "step=50:reduced_rom"]}, "same time"),
    ]
    for values, reason in refused:
        [result] = driver.set_parameters(INJECTOR, values)
        assert not result.successful, values
        assert reason in result.reason, (values, result.reason)
    assert driver.get_parameters(INJECTOR, INJECTOR_PARAMETERS) == injector_before
    assert sim_fault_parameters(driver) == sim_before
    # No event came from the refused sets: the next one is the next accepted switch.
    assert switch(graph, fault="reduced_rom")["fault"] == "reduced_rom"
    assert len(events.events) == seen + 1
    switch(graph, fault="none")


def test_a_late_transient_local_subscriber_gets_the_current_fault(graph):
    driver, _ = graph
    switch(graph, fault="actuator_damage", actuator_damage__scale=0.5)
    try:
        with ros_node("late_recorder") as late_node:
            late = FaultEvents(late_node)
            late_driver = SimDriver(late_node)
            wait_until(lambda: late.events and late.events[-1]["fault"] == "actuator_damage"
                       and late.events[-1]["settings"]["actuator_damage.scale"] == 0.5, 20, late_driver.spin,
                       what="the current fault on a late subscription")
            late_driver.spin_for(0.5)
            assert 1 < len(late.events) <= 10  # the history: the publisher keeps the last 10 switches
            assert late.events[-1]["settings"]["actuator_damage.scale"] == 0.5  # and nothing after it
    finally:
        switch(graph, fault="none", actuator_damage__scale=0.25)


def test_schedule_switches_at_the_given_sim_step_and_time(graph):
    from rclpy.parameter import Parameter

    driver, events = graph
    now = driver.latest_stamp_ns // 20_000_000  # sim time in control periods
    damage_step, clear_time = now + 5, (now + 10) * 0.02
    results = driver.set_parameters(INJECTOR, {"schedule": [f"t={clear_time:.2f}:none",
                                                            f"step={damage_step}:actuator_damage"]})
    assert all(r.successful for r in results), [r.reason for r in results]
    for target_step, fault in ((damage_step, "actuator_damage"), (now + 10, "none")):
        seen = len(events.events)
        while driver.latest_stamp_ns // 20_000_000 < target_step:
            driver.step((0.1, 0.1))
        wait_until(lambda: len(events.events) > seen, 10, driver.spin, what=f"the scheduled {fault}")
        event = events.events[seen]
        assert event["fault"] == fault and event["sim_step"] == target_step  # the sim idles at that step
        assert event["source"].startswith("schedule ")
        assert driver.get_parameters(INJECTOR, ["fault"])["fault"] == fault
    assert sim_fault_parameters(driver) == NOMINAL_SIM_PARAMETERS
    [result] = driver.set_parameters(INJECTOR, {"schedule": Parameter("schedule", Parameter.Type.STRING_ARRAY, [])})
    assert result.successful


def test_without_its_sim_the_injector_waits_and_publishes_nothing(graph, logs):
    driver, _ = graph
    sim_before = sim_fault_parameters(driver)
    log = logs / "orphan.log"
    args = ["--ros-args", "-r", "__node:=orphan_injector", "-r", "fault_events:=orphan/fault_events",
            "-p", "sim_node:=no_such_sim"]
    with node_process("winflow_ros.nodes.fault_injector_node", args, log_path=log):
        orphan_events = FaultEvents(driver.node, "orphan/fault_events")
        [result] = driver.set_parameters("orphan_injector", {"fault": "actuator_damage"})
        assert result.successful  # the wanted fault is taken, and applied once the sim appears
        wait_until(lambda: "waiting for the sim (no_such_sim/set_parameters_atomically and /clock) to apply fault"
                           in log.read_text(), 20, driver.spin, what="the injector's waiting line")
        driver.spin_for(3.0)
        assert orphan_events.events == []
    assert "[ERROR]" not in log.read_text()  # a sim that is not there yet is waited for, not a failure
    assert sim_fault_parameters(driver) == sim_before


def test_the_start_up_fault_is_applied_once_the_sim_appears(graph, logs):
    driver, _ = graph
    namespace = ["-r", "__ns:=/late_start", "-r", "/clock:=/late_start/clock"]
    injector_log = logs / "late_injector.log"
    with node_process("winflow_ros.nodes.fault_injector_node", ["--ros-args", *namespace, "-p", "fault:=actuator_damage"],
                      log_path=injector_log) as injector:
        events = FaultEvents(driver.node, "/late_start/fault_events")
        wait_until(lambda: driver.node.count_publishers("/late_start/fault_events") > 0, 20, driver.spin,
                   what="the injector started before its sim")
        driver.spin_for(3.0)
        assert events.events == []  # nothing is published while the sim is absent
        with node_process("sim_bridge.sim_node", ["--ros-args", *namespace], log_path=logs / "late_sim.log"):
            wait_until(lambda: events.events, 30, driver.spin, what="the start-up fault once the sim is up")
            assert events.events[0]["fault"] == "actuator_damage" and events.events[0]["source"] == "startup"
            assert driver.get_parameters("/late_start/reacher_sim", ["actuator_scale"]) == {
                "actuator_scale": [0.25, 0.25]}
        assert stop_process(injector) == 0  # SIGINT: a clean shutdown
    log = injector_log.read_text()
    assert "Traceback" not in log and "[ERROR]" not in log  # waiting for a starting sim is no failure
    assert "waiting for the sim" in log and re.search(r"fault 'actuator_damage' applied at sim time \d+\.\d{3} s", log)


def test_a_restarted_sim_gets_the_fault_again(graph, logs):
    """A sim killed (SIGKILL) and started again comes back healthy: the injector applies the wanted fault again
    by itself and publishes it, so the fault state survives the sim's restart."""
    import os
    import signal

    driver, _ = graph
    namespace = ["-r", "__ns:=/sim_restart", "-r", "/clock:=/sim_restart/clock"]
    injector_log = logs / "restart_injector.log"
    with node_process("winflow_ros.nodes.fault_injector_node", ["--ros-args", *namespace, "-p", "fault:=actuator_damage"],
                      log_path=injector_log):
        events = FaultEvents(driver.node, "/sim_restart/fault_events")
        for generation in range(2):
            with node_process("sim_bridge.sim_node", ["--ros-args", *namespace],
                              log_path=logs / f"restart_sim{generation}.log") as sim:
                wait_until(lambda: len(events.events) > generation, 60, driver.spin,
                           what=f"the fault applied to sim {generation + 1}")
                assert events.events[-1]["fault"] == "actuator_damage"
                assert parameters_after_a_restart(driver, "/sim_restart/reacher_sim", ["actuator_scale"]) == {
                    "actuator_scale": [0.25, 0.25]}
                if generation == 0:
                    os.killpg(sim.pid, signal.SIGKILL)
                    sim.wait(timeout=10)
    assert len(events.events) == 2 and events.events[1]["sim_time"] < events.events[0]["sim_time"] + 5.0
    assert "the sim restarted: applying fault 'actuator_damage' again" in injector_log.read_text()


def test_a_restarted_injector_keeps_the_sims_fault(graph, logs):
    """An injector killed (SIGKILL) and started again with `fault: none` adopts the fault the sim still has,
    with its settings, instead of repairing the arm, and drops schedule entries already past;
    `adopt_sim_fault:=false` restores the old behaviour."""
    import os
    import signal

    driver, _ = graph
    namespace = ["-r", "__ns:=/injector_restart", "-r", "/clock:=/injector_restart/clock"]
    sim_name, injector_name = "/injector_restart/reacher_sim", "/injector_restart/fault_injector"
    events = FaultEvents(driver.node, "/injector_restart/fault_events")
    with node_process("sim_bridge.sim_node", ["--ros-args", *namespace], log_path=logs / "adopt_sim.log"):
        first_args = ["--ros-args", *namespace, "-p", "fault:=actuator_damage", "-p", "actuator_damage.scale:=0.5",
                      "-p", "actuator_damage.actuators:=[1]"]
        with node_process("winflow_ros.nodes.fault_injector_node", first_args,
                          log_path=logs / "adopt_injector0.log") as first:
            wait_until(lambda: events.events, 60, driver.spin, what="the first injector's fault")
            os.killpg(first.pid, signal.SIGKILL)
            first.wait(timeout=10)
        assert driver.get_parameters(sim_name, ["actuator_scale"]) == {"actuator_scale": [1.0, 0.5]}
        restarted_log = logs / "adopt_injector1.log"
        past_schedule = ["-p", "schedule:=['t=0.0:none']"]  # its one entry is past when it starts: dropped
        with node_process("winflow_ros.nodes.fault_injector_node", ["--ros-args", *namespace, *past_schedule],
                          log_path=restarted_log):
            wait_until(lambda: len(events.events) > 1, 60, driver.spin, what="the restarted injector's event")
            driver.spin_for(1.0)
            assert [(e["fault"], e["source"]) for e in events.events[1:]] == [("actuator_damage", "sim")]
            assert events.events[1]["settings"] == {"actuator_damage.scale": 0.5, "actuator_damage.actuators": [1]}
            assert driver.get_parameters(sim_name, ["actuator_scale"]) == {"actuator_scale": [1.0, 0.5]}
            assert parameters_after_a_restart(driver, injector_name, ["fault", "actuator_damage.scale"]) == {
                "fault": "actuator_damage", "actuator_damage.scale": 0.5}
        assert "the sim already has fault 'actuator_damage'" in restarted_log.read_text()
        assert "schedule 't=0.0:none' is past; the sim's fault 'actuator_damage' is kept" in restarted_log.read_text()
        with node_process("winflow_ros.nodes.fault_injector_node",
                          ["--ros-args", *namespace, "-p", "adopt_sim_fault:=false"],
                          log_path=logs / "adopt_injector2.log"):
            wait_until(lambda: len(events.events) > 2, 60, driver.spin, what="the non-adopting injector's event")
            assert events.events[2]["fault"] == "none"
            assert driver.get_parameters(sim_name, ["actuator_scale"]) == {"actuator_scale": [1.0, 1.0]}
