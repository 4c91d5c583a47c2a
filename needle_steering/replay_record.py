"""
`needle-steering replay BAG --record OUT_BAG`: record what the graph says while a bag replays.

The node under test answers the replayed messages; this records its answers (by default every
topic in the graph but the replayed ones, /rosout and /parameter_events; `--record-topics`
names them instead, `--include-replayed` adds the replayed ones) into a rosbag2 MCAP bag
with ros/graph_recorder.py. Log times are the replayed clock: the log time of the bag
message published last, which is what rosbag2 records with `--use-sim-time` under the
replay's /clock. Recording starts only once every topic to record is subscribed and matched
to its publishers (and, with `--wait-for`, every topic those nodes publish), and ends once
the replay has ended and nothing has arrived for `--quiet` wall seconds.
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping, Sequence
from pathlib import Path
import shutil
import sys
import threading
import time

from .cmdline import BadInput, positive_float
from .rosenv import qualify

CLOCK_TOPIC = '/clock'
DISCOVERY_SETTLE_S = 1.0  # wall [s] to look for publishers when no node was named
DRAIN_TIMEOUT_S = 60.0    # wall [s] at most for the graph to go quiet after the replay
DEFAULT_QUIET_S = 1.0     # wall [s] without a message that ends the recording


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the recording options of `needle-steering replay` to `parser`."""
    parser.add_argument('--record', metavar='OUT_BAG',
                        help='record what the graph publishes during the replay to this new '
                        'bag directory (rosbag2, MCAP), log time = the replayed clock')
    parser.add_argument('--record-topics', nargs='+', metavar='TOPIC',
                        help='with --record: record only these topics (default: every topic '
                        'in the graph but the replayed ones, /rosout, /parameter_events)')
    parser.add_argument('--include-replayed', action='store_true',
                        help='with --record: record the replayed topics (and /clock) too')
    parser.add_argument('--quiet', type=positive_float, default=DEFAULT_QUIET_S, metavar='S',
                        help='with --record: stop once the replay has ended and no message '
                        f'arrived for S wall seconds (default {DEFAULT_QUIET_S:g})')


def check_arguments(args: argparse.Namespace) -> None:
    """
    Refuse recording options that cannot work, before anything is read or created.

    :raises BadInput: --record-topics or --include-replayed without --record, --record with
        --loop, an output that exists
    """
    if args.record is None:
        for option, value in (('--record-topics', args.record_topics),
                              ('--include-replayed', args.include_replayed)):
            if value:
                raise BadInput(f'{option} needs --record OUT_BAG')
        return
    if args.loop:
        raise BadInput('--record with --loop: a looping replay never ends')
    out = Path(args.record)
    if out.exists() and not (out.is_dir() and not any(out.iterdir())):
        raise BadInput(f'--record {out}: exists (give a new bag directory)')
    parent = out.resolve().parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir() or not _writable(parent):
        raise BadInput(f'--record {out}: cannot write there')
    if out.resolve() == Path(args.bag).resolve():
        raise BadInput(f'--record {out}: is the replayed bag')


def _writable(path: Path) -> bool:
    import os
    return os.access(path, os.W_OK)


class ReplayRecording:
    """The recorder of one replay: its node, spun in a thread of this process."""

    def __init__(self, context, args: argparse.Namespace, replayer,
                 types: Mapping[str, str]) -> None:
        """
        Open the bag and start discovering.

        :param replayer: replay.Replayer; its `now_ns` is the replayed clock
        :param types: the replayed topics' types (also used for named topics of the bag)
        """
        from rclpy.executors import SingleThreadedExecutor
        from .ros.graph_recorder import DEFAULT_EXCLUDED, GraphRecorderNode
        from .ros.qos import TOPIC_TYPES

        self.path = Path(args.record)
        if self.path.is_dir():
            self.path.rmdir()  # empty (checked): the writer creates it
        # Topics are named as under the root namespace and recorded where the graph has them
        # (under --namespace NS: /NS/..., the clock /NS/clock).
        namespace = getattr(args, 'namespace', '/')
        replayed = set(types) | {CLOCK_TOPIC}  # /clock also when another source drives it
        exclude = set(DEFAULT_EXCLUDED) | (
            set() if args.include_replayed else {qualify(t, namespace) for t in replayed})
        topics = args.record_topics
        if topics is not None and args.include_replayed:
            topics = list(dict.fromkeys([*topics, *sorted(types)]))
        if topics is not None:
            topics = [qualify(t, namespace) for t in topics]
        known = {qualify(t, namespace): m for t, m in {**TOPIC_TYPES, **types}.items()}
        self.node = GraphRecorderNode(
            self.path, topics, exclude=exclude, known_types=known,
            log_time_ns=lambda: replayer.now_ns, node_name='replay_recorder',
            nodes_namespace=namespace, context=context, start_parameter_services=False)
        self.quiet_s = args.quiet
        self._executor = SingleThreadedExecutor(context=context)
        self._executor.add_node(self.node)
        self._thread = threading.Thread(target=self._executor.spin, daemon=True)
        self._thread.start()
        self._started = time.monotonic()
        self._named_nodes = bool(args.wait_for)

    def wait_ready(self, nodes: Sequence[str], timeout_s: float) -> list[str]:
        """
        Wait until the recording would miss nothing; return what is still missing.

        Without named nodes, first look at the graph for DISCOVERY_SETTLE_S.
        """
        deadline = time.monotonic() + timeout_s
        settle = 0.0 if self._named_nodes else DISCOVERY_SETTLE_S
        while True:
            missing = self.node.not_ready(nodes)
            settled = time.monotonic() - self._started >= settle
            if (not missing and settled) or time.monotonic() >= deadline:
                return missing
            time.sleep(0.02)  # polling the graph: rclpy has no graph-change wait in Python

    def drain(self) -> bool:
        """Wait until nothing has arrived for `quiet_s`; return False on DRAIN_TIMEOUT_S."""
        deadline = time.monotonic() + DRAIN_TIMEOUT_S
        while self.node.quiet_for() < self.quiet_s:
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.02)  # waiting for silence: there is no event to wait on
        return True

    def summary(self) -> str:
        """Return 'recorded N messages on K topics to OUT (topic n, ...)'."""
        counts = self.node.message_counts
        total = sum(counts.values())
        listing = ', '.join(f'{topic} {n}' for topic, n in sorted(counts.items()))
        return (f'recorded {total} messages on {len(counts)} topics to {self.path}'
                + (f' ({listing})' if listing else ''))

    def close(self, keep: bool = True) -> None:
        """Stop spinning and finish the bag; with `keep` False, remove it (nothing recorded)."""
        self._executor.shutdown()
        if self._thread.is_alive():
            self._thread.join(timeout=5.0)
        self.node.destroy_node()
        for note in self.node.notes:
            print(f'needle-steering replay: note: {note}', file=sys.stderr)
        if not keep:
            shutil.rmtree(self.path, ignore_errors=True)
