"""
In-process bag recorder: raw subscriptions written to a rosbag2 MCAP bag as they arrive.

There is no rosbag2_py from PyPI; this node is `ros2 bag record` for the project's topics.
Messages stay serialized end to end (raw subscriptions), so recording costs no decoding.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from functools import partial
from pathlib import Path

from rclpy.clock import Clock, ClockType
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.node import Node
from rclpy.qos import QoSProfile

from .conversions import message_type
from .qos import ANY_QOS, qos_to_rosbag2, recording_qos, TOPIC_QOS, TOPIC_TYPES
from ..bagio import BagWriter, DEFAULT_CHUNK_SIZE, DEFAULT_FLUSH_PERIOD_S
from ..rosenv import qualify


class BagRecorderNode(Node):
    """
    Record topics to a bag, stamping each message with its receive time on the node clock.

    With `use_sim_time` (a parameter override) and a /clock publisher, log times are
    simulated time, as rosbag2 records them with `--use-sim-time`.
    """

    def __init__(self, bag_path: Path | str,
                 topics: Mapping[str, str] | Iterable[tuple[str, str]] | None = None, *,
                 qos: Mapping[str, QoSProfile] | None = None,
                 flush_period_s: float = DEFAULT_FLUSH_PERIOD_S,
                 chunk_size: int = DEFAULT_CHUNK_SIZE, self_written: Iterable[str] = (),
                 node_name: str = 'bag_recorder', namespace: str | None = None,
                 exist_ok: bool = False, keep: Iterable[str] = (), **kwargs) -> None:
        """
        Open the bag and subscribe.

        :param bag_path: bag directory to create (must not exist)
        :param topics: (topic, type name such as 'std_msgs/msg/String') pairs; every topic of
            qos.TOPIC_TYPES when None
        :param qos: per-topic publisher profiles for topics outside qos.TOPIC_QOS; a topic in
            neither is subscribed best effort and volatile, which matches any publisher
        :param flush_period_s: longest time a received message waits in memory [s] (wall
            time, so the bound holds when simulated time stalls)
        :param chunk_size: MCAP chunk size [bytes]
        :param self_written: topics of the bag the node writes itself (`_writer.write`), not
            subscribed to
        :param exist_ok: the bag directory may exist without a bag (bagio.BagWriter)
        :param keep: topics (named as `topics`) also kept in memory as written (`kept`)
        :param namespace: the run's namespace: `topics` are named as under the root
            (docs/topics.md) and recorded under it (rosenv.qualify: /NS/needle/..., /NS/clock);
            None: topics are resolved as the node resolves names
        :param kwargs: passed to Node (context=, parameter_overrides=, cli_args=, ...)
        """
        if namespace is not None:
            kwargs['namespace'] = namespace
        super().__init__(node_name, **kwargs)

        def resolve(topic: str) -> str:
            if namespace is None:
                return self.resolve_topic_name(topic)
            return qualify(topic, namespace)

        topics = TOPIC_TYPES if topics is None else topics
        pairs = list(topics.items()) if isinstance(topics, Mapping) else list(topics)
        overrides = dict(qos or {})
        resolved: dict[str, str] = {}
        profiles: dict[str, QoSProfile] = {}
        for topic, msgtype in pairs:
            name = resolve(topic)
            resolved[name] = msgtype
            default = TOPIC_QOS.get(topic, TOPIC_QOS.get(name, ANY_QOS))
            profiles[name] = overrides.get(topic, default)
        self._writer = BagWriter(
            bag_path, resolved, chunk_size=chunk_size, flush_period_s=flush_period_s,
            offered_qos={name: [qos_to_rosbag2(profile)] for name, profile in profiles.items()},
            trim=False, exist_ok=exist_ok,  # wire bytes are exact CDR payloads
            keep={resolve(topic) for topic in keep})
        # No QoS event handlers: fewer entities for the executor on every message.
        skip = {resolve(topic) for topic in self_written}
        self._recording = {
            name: self.create_subscription(
                message_type(msgtype), name, partial(self._on_message, name),
                recording_qos(profiles[name]), raw=True,
                event_callbacks=SubscriptionEventCallbacks(use_default_callbacks=False))
            for name, msgtype in resolved.items() if name not in skip
        }
        self._flush_timer = self.create_timer(
            flush_period_s, self._writer.flush_if_due,
            clock=Clock(clock_type=ClockType.STEADY_TIME))

    @property
    def bag_path(self) -> Path:
        """The bag directory."""
        return self._writer.path

    @property
    def message_counts(self) -> dict[str, int]:
        """Messages recorded per (resolved) topic so far."""
        return self._writer.message_counts

    def kept(self, readers=None):
        """Return the kept topics' messages as recorded (bagio.BagWriter.kept), resolved names."""
        return self._writer.kept(readers)

    def matched_publishers(self) -> dict[str, int]:
        """Return the number of publishers matched with each recording subscription."""
        return {topic: sub.get_publisher_count() for topic, sub in self._recording.items()}

    def _log_time_ns(self) -> int:
        """Return the log time of a message received now: the node clock [ns]."""
        return self.get_clock().now().nanoseconds

    def _on_message(self, topic: str, data: bytes) -> None:
        if not self._writer.closed:
            self._writer.write(topic, self._log_time_ns(), data)

    def close(self) -> None:
        """Finish the bag (summary, footer, metadata.yaml); later messages are dropped."""
        self.destroy_timer(self._flush_timer)
        self._writer.close()

    def destroy_node(self) -> None:
        """Stop subscribing, then finish the bag."""
        super().destroy_node()
        self._writer.close()
