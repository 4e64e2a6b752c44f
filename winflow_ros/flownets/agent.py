"""WINFlowNetsAgent: acting, storing and per-episode training of WINFlowNets and its variants.

The agent composes its parts: the phase schedule and the variants' table (phases.py), F's and G's
training steps (flow_update.py, retrieval_update.py; F's loss is its flow reward's, losses/), the
fault monitor and its reaction (adaptation.py), acting (acting.py) and checkpoints (checkpoint.py,
its base class).

Randomness comes only from the agent's own generators (seeded from config.seed): one for training
actions and the loss's uniform actions, one for deterministic (evaluation) actions, so evaluating
never shifts the training stream, and one numpy generator for replay sampling.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from winflow_ros.flownets.acting import FlowActor, log_flow_scale, select_action, torch_seed
from winflow_ros.flownets.adaptation import FaultMonitor, detector_settings
from winflow_ros.flownets.buffer import EpisodeReplayBuffer
from winflow_ros.flownets.checkpoint import Checkpointable
from winflow_ros.flownets.config import RUNTIME_FIELDS, WINFlowNetsConfig
from winflow_ros.flownets.flow_update import FlowUpdate
from winflow_ros.flownets.networks import FlowEnsemble, FlowNetwork, RetrievalNetwork, flow_network, resolve_precision
from winflow_ros.flownets.phases import VARIANT_TABLE, PhaseSchedule
from winflow_ros.flownets.retrieval_update import RetrievalUpdate
from winflow_ros.flownets.temperature import BetaTuner
from winflow_common.validation import finite_vector

_ACTOR_STREAM = 1_000
_RESET_STREAM = 2_000


def _scalar(label: str, value: Any) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{label} must be a number, got {value!r}") from None
    if not math.isfinite(number):
        raise ValueError(f"{label} must be finite, got {number}")
    return number


class WINFlowNetsAgent(Checkpointable):
    """WINFlowNets (and the paper's variants) for a continuous action space [-1, 1]^action_dim."""

    def __init__(self, config: WINFlowNetsConfig, state_dim: int, action_dim: int) -> None:
        if not isinstance(config, WINFlowNetsConfig):
            raise ValueError(f"config must be a WINFlowNetsConfig, got {type(config).__name__}")
        for label, value in (("state_dim", state_dim), ("action_dim", action_dim)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{label} must be a positive int, got {value!r}")
        self._config = config
        # The matrix-product precision this process runs ("auto" resolved from the CPU's flags).
        self.precision = resolve_precision(config.matmul_precision)
        self.state_dim = state_dim
        self.action_dim = action_dim
        # spawn(5)'s first four children are spawn(4)'s: the tuner's stream leaves the others as they were.
        init_seed, act_seed, eval_seed, replay_seed, beta_seed = np.random.SeedSequence(config.seed).spawn(5)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(torch_seed(init_seed))
            flow = flow_network(state_dim, action_dim, config.flow_hidden, config.flow_layers, config.flow_heads,
                                config.flow_layer_norm)
            retrieval = RetrievalNetwork(state_dim, action_dim, config.retrieval_hidden, config.retrieval_layers)
        self._act_rng = torch.Generator().manual_seed(torch_seed(act_seed))
        self._eval_rng = torch.Generator().manual_seed(torch_seed(eval_seed))
        self._replay_rng = np.random.default_rng(replay_seed)

        variant = VARIANT_TABLE[config.variant]
        self.flow_buffer = EpisodeReplayBuffer(config.buffer_capacity, state_dim, action_dim)
        """The buffer F trains on (shared with G unless the variant separates them)."""
        self.retrieval_buffer = (
            EpisodeReplayBuffer(config.buffer_capacity, state_dim, action_dim)
            if variant.separate_retrieval_buffer else self.flow_buffer
        )
        """The buffer G trains on: the shared one, the warm-up buffer (v2) or the pretrain data set (cflownets)."""
        self.flow_update = FlowUpdate(flow, config.flow_lr, self.flow_buffer, self._replay_rng, self._act_rng,
                                      self.precision, config.greedy_average_rate)
        self.retrieval_update = RetrievalUpdate(
            retrieval, config.retrieval_lr_start, self.retrieval_buffer,
            self.retrieval_buffer is self.flow_buffer, self._replay_rng, self.precision,
        )
        self.phases = PhaseSchedule(variant, config.warmup_steps)
        if self.phases.phase == "dual":
            self.retrieval_update.set_lr(config.retrieval_lr)
        self._training = True
        self._episode_ended = False  # an episode_end transition arrived; end_episode() is due
        self.env_steps = 0
        self.episodes = 0
        self.pretrain_env_steps = 0
        self._actors_made = 0
        # Fault detection on G's error and the reaction to it (adaptation.py).
        self.monitor = FaultMonitor(detector_settings(config))
        self.last_detection: dict[str, Any] | None = None  # what the last end_episode() detected, if anything
        # flow_beta tuned to a target entropy of the sampler (temperature.py), or None: flow_beta as configured.
        self.beta_tuner = BetaTuner(config.flow_beta, beta_seed) if config.flow_beta_tuning else None

    # ----------------------------------------------------------------- state
    @property
    def config(self) -> WINFlowNetsConfig:
        return self._config

    @config.setter
    def config(self, config: WINFlowNetsConfig) -> None:
        """A new config for a running agent: only RUNTIME_FIELDS may differ (they are read at every use)."""
        if not isinstance(config, WINFlowNetsConfig):
            raise ValueError(f"config must be a WINFlowNetsConfig, got {type(config).__name__}")
        old, new = self._config.to_dict(), config.to_dict()
        fixed = sorted(name for name in old if old[name] != new[name] and name not in RUNTIME_FIELDS)
        if fixed:
            raise ValueError(f"{', '.join(fixed)} cannot change on a built agent (only {', '.join(sorted(RUNTIME_FIELDS))})")
        self._config = config

    @property
    def flow_beta(self) -> float:
        """The inverse temperature F trains and samples at: the tuned one, or config.flow_beta."""
        return self.config.flow_beta if self.beta_tuner is None else self.beta_tuner.beta

    @property
    def flow(self) -> FlowNetwork | FlowEnsemble:
        return self.flow_update.flow

    @property
    def greedy_flow(self) -> FlowNetwork | FlowEnsemble:
        """The network greedy (deterministic) actions take: the average of F's weights with
        greedy_average_rate, else F itself."""
        average = self.flow_update.average_flow
        return self.flow if average is None else average

    @property
    def retrieval(self) -> RetrievalNetwork:
        return self.retrieval_update.retrieval

    @property
    def phase(self) -> str:
        """"pretrain" (cflownets only), "warmup" or "dual"."""
        return self.phases.phase

    @property
    def acts_uniformly(self) -> bool:
        """True while training actions are uniform (warm-up and pretrain)."""
        return self.phases.acts_uniformly

    @property
    def training(self) -> bool:
        return self._training

    @property
    def retrieval_frozen(self) -> bool:
        return self.retrieval_update.frozen

    @property
    def retrieval_lr(self) -> float:
        return self.retrieval_update.lr

    @property
    def flow_updates(self) -> int:
        return self.flow_update.updates

    @property
    def retrieval_updates(self) -> int:
        return self.retrieval_update.updates

    @property
    def buffer_size(self) -> int:
        """Transitions stored, over all of the agent's buffers."""
        if self.retrieval_buffer is self.flow_buffer:
            return self.flow_buffer.size
        return self.flow_buffer.size + self.retrieval_buffer.size

    @property
    def detections(self) -> list[dict[str, Any]]:
        """Every change of the arm detected so far (adaptation.FaultMonitor records), oldest first."""
        return self.monitor.detections

    def set_training(self, training: bool) -> None:
        """training=False: act only; observe() stores nothing and end_episode() updates nothing.

        An episode in progress is dropped from the episode index (its transitions were real, but its
        end was not seen, so it is no trajectory for the flow loss).
        """
        if not isinstance(training, bool):
            raise ValueError(f"training must be a bool, got {training!r}")
        if not training:
            self._collecting_buffer().discard_open_episode()
            self._episode_ended = False
        self._training = training

    # ----------------------------------------------------------------- acting
    def act(self, obs: Any, deterministic: bool = False) -> np.ndarray:
        """float32 action in [-1, 1]^A: uniform in warm-up/pretrain unless deterministic, else drawn from
        F, or deterministic: the argmax of greedy_flow."""
        state = finite_vector("obs", obs, self.state_dim, np.float32)
        generator, flow = (self._eval_rng, self.greedy_flow) if deterministic else (self._act_rng, self.flow)
        return select_action(
            flow, state, self.action_dim, self.config.candidate_actions, self.sampling_scale,
            self.acts_uniformly, deterministic, generator, self.precision, self.config.greedy_refine_actions,
        )

    @property
    def sampling_scale(self) -> float:
        """The log-flow scale of training actions (log_flow_scale, widened while reacting to a fault)."""
        scale = log_flow_scale(self.config) if self.beta_tuner is None else self.beta_tuner.beta
        return self.monitor.sampling_scale(self.config, scale, self.env_steps)

    def make_actor(self) -> FlowActor:
        """An independent actor (own copy of F, own seeded generator); refresh it with actor.sync_from(agent)."""
        self._actors_made += 1
        return FlowActor(self, np.random.SeedSequence(self.config.seed, spawn_key=(_ACTOR_STREAM, self._actors_made)))

    # ----------------------------------------------------------------- experience
    def _collecting_buffer(self) -> EpisodeReplayBuffer:
        """Where this phase's transitions go."""
        return self.retrieval_buffer if self.phases.collects_for_retrieval else self.flow_buffer

    def observe(
        self, obs: Any, action: Any, reward: float, next_obs: Any, episode_end: bool, distance: float
    ) -> None:
        """Store one transition (reward: dense Reacher reward; distance: |fingertip - target| after the step).

        Bad input raises ValueError and stores nothing. After episode_end=True, call end_episode().
        """
        if not self._training:
            return
        checked_obs = finite_vector("obs", obs, self.state_dim, np.float32)
        checked_action = finite_vector("action", action, self.action_dim, np.float32)
        if np.any(np.abs(checked_action) > 1.0 + 1e-6):
            raise ValueError(f"action must lie in [-1, 1], got {checked_action.tolist()}")
        checked_next = finite_vector("next_obs", next_obs, self.state_dim, np.float32)
        checked_reward = _scalar("reward", reward)
        checked_distance = _scalar("distance", distance)
        if checked_distance < 0:
            raise ValueError(f"distance must be >= 0, got {checked_distance}")
        if not isinstance(episode_end, (bool, np.bool_)):
            raise ValueError(f"episode_end must be a bool, got {episode_end!r}")
        if self._episode_ended:
            raise RuntimeError("an episode ended: call end_episode() before observing the next episode")
        self._collecting_buffer().add(
            checked_obs, checked_action, checked_reward, checked_next, checked_distance, bool(episode_end)
        )
        if self.phases.phase == "pretrain":
            self.pretrain_env_steps += 1
        else:
            self.env_steps += 1
        self._episode_ended = bool(episode_end)

    def end_episode(self) -> dict[str, float | None]:
        """Close the episode and run this phase's updates.

        Returns {"flow_loss", "retrieval_loss", "retrieval_lr"}: mean losses of this episode's updates,
        None for a network that did not train; retrieval_lr is the learning rate G trained with in this
        episode (its current one when it did not train). With flow_beta_tuning a dual-phase episode
        also gives "flow_beta" (the one F trained with) and "sampler_entropy" (its entropy on the
        episode's states, before the tuner's step).
        """
        losses: dict[str, float | None] = {"flow_loss": None, "retrieval_loss": None}
        self._episode_ended = False
        self.last_detection = None
        episode_length = self._collecting_buffer().close_episode() if self._training else 0
        if episode_length == 0:
            return {**losses, "retrieval_lr": self.retrieval_lr}
        config = self.config
        if self.phases.phase != "pretrain":
            self.episodes += 1
        phase_updates = self.phases.end_episode(
            config, self.env_steps, self.pretrain_env_steps, episode_length, self.retrieval_update)
        if phase_updates is not None:
            return {**losses, **phase_updates}
        self.last_detection = self.monitor.test_episode(
            self.retrieval, self.flow_buffer, episode_length, self.env_steps, config, self.precision)
        if self.last_detection is not None and self.last_detection["reacted"]:
            self.flow_update.restart_average()
            if self.last_detection["flow_reset"] != "none":
                seed = np.random.SeedSequence(config.seed, spawn_key=(_RESET_STREAM, len(self.detections)))
                self.flow_update.reset(self.last_detection["flow_reset"], torch_seed(seed))
        plan = self.monitor.plan(config, self.env_steps, self.flow_buffer.size)
        if (discount := self.monitor.discount(config)) != config.discount:
            config = config.replace(discount=discount)
        tuned: dict[str, float] = {}
        if self.beta_tuner is not None:
            obs, _, _ = self.flow_buffer.last_transitions(episode_length)
            tuned["flow_beta"] = self.beta_tuner.beta
            tuned["sampler_entropy"] = self.beta_tuner.update(self.flow, obs, self.action_dim, config, self.precision)
            config = config.replace(flow_beta=tuned["flow_beta"])
        losses["flow_loss"] = self.flow_update.train(plan.flow_updates, config, plan, self.retrieval)
        if not self.retrieval_update.frozen:
            losses["retrieval_loss"] = self.retrieval_update.train(plan.retrieval_updates, config, plan)
        return {**losses, "retrieval_lr": self.retrieval_lr, **tuned}
