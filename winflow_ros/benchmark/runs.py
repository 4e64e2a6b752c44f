"""One benchmark run: a method trained under one condition with one seed, evaluated every E env steps.

A run has one or two phases. `normal`: train on the intact arm for `normal_steps` env steps. A fault
condition (the paper's protocol) trains exactly that normal phase first, then switches the training
env and the evaluation env to the fault (set_fault) and keeps training the same learner - networks,
optimisers and replay buffer carried over - for `fault_steps` more env steps.

Step counting: `step` counts every training env step of the run (both phases); `phase_step` counts
from the start of the record's phase, so for a fault phase it is the number of env steps since the
switch. Each phase is evaluated at phase_step 0 (for the fault phase: the carried-over policy on the
broken arm before any fault training) and after every `eval_every` env steps. Metrics of a fault
condition use the fault phase only, on its phase_step axis.

Determinism: every run seeds all its randomness from its spec, so it gives the same records in any
process (local pool or Ray task). Resuming from a checkpoint gives the same records as running
straight through: WINFlowNets checkpoints at evaluation points hold the agent's full state, and the
training env is re-seeded from (seed, step) at every evaluation point in both cases; SB3 learners
checkpoint at the start of the fault phase, where the model's random generators and the env are
re-seeded from (seed, step) in both cases too.

Shared normal phase: fault runs of one method and seed with the same normal phase (same spec but for
condition and fault_steps) train identically until the switch, so execute_chain trains it once. The
first run of a chain writes its learner at the end of the normal phase, before the switch, into each
later run's checkpoint folder as that run's own checkpoint; each later run resumes from it, so its
records are those it would give alone (tested), for a quarter to a third less compute.
"""
from __future__ import annotations

import collections
import dataclasses
import enum
import inspect
import json
import pickle
import platform
import shutil
import time
import zipfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import gymnasium
import mujoco
import numpy as np
import stable_baselines3
import torch
from stable_baselines3 import DDPG, PPO, SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.vec_env import DummyVecEnv

from sim_bridge.faults import FAULTS
from winflow_ros import task
from winflow_ros.analysis import SAMPLED_EPISODES
from winflow_ros.benchmark import metrics
from winflow_ros.benchmark.results import atomic_write_text, commit_file
from winflow_ros.flownets import VARIANTS, CheckpointError, WINFlowNetsAgent, WINFlowNetsConfig
from winflow_ros.flownets import trainer
from winflow_ros.gym_env import ReacherFaultEnv, make_env

FLOWNET_METHODS: tuple[str, ...] = VARIANTS
SB3_ALGORITHMS: dict[str, type[BaseAlgorithm]] = {"sac": SAC, "ppo": PPO, "ddpg": DDPG}
SB3_METHODS: tuple[str, ...] = tuple(SB3_ALGORITHMS)
METHODS: tuple[str, ...] = FLOWNET_METHODS + SB3_METHODS
# The normal arm, and each one-effect fault of the catalogue (the paper's two).
CONDITION_FAULTS = {"normal": "none", **{name: name for name, effects in FAULTS.items() if len(effects) == 1}}
CONDITIONS: tuple[str, ...] = tuple(CONDITION_FAULTS)
EPISODE_STEPS = task.EPISODE_STEPS
DEFAULT_EVAL_EPISODES = 10
DEFAULT_EVAL_SEED = 1_000_000  # eval episode i resets with eval_seed + i: the same 10 targets for every run
_CHECKPOINT_SCHEMA = "winflow_ros.benchmark.checkpoint/1"


@dataclass(frozen=True)
class Phase:
    """A stretch of training under one fault: env steps [start, end) of the run."""

    name: str   # "normal" or "fault"
    fault: str  # sim_bridge fault name
    start: int
    end: int


@dataclass(frozen=True)
class RunSpec:
    """Everything that determines a run's results (and nothing that does not)."""

    method: str
    condition: str
    seed: int
    normal_steps: int
    fault_steps: int  # 0 for the normal condition
    eval_every: int
    eval_episodes: int = DEFAULT_EVAL_EPISODES
    eval_seed: int = DEFAULT_EVAL_SEED
    flownets_config: dict[str, Any] | None = None  # the full WINFlowNetsConfig of a flow method, else None

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"unknown method {self.method!r}; valid methods: {', '.join(METHODS)}")
        if self.condition not in CONDITIONS:
            raise ValueError(f"unknown condition {self.condition!r}; valid conditions: {', '.join(CONDITIONS)}")
        for name in ("seed", "normal_steps", "fault_steps", "eval_every", "eval_episodes", "eval_seed"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"{name} must be an integer >= 0, got {value!r}")
        if self.eval_every < EPISODE_STEPS or self.eval_every % EPISODE_STEPS:
            raise ValueError(
                f"eval_every must be a positive multiple of the episode length {EPISODE_STEPS}, got {self.eval_every}"
            )
        if self.eval_episodes < 1:
            raise ValueError(f"eval_episodes must be at least 1, got {self.eval_episodes}")
        budgets = [("normal_steps", self.normal_steps)]
        if self.condition == "normal":
            if self.fault_steps != 0:
                raise ValueError(f"the normal condition has no fault phase: fault_steps must be 0, got {self.fault_steps}")
        else:
            budgets.append(("fault_steps", self.fault_steps))
        for name, value in budgets:
            if value < self.eval_every or value % self.eval_every:
                raise ValueError(f"{name} must be a positive multiple of eval_every ({self.eval_every}), got {value}")
        if (self.method in FLOWNET_METHODS) != (self.flownets_config is not None):
            raise ValueError(f"flownets_config is required for flow methods and only for them (method {self.method!r})")
        if self.flownets_config is not None:
            config = WINFlowNetsConfig.from_dict(self.flownets_config)
            if config.variant != self.method or config.seed != self.seed:
                raise ValueError(
                    f"flownets_config has variant={config.variant!r}, seed={config.seed}; "
                    f"the run is {self.method!r} with seed {self.seed}"
                )
            if config.variant in ("winflownets", "winflownets_v2") and config.warmup_steps >= self.normal_steps:
                raise ValueError(
                    f"{self.method}'s warm-up ({config.warmup_steps} env steps of uniform actions) does not end "
                    f"before the normal phase's {self.normal_steps} steps, so F would never act or be measured; "
                    "give more --steps or a shorter warm-up (--flownets-set warmup_steps=N)"
                )

    @property
    def run_id(self) -> str:
        return f"{self.method}__{self.condition}__s{self.seed}"

    @property
    def normal_phase_key(self) -> str:
        """Equal for runs whose normal phase is the same: all of the spec but condition and fault_steps."""
        shared = {key: value for key, value in self.to_dict().items() if key not in ("condition", "fault_steps")}
        return json.dumps(shared, sort_keys=True)

    @property
    def total_steps(self) -> int:
        return self.normal_steps + self.fault_steps

    @property
    def measured_phase(self) -> str:
        """The phase whose curve the metrics describe."""
        return "normal" if self.condition == "normal" else "fault"

    def phases(self) -> tuple[Phase, ...]:
        normal = Phase("normal", "none", 0, self.normal_steps)
        if self.condition == "normal":
            return (normal,)
        return normal, Phase("fault", CONDITION_FAULTS[self.condition], self.normal_steps, self.total_steps)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> RunSpec:
        known = {field.name for field in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown run spec field(s): {', '.join(unknown)}")
        return cls(**values)


def flownets_spec_config(base: WINFlowNetsConfig, method: str, seed: int) -> dict[str, Any]:
    """The config dict a flow method's RunSpec carries: base with this run's variant and seed."""
    return base.replace(variant=method, seed=seed).to_dict()


def derived_seed(seed: int, step: int) -> int:
    """A reset seed for the training env at an evaluation point, from the run seed and the step."""
    return int(np.random.SeedSequence([seed, step]).generate_state(1)[0])


class _SB3Policy:
    """An SB3 model as a trainer.Policy, so every method is evaluated by one loop."""

    def __init__(self, model: BaseAlgorithm) -> None:
        self._model = model

    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        action, _ = self._model.predict(obs, deterministic=deterministic)
        return action


class _FlowNetsLearner:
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

    def train(self, phase: Phase, eval_every: int, on_boundary: Callable[[int], None]) -> None:
        """Episodes until phase.end; on_boundary(step) after each eval_every env steps of the phase."""
        agent = self.agent
        reset_seed: int | None = derived_seed(self._spec.seed, agent.env_steps)
        next_boundary = agent.env_steps + eval_every
        while agent.env_steps < phase.end:
            result = trainer.run_episode(self._env, agent, training=True, seed=reset_seed)
            if result.phase == "dual":
                self._sampled_returns.append(result.episode_return)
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
    def restore(cls, spec: RunSpec, train_env: ReacherFaultEnv, directory: Path, files: list[str]) -> _FlowNetsLearner:
        agent = WINFlowNetsAgent.load(directory / files[0])
        if agent.config.to_dict() != spec.flownets_config:
            raise CheckpointError(f"{directory / files[0]} holds an agent with another config")
        learner = cls(spec, train_env, agent)
        learner._sampled_returns.extend(float(value) for value in json.loads((directory / files[1]).read_text("utf-8")))
        return learner

    def method_config(self) -> dict[str, Any]:
        return self.agent.config.to_dict()

    def extra_counters(self) -> dict[str, Any]:
        """Also the sampled return: mean dense return of the last SAMPLED_EPISODES dual-phase training
        episodes (null when there were none)."""
        returns = list(self._sampled_returns)
        return {"pretrain_env_steps": self.agent.pretrain_env_steps, "final_phase": self.agent.phase,
                "sampled_return": float(np.mean(returns)) if returns else None, "sampled_episodes": len(returns)}


def sb3_default_buffer_size(algorithm: type[BaseAlgorithm]) -> int:
    return int(inspect.signature(algorithm.__init__).parameters["buffer_size"].default)


class _BoundaryCallback(BaseCallback):
    """Calls on_boundary once the env-step count has passed each multiple of eval_every in the phase.

    SB3 calls _on_step after an env step but before that transition is stored and trained on, so
    the boundary at step k is handled at the next call (step k + 1), when exactly k transitions are
    stored and trained on; the phase's last boundary is left `pending` for after learn() returns.
    on_boundary gets the boundary's step k.
    On-policy learners are stopped at the phase end: PPO collects whole 2048-step rollouts and would
    otherwise overshoot the budget (the unfinished rollout is not trained on).
    """

    def __init__(self, phase: Phase, eval_every: int, on_boundary: Callable[[int], None], stop_at_end: bool) -> None:
        super().__init__()
        self._phase = phase
        self._eval_every = eval_every
        self._on_boundary = on_boundary
        self._stop_at_end = stop_at_end
        self.pending: int | None = None  # step of a boundary not yet handled

    def _on_step(self) -> bool:
        if self.pending is not None:
            step, self.pending = self.pending, None
            self._on_boundary(step)
        if (self.num_timesteps - self._phase.start) % self._eval_every == 0:
            self.pending = self.num_timesteps
        return not (self._stop_at_end and self.num_timesteps >= self._phase.end)


class _SB3Learner:
    """An SB3 model with SB3's default hyperparameters on the training env.

    The one change from the defaults: off-policy replay buffers hold min(default 1M, run budget)
    transitions, which trains identically (the buffer never fills either way) and keeps checkpoints small.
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
    def policy(self) -> _SB3Policy:
        return _SB3Policy(self.model)

    def set_fault(self, fault: str) -> None:
        self._vec_env.env_method("set_fault", fault)

    def train(self, phase: Phase, eval_every: int, on_boundary: Callable[[int], None]) -> None:
        """One learn() call to phase.end, starting from generators and an env reset seeded by (seed, step)."""
        self.model.set_random_seed(derived_seed(self._spec.seed, self.env_steps))
        # learn() resets the env only when it holds no last observation; force that reset, so the
        # phase starts from the seeded reset whether the model ran on or was loaded from a checkpoint.
        self.model._last_obs = None  # noqa: SLF001 - SB3 has no public way to request the reset
        callback = _BoundaryCallback(
            phase, eval_every, on_boundary, stop_at_end=not isinstance(self.model, OffPolicyAlgorithm)
        )
        self.model.learn(total_timesteps=phase.end - self.env_steps, reset_num_timesteps=False, callback=callback)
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
    def restore(cls, spec: RunSpec, train_env: ReacherFaultEnv, directory: Path, files: list[str]) -> _SB3Learner:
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
        values["activation_fn"] = getattr(self.model.policy, "activation_fn", torch.nn.ReLU).__name__
        values["default_buffer_size"] = (
            sb3_default_buffer_size(type(self.model)) if isinstance(self.model, OffPolicyAlgorithm) else None
        )
        return values

    def extra_counters(self) -> dict[str, Any]:
        return {}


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


class _Learner(Protocol):
    """What a run needs of a method: train to a step with evaluation hooks, act, checkpoint."""

    checkpoints_mid_phase: bool  # whether save() is exact between phase boundaries

    @property
    def env_steps(self) -> int: ...

    @property
    def buffer_size(self) -> int | None: ...

    @property
    def policy(self) -> trainer.Policy: ...

    def set_fault(self, fault: str) -> None: ...

    def train(self, phase: Phase, eval_every: int, on_boundary: Callable[[int], None]) -> None: ...

    def save(self, directory: Path, tag: str) -> list[str]: ...

    def method_config(self) -> dict[str, Any]: ...

    def extra_counters(self) -> dict[str, Any]: ...


def _learner_class(method: str) -> type[_FlowNetsLearner] | type[_SB3Learner]:
    return _FlowNetsLearner if method in FLOWNET_METHODS else _SB3Learner


@dataclass
class _Timing:
    """Seconds spent, accumulated over every session of the run."""

    wall_s: float = 0.0
    eval_s: float = 0.0
    checkpoint_s: float = 0.0
    sessions: int = 0


class _Run:
    """Executes one RunSpec, evaluating, reporting progress and checkpointing as it goes."""

    def __init__(
        self,
        spec: RunSpec,
        checkpoint_dir: Path | None,
        checkpoint_interval_s: float,
        progress: Callable[[str], None],
        normal_phase_to: Sequence[tuple[RunSpec, Path]] = (),
    ) -> None:
        self.spec = spec
        self.normal_phase_to = list(normal_phase_to)
        self.normal_phase_from: str | None = None
        self.checkpoint_dir = checkpoint_dir
        self.checkpoint_interval_s = checkpoint_interval_s
        self.progress = progress
        self.train_env = make_env(seed=spec.seed)
        self.eval_env = make_env()
        self.records: list[dict[str, Any]] = []
        self.timing = _Timing()
        self.resumed_from_step: int | None = None
        self._session_start = time.perf_counter()
        self._session_start_steps = 0
        self._last_checkpoint = time.perf_counter()
        self._phase: Phase | None = None
        self.learner: _Learner = self._restore_or_create()
        self.timing.sessions += 1

    # ------------------------------------------------------------ checkpoints
    def _restore_or_create(self) -> _Learner:
        learner_class = _learner_class(self.spec.method)
        state = self._read_checkpoint_state()
        if state is not None:
            try:
                timing = _Timing(**state["timing"])
                records = list(state["records"])
                learner = learner_class.restore(self.spec, self.train_env, self.checkpoint_dir, state["files"])
                if learner.env_steps != state["env_steps"]:
                    raise CheckpointError(f"checkpoint is at step {learner.env_steps}, its state says {state['env_steps']}")
            except (
                CheckpointError, OSError, ValueError, KeyError, IndexError, TypeError, EOFError, zipfile.BadZipFile,
                pickle.UnpicklingError,
            ) as error:
                self.progress(f"[{self.spec.run_id}] cannot resume ({type(error).__name__}: {error}); starting over")
            else:
                self.records = records
                self.timing = timing
                self.resumed_from_step = learner.env_steps
                self._session_start_steps = learner.env_steps
                self.normal_phase_from = state.get("normal_phase_from")
                source = f"the normal phase of {self.normal_phase_from}" if self.normal_phase_from else "its checkpoint"
                self.progress(f"[{self.spec.run_id}] resuming from {source} at step {learner.env_steps}")
                return learner
        if self.checkpoint_dir is not None:
            shutil.rmtree(self.checkpoint_dir, ignore_errors=True)
        return learner_class(self.spec, self.train_env)

    def _read_checkpoint_state(self) -> dict[str, Any] | None:
        if self.checkpoint_dir is None:
            return None
        path = self.checkpoint_dir / "state.json"
        if not path.is_file():
            return None
        try:
            state = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
            self.progress(f"[{self.spec.run_id}] ignoring unreadable checkpoint state {path}: {error}")
            return None
        if not isinstance(state, dict) or state.get("schema") != _CHECKPOINT_SCHEMA or state.get("spec") != self.spec.to_dict():
            self.progress(f"[{self.spec.run_id}] ignoring checkpoint {path}: made for another spec")
            return None
        return state

    def _checkpoint(self) -> None:
        """Save the learner, then commit records and file names with one atomic state.json write."""
        if self.checkpoint_dir is None:
            return
        started = time.perf_counter()
        self._write_checkpoint(self.checkpoint_dir, self.spec, self.records)
        self.timing.checkpoint_s += time.perf_counter() - started
        self._last_checkpoint = time.perf_counter()

    def _write_checkpoint(self, directory: Path, spec: RunSpec, records: list[dict[str, Any]]) -> None:
        directory.mkdir(parents=True, exist_ok=True)
        files = self.learner.save(directory, str(self.learner.env_steps))
        state = {
            "schema": _CHECKPOINT_SCHEMA,
            "spec": spec.to_dict(),
            "env_steps": self.learner.env_steps,
            "files": files,
            "records": records,
            "timing": dataclasses.asdict(self._timing_now()),
            "normal_phase_from": self.normal_phase_from if spec == self.spec else self.spec.run_id,
        }
        atomic_write_text(directory / "state.json", json.dumps(state))
        for stale in directory.iterdir():
            if stale.name != "state.json" and stale.name not in files:
                stale.unlink()

    def _hand_on_normal_phase(self) -> None:
        """Give the learner at the end of the normal phase to the chain's later runs, as their checkpoint.

        A run whose folder already holds a checkpoint of its own keeps it (it has progress to resume).
        """
        normal_records = [record for record in self.records if record["phase"] == "normal"]
        for spec, directory in self.normal_phase_to:
            if spec.normal_phase_key != self.spec.normal_phase_key:
                raise ValueError(f"{spec.run_id} has another normal phase than {self.spec.run_id}")
            if not (directory / "state.json").exists():
                self._write_checkpoint(directory, spec, normal_records)

    # ------------------------------------------------------------ evaluation
    def _timing_now(self) -> _Timing:
        """Accumulated timing including the current session so far."""
        now = time.perf_counter()
        return dataclasses.replace(self.timing, wall_s=self.timing.wall_s + now - self._session_start)

    def _evaluate(self, step: int) -> None:
        """Evaluate the policy as it stands after `step` env steps and record the point."""
        phase = self._phase
        started = time.perf_counter()
        mean, std = trainer.evaluate(
            self.eval_env, self.learner.policy, episodes=self.spec.eval_episodes, seed=self.spec.eval_seed
        )
        self.timing.eval_s += time.perf_counter() - started
        record = {
            "step": step,
            "phase": phase.name,
            "phase_step": step - phase.start,
            "eval_mean": mean,
            "eval_std": std,
            "ci_width": metrics.ci_width(std, self.spec.eval_episodes),
            "episodes": self.spec.eval_episodes,
            "buffer_size": self.learner.buffer_size,
            "wall_time_s": self._timing_now().wall_s,
        }
        self.records.append(record)
        self._report_progress(record)

    def _report_progress(self, record: dict[str, Any]) -> None:
        elapsed = time.perf_counter() - self._session_start
        steps_done = record["step"] - self._session_start_steps
        rate = steps_done / elapsed if elapsed > 0 and steps_done > 0 else float("nan")
        remaining = self.spec.total_steps - record["step"]
        eta = _format_seconds(remaining / rate) if rate == rate and rate > 0 else "?"
        phase = self._phase
        self.progress(
            f"[{self.spec.run_id}] {record['phase']} {record['phase_step']}/{phase.end - phase.start}"
            f" (run step {record['step']}/{self.spec.total_steps})"
            f" return {record['eval_mean']:.2f} ± {record['eval_std']:.2f}"
            f" | {rate:.0f} steps/s | ETA {eta}"
        )

    def _on_boundary(self, step: int) -> None:
        self._evaluate(step)
        due = time.perf_counter() - self._last_checkpoint >= self.checkpoint_interval_s
        if self.learner.checkpoints_mid_phase and due and self.learner.env_steps < self._phase.end:
            self._checkpoint()

    # ------------------------------------------------------------ the run
    def execute(self) -> dict[str, Any]:
        for phase in self.spec.phases():
            if self.learner.env_steps >= phase.end:
                continue
            self._phase = phase
            evaluated_start = any(r["phase"] == phase.name and r["phase_step"] == 0 for r in self.records)
            if phase.name == "fault" and self.learner.env_steps == phase.start and not evaluated_start:
                self._hand_on_normal_phase()  # before the switch and its evaluation change anything
            self.learner.set_fault(phase.fault)
            self.eval_env.set_fault(phase.fault)
            if self.learner.env_steps == phase.start and not evaluated_start:
                self._evaluate(phase.start)
                if phase.start > 0:
                    self._checkpoint()  # the fault switch: a clean boundary for every learner
            self.learner.train(phase, self.spec.eval_every, self._on_boundary)
        timing = self._timing_now()
        train_s = max(timing.wall_s - timing.eval_s - timing.checkpoint_s, 1e-9)
        return {
            "run_id": self.spec.run_id,
            "spec": self.spec.to_dict(),
            "measured_phase": self.spec.measured_phase,
            "records": self.records,
            "method_config": self.learner.method_config(),
            "env_steps": self.learner.env_steps,
            "counters": self.learner.extra_counters(),
            "timing": {
                **dataclasses.asdict(timing),
                "train_s": train_s,
                "env_steps_per_s": self.learner.env_steps / train_s,
                "resumed_from_step": self.resumed_from_step,
                "normal_phase_from": self.normal_phase_from,
            },
            "versions": software_versions(),
        }


def software_versions() -> dict[str, str]:
    return {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "numpy": np.__version__,
        "gymnasium": gymnasium.__version__,
        "mujoco": mujoco.__version__,
        "stable_baselines3": stable_baselines3.__version__,
    }


def _format_seconds(seconds: float) -> str:
    seconds = int(round(seconds))
    hours, rest = divmod(seconds, 3600)
    minutes, secs = divmod(rest, 60)
    return f"{hours}h{minutes:02d}m" if hours else f"{minutes}m{secs:02d}s"


def execute_run(
    spec_dict: dict[str, Any],
    checkpoint_dir: str | None,
    checkpoint_interval_s: float = 300.0,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Run (or resume) one spec in this process with one torch thread; returns its raw result.

    The result holds the spec, the evaluation records, the method's hyperparameters and timing;
    the sweep adds the metrics and writes the files. Progress lines go to `progress` (default: stdout).
    """
    (result,) = execute_chain([spec_dict], [checkpoint_dir], checkpoint_interval_s, progress)
    return result


def execute_chain(
    spec_dicts: Sequence[dict[str, Any]],
    checkpoint_dirs: Sequence[str | None],
    checkpoint_interval_s: float = 300.0,
    progress: Callable[[str], None] | None = None,
) -> list[dict[str, Any]]:
    """Run specs one after another in this process; later runs start from an earlier one's normal phase.

    Every spec must have the same normal_phase_key. Each finished run's result is also kept in its
    checkpoint folder (result.json), so a chain that is stopped and started again skips it.
    """
    torch.set_num_threads(1)
    specs = [RunSpec.from_dict(values) for values in spec_dicts]
    if len({spec.normal_phase_key for spec in specs}) > 1:
        raise ValueError("a chain's runs must share their normal phase: " + ", ".join(spec.run_id for spec in specs))
    directories = [None if directory is None else Path(directory) for directory in checkpoint_dirs]
    report = progress or (lambda line: print(line, flush=True))
    results = []
    for index, (spec, directory) in enumerate(zip(specs, directories, strict=True)):
        result = _finished_result(spec, directory)
        if result is None:
            later = [(s, d) for s, d in zip(specs[index + 1:], directories[index + 1:]) if d is not None]
            result = _Run(spec, directory, checkpoint_interval_s, report, later).execute()
            if directory is not None:
                atomic_write_text(directory / "result.json", json.dumps(result))
        results.append(result)
    return results


def _finished_result(spec: RunSpec, directory: Path | None) -> dict[str, Any] | None:
    """The result a stopped chain left in the run's folder, if it is for this spec."""
    path = None if directory is None else directory / "result.json"
    if path is None or not path.is_file():
        return None
    try:
        result = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    return result if isinstance(result, dict) and result.get("spec") == spec.to_dict() else None
