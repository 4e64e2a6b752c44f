"""G's training step: Adam updates of the retrieval network on transition batches of its buffer."""
from __future__ import annotations

from typing import Any

import numpy as np
import torch

from winflow_ros.flownets.adaptation import BatchPlan
from winflow_ros.flownets.buffer import EpisodeReplayBuffer
from winflow_ros.flownets.losses.retrieval import retrieval_loss
from winflow_ros.flownets.networks import RetrievalNetwork, adam, load_adam_state, matmul_precision


class RetrievalUpdate:
    """G, its optimiser and its buffer (F's, when shared: then the reaction's recent window applies to it)."""

    def __init__(self, retrieval: RetrievalNetwork, lr: float, buffer: EpisodeReplayBuffer, shared: bool,
                 replay_rng: np.random.Generator, precision: str) -> None:
        self.retrieval = retrieval
        self.optimizer = adam(retrieval.parameters(), lr)
        self.buffer, self._shared = buffer, shared
        self._replay_rng, self._precision = replay_rng, precision
        self.frozen = False
        self.updates = 0

    @property
    def lr(self) -> float:
        return float(self.optimizer.param_groups[0]["lr"])

    def set_lr(self, lr: float) -> None:
        for group in self.optimizer.param_groups:
            group["lr"] = lr

    def freeze(self) -> None:
        """No gradient and no update of G from here on (cflownets after its pretraining)."""
        self.retrieval.requires_grad_(False)
        self.frozen = True

    def train(self, updates: int, config: Any, plan: BatchPlan | None = None) -> float | None:
        """updates Adam steps of G on transition batches of its buffer (recent share per plan); the mean loss."""
        if updates == 0 or self.buffer.size == 0:
            return None
        size = config.retrieval_batch_size
        # The reaction's window counts the shared buffer's newest transitions; G's own buffer gets none.
        shared = plan is not None and self._shared
        recent, recent_count = (plan.recent_window, round(plan.retrieval_recent_fraction * size)) if shared else (0, 0)
        total = 0.0
        with matmul_precision(self._precision):
            for _ in range(updates):
                obs, action, next_obs = self.buffer.sample_transitions(size, self._replay_rng, recent, recent_count)
                loss = retrieval_loss(
                    self.retrieval, torch.from_numpy(obs), torch.from_numpy(action), torch.from_numpy(next_obs)
                )
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                self.optimizer.step()
                total += float(loss.detach())
        self.updates += updates
        return total / updates

    def state_dict(self) -> dict[str, Any]:
        return {"retrieval": self.retrieval.state_dict(), "retrieval_optimizer": self.optimizer.state_dict(),
                "retrieval_frozen": self.frozen}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.retrieval.load_state_dict(state["retrieval"])
        load_adam_state(self.optimizer, state["retrieval_optimizer"])
        self.frozen = bool(state["retrieval_frozen"])
        self.retrieval.requires_grad_(not self.frozen)
