"""Reporter and the record builders alone: what goes out per episode and in which order, progress lines,
the phase, the diagnostics values (a real tiny agent and SimLink, recording ports, no DDS)."""
import dataclasses
import math

import numpy as np
import pytest
import torch

from control_helpers import SIM_TIMEOUT, TINY, Clock, Ports, complete_episode
from winflow_common.graph import AdaptationRecord
from winflow_ros.control.ports import OnlineSettings
from winflow_ros.control.reporting import Reporter, TrainedEpisode, adaptation_record, episode_record
from winflow_ros.control.sim_link import SimLink
from winflow_ros.env import task
from winflow_ros.flownets import WINFlowNetsAgent

LOSSES = {"flow_loss": 1.5, "retrieval_loss": 0.25, "retrieval_lr": 3e-4}
NO_LOSSES = {"flow_loss": None, "retrieval_loss": None, "retrieval_lr": 3e-4}
DETECTION = {"kind": "change", "env_step": 500, "change_step": 450, "signal": 0.05, "baseline": 0.002,
             "statistic": 8.0}


@pytest.fixture(autouse=True)
def one_thread():
    torch.set_num_threads(1)


@pytest.fixture(scope="module")
def agent():
    return WINFlowNetsAgent(TINY, task.OBSERVATION_SIZE, task.ACTION_SIZE)


def make_reporter(**settings):
    ports = Ports()
    settings = OnlineSettings(realtime=False, sim_timeout=SIM_TIMEOUT, **settings)
    return Reporter(settings, ports), ports, settings


def outcome(agent, seed=0, evaluation=False, training=True, losses=LOSSES, adaptation=None, phase="dual"):
    episode = complete_episode(agent, np.random.default_rng(seed), evaluation=evaluation, training=training)
    return TrainedEpisode(episode, episode_record(agent, episode, losses), losses, adaptation, phase)


def test_the_episode_record_holds_the_agents_counters_and_the_episodes_own_fields(agent):
    episode = complete_episode(agent, np.random.default_rng(0), evaluation=True)
    record = episode_record(agent, episode, NO_LOSSES)
    assert (record.episode, record.env_steps, record.buffer_size) == (agent.episodes, agent.env_steps, agent.buffer_size)
    assert record.episode_return == episode.episode_return and record.phase == episode.phase
    assert record.evaluation and (record.evaluation_round, record.evaluation_index) == (1, 0)
    assert record.sim_time == episode.state.stamp * 1e-9 and record.pretrain_env_steps is None


def test_the_adaptation_record_reacts_until_the_monitors_end_or_not_at_all(agent):
    record = adaptation_record(agent, DETECTION, sim_time=12.5)
    assert (record.kind, record.env_step, record.change_step, record.sim_time) == ("change", 500, 450, 12.5)
    assert record.reacting_until == agent.monitor.reacting_until and math.isnan(record.changed_share)
    assert adaptation_record(agent, {**DETECTION, "changed_share": 0.3}, None).changed_share == 0.3
    assert math.isnan(record.authority) and adaptation_record(agent, {**DETECTION, "authority": 0.25}, None).authority == 0.25
    agent_without_reaction = WINFlowNetsAgent(TINY.replace(reaction=False), task.OBSERVATION_SIZE, task.ACTION_SIZE)
    assert adaptation_record(agent_without_reaction, DETECTION, None).reacting_until == 500
    assert adaptation_record(agent, {**DETECTION, "reacted": False}, None).reacting_until == 500   # below the floor


def test_a_report_publishes_the_adaptation_then_the_phase_then_the_episode_record_last(agent):
    reporter, ports, _ = make_reporter()
    adaptation = AdaptationRecord(kind="change", env_step=500, change_step=450, signal=0.05, baseline=0.002,
                                  statistic=8.0, reacting_until=5500, sim_time=1.0)
    reporter.report(outcome(agent, adaptation=adaptation))
    assert ports.events == ["adaptation", "phase", "episode"] and ports.phases == ["dual"]
    assert ports.warnings("fault monitor: change of the arm detected at env step 500 (began near 450; "
                          "signal 0.05, baseline 0.002); reacting until env step 5500")
    assert ports.training_returns == [ports.records[0]["return"]]
    reporter.report(outcome(agent, adaptation=dataclasses.replace(adaptation, changed_share=0.42)))
    assert ports.warnings("signal 0.05, baseline 0.002; 42% of its transitions changed); reacting until")
    reporter.report(outcome(agent, adaptation=dataclasses.replace(adaptation, changed_share=0.9, authority=0.25)))
    assert ports.warnings("90% of its transitions changed; the actuators move it 25% as far as before); reacting")
    reporter.report(outcome(agent, adaptation=dataclasses.replace(adaptation, flow_reset="last")))
    assert ports.warnings("reacting until env step 5500, F re-initialised (its output layer)")


def test_evaluation_and_act_only_returns_stay_off_the_training_return_topic(agent):
    reporter, ports, _ = make_reporter()
    reporter.report(outcome(agent, evaluation=True, losses=NO_LOSSES))
    reporter.report(outcome(agent, training=False, losses=NO_LOSSES))
    assert ports.training_returns == [None, None] and ports.events == ["phase", "episode", "episode"]
    assert ports.infos("evaluation episode after")  # an evaluation is always logged


def test_the_phase_goes_out_on_a_change_only():
    reporter, ports, _ = make_reporter()
    for phase in ("warmup", "warmup", "dual", "dual"):
        reporter.publish_phase(phase)
    assert ports.phases == ["warmup", "dual"] and ports.infos("phase: ") == ["phase: warmup", "phase: dual"]


def test_progress_lines_come_every_n_training_or_act_only_episodes_not_counting_evaluations(agent):
    reporter, ports, settings = make_reporter(log_every_episodes=2)
    for received in (1.0, 1.5, 2.0):
        reporter.step(received)
    for kind in ("train", "evaluation", "train", "train", "act-only"):
        reporter.report(outcome(agent, evaluation=kind == "evaluation", training=kind != "act-only",
                                losses=LOSSES if kind == "train" else NO_LOSSES))
    lines = [m for m in ports.infos("") if not m.startswith(("phase", "evaluation"))]
    assert len(lines) == 2 and lines[0].startswith(f"episode {agent.episodes} | env steps {agent.env_steps} | phase ")
    assert "(mean of last 2: " in lines[0] and "flow_loss 1.5 retrieval_loss 0.25" in lines[0]
    assert lines[0].endswith(" | 2 steps/s")  # 2 steps in 1 s of arrivals
    assert lines[1].startswith("act-only episode | return ")


def test_the_diagnostics_report_the_link_the_agent_and_the_last_returns(agent):
    reporter, ports, settings = make_reporter()
    link = SimLink(settings, ports, Clock(), buffer_size=lambda: 0)
    problems, values = reporter.diagnostics(agent, link, discarded_episodes=2, training_backlog=1)
    assert problems == ["no state from the sim"]
    assert values["mode"] == "lockstep" and values["phase"] == agent.phase and values["last_return"] == ""
    assert values["discarded_episodes"] == "2" and values["training_backlog"] == "1"
    assert values["latency_samples"] == "0" and values["latency_p50_ms"] == "" and values["reset_p50_ms"] == ""
    trained = outcome(agent)
    reporter.report(trained)
    reporter.report(outcome(agent, evaluation=True, losses=NO_LOSSES, seed=1))
    _, values = reporter.diagnostics(agent, link, 0, 0)
    assert values["last_return"] == f"{trained.episode.episode_return:.4f}"
    assert values["flow_loss"] == "1.5" and values["retrieval_lr"] == "0.0003" and values["last_eval_return"]
