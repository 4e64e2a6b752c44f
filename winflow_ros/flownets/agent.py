"""WINFlowNetsAgent: acting, storing, per-episode training and checkpoints of WINFlowNets and its variants.

Phases (docs/architecture.md, "Learning core API"):
- winflownets: "warmup" for warmup_steps env steps (uniform actions; G trains after each episode, its
  learning rate ramped linearly from retrieval_lr_start to retrieval_lr), then "dual" (F samples
  actions; F and G train after each episode from the one shared buffer).
- cflownets: "pretrain" collects pretrain_steps uniform transitions into G's own data set (not counted
  in env_steps), trains G for pretrain_updates updates and freezes it; then "dual" with F training only.
- winflownets_v1: "dual" from the first step.
- winflownets_v2: as winflownets, but G trains only on the warm-up buffer and F only on the
  dual-phase buffer.
F's loss is the flow_reward's (losses.py): exp_return matches flows against a Polyak copy of F
(target_flow) on transition or episode batches; the additive rewards use CFlowNets' loss.
A phase changes only at an episode end (the first one at or past the step budget), so an episode is
never split between two behaviours.

Randomness comes only from the agent's own generators (seeded from config.seed): one for training
actions and the loss's uniform actions, one for deterministic (evaluation) actions, so evaluating
never shifts the training stream, and one numpy generator for replay sampling.
"""
from __future__ import annotations

import copy
import dataclasses
import math
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch

from winflow_ros.flownets import checkpoint
from winflow_ros.flownets.adaptation import BatchPlan, FaultMonitor, detector_settings
from winflow_ros.flownets.buffer import EpisodeReplayBuffer
from winflow_ros.flownets.config import RUNTIME_FIELDS, VARIANT_TABLE, WINFlowNetsConfig
from winflow_ros.flownets.losses import (
    FlowBatch, SoftFlowSettings, flow_matching_loss, flow_reward, retrieval_loss, soft_flow_matching_loss,
)
from winflow_ros.flownets.networks import FlowEnsemble, FlowNetwork, RetrievalNetwork, flow_network, matmul_precision, resolve_precision
from winflow_common.validation import finite_vector

PHASES = ("pretrain", "warmup", "dual")
_ACTOR_STREAM = 1_000


def _torch_seed(sequence: np.random.SeedSequence) -> int:
    return int(sequence.generate_state(1, np.uint64)[0] >> np.uint64(1))


def _scalar(label: str, value: Any) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{label} must be a number, got {value!r}") from None
    if not math.isfinite(number):
        raise ValueError(f"{label} must be finite, got {number}")
    return number


def log_flow_scale(config: WINFlowNetsConfig) -> float:
    """log F = scale x F's output: flow_beta for exp_return (outputs in reward units), else 1 (log-flows)."""
    return config.flow_beta if config.flow_reward == "exp_return" else 1.0


def select_action(
    flow: FlowNetwork | FlowEnsemble,
    obs: np.ndarray,
    action_dim: int,
    candidates: int,
    scale: float,
    uniform: bool,
    deterministic: bool,
    generator: torch.Generator,
    precision: str,
) -> np.ndarray:
    """One action in [-1, 1]^A for state obs (F's products at `precision`, networks.matmul_precision).

    uniform (warm-up, pretrain, unless deterministic): a uniform action, which is what picking one of
    M uniform candidates uniformly gives. Otherwise M uniform candidates a_i, then the argmax of
    F(s, a_i) (deterministic) or a draw with P(a_i) proportional to the flow F(s, a_i), i.e.
    softmax_i of the log-flows scale x F's output.
    """
    if uniform and not deterministic:
        return (torch.rand(action_dim, generator=generator) * 2.0 - 1.0).numpy()
    with torch.inference_mode(), matmul_precision(precision):
        candidate_actions = torch.rand((candidates, action_dim), generator=generator) * 2.0 - 1.0
        log_flows = flow(torch.from_numpy(obs).unsqueeze(0), candidate_actions)
        if deterministic:
            index = int(torch.argmax(log_flows))
        else:
            index = int(torch.multinomial(torch.softmax(scale * log_flows, dim=0), 1, generator=generator))
        return candidate_actions[index].numpy().copy()


class FlowActor:
    """A copy of the agent's flow network with its own generator, for acting while another thread trains.

    act() only reads the network it holds; sync_from() builds a fresh copy and swaps it in with one
    reference assignment, so acting never sees a half-copied network. Call sync_from from the thread
    that trains (between updates), act from the acting thread.
    """

    def __init__(self, agent: WINFlowNetsAgent, seed: np.random.SeedSequence) -> None:
        self._generator = torch.Generator().manual_seed(_torch_seed(seed))
        self._action_dim = agent.action_dim
        self._candidates = agent.config.candidate_actions
        self.sync_from(agent)

    def sync_from(self, agent: WINFlowNetsAgent) -> None:
        """Take the agent's current flow network and phase."""
        flow = copy.deepcopy(agent.flow)
        flow.requires_grad_(False)
        self._flow, self._uniform, self._scale = flow, agent.acts_uniformly, agent.sampling_scale
        self._precision = agent.precision

    def act(self, obs: Any, deterministic: bool = False) -> np.ndarray:
        """As WINFlowNetsAgent.act, with the network of the last sync_from."""
        flow, uniform, scale = self._flow, self._uniform, self._scale
        state = finite_vector("obs", obs, flow.state_dim, np.float32)
        return select_action(
            flow, state, self._action_dim, self._candidates, scale, uniform, deterministic, self._generator,
            self._precision,
        )


class WINFlowNetsAgent:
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
        init_seed, act_seed, eval_seed, replay_seed = np.random.SeedSequence(config.seed).spawn(4)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(_torch_seed(init_seed))
            self.flow = flow_network(state_dim, action_dim, config.flow_hidden, config.flow_layers, config.flow_heads,
                                     config.flow_layer_norm)
            self.retrieval = RetrievalNetwork(state_dim, action_dim, config.retrieval_hidden, config.retrieval_layers)
        # exp_return's outflow side: a Polyak-averaged copy of F, never trained by gradient.
        self.target_flow = copy.deepcopy(self.flow).requires_grad_(False)
        self.flow_optimizer = torch.optim.Adam(self.flow.parameters(), lr=config.flow_lr)
        self.retrieval_optimizer = torch.optim.Adam(self.retrieval.parameters(), lr=config.retrieval_lr_start)
        self._act_rng = torch.Generator().manual_seed(_torch_seed(act_seed))
        self._eval_rng = torch.Generator().manual_seed(_torch_seed(eval_seed))
        self._replay_rng = np.random.default_rng(replay_seed)

        self._flow_buffer = EpisodeReplayBuffer(config.buffer_capacity, state_dim, action_dim)
        self._variant = VARIANT_TABLE[config.variant]
        self._retrieval_buffer = (
            EpisodeReplayBuffer(config.buffer_capacity, state_dim, action_dim)
            if self._variant.separate_retrieval_buffer else self._flow_buffer
        )
        self._phase = self._variant.first_phase
        if self._phase == "warmup" and config.warmup_steps == 0:
            self._phase = "dual"
        if self._phase == "dual":
            self._set_retrieval_lr(config.retrieval_lr)
        self._retrieval_frozen = False
        self._training = True
        self._episode_ended = False  # an episode_end transition arrived; end_episode() is due
        self.env_steps = 0
        self.episodes = 0
        self.pretrain_env_steps = 0
        self.flow_updates = 0
        self.retrieval_updates = 0
        self._actors_made = 0
        # Fault detection on G's error and the reaction's batch plan (adaptation.py).
        self.monitor = FaultMonitor(detector_settings(config))
        self.last_detection: dict[str, Any] | None = None  # what the last end_episode() detected, if anything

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
    def phase(self) -> str:
        """"pretrain" (cflownets only), "warmup" or "dual"."""
        return self._phase

    @property
    def acts_uniformly(self) -> bool:
        """True while training actions are uniform (warm-up and pretrain)."""
        return self._phase != "dual"

    @property
    def training(self) -> bool:
        return self._training

    @property
    def retrieval_frozen(self) -> bool:
        return self._retrieval_frozen

    @property
    def retrieval_lr(self) -> float:
        return float(self.retrieval_optimizer.param_groups[0]["lr"])

    @property
    def buffer_size(self) -> int:
        """Transitions stored, over all of the agent's buffers."""
        if self._retrieval_buffer is self._flow_buffer:
            return self._flow_buffer.size
        return self._flow_buffer.size + self._retrieval_buffer.size

    @property
    def flow_buffer(self) -> EpisodeReplayBuffer:
        """The buffer F trains on (shared with G unless the variant separates them)."""
        return self._flow_buffer

    @property
    def retrieval_buffer(self) -> EpisodeReplayBuffer:
        """The buffer G trains on: the shared one, the warm-up buffer (v2) or the pretrain data set (cflownets)."""
        return self._retrieval_buffer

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
        """float32 action in [-1, 1]^A: uniform in warm-up/pretrain unless deterministic, else from F."""
        state = finite_vector("obs", obs, self.state_dim, np.float32)
        generator = self._eval_rng if deterministic else self._act_rng
        config = self.config
        return select_action(
            self.flow, state, self.action_dim, config.candidate_actions, self.sampling_scale,
            self.acts_uniformly, deterministic, generator, self.precision,
        )

    @property
    def sampling_scale(self) -> float:
        """The log-flow scale of training actions: log_flow_scale, divided by adapt_sampling_temperature
        while the agent reacts to a detected change (wider sampling while F's values are stale)."""
        config = self.config
        scale = log_flow_scale(config)
        if config.reaction and self.monitor.reacting(self.env_steps):
            return scale / config.adapt_sampling_temperature
        return scale

    def make_actor(self) -> FlowActor:
        """An independent actor (own copy of F, own seeded generator); refresh it with actor.sync_from(agent)."""
        self._actors_made += 1
        return FlowActor(self, np.random.SeedSequence(self.config.seed, spawn_key=(_ACTOR_STREAM, self._actors_made)))

    # ----------------------------------------------------------------- experience
    def _collecting_buffer(self) -> EpisodeReplayBuffer:
        """Where this phase's transitions go."""
        if self._phase == "pretrain" or (self._phase == "warmup" and self._variant.warmup_feeds_retrieval_only):
            return self._retrieval_buffer
        return self._flow_buffer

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
        if self._phase == "pretrain":
            self.pretrain_env_steps += 1
        else:
            self.env_steps += 1
        self._episode_ended = bool(episode_end)

    def end_episode(self) -> dict[str, float | None]:
        """Close the episode and run this phase's updates.

        Returns {"flow_loss", "retrieval_loss", "retrieval_lr"}: mean losses of this episode's updates,
        None for a network that did not train; retrieval_lr is the learning rate G trained with in this
        episode (its current one when it did not train).
        """
        losses: dict[str, float | None] = {"flow_loss": None, "retrieval_loss": None}
        self._episode_ended = False
        self.last_detection = None
        episode_length = self._collecting_buffer().close_episode() if self._training else 0
        if episode_length == 0:
            return {**losses, "retrieval_lr": self.retrieval_lr}
        config = self.config
        if self._phase == "pretrain":
            if self.pretrain_env_steps >= config.pretrain_steps:
                self._set_retrieval_lr(config.retrieval_lr)
                losses["retrieval_loss"] = self._train_retrieval(config.pretrain_updates)
                self.retrieval.requires_grad_(False)
                self._retrieval_frozen = True
                self._phase = "dual"
            return {**losses, "retrieval_lr": self.retrieval_lr}
        self.episodes += 1
        if self._phase == "warmup":
            # The ramp's position is the step count at the episode's start: the first updates use retrieval_lr_start.
            progress = (self.env_steps - episode_length) / config.warmup_steps
            start, target = config.retrieval_lr_start, config.retrieval_lr
            self._set_retrieval_lr(start + (target - start) * min(1.0, progress))
            losses["retrieval_loss"] = self._train_retrieval(config.retrieval_updates_per_episode)
            ramped_lr = self.retrieval_lr
            if self.env_steps >= config.warmup_steps:
                self._phase = "dual"
                self._set_retrieval_lr(config.retrieval_lr)
            return {**losses, "retrieval_lr": ramped_lr}
        self.last_detection = self._test_for_faults(episode_length)
        plan = self.monitor.plan(config, self.env_steps, self._flow_buffer.size)
        losses["flow_loss"] = self._train_flow(plan.flow_updates, plan)
        if not self._retrieval_frozen:
            losses["retrieval_loss"] = self._train_retrieval(plan.retrieval_updates, plan)
        return {**losses, "retrieval_lr": self.retrieval_lr}

    @property
    def detections(self) -> list[dict[str, Any]]:
        """Every change of the arm detected so far (adaptation.FaultMonitor records), oldest first."""
        return self.monitor.detections

    def _test_for_faults(self, episode_length: int) -> dict[str, Any] | None:
        """Feed the episode just closed (not yet trained on) to the fault monitor; its detection, if any."""
        obs, action, next_obs = self._flow_buffer.last_transitions(episode_length)
        config = self.config
        with matmul_precision(self.precision):
            return self.monitor.observe_episode(
                self.retrieval, torch.from_numpy(obs), torch.from_numpy(action), torch.from_numpy(next_obs),
                self.env_steps, config.adapt_steps if config.reaction else 0,
            )

    # ----------------------------------------------------------------- updates
    def _set_retrieval_lr(self, lr: float) -> None:
        for group in self.retrieval_optimizer.param_groups:
            group["lr"] = lr

    def _train_retrieval(self, updates: int, plan: BatchPlan | None = None) -> float | None:
        """updates Adam steps of G on transition batches of its buffer (recent share per plan); the mean loss."""
        if updates == 0 or self._retrieval_buffer.size == 0:
            return None
        size = self.config.retrieval_batch_size
        # The reaction's window counts the shared buffer's newest transitions; G's own buffer gets none.
        shared = plan is not None and self._retrieval_buffer is self._flow_buffer
        recent, recent_count = (plan.recent_window, round(plan.retrieval_recent_fraction * size)) if shared else (0, 0)
        total = 0.0
        with matmul_precision(self.precision):
            for _ in range(updates):
                obs, action, next_obs = self._retrieval_buffer.sample_transitions(
                    size, self._replay_rng, recent, recent_count
                )
                loss = retrieval_loss(
                    self.retrieval, torch.from_numpy(obs), torch.from_numpy(action), torch.from_numpy(next_obs)
                )
                self.retrieval_optimizer.zero_grad(set_to_none=True)
                loss.backward()
                self.retrieval_optimizer.step()
                total += float(loss.detach())
        self.retrieval_updates += updates
        return total / updates

    def _sample_flow_batch(self, plan: BatchPlan) -> FlowBatch:
        config = self.config
        if config.flow_batch == "episodes":
            batch = self._flow_buffer.sample_episodes(config.flow_batch_episodes, self._replay_rng)
        else:
            recent_count = round(plan.recent_fraction * config.flow_batch_size) if plan.recent_window else 0
            batch = self._flow_buffer.sample_steps(
                config.flow_batch_size, self._replay_rng, plan.recent_window, recent_count,
                config.flow_nstep if config.flow_reward == "exp_return" else 1,
            )
        return FlowBatch.from_numpy(batch)

    def _flow_loss(self, batch: FlowBatch, plan: BatchPlan) -> torch.Tensor:
        config = self.config
        if config.flow_reward == "exp_return":
            settings = SoftFlowSettings.from_config(config)
            if plan.recent_window and plan.replace_stale_edges:
                settings = dataclasses.replace(settings, drop_stale_observed=True)
            return soft_flow_matching_loss(self.flow, self.target_flow, self.retrieval, batch, settings, self._act_rng)
        reward = flow_reward(
            config.flow_reward, batch.reward, batch.distance, batch.terminal,
            config.reward_temperature, config.sparse_reward_min,
        )
        log_lambda = math.log(config.flow_reward_scale * (config.flow_actions + 1))
        return flow_matching_loss(
            self.flow, self.retrieval, batch, torch.log(reward) + log_lambda, config.flow_actions, config.flow_eps,
            self._act_rng,
        )

    def _train_flow(self, updates: int, plan: BatchPlan) -> float | None:
        """updates Adam steps of F on batches of its buffer (then a Polyak step of its copy); the mean loss."""
        if updates == 0 or self._flow_buffer.episodes == 0:
            return None
        polyak = self.config.flow_reward == "exp_return"
        rate = plan.target_update_rate
        total = 0.0
        with matmul_precision(self.precision):
            for _ in range(updates):
                loss = self._flow_loss(self._sample_flow_batch(plan), plan)
                self.flow_optimizer.zero_grad(set_to_none=True)
                loss.backward()
                self.flow_optimizer.step()
                if polyak:
                    with torch.no_grad():
                        for target, online in zip(self.target_flow.parameters(), self.flow.parameters()):
                            target.lerp_(online, rate)
                total += float(loss.detach())
        self.flow_updates += updates
        return total / updates

    # ----------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict[str, Any]:
        """Everything to resume exactly, as plain tensors, arrays, numbers and strings."""
        buffers = {"flow": self._flow_buffer.state_dict()}
        if self._retrieval_buffer is not self._flow_buffer:
            buffers["retrieval"] = self._retrieval_buffer.state_dict()
        return {
            "config": self.config.to_dict(),
            "state_dim": self.state_dim,
            "action_dim": self.action_dim,
            "flow": self.flow.state_dict(),
            "target_flow": self.target_flow.state_dict(),
            "retrieval": self.retrieval.state_dict(),
            "flow_optimizer": self.flow_optimizer.state_dict(),
            "retrieval_optimizer": self.retrieval_optimizer.state_dict(),
            "buffers": buffers,
            "phase": self._phase,
            "retrieval_frozen": self._retrieval_frozen,
            "training": self._training,
            "episode_ended": self._episode_ended,
            "monitor": self.monitor.state_dict(),
            "counters": {
                "env_steps": self.env_steps, "episodes": self.episodes, "pretrain_env_steps": self.pretrain_env_steps,
                "flow_updates": self.flow_updates, "retrieval_updates": self.retrieval_updates,
                "actors_made": self._actors_made,
            },
            "rng": {
                "act": self._act_rng.get_state(),
                "eval": self._eval_rng.get_state(),
                "replay": self._replay_rng.bit_generator.state,
                "torch_global": torch.get_rng_state(),
                "numpy_global": np.random.get_state(),
                "python_global": random.getstate(),
            },
        }

    def save(self, path: str | Path) -> None:
        """Write a checkpoint atomically (temp file in the same directory, fsync, os.replace)."""
        checkpoint.write_checkpoint(path, self.state_dict())

    @classmethod
    def load(cls, path: str | Path) -> WINFlowNetsAgent:
        """The agent saved at path, resuming exactly where it stopped (the process's global RNGs too).

        A missing, truncated, corrupt or foreign file raises CheckpointError and changes nothing.
        """
        state = checkpoint.read_checkpoint(path)
        try:
            agent = cls(WINFlowNetsConfig.from_dict(state["config"]), int(state["state_dim"]), int(state["action_dim"]))
            agent._load_state(state)
            rng = state["rng"]
            global_states = (rng["torch_global"], rng["numpy_global"], rng["python_global"])
        except (KeyError, TypeError, ValueError, RuntimeError) as error:
            raise checkpoint.CheckpointError(f"{path}: checkpoint content does not fit a WINFlowNets agent: {error!r}") from None
        torch.set_rng_state(global_states[0])
        np.random.set_state(global_states[1])
        random.setstate(global_states[2])
        return agent

    def _load_state(self, state: dict[str, Any]) -> None:
        if state["phase"] not in PHASES:
            raise ValueError(f"unknown phase {state['phase']!r}")
        self.flow.load_state_dict(state["flow"])
        self.target_flow.load_state_dict(state["target_flow"])
        self.retrieval.load_state_dict(state["retrieval"])
        self.flow_optimizer.load_state_dict(state["flow_optimizer"])
        self.retrieval_optimizer.load_state_dict(state["retrieval_optimizer"])
        self._flow_buffer.load_state_dict(state["buffers"]["flow"])
        if self._retrieval_buffer is not self._flow_buffer:
            self._retrieval_buffer.load_state_dict(state["buffers"]["retrieval"])
        self._phase = state["phase"]
        self._retrieval_frozen = bool(state["retrieval_frozen"])
        self.retrieval.requires_grad_(not self._retrieval_frozen)
        self._training = bool(state["training"])
        self._episode_ended = bool(state["episode_ended"])
        self.monitor.load_state_dict(state["monitor"], self.retrieval)
        counters = state["counters"]
        self.env_steps = int(counters["env_steps"])
        self.episodes = int(counters["episodes"])
        self.pretrain_env_steps = int(counters["pretrain_env_steps"])
        self.flow_updates = int(counters["flow_updates"])
        self.retrieval_updates = int(counters["retrieval_updates"])
        self._actors_made = int(counters["actors_made"])
        rng = state["rng"]
        self._act_rng.set_state(rng["act"])
        self._eval_rng.set_state(rng["eval"])
        self._replay_rng.bit_generator.state = rng["replay"]
