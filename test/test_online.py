"""The policy node's online loop without a graph: episodes, resets, the watchdog, staging, training off.

Messages are plain objects shaped like JointState and PointStamped; the ports record what the loop
sends; the clock is a number the test moves (control_helpers.py). Each part alone: test_control_*.py;
the DDS tests (test_policy_node.py) cover the wiring.
"""
import json

import numpy as np
import pytest
import torch

from control_helpers import SIM_TIMEOUT, TINY, Clock, Ports, messages, wait_for
from winflow_ros.env import task
from winflow_ros.flownets import WINFlowNetsAgent
from winflow_ros.control.online import OnlineLoop
from winflow_ros.control.ports import OnlineSettings
from winflow_ros.control.sim_link import RESEND_AFTER


@pytest.fixture(autouse=True)
def one_thread():
    torch.set_num_threads(1)


class Sim:
    """Publishes one state per control step (20 ms of sim time) and answers resets."""

    def __init__(self, loop, ports, clock, seed=0):
        self.loop, self.ports, self.clock = loop, ports, clock
        self.rng = np.random.default_rng(seed)
        self.stamp = 0

    def publish(self, **kwargs):
        self.stamp += 20_000_000
        self.clock.now += 0.001
        for part, msg in messages(self.stamp, self.rng, **kwargs).items():
            self.loop.on_message(part, msg)
        return self.stamp

    def republish(self):
        for part, msg in messages(self.stamp, self.rng).items():
            self.loop.on_message(part, msg)

    def answer_reset(self):
        """The sim's reset: publish the reset state, then answer with its stamp."""
        stamp = self.publish()
        self.loop.on_reset_done(True, json.dumps({"stamp": {"sec": stamp // 10**9, "nanosec": stamp % 10**9}}))

    def episode(self):
        """Answer the pending reset and step until the episode's record is out."""
        records = len(self.ports.records)
        self.answer_reset()
        for _ in range(task.EPISODE_STEPS):
            self.publish()
        wait_for(lambda: len(self.ports.records) > records)


def make_loop(realtime=False, config=TINY, **settings):
    ports, clock = Ports(), Clock()
    agent = WINFlowNetsAgent(config, task.OBSERVATION_SIZE, task.ACTION_SIZE)
    loop = OnlineLoop(agent, OnlineSettings(realtime=realtime, sim_timeout=SIM_TIMEOUT, **settings), ports, clock)
    sim = Sim(loop, ports, clock)
    sim.publish()  # the first state: the loop asks for a reset before it acts
    return loop, ports, clock, sim


def test_the_first_state_asks_for_a_reset_and_the_reset_state_starts_the_episode():
    loop, ports, _, sim = make_loop()
    assert ports.resets == 1 and ports.commands == [] and ports.phases == ["warmup"]
    sim.publish()  # a state before the reset's answer is not an episode start
    assert ports.commands == []
    sim.answer_reset()
    assert len(ports.commands) == 1


def test_a_state_that_comes_before_the_reset_answer_starts_the_episode_at_the_answer():
    loop, ports, _, sim = make_loop()
    stamp = sim.publish()
    assert ports.commands == []
    loop.on_reset_done(True, json.dumps({"stamp": {"sec": 0, "nanosec": stamp}}))
    assert len(ports.commands) == 1


def test_an_episode_is_50_commands_then_one_record_and_a_reset():
    loop, ports, _, sim = make_loop()
    sim.episode()
    assert len(ports.commands) == task.EPISODE_STEPS
    assert ports.resets == 2  # the first state's and the episode end's
    (record,) = ports.records
    assert record["env_steps"] == task.EPISODE_STEPS and record["episode"] == 1 and record["phase"] == "warmup"
    assert record["training"] and not record["evaluation"] and record["buffer_size"] == task.EPISODE_STEPS
    assert ports.training_returns == [record["return"]] and record["return"] < 0
    # The warm-up's end is published as a phase change.
    assert ports.phases == ["warmup", "dual"] and loop.agent.phase == "dual"


def test_evaluation_rounds_run_on_fixed_targets_and_are_neither_stored_nor_trained():
    """After every 2 dual training episodes a round of 3 greedy episodes, reset with seeds eval_seed + i;
    the first training episode after a round reseeds the sim's training stream."""
    loop, ports, _, sim = make_loop(eval_every_episodes=2, eval_episodes=3, eval_seed=500)
    for _ in range(8):  # warm-up, dual, dual, 3 evaluations, dual, dual
        sim.episode()
    assert [r["evaluation"] for r in ports.records] == [False, False, False, True, True, True, False, False]
    assert [(r.get("evaluation_round"), r.get("evaluation_index")) for r in ports.records[3:6]] == [(1, 0), (1, 1), (1, 2)]
    assert all(r["env_steps"] == 3 * task.EPISODE_STEPS for r in ports.records[2:6])
    assert ports.records[5]["buffer_size"] == 3 * task.EPISODE_STEPS
    assert ports.training_returns[3:6] == [None] * 3  # learning/episode_return carries training episodes only
    # Resets: the first one, then one after each episode. The reset after episode 3 starts evaluation 0,
    # the one after episode 6 reseeds the training stream, the one after episode 8 starts the next round.
    seeds = ports.reset_seeds
    assert seeds[:3] == [None, None, None] and seeds[3:6] == [500, 501, 502]
    assert isinstance(seeds[6], int) and seeds[6] not in (500, 501, 502) and seeds[7:] == [None, 500]


def test_with_training_off_episodes_act_only_and_nothing_is_stored():
    loop, ports, _, sim = make_loop()
    sim.episode()
    loop.apply(None, False)
    sim.episode()
    act_only = ports.records[-1]
    assert not act_only["training"] and act_only["env_steps"] == task.EPISODE_STEPS
    assert loop.agent.buffer_size == task.EPISODE_STEPS and not loop.agent.training
    loop.apply(None, True)
    sim.episode()
    assert ports.records[-1]["training"] and ports.records[-1]["env_steps"] == 2 * task.EPISODE_STEPS


def test_training_turned_off_mid_episode_stores_nothing_of_that_episode():
    loop, ports, _, sim = make_loop()
    sim.answer_reset()
    for _ in range(10):
        sim.publish()
    loop.apply(None, False)  # mid-episode: the record keeps the mode the episode began in
    for _ in range(task.EPISODE_STEPS - 10):
        sim.publish()
    assert ports.records[-1]["training"] and loop.agent.env_steps == 0 and loop.agent.buffer_size == 0


def test_a_lost_command_is_sent_again_when_the_sim_republishes_its_state():
    loop, ports, clock, sim = make_loop()
    sim.answer_reset()
    sim.republish()  # the heartbeat, soon after the command: the command may be on its way
    assert len(ports.commands) == 1
    clock.now += RESEND_AFTER + 0.01
    sim.republish()
    assert len(ports.commands) == 2 and np.array_equal(ports.commands[0], ports.commands[1])
    assert loop.resent_commands == 1 and ports.warnings("sending it again")


def test_an_invalid_state_is_dropped_counted_and_discards_the_episode():
    loop, ports, _, sim = make_loop()
    sim.answer_reset()
    sim.publish()
    sim.publish(joints=("joint0", "elbow"))
    assert loop.dropped_states == 1 and loop.discarded_episodes == 1
    assert ports.warnings("dropped invalid state") and ports.warnings("discarded the episode in progress (1 steps)")
    problems, values = loop.diagnostics()
    assert values["dropped_states"] == "1" and "joint1" in values["last_drop_reason"]
    assert any("invalid states dropped" in problem for problem in problems)


def test_a_sim_that_goes_back_in_time_discards_the_episode():
    loop, ports, _, sim = make_loop()
    sim.answer_reset()
    sim.publish()
    sim.stamp = 0  # the sim restarted
    sim.publish()
    assert loop.discarded_episodes == 1 and ports.warnings("sim time went back")


def test_the_watchdog_waits_for_a_silent_sim_then_goes_on_with_the_buffer():
    loop, ports, clock, sim = make_loop()
    sim.episode()
    sim.answer_reset()
    sim.publish()
    clock.now += SIM_TIMEOUT + 0.1
    loop.watchdog()
    assert loop.sim_lost and loop.discarded_episodes == 1
    assert ports.warnings("no state from the sim") and "no state from the sim" in loop.diagnostics()[0]
    loop.watchdog()  # still silent: no second warning yet
    assert len(ports.warnings("no state from the sim")) == 1
    sim.publish()
    assert not loop.sim_lost and ("info", f"sim is back (buffer kept: {task.EPISODE_STEPS} transitions)") in ports.logs
    loop.watchdog()  # back, with no episode and no reset in flight: it asks for one
    sim.episode()
    assert loop.agent.env_steps == 2 * task.EPISODE_STEPS


def test_a_reset_without_an_answer_is_abandoned_and_asked_again():
    loop, ports, clock, sim = make_loop()
    assert ports.resets == 1
    clock.now += 1.0
    sim.publish()  # the sim is there (it keeps publishing), but the reset answer never comes
    clock.now += SIM_TIMEOUT
    sim.publish()
    loop.watchdog()
    assert ports.abandoned == 1 and ports.resets == 2 and ports.warnings("reset got no answer")


def test_a_reset_waits_for_the_service():
    ports, clock = Ports(service_ready=False), Clock()
    agent = WINFlowNetsAgent(TINY, task.OBSERVATION_SIZE, task.ACTION_SIZE)
    loop = OnlineLoop(agent, OnlineSettings(realtime=False, sim_timeout=SIM_TIMEOUT), ports, clock)
    sim = Sim(loop, ports, clock)
    sim.publish()
    assert ports.resets == 0 and ports.commands == []
    ports.service_ready = True
    loop.watchdog()
    assert ports.resets == 1


def test_realtime_trains_in_its_thread_and_the_next_episode_acts_with_the_staged_actor():
    loop, ports, _, sim = make_loop(realtime=True)
    try:
        first_actor = loop._training.actor
        sim.episode()  # the warm-up episode, trained by the training thread
        assert ports.records[-1]["phase"] == "warmup" and loop.agent.phase == "dual"
        sim.episode()
        # The episode began after the update: it acted with the refreshed copy and in its phase.
        assert ports.records[-1]["phase"] == "dual" and loop._training.actor is not first_actor
        assert loop.agent.env_steps == 2 * task.EPISODE_STEPS
    finally:
        loop.stop()
    assert not loop._training.thread.is_alive()


def test_loading_a_checkpoint_replaces_the_agent_and_discards_the_episode_in_progress(tmp_path):
    loop, ports, _, sim = make_loop(checkpoint_path=tmp_path / "policy.ckpt")
    sim.episode()
    assert "saved" in loop.save_checkpoint() and (tmp_path / "policy.ckpt").is_file()
    sim.episode()
    sim.answer_reset()
    sim.publish()
    message = loop.load_checkpoint(TINY)
    assert f"{task.EPISODE_STEPS} env steps" in message and loop.agent.env_steps == task.EPISODE_STEPS
    assert loop.discarded_episodes == 1
    sim.episode()
    assert ports.records[-1]["env_steps"] == 2 * task.EPISODE_STEPS


def test_periodic_checkpoints_are_written_and_logged(tmp_path):
    loop, ports, _, sim = make_loop(checkpoint_every_episodes=2, checkpoint_path=tmp_path / "policy.ckpt")
    sim.episode()
    assert not (tmp_path / "policy.ckpt").exists()
    sim.episode()
    assert (tmp_path / "policy.ckpt").is_file()
    assert any(level == "info" and message.startswith(f"checkpoint {tmp_path / 'policy.ckpt'} | 2 episodes")
               for level, message in ports.logs)


def test_progress_lines_come_every_n_reported_episodes():
    loop, ports, _, sim = make_loop(log_every_episodes=2)
    for _ in range(4):
        sim.episode()
    progress = [message for level, message in ports.logs if message.startswith("episode ")]
    assert [line.split(" | ")[0] for line in progress] == ["episode 2", "episode 4"]


def test_a_detection_is_published_logged_and_makes_the_diagnostics_warn():
    """A hair-trigger detector on G's whole-episode error (the sim's states are random here, so the local
    ratio stays near 1): the first change it declares goes out on the adaptation port, as a warning line,
    and the diagnostics report the reaction while it lasts. On random states G's model measures no change
    of the arm (a changed share below the default floor), so the floor is off here to make it react."""
    config = TINY.replace(detector_signal="episode", detector_threshold=0.05, detector_drift=0.01,
                          detector_min_spread=0.01, adapt_steps=10_000, adapt_react_min_change=0.0)
    loop, ports, _, sim = make_loop(config=config, eval_every_episodes=0)
    while not ports.adaptations and len(ports.records) < 120:  # it fires after 76-87 episodes, as the seeds fall
        sim.episode()
    (record,) = ports.adaptations
    agent = loop.agent
    assert record["kind"] == "change" and record["env_step"] == agent.detections[0]["env_step"]
    assert record["reacting_until"] == record["env_step"] + 10_000
    assert record["sim_time"] == pytest.approx(ports.records[-1]["sim_time"])
    # A detection needs a full baseline: the warm-up episode, then 40 dual episodes of history.
    assert record["env_step"] >= (1 + 40) * task.EPISODE_STEPS
    assert ports.warnings(f"change of the arm detected at env step {record['env_step']}")
    problems, values = loop.diagnostics()
    assert any("adapting to a change of the arm" in problem for problem in problems)
    assert values["detections"] == "1" and values["last_detection"] == f"change at {record['env_step']}"
