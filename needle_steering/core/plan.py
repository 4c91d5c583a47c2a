"""
Motion plans: the tree of arcs and the action list of docs/plan.md.

A plan is a tree of arc segments (id, parent, start, length, radius, phi, end) and the
procedure that drives the needle over it: `insert S`, `retract_to S`, `reach T`. This module
builds plans (PlanBuilder), writes and reads them as JSON, executes the actions, and checks a
plan against its scene by the four rules of docs/plan.md (validate_plan).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
import json
import math
import os
from pathlib import Path
import tempfile
from typing import IO

import numpy as np

from .kinematics import arc_points, arc_transform

FORMAT = 'needle-plan/1'
TOL = 1e-6


@dataclass(frozen=True)
class Segment:
    """One arc of the plan tree: `end = start * G(length, radius, phi)` (eq. 5.5)."""

    id: int
    parent: int | None
    start: np.ndarray   # (4, 4)
    length: float       # [m]
    curvature: float    # [1/m], 0 for straight
    phi: float          # [rad]
    end: np.ndarray     # (4, 4)

    @property
    def radius(self) -> float | None:
        """Arc radius [m], None when straight."""
        return None if self.curvature == 0.0 else 1.0 / self.curvature


@dataclass
class Plan:
    """A whole plan, as in the JSON file."""

    scene: str
    dimension: int
    kappa0: float
    strategy: str                    # 'multi-target' or 'sequential'
    segments: list[Segment]
    actions: list[dict]
    unreached: list[str]
    insertion_length: float          # [m]
    planning_time_s: float
    extras: dict = field(default_factory=dict)  # optional fields (seed, reach order, ...)

    def segment(self, sid: int) -> Segment:
        """Return the segment with id `sid`."""
        return self.segments[self._index()[sid]]

    def _index(self) -> dict[int, int]:
        return {s.id: i for i, s in enumerate(self.segments)}

    @property
    def reached(self) -> list[str]:
        """Target names in the order the procedure reaches them."""
        return [a['reach'] for a in self.actions if 'reach' in a]

    def ancestors(self, sid: int | None) -> list[int]:
        """Return `sid` and its ancestors up to the root, deepest first."""
        index = self._index()
        out = []
        while sid is not None:
            out.append(sid)
            sid = self.segments[index[sid]].parent
        return out


class PlanBuilder:
    """
    Grow a plan tree and its actions while tracking where the tip is.

    The tip is either out of the tissue (None) or at the end of a segment.
    """

    def __init__(self) -> None:
        self.segments: list[Segment] = []
        self.actions: list[dict] = []
        self.tip: int | None = None
        self.insertion_length = 0.0
        self._parents: dict[int, int | None] = {}

    def add_segment(self, parent: int | None, start: np.ndarray, length: float,
                    curvature: float, phi: float) -> int:
        """Add one arc; return its id."""
        sid = len(self.segments)
        end = np.asarray(start, dtype=float) @ arc_transform(length, curvature, phi)
        curvature = 0.0 if abs(curvature) < 1e-12 else float(curvature)
        self.segments.append(Segment(sid, parent, np.array(start, dtype=float), float(length),
                                     curvature, float(phi), end))
        self._parents[sid] = parent
        return sid

    def add_path(self, parent: int | None, arcs, spacing: float | None = None) -> list[int]:
        """
        Add a chain of arcs, each split into equal pieces no longer than `spacing`.

        Splitting places the retraction states equally along each arc (4.3, 5.4): docs/plan.md
        lets a branch leave only at a segment end. Only the first piece turns the bevel.

        :param arcs: objects with start, length, curvature, phi (e.g. rrt.PathArc)
        :returns: the new segment ids, root side first
        """
        arcs = list(arcs)
        if not arcs:
            return []
        length = np.array([a.length for a in arcs], dtype=float)
        pieces = np.ones(len(arcs), dtype=np.int64) if spacing is None else \
            np.maximum(1, np.ceil(length / spacing - 1e-9)).astype(np.int64)
        owner = np.repeat(np.arange(len(arcs)), pieces)
        k = np.arange(owner.size) - np.repeat(np.cumsum(pieces) - pieces, pieces) + 1
        turned = np.array([a.start for a in arcs]) @ arc_transform(0.0, 0.0,
                                                                   [a.phi for a in arcs])
        curvature = np.array([a.curvature for a in arcs], dtype=float)
        # Piece ends along each arc's own circle, all in one transform.
        ends = turned[owner] @ arc_transform(length[owner] * k / pieces[owner],
                                             curvature[owner], 0.0)
        ids = []
        for i, a in enumerate(owner):
            first = k[i] == 1
            start = arcs[a].start if first else ends[i - 1]
            curv = 0.0 if abs(curvature[a]) < 1e-12 else float(curvature[a])
            sid = len(self.segments)
            self.segments.append(Segment(sid, parent, np.array(start, dtype=float),
                                         float(length[a] / pieces[a]), curv,
                                         float(arcs[a].phi) if first else 0.0, ends[i]))
            self._parents[sid] = parent
            ids.append(sid)
            parent = sid
        return ids

    def lineage(self, sid: int | None) -> list[int]:
        """Return `sid` and its ancestors, deepest first."""
        out = []
        while sid is not None:
            out.append(sid)
            sid = self._parents[sid]
        return out

    def insert(self, sid: int) -> None:
        """Drive the tip along segment `sid`, retracting first if it starts elsewhere."""
        parent = self._parents[sid]
        self.move_to(parent)
        self.actions.append({'insert': sid})
        self.insertion_length += self.segments[sid].length
        self.tip = sid

    def move_to(self, sid: int | None) -> None:
        """Retract the tip to the end of `sid` (an ancestor of the tip; None: out)."""
        if self.tip == sid:
            return
        if sid is not None and sid not in self.lineage(self.tip):
            raise ValueError(f'segment {sid} is not on the path of the tip ({self.tip})')
        self.actions.append({'retract_to': sid})
        self.tip = sid

    def reach(self, target: str) -> None:
        """State that the tip is at `target`."""
        self.actions.append({'reach': target})

    def build(self, scene: str, dimension: int, kappa0: float, strategy: str,
              unreached: list[str], planning_time_s: float, extras: dict | None = None) -> Plan:
        """Retract fully and return the plan."""
        self.move_to(None)
        return Plan(scene, dimension, kappa0, strategy, list(self.segments), list(self.actions),
                    list(unreached), self.insertion_length, planning_time_s, dict(extras or {}))


# --- JSON --------------------------------------------------------------------------------------

def _matrix(m: np.ndarray) -> list[list[float]]:
    return [[float(v) for v in row] for row in np.asarray(m)]


def plan_to_dict(plan: Plan) -> dict:
    """Return the plan as the JSON object of docs/plan.md."""
    doc = {
        'format': FORMAT,
        'scene': plan.scene,
        'dimension': plan.dimension,
        'kappa0': plan.kappa0,
        'strategy': plan.strategy,
        'segments': [{
            'id': s.id, 'parent': s.parent, 'start': _matrix(s.start), 'length': s.length,
            'radius': s.radius, 'phi': s.phi, 'end': _matrix(s.end)} for s in plan.segments],
        'actions': plan.actions,
        'unreached': plan.unreached,
        'insertion_length': plan.insertion_length,
        'planning_time_s': plan.planning_time_s,
    }
    doc.update(plan.extras)
    return doc


def plan_from_dict(doc: dict) -> Plan:
    """Parse a plan JSON object; raise ValueError naming the field on a malformed one."""
    if not isinstance(doc, dict) or doc.get('format') != FORMAT:
        raise ValueError(f'format: expected "{FORMAT}"')
    try:
        segments = []
        for i, s in enumerate(doc['segments']):
            radius = s['radius']
            curvature = 0.0 if radius is None else 1.0 / float(radius)
            segments.append(Segment(int(s['id']), None if s['parent'] is None else
                                    int(s['parent']), np.array(s['start'], dtype=float),
                                    float(s['length']), curvature, float(s['phi']),
                                    np.array(s['end'], dtype=float)))
        known = {'format', 'scene', 'dimension', 'kappa0', 'strategy', 'segments', 'actions',
                 'unreached', 'insertion_length', 'planning_time_s'}
        return Plan(str(doc['scene']), int(doc['dimension']), float(doc['kappa0']),
                    str(doc['strategy']), segments, list(doc['actions']),
                    list(doc['unreached']), float(doc['insertion_length']),
                    float(doc['planning_time_s']),
                    {k: v for k, v in doc.items() if k not in known})
    except (KeyError, TypeError, ValueError, ZeroDivisionError) as exc:
        raise ValueError(f'malformed plan: {exc!r}') from exc


def write_file_atomic(path: str | os.PathLike, write: Callable[[IO], None],
                      binary: bool = False) -> None:
    """
    Write a file so that it is either whole or not there (temp file, then rename).

    :param write: writes the content to the open file
    :param binary: open it 'wb' instead of 'w' (UTF-8)
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix='.' + path.name, suffix='.tmp')
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; this is an ordinary file
        with (os.fdopen(fd, 'wb') if binary else os.fdopen(fd, 'w', encoding='utf-8')) as f:
            write(f)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_json_atomic(path: str | os.PathLike, doc: dict) -> None:
    """Write JSON so that the file is either whole or not there (`write_file_atomic`)."""
    def write(f: IO) -> None:
        json.dump(doc, f, indent=1)
        f.write('\n')
    write_file_atomic(path, write)


def write_plan(plan: Plan, path: str | os.PathLike) -> None:
    """Write `plan` as JSON to `path` (atomically)."""
    write_json_atomic(path, plan_to_dict(plan))


def read_plan(path: str | os.PathLike) -> Plan:
    """Read a plan JSON file."""
    with open(path) as f:
        return plan_from_dict(json.load(f))


# --- Execution and validation ------------------------------------------------------------------

def execute(plan: Plan) -> tuple[list[tuple[str, np.ndarray]], float]:
    """
    Run the actions; return the tip position at each `reach` and the insertion length.

    :raises ValueError: naming the first action that cannot be executed as stated
    """
    index = plan._index()
    tip: int | None = None
    reached = []
    length = 0.0
    for k, action in enumerate(plan.actions):
        if 'insert' in action:
            sid = action['insert']
            if sid not in index:
                raise ValueError(f'actions[{k}]: no segment {sid}')
            seg = plan.segments[index[sid]]
            if seg.parent != tip:
                raise ValueError(f'actions[{k}]: segment {sid} does not start at the tip')
            length += seg.length
            tip = sid
        elif 'retract_to' in action:
            sid = action['retract_to']
            if sid is not None and sid not in plan.ancestors(tip):
                raise ValueError(f'actions[{k}]: segment {sid} is not behind the tip')
            tip = sid
        elif 'reach' in action:
            if tip is None:
                raise ValueError(f'actions[{k}]: reach with the needle out')
            reached.append((action['reach'], plan.segments[index[tip]].end[:3, 3]))
        else:
            raise ValueError(f'actions[{k}]: unknown action {action}')
    return reached, length


def segment_points(plan: Plan, step: float = 1e-4) -> np.ndarray:
    """Return points along every segment no farther apart than `step`, shape (n, 3)."""
    out = []
    for s in plan.segments:
        n = max(2, int(math.ceil(s.length / step)) + 1)
        out.append(arc_points(s.start, np.array(s.length), np.array(s.curvature),
                              np.array(s.phi), n))
    return np.concatenate(out) if out else np.zeros((0, 3))


def _at_entry(point: np.ndarray, scene) -> bool:
    """Whether a root may start at `point`: the entry, a candidate, or inside the region."""
    candidates = getattr(scene, 'entry_candidates', None)
    region = getattr(scene, 'entry_region', None)
    if candidates is not None:
        return bool(np.min(np.linalg.norm(candidates - point, axis=1)) <= TOL)
    if region is not None:
        return bool(np.all(point >= region.min - TOL) and np.all(point <= region.max + TOL))
    return bool(np.linalg.norm(point - scene.entry_position) <= TOL)


def validate_plan(plan: Plan, scene) -> list[str]:
    """
    Check a plan against its scene by the four rules of docs/plan.md; return the problems found.

    :param scene: a core.scene.Scene
    """
    problems = []
    index = plan._index()
    if len(index) != len(plan.segments):
        problems.append('segments: duplicate ids')
    # Rule 1: curvature and turn limits.
    for s in plan.segments:
        if not s.length > 0.0:
            problems.append(f'segment {s.id}: length {s.length} is not positive')
        if s.curvature > plan.kappa0 * (1 + TOL) + TOL:
            problems.append(f'segment {s.id}: radius {s.radius} < 1/kappa0')
        if s.curvature * s.length > scene.max_turn + TOL:
            problems.append(f'segment {s.id}: turn {s.curvature * s.length} > max_turn')
    # Rule 2: geometry of the chain.
    for s in plan.segments:
        expected = s.start @ arc_transform(s.length, s.curvature, s.phi)
        if np.abs(expected - s.end).max() > TOL:
            problems.append(f'segment {s.id}: end is not start * G')
        if s.parent is None:
            if not _at_entry(s.start[:3, 3], scene):
                problems.append(f'segment {s.id}: root does not start at the entry')
            if scene.entry_direction is not None and (
                    np.linalg.norm(s.start[:3, 2] - scene.entry_direction) > TOL):
                problems.append(f'segment {s.id}: root is not along the entry direction')
        elif s.parent not in index:
            problems.append(f'segment {s.id}: no parent {s.parent}')
        elif np.abs(plan.segments[index[s.parent]].end - s.start).max() > TOL:
            problems.append(f'segment {s.id}: start is not its parent end')
    # Rule 3: inside the workspace, outside every obstacle (t = 0, no margin).
    points = segment_points(plan)
    if points.size:
        if not np.all(scene.workspace.contains(points, tol=TOL)):
            problems.append('segments: a point leaves the workspace')
        obstacles = scene.obstacles_at(0.0)
        if len(obstacles) and np.min(obstacles.distance(points)) < -TOL:
            problems.append('segments: a point lies inside an obstacle')
    # Rule 4: the actions execute, reaches are within target_radius, the cost adds up.
    try:
        reached, length = execute(plan)
    except ValueError as exc:
        problems.append(str(exc))
        return problems
    targets = dict(zip(scene.target_names(), scene.target_positions(0.0)))
    for name, tip in reached:
        if name not in targets:
            problems.append(f'reach {name}: no such target')
        elif np.linalg.norm(tip - targets[name]) > scene.target_radius + TOL:
            problems.append(f'reach {name}: tip {np.linalg.norm(tip - targets[name]):.6f} m '
                            'from the target')
    if abs(length - plan.insertion_length) > TOL:
        problems.append(f'insertion_length {plan.insertion_length} != {length}')
    names = {n for n, _ in reached}
    for t in scene.targets:
        if t.name not in names and t.name not in plan.unreached:
            problems.append(f'target {t.name}: neither reached nor unreached')
    return problems
