"""
`needle-steering replay BAG_DIR`: publish a recorded bag again, on its own recorded clock.

For RViz or Foxglove, or for a node under test started with `use_sim_time:=true`: the bag's
messages go out in log-time order on publishers of their recorded types, with the QoS of
ros/qos.py (so latched topics reach late subscribers), and /clock follows the recording: the
bag's own /clock messages when it has them, else one /clock per distinct log time. Pacing is
`--speed` simulated seconds per wall second of the log times.

Messages are read with bagio.read_bag (a bag whose recorder died is recovered chunk by chunk)
and serialized back to CDR with the Jazzy type store, so publishing costs no rclpy message
construction. The graph is private (a domain id from the process id, loopback discovery) unless
`--domain-id` says otherwise: to replay into another terminal's graph, give that terminal's
ROS_DOMAIN_ID (`--domain-id $ROS_DOMAIN_ID`) and start its nodes with
ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST (the replay's range) or pass `--discovery-range`.

With `--record OUT_BAG`, what the graph publishes meanwhile is recorded (replay_record.py);
`needle-steering compare` then holds it to a reference bag.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
import sys
import time

from . import replay_record
from .cmdline import BadInput, speed_arg
from .rosenv import (add_network_arguments, choose_domain_id, environment, init_ros,
                     network_environment, qualify)

CLOCK_TOPIC = '/clock'
CLOCK_TYPE = 'rosgraph_msgs/msg/Clock'
WAIT_TIMEOUT_S = 60.0  # wall [s] for --wait-for nodes to appear and match
ACK_TIMEOUT_S = 5.0    # wall [s] for subscribers to acknowledge the last reliable messages
NS_PER_S = 10**9


@dataclass(frozen=True)
class ReplayItem:
    """One message to publish: when (log time), where, and its CDR bytes."""

    t_ns: int        # log time [ns]: the replay clock
    topic: str
    data: bytes


def replay_items(contents, topics: Iterable[str] | None = None,
                 clock: bool = True) -> tuple[list[ReplayItem], dict[str, str]]:
    """
    Return the messages to publish, in log-time order, and the topic types.

    :param contents: bagio.BagContents
    :param topics: topics to replay (all when None); /clock is added when `clock` is set
    :param clock: publish /clock: the bag's own messages if it recorded /clock, else a Clock
        at each distinct log time of the replayed messages
    :raises BadInput: a requested topic the bag does not have
    """
    from .bagio import jazzy_typestore
    store = jazzy_typestore()
    wanted = set(contents.types) if topics is None else set(topics)
    missing = sorted(wanted - set(contents.types))
    if missing:
        raise BadInput(f'{contents.path}: no topic {missing[0]} in the bag '
                       f'(it has {", ".join(sorted(contents.types))})')
    recorded_clock = CLOCK_TOPIC in contents.types and bool(contents.topic(CLOCK_TOPIC))
    if clock and recorded_clock:
        wanted.add(CLOCK_TOPIC)
    elif not clock:
        wanted.discard(CLOCK_TOPIC)
    items, last_clock_ns = [], None
    clock_cls = store.types[CLOCK_TYPE]
    time_cls = store.types['builtin_interfaces/msg/Time']
    for message in contents.messages:
        if message.topic not in wanted:
            continue
        if clock and not recorded_clock and message.log_time_ns != last_clock_ns:
            last_clock_ns = message.log_time_ns
            sec, nanosec = divmod(message.log_time_ns, NS_PER_S)
            stamp = clock_cls(clock=time_cls(sec=sec, nanosec=nanosec))
            items.append(ReplayItem(message.log_time_ns, CLOCK_TOPIC,
                                    bytes(store.serialize_cdr(stamp, CLOCK_TYPE))))
        items.append(ReplayItem(message.log_time_ns, message.topic,
                                bytes(store.serialize_cdr(message.message, message.msgtype))))
    types = {topic: contents.types[topic] for topic in wanted if topic in contents.types}
    if clock:
        types[CLOCK_TOPIC] = CLOCK_TYPE
    return items, types


class Replayer:
    """Publishers for a bag's topics and the paced publishing loop (no node of its own)."""

    def __init__(self, node, types: Mapping[str, str], namespace: str = '/') -> None:
        """
        Create one publisher per topic, with the profile of qos.TOPIC_QOS.

        A topic outside TOPIC_QOS gets reliable, volatile, depth 10: a reliable publisher
        matches reliable and best-effort subscribers alike. Topics are named as under the
        root namespace (bag_run.open_bag) and published under `namespace` (/NS/..., the clock
        on /NS/clock), as `run --namespace` records them.
        """
        from rclpy.qos import QoSProfile
        from .ros.interfaces import message_type
        from .ros.qos import TOPIC_QOS
        self.publishers = {
            topic: node.create_publisher(message_type(msgtype), qualify(topic, namespace),
                                         TOPIC_QOS.get(topic, QoSProfile(depth=10)))
            for topic, msgtype in types.items()
        }
        self.namespace = namespace
        self.now_ns = 0  # log time of the message published last: the replayed clock [ns]

    def play(self, items: Sequence[ReplayItem], speed: float | None,
             should_stop: Callable[[], bool] = lambda: False) -> int:
        """
        Publish `items` paced by their log times; return how many were published.

        :param speed: simulated seconds per wall second; None: as fast as possible
        """
        if not items:
            return 0
        t0, start, count = items[0].t_ns, time.monotonic(), 0
        self.now_ns = max(self.now_ns, t0)
        for item in items:
            if should_stop():
                break
            if speed is not None:
                pause = start + (item.t_ns - t0) / NS_PER_S / speed - time.monotonic()
                if pause > 0.0:
                    time.sleep(pause)  # pacing to the wall clock, not a wait for an event
            self.now_ns = item.t_ns
            self.publishers[item.topic].publish(item.data)
            count += 1
        return count

    def flush(self, timeout_s: float) -> None:
        """Wait until reliable subscribers acknowledged everything (or `timeout_s` [s])."""
        from rclpy.duration import Duration
        deadline = time.monotonic() + timeout_s
        for publisher in self.publishers.values():  # best-effort ones return at once
            remaining = max(0.0, deadline - time.monotonic())
            publisher.wait_for_all_acked(Duration(nanoseconds=int(remaining * 1e9)))


def wait_for_nodes(node, replayer: Replayer, names: Sequence[str], timeout_s: float) -> list[str]:
    """
    Wait until every named node is in the graph and matched to the replayed topics it uses.

    For each replayed topic a named node subscribes to, the replay's publisher must count at
    least as many matched subscriptions as there are named nodes subscribing to it.

    :returns: what is still missing after `timeout_s` [s] ([] when all is connected)
    """
    def missing() -> list[str]:
        namespace = replayer.namespace
        present = {name for name, ns in node.get_node_names_and_namespaces() if ns == namespace}
        out, need = [], {}
        for name in names:
            if name not in present:
                out.append(f'node {name} is not in the graph')
                continue
            try:
                found = node.get_subscriber_names_and_types_by_node(name, namespace)
                subs = {t for t, _ in found}
            except Exception:  # noqa: BLE001 - it left between the two queries
                subs = set()
            for topic in replayer.publishers:
                if qualify(topic, namespace) in subs:
                    need[topic] = need.get(topic, 0) + 1
            if not subs:
                out.append(f'node {name} has no subscriptions yet')
        for topic, count in sorted(need.items()):
            matched = replayer.publishers[topic].get_subscription_count()
            if matched < count:
                out.append(f'{topic}: {matched} of {count} subscriptions matched')
        return out

    deadline = time.monotonic() + timeout_s
    while True:
        remaining = missing()
        if not remaining or time.monotonic() >= deadline:
            return remaining
        time.sleep(0.02)  # polling the graph: rclpy has no graph-change wait in Python


# --- Command line -------------------------------------------------------------------------------

def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of `needle-steering replay` to `parser`."""
    parser.add_argument('bag', metavar='BAG_DIR', help='rosbag2 bag directory (MCAP storage)')
    parser.add_argument('--speed', type=speed_arg, default=1.0, metavar='X',
                        help='simulated seconds per wall second (default 1: as recorded; '
                        '"max": as fast as possible)')
    parser.add_argument('--topics', nargs='+', metavar='TOPIC',
                        help='replay only these topics (and /clock)')
    parser.add_argument('--no-clock', action='store_true',
                        help='do not publish /clock (when another source drives time)')
    parser.add_argument('--loop', action='store_true',
                        help='start over at the end until interrupted (time jumps back)')
    parser.add_argument('--wait-for', action='append', default=[], metavar='NODE',
                        help='before publishing, wait until node NODE is in the graph and '
                        'subscribed to the replayed topics it uses (repeatable)')
    add_network_arguments(parser)
    replay_record.add_arguments(parser)


def run(args: argparse.Namespace) -> int:
    """Run `needle-steering replay`; return the exit code."""
    from .bag_run import open_bag
    replay_record.check_arguments(args)
    bag = Path(args.bag)
    # Decode only what is replayed (the sample bag: 1.3 s instead of 4.9 s on a loaded machine).
    contents = open_bag(bag, None if args.topics is None else [*args.topics, CLOCK_TOPIC])
    items, types = replay_items(contents, args.topics, clock=not args.no_clock)
    if not items:
        raise BadInput(f'{bag}: nothing to replay')
    if contents.recovered:
        loss = contents.loss
        print(f'bag {bag} was not closed by its recorder: replaying the '
              f'{loss.messages_recovered} messages of {loss.chunks_recovered} complete chunks; '
              f'{loss.bytes_lost} of {loss.bytes_total} bytes unreadable (the open chunk)',
              file=sys.stderr)
    domain = args.domain_id if args.domain_id is not None else choose_domain_id()
    duration = (items[-1].t_ns - items[0].t_ns) / NS_PER_S
    speed_text = 'max' if args.speed is None else f'{args.speed:g}x'
    where = '' if args.namespace == '/' else f' under {args.namespace}'
    print(f'replaying {len(items)} messages on {len(types)} topics{where} ({duration:.2f} s '
          f'at {speed_text}) on ROS_DOMAIN_ID={domain} ROS_AUTOMATIC_DISCOVERY_RANGE='
          f'{args.discovery_range}', file=sys.stderr, flush=True)
    return _replay(items, types, args, domain)


def _replay(items: Sequence[ReplayItem], types: Mapping[str, str], args: argparse.Namespace,
            domain: int) -> int:
    import rclpy
    from rclpy.context import Context
    from rclpy.node import Node

    context = Context()
    with environment(network_environment(args.discovery_range, args.static_peers)):
        init_ros(context, domain)
        node = recording = None
        keep = False  # the recorded bag, once anything may have been recorded
        try:
            node = Node('bag_replay', context=context, start_parameter_services=False,
                        namespace=args.namespace)
            replayer = Replayer(node, types, args.namespace)
            if args.record:
                recording = replay_record.ReplayRecording(context, args, replayer, types)
            if args.wait_for:
                missing = wait_for_nodes(node, replayer, args.wait_for, WAIT_TIMEOUT_S)
                if missing:
                    print(f'needle-steering replay: not connected after {WAIT_TIMEOUT_S:g} s: '
                          + '; '.join(missing), file=sys.stderr)
                    return 1
            if recording is not None:
                replayer.now_ns = items[0].t_ns  # what a node says before the first message
                missing = recording.wait_ready(args.wait_for, WAIT_TIMEOUT_S)
                if missing:
                    print(f'needle-steering replay: --record not ready after '
                          f'{WAIT_TIMEOUT_S:g} s: ' + '; '.join(missing), file=sys.stderr)
                    return 1
                keep = True
            total = replayer.play(items, args.speed)
            while args.loop:
                total += replayer.play(items, args.speed)
            replayer.flush(ACK_TIMEOUT_S)
            print(f'published {total} messages', file=sys.stderr)
            if recording is not None:
                if not recording.drain():
                    print(f'needle-steering replay: warning: the graph was still publishing '
                          f'{replay_record.DRAIN_TIMEOUT_S:g} s after the replay ended',
                          file=sys.stderr)
                print(recording.summary(), file=sys.stderr)
        except KeyboardInterrupt:
            print('needle-steering replay: interrupted', file=sys.stderr)
        finally:
            if recording is not None:
                recording.close(keep=keep)
            if node is not None:
                node.destroy_node()
            rclpy.try_shutdown(context=context)
    return 0
