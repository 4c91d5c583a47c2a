"""
The report of one closed-loop run (docs/topics.md), from its true time series.

Shared by `needle-steering simulate` (a RunRecord of the in-process loop) and
`needle-steering report` (the topics of a recorded bag), so both state the same numbers the
same way. Pure functions over numpy arrays; SI units (m, s) in, SI units in the report.

Targeting error (docs/topics.md): for a `target_reached` event at time t, the distance between the
true tip and the true target, each from its sample nearest to t (on a tie, the earlier one).

Insertion length (docs/topics.md: tissue cut, forward insertion only) is given when the source
knows it (the simulation truth counts every forward increment of the inserted length). From
tip positions alone `cut_length` tells insertion from retraction geometrically: retraction
retraces the path the needle cut (thesis 4.3.1), so a sample lying back on the current
branch (within `tol`, behind the tip) is retraction and shortens the branch to that point;
any other motion is forward insertion and adds its chord. Forward motion after a retraction
(a new branch from a retraction state, or a re-insertion along an old channel, which cuts
again) starts from where the retraction stopped. Accurate to about one sample's travel at
each switch between retraction and insertion that falls between two samples.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
import dataclasses
import math

import numpy as np

from .scene import Obstacle, ObstacleSet

# Tip positions closer than this to the branch already cut count as retracing it [m]: far
# above the chord-to-arc gap of 25 Hz samples (0.2 mm chords, 5 cm radius: 0.1 um), far
# below the motion of one sample.
RETRACE_TOL = 1e-5


def nearest_indices(stamps: np.ndarray, t: np.ndarray | float) -> np.ndarray:
    """
    Return the index of the sample nearest to each time; on a tie, the earlier sample.

    :param stamps: sample times, sorted ascending, shape (n >= 1,) [s]
    :param t: query times [s], scalar or shape (m,)
    :returns: indices into `stamps`, shape of `t`
    """
    stamps = np.asarray(stamps, dtype=float)
    t = np.asarray(t, dtype=float)
    if stamps.size == 0:
        raise ValueError('no samples to take the nearest of')
    if stamps.size == 1:
        return np.zeros(t.shape, dtype=int)
    right = np.clip(np.searchsorted(stamps, t, side='left'), 1, stamps.size - 1)
    left = right - 1
    return np.where(t - stamps[left] <= stamps[right] - t, left, right)


def cut_length(positions: np.ndarray, tol: float = RETRACE_TOL,
               restarts: Mapping[int, np.ndarray] | None = None) -> tuple[float, np.ndarray]:
    """
    Return the length of tissue cut by a tip moving through `positions`, see module docstring.

    :param positions: true tip positions in time order, shape (T, 3) [m]
    :param tol: distance within which a sample retraces the current branch [m]
    :param restarts: sample index -> an entry point (3,) [m]: the needle, out of the tissue,
        moved there before that sample (entry_set events), which cuts nothing; the branch
        starts again from it
    :returns: (forward length [m], the retraction states: where a retraction stopped and
        forward insertion resumed, away from the entry, shape (R, 3) [m])
    """
    positions = np.asarray(positions, dtype=float).reshape(-1, 3)
    if len(positions) < 2:
        return 0.0, np.zeros((0, 3))
    # The current branch, entry to tip: points and their arc length along it [m].
    branch = np.empty((len(positions) + 1, 3))
    depth = np.empty(len(positions) + 1)
    branch[0], depth[0], size = positions[0], 0.0, 1
    cut, retracting, states = 0.0, False, []
    restarts = restarts or {}
    for i, p in enumerate(positions[1:], start=1):
        if i in restarts:
            branch[0], depth[0], size, retracting = restarts[i], 0.0, 1, False
        step = float(np.linalg.norm(p - branch[size - 1]))
        if step <= tol:
            continue
        if size > 1:
            a, b = branch[:size - 1], branch[1:size]
            ab = b - a
            length_sq = np.einsum('ij,ij->i', ab, ab)
            s = np.clip(np.einsum('ij,ij->i', p - a, ab)
                        / np.where(length_sq > 0.0, length_sq, 1.0), 0.0, 1.0)
            gap = np.linalg.norm(a + s[:, None] * ab - p, axis=1)
            j = int(np.argmin(gap))
            back = depth[j] + s[j] * math.sqrt(length_sq[j])
            if gap[j] <= tol and back < depth[size - 1] - tol:
                # Retraction: the tip is back on its branch; cut the branch there.
                size = j + 1
                if s[j] > 0.0:
                    branch[size], depth[size] = a[j] + s[j] * ab[j], back
                    size += 1
                retracting = True
                continue
        if retracting and size > 1:
            states.append(branch[size - 1].copy())
        retracting = False
        branch[size], depth[size] = p, depth[size - 1] + step
        size += 1
        cut += step
    return cut, np.array(states).reshape(-1, 3)


def min_obstacle_clearance(obstacles: Sequence[Obstacle], stamps: np.ndarray,
                           positions: np.ndarray) -> float | None:
    """
    Return the smallest signed distance of the tip to any obstacle surface over a run.

    Each obstacle moves per its motion; the tip at time t is tested against the obstacle at
    t. Vectorized per obstacle: the distance of p to the obstacle moved by d(t) is the
    distance of p - d(t) to the unmoved one.

    :param obstacles: the scene's obstacles (core.scene.Obstacle, with their motions)
    :param stamps: sample times, shape (T,) [s]
    :param positions: true tip positions at those times, shape (T, 3) [m]
    :returns: [m], negative when the tip entered an obstacle; None without obstacles or samples
    """
    positions = np.asarray(positions, dtype=float).reshape(-1, 3)
    stamps = np.asarray(stamps, dtype=float).reshape(-1)
    if not obstacles or len(positions) == 0:
        return None
    worst = math.inf
    for obstacle in obstacles:
        points = positions
        if obstacle.motion is not None:
            points = positions - obstacle.motion.offset(stamps)
        still = ObstacleSet([dataclasses.replace(obstacle, motion=None)])
        worst = min(worst, float(still.distance(points).min()))
    return worst


def latency_summary(latencies: np.ndarray | Sequence[float] | None) -> dict:
    """
    Return {'p50', 'p95', 'max'} of replanning latencies [s] (numpy's linear percentiles).

    Each is None when there is no latency (none recorded).
    """
    values = np.asarray([] if latencies is None else latencies, dtype=float).reshape(-1)
    values = values[np.isfinite(values)]
    if values.size == 0:
        return {'p50': None, 'p95': None, 'max': None}
    p50, p95 = np.percentile(values, [50.0, 95.0])
    return {'p50': float(p50), 'p95': float(p95), 'max': float(values.max())}


def compute_report(scene_name: str | None, strategy: str | None, seed: int | None,
                   tip_stamps: np.ndarray, tip_positions: np.ndarray,
                   target_stamps: np.ndarray, target_positions: np.ndarray,
                   target_names: Sequence[str], events: Sequence[Mapping],
                   obstacle_clearance: float | None,
                   replan_latencies: np.ndarray | Sequence[float] | None,
                   duration_s: float, insertion_length_m: float | None = None,
                   deadline_misses: int | None = None, world: str | None = None) -> dict:
    """
    Return the report of one run, as docs/topics.md lays it out.

    :param scene_name: the scene's name (None when unknown)
    :param strategy: 'multi' or 'sequential' (None when unknown)
    :param seed: the run's seed (None when unknown)
    :param tip_stamps: true tip sample times, shape (T >= 1,) [s]
    :param tip_positions: true tip positions, shape (T, 3) [m]
    :param target_stamps: true target sample times, shape (S >= 1,) [s]
    :param target_positions: true target positions, shape (S, n, 3) [m], scene order
    :param target_names: the n target names, scene order
    :param events: event objects of docs/topics.md ({'event', 'stamp', 'target', ...}); the first
        `target_reached` of a target counts; events of other targets are ignored
    :param obstacle_clearance: smallest signed tip-to-obstacle distance [m], or None
    :param replan_latencies: one latency per replanning [s], or None when not recorded
    :param duration_s: length of the run [s]
    :param insertion_length_m: tissue cut [m] when known; else `cut_length` of the tip path
    :param deadline_misses: replannings whose command came later than delta / 2 (None when
        not known, as in process where there is no wall deadline); an optional field beyond
        docs/topics.md, so a run that could not keep its deadline says so
    :param world: the world preset of the run (docs/world.md), None when unknown
    :returns: a JSON-ready dict (Python floats, None for null)
    """
    tip_stamps = np.asarray(tip_stamps, dtype=float).reshape(-1)
    tip_positions = np.asarray(tip_positions, dtype=float).reshape(-1, 3)
    target_stamps = np.asarray(target_stamps, dtype=float).reshape(-1)
    names = [str(name) for name in target_names]
    target_positions = np.asarray(target_positions, dtype=float).reshape(
        len(target_stamps), len(names), 3)
    if len(tip_stamps) != len(tip_positions) or len(tip_stamps) == 0:
        raise ValueError(f'{len(tip_stamps)} tip stamps for {len(tip_positions)} positions')
    if len(target_stamps) == 0:
        raise ValueError('no target samples')
    # Messages of a bag come in receive order; the nearest rule needs stamp order.
    tip_order = np.argsort(tip_stamps, kind='stable')
    tip_stamps, tip_positions = tip_stamps[tip_order], tip_positions[tip_order]
    target_order = np.argsort(target_stamps, kind='stable')
    target_stamps, target_positions = target_stamps[target_order], target_positions[target_order]
    reach_time: dict[str, float] = {}
    for event in events:
        if event.get('event') == 'target_reached' and event.get('target') in names:
            reach_time.setdefault(str(event['target']), float(event['stamp']))
    targets = []
    for k, name in enumerate(names):
        t = reach_time.get(name)
        error = None
        if t is not None:
            tip = tip_positions[nearest_indices(tip_stamps, t)]
            target = target_positions[nearest_indices(target_stamps, t), k]
            error = float(np.linalg.norm(tip - target))
        targets.append({'name': name, 'reached': t is not None, 'error_m': error,
                        'reach_time_s': t})
    # Where each insertion from the entry started (the device's entry_set events).
    entries = [{'stamp': float(e['stamp']), 'position_m': [float(v) for v in e['position_m']]}
               for e in events if e.get('event') == 'entry_set' and 'position_m' in e]
    entries.sort(key=lambda e: e['stamp'])
    for target in targets if entries else ():
        used = [e for e in entries if target['reached'] and e['stamp'] <= target['reach_time_s']]
        target['entry_m'] = used[-1]['position_m'] if used else None
    if insertion_length_m is None:
        # A move of the entry point is no cut: the branch restarts at the sample after it.
        restarts = {}
        for entry in entries:
            i = int(np.searchsorted(tip_stamps, entry['stamp'] + 1e-9, side='left'))
            if 0 < i < len(tip_stamps):
                restarts[i] = np.array(entry['position_m'])
        insertion_length_m = cut_length(tip_positions, restarts=restarts)[0]
    clearance = None
    if obstacle_clearance is not None and math.isfinite(obstacle_clearance):
        clearance = float(obstacle_clearance)
    return {
        'scene': None if scene_name is None else str(scene_name),
        'strategy': None if strategy is None else str(strategy),
        'seed': None if seed is None else int(seed),
        'targets': targets,
        'insertion_length_m': float(insertion_length_m),
        'min_obstacle_clearance_m': clearance,
        'replan_latency_s': latency_summary(replan_latencies),
        'duration_s': float(duration_s),
        'deadline_misses': None if deadline_misses is None else int(deadline_misses),
        # Approaches that ended outside their target (the controller's target_missed events).
        'retries': sum(1 for event in events if event.get('event') == 'target_missed'),
        'world': None if world is None else str(world),
        # Beyond docs/topics.md: the entry point of every insertion from the entry (with entry
        # candidates or a region they differ) and the entry moves the device refused.
        'entries': entries,
        'entry_refusals': sum(1 for e in events if e.get('event') == 'entry_refused'),
    }


def report_from_record(record) -> dict:
    """
    Return the report of an in-process closed-loop run (core.closed_loop.RunRecord).

    Tip and targets are the record's truth at the tracker's sample times; the insertion
    length and obstacle clearance are the simulation's own.
    """
    return compute_report(
        record.scene, record.strategy, record.seed,
        record.stamps, np.asarray(record.true_tip)[:, :3, 3],
        record.stamps, record.true_targets, record.target_names,
        [event.to_dict() for event in record.events], record.min_obstacle_clearance,
        record.replan_latency_s, record.duration_s,
        insertion_length_m=record.insertion_length, world=getattr(record, 'world', None))


def _mm(value: float | None, digits: int = 2) -> str:
    return 'n/a' if value is None else f'{value * 1e3:.{digits}f} mm'


def _ms(value: float | None) -> str:
    return 'n/a' if value is None else f'{value * 1e3:.1f} ms'


def format_report(report: Mapping) -> str:
    """Return the human summary of a report: one line per fact, one per target."""
    strategy = report.get('strategy') or 'unknown strategy'
    seed = report.get('seed')
    targets = report['targets']
    reached = [t for t in targets if t['reached']]
    scene = report.get('scene') or 'unknown scene'
    world = f', world {report["world"]}' if report.get('world') else ''
    lines = [f'scene {scene}, strategy {strategy}, '
             f'seed {"unknown" if seed is None else seed}{world}, '
             f'duration {report["duration_s"]:.1f} s',
             f'targets reached {len(reached)}/{len(targets)}'
             f', retries {report.get("retries", 0)}']
    width = max((len(t['name']) for t in targets), default=0)
    for t in sorted(targets, key=lambda t: (not t['reached'], t['reach_time_s'] or 0.0)):
        if t['reached']:
            lines.append(f'  {t["name"]:<{width}}  reached at {t["reach_time_s"]:7.2f} s, '
                         f'error {_mm(t["error_m"], 3)}')
        else:
            lines.append(f'  {t["name"]:<{width}}  not reached')
    errors = [t['error_m'] for t in reached]
    if errors:
        lines.append(f'targeting error mean {_mm(float(np.mean(errors)), 3)}, '
                     f'max {_mm(max(errors), 3)}')
    points = {tuple(e['position_m']) for e in report.get('entries') or []}
    if len(points) > 1:
        lines.append(f'entry points: {len(report["entries"])} insertions from the entry at '
                     f'{len(points)} points (mm): ' + ', '.join(
                         '(' + ', '.join(f'{v * 1e3:.1f}' for v in e['position_m'])
                         + f') at {e["stamp"]:.0f} s' for e in report['entries']))
    if report.get('entry_refusals'):
        lines.append(f'entry moves refused: {report["entry_refusals"]} (entry_refused events)')
    length = report['insertion_length_m']
    lines.append(f'insertion length {length * 100:.2f} cm ({length:.5f} m)')
    lines.append(f'min obstacle clearance {_mm(report["min_obstacle_clearance_m"])}')
    latency = report['replan_latency_s']
    lines.append(f'replanning latency p50 {_ms(latency["p50"])}, p95 {_ms(latency["p95"])}, '
                 f'max {_ms(latency["max"])}')
    for event in report.get('node_events') or ():
        what = ('died' if event.get('event') == 'node_died' else 'restarted')
        detail = (f' ({event["exit"]})' if event.get('exit') else '')
        if event.get('event') == 'node_died' and event.get('restart') is None:
            detail += ', not restarted: the run stopped'
        elif event.get('restart') is not None:
            detail += f', restart {event["restart"]}'
        lines.append(f'node {event.get("node")} {what} at {float(event["stamp"]):.2f} s'
                     + detail)
    misses = report.get('deadline_misses')
    if misses:
        lines.append(f'replanning deadlines missed: {misses} (commands later than delta / 2)')
    return '\n'.join(lines)
