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

import torch
from torch import nn
from torch.nn import functional

from winflow_ros.flownets.networks import FlowNetwork, RetrievalNetwork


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
    squared = torch.where(mask, (inflow - outflow) ** 2, torch.zeros((), dtype=inflow.dtype))
    return squared.sum(dim=1).mean()


def flow_matching_loss(
    flow: FlowNetwork,
    retrieval: RetrievalNetwork,
    obs: torch.Tensor,
    action: torch.Tensor,
    next_obs: torch.Tensor,
    next_action: torch.Tensor,
    log_scaled_reward: torch.Tensor,
    terminal: torch.Tensor,
    mask: torch.Tensor,
    flow_actions: int,
    eps: float,
    generator: torch.Generator,
) -> torch.Tensor:
    """The flow-matching loss of a trajectory batch (tensors (B, L, ...)); gradients reach F only.

    G's parents are computed without gradient: G learns from its own MSE (Algorithm 2 updates F
    with L_theta and G with L_phi), not from the flow loss.
    """
    batch, length, action_dim = action.shape
    uniform = torch.rand((2, batch, length, flow_actions, action_dim), generator=generator) * 2.0 - 1.0
    inflow_actions, outflow_actions = uniform[0], uniform[1]
    with torch.no_grad():
        parents = retrieval(next_obs.unsqueeze(2), inflow_actions)                      # (B, L, K, S)
    in_states = torch.cat([obs.unsqueeze(2), parents], dim=2)                           # (B, L, K+1, S)
    in_actions = torch.cat([action.unsqueeze(2), inflow_actions], dim=2)
    out_actions = torch.cat([next_action.unsqueeze(2), outflow_actions], dim=2)        # (B, L, K+1, A)
    inflow = log_inflow(flow(in_states, in_actions), eps)
    outflow = log_outflow(flow(next_obs.unsqueeze(2), out_actions), log_scaled_reward, terminal, eps)
    return trajectory_loss(inflow, outflow, mask)


def retrieval_loss(retrieval: nn.Module, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    """Mean squared error of the predicted parent G(s_{t+1}, a_t) against s_t (paper eq. for L_phi)."""
    return functional.mse_loss(retrieval(next_obs, action), obs)
