"""Which episodes the arm's clip shows around each fault switch, and their recorded states (rosbags, no ROS).

Evaluation episodes run on fixed targets (round i's episode k on reset seed eval_seed + k), so the same
target can be shown side by side: for each fault switch, the last evaluation round before it
("before"), the first one after it ("right after") and the last one before the next switch or the
end ("adapted"), `ROWS` episodes of each played one after another. A bag without evaluation episodes
shows training episodes instead. Each episode's states are the recorded joint_states and target
messages whose sim-time stamps fall in the episode (its record's sim_time is its last state's stamp).
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from winflow_common.graph import EPISODES, JOINT_STATES, TARGET, EpisodeRecord, RecordError
from winflow_ros.analysis.bag_reader import matches_topic, open_bag
from winflow_ros.env import task

ROWS = 3  # episodes (fixed targets) per column
CONTROL_PERIOD_NS = 20_000_000
EPISODE_SPAN_NS = task.EPISODE_STEPS * CONTROL_PERIOD_NS  # from an episode's reset state to its last state


class ClipError(Exception):
    """No clip can be made from this bag (the message says why)."""


@dataclass(frozen=True)
class Switch:
    """One fault switch, as the analysis places it: its label, env step and wall-clock time."""

    label: str
    env_steps: int
    time: float


@dataclass(frozen=True)
class Column:
    """One side of the comparison: a title and the episodes it plays, row by row."""

    title: str
    episodes: tuple[EpisodeRecord, ...]


def read_episode_records(bag: Path) -> list[EpisodeRecord]:
    """Every well-formed learning/episode record with a sim time, in wall-clock order."""
    records = []
    with open_bag(bag) as reader:
        connections = [c for c in reader.connections if matches_topic(c.topic, EPISODES.name)]
        for connection, timestamp, raw in reader.messages(connections=connections):
            try:
                record = EpisodeRecord.from_json(reader.deserialize(raw, connection.msgtype).data)
            except RecordError:
                continue
            if record.sim_time is not None:
                if not math.isfinite(record.wall_time):  # an older record: the bag's receive time
                    record = replace(record, wall_time=timestamp * 1e-9)
                records.append(record)
    return sorted(records, key=lambda r: r.wall_time)


def _rounds(records: list[EpisodeRecord]) -> list[tuple[EpisodeRecord, ...]]:
    """Evaluation rounds: consecutive evaluation episodes of one round, by index (older bags: one each)."""
    groups: list[list[EpisodeRecord]] = []
    for record in (r for r in records if r.evaluation):
        same_round = (groups and record.evaluation_round is not None
                      and groups[-1][0].evaluation_round == record.evaluation_round)
        if same_round:
            groups[-1].append(record)
        else:
            groups.append([record])
    return [tuple(sorted(g, key=lambda r: r.evaluation_index or 0)) for g in groups]


def _column(title: str, records: list[EpisodeRecord], start: float, end: float, rows: int, last: bool
            ) -> Column | None:
    """The first or last evaluation round between two wall times, else as many training episodes there."""
    inside = [r for r in records if start < r.wall_time < end]
    rounds = _rounds(inside)
    if rounds:
        return Column(title, (rounds[-1] if last else rounds[0])[:rows])
    training = [r for r in inside if r.training and not r.evaluation and r.phase != "pretrain"]
    chosen = training[-rows:] if last else training[:rows]
    return Column(title, tuple(chosen)) if chosen else None


def choose_columns(records: list[EpisodeRecord], switches: Sequence[Switch], rows: int = ROWS
                   ) -> list[tuple[str, list[Column]]]:
    """Per switch (its label) the columns before / right after / adapted; with no switch one column, the end."""
    if not records:
        raise ClipError("the bag has no episode records with a sim time")
    if not switches:
        end = _column("end of the run", records, -math.inf, math.inf, rows, last=True)
        return [("no fault switch", [end])] if end is not None else []
    result = []
    for k, switch in enumerate(switches):
        start = switches[k - 1].time if k else -math.inf
        end = switches[k + 1].time if k + 1 < len(switches) else math.inf
        columns = [_column("before the switch", records, start, switch.time, rows, last=True),
                   _column("right after the switch", records, switch.time, end, rows, last=False),
                   _column("adapted (end of its segment)", records, switch.time, end, rows, last=True)]
        if columns[1] is not None and columns[2] is not None and columns[1].episodes == columns[2].episodes:
            columns.pop()  # one round after the switch: right after is all there is
        chosen = [c for c in columns if c is not None]
        if chosen:
            result.append((switch.label, chosen))
    return result


def episode_states(bag: Path, records: Sequence[EpisodeRecord], all_records: Sequence[EpisodeRecord]
                   ) -> dict[tuple[float, int], np.ndarray]:
    """Per episode (keyed by wall time and env steps) its states as an (n, 4) array: joint0, joint1, target x, y.

    Only the messages received between the previous record and shortly after this one are read, so a
    restarted sim's repeated stamps cannot mix episodes and a long bag is not read whole.
    """
    wall_times = [r.wall_time for r in all_records]
    found: dict[tuple[float, int], np.ndarray] = {}
    with open_bag(bag) as reader:
        joints = [c for c in reader.connections if matches_topic(c.topic, JOINT_STATES.name)]
        targets = [c for c in reader.connections if matches_topic(c.topic, TARGET.name)]
        if not joints or not targets:
            raise ClipError(f"the bag has no {JOINT_STATES.name} or {TARGET.name} topic to replay")
        for record in records:
            index = wall_times.index(record.wall_time)
            start = (wall_times[index - 1] if index > 0 else record.wall_time - 120.0) - 1.0
            stop = record.wall_time + 2.0
            last_ns = round(record.sim_time * 1e9)
            first_ns = last_ns - EPISODE_SPAN_NS
            positions: dict[int, tuple[float, float]] = {}
            goals: dict[int, tuple[float, float]] = {}
            for connection, _, raw in reader.messages(connections=joints + targets, start=int(start * 1e9),
                                                      stop=int(stop * 1e9)):
                msg = reader.deserialize(raw, connection.msgtype)
                stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
                if not first_ns - CONTROL_PERIOD_NS // 2 <= stamp <= last_ns + CONTROL_PERIOD_NS // 2:
                    continue
                if connection in joints:
                    positions[stamp] = (float(msg.position[0]), float(msg.position[1]))
                else:
                    goals[stamp] = (float(msg.point.x), float(msg.point.y))
            stamps = sorted(set(positions) & set(goals))
            if len(stamps) >= 2:
                found[(record.wall_time, record.env_steps)] = np.array([positions[s] + goals[s] for s in stamps])
    return found
