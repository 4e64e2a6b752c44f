"""How well per-episode statistics of G's error tell the broken arm from the intact one, from saved agents.

Run from the repository root:
  .venv/bin/python bench/bench_fault_signal.py AGENT_CKPT... [--episodes 40] [--seed 500]

Each saved WINFlowNets agent (a benchmark checkpoint, e.g. RESULTS/checkpoints/RUN/agent-25000.ckpt,
holds its replay buffer) plays --episodes fresh episodes with its training actions (sampled from F,
no training, nothing stored) on the intact arm and under each fault, from the same reset seeds. For
every transition it takes G's squared parent error and its novelty against the agent's buffer
(neighbours.neighbourhood: familiar within FAMILIAR_RATIO), and for the episode the local ratio the
monitor computes (adaptation.episode_signals), and the same by the arm's input (s, a) (local_sa). Each candidate per-episode statistic is then
summarised in log space, as the change test sees it: the intact episodes' median and robust spread
(1.4826 x MAD), each fault's median shift in spreads, and the CUSUM's mean increment per fault
episode, E[clip(z, +-3)] - drift (detector defaults), with h / increment, the episodes a fault needs
to be declared, beside the share of intact episodes with z > drift (what makes false alarms).
Printed per agent and pooled over the agents. Then, per transition, where the reduced range shows:
the share of transitions whose child state has the narrowed joint within LIMIT_MARGIN of the new
limit, their median novelty and log local ratio against the other transitions', and per episode the
count of transitions with a local ratio above 20 (its mean, and the share of episodes with none).
docs/learning.md ("Adapting to faults") has the figures.
"""
from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from winflow_ros.env.gym_env import make_env  # noqa: E402
from winflow_ros.flownets import WINFlowNetsAgent  # noqa: E402
from winflow_ros.flownets.adaptation import episode_signals  # noqa: E402
from winflow_ros.flownets.neighbours import (  # noqa: E402
    ERROR_FLOOR, FAMILIAR_RATIO, REFERENCE_SIZE, arm_input_neighbourhood, neighbour_errors, neighbourhood,
    transition_errors)
from winflow_ros.flownets.detector import DetectorSettings  # noqa: E402
from sim_bridge.faults import FaultSpec  # noqa: E402

FAULTS = ("none", "actuator_damage", "reduced_rom")
_LOG_FLOOR = 1e-9
LIMIT_MARGIN = 0.05  # rad: a child state this close to the reduced range's limit is "at the limit"
HIGH_RATIO = 20.0    # a transition with a local ratio above this counts as one where G's model broke
REDUCED_RANGE = FaultSpec()  # the catalogue's reduced range (joint1, [-1.5, 1.5])
NARROWED_JOINT = int(REDUCED_RANGE.joint.removeprefix("joint"))  # its joint's index (and its actuator's)


def narrowed_angle(states: np.ndarray) -> np.ndarray:
    """The reduced range's joint angle in Reacher observations (cos q (2), sin q (2), ...), over any leading shape."""
    return np.arctan2(states[..., 2 + NARROWED_JOINT], states[..., NARROWED_JOINT])


def at_limit(angle: np.ndarray) -> np.ndarray:
    """Whether each angle lies within LIMIT_MARGIN of the reduced range's limits, or beyond them."""
    low, high = REDUCED_RANGE.joint_range
    return (angle <= low + LIMIT_MARGIN) | (angle >= high - LIMIT_MARGIN)


@dataclass(frozen=True)
class PlayedEpisode:
    """One fresh episode's per-transition figures: G's squared parent error, its novelty, and the mean error
    of its NEIGHBOURS stored neighbours; local_ratio is the monitor's own value (adaptation.episode_signals)."""

    errors: np.ndarray
    novelty: np.ndarray
    neighbour_errors: np.ndarray
    parent_spread: np.ndarray  # the spread of the neighbours' parents (mean over state dimensions of their variance)
    local_ratio: float | None
    narrowed_angle: np.ndarray  # the angle of the reduced range's joint in each child state (rad)
    arm_novelty: np.ndarray     # the same novelty by the arm's input (s, a) (neighbours.arm_input_neighbourhood)
    arm_neighbour_errors: np.ndarray  # the mean error of the neighbours by (s, a)
    local_sa_ratio: float | None

    @property
    def arm_familiar(self) -> np.ndarray:
        return self.arm_novelty <= FAMILIAR_RATIO

    @property
    def familiar(self) -> np.ndarray:
        return self.novelty <= FAMILIAR_RATIO


def _familiar(statistic: Callable[[np.ndarray], float]) -> Callable[[PlayedEpisode], float | None]:
    def on_familiar(episode: PlayedEpisode) -> float | None:
        return statistic(episode.errors[episode.familiar]) if episode.familiar.sum() >= 5 else None
    return on_familiar


def _local(statistic: Callable[[np.ndarray, np.ndarray], float]) -> Callable[[PlayedEpisode], float | None]:
    """A statistic of the familiar transitions' (fresh error, neighbours' mean error) pairs."""
    def on_familiar(episode: PlayedEpisode) -> float | None:
        familiar = episode.familiar
        if familiar.sum() < 5:
            return None
        return statistic(episode.errors[familiar], episode.neighbour_errors[familiar])
    return on_familiar


def _top_mean(errors: np.ndarray, share: float = 0.2) -> float:
    count = max(1, int(round(share * len(errors))))
    return float(np.sort(errors)[-count:].mean())


def _log_ratios(fresh: np.ndarray, stored: np.ndarray) -> np.ndarray:
    return np.log((fresh + ERROR_FLOOR) / (stored + ERROR_FLOOR))


# Each gives an episode's value from its PlayedEpisode (None: not tested, too few familiar transitions).
STATISTICS: dict[str, Callable[[PlayedEpisode], float | None]] = {
    "mean (episode)": lambda episode: float(episode.errors.mean()),
    "median": lambda episode: float(np.median(episode.errors)),
    "familiar mean (familiar)": _familiar(lambda errors: float(errors.mean())),
    "familiar median": _familiar(lambda errors: float(np.median(errors))),
    "familiar top-20% mean": _familiar(_top_mean),
    "familiar 90th percentile": _familiar(lambda errors: float(np.percentile(errors, 90))),
    "local ratio (local)": lambda episode: episode.local_ratio if episode.familiar.sum() >= 5 else None,
    # Neighbours by the arm's input (s, a): a stopped joint starts from a familiar state and action.
    "local ratio, neighbours by (s, a) (local_sa)": (
        lambda episode: episode.local_sa_ratio if episode.arm_familiar.sum() >= 5 else None),
    "local median of per-transition ratios": _local(lambda fresh, stored: float(np.exp(np.median(
        _log_ratios(fresh, stored))))),
    "local mean of clipped log ratios": _local(lambda fresh, stored: float(np.exp(np.clip(
        _log_ratios(fresh, stored), -3, 3).mean()))),
    "local share of ratios above 10": _local(lambda fresh, stored: float(
        (np.sum(fresh > 10 * (stored + ERROR_FLOOR)) + 1) / (len(fresh) + 1))),
    # The local ratio over the transitions within a wider radius of G's data (every transition: inf): a joint
    # held at a new limit puts the arm in states a little outside what G has seen, where the fault shows.
    **{f"local ratio, novelty <= {radius:g}": (lambda episode, radius=radius: _within_ratio(episode, radius))
       for radius in (4.0, float("inf"))},
    # The same against the larger of G's error on the neighbours and the spread of their parents: where
    # the inverse is ill-posed (a joint held at its limit) G's error on its own training data understates
    # what it can do on a fresh transition.
    **{f"spread-aware local ratio, novelty <= {radius:g}": (
        lambda episode, radius=radius: _within_ratio(episode, radius, spread_aware=True))
       for radius in (FAMILIAR_RATIO, float("inf"))},
}


def _within_ratio(episode: PlayedEpisode, radius: float, spread_aware: bool = False) -> float | None:
    within = episode.novelty <= radius
    if within.sum() < 5:
        return None
    expected = episode.neighbour_errors[within]
    if spread_aware:
        expected = np.maximum(expected, episode.parent_spread[within])
    return float((episode.errors[within].sum() + ERROR_FLOOR) / (expected.sum() + ERROR_FLOOR))


def episode_transitions(agent: WINFlowNetsAgent, fault: str, episodes: int, seed: int) -> list[PlayedEpisode]:
    """The figures of each fresh episode under the fault."""
    env = make_env(fault, seed=seed)
    stored = agent.flow_buffer.spread_transitions(0, REFERENCE_SIZE)
    found = []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        rows, done = [], False
        while not done:
            action = agent.act(obs, deterministic=False)
            next_obs, _, terminated, truncated, _ = env.step(action)
            rows.append((obs, action, next_obs))
            obs, done = next_obs, bool(terminated or truncated)
        parent, action, child = (np.asarray(column, dtype=np.float32) for column in zip(*rows))
        hood, arm_hood = neighbourhood(stored, action, child), arm_input_neighbourhood(stored, parent, action)
        tensors = (torch.from_numpy(parent), torch.from_numpy(action), torch.from_numpy(child))
        with torch.no_grad():
            errors = transition_errors(agent.retrieval, *tensors).numpy()
            hood_errors = neighbour_errors(agent.retrieval, hood).numpy()
            arm_errors = neighbour_errors(agent.retrieval, arm_hood).numpy()
        spread = hood.obs.var(dim=1).mean(dim=-1).numpy()
        angle = narrowed_angle(child)
        signals = episode_signals(agent.retrieval, *tensors, hood, arm_hood)
        found.append(PlayedEpisode(errors, hood.novelty, hood_errors, spread,
                                   signals.local_ratio, angle, arm_hood.novelty, arm_errors,
                                   signals.local_sa_ratio))
    return found


def summarise(values: dict[str, list[float]], settings: DetectorSettings) -> list[str]:
    """One line per fault: shift in intact spreads, CUSUM increment per episode, episodes to declare."""
    intact = np.log(np.asarray(values["none"]) + _LOG_FLOOR)
    centre = float(np.median(intact))
    spread = max(1.4826 * float(np.median(np.abs(intact - centre))), settings.min_spread)
    intact_z = (intact - centre) / spread
    lines = [f"intact median {math.exp(centre):.2g}, spread {spread:.2f}, z > drift in "
             f"{np.mean(intact_z > settings.drift):.0%} of episodes (n {len(intact)})"]
    for fault in FAULTS[1:]:
        faulty = (np.log(np.asarray(values[fault]) + _LOG_FLOOR) - centre) / spread
        increment = float(np.clip(faulty, -settings.z_clip, settings.z_clip).mean()) - settings.drift
        episodes = f"{settings.threshold / increment:.1f}" if increment > 0 else "never"
        lines.append(f"{fault}: median shift {np.median(faulty):+.2f} spreads, increment {increment:+.2f}, "
                     f"declared after about {episodes} episodes (n {len(faulty)})")
    return lines


def per_transition(played: dict[str, list[PlayedEpisode]]) -> list[str]:
    """One line per fault: where the reduced range's limit is touched, and how often G's model breaks."""
    lines = []
    for fault, episodes in played.items():
        limits = [at_limit(e.narrowed_angle) for e in episodes]
        log_ratios = [_log_ratios(e.errors, e.neighbour_errors) for e in episodes]
        counts = np.array([np.sum(ratios > math.log(HIGH_RATIO)) for ratios in log_ratios])
        touched = np.mean([limit.any() for limit in limits])
        novelty, log_ratio = np.concatenate([e.novelty for e in episodes]), np.concatenate(log_ratios)
        limit = np.concatenate(limits)
        arm_novelty = np.concatenate([e.arm_novelty for e in episodes])
        arm_log_ratio = np.concatenate([_log_ratios(e.errors, e.arm_neighbour_errors) for e in episodes])
        split = (f"at the limit: novelty {np.median(novelty[limit]):.2f} (by (s, a) {np.median(arm_novelty[limit]):.2f}), "
                 f"log ratio {np.median(log_ratio[limit]):+.2f} (by (s, a) {np.median(arm_log_ratio[limit]):+.2f})"
                 if limit.any() else "at the limit: none")
        lines.append(f"{fault}: {limit.mean():.0%} of transitions at the limit, {touched:.0%} of episodes touch it; "
                     f"{split}; elsewhere novelty {np.median(novelty[~limit]):.2f}, log ratio "
                     f"{np.median(log_ratio[~limit]):+.2f}; ratio > {HIGH_RATIO:g}: {counts.mean():.2f} per episode, "
                     f"none in {np.mean(counts == 0):.0%} of episodes")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("agents", nargs="+", help="saved WINFlowNets agents (with their replay buffer)")
    parser.add_argument("--episodes", type=int, default=40)
    parser.add_argument("--seed", type=int, default=500, help="episode i resets with seed + i")
    args = parser.parse_args()
    torch.set_num_threads(1)
    settings = DetectorSettings()
    pooled: dict[str, dict[str, list[float]]] = {name: {fault: [] for fault in FAULTS} for name in STATISTICS}
    for path in args.agents:
        agent = WINFlowNetsAgent.load(path)
        played = {fault: episode_transitions(agent, fault, args.episodes, args.seed) for fault in FAULTS}
        share = np.mean([np.mean(episode.familiar) for episode in played["none"]])
        print(f"== {path} ({agent.env_steps} env steps; familiar share on the intact arm {share:.2f})")
        for name, statistic in STATISTICS.items():
            values = {fault: [v for episode in played[fault] if (v := statistic(episode)) is not None]
                      for fault in FAULTS}
            for fault in FAULTS:
                pooled[name][fault] += values[fault]
            print(f"  {name}: " + "; ".join(summarise(values, settings)))
        print("  per transition (reduced range: " + f"{REDUCED_RANGE.joint} in [{REDUCED_RANGE.joint_range[0]:g}, {REDUCED_RANGE.joint_range[1]:g}]):")
        for line in per_transition(played):
            print(f"    {line}")
    if len(args.agents) > 1:
        print(f"== pooled over {len(args.agents)} agents")
        for name in STATISTICS:
            print(f"  {name}: " + "; ".join(summarise(pooled[name], settings)))


if __name__ == "__main__":
    main()
