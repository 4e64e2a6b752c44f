"""WINFlowNetsConfig: every hyperparameter of the learning core in one validated, immutable dataclass.

The policy node's ROS parameters and config/winflownets.yaml carry exactly these fields, so one
check (here) guards all three entry points: a bad value raises ValueError naming the field and the
allowed range, and nothing is built from it.
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from winflow_ros.flownets.networks import MATMUL_PRECISIONS

# Fields the agent reads at every update or action, so a running agent may take a new value
# (WINFlowNetsAgent.config = ...). The others shape networks, optimisers, buffers, seeds or phases.
RUNTIME_FIELDS = frozenset({
    "flow_reward", "reward_temperature", "sparse_reward_min", "flow_reward_scale", "flow_eps", "flow_actions",
    "flow_batch_episodes", "flow_updates_per_episode", "retrieval_batch_size", "retrieval_updates_per_episode",
    "flow_beta", "discount", "target_update_rate", "control_cost", "flow_batch", "flow_batch_size", "inflow_edges",
    "outflow_actions", "outflow_local_actions", "outflow_local_width", "outflow_refine_actions", "flow_nstep",
    "reaction", "adapt_steps", "adapt_recent_fraction", "adapt_target_rate", "adapt_retrieval_updates",
    "adapt_retrieval_recent_fraction", "adapt_replace_stale_edges", "adapt_sampling_temperature",
    "adapt_flow_updates_per_episode",
})


@dataclass(frozen=True)
class Variant:
    """What sets a variant apart (docs/learning.md, "Variants"); the agent reads nothing else of its name."""

    first_phase: str  # "warmup" (uniform actions, G alone), "dual" (F and G from the first step) or "pretrain"
    separate_retrieval_buffer: bool  # G trains from a buffer of its own, not F's
    warmup_feeds_retrieval_only: bool  # warm-up transitions go to G's buffer (and the dual ones to F's)
    description: str


VARIANT_TABLE: dict[str, Variant] = {
    "winflownets": Variant("warmup", False, False, "warm-up, then F and G train together from one shared buffer"),
    "cflownets": Variant("pretrain", True, False,
                         "G pretrained on a data set of its own, then frozen; F trains from its own buffer"),
    "winflownets_v1": Variant("dual", False, False, "no warm-up: F and G train together from the first step"),
    "winflownets_v2": Variant("warmup", True, True, "G trains on the warm-up buffer only, F on the dual-phase one"),
}
VARIANTS = tuple(VARIANT_TABLE)
FLOW_REWARDS = ("exp_return", "sparse_terminal", "exp_dense")
FLOW_BATCHES = ("transitions", "episodes")
INFLOW_EDGES = ("retrieved", "observed", "per_edge")


@dataclasses.dataclass(frozen=True)
class _Rule:
    """What a field accepts: a type plus either an inclusive/exclusive numeric range or a set of choices."""

    kind: type
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    choices: tuple[str, ...] = ()

    def describe(self) -> str:
        if self.choices:
            return "one of " + ", ".join(repr(choice) for choice in self.choices)
        if self.kind is bool:
            return "a bool"
        name = "an int" if self.kind is int else "a float"
        number = "{:d}" if self.kind is int else "{:g}"
        low = "-inf" if self.low is None else number.format(self.low)
        high = "inf" if self.high is None else number.format(self.high)
        return f"{name} in {'(' if self.low_open else '['}{low}, {high}{']' if self.high is not None else ')'}"

    def check(self, name: str, value: Any) -> Any:
        """The value in its canonical type (an int is accepted for a float), or ValueError naming the field."""
        if self.choices:
            if not isinstance(value, str) or value not in self.choices:
                raise ValueError(f"{name} must be {self.describe()}, got {value!r}")
            return value
        if self.kind is bool:
            if not isinstance(value, bool):
                raise ValueError(f"{name} must be {self.describe()}, got {value!r}")
            return value
        numeric_types = (int,) if self.kind is int else (int, float)
        if isinstance(value, bool) or not isinstance(value, numeric_types):
            raise ValueError(f"{name} must be {self.describe()}, got {value!r} ({type(value).__name__})")
        value = self.kind(value)
        if isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f"{name} must be {self.describe()}, got {value!r}")
        below = self.low is not None and (value <= self.low if self.low_open else value < self.low)
        above = self.high is not None and value > self.high
        if below or above:
            raise ValueError(f"{name} must be {self.describe()}, got {value!r}")
        return value


def _field(default: Any, rule: _Rule) -> Any:
    return dataclasses.field(default=default, metadata={"rule": rule})


def _int(default: int, low: int, high: int | None = None) -> Any:
    return _field(default, _Rule(int, low, high))


def _positive(default: float, high: float | None = None) -> Any:
    return _field(default, _Rule(float, 0.0, high, low_open=True))


@dataclasses.dataclass(frozen=True)
class WINFlowNetsConfig:
    """Hyperparameters of WINFlowNets and its variants; see docs/learning.md for what each one does and why."""

    # Which method and which seed.
    variant: str = _field("winflownets", _Rule(str, choices=VARIANTS))
    seed: int = _int(0, 0, 2**31 - 1)

    # Flow reward R > 0 from the dense Reacher reward.
    flow_reward: str = _field("exp_return", _Rule(str, choices=FLOW_REWARDS))
    flow_beta: float = _positive(100.0)           # exp_return: R(tau) = exp(flow_beta * discounted return)
    discount: float = _positive(0.99, 1.0)       # exp_return: gamma of the discounted return
    target_update_rate: float = _positive(0.005, 1.0)  # exp_return: Polyak rate of F's outflow-side copy
    control_cost: float = _field(1.0, _Rule(float, 0.0))  # exp_return: r = -distance - control_cost |a|^2
    inflow_edges: str = _field("retrieved", _Rule(str, choices=INFLOW_EDGES))  # exp_return: the inflow's parents
    reward_temperature: float = _positive(0.1)   # exp_dense: R = exp(r / reward_temperature)
    sparse_reward_min: float = _positive(0.01, 1.0)  # sparse_terminal: R = max(1 - distance, sparse_reward_min)
    flow_reward_scale: float = _positive(1.0)    # lambda = flow_reward_scale * (flow_actions + 1)
    flow_eps: float = _positive(1.0)             # epsilon inside both logs of the flow-matching loss

    # Sampling.
    candidate_actions: int = _int(1000, 1, 1_000_000)   # M: candidates per action selection
    flow_actions: int = _int(4, 1, 100_000)            # K: uniform actions per state in the loss (exp_return: parents)
    outflow_actions: int = _int(32, 1, 100_000)          # exp_return: uniform child actions of the outflow
    outflow_local_actions: int = _int(0, 0, 100_000)    # exp_return: child actions near a_{t+1} (importance sampled)
    outflow_local_width: float = _positive(0.2, 2.0)    # exp_return: half-width of the local boxes (local, refine)
    outflow_refine_actions: int = _int(0, 0, 100_000)   # exp_return: child actions near the best child found

    # Networks (ReLU MLPs).
    flow_hidden: int = _int(128, 1, 65_536)
    flow_layers: int = _int(2, 1, 16)
    flow_heads: int = _int(1, 1, 16)                # exp_return: F as an ensemble whose minimum is the flow (1: one F)
    flow_layer_norm: bool = _field(False, _Rule(bool))  # LayerNorm before every ReLU of F
    retrieval_hidden: int = _int(128, 1, 65_536)
    retrieval_layers: int = _int(3, 1, 16)
    matmul_precision: str = _field("auto", _Rule(str, choices=MATMUL_PRECISIONS))  # networks.matmul_precision

    # Optimisation (Adam).
    flow_lr: float = _positive(1e-3, 1.0)
    retrieval_lr: float = _positive(3e-4, 1.0)
    retrieval_lr_start: float = _positive(3e-5, 1.0)    # first warm-up learning rate of G, ramped to retrieval_lr
    flow_batch: str = _field("transitions", _Rule(str, choices=FLOW_BATCHES))  # what a flow update samples
    flow_batch_size: int = _int(256, 1, 1_000_000)    # transitions per flow update (flow_batch: transitions)
    flow_batch_episodes: int = _int(4, 1, 100_000)     # trajectories per flow update (flow_batch: episodes)
    flow_updates_per_episode: int = _int(50, 0, 10_000)
    flow_nstep: int = _int(1, 1, 50)                  # exp_return, transitions: n-step outflow over the stored episode
    retrieval_batch_size: int = _int(256, 1, 1_000_000)
    retrieval_updates_per_episode: int = _int(10, 0, 10_000)

    # Data and phases.
    buffer_capacity: int = _int(1_000_000, 1, 100_000_000)  # transitions per replay buffer
    warmup_steps: int = _int(2_000, 0)                     # winflownets, winflownets_v2
    pretrain_steps: int = _int(10_000, 1)                   # cflownets: uniform transitions for G's data set
    pretrain_updates: int = _int(2_000, 0)                  # cflownets: G updates before freezing it

    # Fault detection and the reaction to it (adaptation.py; docs/learning.md, "Adapting to faults").
    detector_threshold: float = _positive(8.0)     # CUSUM threshold h, in spreads of log G error
    detector_drift: float = _positive(1.0)         # CUSUM drift k, in spreads (must stay below 3, the z clip)
    reaction: bool = _field(True, _Rule(bool))     # react to a detection (False: detect only)
    adapt_steps: int = _int(5_000, 0, 10_000_000)  # env steps of reaction after a detection (0: none)
    adapt_recent_fraction: float = _field(0.5, _Rule(float, 0.0, 1.0))  # batch share from since the change
    adapt_target_rate: float = _positive(0.005, 1.0)  # Polyak rate of F's outflow copy while reacting
    adapt_retrieval_updates: int = _int(50, 0, 10_000)  # G updates per episode while reacting
    adapt_retrieval_recent_fraction: float = _field(1.0, _Rule(float, 0.0, 1.0))  # G's batch share from since the change
    adapt_replace_stale_edges: bool = _field(False, _Rule(bool))  # stale steps: G's parents, not the observed edge
    adapt_sampling_temperature: float = _field(1.0, _Rule(float, 1.0, 100.0))  # training actions' softmax temperature while reacting
    adapt_flow_updates_per_episode: int = _int(50, 0, 10_000)  # F updates per episode while reacting

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            rule: _Rule = field.metadata["rule"]
            object.__setattr__(self, field.name, rule.check(field.name, getattr(self, field.name)))
        if self.detector_drift >= 3.0:
            raise ValueError(f"detector_drift must be below 3 (the CUSUM's z clip), got {self.detector_drift:g}")
        if self.flow_reward != "exp_return" and (self.flow_heads > 1 or self.flow_nstep > 1):
            raise ValueError("flow_heads > 1 and flow_nstep > 1 need flow_reward 'exp_return' (the soft flow-matching loss)")
        if self.outflow_refine_actions and self.outflow_local_actions:
            raise ValueError("outflow_refine_actions and outflow_local_actions exclude each other (two estimates of the soft value)")
        if self.flow_nstep > 1 and self.flow_batch != "transitions":
            raise ValueError("flow_nstep > 1 needs flow_batch 'transitions'")
        if self.retrieval_lr_start > self.retrieval_lr:
            raise ValueError(
                f"retrieval_lr_start must be at most retrieval_lr ({self.retrieval_lr:g}), got {self.retrieval_lr_start:g}"
            )

    @classmethod
    def field_rules(cls) -> dict[str, str]:
        """Field name -> the allowed values in words (for ROS parameter descriptors and docs)."""
        return {field.name: field.metadata["rule"].describe() for field in dataclasses.fields(cls)}

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> WINFlowNetsConfig:
        """A config from a mapping of field values; unknown keys are refused (a typo must not be ignored)."""
        if not isinstance(values, Mapping):
            raise ValueError(f"config must be a mapping of field names to values, got {type(values).__name__}")
        known = {field.name for field in dataclasses.fields(cls)}
        unknown = sorted(str(key) for key in values if key not in known)
        if unknown:
            raise ValueError(f"unknown config field(s): {', '.join(unknown)}; known fields: {', '.join(sorted(known))}")
        return cls(**values)

    @classmethod
    def from_yaml(cls, path: str | Path) -> WINFlowNetsConfig:
        """A config from a YAML file holding one mapping of field values (missing fields keep their defaults)."""
        with open(path, encoding="utf-8") as stream:
            try:
                values = yaml.safe_load(stream)
            except yaml.YAMLError as error:
                raise ValueError(f"{path}: not valid YAML: {error}") from None
        try:
            return cls.from_dict({} if values is None else values)
        except ValueError as error:
            raise ValueError(f"{path}: {error}") from None

    def to_dict(self) -> dict[str, Any]:
        """Field name -> value (plain str/int/float), the inverse of from_dict."""
        return dataclasses.asdict(self)

    def replace(self, **changes: Any) -> WINFlowNetsConfig:
        """A validated copy with some fields changed (unknown names refused)."""
        return self.from_dict({**self.to_dict(), **changes})
