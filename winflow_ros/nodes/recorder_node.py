"""Recorder node: writes rosbag2 bags (MCAP or sqlite3) of chosen topics with the rosbags library.

Works where `ros2 bag` is not installed; `ros2 bag info/play` read the files it writes. Messages
are stored as the raw CDR bytes rclpy received (no re-serialisation). Subscriptions for the
project's known topics are created at start-up with the QoS their publishers offer (transient
local for `fault_events` and `learning/phase`); other topics in `topics` are subscribed as soon as
the graph shows their type. `~/matched_publishers` says how many publishers each subscription has
matched, so a launcher can hold a run until the recorder hears every node. On SIGINT/SIGTERM the
recorder first writes what was published before the stop and is still queued (not what publishers
send after it), then closes the bag (metadata.yaml), so it is valid.

Crash-safe (winflow_ros.bags.bag_writer): the storage file and metadata.yaml are flushed at least every
`flush_period` s (MCAP chunks by time as well as size, sqlite3 commits), so a recorder killed by
SIGKILL leaves a bag that is readable as it is, missing at most the last flush period; `reindex`
repairs one killed in the middle of a flush. A full disk (or a file-size limit) stops the
recording with an error in the log: the bag keeps what was flushed and stays readable, the node
stays up (the other nodes go on; the main job is not torn down by it) and exits with code 1 when
stopped, so whoever started it learns that the recording is incomplete.
"""
from __future__ import annotations

import importlib
import json
import signal
import time
from datetime import datetime
from pathlib import Path

from rcl_interfaces.msg import ParameterDescriptor
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import WriterError
from rosbags.typesys import Stores, get_typestore
from std_srvs.srv import Trigger

from winflow_common import graph
from winflow_common.node_main import InvalidParameterError, spin_node
from winflow_ros.bags.bag_writer import STORAGES, CrashSafeWriter, StorageError

NODE_NAME = graph.NODE["recorder"].name
QUEUE_DEPTH = 1000  # messages a subscription holds while the recorder catches up (a few s of a run)
DRAIN_TIMEOUT = 10.0  # s: at most this long writing queued messages after a stop signal
DRAIN_QUIET = 0.3  # s without a message published before the stop, after which the queues count as drained


# The project's topics by name; their recorder subscriptions are made at start-up.
KNOWN_TOPICS: dict[str, graph.Topic] = {topic.name.lstrip("/"): topic for topic in graph.TOPICS}
# Best effort matches both reliable and best-effort publishers (some tools publish /clock best effort).
BEST_EFFORT_TOPICS = frozenset({graph.CLOCK.name.lstrip("/")})
DEFAULT_TOPICS = [topic.name for topic in graph.TOPICS]


def message_class(msgtype: str) -> type:
    """Import the rclpy message class for a ROS type name like 'std_msgs/msg/String'."""
    package, kind, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{package}.{kind}"), name)


def _bag_qos(qos: QoSProfile) -> Qos:
    """The rosbags description of an rclpy QoS profile, stored as the topic's offered QoS."""
    zero = QosTime(sec=0, nsec=0)
    return Qos(
        history=QosHistory.KEEP_LAST if qos.history == HistoryPolicy.KEEP_LAST else QosHistory.KEEP_ALL,
        depth=qos.depth,
        reliability=(QosReliability.BEST_EFFORT if qos.reliability == ReliabilityPolicy.BEST_EFFORT
                     else QosReliability.RELIABLE),
        durability=(QosDurability.TRANSIENT_LOCAL if qos.durability == DurabilityPolicy.TRANSIENT_LOCAL
                    else QosDurability.VOLATILE),
        deadline=zero, lifespan=zero, liveliness=QosLiveliness.AUTOMATIC, liveliness_lease_duration=zero,
        avoid_ros_namespace_conventions=False)


class Recorder(Node):
    """Subscribes the chosen topics (raw CDR) and appends every message to one rosbag2 bag."""

    def __init__(self) -> None:
        super().__init__(NODE_NAME)
        topics = self.declare_parameter("topics", DEFAULT_TOPICS, ParameterDescriptor(
            read_only=True, description="topics to record (relative names resolve in the node's namespace)"))
        output = self.declare_parameter("output", "", ParameterDescriptor(
            read_only=True, description="bag directory to create (must not exist); empty: ./winflow_bag_<time>"))
        storage = self.declare_parameter("storage", "mcap", ParameterDescriptor(
            read_only=True, description="rosbag2 storage plugin: mcap or sqlite3"))
        flush_period = self.declare_parameter("flush_period", 1.0, ParameterDescriptor(
            read_only=True, description="s between flushes of the bag to disk at most: what a SIGKILL can cost"))
        storage_name = storage.value
        if storage_name not in STORAGES:
            raise InvalidParameterError(f"storage must be one of {sorted(STORAGES)}, got {storage_name!r}")
        if not 0.0 < flush_period.value <= 60.0:
            raise InvalidParameterError(f"flush_period must be in (0, 60] s, got {flush_period.value}")
        self.bag_path = Path(output.value or f"winflow_bag_{datetime.now():%Y%m%d_%H%M%S}").resolve()
        self._typestore = get_typestore(Stores.ROS2_JAZZY)
        self._writer = CrashSafeWriter(self.bag_path, storage_name, flush_period.value)
        self._writer.open()
        self.failure: str | None = None  # why the recording stopped early (the storage refused a write)
        self._connections: dict[str, object] = {}
        self._topic_subscriptions: dict[str, object] = {}
        self.message_count = 0
        self._stop_ns: int | None = None  # wall time of the stop: later messages are not this recording's
        self._last_pre_stop_write = 0.0
        self._pending: list[str] = []
        for topic in topics.value:
            resolved = self.resolve_topic_name(topic)
            known = KNOWN_TOPICS.get(topic.lstrip("/"))
            if known is None:
                self._pending.append(resolved)
                continue
            best_effort = topic.lstrip("/") in BEST_EFFORT_TOPICS
            qos = QoSProfile(
                depth=QUEUE_DEPTH, history=HistoryPolicy.KEEP_LAST,
                reliability=ReliabilityPolicy.BEST_EFFORT if best_effort else ReliabilityPolicy.RELIABLE,
                durability=DurabilityPolicy.TRANSIENT_LOCAL if known.latched else DurabilityPolicy.VOLATILE)
            self._subscribe(resolved, known.type_name, qos)
        self._discovery_timer = self.create_timer(0.5, self._discover) if self._pending else None
        # Flushes also happen on writes; the timer covers quiet topics (what arrived last gets to disk).
        self._flush_timer = self.create_timer(flush_period.value / 2, self._flush_if_due)
        self.create_service(Trigger, "~/matched_publishers", self._on_matched_publishers)
        self._flush_if_due(force=True)  # metadata.yaml lists the topics from the start
        self.get_logger().info(
            f"recording {len(self._connections)} topics to {self.bag_path} ({storage_name})"
            + (f", waiting for unknown topics to appear: {self._pending}" if self._pending else ""))

    def _subscribe(self, topic: str, msgtype: str, qos: QoSProfile) -> None:
        """Register the bag connection and the raw subscription of one topic."""
        try:
            self._connections[topic] = self._writer.add_connection(
                topic, msgtype, typestore=self._typestore, offered_qos_profiles=[_bag_qos(qos)])
        except StorageError as error:
            self._stop_on_storage_error(error)
            return
        self._topic_subscriptions[topic] = self.create_subscription(
            message_class(msgtype), topic, lambda data, info, t=topic: self._write(t, data, info), qos, raw=True)

    def _write(self, topic: str, data: bytes, info: dict) -> None:
        if self.failure is not None:
            return  # queued before the subscriptions went
        if self._stop_ns is not None:
            if info["source_timestamp"] > self._stop_ns:
                return  # published after the stop: the publishers go on, the recording has ended
            self._last_pre_stop_write = time.monotonic()
        try:
            self._writer.write(self._connections[topic], time.time_ns(), data)
        except StorageError as error:
            self._stop_on_storage_error(error)
            return
        self.message_count += 1

    def _flush_if_due(self, force: bool = False) -> None:
        if self.failure is None:
            try:
                self._writer.flush() if force else self._writer.flush_if_due()
            except StorageError as error:
                self._stop_on_storage_error(error)

    def _stop_on_storage_error(self, error: StorageError) -> None:
        """The bag cannot grow: log why, stop recording (the bag is closed, readable); the node stays up."""
        self.failure = str(error)
        self.get_logger().error(f"recording stopped: {error}. The other nodes are not affected; this recorder "
                                "stays up without recording and exits with code 1 when stopped")
        for subscription in self._topic_subscriptions.values():
            self.destroy_subscription(subscription)
        self._topic_subscriptions.clear()
        self._pending.clear()
        self._flush_timer.cancel()

    def stop_recording(self) -> None:
        """From now on write only what was published before this moment (the drain)."""
        self._stop_ns = time.time_ns()
        self._last_pre_stop_write = time.monotonic()

    @property
    def drained(self) -> bool:
        """No message published before the stop has arrived for DRAIN_QUIET s: the queues hold none."""
        return time.monotonic() - self._last_pre_stop_write >= DRAIN_QUIET

    def _discover(self) -> None:
        """Subscribe topics not in KNOWN_TOPICS once the graph names their type, with their publishers' QoS."""
        graph = dict(self.get_topic_names_and_types())
        for topic in list(self._pending):
            types = graph.get(topic, [])
            if len(types) != 1:
                if len(types) > 1:
                    self.get_logger().warning(f"not recording {topic}: several types {types}")
                    self._pending.remove(topic)
                continue
            msgtype = types[0]
            self._pending.remove(topic)
            if msgtype not in self._typestore.fielddefs:
                self.get_logger().warning(f"not recording {topic}: type {msgtype} unknown to the rosbags typestore")
                continue
            publishers = self.get_publishers_info_by_topic(topic)
            transient = bool(publishers) and all(
                p.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in publishers)
            reliable = all(p.qos_profile.reliability == ReliabilityPolicy.RELIABLE for p in publishers)
            qos = QoSProfile(
                depth=QUEUE_DEPTH, history=HistoryPolicy.KEEP_LAST,
                reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
                durability=DurabilityPolicy.TRANSIENT_LOCAL if transient else DurabilityPolicy.VOLATILE)
            self._subscribe(topic, msgtype, qos)
            self.get_logger().info(f"recording {topic} ({msgtype})")
        if not self._pending and self._discovery_timer is not None:
            self._discovery_timer.cancel()

    def _on_matched_publishers(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        """JSON {topic: publishers this recorder's subscription has matched} (the recorder's own view)."""
        response.success = True
        response.message = json.dumps({t: s.get_publisher_count() for t, s in self._topic_subscriptions.items()})
        return response

    def close_bag(self) -> None:
        """Finish the bag (writes metadata.yaml), so it is valid for rosbags and ros2 bag."""
        if self.failure is not None:
            return  # closed when the storage failed
        try:
            self._writer.close()
        except StorageError as error:
            self._stop_on_storage_error(error)


def drain_and_close(recorder: Recorder, executor: SingleThreadedExecutor) -> None:
    """Write what was published before the stop and is still queued, then close the bag.

    Messages published after the stop are dropped, so publishers that go on (the other nodes of a
    launch stop at the same time) do not hold the recorder up: it stops DRAIN_QUIET s after the
    last message from before the stop (DRAIN_TIMEOUT at most).
    """
    try:
        recorder.stop_recording()
        deadline = time.monotonic() + DRAIN_TIMEOUT
        while time.monotonic() < deadline and not recorder.drained:
            executor.spin_once(timeout_sec=0.05)
    finally:
        recorder.close_bag()
    if recorder.failure is None:
        recorder.get_logger().info(f"wrote {recorder.message_count} messages to {recorder.bag_path}")


def main(args: list[str] | None = None) -> None:
    # A file-size limit (RLIMIT_FSIZE) raises SIGXFSZ, which kills by default: ignored, the write fails with
    # EFBIG instead and the recorder handles it as a full disk.
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    recorders: list[Recorder] = []

    def make_recorder() -> Recorder:
        recorders.append(Recorder())
        return recorders[-1]

    spin_node(NODE_NAME, make_recorder, startup_errors=(InvalidParameterError, WriterError, StorageError),
              before_destroy=drain_and_close, args=args)
    if recorders and recorders[0].failure is not None:
        raise SystemExit(1)  # the recording ended early: the log says why


if __name__ == "__main__":
    main()
