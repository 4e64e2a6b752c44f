"""The methods behind one interface (Learner): a WINFlowNets agent or an SB3 model on the training env.

Determinism: every learner seeds all its randomness from its run's spec, so a run gives the same
records in any process. WINFlowNets checkpoints (save/restore) hold the agent's full state and may
be taken at any evaluation point, where the training env is re-seeded from (seed, step) either way;
SB3 learners are checkpointed only at phase boundaries, where train() re-seeds the model's
generators and the env from (seed, step) whether the model ran on or was loaded.
"""
from __future__ import annotations

import collections
import enum
import inspect
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from stable_baselines3 import DDPG, PPO, SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.vec_env import DummyVecEnv

from winflow_ros.env import task
from winflow_ros.analysis.metrics import SAMPLED_EPISODES
from winflow_ros.benchmark.reaction import ReactingReplayBuffer, ReactionResetCallback
from winflow_ros.benchmark.results import atomic_write_text, commit_file
from winflow_ros.benchmark.spec import FLOWNET_METHODS, Phase, ReplayReaction, RunSpec, derived_seed
from winflow_ros.flownets import CheckpointError, WINFlowNetsAgent, WINFlowNetsConfig, trainer
from winflow_ros.env.gym_env import ReacherFaultEnv

SB3_ALGORITHMS: dict[str, type[BaseAlgorithm]] = {"sac": SAC, "ppo": PPO, "ddpg": DDPG, "sac_reaction": SAC}
# on_episode(env_steps after the episode, its return, the learner's loss and rate values): a training
# episode's end, for the run's TensorBoard log (control.telemetry.RunBoard).
EpisodeHook = Callable[[int, float, dict[str, float | None]], None]


class SB3Policy:
    """An SB3 model as a trainer.Policy, so every method is evaluated by one loop."""

    def __init__(self, model: BaseAlgorithm) -> None:
        self._model = model

    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        action, _ = self._model.predict(obs, deterministic=deterministic)
        return action


class FlowNetsLearner:
    """A WINFlowNets agent (any variant) on the training env, trained with trainer.run_episode."""

    checkpoints_mid_phase = True

    def __init__(self, spec: RunSpec, train_env: ReacherFaultEnv, agent: WINFlowNetsAgent | None = None) -> None:
        self._spec = spec
        self._env = train_env
        self.agent = agent or WINFlowNetsAgent(WINFlowNetsConfig.from_dict(spec.flownets_config), task.OBSERVATION_SIZE, task.ACTION_SIZE)
        # Training returns (actions sampled from F) of this session's last episodes: the sampled return.
        self._sampled_returns: collections.deque[float] = collections.deque(maxlen=SAMPLED_EPISODES)

    @property
    def env_steps(self) -> int:
        return self.agent.env_steps

    @property
    def buffer_size(self) -> int:
        return self.agent.buffer_size

    @property
    def policy(self) -> WINFlowNetsAgent:
        return self.agent

    def set_fault(self, fault: str) -> None:
        self._env.set_fault(fault)

    def train(self, phase: Phase, eval_every: int, on_boundary: Callable[[int], None],
              on_episode: EpisodeHook | None = None) -> None:
        """Episodes until phase.end; on_boundary(step) after each eval_every env steps of the phase."""
        agent = self.agent
        reset_seed: int | None = derived_seed(self._spec.seed, agent.env_steps)
        next_boundary = agent.env_steps + eval_every
        while agent.env_steps < phase.end:
            result = trainer.run_episode(self._env, agent, training=True, seed=reset_seed)
            if result.phase == "dual":
                self._sampled_returns.append(result.episode_return)
            if on_episode is not None:
                on_episode(agent.env_steps, result.episode_return, result.losses)
            reset_seed = None
            if agent.env_steps >= next_boundary:
                on_boundary(agent.env_steps)
                next_boundary += eval_every
                reset_seed = derived_seed(self._spec.seed, agent.env_steps)

    def save(self, directory: Path, tag: str) -> list[str]:
        """The agent, and the sampled returns so far, so that a resumed run reports the same ones."""
        name, returns_name = f"agent-{tag}.ckpt", f"sampled-{tag}.json"
        self.agent.save(directory / name)
        atomic_write_text(directory / returns_name, json.dumps(list(self._sampled_returns)))
        return [name, returns_name]

    @classmethod
    def restore(cls, spec: RunSpec, train_env: ReacherFaultEnv, directory: Path, files: list[str]) -> FlowNetsLearner:
        agent = WINFlowNetsAgent.load(directory / files[0])
        if agent.config.to_dict() != spec.flownets_config:
            raise CheckpointError(f"{directory / files[0]} holds an agent with another config")
        learner = cls(spec, train_env, agent)
        learner._sampled_returns.extend(float(value) for value in json.loads((directory / files[1]).read_text("utf-8")))
        return learner

    def method_config(self) -> dict[str, Any]:
        return self.agent.config.to_dict()

    def detections(self) -> list[dict[str, Any]]:
        """The agent's fault detections (adaptation.FaultMonitor records; env_step is the run's env step)."""
        return [dict(record) for record in self.agent.detections]

    def detector_signal(self) -> list[list[float | None]]:
        """adaptation.SignalRecord of every episode the fault monitor tested (FaultMonitor.signals): env step,
        G's error, its error on the familiar transitions, their share, the local ratio on them and on all."""
        return [list(entry) for entry in self.agent.monitor.signals]

    def extra_counters(self) -> dict[str, Any]:
        """Also the sampled return: mean dense return of the last SAMPLED_EPISODES dual-phase training
        episodes (null when there were none), and the flow_beta F ends at (the tuned one with flow_beta_tuning)."""
        returns = list(self._sampled_returns)
        return {"pretrain_env_steps": self.agent.pretrain_env_steps, "final_phase": self.agent.phase,
                "sampled_return": float(np.mean(returns)) if returns else None, "sampled_episodes": len(returns),
                "flow_beta": self.agent.flow_beta}


def sb3_default_buffer_size(algorithm: type[BaseAlgorithm]) -> int:
    return int(inspect.signature(algorithm.__init__).parameters["buffer_size"].default)


class BoundaryCallback(BaseCallback):
    """Calls on_boundary once the env-step count has passed each multiple of eval_every in the phase.

    SB3 calls _on_step after an env step but before that transition is stored and trained on, so
    the boundary at step k is handled at the next call (step k + 1), when exactly k transitions are
    stored and trained on; the phase's last boundary is left `pending` for after learn() returns.
    on_boundary gets the boundary's step k.
    On-policy learners are stopped at the phase end: PPO collects whole 2048-step rollouts and would
    otherwise overshoot the budget (the unfinished rollout is not trained on).
    on_episode, if given, gets each finished training episode with the model's latest `train/` logger
    values (its losses after the last update).
    """

    def __init__(self, phase: Phase, eval_every: int, on_boundary: Callable[[int], None], stop_at_end: bool,
                 on_episode: EpisodeHook | None = None) -> None:
        super().__init__()
        self._phase = phase
        self._eval_every = eval_every
        self._on_boundary = on_boundary
        self._stop_at_end = stop_at_end
        self._on_episode = on_episode
        self._episode_return = 0.0
        self.pending: int | None = None  # step of a boundary not yet handled

    def _on_step(self) -> bool:
        if self._on_episode is not None:
            self._episode_return += float(self.locals["rewards"][0])
            if self.locals["dones"][0]:
                values = {name.split("/", 1)[1]: value for name, value in self.model.logger.name_to_value.items()
                          if name.startswith("train/")}
                self._on_episode(self.num_timesteps, self._episode_return, values)
                self._episode_return = 0.0
        if self.pending is not None:
            step, self.pending = self.pending, None
            self._on_boundary(step)
        if (self.num_timesteps - self._phase.start) % self._eval_every == 0:
            self.pending = self.num_timesteps
        return not (self._stop_at_end and self.num_timesteps >= self._phase.end)


class SB3Learner:
    """An SB3 model with SB3's default hyperparameters on the training env.

    The one change from the defaults: off-policy replay buffers hold min(default 1M, run budget)
    transitions, which trains identically (the buffer never fills either way) and keeps checkpoints small.
    sac_reaction trains its normal phase as plain SAC and swaps in a ReactingReplayBuffer for the fault phase.
    """

    checkpoints_mid_phase = False

    def __init__(self, spec: RunSpec, train_env: ReacherFaultEnv, model: BaseAlgorithm | None = None) -> None:
        self._spec = spec
        self._algorithm = SB3_ALGORITHMS[spec.method]
        self._vec_env = model.get_env() if model is not None else DummyVecEnv([lambda: train_env])
        if model is None:
            options: dict[str, Any] = {}
            if issubclass(self._algorithm, OffPolicyAlgorithm):
                options["buffer_size"] = min(sb3_default_buffer_size(self._algorithm), spec.total_steps)
            model = self._algorithm("MlpPolicy", self._vec_env, seed=spec.seed, device="cpu", verbose=0, **options)
        # A logger with no outputs: otherwise every learn() call makes an empty /tmp/SB3-<time> folder.
        model.set_logger(Logger(folder=None, output_formats=[]))
        self.model = model

    @property
    def env_steps(self) -> int:
        return int(self.model.num_timesteps)

    @property
    def buffer_size(self) -> int | None:
        buffer = getattr(self.model, "replay_buffer", None)
        return None if buffer is None else int(buffer.size())

    @property
    def policy(self) -> SB3Policy:
        return SB3Policy(self.model)

    def set_fault(self, fault: str) -> None:
        self._vec_env.env_method("set_fault", fault)

    def train(self, phase: Phase, eval_every: int, on_boundary: Callable[[int], None],
              on_episode: EpisodeHook | None = None) -> None:
        """One learn() call to phase.end, starting from generators and an env reset seeded by (seed, step)."""
        self.model.set_random_seed(derived_seed(self._spec.seed, self.env_steps))
        reaction = self._spec.reaction
        if reaction is not None and phase.name == "fault" and not isinstance(self.model.replay_buffer, ReactingReplayBuffer):
            self.model.replay_buffer = ReactingReplayBuffer.from_buffer(self.model.replay_buffer, reaction)
        # learn() resets the env only when it holds no last observation; force that reset, so the
        # phase starts from the seeded reset whether the model ran on or was loaded from a checkpoint.
        self.model._last_obs = None  # noqa: SLF001 - SB3 has no public way to request the reset
        callback = BoundaryCallback(
            phase, eval_every, on_boundary, stop_at_end=not isinstance(self.model, OffPolicyAlgorithm),
            on_episode=on_episode,
        )
        callbacks: list[BaseCallback] = [callback]
        if reaction is not None and phase.name == "fault":
            callbacks.append(ReactionResetCallback(reaction, lambda step: derived_seed(self._spec.seed, step)))
        self.model.learn(total_timesteps=phase.end - self.env_steps, reset_num_timesteps=False,
                         callback=CallbackList(callbacks))
        if callback.pending is not None:
            on_boundary(callback.pending)

    def save(self, directory: Path, tag: str) -> list[str]:
        model_name = f"model-{tag}.zip"
        tmp = directory / f".{model_name}.tmp.zip"
        self.model.save(tmp)
        commit_file(tmp, directory / model_name)
        files = [model_name]
        if isinstance(self.model, OffPolicyAlgorithm):
            buffer_name = f"replay-{tag}.pkl"
            tmp = directory / f".{buffer_name}.tmp.pkl"
            self.model.save_replay_buffer(tmp)
            commit_file(tmp, directory / buffer_name)
            files.append(buffer_name)
        return files

    @classmethod
    def restore(cls, spec: RunSpec, train_env: ReacherFaultEnv, directory: Path, files: list[str]) -> SB3Learner:
        algorithm = SB3_ALGORITHMS[spec.method]
        model = algorithm.load(directory / files[0], env=DummyVecEnv([lambda: train_env]), device="cpu")
        if len(files) > 1:
            model.load_replay_buffer(directory / files[1])
        return cls(spec, train_env, model)

    def method_config(self) -> dict[str, Any]:
        """The hyperparameters the model runs with (SB3 defaults), for the run summary."""
        names = (
            "learning_rate", "buffer_size", "learning_starts", "batch_size", "tau", "gamma", "train_freq",
            "gradient_steps", "ent_coef", "target_entropy", "target_update_interval", "n_steps", "n_epochs",
            "gae_lambda", "clip_range", "vf_coef", "max_grad_norm", "action_noise", "use_sde",
        )
        values: dict[str, Any] = {"algorithm": type(self.model).__name__, "policy": "MlpPolicy"}
        for name in names:
            if hasattr(self.model, name):
                value = getattr(self.model, name)
                values[name] = value(1.0) if callable(value) else _plain(value)
        values["net_arch"] = _plain(getattr(self.model.policy, "net_arch", None))
        if self._spec.reaction is not None:
            values["reaction"] = self._spec.to_dict()["reaction"]
        values["activation_fn"] = getattr(self.model.policy, "activation_fn", torch.nn.ReLU).__name__
        values["default_buffer_size"] = (
            sb3_default_buffer_size(type(self.model)) if isinstance(self.model, OffPolicyAlgorithm) else None
        )
        return values

    def extra_counters(self) -> dict[str, Any]:
        return {}

    def detections(self) -> None:
        """SB3 methods have no fault detector."""
        return None

    def detector_signal(self) -> None:
        return None


def _plain(value: Any) -> Any:
    """A JSON-friendly version of a hyperparameter value."""
    if isinstance(value, (bool, int, float, str)) or value is None:
        return value
    if isinstance(value, (list, tuple)):
        return [_plain(item) for item in value]
    if isinstance(value, dict):
        return {str(key): _plain(item) for key, item in value.items()}
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, enum.Enum):
        return _plain(value.value)
    return repr(value)


class Learner(Protocol):
    """What a run needs of a method: train to a step with evaluation hooks, act, checkpoint."""

    checkpoints_mid_phase: bool  # whether save() is exact between phase boundaries

    @property
    def env_steps(self) -> int: ...

    @property
    def buffer_size(self) -> int | None: ...

    @property
    def policy(self) -> trainer.Policy: ...

    def set_fault(self, fault: str) -> None: ...

    def train(self, phase: Phase, eval_every: int, on_boundary: Callable[[int], None],
              on_episode: EpisodeHook | None = None) -> None: ...

    def save(self, directory: Path, tag: str) -> list[str]: ...

    def method_config(self) -> dict[str, Any]: ...

    def extra_counters(self) -> dict[str, Any]: ...

    def detections(self) -> list[dict[str, Any]] | None: ...

    def detector_signal(self) -> list[list[float | None]] | None: ...


def learner_class(method: str) -> type[FlowNetsLearner] | type[SB3Learner]:
    return FlowNetsLearner if method in FLOWNET_METHODS else SB3Learner


