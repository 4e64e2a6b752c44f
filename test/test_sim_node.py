"""reacher_sim in its own process, driven over real DDS from this test process (lockstep unless stated)."""
from __future__ import annotations

import math
import time
from pathlib import Path

import pytest
from ros_helpers import REPO_ROOT, SimDriver, node_process, ros_node, stop_process, wait_until

pytestmark = pytest.mark.ros_graph

SIM_CONFIG = REPO_ROOT / "config" / "sim.yaml"
SIM = "sim_bridge.sim_node"
CONTROL_PERIOD_NS = 20_000_000  # one control step: frame_skip 2 x 0.01 s
REPUBLISH_PERIOD = 0.2
COMMANDS = [(0.5, -0.3), (1.0, 1.0), (-1.0, 0.2), (0.0, -1.0), (0.3, 0.3)] * 4


@pytest.fixture(scope="module")
def sim_log(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("sim") / "reacher_sim.log"


@pytest.fixture(scope="module")
def sim(sim_log) -> SimDriver:
    args = ["--ros-args", "--params-file", str(SIM_CONFIG), "-p", f"republish_period:={REPUBLISH_PERIOD}"]
    with node_process(SIM, args, log_path=sim_log) as process, ros_node("test_sim_node") as node:
        driver = SimDriver(node)
        driver.wait_for_sim()
        yield driver
        assert process.poll() is None, f"the sim died: {sim_log.read_text()}"


def test_state_topics_share_one_stamp_and_advance_one_control_step(sim):
    from rosgraph_msgs.msg import Clock

    clocks = []
    sim.node.create_subscription(Clock, "/clock", lambda m: clocks.append(m.clock.sec * 10**9 + m.clock.nanosec), 10)
    wait_until(lambda: clocks, 10, sim.spin, what="/clock")
    before = sim.latest_stamp_ns
    state = sim.step((0.5, -0.5))
    assert state.stamp_ns == before + CONTROL_PERIOD_NS
    joints, target, fingertip = sim.messages()
    assert list(joints.name) == ["joint0", "joint1"]
    assert target.header.frame_id == fingertip.header.frame_id == "world"
    assert state.effort == (100.0, -100.0)  # gear 200 x command: the applied joint torque
    wait_until(lambda: clocks[-1] == state.stamp_ns, 5, sim.spin, what="/clock at the state's stamp")
    assert clocks == sorted(clocks)


def test_reset_returns_the_published_state_and_time_stays_monotonic(sim):
    sim.step((1.0, 1.0))
    before = sim.latest_stamp_ns
    answer, published = sim.reset()
    assert published.stamp_ns == before + CONTROL_PERIOD_NS  # a reset takes one control step of sim time
    assert answer["stamp"] == {"sec": published.stamp_ns // 10**9, "nanosec": published.stamp_ns % 10**9}
    assert tuple(answer["qpos"]) == published.position and tuple(answer["qvel"]) == published.velocity
    assert tuple(answer["target"]) == published.target and tuple(answer["fingertip"]) == published.fingertip
    assert published.effort == (0.0, 0.0)
    assert math.hypot(*published.target[:2]) < 0.2  # Reacher-v5 target disc


def test_seed_parameter_reproduces_a_trajectory_bit_for_bit(sim):
    first = sim.seeded_run(11, COMMANDS)
    second = sim.seeded_run(11, COMMANDS)
    other = sim.seeded_run(12, COMMANDS)
    assert [s.physics() for s in first] == [s.physics() for s in second]
    assert first[0].target != other[0].target
    stamps = [s.stamp_ns for s in first + second]
    assert stamps == sorted(set(stamps))  # every published state has its own, later stamp


def test_commands_are_clamped_to_unit_torque_counted_and_logged(sim, sim_log):
    clamped_before = int(sim.next_diagnostics()["clamped_commands"])
    clamped = sim.seeded_run(3, [(5.0, -7.0), (1e9, -1e9)])
    unit = sim.seeded_run(3, [(1.0, -1.0), (1.0, -1.0)])
    assert [s.physics() for s in clamped] == [s.physics() for s in unit]
    assert clamped[-1].effort == (200.0, -200.0)
    wait_until(lambda: int(sim.next_diagnostics()["clamped_commands"]) == clamped_before + 2, 10,
               what="the clamped count")  # the unit commands are at the limit, not over it
    wait_until(lambda: "clamped to the torque limit [-1, 1]" in sim_log.read_text(), 10, what="the clamp warning")


def test_invalid_commands_are_dropped_counted_and_change_nothing(sim, sim_log):
    reference = sim.seeded_run(5, [(0.4, -0.6)])
    dropped_before = int(sim.next_diagnostics()["dropped_commands"])
    invalid = [(math.nan, 0.0), (0.0, math.inf), (-math.inf, 1.0), (0.5,), (0.1, 0.2, 0.3), ()]
    [result] = sim.set_parameters("reacher_sim", {"seed": 5})
    assert result.successful
    sim.reset()
    for command in invalid:
        sim.publish(command)
    assert sim.no_new_state(3 * REPUBLISH_PERIOD), "an invalid command stepped the sim"
    after = sim.step((0.4, -0.6))
    assert after.physics() == reference[-1].physics()  # as if the invalid commands never came
    wait_until(lambda: int(sim.next_diagnostics()["dropped_commands"]) == dropped_before + len(invalid), 10,
               what="the dropped-command counter in diagnostics")
    assert "dropped joint command" in sim_log.read_text()


def test_one_khz_command_flood_with_invalid_commands_leaves_the_sim_running(sim):
    diagnostics = sim.next_diagnostics()
    steps_before, dropped_before = int(diagnostics["steps"]), int(diagnostics["dropped_commands"])
    states_before = sim.received["joint_states"]
    sent_valid = sent_invalid = 0
    period, start = 1e-3, time.monotonic()
    for index in range(3000):  # 3 s at 1 kHz; every 10th command is invalid
        while time.monotonic() < start + index * period:
            sim.spin(0.0)
        if index % 10 == 9:
            sim.publish((math.nan, 1.0) if index % 20 == 9 else (1.0,))
            sent_invalid += 1
        else:
            sim.publish((math.sin(index / 50), math.cos(index / 50)))
            sent_valid += 1
    after = sim.step((0.0, 0.0), timeout=20)  # still stepping, and answering
    assert all(math.isfinite(v) for v in after.position + after.velocity + after.effort)
    assert sim.received["joint_states"] > states_before + 100
    wait_until(lambda: int(sim.next_diagnostics()["steps"]) > steps_before + 100, 10, what="steps counted")
    diagnostics = sim.diagnostics[-1]
    steps = int(diagnostics["steps"]) - steps_before
    dropped = int(diagnostics["dropped_commands"]) - dropped_before
    assert 0 < dropped <= sent_invalid  # DDS may lose some of a flood (keep-last queues), never invent any
    assert steps <= sent_valid + 1  # + the step above; an invalid command never steps


def test_pause_holds_the_sim_and_unpause_republishes(sim):
    ignored_before = int(sim.next_diagnostics()["ignored_while_paused"])
    assert sim.pause(True) == "paused"
    held = sim.latest_stamp_ns
    sim.publish((1.0, 1.0))
    wait_until(lambda: int(sim.next_diagnostics()["ignored_while_paused"]) == ignored_before + 1, 10,
               what="the command counted as ignored while paused")
    assert sim.latest_stamp_ns == held
    received = sim.received["joint_states"]
    assert sim.pause(False) == "running"
    wait_until(lambda: sim.received["joint_states"] > received, 5, sim.spin, what="the state after unpause")
    assert sim.latest_stamp_ns == held  # re-published, not stepped: the paused command is gone
    assert sim.step((0.0, 0.0)).stamp_ns == held + CONTROL_PERIOD_NS


def test_idle_lockstep_sim_republishes_its_state_with_the_same_stamp(sim):
    stamp = sim.step((0.2, 0.2)).stamp_ns
    received = sim.received["joint_states"]
    sim.spin_for(5 * REPUBLISH_PERIOD)
    assert sim.latest_stamp_ns == stamp
    assert sim.received["joint_states"] >= received + 2


def test_refused_parameters_change_nothing(sim):
    names = ["mode", "rate_hz", "actuator_scale", "joint_range.joint0", "joint_range.joint1", "use_sim_time"]
    before = sim.get_parameters("reacher_sim", names)
    trajectory = sim.seeded_run(8, COMMANDS[:6])
    refused = [
        ("actuator_scale", [0.0, 1.0], "actuator_scale[0]"),
        ("actuator_scale", [1.5, 1.0], "(0, 1]"),
        ("actuator_scale", [1.0], "needs 2 values"),
        ("joint_range.joint1", [1.0, -1.0], "inverted"),
        ("joint_range.joint1", [-4.0, 1.0], "within its own range"),
        ("joint_range.joint0", [0.5, 0.5], "empty"),
        ("mode", "fast", "lockstep"),
        ("rate_hz", 0.0, "out of range"),
        ("use_sim_time", True, "clock source"),
    ]
    for name, value, reason in refused:
        [result] = sim.set_parameters("reacher_sim", {name: value})
        assert not result.successful, (name, value)
        assert reason in result.reason, (name, value, result.reason)
    assert sim.get_parameters("reacher_sim", names) == before
    assert [s.physics() for s in sim.seeded_run(8, COMMANDS[:6])] == [s.physics() for s in trajectory]


def test_fault_parameters_change_the_physics_and_clear_exactly(sim):
    from rclpy.parameter import Parameter

    reference = sim.seeded_run(4, COMMANDS)
    results = sim.set_parameters("reacher_sim", {"actuator_scale": [0.5, 1.0], "joint_range.joint0": [-0.5, 0.5]})
    assert all(r.successful for r in results)
    faulty = sim.seeded_run(4, [(1.0, 1.0)] * 40)
    assert faulty[1].effort == (100.0, 200.0)
    assert 0.45 < max(abs(s.position[0]) for s in faulty) < 0.5 + 0.35  # at the limit, within docs/sim.md's bound
    results = sim.set_parameters("reacher_sim", {
        "actuator_scale": [1.0, 1.0],
        "joint_range.joint0": Parameter("joint_range.joint0", Parameter.Type.DOUBLE_ARRAY, []),
    })
    assert all(r.successful for r in results)
    assert [s.physics() for s in sim.seeded_run(4, COMMANDS)] == [s.physics() for s in reference]


def test_realtime_mode_steps_on_its_timer_and_the_watchdog_zeroes_torque(sim, sim_log):
    results = sim.set_parameters("reacher_sim", {"command_timeout": 0.3, "rate_hz": 200.0, "mode": "realtime"})
    assert all(r.successful for r in results)
    try:
        start = sim.latest_stamp_ns
        wait_until(lambda: sim.latest_stamp_ns > start + 5 * CONTROL_PERIOD_NS, 5, sim.spin,
                   what="steps without commands")
        assert sim.state().effort == (0.0, 0.0)  # no command yet: the watchdog holds zero torque
        sim.publish((1.0, -1.0))
        wait_until(lambda: sim.state().effort == (200.0, -200.0), 5, sim.spin, what="the held command applied")
        held_from = sim.latest_stamp_ns
        wait_until(lambda: sim.state().effort == (0.0, 0.0), 5, sim.spin, what="the watchdog to zero the torque")
        assert sim.latest_stamp_ns > held_from + 5 * CONTROL_PERIOD_NS  # the one command was held for many steps
        wait_until(lambda: sim.next_diagnostics()["watchdog_engaged"] == "true", 10, what="watchdog in diagnostics")
    finally:
        [result] = sim.set_parameters("reacher_sim", {"mode": "lockstep"})
        assert result.successful
    sim.spin_for(0.5)  # states already on their way
    assert sim.no_new_state(0.5)  # lockstep again: no command, no step
    assert "watchdog: commands back" in sim_log.read_text()


def test_sigint_stops_the_sim_cleanly(tmp_path):
    log = tmp_path / "sim.log"
    with node_process(SIM, ["--ros-args", "-r", "__ns:=/sigint_check"], log_path=log) as process, \
            ros_node("test_sim_sigint") as node:
        driver = SimDriver(node, sim_name="/sigint_check/reacher_sim")
        wait_until(driver.reset_client.service_is_ready, 30, driver.spin, what="the namespaced sim")
        assert stop_process(process) == 0
    assert "Traceback" not in log.read_text()


def test_a_bad_start_up_parameter_is_refused_with_its_reason(tmp_path):
    log = tmp_path / "sim.log"
    with node_process(SIM, ["--ros-args", "-p", "actuator_scale:=[0.0, 1.0]"], log_path=log) as process:
        assert process.wait(timeout=30) == 2
    text = log.read_text()
    assert "actuator_scale[0] = 0.0 is outside (0, 1]" in text and "Traceback" not in text


def test_arm_markers_show_the_published_state_in_the_world_frame(sim):
    """The markers' fingertip is the forward kinematics of joint_states and lies where the fingertip topic
    says, up to the tip's travel in the one physics substep (0.01 s) by which MuJoCo's body position lags."""
    from sim_bridge.arm import LINK_LENGTHS, TIMESTEP, link_points
    from visualization_msgs.msg import MarkerArray

    from winflow_common import graph

    arrays = []
    sim.node.create_subscription(MarkerArray, graph.ARM_MARKERS.name, arrays.append, 10)
    states = sim.seeded_run(21, COMMANDS[:12])
    wait_until(lambda: any(_stamp_of(a) == states[-1].stamp_ns for a in arrays), 10, sim.spin,
               what="the markers of the last state")
    array = next(a for a in arrays if _stamp_of(a) == states[-1].stamp_ns)
    markers = {marker.ns: marker for marker in array.markers}
    assert set(markers) == {"links", "joints", "fingertip", "target", "arena"}
    assert {marker.header.frame_id for marker in array.markers} == {"world"}
    state = states[-1]
    [tip] = [(p.x, p.y, p.z) for p in markers["fingertip"].points]
    assert tip == pytest.approx(link_points(state.position)[2], abs=1e-12)
    assert [(p.x, p.y, p.z) for p in markers["links"].points][-1] == tip
    travel = (abs(state.velocity[0]) * sum(LINK_LENGTHS) + abs(state.velocity[1]) * LINK_LENGTHS[1]) * TIMESTEP
    assert math.dist(tip, state.fingertip) <= travel + 1e-6
    [target] = [(p.x, p.y, p.z) for p in markers["target"].points]
    assert target == state.target
    # Between steps the markers repeat the held state (a few per second), never a newer or older one.
    count = len(arrays)
    wait_until(lambda: len(arrays) >= count + 2, 5, sim.spin, what="markers while the sim is idle")
    assert {_stamp_of(a) for a in arrays[count:]} == {state.stamp_ns}


def _stamp_of(array) -> int:
    stamp = array.markers[0].header.stamp
    return stamp.sec * 1_000_000_000 + stamp.nanosec
