"""sparse_terminal (CFlowNets' Reacher): R(s') = max(1 - distance, sparse_reward_min) at the episode's last state, 0 elsewhere."""
from __future__ import annotations

import torch

from winflow_ros.flownets.losses.additive import AdditiveFlowLoss


class SparseTerminalLoss(AdditiveFlowLoss):
    """CFlowNets' flow reward: only the final distance counts."""

    def reward(
        self, reward: torch.Tensor, distance: torch.Tensor, terminal: torch.Tensor, temperature: float, minimum: float
    ) -> torch.Tensor:
        return torch.where(terminal, torch.clamp(1.0 - distance, min=minimum), torch.zeros((), dtype=distance.dtype))
