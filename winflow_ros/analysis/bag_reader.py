"""Reading a bag into a RunLog: its episodes, fault events and detections on one time line (rosbags, no rclpy).

Reads any rosbag2 bag (MCAP or sqlite3; the recorder's or one from `ros2 bag record`) holding
`learning/episode` (std_msgs/String JSON, one per episode) and, if present, `fault_events`
(std_msgs/String JSON, one per fault switch) and `learning/adaptation` (the policy's detections).
Malformed records are counted and skipped; a latched record a restarted recorder got twice is one.

A bag whose writer was killed (no metadata.yaml, or an unclosed storage file) is first recovered by
winflow_ros.bags.bag_repair into `<out>/recovered_bag` (readable_bag; the bag itself is not changed).
"""
from __future__ import annotations

import dataclasses
import math
import shutil
from pathlib import Path

from winflow_common.graph import AdaptationRecord, EpisodeRecord, FaultEventRecord, RecordError
from winflow_ros.analysis.records import (
    ADAPTATION_TOPIC,
    EPISODE_TOPIC,
    FAULT_TOPIC,
    STRING_TYPE,
    BagError,
    Detection,
    Episode,
    FaultEvent,
    RunLog,
)
from winflow_ros.analysis.timeline import bag_steps, monotone_steps, place_on_timeline

RECOVERED_BAG = "recovered_bag"  # analyze's copy of an unclosed bag, in its output folder


def matches_topic(topic: str, name: str) -> bool:
    """True for `/name` and for `name` under any namespace (`/ns/name`)."""
    return topic.endswith(f"/{name}")


def open_bag(bag: Path):
    """A rosbags reader of any rosbag2 bag, MCAP or sqlite3 (use it in a with statement)."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    return AnyReader([Path(bag)], default_typestore=get_typestore(Stores.ROS2_JAZZY))


def read_bag(bag: Path) -> RunLog:
    """Episode records and fault events of a bag; BagError if it is unreadable or has no episodes."""
    from rosbags.highlevel import AnyReaderError
    from rosbags.rosbag2 import ReaderError

    bag = Path(bag)
    if not bag.exists():
        raise BagError(f"{bag}: no such bag")
    episodes: list[Episode] = []
    events: list[FaultEvent] = []
    detections: list[Detection] = []
    received: list[Episode | FaultEvent | Detection] = []  # in the bag's (receive) order
    skipped = 0
    try:
        with open_bag(bag) as reader:
            topics = sorted({c.topic for c in reader.connections})
            episode_conns = [c for c in reader.connections if matches_topic(c.topic, EPISODE_TOPIC)]
            if not episode_conns:
                raise BagError(f"{bag}: no {EPISODE_TOPIC} topic, so no learning curve (topics: {topics})")
            if len({c.topic for c in episode_conns}) > 1:
                raise BagError(f"{bag}: several {EPISODE_TOPIC} topics {sorted({c.topic for c in episode_conns})}")
            fault_conns = [c for c in reader.connections if matches_topic(c.topic, FAULT_TOPIC)]
            adaptation_conns = [c for c in reader.connections if matches_topic(c.topic, ADAPTATION_TOPIC)]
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
    placed = [dataclasses.replace(d, env_steps=bag_steps(d.env_steps, d.position + tolerance, monotone))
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
                     sim_time=record.sim_time,
                     changed_share=record.changed_share if math.isfinite(record.changed_share) else None,
                     flow_reset=record.flow_reset,
                     authority=record.authority if math.isfinite(record.authority) else None)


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
