"""Whether a saved agent's F over-values the broken arm, and where: the greedy value against the return that
follows, and the parents G retrieves, at the reduced range's new limit and away from it.

Run from the repository root:
  .venv/bin/python bench/bench_value_check.py AGENT_CKPT... --switch-step 50000 [--fault reduced_rom] [--episodes 10]

Each saved WINFlowNets agent (a benchmark or bench_adaptation checkpoint: it holds its replay buffer)
1. plays --episodes greedy episodes under --fault from the benchmark's evaluation seeds (no training,
   nothing stored). At each step F's maximum over a GRID x GRID grid of actions is compared with the
   discounted return that follows in the episode (gamma = the agent's discount). Every reward is <= 0,
   so the true value is at most that return: a positive gap is over-valuation. Printed: the greedy
   return, the median gap at all steps, at steps whose state has the narrowed joint within
   bench_fault_signal's LIMIT_MARGIN of the reduced range's limit (with the share of them whose action
   pushes the joint further into the stop, which only costs torque), and elsewhere.
2. takes up to SPREAD stored transitions, evenly spaced, from the buffer, each dated by its env step,
   and splits them into those before --switch-step and those after it. The ones after are split again
   by whether the child state sits at the limit. For each group it prints F's maximum over the grid at
   the child states, and for PARENT_DRAWS uniform actions per child the share of G's retrieved parents
   whose narrowed joint lies beyond the reduced range (states the broken arm cannot be in), and F's
   value on those parent edges. Under reduced_rom a parent beyond the stop can only be an
   extrapolation.
docs/learning.md ("Adapting to faults") has the figures.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_fault_signal import NARROWED_JOINT, REDUCED_RANGE, at_limit, narrowed_angle  # noqa: E402
from winflow_ros.benchmark.spec import DEFAULT_EVAL_SEED  # noqa: E402
from winflow_ros.env.gym_env import make_env  # noqa: E402
from winflow_ros.flownets import WINFlowNetsAgent  # noqa: E402

GRID = 32            # actions per dimension of the grid F's maximum is taken over
SPREAD = 8192        # stored transitions examined
PARENT_DRAWS = 4     # uniform actions per stored child state whose parents G retrieves
_CHUNK = 256         # states per batched F evaluation


def state_at_limit(states: np.ndarray) -> np.ndarray:
    """Whether each state has the narrowed joint at (within bench_fault_signal.LIMIT_MARGIN of) or beyond its limit."""
    return at_limit(narrowed_angle(states))


def beyond_range(states: np.ndarray) -> np.ndarray:
    low, high = REDUCED_RANGE.joint_range
    angle = narrowed_angle(states)
    return (angle > high) | (angle < low)


def action_grid(action_dim: int) -> torch.Tensor:
    axis = torch.linspace(-1.0, 1.0, GRID)
    return torch.cartesian_prod(*[axis] * action_dim).reshape(-1, action_dim)


def max_flow(agent: WINFlowNetsAgent, states: np.ndarray) -> np.ndarray:
    """F's maximum over the action grid at each state (reward units)."""
    grid = action_grid(agent.action_dim)
    out = []
    with torch.no_grad():
        for start in range(0, len(states), _CHUNK):
            chunk = torch.from_numpy(np.ascontiguousarray(states[start:start + _CHUNK], dtype=np.float32))
            values = agent.flow(chunk[:, None, :], grid[None]).reshape(len(chunk), -1)
            out.append(values.max(dim=1).values.numpy())
    return np.concatenate(out)


def greedy_gaps(agent: WINFlowNetsAgent, fault: str, episodes: int) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """(mean greedy return, each step's F max minus the discounted return that follows, whether it is at the
    limit, whether its action pushes the narrowed joint further into the limit)."""
    env = make_env(fault=fault, seed=DEFAULT_EVAL_SEED)
    returns, gaps, limit, pushing = [], [], [], []
    for episode in range(episodes):
        obs, _ = env.reset(seed=DEFAULT_EVAL_SEED + episode)
        states, rewards, done = [], [], False
        while not done:
            states.append(obs)
            action = agent.act(obs, deterministic=True)
            pushing.append(action[NARROWED_JOINT] * narrowed_angle(obs) > 0)  # a positive torque raises the angle
            obs, reward, terminated, truncated, _ = env.step(action)
            rewards.append(float(reward))
            done = bool(terminated or truncated)
        to_go, following = np.zeros(len(rewards)), 0.0
        for step in reversed(range(len(rewards))):
            following = rewards[step] + agent.config.discount * following
            to_go[step] = following
        visited = np.asarray(states, dtype=np.float32)
        returns.append(sum(rewards))
        gaps.append(max_flow(agent, visited) - to_go)
        limit.append(state_at_limit(visited))
    return float(np.mean(returns)), np.concatenate(gaps), np.concatenate(limit), np.asarray(pushing)


def stored_groups(agent: WINFlowNetsAgent, switch_step: int) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(label, parent states, child states) of the stored transitions before the switch, after it away from
    the limit, and after it at the limit."""
    buffer = agent.flow_buffer
    obs, _, next_obs = buffer.spread_transitions(0, SPREAD)
    # spread_transitions is newest first, evenly spaced over the buffer: position i is about this many steps old
    age = np.linspace(0, buffer.size - 1, len(obs)).round()
    after = age < agent.env_steps - switch_step
    pinned = state_at_limit(next_obs)
    return [(label, obs[mask], next_obs[mask]) for label, mask in (
        ("before the switch", ~after), ("after, away from the limit", after & ~pinned),
        ("after, child at the limit", after & pinned))]


def check(path: str, fault: str, switch_step: int, episodes: int, rng: np.random.Generator) -> None:
    agent = WINFlowNetsAgent.load(path)
    mean_return, gaps, limit, pushing = greedy_gaps(agent, fault, episodes)
    print(f"{path} (env step {agent.env_steps}, buffer {agent.flow_buffer.size}):")
    elsewhere = f"{np.median(gaps[~limit]):+.2f}" if (~limit).any() else "none"
    at = (f"{np.median(gaps[limit]):+.2f} ({limit.mean():.0%} of steps, pushing into the stop on "
          f"{pushing[limit].mean():.0%} of them)" if limit.any() else "none")
    print(f"  greedy under {fault}: return {mean_return:.2f}; F max minus the return that follows, median "
          f"{np.median(gaps):+.2f}, at the limit {at}, elsewhere {elsewhere}")
    for label, _, children in stored_groups(agent, switch_step):
        if not len(children):
            print(f"  stored, {label}: none")
            continue
        child = torch.from_numpy(np.ascontiguousarray(children, dtype=np.float32))
        actions = torch.from_numpy(rng.uniform(-1.0, 1.0, (len(child), PARENT_DRAWS, agent.action_dim))
                                   .astype(np.float32))
        with torch.no_grad():
            parents = agent.retrieval(child[:, None, :].expand(-1, PARENT_DRAWS, -1), actions)
            parent_flow = agent.flow(parents, actions).squeeze(-1).numpy()
        values = max_flow(agent, children)
        print(f"  stored, {label}: n {len(children)}, F max median {np.median(values):+.2f} (p90 "
              f"{np.percentile(values, 90):+.2f}); G's parents beyond the range {beyond_range(parents.numpy()).mean():.0%}, "
              f"F on their edges median {np.median(parent_flow):+.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("agents", nargs="+", help="saved WINFlowNets agents (.ckpt)")
    parser.add_argument("--fault", default="reduced_rom", help="the fault of the greedy episodes")
    parser.add_argument("--switch-step", type=int, required=True, help="env step the fault was switched on at")
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0, help="seed of the parents' uniform actions")
    args = parser.parse_args()
    torch.set_num_threads(1)
    rng = np.random.default_rng(args.seed)
    for path in args.agents:
        check(path, args.fault, args.switch_step, args.episodes, rng)


if __name__ == "__main__":
    main()
