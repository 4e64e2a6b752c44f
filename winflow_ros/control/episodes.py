"""The episode and evaluation-round schedule: what the next reset starts, and the episode in progress.

After every eval_every_episodes dual training episodes comes an evaluation round of eval_episodes
greedy episodes whose resets reseed the sim with eval_seed + i (fixed targets, the benchmark's first
ones); the first training episode after a round reseeds the training stream. An episode collects
its transitions here and reaches the agent only once it is complete (training.py). Executor thread only.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from winflow_ros.control.ports import OnlineSettings
from winflow_ros.control.sim_link import State
from winflow_ros.env import task


@dataclass(frozen=True)
class Transition:
    obs: np.ndarray
    action: np.ndarray
    reward: float
    next_obs: np.ndarray
    episode_end: bool
    distance: float


@dataclass
class Episode:
    """An episode in progress; its transitions reach the agent only once it is complete."""

    phase: str
    state: State
    agent_generation: int  # which agent collected it: a checkpoint load starts a new generation
    evaluation: bool = False  # deterministic actions, never stored or trained on
    training: bool = True  # `training` at the episode's start; False: act-only (argmax, never stored)
    evaluation_round: int | None = None  # an evaluation episode's round and index in it (its target's seed)
    evaluation_index: int | None = None
    action: np.ndarray | None = None
    transitions: list[Transition] = field(default_factory=list)
    episode_return: float = 0.0

    @property
    def deterministic(self) -> bool:
        """Evaluation and act-only episodes take the argmax of F; training ones sample."""
        return self.evaluation or not self.training

    @property
    def trained(self) -> bool:
        """Its transitions go to the agent (evaluation and act-only episodes never do)."""
        return not self.evaluation and self.training


class EpisodeSchedule:
    """Plans each reset (evaluation or training, which seed) and runs the episode it starts."""

    def __init__(self, settings: OnlineSettings) -> None:
        self.settings = settings
        self.current: Episode | None = None
        self._dual_trained_since_round = 0
        self._evaluation_round = 0
        self._evaluation_left = 0  # episodes of the current round still to finish
        self._planned_evaluation: int | None = None  # index of the evaluation the pending/last reset is for
        self._reseed_training = False  # a round ended: reseed the training stream with the next reset

    def plan(self, phase: str, training: bool, agent_seed: int) -> tuple[int | None, int | None]:
        """(evaluation index or None, sim seed for the reset or None) of the episode the next reset starts.

        `phase` is the one the next episode will act in. Warm-up and pretrain act uniformly by design:
        only a dual-phase policy is worth evaluating. A round's episodes reset with eval_seed + i; the
        first training episode after a round reseeds the training stream (from the agent's seed and
        the round), so training targets do not repeat the evaluation targets' stream.
        """
        settings = self.settings
        if (self._evaluation_left == 0 and settings.eval_every_episodes > 0 and settings.eval_episodes > 0
                and phase == "dual" and training
                and self._dual_trained_since_round >= settings.eval_every_episodes):
            self._evaluation_left, self._dual_trained_since_round = settings.eval_episodes, 0
            self._evaluation_round += 1
        if self._evaluation_left > 0 and training:
            index = settings.eval_episodes - self._evaluation_left
            return index, settings.eval_seed + index
        if self._reseed_training:
            sequence = np.random.SeedSequence([agent_seed, self._evaluation_round])
            return None, int(sequence.generate_state(1)[0] >> 1)
        return None, None

    def planned(self, index: int | None, seed: int | None) -> None:
        """The reset of plan()'s answer went out: its episode is that evaluation (or training, reseeded)."""
        self._planned_evaluation = index
        if index is None and seed is not None:
            self._reseed_training = False

    def begin(self, state: State, phase: str, training: bool, agent_generation: int) -> Episode:
        """Start the episode the last reset was planned for, from its reset state."""
        index = self._planned_evaluation if training else None
        self.current = Episode(phase=phase, state=state, agent_generation=agent_generation,
                               evaluation=index is not None, training=training,
                               evaluation_round=None if index is None else self._evaluation_round,
                               evaluation_index=index)
        return self.current

    def step(self, state: State) -> bool:
        """Close the transition the current episode's last command began; True if that ends the episode."""
        episode = self.current
        reward, distance = task.reward(state.fingertip, state.target, episode.action)
        done = len(episode.transitions) + 1 >= task.EPISODE_STEPS
        episode.transitions.append(Transition(episode.state.obs, episode.action, reward, state.obs, done, distance))
        episode.episode_return += reward
        episode.state = state
        return done

    def finish(self) -> Episode:
        """The complete current episode, counted towards the evaluation schedule."""
        episode, self.current = self.current, None
        if episode.evaluation:
            self._evaluation_left = max(0, self._evaluation_left - 1)
            self._reseed_training = self._evaluation_left == 0
        elif episode.phase == "dual" and episode.training:
            self._dual_trained_since_round += 1
        return episode

    def discard(self) -> Episode | None:
        """Drop the episode in progress (never learned from); returns it, or None if there was none."""
        episode, self.current = self.current, None
        return episode
