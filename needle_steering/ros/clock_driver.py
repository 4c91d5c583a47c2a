"""
The orchestrator's node: drives /clock, records the run, and watches it go.

One node does three jobs because they share the hot path of a lockstep run (every clock
step waits for the nodes' answers, so each callback in this process is on the critical path):

- it publishes simulated time on /clock when the stepping thread calls `publish_clock`;
- it records every topic to a rosbag2 MCAP bag: it is a ros/recorder.py BagRecorderNode
  whose log time is the simulated time it has published last (what rosbag2 records with
  `--use-sim-time`, without a /clock subscription of its own), and it writes each /clock
  message it publishes straight into the bag;
- it follows how far each timer-driven node has got (the newest header stamp on its topic,
  read from the CDR bytes without decoding), and decodes the procedure's events and the
  diagnostics' deadline-miss counts.

Against a BagRecorderNode beside a separate clock node, this drops two /clock
subscriptions, their callbacks every step and the duplicate subscriptions of watched topics:
measured 6.6x -> 8.8x on the stand-in loop (2 cores, loaded). Subscriptions and the publisher
carry no QoS event handlers and the node no parameter services, so each executor wait
handles fewer entities. Waiting is on a condition that every callback notifies.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
import struct
import threading
import time

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.event_handler import PublisherEventCallbacks
from rclpy.serialization import deserialize_message
from std_msgs.msg import String

from .conversions import event_from_msg, message_type
from .qos import CLOCK_QOS
from .recorder import BagRecorderNode
from ..bagio import DEFAULT_CHUNK_SIZE, DEFAULT_FLUSH_PERIOD_S
from ..rosenv import clock_topic, qualify

CLOCK_TOPIC = '/clock'
CLOCK_TYPE = 'rosgraph_msgs/msg/Clock'
EVENTS_TOPIC = '/needle/events'
DIAGNOSTICS_TOPIC = '/diagnostics'
# The diagnostic key value in which the replanner counts its missed replanning deadlines.
DEADLINE_MISSES_KEY = 'deadline_misses'
_NEVER = -1
_CDR_LE = b'\x00\x01\x00\x00'
_STAMP = struct.Struct('<iI')      # builtin_interfaces/Time: int32 sec, uint32 nanosec
_STAMP_BE = struct.Struct('>iI')
_NS_PER_S = 10**9


def clock_cdr(t_ns: int) -> bytes:
    """Return the exact CDR bytes of a rosgraph_msgs/Clock at `t_ns` [ns] (12 bytes)."""
    sec, nanosec = divmod(int(t_ns), _NS_PER_S)
    return _CDR_LE + _STAMP.pack(sec, nanosec)


def header_stamp_ns(data: bytes) -> int:
    """
    Return the header stamp [ns] of a serialized message whose first field is a Header.

    The stamp is the first 8 payload bytes after the 4-byte CDR encapsulation header.
    """
    if len(data) < 12:
        raise ValueError('too short for a stamped message')
    layout = _STAMP if data[1] else _STAMP_BE
    sec, nanosec = layout.unpack_from(data, 4)
    return sec * _NS_PER_S + nanosec


class ClockDriverNode(BagRecorderNode):
    """Publish /clock on request, record every topic, follow progress, events and health."""

    def __init__(self, bag_path: Path | str, topics: Mapping[str, str],
                 watched_topics: Iterable[str] = (), *,
                 flush_period_s: float = DEFAULT_FLUSH_PERIOD_S,
                 chunk_size: int = DEFAULT_CHUNK_SIZE,
                 node_name: str = 'orchestrator', namespace: str = '/',
                 exist_ok: bool = False, self_written: Iterable[str] = (), **kwargs) -> None:
        """
        Open the bag, create the /clock publisher and subscribe to every other topic.

        :param bag_path: bag directory to create (must not exist)
        :param topics: topic -> interface type to record; /clock is recorded as published
        :param watched_topics: recorded topics (with a Header first) whose newest stamp tells
            how far their publisher has got in simulated time
        :param flush_period_s: longest time a received message waits in memory [s] (wall)
        :param chunk_size: MCAP chunk size [bytes]
        :param node_name: ROS node name
        :param namespace: the run's namespace (the node's, and its topics' and clock's: `topics`
            and `watched_topics` are named as under the root, docs/topics.md)
        :param exist_ok: the bag directory may exist without a bag (the node logs in it)
        :param self_written: topics this node publishes and records itself (`publish_own`), as
            /clock, rather than receiving them back through DDS
        :param kwargs: passed to Node (context=, ...)
        """
        topics = dict(topics)
        watched = list(watched_topics)
        unknown = sorted(set(watched) - set(topics))
        if unknown:  # before the bag is opened: nothing half-written
            raise ValueError(f'watched topic {unknown[0]} is not recorded')
        super().__init__(bag_path, topics, flush_period_s=flush_period_s, chunk_size=chunk_size,
                         self_written=[CLOCK_TOPIC, *self_written], node_name=node_name,
                         start_parameter_services=False, namespace=namespace,
                         exist_ok=exist_ok, **kwargs)
        # Recorded (qualified) name -> the name under the root, which the rest of the node uses.
        self._contract = {qualify(topic, namespace): topic for topic in topics}
        self._condition = threading.Condition()
        self._now_ns = 0
        self._clock_started = False
        self._record_clock = CLOCK_TOPIC in topics
        self._clock_name = clock_topic(namespace)
        self._namespace = namespace
        self._clock_pub = self.create_publisher(
            message_type(CLOCK_TYPE), self._clock_name, CLOCK_QOS,
            event_callbacks=PublisherEventCallbacks(use_default_callbacks=False))
        self._progress = {topic: _NEVER for topic in watched}
        self._arrivals = dict.fromkeys(self._progress, 0)
        self._events: list[dict] = []
        self._done = False
        self._deadline_misses: dict[str, int] = {}
        self._latest: dict[str, bytes] = {}
        self._listeners: list[Callable[[str, int, bytes], None]] = []

    # --- Callbacks (executor thread) ----------------------------------------------------------

    def _log_time_ns(self) -> int:
        # The simulated time published last: no /clock subscription of its own.
        return self._now_ns

    def _on_message(self, topic: str, data: bytes) -> None:
        if self._writer.closed:
            return
        super()._on_message(topic, data)
        topic = self._contract.get(topic, topic)
        self._latest[topic] = data  # what a restarted node may need (respawn.py)
        for listener in self._listeners:
            listener(topic, self._now_ns, data)
        if topic in self._progress:
            stamp = header_stamp_ns(data)
            with self._condition:
                self._progress[topic] = max(self._progress[topic], stamp)
                self._arrivals[topic] += 1
                self._condition.notify_all()
        elif topic == EVENTS_TOPIC:
            self._on_event(data)
        elif topic == DIAGNOSTICS_TOPIC:
            self._on_diagnostics(data)

    def _on_event(self, data: bytes) -> None:
        try:
            event = event_from_msg(deserialize_message(data, String))
        except ValueError:
            return  # not an event object: recorded, not followed
        with self._condition:
            self._events.append(event)
            self._done = self._done or event['event'] == 'procedure_done'
            self._condition.notify_all()

    def _on_diagnostics(self, data: bytes) -> None:
        msg = deserialize_message(data, DiagnosticArray)
        with self._condition:
            for status in msg.status:
                for value in status.values:
                    if value.key == DEADLINE_MISSES_KEY and value.value.isdigit():
                        self._deadline_misses[status.name] = max(
                            self._deadline_misses.get(status.name, 0), int(value.value))

    # --- Stepping thread ----------------------------------------------------------------------

    def publish_clock(self, t_ns: int) -> None:
        """Publish simulated time `t_ns` [ns] on /clock (and record it)."""
        data = clock_cdr(t_ns)
        self._now_ns = int(t_ns)
        self._clock_started = True
        self._clock_pub.publish(data)
        if self._record_clock and not self._writer.closed:
            self._writer.write(self._clock_name, self._now_ns, data)
        for listener in self._listeners:
            listener(CLOCK_TOPIC, self._now_ns, data)

    def publish_own(self, publisher, topic: str, data: bytes) -> None:
        """
        Publish CDR bytes on one of this node's self-written topics and record them.

        Logged at the simulated time published last, as a received message would be; the
        listeners get them too (the live view). Called from the executor thread.
        """
        publisher.publish(data)
        if not self._writer.closed:
            self._writer.write(qualify(topic, self._namespace), self._now_ns, data)
        for listener in self._listeners:
            listener(topic, self._now_ns, data)

    def repeat_clock(self) -> None:
        """
        Publish the current simulated time again (not recorded).

        /clock is best effort, as every node's time source subscribes to it: a lost message
        would leave a node behind until the next step, so a waiting clock repeats itself.
        The same time again changes nothing in a node that has it.
        """
        if self._clock_started:
            self._clock_pub.publish(clock_cdr(self._now_ns))

    @property
    def clock_ns(self) -> int:
        """The simulated time published last [ns]."""
        return self._now_ns

    @property
    def clock_subscribers(self) -> int:
        """Subscriptions matched with the /clock publisher."""
        return self._clock_pub.get_subscription_count()

    def add_listener(self, listener: Callable[[str, int, bytes], None]) -> None:
        """
        Call `listener(topic, log time [ns], CDR bytes)` with every message recorded.

        The topic is named as under the root (docs/topics.md), whatever the run's namespace.

        Before the executor spins (not thread-safe); /clock comes from the stepping thread,
        the rest from the executor's.
        """
        self._listeners.append(listener)

    def latest(self, topic: str) -> bytes | None:
        """Return the newest message on a recorded topic (root name; CDR), None before one."""
        return self._latest.get(topic)

    def progress_ns(self, topic: str) -> int:
        """Return the newest stamp seen on a watched topic [ns] (-1 before the first one)."""
        with self._condition:
            return self._progress[topic]

    def arrivals(self, topic: str) -> int:
        """Return how many messages of a watched topic arrived."""
        with self._condition:
            return self._arrivals[topic]

    @property
    def events(self) -> list[dict]:
        """The events received so far, in arrival order."""
        with self._condition:
            return list(self._events)

    @property
    def done(self) -> bool:
        """Whether a procedure_done event has arrived."""
        with self._condition:
            return self._done

    @property
    def deadline_misses(self) -> dict[str, int]:
        """Missed replanning deadlines per diagnostic status name (the largest count seen)."""
        with self._condition:
            return dict(self._deadline_misses)

    def wait(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        """
        Wait until `predicate()` holds, re-checking whenever a watched message arrives.

        :param timeout_s: longest wait [s] (wall time)
        :returns: the predicate's last value
        """
        deadline = time.monotonic() + timeout_s
        with self._condition:
            while not predicate():
                remaining = deadline - time.monotonic()
                if remaining <= 0.0:
                    return bool(predicate())
                self._condition.wait(remaining)
            return True
