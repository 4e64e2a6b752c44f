"""exp_return: flow matching for the trajectory reward R(tau) = exp(flow_beta x discounted return), a soft Bellman equation.

docs/learning.md, "Flow matching for the trajectory reward", says why and how.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import torch

from winflow_ros.flownets.losses.batch import FlowBatch, FlowLoss, masked_trajectory_mean, trajectory_loss
from winflow_ros.flownets.networks import FlowNetwork, RetrievalNetwork


def log_mean_exp(values: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """log(mean(exp(values))) along dim, overflow-free."""
    return torch.logsumexp(values, dim=dim) - math.log(values.shape[dim])


def grid_shape(cells: int, dims: int) -> tuple[int, ...]:
    """The most even split of `cells` into `dims` whole factors, smallest first (32 cells in 2-D: 4 x 8)."""
    if dims == 1:
        return (cells,)
    first = max(d for d in range(1, cells + 1) if cells % d == 0 and d ** dims <= cells)
    return (first, *grid_shape(cells // first, dims - 1))


def child_action_draws(leading: tuple[int, ...], count: int, action_dim: int, stratified: bool,
                       generator: torch.Generator) -> torch.Tensor:
    """count child actions in [-1, 1]^A per row (*leading, count, A): independent uniform draws, or one
    uniform draw in each cell of a grid_shape(count, A) grid over the box.

    Each stratified draw is still uniform over the box, so every estimate built on uniform draws stays
    valid; but the draws cover the box evenly, so a narrow peak of f is hit more evenly across rows
    and the soft value's error falls (by a quarter at 32 draws; docs/learning.md, issue 16 rounds 7-8).
    """
    offsets = torch.rand((*leading, count, action_dim), generator=generator)
    if not stratified:
        return offsets * 2.0 - 1.0
    shape = torch.tensor(grid_shape(count, action_dim), dtype=offsets.dtype)
    cells = torch.cartesian_prod(*(torch.arange(int(n), dtype=offsets.dtype) for n in shape)).reshape(count, action_dim)
    return (cells + offsets) / shape * 2.0 - 1.0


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
    stale_inflow: str = "both"  # the reaction's adapt_stale_inflow: the parent edges of a batch's stale steps
    refine_actions: int = 0  # outflow_refine_actions: child actions near the best child found
    stratified_children: bool = False  # outflow_sampling == "stratified"

    @classmethod
    def from_config(cls, config: Any) -> SoftFlowSettings:
        return cls(config.flow_beta, config.discount, config.control_cost, config.flow_actions,
                   config.outflow_actions, config.inflow_edges, config.outflow_local_actions,
                   config.outflow_local_width, refine_actions=config.outflow_refine_actions,
                   stratified_children=config.outflow_sampling == "stratified")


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
    the child edges are the observed a_{t+1} (where the episode goes on) and outflow_actions uniform ones
    (independent, or stratified over the box: child_action_draws).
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
    child_actions = child_action_draws((size, length), settings.child_actions, action_dim, settings.stratified_children, generator)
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
            # The observed next action and the K uniform ones in one call of F (one pass over its layers).
            actions = torch.cat([value_action.unsqueeze(2), child_actions], dim=2)            # (B, L, 1 + K, A)
            edges = beta * target_flow(value_obs.unsqueeze(2), actions)                       # (B, L, 1 + K)
            # The observed next action is a child edge only where the episode goes on.
            edges[..., 0].masked_fill_(~has_next, -math.inf)
            counts = settings.child_actions + has_next.to(edges.dtype)
            if settings.refine_actions:
                edges = torch.cat([edges, refined_child_values(
                    target_flow, value_obs, actions, edges, settings.refine_actions, settings.local_width,
                    generator) * beta], dim=-1)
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
    if settings.stale_inflow != "both" and batch.stale is not None:
        # A transition from before a change of the arm is a parent edge of the old dynamics, and G, which
        # follows the arm since the change, retrieves parents of the new one at a state it may have no
        # data near: "retrieved" keeps G's edges only at those steps, "observed" the observed edge only.
        observed = torch.arange(edge_values.shape[-1]) == 0
        dropped = batch.stale.unsqueeze(-1) & (observed if settings.stale_inflow == "retrieved" else ~observed)
        scaled = torch.where(dropped, torch.full_like(edge_values, -math.inf), beta * edge_values)
        counts = edge_values.shape[-1] - dropped.sum(dim=-1).to(edge_values.dtype)
        return trajectory_loss((torch.logsumexp(scaled, dim=-1) - torch.log(counts)) / beta, outflow, batch.mask)
    inflow = log_mean_exp(beta * edge_values) / beta
    return trajectory_loss(inflow, outflow, batch.mask)


class ExpReturnLoss(FlowLoss):
    """soft_flow_matching_loss: F in reward units (log F = flow_beta f), outflow from the Polyak copy of F."""

    soft = True

    def log_flow_scale(self, config: Any) -> float:
        return config.flow_beta

    def outflow_steps(self, config: Any) -> int:
        return config.flow_nstep

    def loss(
        self, flow: FlowNetwork, target_flow: FlowNetwork, retrieval: RetrievalNetwork, batch: FlowBatch,
        config: Any, stale_inflow: str, generator: torch.Generator,
    ) -> torch.Tensor:
        settings = SoftFlowSettings.from_config(config)
        if stale_inflow != "both":
            settings = dataclasses.replace(settings, stale_inflow=stale_inflow)
        return soft_flow_matching_loss(flow, target_flow, retrieval, batch, settings, generator)
