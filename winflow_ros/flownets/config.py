"""WINFlowNetsConfig: every hyperparameter of the learning core in one validated, immutable dataclass.

The one source of every learning default: each field holds its default, what it accepts, its
section, one line of help and whether it is a probe/ablation (`probe`) or the method's. From it
come config/winflownets.yaml (defaults_yaml(), written by `python -m winflow_ros.nodes.policy_params`
with config/policy.yaml, tested equal) and the policy node's parameter declarations
(nodes/policy_params.py), so one check (here) guards every entry point: a bad value raises
ValueError naming the field and the allowed range, and nothing is built from it.
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

from winflow_ros.flownets.losses import FLOW_LOSSES, FLOW_REWARDS
from winflow_ros.flownets.networks import MATMUL_PRECISIONS
from winflow_ros.flownets.phases import VARIANTS

# Fields the agent reads at every update or action, so a running agent may take a new value
# (WINFlowNetsAgent.config = ...). The others shape networks, optimisers, buffers, seeds or phases.
RUNTIME_FIELDS = frozenset({
    "flow_reward", "reward_temperature", "sparse_reward_min", "flow_reward_scale", "flow_eps", "flow_actions",
    "flow_batch_episodes", "flow_updates_per_episode", "retrieval_batch_size", "retrieval_updates_per_episode",
    "flow_beta", "discount", "target_update_rate", "control_cost", "flow_batch", "flow_batch_size", "inflow_edges",
    "outflow_actions", "outflow_sampling", "outflow_local_actions", "outflow_local_width", "outflow_refine_actions", "flow_nstep",
    "flow_recency", "flow_recency_min",
    "flow_target_entropy", "flow_beta_lr", "candidate_actions", "greedy_refine_actions",
    "detector_min_ratio", "reaction", "adapt_steps", "adapt_recent_fraction", "adapt_recent_fraction_after", "adapt_share_follows_change", "adapt_target_rate", "adapt_retrieval_updates",
    "adapt_retrieval_recent_fraction", "adapt_stale_inflow", "adapt_sampling_temperature", "adapt_horizon_power",
    "adapt_flow_updates_per_episode", "adapt_flow_reset", "adapt_reset_min_change",
    "adapt_react_min_change",
})


FLOW_BATCHES = ("transitions", "episodes")
INFLOW_EDGES = ("retrieved", "observed", "per_edge")
OUTFLOW_SAMPLINGS = ("uniform", "stratified")
DETECTOR_SIGNALS = ("episode", "familiar", "local", "local_all", "local_sa")
STALE_INFLOWS = ("both", "observed", "retrieved", "familiar")
FLOW_RESETS = ("none", "last", "all")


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
        return f"{name} in {'(' if self.low_open or self.low is None else '['}{low}, {high}{']' if self.high is not None else ')'}"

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


# The sections of config/winflownets.yaml, in its order; every field names its own.
_METHOD_SEED = "method and seed"
_FLOW_REWARD = "flow reward R > 0 from the dense Reacher reward r"
_SAMPLING = "sampling"
_NETWORKS = "networks (ReLU MLPs)"
_OPTIMISATION = "optimisation (Adam)"
_DATA = "data and phases"
_FAULTS = 'fault detection on G\'s error (CUSUM) and the reaction to a detection (docs/learning.md, "Adapting to faults")'
SECTIONS = (_METHOD_SEED, _FLOW_REWARD, _SAMPLING, _NETWORKS, _OPTIMISATION, _DATA, _FAULTS)


def _field(default: Any, rule: _Rule, *, section: str, help: str, probe: bool = False) -> Any:  # noqa: A002
    """A config field: its default, what it accepts, its YAML section, one line of help, and whether it is a probe.

    probe=True marks a probe or ablation (docs/learning.md says what each measured): its default
    leaves the method as it is; config/winflownets.yaml lists these apart from the method's fields.
    """
    return dataclasses.field(default=default, metadata={"rule": rule, "section": section, "help": help, "probe": probe})


def _int(default: int, low: int, high: int | None = None, **meta: Any) -> Any:
    return _field(default, _Rule(int, low, high), **meta)


def _positive(default: float, high: float | None = None, **meta: Any) -> Any:
    return _field(default, _Rule(float, 0.0, high, low_open=True), **meta)


@dataclasses.dataclass(frozen=True)
class WINFlowNetsConfig:
    """Hyperparameters of WINFlowNets and its variants; see docs/learning.md for what each one does and why."""

    variant: str = _field("winflownets", _Rule(str, choices=VARIANTS), section=_METHOD_SEED,
        help="winflownets | cflownets | winflownets_v1 | winflownets_v2")
    seed: int = _int(0, 0, 2**31 - 1, section=_METHOD_SEED,
        help="seeds network initialisation, action sampling and replay sampling")

    flow_reward: str = _field("exp_return", _Rule(str, choices=FLOW_REWARDS), section=_FLOW_REWARD,
        help="exp_return: R(tau) = exp(flow_beta * discounted return) | exp_dense | sparse_terminal")
    flow_beta: float = _positive(100.0, section=_FLOW_REWARD,
        help="exp_return: inverse temperature; log F = flow_beta * F's output (reward units)")
    flow_beta_tuning: bool = _field(False, _Rule(bool), section=_FLOW_REWARD, probe=True,
        help="exp_return: tune beta (from flow_beta) to flow_target_entropy of the sampler, as SAC tunes its temperature")
    flow_target_entropy: float = _field(-1.0, _Rule(float, None, math.log(2.0)), section=_FLOW_REWARD, probe=True,
        help="flow_beta_tuning: the sampler's differential entropy per action dimension, nats (SAC: -1; uniform: log 2)")
    flow_beta_lr: float = _positive(3e-4, 1.0, section=_FLOW_REWARD, probe=True,
        help="flow_beta_tuning: step on log beta per env step and nat of entropy above the target")
    discount: float = _positive(0.95, 1.0, section=_FLOW_REWARD,
        help="exp_return: gamma; < 1 bootstraps through the 50-step time limit (0.95, not SAC's 0.99: docs/learning.md, \"The discount\")")
    target_update_rate: float = _positive(0.005, 1.0, section=_FLOW_REWARD,
        help="exp_return: Polyak rate of the copy of F that gives the outflow")
    control_cost: float = _field(1.0, _Rule(float, 0.0), section=_FLOW_REWARD,
        help="exp_return: edge reward of a retrieved parent, -distance - control_cost |u|^2")
    inflow_edges: str = _field("retrieved", _Rule(str, choices=INFLOW_EDGES), section=_FLOW_REWARD, probe=True,
        help="exp_return: observed edge + G's K parents in one inflow | observed (no G) | per_edge")
    reward_temperature: float = _positive(0.1, section=_FLOW_REWARD,
        help="exp_dense: R = exp(r / reward_temperature) per step (additive flows)")
    sparse_reward_min: float = _positive(0.01, 1.0, section=_FLOW_REWARD,
        help="sparse_terminal: R = max(1 - final distance, sparse_reward_min)")
    flow_reward_scale: float = _positive(1.0, section=_FLOW_REWARD,
        help="exp_dense, sparse_terminal: lambda = flow_reward_scale * (flow_actions + 1)")
    flow_eps: float = _positive(1.0, section=_FLOW_REWARD,
        help="exp_dense, sparse_terminal: epsilon in log(eps + ...) of inflow and outflow")

    candidate_actions: int = _int(1000, 1, 1_000_000, section=_SAMPLING,
        help="M: uniform candidates per action selection")
    greedy_refine_actions: int = _int(0, 0, 1_000_000, section=_SAMPLING, probe=True,
        help="greedy actions: this many more candidates in a box of one candidate spacing around the argmax (0: none)")
    greedy_average_rate: float = _field(0.0, _Rule(float, 0.0, 1.0), section=_SAMPLING, probe=True,
        help="greedy actions from an average of F's weights, rate max(this, 1/n) per F update (0: from F)")
    flow_actions: int = _int(4, 1, 100_000, section=_SAMPLING,
        help="K: uniform actions per state in the flow-matching loss (exp_return: G parents)")
    outflow_actions: int = _int(32, 1, 100_000, section=_SAMPLING,
        help="exp_return: uniform child actions per state in the outflow")
    outflow_sampling: str = _field("uniform", _Rule(str, choices=OUTFLOW_SAMPLINGS), section=_SAMPLING, probe=True,
        help="exp_return: child actions independent | stratified (one in each cell of a grid of outflow_actions cells)")
    outflow_local_actions: int = _int(0, 0, 100_000, section=_SAMPLING, probe=True,
        help="exp_return: child actions drawn near a_{t+1}, importance-sampled (0: a_{t+1} is one edge)")
    outflow_local_width: float = _positive(0.2, 2.0, section=_SAMPLING, probe=True,
        help="exp_return: half-width of the box around a_{t+1} they are drawn in")
    outflow_refine_actions: int = _int(0, 0, 100_000, section=_SAMPLING, probe=True,
        help="exp_return: child actions in the box around the best child found (a local search for the max)")

    flow_hidden: int = _int(128, 1, 65_536, section=_NETWORKS,
        help="units per hidden layer of F")
    flow_layers: int = _int(2, 1, 16, section=_NETWORKS,
        help="hidden layers of F")
    flow_heads: int = _int(1, 1, 16, section=_NETWORKS, probe=True,
        help="exp_return: members of F; the flow is their minimum (2: clipped double estimates)")
    flow_layer_norm: bool = _field(True, _Rule(bool), section=_NETWORKS,
        help="LayerNorm before every ReLU of F (with twice the learning rate: docs/learning.md, issue 16)")
    flow_weight_projection: bool = _field(False, _Rule(bool), section=_NETWORKS, probe=True,
        help="flow_layer_norm: after each F update, every layer feeding a LayerNorm back to its initial norm")
    retrieval_hidden: int = _int(128, 1, 65_536, section=_NETWORKS,
        help="units per hidden layer of G")
    retrieval_layers: int = _int(3, 1, 16, section=_NETWORKS,
        help="hidden layers of G")
    matmul_precision: str = _field("auto", _Rule(str, choices=MATMUL_PRECISIONS), section=_NETWORKS,
        help="float32 matrix products: auto (bf16 where the CPU has native bf16, else ieee) | bf16 | ieee")

    flow_lr: float = _positive(2e-3, 1.0, section=_OPTIMISATION,
        help="Adam learning rate of F")
    retrieval_lr: float = _positive(3e-4, 1.0, section=_OPTIMISATION,
        help="Adam learning rate of G after the warm-up ramp")
    retrieval_lr_start: float = _positive(3e-5, 1.0, section=_OPTIMISATION,
        help="G's warm-up learning rate ramps linearly from here to retrieval_lr")
    flow_batch: str = _field("transitions", _Rule(str, choices=FLOW_BATCHES), section=_OPTIMISATION,
        help="transitions (uniform single steps) | episodes (whole trajectories, CFlowNets)")
    flow_batch_size: int = _int(256, 1, 1_000_000, section=_OPTIMISATION,
        help="transitions per flow update (flow_batch: transitions)")
    flow_batch_episodes: int = _int(4, 1, 100_000, section=_OPTIMISATION,
        help="trajectories per flow update (flow_batch: episodes)")
    flow_updates_per_episode: int = _int(50, 0, 10_000, section=_OPTIMISATION,
        help="F updates after each dual-phase episode")
    flow_nstep: int = _int(1, 1, 50, section=_OPTIMISATION, probe=True,
        help="exp_return: outflow of s' from n - 1 stored steps of its episode, then F's soft value")
    flow_recency: float = _positive(1.0, 1.0, section=_OPTIMISATION, probe=True,
        help="ERE's eta: F update k of K in an episode draws from the newest max(N eta^(1000 k / K), flow_recency_min) of N transitions (1: uniform)")
    flow_recency_min: int = _int(5_000, 1, section=_OPTIMISATION, probe=True,
        help="ERE's c_min: the smallest recent window of F's batches (flow_recency < 1)")
    retrieval_batch_size: int = _int(256, 1, 1_000_000, section=_OPTIMISATION,
        help="transitions per G update")
    retrieval_updates_per_episode: int = _int(10, 0, 10_000, section=_OPTIMISATION,
        help="G updates after each training episode")

    buffer_capacity: int = _int(1_000_000, 1, 100_000_000, section=_DATA,
        help="transitions per replay buffer")
    warmup_steps: int = _int(2_000, 0, section=_DATA,
        help="winflownets, winflownets_v2")
    pretrain_steps: int = _int(10_000, 1, section=_DATA,
        help="cflownets: uniform-action transitions for G's own data set")
    pretrain_updates: int = _int(2_000, 0, section=_DATA,
        help="cflownets: G updates before it is frozen")

    detector_threshold: float = _positive(8.0, section=_FAULTS,
        help="CUSUM threshold, in spreads of the log of the watched signal of a fresh episode")
    detector_drift: float = _positive(1.0, section=_FAULTS,
        help="CUSUM drift per episode, in spreads (below 3)")
    detector_min_spread: float = _positive(0.3, section=_FAULTS,
        help="floor of the CUSUM's spread estimate (log units; an unchanged arm's episodes vary at least this much)")
    detector_signal: str = _field("local_sa", _Rule(str, choices=DETECTOR_SIGNALS), section=_FAULTS,
        help="episode: G's error on the fresh episode; familiar: on its transitions where G has data; local: that against G's error on their stored neighbours; local_all: the same on every transition; local_sa: local with the neighbours found by the arm's input (s, a)")
    detector_min_share: float = _field(0.3, _Rule(float, 0.0, 1.0), section=_FAULTS,
        help="familiar, local, local_sa: episodes with a smaller share of familiar transitions are not tested")
    detector_min_ratio: float = _field(8.0, _Rule(float, 0.0, None), section=_FAULTS,
        help="local, local_all, local_sa: a rise none of whose episodes since the change point reaches this ratio is not a change (the test re-arms)")
    reaction: bool = _field(True, _Rule(bool), section=_FAULTS,
        help="react to a detection (false: detect only)")
    adapt_steps: int = _int(5_000, 0, 10_000_000, section=_FAULTS,
        help="env steps of reaction after a detection (0: none)")
    adapt_recent_fraction: float = _field(0.5, _Rule(float, 0.0, 1.0), section=_FAULTS,
        help="share of each F and G batch drawn from the transitions since the change")
    adapt_recent_fraction_after: float = _field(0.5, _Rule(float, 0.0, 1.0), section=_FAULTS,
        help="share of each F batch drawn from the transitions since the change after the reaction, until the next detection (0: uniform)")
    adapt_share_follows_change: bool = _field(False, _Rule(bool), section=_FAULTS, probe=True,
        help="scale adapt_recent_fraction_after by the share of the arm's transitions the change made G's model miss, measured at the detection (all under actuator damage, the steps at the new stop under reduced ROM)")
    adapt_target_rate: float = _positive(0.005, 1.0, section=_FAULTS,
        help="Polyak rate of F's outflow copy while reacting")
    adapt_retrieval_updates: int = _int(50, 0, 10_000, section=_FAULTS,
        help="G updates per episode while reacting (a short G warm-up on the new arm)")
    adapt_retrieval_recent_fraction: float = _field(0.5, _Rule(float, 0.0, 1.0), section=_FAULTS,
        help="share of each G batch drawn from the transitions since the change (1: only those, and F's older edges get parents from a G with no data there)")
    adapt_stale_inflow: str = _field("both", _Rule(str, choices=STALE_INFLOWS), section=_FAULTS, probe=True,
        help="from a detection on, F's inflow at steps from before the change: both (the observed edge and G's parents), observed (the observed edge only: G follows the arm since the change), retrieved (G's parents only), familiar (both where the step's child state lies near data since the change, else observed)")
    adapt_sampling_temperature: float = _field(1.0, _Rule(float, 1.0, 100.0), section=_FAULTS, probe=True,
        help="training actions drawn from softmax(beta F / this) while reacting (1: as always)")
    adapt_horizon_power: float = _field(0.5, _Rule(float, 0.0, 2.0), section=_FAULTS,
        help="from a reacting change detection on, until a reacting revert, F's discount is 1 - (1 - discount) * authority^this, authority the actuators' measured effect against the arm's before (a quarter of the torque: 0.975 at 0.95; 0: the discount throughout)")
    adapt_flow_updates_per_episode: int = _int(50, 0, 10_000, section=_FAULTS,
        help="F updates per episode while reacting")
    adapt_flow_reset: str = _field("last", _Rule(str, choices=FLOW_RESETS), section=_FAULTS,
        help="at a detection, re-initialise F (with its copies and Adam's moments): none, last (its output layer), all (every layer; the buffer and G are kept)")
    adapt_reset_min_change: float = _field(0.1, _Rule(float, 0.0, 1.0), section=_FAULTS,
        help="adapt_flow_reset only at a detection whose changed_share reaches this (later detections under reduced ROM measured 0.01-0.07: no change of the arm; first ones 0.23-0.42, actuator damage 0.81-0.96)")
    adapt_react_min_change: float = _field(0.1, _Rule(float, 0.0, 1.0), section=_FAULTS,
        help="a detection whose changed_share is below this is recorded but not reacted to: the reaction in progress, its change point and F stay as they were (0: every detection reacts)")

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            rule: _Rule = field.metadata["rule"]
            object.__setattr__(self, field.name, rule.check(field.name, getattr(self, field.name)))
        if self.detector_drift >= 3.0:
            raise ValueError(f"detector_drift must be below 3 (the CUSUM's z clip), got {self.detector_drift:g}")
        if not FLOW_LOSSES[self.flow_reward].soft and (self.flow_heads > 1 or self.flow_nstep > 1):
            raise ValueError("flow_heads > 1 and flow_nstep > 1 need flow_reward 'exp_return' (the soft flow-matching loss)")
        if self.flow_weight_projection and not self.flow_layer_norm:
            raise ValueError("flow_weight_projection needs flow_layer_norm (without it the scale of a layer is not free)")
        if self.outflow_refine_actions and self.outflow_local_actions:
            raise ValueError("outflow_refine_actions and outflow_local_actions exclude each other (two estimates of the soft value)")
        if self.flow_beta_tuning and not FLOW_LOSSES[self.flow_reward].soft:
            raise ValueError("flow_beta_tuning needs flow_reward 'exp_return' (flow_beta is its inverse temperature)")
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
    def method_fields(cls) -> tuple[str, ...]:
        """The method's fields, in declaration order (the others are probes and ablations)."""
        return tuple(field.name for field in dataclasses.fields(cls) if not field.metadata["probe"])

    @classmethod
    def probe_fields(cls) -> tuple[str, ...]:
        """The probe and ablation fields: their defaults leave the method as it is."""
        return tuple(field.name for field in dataclasses.fields(cls) if field.metadata["probe"])

    @classmethod
    def field_help(cls) -> dict[str, str]:
        """Field name -> its line of help (YAML comments, ROS parameter descriptions)."""
        return {field.name: field.metadata["help"] for field in dataclasses.fields(cls)}

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> WINFlowNetsConfig:
        """A config from a mapping of field values; unknown keys are refused (a typo must not be ignored)."""
        if not isinstance(values, Mapping):
            raise ValueError(f"config must be a mapping of field names to values, got {type(values).__name__}")
        values = _renamed(values)
        known = {field.name for field in dataclasses.fields(cls)}
        unknown = sorted(str(key) for key in values if key not in known)
        if unknown:
            raise ValueError(f"unknown config field(s): {', '.join(unknown)}; known fields: {', '.join(sorted(known))}")
        return cls(**values)

    @classmethod
    def from_stored(cls, values: Mapping[str, Any]) -> WINFlowNetsConfig:
        """The config of a stored agent (a checkpoint's to_dict): a field it lacks was added after it was written,
        so it takes the value the code had before that field (FORMER_DEFAULTS) where the default changed since."""
        if not isinstance(values, Mapping):
            raise ValueError(f"config must be a mapping of field names to values, got {type(values).__name__}")
        return cls.from_dict({**FORMER_DEFAULTS, **values})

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


# Fields added with one default and later given another: a checkpoint written before a field existed ran
# without it (flow_layer_norm: LayerNorm became the default on 25 Dec 2026).
FORMER_DEFAULTS: dict[str, Any] = {"flow_layer_norm": False}


def _renamed(values: Mapping[str, Any]) -> dict[str, Any]:
    """values with a field of an earlier name under its present one: checkpoints and run records written
    before the rename hold adapt_replace_stale_edges (a bool: G's parents only at stale steps, or both edges)."""
    values = dict(values)
    if isinstance(values.get("adapt_replace_stale_edges"), bool) and "adapt_stale_inflow" not in values:
        values["adapt_stale_inflow"] = "retrieved" if values.pop("adapt_replace_stale_edges") else "both"
    return values


def _yaml_value(value: Any) -> str:
    """A default as YAML that reads back as the same type: 3e-05 is written 0.00003 (YAML 1.1 reads 3e-05 as text)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        text = repr(value)
        return f"{value:.12f}".rstrip("0") if "e" in text else text
    return str(value)


def defaults_yaml() -> str:
    """The text of config/winflownets.yaml: every field's default and help, by section, the method's fields first."""
    fields = {field.name: field for field in dataclasses.fields(WINFlowNetsConfig)}
    lines = [
        "# WINFlowNets learning-core defaults: one plain mapping of WINFlowNetsConfig fields.",
        "# GENERATED from winflow_ros/flownets/config.py (the one source of these defaults) by",
        "# `python -m winflow_ros.nodes.policy_params`, which also makes config/policy.yaml; a test keeps them equal.",
        "# docs/learning.md says what each field does and why this value.",
    ]
    for title, names in (("the method", WINFlowNetsConfig.method_fields()),
                         ("probes and ablations: their defaults leave the method as it is", WINFlowNetsConfig.probe_fields())):
        lines += ["", f"# ==== {title} ===="]
        for section in SECTIONS:
            chosen = [fields[name] for name in names if fields[name].metadata["section"] == section]
            if chosen:
                lines += ["", f"# {section}"]
            for field in chosen:
                entry = f"{field.name}: {_yaml_value(field.default)}"
                lines.append(f"{entry:<31} # {field.metadata['help']}" if len(entry) < 31 else f"{entry}  # {field.metadata['help']}")
    return "\n".join(lines) + "\n"
