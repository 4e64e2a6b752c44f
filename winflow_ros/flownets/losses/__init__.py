"""The flow rewards, one loss class each (a module per flow reward), by the `flow_reward` name the config takes.

Adding a flow reward: a module here with its FlowLoss subclass (an additive one subclasses
additive.AdditiveFlowLoss and says only what R(s') is) and its row in FLOW_LOSSES.
"""
from __future__ import annotations

import torch

from winflow_ros.flownets.losses.additive import AdditiveFlowLoss
from winflow_ros.flownets.losses.batch import FlowLoss
from winflow_ros.flownets.losses.exp_dense import ExpDenseLoss
from winflow_ros.flownets.losses.exp_return import ExpReturnLoss
from winflow_ros.flownets.losses.sparse_terminal import SparseTerminalLoss

FLOW_LOSSES: dict[str, FlowLoss] = {
    "exp_return": ExpReturnLoss(),
    "sparse_terminal": SparseTerminalLoss(),
    "exp_dense": ExpDenseLoss(),
}
FLOW_REWARDS = tuple(FLOW_LOSSES)
ADDITIVE_FLOW_REWARDS = tuple(name for name, loss in FLOW_LOSSES.items() if isinstance(loss, AdditiveFlowLoss))


def flow_reward(
    kind: str, reward: torch.Tensor, distance: torch.Tensor, terminal: torch.Tensor, temperature: float, minimum: float
) -> torch.Tensor:
    """The positive flow reward R(s') of an additive flow reward `kind` from the dense reward r of the step into s'."""
    loss = FLOW_LOSSES.get(kind)
    if not isinstance(loss, AdditiveFlowLoss):
        raise ValueError(f"flow_reward must be one of {', '.join(repr(name) for name in ADDITIVE_FLOW_REWARDS)}, got {kind!r}")
    return loss.reward(reward, distance, terminal, temperature, minimum)
