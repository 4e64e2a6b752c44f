"""Recorder node: writes rosbag2 bags (MCAP or sqlite3) of chosen topics with the rosbags library.

Works where `ros2 bag` is not installed; `ros2 bag info/play` read the files it writes. Messages
are stored as the raw CDR bytes rclpy received (no re-serialisation). Subscriptions for the
project's known topics are created at start-up with the QoS their publishers offer (transient
local for `fault_events` and `learning/phase`); other topics in `topics` are subscribed as soon as
the graph shows their type. `~/matched_publishers` says how many publishers each subscription has
matched, so a launcher can hold a run until the recorder hears every node. On SIGINT/SIGTERM the
recorder first writes what was published before the stop and is still queued (not what publishers
send after it), then closes the bag (metadata.yaml), so it is valid.
"""
from __future__ import annotations

import importlib
import json
import time
from datetime import datetime
from pathlib import Path

from rcl_interfaces.msg import ParameterDescriptor
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import StoragePlugin, Writer, WriterError
from rosbags.typesys import Stores, get_typestore
from std_srvs.srv import Trigger

from winflow_common import graph
from winflow_common.node_main import InvalidParameterError, spin_node

NODE_NAME = graph.NODE["recorder"].name
STORAGE_PLUGINS = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
BAG_VERSION = 9  # rosbag2 metadata version written by ROS 2 Jazzy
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
        storage_name = storage.value
        if storage_name not in STORAGE_PLUGINS:
            raise InvalidParameterError(f"storage must be one of {sorted(STORAGE_PLUGINS)}, got {storage_name!r}")
        self.bag_path = Path(output.value or f"winflow_bag_{datetime.now():%Y%m%d_%H%M%S}").resolve()
        self._typestore = get_typestore(Stores.ROS2_JAZZY)
        self._writer = Writer(self.bag_path, version=BAG_VERSION, storage_plugin=STORAGE_PLUGINS[storage_name])
        self._writer.open()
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
        self.create_service(Trigger, "~/matched_publishers", self._on_matched_publishers)
        self.get_logger().info(
            f"recording {len(self._connections)} topics to {self.bag_path} ({storage_name})"
            + (f", waiting for unknown topics to appear: {self._pending}" if self._pending else ""))

    def _subscribe(self, topic: str, msgtype: str, qos: QoSProfile) -> None:
        """Register the bag connection and the raw subscription of one topic."""
        self._connections[topic] = self._writer.add_connection(
            topic, msgtype, typestore=self._typestore, offered_qos_profiles=[_bag_qos(qos)])
        self._topic_subscriptions[topic] = self.create_subscription(
            message_class(msgtype), topic, lambda data, info, t=topic: self._write(t, data, info), qos, raw=True)

    def _write(self, topic: str, data: bytes, info: dict) -> None:
        if self._stop_ns is not None:
            if info["source_timestamp"] > self._stop_ns:
                return  # published after the stop: the publishers go on, the recording has ended
            self._last_pre_stop_write = time.monotonic()
        self._writer.write(self._connections[topic], time.time_ns(), data)
        self.message_count += 1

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
        self._writer.close()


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
    recorder.get_logger().info(f"wrote {recorder.message_count} messages to {recorder.bag_path}")


def main(args: list[str] | None = None) -> None:
    spin_node(NODE_NAME, Recorder, startup_errors=(InvalidParameterError, WriterError), before_destroy=drain_and_close,
              args=args)


if __name__ == "__main__":
    main()
