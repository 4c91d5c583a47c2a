"""
The run recorded in a bag, as reports read it (docs/topics.md, "Bags" and "Report").

Reads the bag with bagio (rosbags; a bag whose recorder died is recovered chunk by chunk,
and the loss is stated), takes the truth from `/sim/tip_pose` and `/sim/targets`, the events
from `/needle/events`, and computes the report of core.report. Optional topics fill in the
rest: `/sim/scene` (std_msgs/String, the scene YAML; target names and obstacles, so the
clearance) and `/diagnostics` statuses named 'replanner' with a key 'replan_latency_s' (one
per replanning), `/needle/joint_states` (the device's encoders: the insertion length is
their forward travel, exact where a sampled path cuts corners; without them `cut_length` of
the true tip path). Without them, a scene file given by the caller names them; else targets are
named by their index and clearance and latencies are null. The strategy and seed come from
the `procedure_started` event's fields. Deaths and restarts of node processes (`node_died`,
`node_restarted` events, respawn.py) are listed as `node_events`. Times are message header
stamps (the nodes' clock, simulated time under `/clock`), the time base of the events. A bag
recorded under a namespace (`run --namespace NS`: /NS/needle/events, ...) is read under the
contract's names. No ROS client library is needed: the message objects are rosbags', read by
field name.

Below the commands that read bags (report, run, replay).
"""

from __future__ import annotations

from dataclasses import dataclass, field
import json
import math
from pathlib import Path

import numpy as np
import yaml

from .bagio import bag_namespace, BagContents, BagMessage, read_bag, without_namespace
from .cmdline import BadInput
from .core.encoders import forward_travel
from .core.report import compute_report, min_obstacle_clearance
from .core.scene import Scene
from .core.scene_yaml import parse_scene

TIP_TOPIC = '/sim/tip_pose'
TARGETS_TOPIC = '/sim/targets'
EVENTS_TOPIC = '/needle/events'
NODE_EVENTS = ('node_died', 'node_restarted')  # respawn.py
SCENE_TOPIC = '/sim/scene'
DIAGNOSTICS_TOPIC = '/diagnostics'
JOINTS_TOPIC = '/needle/joint_states'
INSERTION_JOINT = 'insertion'
# What a report reads (extract_run); the rest of a bag need not be decoded for it.
REPORT_TOPICS = (TIP_TOPIC, TARGETS_TOPIC, EVENTS_TOPIC, SCENE_TOPIC, DIAGNOSTICS_TOPIC,
                 JOINTS_TOPIC)
LATENCY_STATUS = 'replanner'
LATENCY_KEY = 'replan_latency_s'
DEADLINE_MISSES_KEY = 'deadline_misses'


@dataclass
class BagRun:
    """The series of one recorded run, in header-stamp order, SI units."""

    tip_stamps: np.ndarray        # (T,) [s]
    tip_positions: np.ndarray     # (T, 3) [m]
    target_stamps: np.ndarray     # (S,) [s]
    target_positions: np.ndarray  # (S, n, 3) [m]
    events: list[dict]
    scene: Scene | None
    latencies: np.ndarray | None  # (K,) [s]; None when no replanner diagnostics were recorded
    deadline_misses: int | None = None  # the replanner's count; None when not recorded
    # The insertion joint's readings (core.encoders.Reading, stamp order); None without them
    encoders: list | None = None
    notes: list[str] = field(default_factory=list)  # what the reader had to work around


def _seconds(stamp) -> float:
    return int(stamp.sec) + int(stamp.nanosec) * 1e-9


def _position(pose) -> list[float]:
    return [pose.position.x, pose.position.y, pose.position.z]


def _positions(pose_array) -> list:
    """Return a PoseArray's positions: rows (x, y, z) (as ros/cdr.py reads them, else made)."""
    positions = getattr(pose_array, 'positions', None)
    return positions if positions is not None else [_position(p) for p in pose_array.poses]


def _stamped(messages: list[BagMessage]) -> tuple[np.ndarray, list]:
    """Return header stamps [s] and the messages, sorted by stamp (stable)."""
    stamps = np.array([_seconds(m.message.header.stamp) for m in messages], dtype=float)
    order = np.argsort(stamps, kind='stable')
    return stamps[order], [messages[i].message for i in order]


def _scene_from_bag(contents: BagContents) -> Scene | None:
    messages = contents.topic(SCENE_TOPIC)
    if not messages:
        return None
    try:
        doc = yaml.safe_load(messages[-1].message.data)
    except yaml.YAMLError as exc:
        raise BadInput(f'{SCENE_TOPIC}: not YAML: {" ".join(str(exc).split())}') from None
    return parse_scene(doc, SCENE_TOPIC)


def _replanner_values(contents: BagContents, key: str) -> list[float]:
    """Return the values of `key` in the replanner's /diagnostics statuses, in bag order."""
    values = []
    for message in contents.topic(DIAGNOSTICS_TOPIC):
        for status in message.message.status:
            if status.name != LATENCY_STATUS and not status.name.startswith(
                    LATENCY_STATUS + ':'):
                continue
            for item in status.values:
                if item.key == key:
                    try:
                        values.append(float(item.value))
                    except ValueError:
                        continue
    return values


def _latencies(contents: BagContents) -> np.ndarray | None:
    values = _replanner_values(contents, LATENCY_KEY)
    return np.array(values, dtype=float) if values else None


def _deadline_misses(contents: BagContents) -> int | None:
    """Return the replanner's count of missed deadlines (None: not recorded)."""
    values = [v for v in _replanner_values(contents, DEADLINE_MISSES_KEY) if math.isfinite(v)]
    return int(max(values)) if values else None


def _encoder_readings(contents: BagContents) -> list | None:
    """Return the insertion joint's readings, None unless every joint state has it."""
    readings = []
    for message in contents.topic(JOINTS_TOPIC):
        msg = message.message
        try:
            i = list(msg.name).index(INSERTION_JOINT)
            depth, velocity = float(msg.position[i]), float(msg.velocity[i])
        except (ValueError, IndexError):
            return None
        if not (math.isfinite(depth) and math.isfinite(velocity)):
            return None
        stamp = msg.header.stamp
        readings.append((int(stamp.sec) * 10**9 + int(stamp.nanosec), depth, 0.0, velocity,
                         0.0))
    readings.sort(key=lambda r: r[0])  # stable: bag order within a stamp
    return readings or None


def extract_run(contents: BagContents, scene: Scene | None = None) -> BagRun:
    """
    Return the series of a bag's run.

    :param contents: from bagio.read_bag
    :param scene: the scene to use when the bag has no `/sim/scene`
    :raises BadInput: when the bag has no truth to report on
    """
    notes = []
    tips = contents.topic(TIP_TOPIC)
    if not tips:
        raise BadInput(f'{contents.path}: no {TIP_TOPIC} messages (the simulation truth)')
    targets = contents.topic(TARGETS_TOPIC)
    if not targets:
        raise BadInput(f'{contents.path}: no {TARGETS_TOPIC} messages (the simulation truth)')
    tip_stamps, tip_msgs = _stamped(tips)
    tip_positions = np.array([_position(m.pose) for m in tip_msgs], dtype=float).reshape(-1, 3)
    target_stamps, target_msgs = _stamped(targets)
    target_rows = [_positions(m) for m in target_msgs]
    counts = {len(rows) for rows in target_rows}
    if len(counts) != 1:
        raise BadInput(f'{TARGETS_TOPIC}: the number of targets changes ({sorted(counts)})')
    target_positions = np.array(target_rows, dtype=float).reshape(len(target_rows),
                                                                  counts.pop(), 3)
    events = []
    for message in contents.topic(EVENTS_TOPIC):
        try:
            event = json.loads(message.message.data)
        except ValueError:
            event = None
        if isinstance(event, dict) and isinstance(event.get('event'), str) and isinstance(
                event.get('stamp'), (int, float)):
            events.append(event)
        else:
            notes.append(f'{EVENTS_TOPIC}: skipped a message that is not an event: '
                         f'{message.message.data[:60]!r}')
    bag_scene = _scene_from_bag(contents)
    if bag_scene is None:
        if scene is None:
            notes.append(f'no {SCENE_TOPIC} and no --scene: targets are named by index, '
                         'obstacle clearance is not known')
    else:
        scene = bag_scene
    if scene is not None and len(scene.targets) != target_positions.shape[1]:
        raise BadInput(f'scene {scene.name} has {len(scene.targets)} targets, '
                       f'{TARGETS_TOPIC} carries {target_positions.shape[1]}')
    latencies = _latencies(contents)
    if latencies is None:
        notes.append(f'no {LATENCY_STATUS} {LATENCY_KEY} in {DIAGNOSTICS_TOPIC}: '
                     'replanning latency is not known')
    return BagRun(tip_stamps, tip_positions, target_stamps, target_positions, events, scene,
                  latencies, _deadline_misses(contents), encoders=_encoder_readings(contents),
                  notes=notes)


def open_bag(path: str | Path, topics=None, light: bool = False) -> BagContents:
    """
    Read the bag a command was given (bagio.read_bag, recovering a truncated one).

    Its topics come under the contract's names (bagio.without_namespace); the namespace it
    was recorded under is `namespace` of the result.

    :param topics: decode only these topics' messages, by the contract's names (None: all)
    :param light: poses, statuses and joint states as ros/cdr.py's light objects (the same
        field names, read 5-10x faster than rosbags' classes; for a report, not for replay)
    :raises BadInput: no such bag, or one that cannot be read
    """
    readers = None
    if light:
        from .ros.cdr import READERS as readers
    bag = Path(path)
    if not bag.exists():
        raise BadInput(f'{bag}: no such bag')
    try:
        contents = read_bag(bag, topics, readers)
        namespace = bag_namespace(contents.types)
        if topics is not None and namespace != '/':
            # Recorded under /NS: decode the namespaced names (the clock may be either).
            contents = read_bag(bag, [*topics, *(namespace + topic for topic in topics)],
                                readers)
    except (OSError, ValueError) as exc:
        raise BadInput(f'{bag}: cannot read the bag: {" ".join(str(exc).split())}') from None
    return without_namespace(contents)


def _started(events: list[dict]) -> dict | None:
    return next((e for e in events if e['event'] == 'procedure_started'), None)


def report_from_bag(run: BagRun) -> dict:
    """
    Return the report of a bag's run (docs/topics.md).

    Duration: from `procedure_started` (else the first tip sample) to `procedure_done`
    (else the last tip sample). Insertion length: the forward travel of the device's encoders
    (core.encoders.forward_travel) up to the end, else core.report.cut_length of the true tip
    path.
    """
    names = (run.scene.target_names() if run.scene is not None
             else [str(k) for k in range(run.target_positions.shape[1])])
    started = _started(run.events)
    done = next((e for e in run.events if e['event'] == 'procedure_done'), None)
    start = float(started['stamp']) if started else float(run.tip_stamps[0])
    end = float(done['stamp']) if done else float(run.tip_stamps[-1])
    clearance = None
    if run.scene is not None:
        clearance = min_obstacle_clearance(run.scene.obstacles, run.tip_stamps,
                                           run.tip_positions)
    strategy = started.get('strategy') if started else None
    seed = started.get('seed') if started else None
    length = None
    if run.encoders:
        length = forward_travel(run.encoders, round(end * 1e9))
    report = compute_report(
        run.scene.name if run.scene is not None else None,
        strategy if isinstance(strategy, str) else None,
        seed if isinstance(seed, int) and not isinstance(seed, bool) else None,
        run.tip_stamps, run.tip_positions, run.target_stamps, run.target_positions, names,
        run.events, clearance, run.latencies, end - start,
        deadline_misses=run.deadline_misses, insertion_length_m=length,
        world=run.scene.world.preset if run.scene is not None else None)
    report['node_events'] = node_events(run.events)
    return report


def node_events(events: list[dict]) -> list[dict]:
    """
    Return the deaths and restarts of node processes among a run's events (respawn.py).

    Only what the simulated run fixes (node, stamp, exit, restart number), not the wall
    time or process id, so two runs killed at the same time report the same.
    """
    keys = ('event', 'node', 'stamp', 'exit', 'restart')
    return [{key: event.get(key) for key in keys if key in event} for event in events
            if event.get('event') in NODE_EVENTS]
