"""EpisodeReplayBuffer: a ring of transitions, preallocated float32 arrays, that remembers whole episodes.

The flow-matching loss is a sum over the states of a trajectory, so the flow network samples whole
episodes (as CFlowNets does); the retrieval network samples single transitions. Both come from the
same arrays. When the ring wraps, the oldest episode is dropped as soon as its first transition is
overwritten; its other transitions stay usable as single transitions until they are overwritten too.
Memory: 4 bytes x (2 state_dim + action_dim + 2) + 1 per transition plus 12 bytes per episode slot,
about 109 MB for 1M Reacher transitions.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

_TRANSITION_ARRAYS = ("obs", "action", "reward", "next_obs", "distance", "episode_end")


@dataclass(frozen=True)
class TrajectoryBatch:
    """Episodes padded to the longest one: arrays (B, L, ...) and a mask (B, L) of real steps."""

    obs: np.ndarray          # (B, L, S) s_t
    action: np.ndarray       # (B, L, A) a_t
    next_obs: np.ndarray     # (B, L, S) s_{t+1}
    reward: np.ndarray       # (B, L) dense reward of the step into s_{t+1}
    distance: np.ndarray     # (B, L) |fingertip - target| at s_{t+1}
    next_action: np.ndarray  # (B, L, A) a_{t+1} (zeros at the last step)
    terminal: np.ndarray     # (B, L) bool: s_{t+1} is the episode's last state
    mask: np.ndarray         # (B, L) bool: a real step, not padding
    stale: np.ndarray        # (B, L) bool: older than the recent window asked for (all False without one)
    # n-step outflow (sample_steps with nstep > 1; None otherwise): the stored continuation of s_{t+1}.
    future_reward: np.ndarray | None = None    # (B, L, n-1) r_{t+1} .. r_{t+n-1}, 0 past the episode's end
    future_steps: np.ndarray | None = None     # (B, L) int: how many of them are real (m)
    bootstrap_obs: np.ndarray | None = None    # (B, L, S) s_{t+1+m}, whose soft value ends the n-step sum
    bootstrap_action: np.ndarray | None = None  # (B, L, A) a_{t+1+m} (zeros where the episode stops there)
    bootstrap_has_next: np.ndarray | None = None  # (B, L) bool: the episode goes on after s_{t+1+m}
    bootstrap_terminal: np.ndarray | None = None  # (B, L) bool: s_{t+1+m} is the episode's last state



def evenly_spaced(length: int, count: int) -> np.ndarray:
    """Up to count positions in [0, length), evenly spaced with both ends in, none twice (no random draws)."""
    return np.unique(np.linspace(0, length - 1, min(count, length)).round().astype(np.int64))

class EpisodeReplayBuffer:
    """Transitions (s, a, r, s', distance, episode_end) in preallocated arrays plus the episodes they form."""

    def __init__(self, capacity: int, state_dim: int, action_dim: int) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be at least 1 transition, got {capacity}")
        self.capacity = capacity
        self.state_dim = state_dim
        self.action_dim = action_dim
        self.obs = np.zeros((capacity, state_dim), dtype=np.float32)
        self.action = np.zeros((capacity, action_dim), dtype=np.float32)
        self.reward = np.zeros(capacity, dtype=np.float32)
        self.next_obs = np.zeros((capacity, state_dim), dtype=np.float32)
        self.distance = np.zeros(capacity, dtype=np.float32)
        self.episode_end = np.zeros(capacity, dtype=bool)
        # Complete episodes, oldest first, as a ring of (start index, length).
        self.episode_start = np.zeros(capacity, dtype=np.int64)
        self.episode_length = np.zeros(capacity, dtype=np.int32)
        self._episode_head = 0   # slot of the oldest episode
        self._episode_count = 0
        self._next = 0           # where the next transition goes
        self._filled = 0         # transitions holding data (min(written, capacity))
        self._open_length = 0    # transitions of the episode in progress

    @property
    def size(self) -> int:
        """Transitions available to sample singly."""
        return self._filled

    @property
    def episodes(self) -> int:
        """Complete episodes available to sample whole."""
        return self._episode_count

    @property
    def open_length(self) -> int:
        """Transitions of the episode in progress (not yet closed)."""
        return self._open_length

    def add(
        self, obs: np.ndarray, action: np.ndarray, reward: float, next_obs: np.ndarray, distance: float, episode_end: bool
    ) -> None:
        """Append one transition of the episode in progress (inputs already validated by the agent)."""
        if self._open_length >= self.capacity:
            raise ValueError(f"an episode longer than the buffer capacity ({self.capacity} transitions) cannot be stored")
        index = self._next
        if self._episode_count and self.episode_start[self._episode_head] == index:
            self._drop_oldest_episode()
        self.obs[index] = obs
        self.action[index] = action
        self.reward[index] = reward
        self.next_obs[index] = next_obs
        self.distance[index] = distance
        self.episode_end[index] = episode_end
        self._next = (index + 1) % self.capacity
        self._filled = min(self._filled + 1, self.capacity)
        self._open_length += 1

    def close_episode(self) -> int:
        """Register the episode in progress as complete (its last transition becomes its end); returns its length."""
        length = self._open_length
        if length == 0:
            return 0
        last = (self._next - 1) % self.capacity
        self.episode_end[last] = True
        slot = (self._episode_head + self._episode_count) % self.capacity
        self.episode_start[slot] = (self._next - length) % self.capacity
        self.episode_length[slot] = length
        self._episode_count += 1
        self._open_length = 0
        return length

    def discard_open_episode(self) -> None:
        """Forget the episode in progress: its slots are reused by the next transitions."""
        if self._filled < self.capacity:
            self._filled -= self._open_length
        self._next = (self._next - self._open_length) % self.capacity
        self._open_length = 0

    def _drop_oldest_episode(self) -> None:
        self._episode_head = (self._episode_head + 1) % self.capacity
        self._episode_count -= 1

    def _sample_index(self, count: int, rng: np.random.Generator, recent: int, recent_count: int) -> np.ndarray:
        """count slots with replacement: recent_count of them uniform among the newest `recent` transitions,
        the others uniform over the whole buffer (no recent draws: exactly the uniform sampler's stream)."""
        if self._filled == 0:
            raise ValueError("cannot sample transitions from an empty replay buffer")
        if recent_count == 0:
            return rng.integers(0, self._filled, size=count)
        if not 1 <= recent <= self._filled or not 0 < recent_count <= count:
            raise ValueError(f"recent window {recent} / count {recent_count} outside the buffer ({self._filled}) or batch ({count})")
        uniform = rng.integers(0, self._filled, size=count - recent_count)
        newest = (self._next - 1 - rng.integers(0, recent, size=recent_count)) % self.capacity
        return np.concatenate([uniform, newest])

    def last_transitions(self, count: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(obs, action, next_obs) of the newest count transitions, oldest first (the episode just closed)."""
        if not 1 <= count <= self._filled:
            raise ValueError(f"cannot take the last {count} transitions of a buffer holding {self._filled}")
        index = (self._next - count + np.arange(count)) % self.capacity
        return self.obs[index], self.action[index], self.next_obs[index]

    def spread_transitions(self, exclude_newest: int, count: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(obs, action, next_obs) of up to count transitions evenly spaced over those older than the newest
        exclude_newest (no random draws: the training streams stay as they are); newest first."""
        older = self._filled - exclude_newest
        if exclude_newest < 0 or older < 1 or count < 1:
            raise ValueError(f"no transitions older than the newest {exclude_newest} of {self._filled} to take {count} of")
        return self._by_age(exclude_newest + evenly_spaced(older, count))

    def newest_spread(self, window: int, count: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(obs, action, next_obs) of up to count transitions evenly spaced over the newest `window` (no random
        draws); newest first."""
        if not 1 <= window <= self._filled or count < 1:
            raise ValueError(f"cannot take {count} of the newest {window} transitions of a buffer holding {self._filled}")
        return self._by_age(evenly_spaced(window, count))

    def _by_age(self, age: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(obs, action, next_obs) of the transitions of these ages (0: the newest)."""
        index = (self._next - 1 - age) % self.capacity
        return self.obs[index], self.action[index], self.next_obs[index]

    def sample_transitions(
        self, count: int, rng: np.random.Generator, recent: int = 0, recent_count: int = 0
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(obs, action, next_obs) of count transitions drawn with replacement (recent_count of the newest `recent`)."""
        index = self._sample_index(count, rng, recent, recent_count)
        return self.obs[index], self.action[index], self.next_obs[index]

    def sample_episodes(self, count: int, rng: np.random.Generator) -> TrajectoryBatch:
        """count complete episodes drawn uniformly with replacement, padded to the longest."""
        if self._episode_count == 0:
            raise ValueError("cannot sample episodes from a replay buffer without a complete episode")
        slots = (self._episode_head + rng.integers(0, self._episode_count, size=count)) % self.capacity
        starts = self.episode_start[slots]
        lengths = self.episode_length[slots].astype(np.int64)
        steps = np.arange(int(lengths.max()))
        mask = steps[None, :] < lengths[:, None]
        # Padding repeats the last real step, so gathered values stay finite; the mask drops them.
        index = (starts[:, None] + np.minimum(steps[None, :], lengths[:, None] - 1)) % self.capacity
        has_next = steps[None, :] < lengths[:, None] - 1
        return self._gather(index, has_next, terminal=mask & ~has_next, mask=mask, recent=0)

    def sample_steps(
        self, count: int, rng: np.random.Generator, recent: int = 0, recent_count: int = 0, nstep: int = 1
    ) -> TrajectoryBatch:
        """count transitions drawn with replacement, as a batch of one-step trajectories (count, 1).

        recent_count of them are drawn among the newest `recent` transitions, the others uniformly;
        with a recent window, `stale` marks the drawn transitions older than it.
        next_action is the action stored after the transition when it belongs to the same episode
        (zeros at an episode end and for the newest transition of the episode in progress).
        nstep > 1 adds the stored continuation of each s_{t+1}: up to nstep - 1 more steps of its
        episode (fewer where the episode, or what is stored of it, ends first).
        """
        index = self._sample_index(count, rng, recent, recent_count)[:, None]
        ends = self.episode_end[index]
        has_next = self._goes_on(index)
        batch = self._gather(index, has_next, terminal=ends, mask=np.ones_like(ends), recent=recent)
        if nstep == 1:
            return batch
        return dataclasses.replace(batch, **self._continuation(index, has_next, nstep - 1))

    def _goes_on(self, index: np.ndarray) -> np.ndarray:
        """Whether the transition at index is followed by a stored one of its episode (not its end, not the newest)."""
        return ~self.episode_end[index] & ((index + 1) % self.capacity != self._next)

    def _continuation(self, index: np.ndarray, has_next: np.ndarray, steps: int) -> dict[str, np.ndarray]:
        """The n-step fields of TrajectoryBatch for the transitions at index: `steps` more rewards at most."""
        future = np.zeros((*index.shape, steps), dtype=np.float32)
        taken = np.zeros(index.shape, dtype=np.int64)
        last, going = index.copy(), has_next.copy()
        for step in range(steps):
            following = (last + 1) % self.capacity
            future[..., step] = np.where(going, self.reward[following], 0.0)
            taken += going
            last = np.where(going, following, last)
            going = going & self._goes_on(last)
        bootstrap_action = np.where(going[..., None], self.action[(last + 1) % self.capacity], 0.0).astype(np.float32)
        return {"future_reward": future, "future_steps": taken, "bootstrap_obs": self.next_obs[last],
                "bootstrap_action": bootstrap_action, "bootstrap_has_next": going,
                "bootstrap_terminal": self.episode_end[last]}

    def _gather(
        self, index: np.ndarray, has_next: np.ndarray, terminal: np.ndarray, mask: np.ndarray, recent: int
    ) -> TrajectoryBatch:
        """The batch of the transitions at index (B, L); next_action is the following slot's action where has_next."""
        next_action = np.where(has_next[..., None], self.action[(index + 1) % self.capacity], 0.0).astype(np.float32)
        age = (self._next - 1 - index) % self.capacity  # 0: the newest transition
        stale = age >= recent if recent else np.zeros(index.shape, dtype=bool)
        return TrajectoryBatch(
            obs=self.obs[index],
            action=self.action[index],
            next_obs=self.next_obs[index],
            reward=self.reward[index],
            distance=self.distance[index],
            next_action=next_action,
            terminal=terminal,
            mask=mask,
            stale=stale,
        )

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to restore the buffer exactly; only the filled part of the arrays."""
        filled = self._filled
        state: dict[str, Any] = {name: getattr(self, name)[:filled].copy() for name in _TRANSITION_ARRAYS}
        episode_slots = (self._episode_head + np.arange(self._episode_count)) % self.capacity
        state["episode_start"] = self.episode_start[episode_slots].copy()
        state["episode_length"] = self.episode_length[episode_slots].copy()
        state.update(
            capacity=self.capacity, state_dim=self.state_dim, action_dim=self.action_dim,
            next=self._next, filled=filled, open_length=self._open_length,
        )
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore from state_dict(); ValueError if it does not fit this buffer's shape."""
        for name, expected in (("capacity", self.capacity), ("state_dim", self.state_dim), ("action_dim", self.action_dim)):
            if int(state[name]) != expected:
                raise ValueError(f"replay buffer {name} is {int(state[name])} in the checkpoint, {expected} here")
        filled = int(state["filled"])
        if not 0 <= filled <= self.capacity:
            raise ValueError(f"replay buffer fill {filled} is outside [0, {self.capacity}]")
        for name in _TRANSITION_ARRAYS:
            values = np.asarray(state[name])
            target = getattr(self, name)
            if values.shape != (filled, *target.shape[1:]):
                raise ValueError(f"replay buffer array {name} has shape {values.shape}, expected {(filled, *target.shape[1:])}")
            target[:filled] = values
            target[filled:] = 0
        starts = np.asarray(state["episode_start"], dtype=np.int64)
        lengths = np.asarray(state["episode_length"], dtype=np.int32)
        if starts.shape != lengths.shape or starts.ndim != 1 or len(starts) > self.capacity:
            raise ValueError("replay buffer episode index is malformed")
        count = len(starts)
        self.episode_start[:] = 0
        self.episode_length[:] = 0
        self.episode_start[:count] = starts
        self.episode_length[:count] = lengths
        self._episode_head = 0
        self._episode_count = count
        self._next = int(state["next"])
        self._filled = filled
        self._open_length = int(state["open_length"])
