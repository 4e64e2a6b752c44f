"""EpisodeSchedule alone: evaluation rounds, their reset seeds, the training stream's reseed, transitions."""
import numpy as np
import pytest

from control_helpers import SIM_TIMEOUT, random_state
from winflow_ros.control.episodes import EpisodeSchedule
from winflow_ros.control.ports import OnlineSettings
from winflow_ros.env import task

AGENT_SEED = 3


def make_schedule(**settings):
    return EpisodeSchedule(OnlineSettings(realtime=False, sim_timeout=SIM_TIMEOUT, **settings))


def run(schedule, phase, training=True, sent=True):
    """Plan a reset (sent: the sim took it), start its episode, finish it: (plan, the episode)."""
    index, seed = schedule.plan(phase, training, AGENT_SEED)
    if sent:
        schedule.planned(index, seed)
    episode = schedule.begin(random_state(np.random.default_rng(0)), phase, training, agent_generation=0)
    return (index, seed), schedule.finish()


def test_rounds_follow_every_n_dual_training_episodes_on_fixed_seeds_then_reseed_training():
    schedule = make_schedule(eval_every_episodes=2, eval_episodes=3, eval_seed=500)
    assert run(schedule, "warmup")[0] == (None, None)  # warm-up episodes do not count
    assert [run(schedule, "dual")[0] for _ in range(2)] == [(None, None)] * 2
    evaluations = [run(schedule, "dual") for _ in range(3)]
    assert [plan for plan, _ in evaluations] == [(0, 500), (1, 501), (2, 502)]
    assert [(e.evaluation, e.evaluation_round, e.evaluation_index) for _, e in evaluations] == \
        [(True, 1, 0), (True, 1, 1), (True, 1, 2)]
    reseed = np.random.SeedSequence([AGENT_SEED, 1]).generate_state(1)[0] >> 1
    (plan, episode) = run(schedule, "dual")
    assert plan == (None, int(reseed)) and not episode.evaluation
    assert run(schedule, "dual")[0] == (None, None)  # reseeded once
    assert run(schedule, "dual")[0] == (0, 500)  # the next round, after two more dual episodes


def test_a_reset_the_sim_did_not_take_is_planned_again_in_the_same_round():
    schedule = make_schedule(eval_every_episodes=1, eval_episodes=2)
    run(schedule, "dual")
    assert schedule.plan("dual", True, AGENT_SEED) == (0, task.EVAL_SEED)  # not sent
    assert schedule.plan("dual", True, AGENT_SEED) == (0, task.EVAL_SEED)
    _, episode = run(schedule, "dual")
    assert episode.evaluation_round == 1 and episode.evaluation_index == 0


@pytest.mark.parametrize("settings", [{"eval_every_episodes": 0}, {"eval_every_episodes": 1, "eval_episodes": 0}])
def test_no_rounds_when_they_are_switched_off(settings):
    schedule = make_schedule(**settings)
    assert [run(schedule, "dual")[0] for _ in range(4)] == [(None, None)] * 4


def test_with_training_off_no_round_starts_and_episodes_are_act_only():
    schedule = make_schedule(eval_every_episodes=1, eval_episodes=2)
    run(schedule, "dual")
    plan, episode = run(schedule, "dual", training=False)
    assert plan == (None, None) and not episode.evaluation and episode.deterministic and not episode.trained
    # Training back on: the round that was due comes now.
    assert run(schedule, "dual")[0] == (0, task.EVAL_SEED)


def test_an_act_only_episode_is_no_evaluation_even_when_one_was_planned():
    schedule = make_schedule(eval_every_episodes=1, eval_episodes=2)
    run(schedule, "dual")
    index, seed = schedule.plan("dual", True, AGENT_SEED)
    schedule.planned(index, seed)
    episode = schedule.begin(random_state(np.random.default_rng(0)), "dual", False, agent_generation=0)
    assert index == 0 and not episode.evaluation and episode.evaluation_index is None


def test_an_episode_closes_one_transition_per_state_and_ends_after_its_last_step():
    schedule = make_schedule()
    rng = np.random.default_rng(1)
    first = random_state(rng)
    episode = schedule.begin(first, "dual", True, agent_generation=2)
    assert schedule.current is episode and episode.agent_generation == 2 and episode.trained
    expected_return, previous = 0.0, first
    for step in range(task.EPISODE_STEPS):
        episode.action = rng.uniform(-1, 1, 2).astype(np.float32)
        state = random_state(rng, stamp=previous.stamp + 20_000_000)
        done = schedule.step(state)
        assert done == (step + 1 == task.EPISODE_STEPS)
        reward, distance = task.reward(state.fingertip, state.target, episode.action)
        transition = episode.transitions[-1]
        assert transition.obs is previous.obs and transition.next_obs is state.obs and transition.reward == reward
        assert transition.distance == distance and transition.episode_end == done and episode.state is state
        expected_return += reward
        previous = state
    assert episode.episode_return == expected_return
    assert schedule.finish() is episode and schedule.current is None


def test_discarding_forgets_the_episode_in_progress():
    schedule = make_schedule()
    assert schedule.discard() is None
    episode = schedule.begin(random_state(np.random.default_rng(0)), "warmup", True, agent_generation=0)
    assert schedule.discard() is episode and schedule.current is None
