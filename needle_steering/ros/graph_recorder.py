"""
A recorder of what other nodes publish: named topics, or every topic the graph shows.

`ros2 bag record` (with `-a` or topic names) is not in the PyPI wheels; `replay --record` and
the pytest plugin's recorder use this node. Unlike ros/recorder.py's BagRecorderNode, which
records a fixed list of the project's topics, it finds topics and their types in the graph
(a steady-clock timer looks again every `discover_period_s`) and adds each to the bag as it
appears, subscribing with the QoS of qos.TOPIC_QOS for the project's topics, else one that
matches every publisher it sees (reliable only when all of them are, likewise transient
local), as rosbag2's adaptive QoS does. Messages stay serialized (raw subscriptions).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from functools import partial
from pathlib import Path
import threading
import time

from rclpy.clock import Clock, ClockType
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from .interfaces import message_type
from .qos import qos_to_rosbag2, RECORDING_DEPTH, recording_qos, TOPIC_QOS
from ..bagio import BagWriter, DEFAULT_CHUNK_SIZE, DEFAULT_FLUSH_PERIOD_S

# Never recorded unless named: every node's log and parameter-event topics, and the nodes'
# endpoint match reports (ros/matches.py; relative: the recorder's namespace), graph upkeep
# as those are.
DEFAULT_EXCLUDED = ('/rosout', '/parameter_events', 'needle/endpoint_matches')
DISCOVER_PERIOD_S = 0.1


def adaptive_qos(publisher_profiles: Sequence[QoSProfile]) -> QoSProfile:
    """
    Return a recording profile that matches every given publisher.

    Reliable when they all are (a best-effort subscription would drop what a reliable
    publisher resends), transient local when they all are (to get their history).
    """
    reliable = bool(publisher_profiles) and all(
        p.reliability == ReliabilityPolicy.RELIABLE for p in publisher_profiles)
    latched = bool(publisher_profiles) and all(
        p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in publisher_profiles)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=RECORDING_DEPTH,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=(DurabilityPolicy.TRANSIENT_LOCAL if latched
                    else DurabilityPolicy.VOLATILE))


class GraphRecorderNode(Node):
    """Record named topics, or every topic of the graph but excluded ones, as they appear."""

    def __init__(self, bag_path: Path | str, topics: Iterable[str] | None = None, *,
                 exclude: Iterable[str] = DEFAULT_EXCLUDED,
                 known_types: Mapping[str, str] | None = None,
                 log_time_ns: Callable[[], int] | None = None,
                 discover_period_s: float = DISCOVER_PERIOD_S,
                 flush_period_s: float = DEFAULT_FLUSH_PERIOD_S,
                 chunk_size: int = DEFAULT_CHUNK_SIZE, node_name: str = 'graph_recorder',
                 nodes_namespace: str = '/', **kwargs) -> None:
        """
        Open the bag (empty) and start looking for topics.

        :param bag_path: bag directory to create (must not exist)
        :param topics: the topics to record; None: every topic in the graph but `exclude`
        :param exclude: topics not recorded when `topics` is None (hidden ones never are)
        :param known_types: topic -> type, used until the graph shows a topic's type; a
            named topic of a known type is subscribed at once
        :param log_time_ns: the log time of a message received now [ns]; default the node
            clock (simulated time with `use_sim_time`)
        :param nodes_namespace: the namespace of the nodes `not_ready` is given
        :param kwargs: passed to Node (context=, parameter_overrides=, ...)
        """
        super().__init__(node_name, **kwargs)
        self._nodes_namespace = nodes_namespace
        self._named = None if topics is None else [self.resolve_topic_name(t)
                                                   for t in topics]
        self._exclude = {self.resolve_topic_name(t) for t in exclude}
        self._known = {self.resolve_topic_name(t): m for t, m in (known_types or {}).items()}
        self._log_time_ns = log_time_ns or (lambda: self.get_clock().now().nanoseconds)
        self._writer = BagWriter(bag_path, {}, chunk_size=chunk_size,
                                 flush_period_s=flush_period_s, trim=False)
        self._lock = threading.Lock()
        self._recording: dict[str, object] = {}
        self._last_message = time.monotonic()
        self.received = 0
        self.notes: list[str] = []
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._flush_timer = self.create_timer(flush_period_s, self._writer.flush_if_due,
                                              clock=steady)
        self._discover_timer = self.create_timer(discover_period_s, self.discover,
                                                 clock=steady)
        if self._named is not None:
            for topic in self._named:
                if topic in self._known:
                    self._subscribe(topic, self._known[topic])

    @property
    def bag_path(self) -> Path:
        """The bag directory."""
        return self._writer.path

    @property
    def message_counts(self) -> dict[str, int]:
        """Messages recorded per topic so far."""
        return self._writer.message_counts

    def quiet_for(self) -> float:
        """Return the wall time since the last message arrived (or since the start) [s]."""
        return time.monotonic() - self._last_message

    def _wanted(self, topic: str) -> bool:
        if self._named is not None:
            return topic in self._named
        hidden = any(part.startswith('_') for part in topic.split('/'))
        return not hidden and topic not in self._exclude

    def discover(self) -> None:
        """Subscribe to the wanted topics the graph shows that are not recorded yet."""
        for topic, types in self.get_topic_names_and_types():
            if topic in self._recording or not self._wanted(topic):
                continue
            if len(types) > 1:
                self.notes.append(f'{topic} has {len(types)} types in the graph '
                                  f'({", ".join(types)}): recording {types[0]}')
            self._subscribe(topic, types[0])

    def _subscribe(self, topic: str, msgtype: str) -> None:
        with self._lock:
            if topic in self._recording:
                return
            if topic in TOPIC_QOS:
                offered = [TOPIC_QOS[topic]]
                profile = recording_qos(TOPIC_QOS[topic])
            else:
                offered = [info.qos_profile for info in self.get_publishers_info_by_topic(topic)]
                profile = adaptive_qos(offered)
            try:
                cls = message_type(msgtype)
                self._writer.add_topic(topic, msgtype, [qos_to_rosbag2(p) for p in offered])
            except (ImportError, AttributeError, KeyError, ValueError) as exc:
                self.notes.append(f'{topic}: cannot record type {msgtype} ({exc})')
                self._recording[topic] = None  # do not try again
                return
            # No QoS event handlers: fewer entities for the executor on every message.
            self._recording[topic] = self.create_subscription(
                cls, topic, partial(self._on_message, topic), profile, raw=True,
                event_callbacks=SubscriptionEventCallbacks(use_default_callbacks=False))

    def _on_message(self, topic: str, data: bytes) -> None:
        self._last_message = time.monotonic()
        if not self._writer.closed:
            self._writer.write(topic, self._log_time_ns(), data)
            self.received += 1

    def not_ready(self, nodes: Sequence[str] = ()) -> list[str]:
        """
        Return what keeps the recording from being complete from the first message.

        A named topic not subscribed yet or without a matched publisher; a subscribed topic
        whose publishers in the graph are not all matched yet; a topic one of `nodes`
        publishes that is wanted and not subscribed. [] when ready.
        """
        out = []
        with self._lock:
            subscriptions = dict(self._recording)
        if self._named is not None:
            out += [f'{topic}: no publisher in the graph yet' for topic in self._named
                    if topic not in subscriptions]
        for node in nodes:
            try:
                published = self.get_publisher_names_and_types_by_node(node, self._nodes_namespace)
            except Exception:  # noqa: BLE001 - not (or no longer) in the graph
                continue
            out += [f'{topic} (published by {node}) is not subscribed yet'
                    for topic, _ in published
                    if self._wanted(topic) and topic not in subscriptions]
        for topic, subscription in sorted(subscriptions.items()):
            if subscription is None:
                continue
            matched = subscription.get_publisher_count()
            total = self.count_publishers(topic)
            if matched < max(total, 1 if self._named is not None else 0):
                out.append(f'{topic}: {matched} of {max(total, 1)} publishers matched')
        return out

    def close(self) -> None:
        """Finish the bag (summary, footer, metadata.yaml); later messages are dropped."""
        self.destroy_timer(self._discover_timer)
        self.destroy_timer(self._flush_timer)
        self._writer.close()

    def destroy_node(self) -> None:
        """Stop subscribing, then finish the bag."""
        super().destroy_node()
        self._writer.close()
