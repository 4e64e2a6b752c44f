"""What analysis reads from a bag: its episodes, fault events and detections as typed records (no ROS).

The records are placed on the bag's one time line (winflow_ros.analysis.timeline) and gathered per bag
in a RunLog (winflow_ros.analysis.bag_reader.read_bag). Act-only episodes (`"training": false`: argmax
of F, nothing stored, counters frozen) are no training and no evaluation: they are counted, reported
and drawn apart.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from winflow_common.graph import ADAPTATION, EPISODES, FAULT_EVENTS

EPISODE_TOPIC = EPISODES.name
FAULT_TOPIC = FAULT_EVENTS.name
ADAPTATION_TOPIC = ADAPTATION.name
STRING_TYPE = "std_msgs/msg/String"


class BagError(Exception):
    """The bag cannot be read or holds no learning data; the message says why."""


@dataclass(frozen=True)
class Episode:
    """One `learning/episode` record; `time` is its wall-clock time (s)."""

    index: int
    env_steps: int
    ret: float
    phase: str
    time: float
    losses: dict[str, float] = field(default_factory=dict)
    buffer_size: int | None = None
    evaluation: bool = False  # deterministic (argmax of F), not trained on
    training: bool = True  # False: an act-only episode (the policy's `training` parameter off)
    agent_env_steps: int | None = None  # the record's own counter (env_steps is the bag's monotone axis)
    evaluation_round: int | None = None  # an evaluation episode's round (fixed targets); None in older bags
    spread: float = 0.0  # an evaluation round's std over its episodes (its ret is their mean)
    sim_time: float | None = None
    position: float = 0.0  # place on the bag's one time line (place_on_timeline): sim time, else wall time


@dataclass(frozen=True)
class Restart:
    """A point where the policy's counters went back: it restarted, fresh or from an older checkpoint."""

    time: float
    env_steps: int  # bag axis where the restarted agent goes on
    from_agent_steps: int
    to_agent_steps: int  # the restarted agent's counter at its start


@dataclass(frozen=True)
class FaultEvent:
    """One `fault_events` record; `time` is its wall-clock time (s)."""

    fault: str
    settings: dict
    time: float
    sim_time: float | None
    position: float = 0.0  # place on the bag's one time line, comparable with Episode.position


@dataclass(frozen=True)
class Detection:
    """One `learning/adaptation` record: a change of the arm the policy detected."""

    kind: str  # "change" or "revert"
    env_steps: int  # the agent's env steps at the detection, on the bag's env-step axis
    change_step: int
    time: float
    sim_time: float | None = None
    position: float = 0.0
    changed_share: float | None = None  # of the arm's transitions since the change (None: not measured)
    flow_reset: str = "none"  # what of F the reaction re-initialised: none, last, all
    authority: float | None = None  # the actuators' effect since the change against before (None: not measured)


@dataclass(frozen=True)
class RunLog:
    """What a bag says about one training run."""

    bag: Path
    episodes: list[Episode]  # training and evaluation, in time order; cflownets pretrain episodes are only counted
    fault_events: list[FaultEvent]
    skipped_records: int
    pretrain_episodes: int = 0
    restarts: list[Restart] = field(default_factory=list)
    detections: list[Detection] = field(default_factory=list)
    recovery: str | None = None  # what bag_repair recovered, when the bag was not closed
    timeline: str = "sim time"  # what orders the records: "sim time", or "wall time" for bags without sim times

    @property
    def training_episodes(self) -> list[Episode]:
        return [e for e in self.episodes if not e.evaluation and e.training]

    @property
    def evaluation_episodes(self) -> list[Episode]:
        return [e for e in self.episodes if e.evaluation]

    @property
    def act_only_episodes(self) -> list[Episode]:
        return [e for e in self.episodes if not e.training]
