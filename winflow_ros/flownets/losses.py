"""The continuous flow-matching loss (paper eq. F_loss, in log space) and the retrieval MSE.

For every state s' = s_{t+1} of a sampled trajectory:
  inflow  = log(eps + exp F(s_t, a_t) + sum_k exp F(G(s', u_k), u_k))
  outflow = log(eps + lambda R(s') + exp F(s', a_{t+1}) + sum_k exp F(s', u'_k))   (s' not terminal)
  outflow = log(eps + lambda R(s'))                                                 (s' terminal)
with u_k, u'_k uniform in [-1, 1]^A. The observed edges (s_t, a_t) and (s', a_{t+1}) join the K
sampled ones as in CFlowNets' code, so both sums have K + 1 edges. The start state s_0 is never an
s', so it has no flow-matching term (CFlowNets likewise). The loss is the sum over a trajectory's
states of (inflow - outflow)^2, averaged over the trajectories. Every sum is a logsumexp, so
log-flows of any size stay finite.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn
from torch.nn import functional

from winflow_ros.flownets.buffer import TrajectoryBatch
from winflow_ros.flownets.networks import FlowNetwork, RetrievalNetwork


@dataclass(frozen=True)
class FlowBatch:
    """A TrajectoryBatch as torch tensors (B, L, ...): what the flow losses read."""

    obs: torch.Tensor
    action: torch.Tensor
    next_obs: torch.Tensor
    next_action: torch.Tensor
    reward: torch.Tensor
    distance: torch.Tensor
    terminal: torch.Tensor
    mask: torch.Tensor
    stale: torch.Tensor | None = None  # (B, L) bool: transitions from before a detected change of the arm
    # n-step outflow (TrajectoryBatch's fields of the same names; None for a one-step outflow)
    future_reward: torch.Tensor | None = None
    future_steps: torch.Tensor | None = None
    bootstrap_obs: torch.Tensor | None = None
    bootstrap_action: torch.Tensor | None = None
    bootstrap_has_next: torch.Tensor | None = None
    bootstrap_terminal: torch.Tensor | None = None

    @classmethod
    def from_numpy(cls, batch: TrajectoryBatch) -> FlowBatch:
        """Tensors sharing the batch's arrays (no copy)."""
        arrays = {name: getattr(batch, name) for name in cls.__dataclass_fields__}
        return cls(**{name: None if array is None else torch.from_numpy(array) for name, array in arrays.items()})


def flow_reward(
    kind: str, reward: torch.Tensor, distance: torch.Tensor, terminal: torch.Tensor, temperature: float, minimum: float
) -> torch.Tensor:
    """The positive flow reward R(s') from the dense reward r of the step into s' and its distance.

    sparse_terminal (CFlowNets): max(1 - distance, minimum) at the episode's last state, 0 elsewhere.
    exp_dense: exp(r / temperature) at every state (r <= 0 for Reacher, so R is in (0, 1]).
    """
    if kind == "sparse_terminal":
        return torch.where(terminal, torch.clamp(1.0 - distance, min=minimum), torch.zeros((), dtype=distance.dtype))
    if kind == "exp_dense":
        return torch.exp(reward / temperature)
    raise ValueError(f"flow_reward must be 'sparse_terminal' or 'exp_dense', got {kind!r}")


def log_inflow(edge_log_flows: torch.Tensor, eps: float) -> torch.Tensor:
    """log(eps + sum_e exp edge_log_flows[..., e])."""
    return torch.logaddexp(torch.logsumexp(edge_log_flows, dim=-1), torch.tensor(math.log(eps)))


def log_outflow(
    edge_log_flows: torch.Tensor, log_scaled_reward: torch.Tensor, terminal: torch.Tensor, eps: float
) -> torch.Tensor:
    """log(eps + lambda R + sum_e exp edge_log_flows[..., e]), the edges dropped where terminal.

    log_scaled_reward is log(lambda R), -inf where R = 0.
    """
    log_eps = torch.tensor(math.log(eps))
    end_only = torch.logaddexp(log_scaled_reward, log_eps)
    with_edges = torch.logaddexp(end_only, torch.logsumexp(edge_log_flows, dim=-1))
    return torch.where(terminal, end_only, with_edges)


def trajectory_loss(inflow: torch.Tensor, outflow: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Sum over each trajectory's real steps of (inflow - outflow)^2, averaged over trajectories (B, L)."""
    return masked_trajectory_mean((inflow - outflow) ** 2, mask)


def masked_trajectory_mean(step_losses: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Per-step losses (B, L) summed over each row's real steps (mask), averaged over rows."""
    return torch.where(mask, step_losses, torch.zeros((), dtype=step_losses.dtype)).sum(dim=1).mean()


def flow_matching_loss(
    flow: FlowNetwork,
    retrieval: RetrievalNetwork,
    batch: FlowBatch,
    log_scaled_reward: torch.Tensor,
    flow_actions: int,
    eps: float,
    generator: torch.Generator,
) -> torch.Tensor:
    """The additive flow-matching loss of a trajectory batch; gradients reach F only.

    log_scaled_reward is log(lambda R(s')) per step (B, L). G's parents are computed without
    gradient: G learns from its own MSE (Algorithm 2 updates F with L_theta and G with L_phi),
    not from the flow loss.
    """
    obs, action, next_obs = batch.obs, batch.action, batch.next_obs
    size, length, action_dim = action.shape
    uniform = torch.rand((2, size, length, flow_actions, action_dim), generator=generator) * 2.0 - 1.0
    inflow_actions, outflow_actions = uniform[0], uniform[1]
    with torch.no_grad():
        parents = retrieval(next_obs.unsqueeze(2), inflow_actions)                      # (B, L, K, S)
    in_states = torch.cat([obs.unsqueeze(2), parents], dim=2)                           # (B, L, K+1, S)
    in_actions = torch.cat([action.unsqueeze(2), inflow_actions], dim=2)
    out_actions = torch.cat([batch.next_action.unsqueeze(2), outflow_actions], dim=2)  # (B, L, K+1, A)
    inflow = log_inflow(flow(in_states, in_actions), eps)
    outflow = log_outflow(flow(next_obs.unsqueeze(2), out_actions), log_scaled_reward, batch.terminal, eps)
    return trajectory_loss(inflow, outflow, batch.mask)


def log_mean_exp(values: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """log(mean(exp(values))) along dim, overflow-free."""
    return torch.logsumexp(values, dim=dim) - math.log(values.shape[dim])


def local_soft_value(
    target_flow: FlowNetwork,
    next_obs: torch.Tensor,
    uniform_actions: torch.Tensor,
    next_action: torch.Tensor,
    has_next: torch.Tensor,
    beta: float,
    local_actions: int,
    width: float,
    generator: torch.Generator,
) -> torch.Tensor:
    """(1/beta) log E_{a' ~ U[-1,1]^A} exp(beta f_target(s', a')), importance sampled (B, L).

    At a large beta the integrand is a narrow peak near the best action, which a few uniform samples
    rarely hit, so their log-mean-exp is biased low and noisy. Beside the uniform samples this draws
    local_actions uniformly in the box of half-width `width` around the observed a_{t+1} (clipped to
    [-1, 1]^A; rows with no next action get none) and combines both with the balance heuristic (Veach,
    1997): weight u / (n_u u + n_l q(a)) for the uniform density u and the box density q. That is
    unbiased for the integral with any box, and exact in the limit of many samples.
    """
    size, length, action_dim = next_action.shape
    low = torch.clamp(next_action - width, min=-1.0)
    high = torch.clamp(next_action + width, max=1.0)
    offsets = torch.rand((size, length, local_actions, action_dim), generator=generator)
    local = low.unsqueeze(2) + (high - low).unsqueeze(2) * offsets
    actions = torch.cat([uniform_actions, local], dim=2)                                    # (B, L, n_u + n_l, A)
    inside = ((actions >= low.unsqueeze(2)) & (actions <= high.unsqueeze(2))).all(-1)
    local_count = local_actions * has_next.to(actions.dtype)                                 # (B, L)
    log_uniform = -action_dim * math.log(2.0)
    box_density = torch.exp(-torch.log(high - low).sum(-1))                                  # (B, L)
    mixture = uniform_actions.shape[2] * math.exp(log_uniform) + (local_count * box_density).unsqueeze(-1) * inside
    log_weights = log_uniform - torch.log(mixture)
    is_local = torch.arange(actions.shape[2]) >= uniform_actions.shape[2]
    log_weights = torch.where(is_local & ~has_next.unsqueeze(-1), torch.full_like(log_weights, -math.inf), log_weights)
    return torch.logsumexp(beta * target_flow(next_obs.unsqueeze(2), actions) + log_weights, dim=-1) / beta


def refined_child_values(
    target_flow: FlowNetwork, next_obs: torch.Tensor, actions: torch.Tensor, scaled_values: torch.Tensor,
    count: int, width: float, generator: torch.Generator,
) -> torch.Tensor:
    """f_target at `count` actions uniform in the box of half-width `width` around the best of `actions` (B, L, count).

    At a large beta the soft value is nearly the maximum of f over the actions, which a few uniform
    child actions and the stored a_{t+1} (an older policy's choice) find only roughly: a target
    below the current policy's value. A second, local look around the best child found is a
    one-step search for the maximum, as the sampler's M candidates do when acting (with a clipped
    double F the estimate stays pessimistic).
    """
    size, length, _, action_dim = actions.shape
    best = torch.gather(actions, 2, scaled_values.argmax(-1)[..., None, None].expand(size, length, 1, action_dim))
    offsets = (torch.rand((size, length, count, action_dim), generator=generator) * 2.0 - 1.0) * width
    return target_flow(next_obs.unsqueeze(2), torch.clamp(best + offsets, -1.0, 1.0))


@dataclass(frozen=True)
class SoftFlowSettings:
    """The exp_return flow loss's settings: the WINFlowNetsConfig fields of the same meaning."""

    beta: float  # flow_beta
    discount: float
    control_cost: float
    parent_actions: int  # flow_actions: G's parents K per state
    child_actions: int  # outflow_actions: uniform child actions beside a_{t+1}
    inflow_edges: str = "retrieved"
    local_actions: int = 0  # outflow_local_actions
    local_width: float = 0.2  # outflow_local_width
    drop_stale_observed: bool = False  # the reaction's adapt_replace_stale_edges: G's parents only for stale steps
    refine_actions: int = 0  # outflow_refine_actions: child actions near the best child found

    @classmethod
    def from_config(cls, config: Any) -> SoftFlowSettings:
        return cls(config.flow_beta, config.discount, config.control_cost, config.flow_actions,
                   config.outflow_actions, config.inflow_edges, config.outflow_local_actions,
                   config.outflow_local_width, refine_actions=config.outflow_refine_actions)


def soft_flow_matching_loss(
    flow: FlowNetwork,
    target_flow: FlowNetwork,
    retrieval: RetrievalNetwork,
    batch: FlowBatch,
    settings: SoftFlowSettings,
    generator: torch.Generator,
) -> torch.Tensor:
    """Flow matching for the trajectory reward R(tau) = exp(beta * discounted return), in reward units.

    F's output f is in reward units: log F(s, a) = beta f(s, a). R(tau) factorises into the edge
    rewards exp(beta r), so the flow-matching condition of a state s' reads, in log space and
    divided by beta,
      inflow(s')  = (1/beta) log mean_e exp(beta (f(p_e, u_e) - r(p_e, u_e, s')))   over parent edges
      outflow(s') = discount * (1/beta) log mean_a' exp(beta f_target(s', a'))       over child edges
    The parent edges are the observed one (s_t, a_t) and G's K parents G(s', u_k) with uniform u_k,
    whose edge reward Reacher gives in closed form, r = -|fingertip - target|(s') - control_cost |u_k|^2;
    the child edges are the observed a_{t+1} (where the episode goes on) and outflow_actions uniform ones.
    With an exact G every parent edge has f - r = outflow, so the condition is the soft Bellman
    equation with a uniform reference measure (Tiapkin et al., 2024). The outflow comes from a slowly
    updated copy of F (target_flow) without gradient; with discount < 1 it is bootstrapped through
    the time limit (the 50-step end is a truncation, not a terminal state; Pardo et al., 2018), with
    discount 1 the last state's outflow is 0. With local_actions > 0 the child edges are instead the
    uniform ones plus local_actions drawn near a_{t+1}, importance-sampled (local_soft_value). Loss: the squared difference, summed over a batch row's
    steps and averaged over rows (trajectory_loss).
    inflow_edges (ablations): "retrieved" as above; "observed": the observed parent edge only (no G;
    soft Q-learning); "per_edge": every parent edge matched to the outflow on its own (G as a model
    that adds K edges of data).
    """
    beta, discount, inflow_edges = settings.beta, settings.discount, settings.inflow_edges
    obs, action, next_obs = batch.obs, batch.action, batch.next_obs
    size, length, action_dim = action.shape
    parent_actions = torch.rand((size, length, settings.parent_actions, action_dim), generator=generator) * 2.0 - 1.0
    child_actions = torch.rand((size, length, settings.child_actions, action_dim), generator=generator) * 2.0 - 1.0
    if batch.bootstrap_obs is None:
        value_obs, value_action, value_terminal = next_obs, batch.next_action, batch.terminal
        has_next = ~batch.terminal & batch.mask
    else:
        value_obs, value_action, value_terminal = batch.bootstrap_obs, batch.bootstrap_action, batch.bootstrap_terminal
        has_next = batch.bootstrap_has_next & batch.mask
    with torch.no_grad():
        if settings.local_actions:
            soft_value = local_soft_value(
                target_flow, value_obs, child_actions, value_action, has_next, beta, settings.local_actions,
                settings.local_width, generator,
            )
        else:
            child_values = beta * target_flow(value_obs.unsqueeze(2), child_actions)          # (B, L, K)
            observed_child = beta * target_flow(value_obs, value_action)                      # (B, L)
            # The observed next action is a child edge only where the episode goes on.
            observed_child = torch.where(has_next, observed_child, torch.full_like(observed_child, -math.inf))
            edges = torch.cat([observed_child.unsqueeze(-1), child_values], dim=-1)
            counts = settings.child_actions + has_next.to(child_values.dtype)
            if settings.refine_actions:
                edges = torch.cat([edges, refined_child_values(
                    target_flow, value_obs, torch.cat([value_action.unsqueeze(2), child_actions], dim=2), edges,
                    settings.refine_actions, settings.local_width, generator) * beta], dim=-1)
                counts = counts + settings.refine_actions
            soft_value = (torch.logsumexp(edges, dim=-1) - torch.log(counts)) / beta
        if discount >= 1.0:
            soft_value = torch.where(value_terminal, torch.zeros_like(soft_value), soft_value)
        if batch.future_reward is not None:
            # n-step: s_{t+1}'s value from its stored continuation, r_{t+1} + ... + gamma^(m-1) r_{t+m} + gamma^m V.
            powers = discount ** torch.arange(batch.future_reward.shape[-1], dtype=soft_value.dtype)
            soft_value = (batch.future_reward * powers).sum(-1) + discount ** batch.future_steps.to(soft_value.dtype) * soft_value
        outflow = discount * soft_value if discount < 1.0 else soft_value
    if inflow_edges == "observed":
        return sum(trajectory_loss(values - batch.reward, outflow, batch.mask) for values in flow.members(obs, action))
    with torch.no_grad():
        parents = retrieval(next_obs.unsqueeze(2), parent_actions)                            # (B, L, K, S)
        parent_rewards = -batch.distance.unsqueeze(-1) - settings.control_cost * (parent_actions**2).sum(-1)
        edge_rewards = torch.cat([batch.reward.unsqueeze(-1), parent_rewards], dim=-1)      # (B, L, K+1)
    in_states = torch.cat([obs.unsqueeze(2), parents], dim=2)
    in_actions = torch.cat([action.unsqueeze(2), parent_actions], dim=2)
    # One loss per member of F (one for a single network), each towards the same outflow.
    return sum(_inflow_loss(values - edge_rewards, outflow, batch, settings) for values in flow.members(in_states, in_actions))


def _inflow_loss(edge_values: torch.Tensor, outflow: torch.Tensor, batch: FlowBatch, settings: SoftFlowSettings) -> torch.Tensor:
    """soft_flow_matching_loss's term of one flow network: its parent edges' values f - r (B, L, K+1) against the outflow."""
    beta = settings.beta
    if settings.inflow_edges == "per_edge":
        return masked_trajectory_mean(((edge_values - outflow.unsqueeze(-1)) ** 2).mean(-1), batch.mask)
    if settings.drop_stale_observed and batch.stale is not None:
        # A transition from before a change of the arm is a parent edge of the old dynamics; G, trained on
        # the new arm, retrieves parents of the new one: for those steps the inflow holds G's edges only.
        stale = batch.stale.unsqueeze(-1) & (torch.arange(edge_values.shape[-1]) == 0)
        scaled = torch.where(stale, torch.full_like(edge_values, -math.inf), beta * edge_values)
        counts = edge_values.shape[-1] - batch.stale.to(edge_values.dtype)
        return trajectory_loss((torch.logsumexp(scaled, dim=-1) - torch.log(counts)) / beta, outflow, batch.mask)
    inflow = log_mean_exp(beta * edge_values) / beta
    return trajectory_loss(inflow, outflow, batch.mask)


def retrieval_loss(retrieval: nn.Module, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    """Mean squared error of the predicted parent G(s_{t+1}, a_t) against s_t (paper eq. for L_phi)."""
    return functional.mse_loss(retrieval(next_obs, action), obs)
