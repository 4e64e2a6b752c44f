"""The continuous flow-matching loss of additive flow rewards (paper eq. F_loss, in log space; CFlowNets' loss).

For every state s' = s_{t+1} of a sampled trajectory:
  inflow  = log(eps + exp F(s_t, a_t) + sum_k exp F(G(s', u_k), u_k))
  outflow = log(eps + lambda R(s') + exp F(s', a_{t+1}) + sum_k exp F(s', u'_k))   (s' not terminal)
  outflow = log(eps + lambda R(s'))                                                 (s' terminal)
with u_k, u'_k uniform in [-1, 1]^A. The observed edges (s_t, a_t) and (s', a_{t+1}) join the K
sampled ones as in CFlowNets' code, so both sums have K + 1 edges. The start state s_0 is never an
s', so it has no flow-matching term (CFlowNets likewise). The loss is the sum over a trajectory's
states of (inflow - outflow)^2, averaged over the trajectories. Every sum is a logsumexp, so
log-flows of any size stay finite. An additive flow reward (exp_dense.py, sparse_terminal.py) only
says what R(s') is.
"""
from __future__ import annotations

import math
from typing import Any

import torch

from winflow_ros.flownets.losses.batch import FlowBatch, FlowLoss, trajectory_loss
from winflow_ros.flownets.networks import FlowNetwork, RetrievalNetwork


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


class AdditiveFlowLoss(FlowLoss):
    """flow_matching_loss with lambda R(s') of a per-state flow reward R (the subclass's)."""

    def reward(
        self, reward: torch.Tensor, distance: torch.Tensor, terminal: torch.Tensor, temperature: float, minimum: float
    ) -> torch.Tensor:
        """R(s') >= 0 from the dense reward of the step into s', its distance and whether it ends the episode."""
        raise NotImplementedError

    def loss(
        self, flow: FlowNetwork, target_flow: FlowNetwork, retrieval: RetrievalNetwork, batch: FlowBatch,
        config: Any, stale_inflow: str, generator: torch.Generator,
    ) -> torch.Tensor:
        reward = self.reward(batch.reward, batch.distance, batch.terminal, config.reward_temperature,
                             config.sparse_reward_min)
        log_lambda = math.log(config.flow_reward_scale * (config.flow_actions + 1))
        return flow_matching_loss(
            flow, retrieval, batch, torch.log(reward) + log_lambda, config.flow_actions, config.flow_eps, generator,
        )
