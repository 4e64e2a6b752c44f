"""F's training step: Adam updates of the flow network on batches of its buffer, with its flow reward's loss."""
from __future__ import annotations

import copy
import dataclasses
from typing import Any

import numpy as np
import torch

from winflow_ros.flownets.adaptation import BatchPlan
from winflow_ros.flownets.neighbours import StoredInputs
from winflow_ros.flownets.buffer import EpisodeReplayBuffer
from winflow_ros.flownets.losses import FLOW_LOSSES
from winflow_ros.flownets.losses.batch import FlowBatch
from winflow_ros.flownets.networks import (
    FlowEnsemble, FlowNetwork, RetrievalNetwork, adam, load_adam_state, matmul_precision,
)

COVERING_STATES = 2048  # child states since the change, evenly spaced, that stand for the data G has there


def emphasised_window(filled: int, eta: float, smallest: int, update: int, updates: int) -> int:
    """ERE's window (Wang and Ross 2019): update k of K after an episode draws from the newest
    max(N eta^(1000 (k + 1) / K), c_min) of N transitions, so the later updates of an episode
    emphasise recent data while every update still sees at least the newest c_min."""
    return min(filled, max(round(filled * eta ** (1000.0 * (update + 1) / updates)), smallest))


@torch.no_grad()
def _move_towards(copy_of_flow: torch.nn.Module, flow: torch.nn.Module, weight: float) -> None:
    """Every weight of a copy of F moves by `weight` towards F's (the Polyak copy, the greedy average), in one
    multi-tensor call (as torch.optim.swa_utils averages)."""
    torch._foreach_lerp_(list(copy_of_flow.parameters()), list(flow.parameters()), weight)


def _uncovered_stale(batch: FlowBatch, covering: StoredInputs) -> FlowBatch:
    """The batch with `stale` kept only at steps whose child state lies away from the covering states."""
    states = batch.next_obs.reshape(-1, batch.next_obs.shape[-1]).numpy()
    near = torch.from_numpy(covering.covers(states)).reshape(batch.stale.shape)
    return dataclasses.replace(batch, stale=batch.stale & ~near)


def _norm(group: list[torch.nn.Parameter]) -> float:
    return float(torch.sqrt(sum((parameter.detach() ** 2).sum() for parameter in group)))


def reinitialise(modules: list[torch.nn.Module], optimizers: list[torch.optim.Optimizer], seed: int) -> None:
    """Re-initialise modules as at construction from `seed` (the global RNG left as it was) and drop the
    optimizers' moments of their weights, so the new weights start Adam afresh. Shared by F's reset and
    the benchmark's replay of it on SAC."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        for module in modules:
            module.reset_parameters()
    renewed = {id(parameter) for module in modules for parameter in module.parameters()}
    for optimizer in optimizers:
        for parameter in [parameter for parameter in optimizer.state if id(parameter) in renewed]:
            del optimizer.state[parameter]


class FlowUpdate:
    """F, its Polyak copy (exp_return's outflow side, never trained by gradient), F's optimiser and,
    with an average rate, the average of F's weights that greedy actions take."""

    def __init__(self, flow: FlowNetwork | FlowEnsemble, lr: float, buffer: EpisodeReplayBuffer,
                 replay_rng: np.random.Generator, loss_rng: torch.Generator, precision: str,
                 average_rate: float = 0.0) -> None:
        self.flow = flow
        self.target_flow = copy.deepcopy(flow).requires_grad_(False)
        self.average_rate = average_rate
        self.average_flow = copy.deepcopy(flow).requires_grad_(False) if average_rate > 0.0 else None
        self.averaged_updates = 0  # F updates in the average since it (re)started
        self.optimizer = adam(flow.parameters(), lr)
        self.buffer = buffer
        self._replay_rng, self._loss_rng, self._precision = replay_rng, loss_rng, precision
        self.updates = 0
        # flow_weight_projection: each scale-free group's norm at initialisation (F is built from the seed,
        # so an agent restored from a checkpoint gets the same norms).
        self._projection = [(group, _norm(group)) for module in flow.modules() if isinstance(module, FlowNetwork)
                            for group in module.scale_free_groups()]

    def _sample(self, config: Any, plan: BatchPlan, outflow_steps: int, update: int, updates: int) -> FlowBatch:
        if config.flow_batch == "episodes":
            batch = self.buffer.sample_episodes(config.flow_batch_episodes, self._replay_rng)
        elif plan.recent_window and (plan.recent_fraction or plan.stale_inflow != "both"):
            recent_count = round(plan.recent_fraction * config.flow_batch_size)
            batch = self.buffer.sample_steps(
                config.flow_batch_size, self._replay_rng, plan.recent_window, recent_count, outflow_steps,
            )
        elif config.flow_recency < 1.0:
            window = emphasised_window(self.buffer.size, config.flow_recency, config.flow_recency_min, update, updates)
            batch = self.buffer.sample_steps(
                config.flow_batch_size, self._replay_rng, window, config.flow_batch_size, outflow_steps,
            )
        else:
            batch = self.buffer.sample_steps(config.flow_batch_size, self._replay_rng, nstep=outflow_steps)
        return FlowBatch.from_numpy(batch)

    def train(self, updates: int, config: Any, plan: BatchPlan, retrieval: RetrievalNetwork) -> float | None:
        """updates Adam steps of F on batches of its buffer (then a Polyak step of its copy); the mean loss."""
        if updates == 0 or self.buffer.episodes == 0:
            return None
        flow_loss = FLOW_LOSSES[config.flow_reward]
        polyak, rate = flow_loss.soft, plan.target_update_rate
        outflow_steps = flow_loss.outflow_steps(config)
        stale_inflow = plan.stale_inflow if plan.recent_window else "both"
        # familiar: a stale step keeps G's parents where G's data since the change lies near its child state
        # (the arm's states that still occur), and has its observed edge only elsewhere.
        covering = (StoredInputs(self.buffer.newest_spread(plan.recent_window, COVERING_STATES)[2])
                    if stale_inflow == "familiar" else None)
        total = 0.0
        with matmul_precision(self._precision):
            for update in range(updates):
                batch = self._sample(config, plan, outflow_steps, update, updates)
                if covering is not None:
                    batch = _uncovered_stale(batch, covering)
                loss = flow_loss.loss(self.flow, self.target_flow, retrieval, batch,
                                      config, "observed" if covering is not None else stale_inflow, self._loss_rng)
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                self.optimizer.step()
                if config.flow_weight_projection:
                    self._project()
                if polyak:
                    _move_towards(self.target_flow, self.flow, rate)
                if self.average_flow is not None:
                    self._average()
                total += float(loss.detach())
        self.updates += updates
        return total / updates

    def _average(self) -> None:
        """One step of the average: weight max(rate, 1/n) on F after its n-th update since the start, so
        the average is the plain mean of F's iterates until 1/rate updates, then an exponential one
        (Polyak-Ruppert averaging): greedy actions do not follow F's fluctuations between updates."""
        self.averaged_updates += 1
        _move_towards(self.average_flow, self.flow, max(self.average_rate, 1.0 / self.averaged_updates))

    def reset(self, layers: str, seed: int) -> None:
        """Re-initialise F's output layer ("last") or every layer ("all") as at construction, from `seed`;
        F's copies restart from the reset F and Adam forgets its moments for the new weights. A reset
        against what F fitted to the arm as it was (primacy bias: Nikishin et al. 2022); the buffer and
        G are kept, so F re-learns from what still holds."""
        if layers == "last":
            modules = [module.body[-1] for module in self.flow.modules() if isinstance(module, FlowNetwork)]
        else:
            modules = [module for module in self.flow.modules() if isinstance(module, (torch.nn.Linear, torch.nn.LayerNorm))]
        reinitialise(modules, [self.optimizer], seed)
        for copy_of_flow in (self.target_flow, self.average_flow):
            if copy_of_flow is not None:
                copy_of_flow.load_state_dict(self.flow.state_dict())
        self.restart_average()

    def restart_average(self) -> None:
        """The next update starts the average afresh from F (after a change of the arm, F's older
        iterates describe the arm as it was)."""
        self.averaged_updates = 0

    @torch.no_grad()
    def _project(self) -> None:
        """Scale each group back to its initial norm: F computes the same function (its LayerNorm cancels
        the scale), and the step an Adam update makes relative to the weights stays what it was at the
        start, where growing weights would shrink it (Lyle et al. 2024, normalise-and-project)."""
        for group, norm in self._projection:
            factor = norm / _norm(group)
            for parameter in group:
                parameter.mul_(factor)

    def state_dict(self) -> dict[str, Any]:
        return {"flow": self.flow.state_dict(), "target_flow": self.target_flow.state_dict(),
                "flow_optimizer": self.optimizer.state_dict(),
                "average_flow": None if self.average_flow is None else self.average_flow.state_dict(),
                "averaged_updates": self.averaged_updates}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.flow.load_state_dict(state["flow"])
        self.target_flow.load_state_dict(state["target_flow"])
        load_adam_state(self.optimizer, state["flow_optimizer"])
        if self.average_flow is not None:  # a config with an average was saved by code that writes it
            self.average_flow.load_state_dict(state["average_flow"])
            self.averaged_updates = int(state["averaged_updates"])
