"""exp_dense: R(s') = exp(r / reward_temperature) at every state (r <= 0 for Reacher, so R is in (0, 1])."""
from __future__ import annotations

import torch

from winflow_ros.flownets.losses.additive import AdditiveFlowLoss


class ExpDenseLoss(AdditiveFlowLoss):
    """The paper preset's additive flow reward: the dense reward of every step, exponentiated."""

    def reward(
        self, reward: torch.Tensor, distance: torch.Tensor, terminal: torch.Tensor, temperature: float, minimum: float
    ) -> torch.Tensor:
        return torch.exp(reward / temperature)
