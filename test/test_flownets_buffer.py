"""EpisodeReplayBuffer: whole episodes in preallocated float32 arrays, ring eviction, padding, state round trip."""
from __future__ import annotations

import numpy as np
import pytest

from winflow_ros.flownets.buffer import EpisodeReplayBuffer


def _fill(buffer: EpisodeReplayBuffer, lengths: list[int], first_id: int = 0) -> int:
    """Episodes whose transitions carry (episode id, step) in obs[0:2] and the step's reward = id."""
    episode_id = first_id
    for length in lengths:
        for step in range(length):
            obs = np.array([episode_id, step, 0.0], np.float32)
            buffer.add(obs, np.array([step / 10.0], np.float32), float(episode_id), obs + 1.0, 0.1 * step, step == length - 1)
        buffer.close_episode()
        episode_id += 1
    return episode_id


def test_arrays_are_preallocated_float32_and_small_for_a_million_transitions():
    buffer = EpisodeReplayBuffer(1_000_000, state_dim=10, action_dim=2)
    arrays = [buffer.obs, buffer.action, buffer.reward, buffer.next_obs, buffer.distance]
    assert all(array.dtype == np.float32 and len(array) == 1_000_000 for array in arrays)
    total = sum(a.nbytes for a in vars(buffer).values() if isinstance(a, np.ndarray))
    assert total < 150 * 2**20  # about 109 MB for Reacher's 10 + 2 dimensions


def test_sampled_episodes_are_whole_ordered_and_padded():
    buffer = EpisodeReplayBuffer(100, state_dim=3, action_dim=1)
    _fill(buffer, [3, 5])
    batch = buffer.sample_episodes(64, np.random.default_rng(0))
    assert batch.obs.shape == (64, 5, 3) and batch.mask.shape == (64, 5)
    lengths = batch.mask.sum(axis=1)
    assert set(lengths.tolist()) == {3, 5}
    for row in range(64):
        n = lengths[row]
        ids = batch.obs[row, :n, 0]
        assert np.all(ids == ids[0]) and np.array_equal(batch.obs[row, :n, 1], np.arange(n))
        assert np.array_equal(batch.next_obs[row, :n], batch.obs[row, :n] + 1.0)
        assert batch.terminal[row].tolist() == [t == n - 1 for t in range(5)]
        # a_{t+1} for every step but the last, zeros there and in the padding
        assert np.allclose(batch.next_action[row, : n - 1, 0], np.arange(1, n) / 10.0)
        assert np.all(batch.next_action[row, n - 1:] == 0.0)
        assert np.allclose(batch.distance[row, :n], 0.1 * np.arange(n))
        assert np.all(np.isfinite(batch.obs[row]))


def test_sampled_steps_carry_the_next_action_of_their_own_episode_only():
    buffer = EpisodeReplayBuffer(10, state_dim=3, action_dim=1)
    _fill(buffer, [4, 4])
    _fill(buffer, [4], first_id=2)   # wraps: slots 8, 9, 0, 1
    step = np.array([0.0, 0.0, 0.0], np.float32)
    buffer.add(step + 5.0, np.array([0.9], np.float32), -1.0, step + 6.0, 0.5, False)  # open episode, slot 2
    batch = buffer.sample_steps(400, np.random.default_rng(3))
    assert batch.obs.shape == (400, 1, 3) and batch.mask.all()
    episode, position = batch.obs[:, 0, 0], batch.obs[:, 0, 1]
    assert np.array_equal(batch.next_obs, batch.obs + 1.0)
    closed = episode < 5.0
    last = closed & (position == 3)
    assert np.array_equal(batch.terminal[:, 0], last)
    inner = closed & ~last
    assert np.allclose(batch.next_action[inner, 0, 0], (position[inner] + 1) / 10.0)
    # No next action after an episode end, nor after the newest transition of the open episode.
    assert np.all(batch.next_action[~inner] == 0.0) and (~closed).any() and last.any()
    # Every filled slot is samplable: episode 0's last step (slot 3) outlives the rest of its episode.
    assert set(episode.tolist()) == {0.0, 1.0, 2.0, 5.0} and set(position[episode == 0.0].tolist()) == {3.0}


def test_ring_drops_the_oldest_episode_when_its_start_is_overwritten():
    buffer = EpisodeReplayBuffer(10, state_dim=3, action_dim=1)
    _fill(buffer, [4, 4])            # episodes 0 and 1: slots 0..7
    assert (buffer.episodes, buffer.size) == (2, 8)
    _fill(buffer, [4], first_id=2)   # slots 8, 9, 0, 1: overwrites episode 0's start
    assert (buffer.episodes, buffer.size) == (2, 10)
    batch = buffer.sample_episodes(200, np.random.default_rng(1))
    seen = set(batch.obs[:, 0, 0].tolist())
    assert seen == {1.0, 2.0}
    wrapped = batch.obs[batch.obs[:, 0, 0] == 2.0][0]
    assert np.array_equal(wrapped[:, 1], np.arange(4))  # the episode that wraps around reads in order
    # Single transitions: every slot holds data, including episode 0's tail (slots 2, 3).
    obs, _, _ = buffer.sample_transitions(500, np.random.default_rng(2))
    assert set(obs[:, 0].tolist()) == {0.0, 1.0, 2.0}


def test_episode_longer_than_capacity_is_refused():
    buffer = EpisodeReplayBuffer(3, state_dim=3, action_dim=1)
    obs = np.zeros(3, np.float32)
    for _ in range(3):
        buffer.add(obs, np.zeros(1, np.float32), 0.0, obs, 0.0, False)
    with pytest.raises(ValueError, match="longer than the buffer capacity"):
        buffer.add(obs, np.zeros(1, np.float32), 0.0, obs, 0.0, False)


def test_empty_buffer_sampling_is_refused():
    buffer = EpisodeReplayBuffer(10, state_dim=3, action_dim=1)
    with pytest.raises(ValueError, match="empty"):
        buffer.sample_transitions(1, np.random.default_rng(0))
    _fill(buffer, [2])
    buffer.add(np.zeros(3, np.float32), np.zeros(1, np.float32), 0.0, np.zeros(3, np.float32), 0.0, False)
    assert buffer.open_length == 1
    fresh = EpisodeReplayBuffer(10, state_dim=3, action_dim=1)
    fresh.add(np.zeros(3, np.float32), np.zeros(1, np.float32), 0.0, np.zeros(3, np.float32), 0.0, False)
    with pytest.raises(ValueError, match="without a complete episode"):
        fresh.sample_episodes(1, np.random.default_rng(0))


def test_discarding_the_open_episode_frees_its_slots():
    buffer = EpisodeReplayBuffer(10, state_dim=3, action_dim=1)
    _fill(buffer, [3])
    obs = np.full(3, 9.0, np.float32)
    buffer.add(obs, np.zeros(1, np.float32), 0.0, obs, 0.0, False)
    buffer.discard_open_episode()
    assert (buffer.size, buffer.open_length, buffer.episodes) == (3, 0, 1)
    _fill(buffer, [2], first_id=5)
    assert buffer.obs[3, 0] == 5.0


def test_state_dict_round_trip_continues_identically():
    original = EpisodeReplayBuffer(10, state_dim=3, action_dim=1)
    _fill(original, [4, 4, 4])  # wrapped: episode 0 dropped
    copy = EpisodeReplayBuffer(10, state_dim=3, action_dim=1)
    copy.load_state_dict(original.state_dict())
    for buffer in (original, copy):
        _fill(buffer, [3], first_id=7)
    first = original.sample_episodes(20, np.random.default_rng(5))
    second = copy.sample_episodes(20, np.random.default_rng(5))
    assert all(np.array_equal(getattr(first, name), getattr(second, name)) for name in first.__dataclass_fields__)
    with pytest.raises(ValueError, match="capacity"):
        EpisodeReplayBuffer(11, state_dim=3, action_dim=1).load_state_dict(original.state_dict())


def test_recent_share_of_a_batch_comes_from_the_newest_transitions_only():
    buffer = EpisodeReplayBuffer(300, 3, 1)
    _fill(buffer, [50] * 8)  # 400 transitions written into 300 slots: the ring has wrapped
    rng = np.random.default_rng(0)
    newest = {(7.0, float(step)) for step in range(50)} | {(6.0, float(step)) for step in range(40, 50)}  # the last 60
    obs, _, _ = buffer.sample_transitions(1000, rng, recent=60, recent_count=400)
    drawn = [tuple(float(v) for v in row[:2]) for row in obs]
    assert set(drawn[600:]) <= newest  # the recent share sits at the batch's end
    assert len(set(drawn[:600]) - newest) > 100  # the rest spans the whole ring
    steps = buffer.sample_steps(100, rng, recent=60, recent_count=100)
    assert {tuple(float(v) for v in row[0, :2]) for row in steps.obs} <= newest
    last_obs, _, _ = buffer.last_transitions(50)
    assert [tuple(float(v) for v in row[:2]) for row in last_obs] == [(7.0, float(step)) for step in range(50)]
    with pytest.raises(ValueError):
        buffer.sample_transitions(10, rng, recent=301, recent_count=5)
    with pytest.raises(ValueError):
        buffer.last_transitions(301)
    # Without a recent share the draws are exactly the uniform sampler's.
    first, second = np.random.default_rng(7), np.random.default_rng(7)
    assert np.array_equal(buffer.sample_transitions(64, first)[0], buffer.sample_transitions(64, second, recent=60)[0])


def test_nstep_continuation_stays_in_its_episode_and_stops_at_its_end_or_the_write_head():
    buffer = EpisodeReplayBuffer(12, state_dim=3, action_dim=1)
    for episode, length in enumerate([5, 4]):
        for step in range(length):
            obs = np.array([episode, step, 0.0], np.float32)
            buffer.add(obs, np.array([step / 10.0], np.float32), 10.0 * episode + step, obs + 1.0, 0.0, step == length - 1)
        buffer.close_episode()
    for step in range(2):  # an open episode: slots 9 and 10
        obs = np.array([2, step, 0.0], np.float32)
        buffer.add(obs, np.array([step / 10.0], np.float32), 20.0 + step, obs + 1.0, 0.0, False)
    batch = buffer.sample_steps(500, np.random.default_rng(0), nstep=3)
    episode, position = batch.obs[:, 0, 0].astype(int), batch.obs[:, 0, 1].astype(int)
    stored = {0: 5, 1: 4, 2: 2}  # transitions of each episode in the buffer
    for row in range(500):
        e, t = episode[row], position[row]
        more = min(2, stored[e] - 1 - t)  # further stored steps of the same episode, at most n - 1
        assert batch.future_steps[row, 0] == more
        assert np.array_equal(batch.future_reward[row, 0, :more], 10.0 * e + t + 1 + np.arange(more))
        assert np.all(batch.future_reward[row, 0, more:] == 0.0)
        assert np.array_equal(batch.bootstrap_obs[row, 0], [e + 1, t + more + 1, 1.0])  # next_obs of the last step taken
        goes_on = t + more + 1 < stored[e]
        assert batch.bootstrap_has_next[row, 0] == goes_on
        assert batch.bootstrap_action[row, 0, 0] == pytest.approx((t + more + 1) / 10.0 if goes_on else 0.0)
        assert batch.bootstrap_terminal[row, 0] == (e < 2 and t + more + 1 == stored[e])
    assert set(episode.tolist()) == {0, 1, 2}
    assert buffer.sample_steps(8, np.random.default_rng(0)).future_reward is None  # one step: no continuation


def test_spread_transitions_are_evenly_spaced_older_ones_and_take_no_random_draws():
    buffer = EpisodeReplayBuffer(capacity=100, state_dim=1, action_dim=1)
    for step in range(130):  # wraps: slots hold transitions 30..129
        buffer.add(np.array([step], np.float32), np.zeros(1, np.float32), 0.0, np.array([step + 1], np.float32), 0.0,
                   step % 10 == 9)
        if step % 10 == 9:
            buffer.close_episode()
    obs, _, next_obs = buffer.spread_transitions(exclude_newest=10, count=5)
    assert obs[:, 0].tolist() == [119, 97, 75, 52, 30]  # newest first, the newest 10 left out
    assert (next_obs - obs == 1).all()
    assert len(buffer.spread_transitions(exclude_newest=10, count=1000)[0]) == 90  # at most what there is
    with pytest.raises(ValueError, match="older than the newest"):
        buffer.spread_transitions(exclude_newest=100, count=5)
