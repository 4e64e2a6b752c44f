"""EpisodeTrainer alone, with a real tiny agent: inline and threaded training, actor staging, stale episodes."""
import numpy as np
import pytest
import torch

from control_helpers import TINY, complete_episode, wait_for
from winflow_ros.control.training import EpisodeTrainer
from winflow_ros.env import task
from winflow_ros.flownets import WINFlowNetsAgent


@pytest.fixture(autouse=True)
def one_thread():
    torch.set_num_threads(1)


def new_agent(config=TINY):
    return WINFlowNetsAgent(config, task.OBSERVATION_SIZE, task.ACTION_SIZE)


def make_trainer(realtime=False, agent=None):
    updates, reports = [], []
    trainer = EpisodeTrainer(agent or new_agent(), realtime, lambda a, e: updates.append((a, e)), reports.append)
    return trainer, updates, reports


def test_lockstep_trains_on_a_submitted_episode_and_reports_its_record():
    trainer, updates, reports = make_trainer()
    episode = complete_episode(trainer.agent, np.random.default_rng(0))
    trainer.submit(episode)
    (outcome,) = reports
    agent = trainer.agent
    assert agent.env_steps == task.EPISODE_STEPS and agent.buffer_size == task.EPISODE_STEPS
    assert outcome.episode is episode and outcome.phase == "dual" == agent.phase and outcome.adaptation is None
    record = outcome.record
    assert (record.episode, record.env_steps, record.phase, record.training) == (1, task.EPISODE_STEPS, "warmup", True)
    assert record.episode_return == episode.episode_return and record.losses is outcome.losses
    assert set(outcome.losses) == {"flow_loss", "retrieval_loss", "retrieval_lr"} and outcome.losses["retrieval_loss"]
    assert updates == [(agent, episode)]
    assert not trainer.thread.is_alive() and trainer.backlog == 0


@pytest.mark.parametrize("kind", ["evaluation", "act-only"])
def test_evaluation_and_act_only_episodes_leave_the_agent_as_it_was(kind):
    trainer, _, reports = make_trainer()
    episode = complete_episode(trainer.agent, np.random.default_rng(0), evaluation=kind == "evaluation",
                               training=kind != "act-only")
    before = trainer.agent.episodes, trainer.agent.env_steps, trainer.agent.buffer_size
    trainer.submit(episode)
    (outcome,) = reports
    assert (trainer.agent.episodes, trainer.agent.env_steps, trainer.agent.buffer_size) == before
    assert outcome.losses == {"flow_loss": None, "retrieval_loss": None, "retrieval_lr": trainer.agent.retrieval_lr}
    assert outcome.record.evaluation == (kind == "evaluation") and outcome.record.training == (kind != "act-only")


def test_an_episode_of_the_agent_before_a_load_is_counted_not_trained():
    trainer, updates, reports = make_trainer()
    old = complete_episode(trainer.agent, np.random.default_rng(0), generation=trainer.generation)
    loaded = new_agent(TINY.replace(seed=1))
    summary = trainer.replace_agent(loaded)
    assert trainer.agent is loaded and trainer.generation == 1 and summary.startswith("phase warmup, 0 episodes")
    trainer.submit(old)
    assert trainer.stale_episodes == 1 and reports == [] and updates == [] and loaded.env_steps == 0


def test_parameters_reach_the_agent():
    trainer, _, _ = make_trainer()
    config = TINY.replace(flow_updates_per_episode=3)
    trainer.apply(config, False)
    assert trainer.agent.config is config and not trainer.agent.training
    trainer.apply(None, True)
    assert trainer.agent.config is config and trainer.agent.training


def test_lockstep_acts_with_the_agent_and_realtime_with_its_actor_copy():
    lockstep, _, _ = make_trainer()
    realtime, _, _ = make_trainer(realtime=True)
    try:
        obs = np.zeros(task.OBSERVATION_SIZE, dtype=np.float32)
        assert lockstep.actor is None and realtime.actor is not None
        for trainer in (lockstep, realtime):
            action = trainer.act(obs, deterministic=False)
            assert action.shape == (task.ACTION_SIZE,) and np.all(np.abs(action) <= 1)
    finally:
        realtime.stop()


def test_realtime_trains_in_its_thread_and_the_next_episode_start_takes_the_staged_actor():
    trainer, _, reports = make_trainer(realtime=True)
    try:
        first_actor = trainer.actor
        assert trainer.thread.is_alive() and trainer.next_phase == "warmup"
        assert trainer.start_episode() == "warmup" and trainer.actor is first_actor  # nothing staged yet
        trainer.submit(complete_episode(trainer.agent, np.random.default_rng(0)))
        wait_for(lambda: reports)
        # Staged, not yet swapped in: the episode in progress keeps its actor.
        assert trainer.actor is first_actor and trainer.next_phase == "dual"
        assert trainer.start_episode() == "dual" and trainer.actor is not first_actor
        second_actor = trainer.actor
        assert trainer.start_episode() == "dual" and trainer.actor is second_actor  # swapped once per update
    finally:
        trainer.stop()
    assert not trainer.thread.is_alive()


def test_a_load_in_realtime_gives_fresh_actors_of_the_loaded_agent():
    trainer, _, _ = make_trainer(realtime=True)
    try:
        first_actor = trainer.actor
        loaded = new_agent(TINY.replace(seed=1))
        trainer.replace_agent(loaded)
        assert trainer.actor is not first_actor and trainer.next_phase == loaded.phase
        assert trainer.start_episode() == loaded.phase
    finally:
        trainer.stop()
