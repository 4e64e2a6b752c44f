"""What every flow reward's loss reads and returns: the batch, the per-trajectory sum, and the loss class's interface.

Each flow reward is one loss class (torchgfn's split: one objective, one loss class) in a module of
its own beside this one; losses/__init__.py lists them by the `flow_reward` name the config takes.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import torch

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


def trajectory_loss(inflow: torch.Tensor, outflow: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Sum over each trajectory's real steps of (inflow - outflow)^2, averaged over trajectories (B, L)."""
    return masked_trajectory_mean((inflow - outflow) ** 2, mask)


def masked_trajectory_mean(step_losses: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Per-step losses (B, L) summed over each row's real steps (mask), averaged over rows."""
    return torch.where(mask, step_losses, torch.zeros((), dtype=step_losses.dtype)).sum(dim=1).mean()


class FlowLoss:
    """F's loss for one flow reward; the agent reads nothing else of the flow reward's name.

    Stateless: `flow_reward` may change on a running agent (a runtime field), so the agent looks the
    loss up at every update.
    """

    soft: ClassVar[bool] = False  # F's output in reward units: Polyak target copy, ensembles and n-step outflows

    def log_flow_scale(self, config: Any) -> float:
        """log F = scale x F's output (1: F outputs log-flows)."""
        return 1.0

    def outflow_steps(self, config: Any) -> int:
        """Stored steps of the outflow of a transition batch (1: the next state's own)."""
        return 1

    def loss(
        self, flow: FlowNetwork, target_flow: FlowNetwork, retrieval: RetrievalNetwork, batch: FlowBatch,
        config: Any, stale_inflow: str, generator: torch.Generator,
    ) -> torch.Tensor:
        """The loss of one batch; gradients reach F only (stale_inflow: the parent edges of the batch's stale
        steps, config.STALE_INFLOWS; the reaction's adapt_stale_inflow)."""
        raise NotImplementedError
