"""Learning checks that can fail: the sampler matches a known reward, and G learns Reacher's inverse dynamics."""
from __future__ import annotations

import numpy as np
import torch

from winflow_ros.env.gym_env import make_env
from winflow_ros.flownets import WINFlowNetsAgent, WINFlowNetsConfig
from winflow_ros.flownets.trainer import run_episode

# One-step task: start x0 uniform in [-1, 1]^2 (state (x0, 0)), action a in [-1, 1]^2, end state
# (x0 + a, 1) with reward R(x0 + a). Every action has a parent (x0 = s' - a), so the K retrieved
# parents of the loss are real, and F(x, a) = R(x + a) is the one F with zero loss: from x0 = 0
# the sampler must draw a with density proportional to R(a).
BUMPS = np.array([[0.5, 0.45], [-0.5, -0.4]])
HEIGHTS = np.array([1.0, 0.6])
WIDTH, FLOOR = 0.25, 0.05
GRID = 6                      # 6 x 6 cells over [-1, 1]^2
TV_BOUND = 0.12               # measured about 0.05 (sampling noise of 10k draws alone is ~0.02)


def bump_reward(points: np.ndarray) -> np.ndarray:
    squared = ((points[..., None, :] - BUMPS) ** 2).sum(-1)
    return FLOOR + (HEIGHTS * np.exp(-squared / (2 * WIDTH**2))).sum(-1)


def cell_probabilities_of_reward() -> np.ndarray:
    """R normalised over the grid cells, integrated on a fine midpoint grid."""
    fine = np.linspace(-1, 1, 241)
    centres = (fine[:-1] + fine[1:]) / 2
    x, y = np.meshgrid(centres, centres, indexing="ij")
    density = bump_reward(np.stack([x, y], -1))
    cells = np.zeros((GRID, GRID))
    np.add.at(cells, (((x + 1) / 2 * GRID).astype(int), ((y + 1) / 2 * GRID).astype(int)), density)
    return cells / cells.sum()


def train_one_step(agent: WINFlowNetsAgent, outcome, episodes: int = 1500) -> None:
    """One-step episodes from x0 uniform in [-1, 1]^2: state (x0, 0), end state (x0 + a, 1), with
    (reward, distance) = outcome(x0 + a, a); the agent stores and trains after each."""
    rng = np.random.default_rng(0)
    for _ in range(episodes):
        start = rng.uniform(-1, 1, 2)
        obs = np.array([*start, 0.0], np.float32)
        action = agent.act(obs)
        end = start + action
        reward, distance = outcome(end, action)
        agent.observe(obs, action, reward, np.array([*end, 1.0], np.float32), True, distance)
        agent.end_episode()


def total_variation(first: np.ndarray, second: np.ndarray) -> float:
    return 0.5 * float(np.abs(first - second).sum())


def test_one_step_sampler_draws_actions_in_proportion_to_the_reward():
    # exp_dense with temperature 1 and dense reward log R gives the flow reward R itself.
    config = WINFlowNetsConfig(
        variant="winflownets_v1", flow_reward="exp_dense", reward_temperature=1.0, seed=0, flow_batch="episodes",
        flow_hidden=64, retrieval_hidden=64, retrieval_layers=2, flow_actions=16, candidate_actions=1000,
        flow_batch_episodes=128, flow_updates_per_episode=1, retrieval_batch_size=128, retrieval_updates_per_episode=1,
        flow_lr=1e-3, retrieval_lr=1e-3, retrieval_lr_start=1e-3, buffer_capacity=10_000,
    )
    agent = WINFlowNetsAgent(config, state_dim=3, action_dim=2)
    train_one_step(agent, lambda end, action: (float(np.log(bump_reward(end))), 0.0))

    target = cell_probabilities_of_reward()
    draws = np.array([agent.act(np.zeros(3, np.float32)) for _ in range(10_000)])
    edges = np.linspace(-1, 1, GRID + 1)
    histogram, _, _ = np.histogram2d(draws[:, 0], draws[:, 1], bins=[edges, edges])
    sampler_tv = total_variation(histogram / histogram.sum(), target)
    uniform_tv = total_variation(np.full((GRID, GRID), 1 / GRID**2), target)
    assert uniform_tv > 2 * TV_BOUND          # the bound separates: a uniform sampler fails it (TV ~0.35)
    assert sampler_tv < TV_BOUND, f"TV(sampler, R) = {sampler_tv:.3f}"

    # Not only the shape: with lambda = K + 1 the zero-loss flow is F = R itself (measured: log F - log R
    # has mean -0.01 and mean absolute value 0.18 on a grid); a wrong lambda shifts it by log(lambda / (K+1)).
    grid = np.linspace(-0.95, 0.95, 11)
    points = np.array([[x, y] for x in grid for y in grid], np.float32)
    with torch.no_grad():
        log_flow = agent.flow(torch.zeros(1, 3), torch.from_numpy(points)).numpy()
    gap = log_flow - np.log(bump_reward(points))
    assert abs(gap.mean()) < 0.15 and np.abs(gap).mean() < 0.35, f"log F - log R: mean {gap.mean():.3f}"


def reach_optimum(start: np.ndarray) -> np.ndarray:
    """argmax_a of -|start + a| - |a|^2: a = -t start/|start| with t = min(1/2, |start|) (from d/dt (|x| - t + t^2) = 0)."""
    length = float(np.linalg.norm(start))
    return -min(0.5, length) * start / length


def test_exp_return_greedy_action_learns_the_best_one_step_reach():
    """exp_return on a one-step reach, s = (x, 0) -> s' = (x + a, 1), r = -|x + a| - |a|^2 (Reacher's form).

    The greedy action (argmax of F over 1000 candidates) must land near the known optimum, which
    neither a zero action (0.5 away) nor an untrained F (about 0.8 away on average) does. Measured:
    distances 0.02 to 0.06 over the probe states, well inside the 0.2 bound.
    """
    config = WINFlowNetsConfig(
        variant="winflownets_v1", flow_reward="exp_return", flow_beta=30.0, discount=1.0, seed=0,
        flow_hidden=64, retrieval_hidden=64, retrieval_layers=2, flow_actions=8, candidate_actions=1000,
        flow_batch="transitions", flow_batch_size=128, flow_updates_per_episode=8, retrieval_batch_size=128,
        retrieval_updates_per_episode=1, flow_lr=1e-3, retrieval_lr=1e-3, retrieval_lr_start=1e-3, buffer_capacity=10_000,
    )
    agent = WINFlowNetsAgent(config, state_dim=3, action_dim=2)

    def reach(end: np.ndarray, action: np.ndarray) -> tuple[float, float]:
        distance = float(np.linalg.norm(end))
        return -distance - float(np.square(action).sum()), distance

    train_one_step(agent, reach)

    starts = np.array([[0.6, 0.0], [0.0, -0.8], [-0.5, 0.5], [0.3, 0.3], [-0.7, -0.2]])
    gaps = [float(np.linalg.norm(agent.act(np.array([*start, 0.0], np.float32), deterministic=True) - reach_optimum(start)))
            for start in starts]
    assert max(gaps) < 0.2, f"greedy action distances from the optimum: {np.round(gaps, 3)}"


def test_retrieval_network_learns_reacher_inverse_dynamics():
    """G (default size) trained in warm-up on 10k uniform-action steps predicts held-out parents.

    Bounds (measured: 1.6 %, 2 % and 13 %): the squared error is below 3 % of the states' variance
    in total and below 5 % of each dimension's variance on average, and below 20 % of the error of
    the trivial guess 'the parent is the child', which G's residual form starts from. The joint-1
    velocity keeps an error floor: at joint 1's limit many parent velocities lead to the same child.
    """
    config = WINFlowNetsConfig(warmup_steps=1_000_000, retrieval_updates_per_episode=20, buffer_capacity=20_000, seed=1)
    agent = WINFlowNetsAgent(config, 10, 2)
    env = make_env(seed=1)
    for episode in range(200):
        run_episode(env, agent, seed=episode)
    assert agent.phase == "warmup" and agent.retrieval_updates == 4000

    rng = np.random.default_rng(7)
    held_out = make_env(seed=10_000)
    parents, children, actions = [], [], []
    for episode in range(20):
        obs, _ = held_out.reset(seed=10_000 + episode)
        for _ in range(50):
            action = rng.uniform(-1, 1, 2).astype(np.float32)
            next_obs, *_ = held_out.step(action)
            parents.append(obs), children.append(next_obs), actions.append(action)
            obs = next_obs
    parent = np.array(parents, np.float32)
    with torch.no_grad():
        predicted = agent.retrieval(torch.tensor(np.array(children), dtype=torch.float32), torch.tensor(np.array(actions))).numpy()
    error = ((predicted - parent) ** 2).mean(axis=0)
    spread = parent.var(axis=0)
    copy_error = ((np.array(children) - parent) ** 2).mean(axis=0)
    assert error.mean() < 0.03 * spread.mean(), f"G error {error.mean():.4g} vs state variance {spread.mean():.4g}"
    assert (error / spread).mean() < 0.05, f"G error per dimension / variance: {error / spread}"
    assert error.mean() < 0.2 * copy_error.mean(), f"G error {error.mean():.4g} vs copy {copy_error.mean():.4g}"
