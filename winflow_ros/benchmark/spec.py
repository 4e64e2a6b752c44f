"""What a benchmark run is: its spec (method, condition, seed, budgets, evaluation) and its phases.

A run has one or two phases. `normal`: train on the intact arm for `normal_steps` env steps. A fault
condition (the paper's protocol) trains exactly that normal phase first, then switches the training
env and the evaluation env to the fault and keeps training the same learner - networks, optimisers
and replay buffer carried over - for `fault_steps` more env steps.

Step counting: `step` counts every training env step of the run (both phases); `phase_step` counts
from the start of the record's phase, so for a fault phase it is the number of env steps since the
switch. Each phase is evaluated at phase_step 0 (for the fault phase: the carried-over policy on the
broken arm before any fault training) and after every `eval_every` env steps. Metrics of a fault
condition use the fault phase only, on its phase_step axis.
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from typing import Any

import numpy as np

from sim_bridge.faults import FAULTS
from winflow_ros.env import task
from winflow_ros.flownets import VARIANTS, WINFlowNetsConfig

FLOWNET_METHODS: tuple[str, ...] = VARIANTS
SB3_METHODS: tuple[str, ...] = ("sac", "ppo", "ddpg", "sac_reaction")
# The method whose normal phase a method's is (they differ only in the fault phase).
NORMAL_PHASE_METHOD = {"sac_reaction": "sac"}
METHODS: tuple[str, ...] = FLOWNET_METHODS + SB3_METHODS
# The normal arm, and each one-effect fault of the catalogue (the paper's two).
CONDITION_FAULTS = {"normal": "none", **{name: name for name, effects in FAULTS.items() if len(effects) == 1}}
CONDITIONS: tuple[str, ...] = tuple(CONDITION_FAULTS)
EPISODE_STEPS = task.EPISODE_STEPS
DEFAULT_EVAL_EPISODES = 10
DEFAULT_EVAL_SEED = task.EVAL_SEED  # eval episode i resets with eval_seed + i: the same 10 targets for every run


@dataclass(frozen=True)
class Phase:
    """A stretch of training under one fault: env steps [start, end) of the run."""

    name: str   # "normal" or "fault"
    fault: str  # sim_bridge fault name
    start: int
    end: int


@dataclass(frozen=True)
class ReplayReaction:
    """A flow run's reaction, replayed by a learner without a detector: from each reacting detection's env step
    on, for `steps` env steps, `recent_fraction` of every batch comes from the transitions since its change
    point, then `recent_fraction_after` until the next detection; where the flow run re-initialised F's output
    layer (`resets`), the learner's output layers are re-initialised at that detection."""

    detections: tuple[tuple[int, int], ...]  # (env step of the detection, its estimated change step), in order
    steps: int               # the flow run's adapt_steps
    recent_fraction: float   # its adapt_recent_fraction
    source: str              # the flow run's run_id
    recent_fraction_after: float = 0.0  # its adapt_recent_fraction_after (0: uniform after a reaction, as before it existed)
    resets: tuple[str, ...] = ()        # per detection, its flow_reset (none, last, all); (): none

    def __post_init__(self) -> None:
        object.__setattr__(self, "detections", tuple(tuple(pair) for pair in self.detections))
        # no reset at any detection reads as none at all, as a reaction stored before resets existed
        object.__setattr__(self, "resets", tuple(self.resets) if set(self.resets) - {"none"} else ())
        if self.resets and (len(self.resets) != len(self.detections)
                            or not set(self.resets) <= {"none", "last", "all"}):
            raise ValueError(f"a reaction's resets are none, last or all, one per detection, got {self.resets!r}")
        for pair in self.detections:
            if len(pair) != 2 or not all(isinstance(v, int) and not isinstance(v, bool) for v in pair) \
                    or not 0 <= pair[1] <= pair[0]:
                raise ValueError(f"a reaction's detection is (env step, change step) with 0 <= change <= env step, "
                                 f"got {pair!r}")
        if [pair[0] for pair in self.detections] != sorted(pair[0] for pair in self.detections):
            raise ValueError("a reaction's detections must be in env-step order")
        if isinstance(self.steps, bool) or not isinstance(self.steps, int) or self.steps < 1:
            raise ValueError(f"a reaction's steps must be an integer >= 1, got {self.steps!r}")
        for name in ("recent_fraction", "recent_fraction_after"):
            value = getattr(self, name)
            if isinstance(value, bool) or not (isinstance(value, (int, float)) and 0.0 <= value <= 1.0):
                raise ValueError(f"a reaction's {name} must be in [0, 1], got {value!r}")

    def window(self, env_step: int) -> tuple[int, float] | None:
        """(where the recent window starts, the share of a batch drawn from it) for an update after env_step
        steps: the latest detection's change point, at recent_fraction for the updates after env steps
        detected + 1 ... detected + steps and at recent_fraction_after from then on; None before any
        detection and where that share is 0."""
        for detected, change in reversed(self.detections):
            if detected < env_step:
                share = self.recent_fraction if env_step <= detected + self.steps else self.recent_fraction_after
                return (change, share) if share > 0.0 else None
        return None

    @classmethod
    def from_detections(cls, detections: list[dict[str, Any]], config: dict[str, Any], source: str) -> ReplayReaction:
        """The reaction a flow run with `config` (its config's fields) made at `detections` (its detection records,
        those of the phase to replay): only the detections that started a reaction count (one below
        adapt_react_min_change left the reaction in progress as it was; records from before that field all reacted)."""
        reacting = [d for d in detections if d.get("reacted", True)]
        return cls(
            detections=tuple((int(d["env_step"]), int(d["change_step"])) for d in reacting),
            steps=int(config["adapt_steps"]), recent_fraction=float(config["adapt_recent_fraction"]), source=source,
            recent_fraction_after=float(config.get("adapt_recent_fraction_after", 0.0)),
            resets=tuple(str(d.get("flow_reset", "none")) for d in reacting),
        )

    @property
    def reset_steps(self) -> dict[int, str]:
        """{env step of a detection: what of F the flow run re-initialised there} where it did."""
        return {detected: reset for (detected, _), reset in zip(self.detections, self.resets) if reset != "none"}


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
    reaction: ReplayReaction | None = None  # sac_reaction only

    def __post_init__(self) -> None:
        if isinstance(self.reaction, dict):
            try:
                object.__setattr__(self, "reaction", ReplayReaction(**self.reaction))
            except TypeError as error:
                raise ValueError(f"a reaction has the fields detections, steps, recent_fraction, source (and "
                                 f"recent_fraction_after, resets): {error}") from None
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
        if (self.method == "sac_reaction") != (self.reaction is not None):
            raise ValueError(f"a reaction is required for sac_reaction and only for it (method {self.method!r})")
        if self.reaction is not None:
            if self.condition == "normal":
                raise ValueError("sac_reaction reacts to a fault: the normal condition has none")
            outside = [step for step, _ in self.reaction.detections if not self.normal_steps <= step <= self.total_steps]
            if outside:
                raise ValueError(f"the reaction's detections must fall in the fault phase "
                                 f"[{self.normal_steps}, {self.total_steps}], got {outside}")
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
        shared = {key: value for key, value in self.to_dict().items()
                  if key not in ("condition", "fault_steps", "reaction")}
        shared["method"] = NORMAL_PHASE_METHOD.get(self.method, self.method)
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
        """The spec as JSON holds it: no `reaction` key where there is none, and no lasting share or resets in a
        reaction without them, as in specs stored before those existed."""
        values = json.loads(json.dumps(dataclasses.asdict(self)))
        if values["reaction"] is None:
            del values["reaction"]
        else:
            for name, before in (("recent_fraction_after", 0.0), ("resets", [])):
                if values["reaction"][name] == before:
                    del values["reaction"][name]
        return values

    def matches(self, stored: Any) -> bool:
        """Whether a stored spec (a checkpoint's or a completed run's) is this run's.

        A probe field (WINFlowNetsConfig.probe_fields) missing from the stored flownets_config counts at
        its default: a probe's default leaves the method as it is, so a probe added to the code after a
        run started neither restarts it on resume nor redoes it when complete. A missing method field
        still makes it another run (a new method field may change what the method does).
        """
        if not isinstance(stored, dict):
            return False
        config = stored.get("flownets_config")
        if isinstance(config, dict) and self.flownets_config is not None:
            defaults = WINFlowNetsConfig().to_dict()
            missing = {name: defaults[name] for name in WINFlowNetsConfig.probe_fields() if name not in config}
            stored = {**stored, "flownets_config": {**config, **missing}}
        return stored == self.to_dict()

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


