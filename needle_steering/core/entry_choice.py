"""
The entry point chosen over candidates or a region (scene.md; thesis 6.2, future work).

A scene's `entry` is one position, a list of `candidates` (e.g. the holes of a brachytherapy
template grid) or a `region` (an axis-aligned box, may be flat). The planners start every
new insertion at the entry point that gives the shortest whole plan: ST-RRT forests start
their trees at the entry points in turn (rrt.Problem.starts), and a straight (or, with
`entry.direction`, single-arc) insertion from the best entry point is an option of the tree
search at every step (root_options).
"""

from __future__ import annotations

import numpy as np

from .kinematics import frame_from_direction, make_pose, planar_rotation
from .rrt import single_arcs
from .tree_search import RootOptions
from .validity import ArcChecker


def entry_points(scene, grid: int = 5) -> np.ndarray:
    """
    Return the entry points an insertion may start from, (K, 3) [m].

    The scene's candidates (`entry.candidates`), a grid of `grid` points per axis over
    `entry.region` (its centre first), or the one entry position.
    """
    candidates = getattr(scene, 'entry_candidates', None)
    if candidates is not None:
        return np.asarray(candidates, dtype=float).reshape(-1, 3)
    region = getattr(scene, 'entry_region', None)
    if region is not None:
        lo, hi = np.asarray(region.min, dtype=float), np.asarray(region.max, dtype=float)
        axes = [np.linspace(a, b, grid) if b > a else np.array([a]) for a, b in zip(lo, hi)]
        points = np.stack(np.meshgrid(*axes, indexing='ij'), axis=-1).reshape(-1, 3)
        return np.concatenate([(0.5 * (lo + hi))[None], points])
    return np.asarray(scene.entry_position, dtype=float)[None]


def has_entry_choice(scene) -> bool:
    """Whether the scene lets the planner choose the entry point (candidates or a region)."""
    return (getattr(scene, 'entry_candidates', None) is not None
            or getattr(scene, 'entry_region', None) is not None)


def nearest_entry(scene, point: np.ndarray) -> np.ndarray:
    """Return the entry point nearest to `point`: a candidate, or the region's closest point."""
    region = getattr(scene, 'entry_region', None)
    if region is not None:
        return np.clip(point, region.min, region.max)
    points = entry_points(scene)
    return points[int(np.argmin(np.linalg.norm(points - point, axis=1)))]


def is_entry_point(scene, point: np.ndarray, tol: float = 1e-6) -> bool:
    """Whether an insertion may start at `point`: the entry, a candidate, or in the region."""
    point = np.asarray(point, dtype=float)
    if point.shape != (3,) or not np.all(np.isfinite(point)):
        return False
    region = getattr(scene, 'entry_region', None)
    if region is not None:
        return bool(np.all(point >= region.min - tol) and np.all(point <= region.max + tol))
    return bool(np.min(np.linalg.norm(entry_points(scene) - point, axis=1)) <= tol)


def entry_starts(scene, goal: np.ndarray, rng: np.random.Generator, count: int,
                 checker: ArcChecker | None = None) -> np.ndarray | None:
    """
    Return the entry points the trees of a new insertion toward `goal` start from, (n, 3).

    Every candidate, or the region's point nearest to the goal and `count - 1` points drawn
    uniformly in it; those within the checker's margin of an obstacle are left out (all of
    them blocked: the first). None without an entry choice (one entry point).
    """
    if not has_entry_choice(scene):
        return None
    region = getattr(scene, 'entry_region', None)
    if region is not None:
        lo, hi = np.asarray(region.min, dtype=float), np.asarray(region.max, dtype=float)
        starts = np.concatenate([nearest_entry(scene, np.asarray(goal, dtype=float))[None],
                                 lo + (hi - lo) * rng.random((max(count - 1, 0), 3))])
    else:
        starts = entry_points(scene)
    if checker is not None and len(checker.obstacles):
        free = checker.obstacles.distance(starts) >= checker.margin
        starts = starts[free] if free.any() else starts[:1]
    return starts


def entry_frame(scene, position: np.ndarray, toward: np.ndarray | None = None) -> np.ndarray:
    """
    Return the entry frame at `position`: along `entry.direction`, or toward `toward`.

    With a free orientation and no `toward` it is the thesis' X_0 = [I | P_0]. In 2D the
    frame keeps the tip x axis on world x (planar_rotation), so every arc stays in x = 0.
    """
    position = np.asarray(position, dtype=float)
    if scene.entry_direction is not None:
        return make_pose(frame_from_direction(scene.entry_direction), position)
    if toward is None:
        return make_pose(np.eye(3), position)
    d = np.asarray(toward, dtype=float) - position
    if scene.dimension == 2:
        return make_pose(planar_rotation(float(np.arctan2(d[1], d[2]))), position)
    return make_pose(frame_from_direction(d), position)


def root_options(scene, checker: ArcChecker, targets: np.ndarray, config,
                 nominal: bool = False) -> RootOptions:
    """
    Return the best single-arc new insertion to every target over the entry points.

    Free orientation: the straight line from an entry point (every candidate, the region's
    grid and its point closest to the target), when it enters the tissue (+z) and is
    collision-free. With `entry.direction`: the single arc from each entry frame.
    `nominal`: from the scene's (nominal) entry position only.
    """
    points = scene.entry_position[None] if nominal else entry_points(scene)
    g = len(targets)
    if getattr(scene, 'entry_region', None) is not None and not nominal:
        own = np.array([nearest_entry(scene, t) for t in targets])
        starts = np.concatenate([np.broadcast_to(points, (g,) + points.shape),
                                 own[:, None]], axis=1)            # (G, K + 1, 3)
    else:
        starts = np.broadcast_to(points, (g,) + points.shape)
    k = starts.shape[1]
    flat = starts.reshape(-1, 3)
    goal = np.repeat(targets, k, axis=0)
    if scene.entry_direction is None:
        poses = np.array([entry_frame(scene, p, t) for p, t in zip(flat, goal)])
        length = np.linalg.norm(goal - flat, axis=1)
        # A straight line needs kappa = 0: none under a curvature floor (section 4.4).
        ok = (goal[:, 2] - flat[:, 2] > 1e-9) & (length > 0.0) & (config.kappa_min <= 0.0)
        curvature = np.zeros(len(flat))
        phi = np.zeros(len(flat))
        idx = np.flatnonzero(ok)
        if idx.size:
            ok[idx] = checker.arcs_valid(poses[idx], length[idx], 0.0, 0.0)
    else:
        frames = np.array([entry_frame(scene, p) for p in flat])
        arcs, ok_all = single_arcs(frames, targets, scene.kappa0, checker, scene.planar,
                                   scene.max_turn, config.kappa_min)
        cols = np.repeat(np.arange(g), k)
        rows = np.arange(len(flat))
        ok = ok_all[rows, cols]
        poses, length = frames, arcs.length[rows, cols]
        curvature, phi = arcs.curvature[rows, cols], arcs.phi[rows, cols]
    cost = np.where(ok, length, np.inf).reshape(g, k)
    best = np.argmin(cost, axis=1)
    pick = np.arange(g) * k + best
    return RootOptions(poses[pick], cost[np.arange(g), best], curvature[pick], phi[pick])
