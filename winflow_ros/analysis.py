"""Bag -> learning-curve PNG + markdown report (rosbags + matplotlib, no rclpy).

Reads any rosbag2 bag (MCAP or sqlite3; the recorder's or one from `ros2 bag record`) holding
`learning/episode` (std_msgs/String JSON, one per episode) and, if present, `fault_events`
(std_msgs/String JSON, one per fault switch). Episodes, fault events and detections are put on one
time line by sim time, which every record carries (an episode's is that of its last state, a fault
event's the sim clock when the sim applied it): an episode stamped after its end-of-episode
training still ends before a switch applied during that training. A sim that restarts starts its
clock anew, so the time line is made of sim runs, one after the other: a new run begins where the
episodes' sim time goes back; a fault event or detection belongs to the run of the last episode
published before it (its `wall_time`), or to the next run when its sim time is more than
RUN_LAG s below that episode's (the sim restarted and the fault was applied again before the new
run's first episode ended). Bags whose episodes lack sim times (older ones) fall back to wall-clock
time (a record's `wall_time`, else the bag's receive time). A fault's env step is the env steps of
the last training episode that ended at or before the switch.

A bag whose writer was killed (no metadata.yaml, or an unclosed storage file) is first recovered by
winflow_ros.bags.bag_repair into `<out>/recovered_bag` (the bag itself is not changed), and the report
says what was recovered.

Restarts: a policy that restarts (fresh, or resumed from a checkpoint older than its last episode)
sends counters that go back. The env-step axis stays monotone: the restarted agent's steps continue
from where the bag's last episode before the restart ended, and the report lists each restart.
Act-only episodes (`"training": false`: argmax of F, nothing stored, counters frozen) are no
training and no evaluation: they are counted, reported and drawn apart.

Recovery after a fault switch (docs/policy.md): with W = `window` episodes, the arm has recovered at
the first post-switch episode from which on every mean of W consecutive post-switch returns stays at
or above the threshold R - tolerance * (R - Z) (R - tolerance * |R| when R is at or below the
zero-torque level Z, task.ZERO_TORQUE_RETURN): benchmark.metrics.steps_to_recover, the benchmark's
definition. R, the reference level, is what a fresh learner reaches on that broken arm
(benchmark.reference) after a switch into a fault, and the level before the first fault after a
repair; a damaged arm can never reach its intact level again, so that level says nothing about a
fault. Steps to recover = env steps at the end of that episode minus env steps at the switch; 'not
recovered' if that never happens before the next switch or the end of the bag. An episode counts as
post-switch if it ended after the switch.

Detections: the policy's fault monitor publishes each change it detects on `learning/adaptation`;
the report gives each switch's detection delay (env steps from the switch to the first detection
after it) and counts detections before the first switch as false alarms.

Series: the policy node runs an evaluation episode (argmax of F, not stored or trained on,
`"evaluation": true`) every `eval_every_episodes` dual-phase episodes; training episodes sample
actions in proportion to exp F and so sit near the random-policy level. The before/after figures,
the recovery and the final performance use the evaluation episodes when the bag has any, else the
training episodes; the report says which. The curve shows both.
"""
from __future__ import annotations

import argparse
import bisect
import dataclasses
import json
import math
import shutil
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from winflow_common.atomic_file import atomic_write_bytes
from winflow_common.graph import ADAPTATION, EPISODES, FAULT_EVENTS, AdaptationRecord, EpisodeRecord, FaultEventRecord, RecordError
from winflow_ros.env import task
from winflow_ros.benchmark import metrics
from winflow_ros.benchmark.reference import FRESH_LEARNER_LEVELS

EPISODE_TOPIC = EPISODES.name
FAULT_TOPIC = FAULT_EVENTS.name
ADAPTATION_TOPIC = ADAPTATION.name
STRING_TYPE = "std_msgs/msg/String"
PHASE_COLOURS = {"pretrain": "#d9d9d9", "warmup": "#fde0c5", "dual": "#d4e8d4"}
CURVE_PNG = "learning_curve.png"
REPORT_MD = "report.md"
SUMMARY_JSON = "summary.json"
SAMPLED_EPISODES = 20  # training episodes (actions sampled from F) averaged for the sampled return
RECOVERED_BAG = "recovered_bag"  # analyze's copy of an unclosed bag, in its output folder
RUN_LAG = 0.5  # s of sim time a fault event may lag the episode published before it (the injector's clock)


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


@dataclass(frozen=True)
class FaultReport:
    """Performance around one fault switch (returns are dense Reacher returns)."""

    event: FaultEvent
    env_steps: int
    pre_mean: float | None
    pre_std: float | None
    pre_count: int
    post_first_mean: float | None
    post_first_count: int
    segment_last_mean: float | None
    segment_last_count: int
    post_count: int
    reference: float | None  # the level recovery is measured against (fresh learner on this fault, or pre-fault)
    reference_kind: str | None  # "fresh learner" (a fault), "pre-fault" (a repair) or None (no level known)
    threshold: float | None  # the return the post-switch moving average must reach and keep to count as recovered
    steps_to_recover: int | None
    detection_step: int | None = None  # the policy's first detection after the switch (env steps), if any
    detection_delay: int | None = None


@dataclass(frozen=True)
class Summary:
    """Everything the report states, computed from a RunLog."""

    phases: list[tuple[str, int, int]]
    faults: list[FaultReport]
    final_mean: float
    final_std: float
    final_count: int
    window: int
    tolerance: float
    series: str  # "evaluation" or "training": the episodes the figures are computed from
    false_alarms: int = 0  # detections before the first fault switch
    unit: str = "episodes"  # what window and final_count count: "episodes", or "rounds" (evaluation rounds' means)
    training_window: int = 10  # episodes of the training returns' moving average (the window asked for)


def _match(topic: str, name: str) -> bool:
    """True for `/name` and for `name` under any namespace (`/ns/name`)."""
    return topic == f"/{name}" or topic.endswith(f"/{name}")


def read_bag(bag: Path) -> RunLog:
    """Episode records and fault events of a bag; BagError if it is unreadable or has no episodes."""
    from rosbags.highlevel import AnyReader, AnyReaderError
    from rosbags.rosbag2 import ReaderError
    from rosbags.typesys import Stores, get_typestore

    bag = Path(bag)
    if not bag.exists():
        raise BagError(f"{bag}: no such bag")
    episodes: list[Episode] = []
    events: list[FaultEvent] = []
    detections: list[Detection] = []
    received: list[Episode | FaultEvent | Detection] = []  # in the bag's (receive) order
    skipped = 0
    try:
        with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
            topics = sorted({c.topic for c in reader.connections})
            episode_conns = [c for c in reader.connections if _match(c.topic, EPISODE_TOPIC)]
            if not episode_conns:
                raise BagError(f"{bag}: no {EPISODE_TOPIC} topic, so no learning curve (topics: {topics})")
            if len({c.topic for c in episode_conns}) > 1:
                raise BagError(f"{bag}: several {EPISODE_TOPIC} topics {sorted({c.topic for c in episode_conns})}")
            fault_conns = [c for c in reader.connections if _match(c.topic, FAULT_TOPIC)]
            adaptation_conns = [c for c in reader.connections if _match(c.topic, ADAPTATION_TOPIC)]
            for conn in episode_conns + fault_conns + adaptation_conns:
                if conn.msgtype != STRING_TYPE:
                    raise BagError(f"{bag}: {conn.topic} has type {conn.msgtype}, expected {STRING_TYPE}")
            for conn, timestamp, raw in reader.messages(connections=episode_conns + fault_conns + adaptation_conns):
                text = reader.deserialize(raw, conn.msgtype).data
                receive_time = timestamp * 1e-9
                parse = (_episode if conn in episode_conns else _fault_event if conn in fault_conns
                         else _detection)
                record = parse(text, receive_time)
                if record is not None:
                    received.append(record)
                if record is None:
                    skipped += 1
                elif isinstance(record, Episode):
                    episodes.append(record)
                elif isinstance(record, Detection):
                    detections.append(record)
                else:
                    events.append(record)
    except BagError:
        raise
    except (AnyReaderError, ReaderError) as error:
        hint = "; it was not closed (a killed recorder?): `reindex` recovers it" if _unclosed(bag) else ""
        raise BagError(f"{bag}: not a readable rosbag2 bag: {error}{hint}") from None
    except Exception as error:  # noqa: BLE001 - a damaged storage file fails deep in sqlite/mcap code
        raise BagError(f"{bag}: damaged bag ({type(error).__name__}: {error})") from None
    # A latched topic is sent again to a recorder that restarts: the same record twice is one.
    seen: set[tuple] = set()
    received = [r for r in received if not (_identity(r) in seen or seen.add(_identity(r)))]
    positions, timeline = place_on_timeline(received)
    placed_records = [dataclasses.replace(r, position=p) for r, p in zip(received, positions)]
    episodes = [r for r in placed_records if isinstance(r, Episode)]
    events = sorted((r for r in placed_records if isinstance(r, FaultEvent)), key=lambda e: e.position)
    detections = [r for r in placed_records if isinstance(r, Detection)]
    # cflownets pretrain episodes are data for G only and not counted in env steps (the curve starts at 0).
    trained = sorted((e for e in episodes if e.phase != "pretrain"), key=lambda e: e.position)
    if not any(not e.evaluation and e.training for e in trained):
        raise BagError(f"{bag}: {EPISODE_TOPIC} holds no valid training episode records beyond pretraining "
                       f"({len(episodes)} pretrain or act-only, {skipped} malformed)")
    monotone, restarts = monotone_steps(trained)
    # A latched topic is sent again to a recorder that restarts: one detection per (kind, env step).
    unique = {(d.kind, d.env_steps): d for d in sorted(detections, key=lambda d: d.position)}
    tolerance = 1e-6 if timeline == "sim time" else 1.0
    placed = [dataclasses.replace(d, env_steps=_bag_steps(d.env_steps, d.position + tolerance, monotone))
              for d in unique.values()]
    return RunLog(bag=bag, episodes=monotone, fault_events=events, skipped_records=skipped,
                  pretrain_episodes=len(episodes) - len(trained), restarts=restarts,
                  detections=sorted(placed, key=lambda d: d.env_steps), timeline=timeline)


def _identity(record: Episode | FaultEvent | Detection) -> tuple:
    """What makes a record the same one sent twice (a latched topic resent to a restarted recorder)."""
    if isinstance(record, Episode):
        return ("episode", id(record))  # episodes are never latched: each one counts
    return (type(record).__name__, repr(dataclasses.astuple(record)))


def _unclosed(bag: Path) -> bool:
    from winflow_ros.bags.bag_repair import needs_repair

    return bag.is_dir() and needs_repair(bag)


def place_on_timeline(records: list[Episode | FaultEvent | Detection]) -> tuple[list[float], str]:
    """Places on one monotone time line for records in the bag's order, and what orders them.

    "sim time" when every episode carries one (the module docstring says how sim runs are chained),
    else "wall time". A fault event or detection without a sim time (an older policy) takes the place
    of the last episode published by its wall time (a detection: within 1 s after it, as it is
    published just before its episode).
    """
    episodes = [r for r in records if isinstance(r, Episode)]
    if not episodes or any(e.sim_time is None for e in episodes):
        return [r.time for r in records], "wall time"
    run_of: dict[int, int] = {}
    runs, previous = 0, None
    for episode in episodes:  # one publisher: the bag's order is its order
        if previous is not None and episode.sim_time < previous - 1e-9:
            runs += 1
        run_of[id(episode)], previous = runs, episode.sim_time
    by_wall = sorted(episodes, key=lambda e: e.time)
    walls = [e.time for e in by_wall]
    placed: list[tuple[int, float | None, Episode | None]] = []  # (run, sim time, episode it follows)
    for record in records:
        if isinstance(record, Episode):
            placed.append((run_of[id(record)], record.sim_time, record))
            continue
        slack = 1.0 if isinstance(record, Detection) and record.sim_time is None else 0.0
        index = bisect.bisect_right(walls, record.time + slack) - 1
        anchor = by_wall[index] if index >= 0 else None
        run = run_of[id(anchor)] if anchor is not None else 0
        if (record.sim_time is not None and anchor is not None and run < runs
                and record.sim_time < anchor.sim_time - RUN_LAG):
            run += 1
        placed.append((run, record.sim_time, None if record.sim_time is not None else anchor))
    ends = [0.0] * (runs + 1)
    for run, sim_time, _ in placed:
        if sim_time is not None:
            ends[run] = max(ends[run], sim_time)
    offsets = [0.0]
    for end in ends[:-1]:
        offsets.append(offsets[-1] + end + 1.0)
    # Rounded to the microsecond: the policy's stamp * 1e-9 (20.400000000000002) and the injector's
    # sec + nanosec * 1e-9 (20.4) of one sim instant must compare equal.
    return [round(offsets[run] + (sim_time if sim_time is not None
                                  else anchor.sim_time if anchor is not None else 0.0), 6)
            for run, sim_time, anchor in placed], "sim time"


def _bag_steps(agent_steps: int, position: float, episodes: list[Episode]) -> int:
    """A detection's agent env-step count on the bag's monotone axis: that of the last episode with that
    count at or before its place on the time line (restarts shift the axis), else the count itself."""
    matches = [e.env_steps for e in episodes if e.agent_env_steps == agent_steps and e.position <= position]
    return matches[-1] if matches else agent_steps


def monotone_steps(episodes: list[Episode]) -> tuple[list[Episode], list[Restart]]:
    """Episodes (time order) on a monotone env-step axis, and the restarts where their counters went back.

    After a restart the agent's counter c maps to c + offset, the offset chosen so that the restarted
    agent's start (c minus the first episode's own steps, 0 for an evaluation or act-only one) falls
    where the last episode before the restart ended.
    """
    placed: list[Episode] = []
    restarts: list[Restart] = []
    offset, last_counter, last_training_counter = 0, None, None
    for episode in episodes:
        counter = episode.env_steps
        trains = episode.training and not episode.evaluation
        # A training episode always adds steps: one that does not (a kill right after the checkpoint's
        # next episode) is the restarted agent's first.
        went_back = last_counter is not None and counter < last_counter
        repeated = trains and last_training_counter is not None and counter <= last_training_counter
        if went_back or repeated:
            own_steps = task.EPISODE_STEPS if trains else 0
            start = placed[-1].env_steps
            offset = start - (counter - own_steps)
            restarts.append(Restart(time=episode.time, env_steps=start, from_agent_steps=last_counter,
                                    to_agent_steps=counter - own_steps))
        last_counter = counter
        if trains:
            last_training_counter = counter
        placed.append(dataclasses.replace(episode, env_steps=counter + offset, agent_env_steps=counter))
    return placed, restarts


def _episode(text: str, receive_time: float) -> Episode | None:
    """An Episode from its JSON, or None if a required field is missing or not a finite number."""
    try:
        record = EpisodeRecord.from_json(text)
    except RecordError:
        return None
    return Episode(index=record.episode, env_steps=record.env_steps, ret=record.episode_return, phase=record.phase,
                   time=record.wall_time if math.isfinite(record.wall_time) else receive_time,
                   losses={k: v for k, v in record.losses.items() if v is not None},
                   buffer_size=record.buffer_size, evaluation=record.evaluation, training=record.training,
                   evaluation_round=record.evaluation_round, sim_time=record.sim_time)


def _fault_event(text: str, receive_time: float) -> FaultEvent | None:
    try:
        record = FaultEventRecord.from_json(text)
    except RecordError:
        return None
    return FaultEvent(fault=record.fault, settings=record.settings,
                      time=record.wall_time if math.isfinite(record.wall_time) else receive_time,
                      sim_time=record.sim_time)


def _detection(text: str, receive_time: float) -> Detection | None:
    try:
        record = AdaptationRecord.from_json(text)
    except RecordError:
        return None
    return Detection(kind=record.kind, env_steps=record.env_step, change_step=record.change_step,
                     time=record.wall_time if math.isfinite(record.wall_time) else receive_time,
                     sim_time=record.sim_time)


def fault_switches(events: list[FaultEvent]) -> list[FaultEvent]:
    """Events that change the fault (name or settings); the arm starts with no fault."""
    switches, current = [], ("none", {})
    for event in events:
        state = (event.fault, event.settings if event.fault != "none" else {})
        if state != current:
            switches.append(event)
            current = state
    return switches


def env_steps_at(position: float, episodes: list[Episode]) -> int:
    """The fault step of a switch at a place on the time line: env steps of the last training episode that
    ended by then (before the first: where the first began, 0 unless the bag starts with a resumed agent)."""
    return max((e.env_steps for e in episodes if e.position <= position), default=first_step(episodes))


def first_step(episodes: list[Episode]) -> int:
    """Env steps where the bag's first training episode began: 0, or a resumed agent's count before it."""
    return max(0, episodes[0].env_steps - task.EPISODE_STEPS) if episodes else 0


def phase_spans(episodes: list[Episode]) -> list[tuple[str, int, int]]:
    """(phase, first env step, last env step) for each run of consecutive episodes in one phase; the first
    begins where the bag's first episode began (a bag of a resumed agent does not begin at 0)."""
    spans: list[tuple[str, int, int]] = []
    start = first_step(episodes)
    for i, episode in enumerate(episodes):
        if i + 1 == len(episodes) or episodes[i + 1].phase != episode.phase:
            spans.append((episode.phase, start, episode.env_steps))
            start = episode.env_steps
    return spans


def evaluation_rounds(evaluation: list[Episode]) -> list[Episode]:
    """One point per evaluation round (the policy node's fixed-target rounds): the mean return of its
    episodes at the round's env step, its std as the spread; [] when the episodes carry no round."""
    rounds: dict[tuple[int, int], list[Episode]] = {}
    for episode in evaluation:
        if episode.evaluation_round is not None:
            rounds.setdefault((episode.env_steps, episode.evaluation_round), []).append(episode)
    return [dataclasses.replace(members[-1], ret=float(np.mean([e.ret for e in members])),
                                spread=float(np.std([e.ret for e in members])))
            for members in sorted(rounds.values(), key=lambda members: members[-1].position)]



def summarize(run: RunLog, window: int = 10, tolerance: float = 0.1, final_episodes: int = 20,
              reference_levels: dict[str, float] | None = None) -> Summary:
    """Phases, per-fault before/after/recovery/detection figures and final performance of a run.

    The figures come from the evaluation episodes when the run has any, else from the training ones.
    Recovery after a switch into a fault is measured against the fault's fresh-learner level
    (reference_levels, default benchmark.reference.FRESH_LEARNER_LEVELS), after a repair (a switch
    to none) against the pre-fault level of the first switch; a fault without a known level has none.
    """
    levels = FRESH_LEARNER_LEVELS if reference_levels is None else reference_levels
    if window < 1 or final_episodes < 1 or not tolerance >= 0:
        raise ValueError(f"window ({window}) and final_episodes ({final_episodes}) must be >= 1, "
                         f"tolerance ({tolerance}) >= 0")
    training = run.training_episodes
    series = "evaluation" if run.evaluation_episodes else "training"
    episodes = run.evaluation_episodes or training
    rounds, unit, training_window = evaluation_rounds(run.evaluation_episodes), "episodes", window
    if rounds:  # fixed-target rounds: each round's mean is one point, window and final count rounds
        size = max(1, round(len(run.evaluation_episodes) / len(rounds)))
        episodes, unit = rounds, "rounds"
        window, final_episodes = max(1, math.ceil(window / size)), max(1, math.ceil(final_episodes / size))
    times = np.array([e.position for e in episodes])  # places on the bag's one time line
    returns = np.array([e.ret for e in episodes])
    switches = fault_switches(run.fault_events)
    reports = []
    intact_level: float | None = None  # the level before the first switch: a repair's reference
    for k, event in enumerate(switches):
        segment_start = switches[k - 1].position if k else -math.inf
        segment_end = switches[k + 1].position if k + 1 < len(switches) else math.inf
        pre = returns[(times > segment_start) & (times <= event.position)][-window:]
        post_mask = (times > event.position) & (times <= segment_end)
        post, post_steps = returns[post_mask], np.array([e.env_steps for e in episodes])[post_mask]
        switch_steps = env_steps_at(event.position, training)
        pre_mean = float(pre.mean()) if len(pre) else None
        if k == 0:
            intact_level = pre_mean
        if event.fault == "none":
            reference, reference_kind = intact_level, "pre-fault"
        else:
            reference, reference_kind = levels.get(event.fault), "fresh learner"
        if reference is None:
            reference_kind = None
        threshold = None if reference is None else metrics.recovery_threshold(reference, task.ZERO_TORQUE_RETURN, tolerance)
        steps_to_recover = None
        if threshold is not None:
            recovered_at = metrics.steps_to_recover(post_steps, post, threshold, window)
            steps_to_recover = None if recovered_at is None else recovered_at - switch_steps
        next_steps = env_steps_at(segment_end, training) if k + 1 < len(switches) else math.inf
        detection = next((d for d in run.detections if switch_steps < d.env_steps <= next_steps), None)
        reports.append(FaultReport(
            event=event, env_steps=switch_steps, pre_mean=pre_mean,
            pre_std=float(pre.std()) if len(pre) else None, pre_count=len(pre),
            post_first_mean=float(post[:window].mean()) if len(post) else None,
            post_first_count=len(post[:window]),
            segment_last_mean=float(post[-window:].mean()) if len(post) else None,
            segment_last_count=len(post[-window:]),
            post_count=len(post), reference=reference, reference_kind=reference_kind, threshold=threshold,
            steps_to_recover=steps_to_recover,
            detection_step=None if detection is None else detection.env_steps,
            detection_delay=None if detection is None else detection.env_steps - switch_steps))
    if series == "training":  # warm-up and pretrain act uniformly: no final figure of the learned policy
        trained = returns[[e.phase == "dual" for e in episodes]]
        returns = trained if len(trained) else returns
    final = returns[-final_episodes:]
    first_switch = reports[0].env_steps if reports else math.inf
    return Summary(phases=phase_spans(training), faults=reports, final_mean=float(final.mean()),
                   final_std=float(final.std()), final_count=len(final), window=window, tolerance=tolerance,
                   series=series, false_alarms=sum(1 for d in run.detections if d.env_steps <= first_switch),
                   unit=unit, training_window=training_window)


def _fault_label(event: FaultEvent) -> str:
    """`actuator_damage (scale=0.25, actuators=[0, 1])`: the settings under their short names."""
    settings = ", ".join(f"{k.rsplit('.', 1)[-1]}={v}" for k, v in event.settings.items())
    return event.fault + (f" ({settings})" if settings and event.fault != "none" else "")


def plot(run: RunLog, summary: Summary, path: Path) -> None:
    """Training and evaluation returns over env steps, phases shaded, each fault switch a labelled line."""
    from matplotlib.figure import Figure

    steps = np.array([e.env_steps for e in run.training_episodes])
    returns = np.array([e.ret for e in run.training_episodes])
    figure = Figure(figsize=(10, 6), dpi=110)
    axes = figure.add_subplot()
    shaded = set()
    for phase, start, end in summary.phases:
        axes.axvspan(start, end, color=PHASE_COLOURS.get(phase, "#eeeeee"), alpha=0.8, lw=0,
                     label=None if phase in shaded else f"phase: {phase}")
        shaded.add(phase)
    axes.plot(steps, returns, ".", color="#7f7f7f", ms=3, alpha=0.6, label="training episode return (sampled)")
    window = summary.training_window
    if len(returns) >= window:
        axes.plot(steps[window - 1:], metrics.moving_average(returns, window), color="#1f4e9c", lw=1.8,
                  label=f"training moving average ({window} episodes)")
    evaluation, rounds = run.evaluation_episodes, evaluation_rounds(run.evaluation_episodes)
    if rounds:
        axes.errorbar([e.env_steps for e in rounds], [e.ret for e in rounds], yerr=[e.spread for e in rounds],
                      fmt="D-", color="#8e44ad", ms=4, lw=1.2, capsize=2,
                      label="evaluation round (argmax of F on fixed targets): mean ± std")
    elif evaluation:
        axes.plot([e.env_steps for e in evaluation], [e.ret for e in evaluation], "D-", color="#8e44ad", ms=4,
                  lw=1.2, label="evaluation episode return (argmax of F)")
    act_only = run.act_only_episodes
    if act_only:
        axes.plot([e.env_steps for e in act_only], [e.ret for e in act_only], "x", color="#16a085", ms=5,
                  label=f"act-only episodes, training off ({len(act_only)}, at the frozen step)")
    for k, restart in enumerate(run.restarts):
        axes.axvline(restart.env_steps, color="#555555", lw=1.0, ls=":",
                     label="policy restart (counters went back)" if k == 0 else None)
    axes.axhline(task.ZERO_TORQUE_RETURN, color="#333333", lw=0.8, ls="-.",
                 label=f"zero torque, random targets ({task.ZERO_TORQUE_RETURN})")
    if rounds:  # the rounds' fixed targets are easier for zero torque than the average target
        axes.axhline(task.ZERO_TORQUE_ROUND_RETURN, color="#8e44ad", lw=0.8, ls="-.",
                     label=f"zero torque, evaluation targets ({task.ZERO_TORQUE_ROUND_RETURN})")
    segment_ends = [report.env_steps for report in summary.faults[1:]] + [max(steps.max(initial=0), 1)]
    for k, (report, end) in enumerate(zip(summary.faults, segment_ends)):
        if report.threshold is not None:
            axes.hlines(report.threshold, report.env_steps, end, color="#e67e22", lw=1.0, ls="--",
                        label="recovery threshold (reference level - 10 % of its margin over zero torque)"
                        if k == 0 else None)
    for k, detection in enumerate(run.detections):
        axes.axvline(detection.env_steps, color="#e67e22", lw=1.5, ls=":",
                     label="fault monitor: change detected" if k == 0 else None)
        axes.annotate(f"detected: {detection.kind}", (detection.env_steps, 0.0), xycoords=("data", "axes fraction"),
                      xytext=(3, 4), textcoords="offset points", rotation=90, va="bottom", ha="left", fontsize=8,
                      color="#e67e22")
    for report in summary.faults:
        axes.axvline(report.env_steps, color="#c0392b", lw=1.5, ls="--")
        axes.annotate(f"fault: {report.event.fault}", (report.env_steps, 1.0),
                      xycoords=("data", "axes fraction"), xytext=(-3, -4), textcoords="offset points",
                      rotation=90, va="top", ha="right",
                      fontsize=8, color="#c0392b")
    # The y-range fits the learned policy (dual phase and evaluations); warm-up episodes below it are clipped.
    learned = [e.ret for e in run.training_episodes if e.phase == "dual"] + [e.ret for e in (rounds or evaluation)]
    if learned:
        low = min(float(np.percentile(learned, 2)), task.ZERO_TORQUE_RETURN) - 1.0
        high = max(learned) + 1.0
        if returns.size and returns.min() < low:
            axes.set_title("warm-up returns below the axis are clipped", loc="right", fontsize=8, color="#7f7f7f")
        axes.set_ylim(low, high)
    axes.set_xlabel("env steps")
    axes.set_ylabel("episode return (dense Reacher-v5)")
    axes.set_title(f"Learning curve: {run.bag.resolve().parent.name}/{run.bag.name}")
    axes.grid(alpha=0.3)
    axes.legend(loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=3, fontsize=8)  # below: the curve stays clear
    figure.tight_layout()
    figure.savefig(path)


def _number(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.2f}"


def markdown(run: RunLog, summary: Summary, png_name: str) -> str:
    """The report: run size, phases, one row per fault switch, final performance, definitions."""
    last = run.training_episodes[-1]
    evaluation_count = len(run.evaluation_episodes)
    unit = "ep." if summary.unit == "episodes" else "rounds"
    series = (f"the {summary.series} episodes" + (" (argmax of F, not trained on)" if summary.series == "evaluation"
                                                   else " (the stochastic policy, as it acted; the bag has no "
                                                        "evaluation episodes)"))
    lines = [
        f"# WINFlowNets run report: `{run.bag.resolve().parent.name}/{run.bag.name}`",
        "",
        f"![learning curve]({png_name})",
        "",
        f"- bag: `{run.bag}`",
        f"- episodes: {len(run.training_episodes)}, env steps: {last.env_steps}"
        + (f", evaluation episodes: {evaluation_count}" if evaluation_count else "")
        + (f", pretrain episodes (G's data, not counted): {run.pretrain_episodes}" if run.pretrain_episodes else "")
        + (f", skipped malformed records: {run.skipped_records}" if run.skipped_records else ""),
        f"- fault events in bag: {len(run.fault_events)}, fault switches: {len(summary.faults)}",
        *([f"- recovered from an unclosed bag (its writer was killed): {run.recovery}; read from the copy "
           f"`{run.bag}`, the bag itself is unchanged"] if run.recovery else []),
        *(["- the records carry no sim time (an older bag): episodes and fault events are ordered by wall time"]
          if run.timeline != "sim time" else []),
        *([f"- act-only episodes (training off: argmax of F, nothing stored, not in any figure below): "
           f"{len(run.act_only_episodes)}, mean return {np.mean([e.ret for e in run.act_only_episodes]):.2f}"]
          if run.act_only_episodes else []),
        *[f"- policy restart at env step {r.env_steps}: its counters went back from {r.from_agent_steps} to "
          f"{r.to_agent_steps} env steps ({'a fresh agent' if r.to_agent_steps == 0 else 'resumed from a checkpoint'}); "
          "the env-step axis goes on from the last episode before it" for r in run.restarts],
        "",
        "## Phases",
        "",
        "| phase | env steps |",
        "| --- | --- |",
        *[f"| {phase} | {start} - {end} |" for phase, start, end in summary.phases],
        "",
        "## Fault switches",
        "",
        f"Returns before and after each switch and the steps to recover are computed from {series}.",
        "",
    ]
    if summary.faults:
        lines += [
            f"| # | fault | env step | detected after (env steps) | return before (last {summary.window} {unit}, mean ± std) "
            f"| return after (first {summary.window} {unit}) | return at segment end (last {summary.window} {unit}) "
            "| reference level | recovery threshold | steps to recover |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
        ]
        for k, r in enumerate(summary.faults, 1):
            before = "n/a" if r.pre_mean is None else f"{r.pre_mean:.2f} ± {r.pre_std:.2f} (n={r.pre_count})"
            after = "n/a" if r.post_first_mean is None else f"{r.post_first_mean:.2f} (n={r.post_first_count})"
            end = "n/a" if r.segment_last_mean is None else f"{r.segment_last_mean:.2f} (n={r.segment_last_count})"
            if r.steps_to_recover is not None:
                recover = str(r.steps_to_recover)
            elif r.reference is None:
                recover = "n/a (no episode before the fault)" if r.event.fault == "none" else "n/a (no reference level)"
            else:
                recover = f"not recovered ({r.post_count} episodes after the switch)"
            detected = "not detected" if r.detection_delay is None else str(r.detection_delay)
            reference = "n/a" if r.reference is None else f"{r.reference:.2f} ({r.reference_kind})"
            lines.append(f"| {k} | {_fault_label(r.event)} | {r.env_steps} | {detected} | {before} | {after} | {end} | "
                         f"{reference} | {_number(r.threshold)} | {recover} |")
        lines += ["", f"Detections before the first switch (false alarms): {summary.false_alarms}; all detections: "
                  + (", ".join(f"{d.kind} at {d.env_steps}" for d in run.detections) or "none") + "."]
    else:
        lines.append("No fault switch in this bag.")
    lines += [
        "",
        "## Final performance",
        "",
        f"Mean return of the last {summary.final_count} {summary.series} {summary.unit}: "
        f"**{summary.final_mean:.2f} ± {summary.final_std:.2f}** (std), phase `{last.phase}`"
        + (", last losses: " + ", ".join(f"{k}={v:.4g}" for k, v in sorted(last.losses.items()))
           if last.losses else "") + ".",
        "",
        f"Returns are dense Reacher-v5 returns of {series}.",
        "",
        "## Definitions",
        "",
        f"Recovery ({summary.series} {summary.unit}): with W = {summary.window} {summary.unit}, the arm has recovered at the "
        "first post-switch episode from which on the mean return of every W consecutive post-switch episodes "
        "stays at or above the recovery threshold (a window that touches it and falls back is no recovery): "
        f"R - {summary.tolerance:g} × (R - Z) for a reference level R above the zero-torque level "
        f"Z = {task.ZERO_TORQUE_RETURN}, else R - {summary.tolerance:g} × |R|. After a switch into a fault, R is "
        "the level a fresh learner (SB3 SAC) reaches on that broken arm (docs/benchmarks.md, "
        "\"Reference levels on the broken arm\"); a damaged arm cannot reach its intact level again. After a "
        "repair (a switch to none), R is the level before the first fault (mean of its last W episodes). "
        "Steps to recover = env steps at the end of that episode minus env steps at the switch (so at least "
        "W episodes); 'not recovered' if it does not happen before the next switch or the end of the bag. "
        "Detected after = env steps of the policy's first `learning/adaptation` detection after the switch "
        "minus those of the switch. "
        "The env step of a switch is that of the last training episode that ended before it.",
        "",
    ]
    return "\n".join(lines)


def _mean_or_none(values: list[float]) -> float | None:
    return float(np.mean(values)) if values else None


def summary_record(run: RunLog, summary: Summary) -> dict:
    """The machine-readable summary (summary.json): the first fault's figures, final performance, sampled returns.

    Greedy figures come from summary.series (evaluation episodes when the bag has any); the sampled
    ones from the training episodes (actions drawn from F): the last SAMPLED_EPISODES before the first
    switch and at the end. Keys with no data are null.
    """
    first = summary.faults[0] if summary.faults else None
    training = run.training_episodes
    before = [e.ret for e in training if first is None or e.position <= first.event.position][-SAMPLED_EPISODES:]
    return {
        "series": summary.series,
        "steps": max((e.env_steps for e in run.episodes), default=0),
        "fault": first.event.fault if first else None,
        "fault_step": first.env_steps if first else None,
        "pre_fault_return": first.pre_mean if first else None,
        "post_fault_return": first.segment_last_mean if first else None,
        "post_fault_first_return": first.post_first_mean if first else None,
        "steps_to_recover": first.steps_to_recover if first else None,
        "recovery_threshold": first.threshold if first else None,
        "recovery_reference": first.reference if first else None,
        "detection_step": first.detection_step if first else None,
        "detection_delay": first.detection_delay if first else None,
        "false_alarms": summary.false_alarms,
        "detections": [{"kind": d.kind, "env_step": d.env_steps} for d in run.detections],
        "final_performance": summary.final_mean,
        "final_performance_std": summary.final_std,
        "pre_fault_sampled_return": _mean_or_none(before) if first else None,
        "final_sampled_return": _mean_or_none([e.ret for e in training[-SAMPLED_EPISODES:]]),
        "window": summary.window,
        "act_only_episodes": len(run.act_only_episodes),
        "restarts": len(run.restarts),
    }


def clip_switches(summary: Summary) -> list:
    """The fault switches as the arm's clip (winflow_ros.clip) shows them: label with settings, env step, time."""
    from winflow_ros.clip import Switch

    return [Switch(label=_fault_label(r.event), env_steps=r.env_steps, time=r.event.time) for r in summary.faults]


RUN_SECTION = "\n## Run\n"  # the main job's section at the end of its report (the command, run.json, logs)


def readable_bag(bag: Path, out_dir: Path) -> tuple[Path, str | None]:
    """The bag to read: `bag` itself, or for an unclosed one (a killed recorder) its copy recovered by
    bag_repair into out_dir/recovered_bag (replaced if there) and what was recovered. The bag is not changed."""
    from winflow_ros.bags.bag_repair import RepairError, reindex

    if not _unclosed(bag):
        return bag, None
    target = out_dir / RECOVERED_BAG
    if target.resolve() == bag.resolve():
        return bag, None  # analyzing the recovered copy itself
    if target.exists():
        shutil.rmtree(target)
    try:
        recovery = reindex(bag, target)
    except (RepairError, OSError) as error:
        raise BagError(f"{bag}: an unclosed bag that cannot be recovered: {error}") from None
    return target, recovery.describe()


def analyze(bag: Path, out_dir: Path, window: int = 10, tolerance: float = 0.1,
            final_episodes: int = 20, reference_levels: dict[str, float] | None = None,
            clip: bool = True) -> tuple[Path, Path, Summary]:
    """Read the bag, write the PNG, the markdown report and summary.json into out_dir; returns the first two and the summary.

    clip: also render the arm before and after each fault switch (winflow_ros.clip) and embed it. A
    report.md already in out_dir is replaced, its Run section (the main job's) kept.
    """
    given = Path(bag)
    bag, recovery = readable_bag(given, Path(out_dir))
    try:
        run = read_bag(bag)
    except BagError as error:
        if recovery is None:
            raise
        shutil.rmtree(bag, ignore_errors=True)  # the copy is of no use
        raise BagError(f"{given}: not closed by its writer; {recovery}; but the recovered bag: {error}") from None
    if recovery is not None:
        run = dataclasses.replace(run, recovery=recovery)
    summary = summarize(run, window=window, tolerance=tolerance, final_episodes=final_episodes,
                        reference_levels=reference_levels)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    png, report = out_dir / CURVE_PNG, out_dir / REPORT_MD
    plot(run, summary, png)
    text = markdown(run, summary, png.name)
    if clip:
        from winflow_ros import clip as arm_clip

        result, why_not = arm_clip.write_clip(Path(bag), out_dir, clip_switches(summary))
        curve = f"![learning curve]({png.name})\n"
        text = text.replace(curve, curve + "\n" + "\n".join(arm_clip.report_lines(result, why_not)) + "\n", 1)
    previous = report.read_text() if report.exists() else ""
    if RUN_SECTION in previous:
        text = text.rstrip("\n") + "\n" + previous[previous.index(RUN_SECTION):]
    report.write_text(text)
    atomic_write_bytes(out_dir / SUMMARY_JSON, json.dumps(summary_record(run, summary), indent=2).encode())
    return png, report, summary


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="analyze", description=__doc__.split("\n\n")[0])
    parser.add_argument("bag", type=Path, help="rosbag2 bag directory")
    parser.add_argument("--out", type=Path, help="output directory (default: the bag's parent directory)")
    parser.add_argument("--window", type=int, default=10, help="episodes in the recovery moving average")
    parser.add_argument("--tolerance", type=float, default=0.1,
                        help="recovered when within this fraction of the pre-fault margin over zero torque")
    parser.add_argument("--final-episodes", type=int, default=20, help="episodes in the final performance")
    parser.add_argument("--no-clip", dest="clip", action="store_false",
                        help="no rendered clip of the arm (arm_clip.mp4, arm_clip.png) in the report")
    args = parser.parse_args(argv)
    out = args.out or args.bag.resolve().parent
    previous = (out / REPORT_MD).read_text() if (out / REPORT_MD).exists() else None
    try:
        png, report, summary = analyze(args.bag, out, args.window, args.tolerance, args.final_episodes,
                                       clip=args.clip)
    except (BagError, ValueError) as error:
        print(f"analyze: error: {error}", file=sys.stderr)
        return 2
    if previous is not None:
        kept = "; its Run section kept" if RUN_SECTION in previous else ""
        print(f"replaced the report.md that was in {out}{kept} (--out DIR writes elsewhere)")
    print(f"wrote {png} and {report}")
    print(f"final performance: {summary.final_mean:.2f} ± {summary.final_std:.2f} "
          f"(last {summary.final_count} {summary.series} {summary.unit}); fault switches: {len(summary.faults)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
