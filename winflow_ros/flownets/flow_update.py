"""F's training step: Adam updates of the flow network on batches of its buffer, with its flow reward's loss."""
from __future__ import annotations

import copy
from typing import Any

import numpy as np
import torch

from winflow_ros.flownets.adaptation import BatchPlan
from winflow_ros.flownets.buffer import EpisodeReplayBuffer
from winflow_ros.flownets.losses import FLOW_LOSSES
from winflow_ros.flownets.losses.batch import FlowBatch
from winflow_ros.flownets.networks import FlowEnsemble, FlowNetwork, RetrievalNetwork, matmul_precision


class FlowUpdate:
    """F, its Polyak copy (exp_return's outflow side, never trained by gradient) and F's optimiser."""

    def __init__(self, flow: FlowNetwork | FlowEnsemble, lr: float, buffer: EpisodeReplayBuffer,
                 replay_rng: np.random.Generator, loss_rng: torch.Generator, precision: str) -> None:
        self.flow = flow
        self.target_flow = copy.deepcopy(flow).requires_grad_(False)
        self.optimizer = torch.optim.Adam(flow.parameters(), lr=lr)
        self.buffer = buffer
        self._replay_rng, self._loss_rng, self._precision = replay_rng, loss_rng, precision
        self.updates = 0

    def _sample(self, config: Any, plan: BatchPlan, outflow_steps: int) -> FlowBatch:
        if config.flow_batch == "episodes":
            batch = self.buffer.sample_episodes(config.flow_batch_episodes, self._replay_rng)
        else:
            recent_count = round(plan.recent_fraction * config.flow_batch_size) if plan.recent_window else 0
            batch = self.buffer.sample_steps(
                config.flow_batch_size, self._replay_rng, plan.recent_window, recent_count, outflow_steps,
            )
        return FlowBatch.from_numpy(batch)

    def train(self, updates: int, config: Any, plan: BatchPlan, retrieval: RetrievalNetwork) -> float | None:
        """updates Adam steps of F on batches of its buffer (then a Polyak step of its copy); the mean loss."""
        if updates == 0 or self.buffer.episodes == 0:
            return None
        flow_loss = FLOW_LOSSES[config.flow_reward]
        polyak, rate = flow_loss.soft, plan.target_update_rate
        outflow_steps = flow_loss.outflow_steps(config)
        drop_stale_observed = bool(plan.recent_window and plan.replace_stale_edges)
        total = 0.0
        with matmul_precision(self._precision):
            for _ in range(updates):
                loss = flow_loss.loss(self.flow, self.target_flow, retrieval, self._sample(config, plan, outflow_steps),
                                      config, drop_stale_observed, self._loss_rng)
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                self.optimizer.step()
                if polyak:
                    with torch.no_grad():
                        for target, online in zip(self.target_flow.parameters(), self.flow.parameters()):
                            target.lerp_(online, rate)
                total += float(loss.detach())
        self.updates += updates
        return total / updates

    def state_dict(self) -> dict[str, Any]:
        return {"flow": self.flow.state_dict(), "target_flow": self.target_flow.state_dict(),
                "flow_optimizer": self.optimizer.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.flow.load_state_dict(state["flow"])
        self.target_flow.load_state_dict(state["target_flow"])
        self.optimizer.load_state_dict(state["flow_optimizer"])
