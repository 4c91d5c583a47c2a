"""
Endpoint matches: what each node's own publishers and subscriptions have matched.

Discovery is per process. The orchestrator's view of the graph (every node with its
endpoints, its recorder matched with every publisher) says nothing of whether the tracker's
subscription has matched the device's truth publisher, or the replanner's the tracker's: each
participant matches its peers on its own, up to seconds apart on a loaded machine. A message
sent before its subscriber has matched is lost to it (volatile topics), and in lockstep a
lost sample holds the clock until the stall timeout (the soak's stalls, BENCHMARKS.md).

So each node reports its own matched counts (get_subscription_count of each publisher,
get_publisher_count of each subscription it made through node_main.Endpoints), polled every
POLL_S of wall time and published on every change on `needle/endpoint_matches`
(diagnostic_msgs/DiagnosticArray; one status named after the node, a key per endpoint,
`pub /needle/tip_pose` = '3'), latched: the orchestrator gets the newest report of each node
whenever it matches. The orchestrator (MatchWatcher) starts the clock only once every endpoint
of ros/graph.py has matched what the table promises (graph.expected_matches), and after a
respawn, once the new process's endpoints have.
"""

from __future__ import annotations

from collections.abc import Iterable
import threading

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.clock import Clock, ClockType
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from . import graph
from .conversions import diagnostics_to_msg

POLL_S = 0.05  # wall [s] between looks at the counts
# Latched: the newest report of a node is all the orchestrator needs.
REPORT_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=1,
    reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
# The watcher's: each node's latched report (one per writer) when it matches late.
WATCH_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=50,
    reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)


def _key(kind: str, topic: str) -> str:
    return f'{kind} {topic}'


class MatchReporter:
    """Publish a node's matched counts on every change (node side; node_main.Endpoints)."""

    def __init__(self, node, name: str) -> None:
        """:param name: the node's name in ros/graph.py (the status name)."""
        self._node = node
        self._name = name
        self._endpoints: list[tuple[str, str, object]] = []
        self._pub = None
        self._timer = None
        self._last: tuple | None = None

    def add(self, kind: str, topic: str, endpoint) -> None:
        """Watch a publisher ('pub') or subscription ('sub') of `topic` (a graph.py name)."""
        self._endpoints.append((kind, topic, endpoint))
        if self._pub is None:
            self._pub = self._node.create_publisher(
                DiagnosticArray, graph.relative(graph.ENDPOINT_MATCHES), REPORT_QOS)
            # Wall time: before the first clock step simulated time stands still.
            self._timer = self._node.create_timer(
                POLL_S, self.poll, clock=Clock(clock_type=ClockType.STEADY_TIME))

    def counts(self) -> dict[tuple[str, str], int]:
        """Return what each watched endpoint has matched now."""
        return {(kind, topic): (endpoint.get_subscription_count() if kind == 'pub'
                                else endpoint.get_publisher_count())
                for kind, topic, endpoint in self._endpoints}

    def poll(self) -> None:
        """Publish the counts if they changed since the last report."""
        counts = self.counts()
        state = tuple(sorted(counts.items()))
        if state == self._last:
            return
        self._last = state
        values = {_key(kind, topic): count for (kind, topic), count in sorted(counts.items())}
        self._pub.publish(diagnostics_to_msg(self._node.get_clock().now(), self._name, 'OK',
                                             'endpoint matches', values))

    def destroy(self) -> None:
        """Stop reporting and forget the endpoints (before they are destroyed)."""
        if self._timer is not None:
            self._node.destroy_timer(self._timer)
            self._node.destroy_publisher(self._pub)
        self._timer = self._pub = self._last = None
        self._endpoints = []


class MatchWatcher:
    """Keep the newest report of every node (orchestrator side)."""

    def __init__(self, node) -> None:
        """Subscribe on `node` (the orchestrator's, in the run's namespace)."""
        self._lock = threading.Lock()
        self._reports: dict[str, dict[tuple[str, str], int]] = {}
        # Since a node's death (mark): per other node and endpoint, the lowest and highest
        # count reported.
        self._seen: dict[str, dict[str, dict[tuple[str, str], list[int]]]] = {}
        self._sub = node.create_subscription(
            DiagnosticArray, graph.relative(graph.ENDPOINT_MATCHES), self._on_report, WATCH_QOS)

    def _on_report(self, msg) -> None:
        for status in msg.status:
            counts = {}
            for item in status.values:
                kind, _, topic = item.key.partition(' ')
                if item.value.isdigit():
                    counts[(kind, topic)] = int(item.value)
            with self._lock:
                self._reports[status.name] = counts
                for seen in self._seen.values():
                    ranges = seen.setdefault(status.name, {})
                    for key, count in counts.items():
                        low_high = ranges.setdefault(key, [count, count])
                        low_high[0] = min(low_high[0], count)
                        low_high[1] = max(low_high[1], count)

    def forget(self, name: str) -> None:
        """
        Drop a node's report (its process died: the new one reports afresh).

        From now on the other nodes' counts are followed (`peers_rejoined`): theirs still
        include the dead process's endpoints until its lease runs out.
        """
        with self._lock:
            self._reports.pop(name, None)
            self._seen[name] = {other: {key: [count, count] for key, count in counts.items()}
                                for other, counts in self._reports.items()}

    def peers_rejoined(self, name: str, specs: Iterable, recorded: Iterable[str],
                       peers: Iterable[str]) -> list[str]:
        """
        Return the endpoints of `peers` that have not matched the restarted node `name` yet.

        A peer's endpoint paired with the node has matched the new process once its count
        has been above what the table promises since the death (the dead process's and the
        new one's), or has been below it (the dead one's gone) and is back.
        """
        specs = list(specs)
        by_name = {spec.name: spec for spec in specs}
        node = by_name[name]
        recorded = frozenset(recorded)
        missing = []
        with self._lock:
            seen = {other: {key: list(r) for key, r in ranges.items()}
                    for other, ranges in self._seen.get(name, {}).items()}
            reports = {other: dict(counts) for other, counts in self._reports.items()}
        for peer in peers:
            if peer == name or peer not in by_name:
                continue
            expected = graph.expected_matches(by_name[peer], specs, recorded)
            for (kind, topic), want in expected.items():
                shared = (topic in node.subscribes if kind == 'pub' else topic in node.publishes)
                if not shared:
                    continue
                low, high = seen.get(peer, {}).get((kind, topic), [0, 0])
                now = reports.get(peer, {}).get((kind, topic), 0)
                if not (high > want or (low < want and now >= want)):
                    missing.append(f'{peer}: {kind} {topic} has not matched the new {name}')
        return missing

    def settle(self, name: str) -> None:
        """Stop following the other nodes' counts for a restarted node."""
        with self._lock:
            self._seen.pop(name, None)

    def report(self, name: str) -> dict[tuple[str, str], int] | None:
        """Return a node's newest counts, None before its first report."""
        with self._lock:
            counts = self._reports.get(name)
        return None if counts is None else dict(counts)

    def unmatched(self, specs: Iterable, recorded: Iterable[str],
                  names: Iterable[str] | None = None) -> list[str]:
        """
        Return what the nodes `names` (default: every spec's) have not matched yet; [] if all.

        :param specs: the run's NodeSpecs
        :param recorded: the topics the recorder subscribes to (names under the root)
        """
        specs = list(specs)
        recorded = frozenset(recorded)
        wanted = {spec.name for spec in specs} if names is None else set(names)
        missing = []
        for spec in specs:
            if spec.name not in wanted:
                continue
            counts = self.report(spec.name)
            if counts is None:
                missing.append(f'{spec.name} has not reported its endpoint matches')
                continue
            expected = graph.expected_matches(spec, specs, recorded)
            missing += [f'{spec.name}: {kind} {topic} matched {counts.get((kind, topic), 0)} '
                        f'of {want}' for (kind, topic), want in expected.items()
                        if counts.get((kind, topic), 0) < want]
        return missing
