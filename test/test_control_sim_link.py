"""SimLink alone: states from messages, re-sends, the reset handshake, the sim's silence (no DDS, no agent)."""
import json

import numpy as np
import pytest

from control_helpers import SIM_TIMEOUT, Clock, Ports, messages, random_state
from winflow_ros.control.ports import OnlineSettings
from winflow_ros.control.sim_link import (LOST_LOG_PERIOD, MAX_PENDING_STAMPS, RESEND_AFTER, WARNING_PERIOD,
                                          InvalidState, SimLink)
from winflow_ros.env import task

STEP = 20_000_000  # ns of sim time per control step


def make_link(service_ready=True):
    ports, clock = Ports(service_ready=service_ready), Clock()
    link = SimLink(OnlineSettings(realtime=False, sim_timeout=SIM_TIMEOUT), ports, clock, buffer_size=lambda: 123)
    return link, ports, clock


def deliver(link, stamp, rng, order=("joint_states", "target", "fingertip"), **kwargs):
    """The messages of one stamp in `order`: what receive() returned for each."""
    parts = messages(stamp, rng, **kwargs)
    return [link.receive(part, parts[part]) for part in order]


def answer(stamp):
    return json.dumps({"stamp": {"sec": stamp // 10**9, "nanosec": stamp % 10**9}})


def test_the_three_messages_of_one_stamp_make_one_state_in_any_order():
    link, _, clock = make_link()
    rng = np.random.default_rng(0)
    first, second, state = deliver(link, STEP, rng, order=("fingertip", "joint_states", "target"))
    assert first is None and second is None
    assert state.stamp == STEP and state.obs.shape == (task.OBSERVATION_SIZE,) and state.received == clock.now
    assert state.fingertip.shape == (3,) and state.target.shape == (3,) and link.latest is state
    assert link.sim_heard


def test_an_incomplete_stamp_is_forgotten_once_too_many_newer_ones_wait():
    link, _, _ = make_link()
    rng = np.random.default_rng(0)
    parts = messages(STEP, rng)
    link.receive("joint_states", parts["joint_states"])
    for i in range(MAX_PENDING_STAMPS - 1):  # one part each of later stamps: the first still fits
        link.receive("target", messages((i + 2) * STEP, rng)["target"])
    assert link.receive("target", parts["target"]) is None
    assert link.receive("fingertip", parts["fingertip"]).stamp == STEP
    link, _, _ = make_link()
    link.receive("joint_states", parts["joint_states"])
    for i in range(MAX_PENDING_STAMPS):  # one more: the oldest is dropped
        link.receive("target", messages((i + 2) * STEP, rng)["target"])
    assert link.receive("target", parts["target"]) is None and link.receive("fingertip", parts["fingertip"]) is None


def test_an_invalid_state_raises_is_counted_and_warned_about_once_per_period():
    link, ports, clock = make_link()
    rng = np.random.default_rng(0)
    for stamp in (STEP, 2 * STEP):
        with pytest.raises(InvalidState):
            deliver(link, stamp, rng, joints=("joint0", "elbow"))
    assert link.dropped_states == 2 and "joint1" in link.last_drop_reason and link.latest is None
    assert len(ports.warnings("dropped invalid state")) == 1
    clock.now += WARNING_PERIOD
    with pytest.raises(InvalidState):
        deliver(link, 3 * STEP, rng, joints=("joint0", "elbow"))
    assert len(ports.warnings("dropped invalid state")) == 2 and ports.warnings("3 dropped so far")


def test_a_republished_state_gets_its_command_again_only_after_resend_after():
    link, ports, clock = make_link()
    rng = np.random.default_rng(0)
    state = deliver(link, STEP, rng)[-1]
    action = np.array([0.5, -0.5])
    link.send(state, action)
    deliver(link, STEP, rng)  # the heartbeat soon after: the command may be on its way
    assert len(ports.commands) == 1
    clock.now += RESEND_AFTER
    deliver(link, STEP, rng)
    assert len(ports.commands) == 2 and np.array_equal(ports.commands[1], action)
    assert link.resent_commands == 1 and ports.warnings("sending it again (1 so far)")
    link.idle()  # the episode ended: nothing to re-send
    clock.now += RESEND_AFTER
    deliver(link, STEP, rng)
    assert len(ports.commands) == 2


def test_a_state_older_than_the_answered_one_is_a_new_state_not_a_resend():
    """A sim that restarted publishes older stamps: SimLink hands them on, the loop decides (a restart)."""
    link, ports, clock = make_link()
    rng = np.random.default_rng(0)
    deliver(link, STEP, rng)
    link.send(deliver(link, 2 * STEP, rng)[-1], np.zeros(2))
    clock.now += RESEND_AFTER
    assert deliver(link, STEP, rng)[-1].stamp == STEP
    assert len(ports.commands) == 1 and link.resent_commands == 0


def test_a_reset_answer_names_the_state_an_episode_starts_from():
    link, ports, clock = make_link()
    assert link.request_reset(None) and link.reset_pending and ports.reset_seeds == [None]
    assert not link.reset_done(False, "busy") and not link.reset_pending and ports.warnings("reset refused: busy")
    assert link.request_reset(7) and ports.reset_seeds == [None, 7]
    assert not link.reset_done(True, "no json") and not link.reset_answered
    assert any(level == "error" and "without a state stamp" in message for level, message in ports.logs)
    link.request_reset(None)
    assert link.reset_done(True, answer(3 * STEP)) and link.reset_answered
    rng = np.random.default_rng(0)
    assert not link.take_reset_state(None)
    assert not link.take_reset_state(random_state(rng, stamp=2 * STEP))  # older than the reset's state
    assert link.take_reset_state(random_state(rng, stamp=3 * STEP)) and not link.reset_answered


def test_a_reset_request_the_sim_cannot_take_is_not_pending():
    link, ports, _ = make_link(service_ready=False)
    assert not link.request_reset(None) and not link.reset_pending and ports.resets == 0


def test_command_latency_and_reset_time_are_kept_for_the_diagnostics():
    link, _, clock = make_link()
    rng = np.random.default_rng(0)
    link.request_reset(None)
    clock.now += 0.004
    state = random_state(rng, received=clock.now - 0.001)
    link.send(state, np.zeros(2))
    link.record_reset_time()
    assert list(link.latencies) == [pytest.approx(0.001)] and list(link.reset_times) == [pytest.approx(0.004)]


def test_a_silent_sim_is_lost_once_then_logged_every_period_until_it_is_back():
    link, ports, clock = make_link()
    assert link.silence(clock.now) is None
    clock.now += SIM_TIMEOUT + 0.1
    assert link.silence(clock.now) == "lost" and link.sim_lost and not link.sim_heard
    assert ports.warnings("no state from the sim for 3.1 s; waiting for it (buffer kept: 123 transitions)")
    assert link.silence(clock.now) == "silent" and len(ports.logs) == 1
    clock.now += LOST_LOG_PERIOD
    assert link.silence(clock.now) == "silent" and ports.warnings("still waiting for the sim")
    deliver(link, STEP, np.random.default_rng(0))
    assert not link.sim_lost and ("info", "sim found") in ports.logs  # never heard before
    clock.now += SIM_TIMEOUT + 0.1
    assert link.silence(clock.now) == "lost"
    deliver(link, 2 * STEP, np.random.default_rng(0))
    assert ("info", "sim is back (buffer kept: 123 transitions)") in ports.logs


def test_forgetting_a_silent_sim_abandons_its_reset_and_its_partial_states():
    link, ports, _ = make_link()
    rng = np.random.default_rng(0)
    parts = messages(STEP, rng)
    link.receive("joint_states", parts["joint_states"])
    link.request_reset(None)
    link.forget_sim()
    assert ports.abandoned == 1 and not link.reset_pending
    link.receive("target", parts["target"])
    assert link.receive("fingertip", parts["fingertip"]) is None  # its first part is gone


def test_a_reset_without_an_answer_or_without_its_state_is_given_up():
    link, ports, clock = make_link()
    link.request_reset(None)
    clock.now += SIM_TIMEOUT
    assert not link.reset_due(clock.now) and ports.abandoned == 0  # not yet late: still pending
    clock.now += 0.1
    assert link.reset_due(clock.now) and ports.abandoned == 1 and ports.warnings("reset got no answer")
    link.request_reset(None)
    link.reset_done(True, answer(STEP))
    assert not link.reset_due(clock.now)  # answered, its state is on the way
    clock.now += SIM_TIMEOUT + 0.1
    assert link.reset_due(clock.now) and not link.reset_answered and ports.abandoned == 1
