"""CleanRL-style loops that drive a WINFlowNetsAgent on a Gymnasium env (the benchmark's and the bench's).

The env is any Gymnasium env with a [-1, 1] action box whose step info carries "distance"
(|fingertip - target|, as winflow_ros.env.gym_env.ReacherFaultEnv provides).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import gymnasium
import numpy as np

from winflow_ros.flownets.agent import WINFlowNetsAgent


class Policy(Protocol):
    """What evaluate() needs of a method: an action for one observation (WINFlowNetsAgent, FlowActor, SB3 adapters)."""

    def act(self, obs: np.ndarray, deterministic: bool = ...) -> np.ndarray: ...


class ZeroTorquePolicy:
    """Sends no torque: the level a policy must beat to control the arm at all."""

    def __init__(self, action_dim: int) -> None:
        self._action = np.zeros(action_dim, np.float32)

    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        return self._action.copy()


class UniformRandomPolicy:
    """Uniform actions in [-1, 1]^A from its own seeded generator: the untrained (warm-up) level."""

    def __init__(self, action_dim: int, seed: int = 0) -> None:
        self._action_dim, self._rng = action_dim, np.random.default_rng(seed)

    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        return self._rng.uniform(-1, 1, self._action_dim).astype(np.float32)


@dataclass(frozen=True)
class EpisodeResult:
    """One episode: its dense return, length, final distance, phase it ran in and the losses of its updates."""

    episode_return: float
    steps: int
    final_distance: float
    phase: str
    losses: dict[str, float | None]


def run_episode(
    env: gymnasium.Env, agent: WINFlowNetsAgent, training: bool = True, seed: int | None = None
) -> EpisodeResult:
    """Play one episode; with training, store every transition and run the agent's end-of-episode updates.

    Without training the agent's stochastic policy acts and nothing is stored or updated.
    seed is passed to env.reset (None: the env continues its own random stream).
    """
    phase = agent.phase
    obs, info = env.reset(seed=seed)
    episode_return, steps, done = 0.0, 0, False
    distance = float(info["distance"])
    while not done:
        action = agent.act(obs, deterministic=False)
        next_obs, reward, terminated, truncated, info = env.step(action)
        done = bool(terminated or truncated)
        distance = float(info["distance"])
        if training:
            agent.observe(obs, action, float(reward), next_obs, done, distance)
        obs = next_obs
        episode_return += float(reward)
        steps += 1
    losses = agent.end_episode() if training else {"flow_loss": None, "retrieval_loss": None, "retrieval_lr": None}
    return EpisodeResult(episode_return, steps, distance, phase, losses)


def evaluate(
    env: gymnasium.Env, policy: Policy, episodes: int = 10, seed: int | None = None
) -> tuple[float, float]:
    """(mean, std) of the dense return over episodes with deterministic actions (argmax of F for WINFlowNets).

    Episode i resets with seed + i when seed is given. A WINFlowNets agent's training state and its
    training random stream are untouched (deterministic actions draw from a generator of their own).
    """
    if episodes < 1:
        raise ValueError(f"episodes must be at least 1, got {episodes}")
    returns = []
    for index in range(episodes):
        obs, _ = env.reset(seed=None if seed is None else seed + index)
        episode_return, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(policy.act(obs, deterministic=True))
            episode_return += float(reward)
            done = bool(terminated or truncated)
        returns.append(episode_return)
    return float(np.mean(returns)), float(np.std(returns))
