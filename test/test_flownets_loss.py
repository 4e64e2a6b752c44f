"""The flow-matching loss and the retrieval MSE against hand computations; finiteness for huge flows."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from winflow_ros.flownets.losses import flow_reward
from winflow_ros.flownets.losses.additive import flow_matching_loss, log_inflow, log_outflow
from winflow_ros.flownets.losses.batch import FlowBatch, trajectory_loss
from winflow_ros.flownets.config import WINFlowNetsConfig
from winflow_ros.flownets.losses.exp_return import (
    SoftFlowSettings, child_action_draws, grid_shape, local_soft_value, soft_flow_matching_loss,
)
from winflow_ros.flownets.losses.retrieval import retrieval_loss
from winflow_ros.flownets.networks import FlowNetwork, RetrievalNetwork


def test_log_inflow_and_outflow_by_hand():
    edges = torch.tensor([[0.0, math.log(2.0)], [math.log(3.0), -1.0]])
    # log(eps + e^0 + 2) with eps = 0.5, and log(0.5 + 3 + e^-1)
    assert torch.allclose(log_inflow(edges, eps=0.5), torch.tensor([math.log(3.5), math.log(3.5 + math.exp(-1.0))]))
    log_reward = torch.tensor([math.log(4.0), -math.inf])
    terminal = torch.tensor([True, False])
    expected = torch.tensor([math.log(0.5 + 4.0), math.log(0.5 + 0.0 + 3.0 + math.exp(-1.0))])
    assert torch.allclose(log_outflow(edges, log_reward, terminal, eps=0.5), expected)
    # A non-terminal state with a reward: eps + lambda R + the edges.
    both = log_outflow(edges[:1], torch.tensor([math.log(4.0)]), torch.tensor([False]), eps=0.5)
    assert torch.allclose(both, torch.tensor([math.log(0.5 + 4.0 + 1.0 + 2.0)]))


def test_trajectory_loss_sums_over_steps_and_averages_over_trajectories():
    inflow = torch.tensor([[1.0, 2.0, 3.0], [0.0, 0.0, 5.0]])
    outflow = torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 0.0]])
    mask = torch.tensor([[True, True, True], [True, True, False]])
    # trajectory 1: 1 + 4 + 9 = 14; trajectory 2: 1 + 1 (third step is padding) = 2; mean 8
    assert float(trajectory_loss(inflow, outflow, mask)) == pytest.approx(8.0)


def test_flow_reward_transforms():
    reward = torch.tensor([-0.2, -0.5, -0.1])
    distance = torch.tensor([0.3, 0.05, 1.5])
    terminal = torch.tensor([False, True, True])
    sparse = flow_reward("sparse_terminal", reward, distance, terminal, temperature=0.1, minimum=0.01)
    assert torch.allclose(sparse, torch.tensor([0.0, 0.95, 0.01]))
    dense = flow_reward("exp_dense", reward, distance, terminal, temperature=0.5, minimum=0.01)
    assert torch.allclose(dense, torch.exp(reward / 0.5))
    with pytest.raises(ValueError, match="flow_reward"):
        flow_reward("log", reward, distance, terminal, 1.0, 0.01)


def _tiny_networks() -> tuple[FlowNetwork, RetrievalNetwork]:
    torch.manual_seed(3)
    return FlowNetwork(2, 1, hidden=4, layers=1), RetrievalNetwork(2, 1, hidden=4, layers=1)


def test_flow_matching_loss_equals_a_loop_over_states_and_edges():
    """An independent, scalar re-computation of eq. F_loss (python loops, math.exp/log) on 2 short episodes."""
    flow, retrieval = _tiny_networks()
    rng = np.random.default_rng(0)
    batch, length, K, eps, lam = 2, 3, 2, 0.7, 2.5
    obs = torch.tensor(rng.normal(size=(batch, length, 2)), dtype=torch.float32)
    action = torch.tensor(rng.uniform(-1, 1, (batch, length, 1)), dtype=torch.float32)
    next_obs = torch.tensor(rng.normal(size=(batch, length, 2)), dtype=torch.float32)
    next_action = torch.cat([action[:, 1:], torch.zeros(batch, 1, 1)], dim=1)
    reward = torch.tensor([[0.2, 0.4, 0.9], [0.3, 0.6, 0.0]])           # R(s'); padding in the last slot of #2
    terminal = torch.tensor([[False, False, True], [False, True, False]])
    mask = torch.tensor([[True, True, True], [True, True, False]])
    next_action[1, 1] = 0.0
    generator = torch.Generator().manual_seed(11)
    replay = torch.Generator().set_state(generator.get_state())
    batch_tensors = FlowBatch(obs, action, next_obs, next_action, torch.zeros_like(reward), torch.zeros_like(reward),
                              terminal, mask)
    loss = flow_matching_loss(flow, retrieval, batch_tensors, torch.log(reward * lam), K, eps, generator)

    uniform = torch.rand((2, batch, length, K, 1), generator=replay) * 2.0 - 1.0
    total = 0.0
    with torch.no_grad():
        total = _loop_loss(flow, retrieval, obs, action, next_obs, next_action, reward, terminal, mask, uniform, eps, lam)
    assert loss.item() == pytest.approx(total / batch, rel=1e-5)


def _loop_loss(flow, retrieval, obs, action, next_obs, next_action, reward, terminal, mask, uniform, eps, lam):
    batch, length, _ = obs.shape
    K = uniform.shape[3]

    def edge_flow(state: torch.Tensor, act: torch.Tensor) -> float:
        return math.exp(float(flow(state.reshape(1, 2), act.reshape(1, 1))))

    total = 0.0
    for b in range(batch):
        episode = 0.0
        for t in range(length):
            if not mask[b, t]:
                continue
            inflow = eps + edge_flow(obs[b, t], action[b, t])
            for k in range(K):
                u = uniform[0, b, t, k]
                parent = retrieval(next_obs[b, t].reshape(1, 2), u.reshape(1, 1))
                inflow += edge_flow(parent, u)
            outflow = eps + lam * float(reward[b, t])
            if not terminal[b, t]:
                outflow += edge_flow(next_obs[b, t], next_action[b, t])
                for k in range(K):
                    outflow += edge_flow(next_obs[b, t], uniform[1, b, t, k])
            episode += (math.log(inflow) - math.log(outflow)) ** 2
        total += episode
    return total


def test_flow_matching_loss_finite_for_huge_log_flows_and_gradients_reach_f_only():
    flow, retrieval = _tiny_networks()
    with torch.no_grad():
        flow.body[-1].bias.fill_(5_000.0)   # log-flows ~ 5000: exp overflows float32 by far
    obs = torch.zeros(1, 2, 2)
    action = torch.zeros(1, 2, 1)
    log_reward = torch.tensor([[-math.inf, math.log(2.0)]])
    zeros = torch.zeros(1, 2)
    batch = FlowBatch(obs, action, obs + 1.0, action, zeros, zeros, torch.tensor([[False, True]]),
                      torch.ones(1, 2, dtype=torch.bool))
    loss = flow_matching_loss(flow, retrieval, batch, log_reward, 4, 1.0, torch.Generator().manual_seed(0))
    loss.backward()
    assert torch.isfinite(loss) and loss.item() > 1e6   # the terminal state's outflow is log(1 + 2), its inflow ~5000
    assert all(torch.isfinite(p.grad).all() for p in flow.parameters())
    assert all(p.grad is None for p in retrieval.parameters())


def test_retrieval_loss_by_hand():
    retrieval = RetrievalNetwork(2, 1, hidden=3, layers=1)
    with torch.no_grad():
        for parameter in retrieval.parameters():
            parameter.zero_()
        retrieval.body[-1].bias.copy_(torch.tensor([1.0, -2.0]))   # G(s', a) = s' + (1, -2)
    next_obs = torch.tensor([[0.0, 0.0], [1.0, 1.0]])
    obs = torch.tensor([[1.0, -1.0], [2.0, -1.0]])
    # predictions (1, -2) and (2, -1): errors (0, 1) and (0, 0) -> mean of squares 1/4
    assert retrieval_loss(retrieval, obs, torch.zeros(2, 1), next_obs).item() == pytest.approx(0.25)


@pytest.mark.parametrize("inflow_edges", ["retrieved", "observed", "per_edge", "retrieved, stale retrieved",
                                          "retrieved, stale observed"])
def test_soft_flow_matching_loss_equals_a_loop_over_states_and_edges(inflow_edges: str):
    """An independent scalar re-computation of the exp_return loss: discount 1 (a terminal's outflow is 0) and 0.9.

    "stale retrieved" / "stale observed": the reaction's loss, where a stale step's inflow holds G's parents
    only / its observed edge only."""
    inflow_edges, _, stale_inflow = inflow_edges.partition(", stale ")
    stale_inflow = stale_inflow or "both"
    flow, retrieval = _tiny_networks()
    target = FlowNetwork(2, 1, hidden=4, layers=1)
    rng = np.random.default_rng(1)
    size, length, K, beta, cost = 2, 3, 3, 4.0, 0.5
    obs = torch.tensor(rng.normal(size=(size, length, 2)), dtype=torch.float32)
    action = torch.tensor(rng.uniform(-1, 1, (size, length, 1)), dtype=torch.float32)
    next_obs = torch.tensor(rng.normal(size=(size, length, 2)), dtype=torch.float32)
    next_action = torch.tensor(rng.uniform(-1, 1, (size, length, 1)), dtype=torch.float32)
    reward = torch.tensor(rng.uniform(-1, 0, (size, length)), dtype=torch.float32)
    distance = torch.tensor(rng.uniform(0, 1, (size, length)), dtype=torch.float32)
    terminal = torch.tensor([[False, False, True], [False, True, False]])
    mask = torch.tensor([[True, True, True], [True, True, False]])
    stale = torch.tensor([[True, False, True], [False, True, False]])
    batch = FlowBatch(obs, action, next_obs, next_action, reward, distance, terminal, mask, stale)
    for discount in (1.0, 0.9):
        generator = torch.Generator().manual_seed(5)
        replay = torch.Generator().set_state(generator.get_state())
        settings = SoftFlowSettings(beta, discount, cost, K, K + 1, inflow_edges, stale_inflow=stale_inflow)
        loss = soft_flow_matching_loss(flow, target, retrieval, batch, settings, generator)
        parent_u = torch.rand((size, length, K, 1), generator=replay) * 2.0 - 1.0
        child_u = torch.rand((size, length, K + 1, 1), generator=replay) * 2.0 - 1.0

        def f(network, state, act) -> float:
            return float(network(state.reshape(1, 2), act.reshape(1, 1)))

        total = 0.0
        with torch.no_grad():
            for b in range(size):
                for t in range(length):
                    if not mask[b, t]:
                        continue
                    s_next = next_obs[b, t]
                    children = [math.exp(beta * f(target, s_next, child_u[b, t, k])) for k in range(K + 1)]
                    if not terminal[b, t]:
                        children.append(math.exp(beta * f(target, s_next, next_action[b, t])))
                    value = math.log(sum(children) / len(children)) / beta
                    outflow = discount * value if discount < 1 else (0.0 if terminal[b, t] else value)
                    kept = "both" if not stale[b, t] else stale_inflow
                    edges = [] if kept == "retrieved" else [f(flow, obs[b, t], action[b, t]) - float(reward[b, t])]
                    for k in range(K if inflow_edges != "observed" and kept != "observed" else 0):
                        u = parent_u[b, t, k]
                        parent = retrieval(s_next.reshape(1, 2), u.reshape(1, 1))
                        edges.append(f(flow, parent, u) - (-float(distance[b, t]) - cost * float(u) ** 2))
                    if inflow_edges == "per_edge":
                        total += sum((edge - outflow) ** 2 for edge in edges) / len(edges)
                    else:
                        inflow = math.log(sum(math.exp(beta * edge) for edge in edges) / len(edges)) / beta
                        total += (inflow - outflow) ** 2
        assert loss.item() == pytest.approx(total / size, rel=1e-4), discount


def test_soft_flow_matching_loss_trains_f_only():
    flow, retrieval = _tiny_networks()
    target = FlowNetwork(2, 1, hidden=4, layers=1)
    with torch.no_grad():
        flow.body[-1].bias.fill_(50.0)   # beta * f = 5000: exp overflows float32 by far
    ones = torch.ones(1, 2, dtype=torch.bool)
    batch = FlowBatch(torch.zeros(1, 2, 2), torch.zeros(1, 2, 1), torch.ones(1, 2, 2), torch.zeros(1, 2, 1),
                      -torch.ones(1, 2), torch.ones(1, 2), torch.tensor([[False, True]]), ones)
    loss = soft_flow_matching_loss(flow, target, retrieval, batch, SoftFlowSettings(100.0, 0.99, 1.0, 4, 4),
                                   torch.Generator().manual_seed(0))
    loss.backward()
    assert torch.isfinite(loss) and loss.item() > 100.0
    assert all(torch.isfinite(p.grad).all() for p in flow.parameters())
    assert all(p.grad is None for p in retrieval.parameters()) and all(p.grad is None for p in target.parameters())


class _Peak(torch.nn.Module):
    """f(s, a) = -|a - centre|^2 for every state: exp(beta f) is a narrow peak with a known integral."""

    def __init__(self, centre: float) -> None:
        super().__init__()
        self.centre = centre

    def forward(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return -((action - self.centre) ** 2).sum(-1) + 0.0 * state.sum(-1)


def test_local_soft_value_is_an_unbiased_estimate_of_the_uniform_integral():
    beta, centre = 100.0, 0.3
    flow = _Peak(centre)
    # (1/4) x integral over [-1, 1]^2 of exp(-beta |a - c|^2) = (pi / beta) / 4 (the peak lies well inside).
    exact = (math.pi / beta) / 4
    generator = torch.Generator().manual_seed(0)
    draws = 4000
    states = torch.zeros(draws, 1, 3)
    uniform = torch.rand((draws, 1, 8, 2), generator=generator) * 2 - 1
    near = torch.full((draws, 1, 2), centre + 0.05)  # the observed a_{t+1}: near the peak, not on it
    has_next = torch.ones(draws, 1, dtype=torch.bool)
    values = local_soft_value(flow, states, uniform, near, has_next, beta, 8, 0.2, generator)
    estimate = float(torch.exp(beta * values).mean())
    assert estimate == pytest.approx(exact, rel=0.05)
    # The plain 8-sample uniform estimate is unbiased too, but far noisier: the peak is rarely hit.
    plain = torch.exp(beta * flow(states.unsqueeze(2), uniform)).mean(-1).squeeze(1)
    assert float(plain.std()) > 5 * float(torch.exp(beta * values).std())
    # A row with no next action has no local samples: its value is the uniform samples' log-mean-exp.
    no_next = local_soft_value(flow, states[:5], uniform[:5], near[:5], torch.zeros(5, 1, dtype=torch.bool), beta, 8,
                               0.2, generator)
    expected = (torch.logsumexp(beta * flow(states[:5].unsqueeze(2), uniform[:5]), -1) - math.log(8)) / beta
    torch.testing.assert_close(no_next, expected)


@pytest.mark.parametrize(("cells", "dims", "shape"), [(32, 2, (4, 8)), (64, 2, (8, 8)), (24, 2, (4, 6)), (31, 2, (1, 31)),
                                                     (12, 3, (2, 2, 3)), (5, 1, (5,))])
def test_grid_shape_is_the_most_even_split_into_whole_factors(cells, dims, shape):
    assert grid_shape(cells, dims) == shape


def test_stratified_child_actions_put_one_draw_in_every_cell_and_estimate_the_integral_with_less_noise():
    generator = torch.Generator().manual_seed(0)
    draws = child_action_draws((500, 2), 32, 2, True, generator)                             # (500, 2, 32, 2)
    cells = torch.floor((draws + 1.0) / 2.0 * torch.tensor([4.0, 8.0])).to(torch.int64)
    cell_index = (cells[..., 0] * 8 + cells[..., 1]).sort(dim=-1).values
    assert torch.equal(cell_index, torch.arange(32).expand(500, 2, 32))
    # Each draw is uniform over the box: the mean of exp(beta f) is the integral's, as with independent draws ...
    beta, flow = 30.0, _Peak(0.3)
    # (1/4) x integral over [-1, 1]^2 of exp(-beta |a - c|^2), one erf factor per axis.
    axis = math.sqrt(math.pi / beta) / 2 * (math.erf(0.7 * math.sqrt(beta)) + math.erf(1.3 * math.sqrt(beta)))
    exact = axis**2 / 4
    states = torch.zeros(4000, 1, 3)
    estimates = {}
    for stratified in (False, True):
        actions = child_action_draws((4000, 1), 32, 2, stratified, generator)
        estimates[stratified] = torch.exp(beta * flow(states.unsqueeze(2), actions)).mean(-1)
        assert float(estimates[stratified].mean()) == pytest.approx(exact, rel=0.03)
    # ... and the even cover makes the per-row estimate less noisy.
    assert float(estimates[True].std()) < 0.8 * float(estimates[False].std())
    assert SoftFlowSettings.from_config(WINFlowNetsConfig(outflow_sampling="stratified")).stratified_children
    assert not SoftFlowSettings.from_config(WINFlowNetsConfig()).stratified_children


def _soft_batch(seed: int, size: int = 3) -> FlowBatch:
    rng = np.random.default_rng(seed)

    def tensor(*shape, low=-1.0, high=1.0):
        return torch.tensor(rng.uniform(low, high, shape), dtype=torch.float32)

    return FlowBatch(tensor(size, 1, 2), tensor(size, 1, 1), tensor(size, 1, 2), tensor(size, 1, 1),
                     tensor(size, 1, low=-1.0, high=0.0), tensor(size, 1, low=0.0, high=1.0),
                     torch.zeros(size, 1, dtype=torch.bool), torch.ones(size, 1, dtype=torch.bool))


def test_ensemble_loss_is_each_members_loss_towards_the_ensembles_minimum():
    from winflow_ros.flownets.networks import FlowEnsemble

    torch.manual_seed(0)
    flow, target = FlowEnsemble(2, 1, 4, 1, count=2), FlowEnsemble(2, 1, 4, 1, count=2)
    _, retrieval = _tiny_networks()
    state, action = torch.randn(5, 2), torch.rand(5, 1)
    assert torch.equal(flow(state, action), torch.minimum(flow.flows[0](state, action), flow.flows[1](state, action)))
    batch, settings = _soft_batch(2), SoftFlowSettings(4.0, 0.9, 0.5, 3, 4)
    loss = soft_flow_matching_loss(flow, target, retrieval, batch, settings, torch.Generator().manual_seed(1))
    members = [soft_flow_matching_loss(member, target, retrieval, batch, settings, torch.Generator().manual_seed(1))
               for member in flow.flows]
    assert loss.item() == pytest.approx(sum(m.item() for m in members), rel=1e-6)
    assert members[0].item() != pytest.approx(members[1].item())


def test_nstep_outflow_is_the_discounted_stored_rewards_plus_the_bootstrapped_soft_value():
    """Observed inflow (no G) by hand: (f(s, a) - r - gamma (sum_j gamma^j r_j + gamma^m V(s_boot)))^2."""
    flow, retrieval = _tiny_networks()
    target = FlowNetwork(2, 1, hidden=4, layers=1)
    base, size, beta, gamma, children = _soft_batch(3), 3, 4.0, 0.9, 4
    rng = np.random.default_rng(4)
    future = torch.tensor(rng.uniform(-1, 0, (size, 1, 2)), dtype=torch.float32)
    steps = torch.tensor([[0], [1], [2]])
    future = future * (torch.arange(2) < steps.unsqueeze(-1))  # zeros past m, as the buffer gives them
    boot_obs = torch.tensor(rng.normal(size=(size, 1, 2)), dtype=torch.float32)
    boot_action = torch.tensor(rng.uniform(-1, 1, (size, 1, 1)), dtype=torch.float32)
    has_next = torch.tensor([[True], [False], [True]])
    batch = FlowBatch(**{**base.__dict__, "future_reward": future, "future_steps": steps, "bootstrap_obs": boot_obs,
                         "bootstrap_action": boot_action, "bootstrap_has_next": has_next,
                         "bootstrap_terminal": ~has_next})
    settings = SoftFlowSettings(beta, gamma, 0.5, 3, children, "observed")
    generator = torch.Generator().manual_seed(7)
    replay = torch.Generator().set_state(generator.get_state())
    loss = soft_flow_matching_loss(flow, target, retrieval, batch, settings, generator)
    torch.rand((size, 1, 3, 1), generator=replay)  # the parents' draw (unused without G's edges)
    child_u = torch.rand((size, 1, children, 1), generator=replay) * 2.0 - 1.0

    def f(network, state, act) -> float:
        return float(network(state.reshape(1, 2), act.reshape(1, 1)))

    total = 0.0
    with torch.no_grad():
        for b in range(size):
            edges = [math.exp(beta * f(target, boot_obs[b, 0], child_u[b, 0, k])) for k in range(children)]
            if has_next[b, 0]:
                edges.append(math.exp(beta * f(target, boot_obs[b, 0], boot_action[b, 0])))
            value = math.log(sum(edges) / len(edges)) / beta
            m = int(steps[b, 0])
            continuation = sum(gamma**j * float(future[b, 0, j]) for j in range(m)) + gamma**m * value
            edge = f(flow, base.obs[b, 0], base.action[b, 0]) - float(base.reward[b, 0])
            total += (edge - gamma * continuation) ** 2
    assert loss.item() == pytest.approx(total / size, rel=1e-4)


def test_refined_child_actions_lie_in_the_box_around_the_best_child():
    from winflow_ros.flownets.losses.exp_return import refined_child_values

    seen = []

    class Recorder(torch.nn.Module):
        def forward(self, state, action):
            seen.append(action)
            return action.sum(-1) + 0.0 * state.sum(-1)

    actions = torch.tensor([[[[0.9], [-0.5], [0.1]]], [[[0.0], [0.95], [-1.0]]]])   # (B=2, L=1, 3, A=1)
    scaled = torch.tensor([[[0.1, 3.0, 2.0]], [[-math.inf, 1.0, 5.0]]])             # best: -0.5 and -1.0
    values = refined_child_values(Recorder(), torch.zeros(2, 1, 2), actions, scaled, 50, 0.2,
                                  torch.Generator().manual_seed(0))
    refined = seen[0]
    assert values.shape == (2, 1, 50) and refined.shape == (2, 1, 50, 1)
    assert torch.all((refined[0] >= -0.7) & (refined[0] <= -0.3))
    assert torch.all((refined[1] >= -1.0) & (refined[1] <= -0.8))   # clipped to the action box
    with pytest.raises(ValueError, match="exclude each other"):
        from winflow_ros.flownets import WINFlowNetsConfig
        WINFlowNetsConfig(outflow_refine_actions=4, outflow_local_actions=4)
