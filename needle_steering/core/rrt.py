"""
Single-target RRT for the bevel-tip needle, in 2D and 3D (ST-RRT_2D, ST-RRT_3D / ST-IRRT).

One implementation serves both dimensions (2D is the plane x = 0 with phi in {0, pi}) and
follows the pseudocode of thesis sections 4.2.2 and 5.2:

    P_rand <- (biased) obstacle-free random position
    Q_reach <- reachable_set(P_rand, T)           eqs. 5.1-5.4: r >= 1/kappa0, 0 <= theta <= 90
    X_near <- closest_neighbor(Q_reach, P_rand)   arc-length metric, eq. 5.7
    X_new <- X_near * G(l, r, phi)                eqs. 5.5-5.6
    if collision_free: add X_new; try to connect X_new to the target region (bias2)

"Iterated many times, keep the shortest" (4.2.2, 5.2) is done as a forest: `trees` independent
trees grow in lock-step, every step one batch of numpy operations over all nodes of all trees,
so best-of-N costs about as much Python overhead as one tree.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
import time

import numpy as np

from .kinematics import (arc_to_point, arc_to_point_rp, arc_transform, ArcToPoint,
                         frame_from_direction, make_pose, planar_rotation, reachable, rot_x,
                         rot_y, rot_z)
from .validity import ArcChecker


class PlanStatus(Enum):
    """Outcome of a planning call (OMPL's PlannerStatus, in spirit)."""

    EXACT = 'exact'                  # the tip ends within the goal radius
    APPROXIMATE = 'approximate'      # best effort: the path ending nearest the goal
    TIMEOUT = 'timeout'              # the budget ran out with nothing usable
    INFEASIBLE = 'infeasible'        # no tree grew at all from the start
    INVALID_START = 'invalid_start'  # start pose in collision or outside the workspace
    INVALID_GOAL = 'invalid_goal'    # goal inside an inflated obstacle or outside


@dataclass(frozen=True)
class PathArc:
    """One arc of a path: from `start` (before the bevel turn) by (length, curvature, phi)."""

    start: np.ndarray   # (4, 4)
    length: float       # [m]
    curvature: float    # [1/m], 0 for straight
    phi: float          # [rad]
    end: np.ndarray     # (4, 4)


@dataclass(frozen=True)
class RRTConfig:
    """
    Parameters of ST-RRT.

    :param bias: 'none' (uniform sampling), 'bias2' (goal-biased sampling and connect-to-goal
        after each new node, [18]) or 'bias4' (bias2, sampling limited around the target and
        theta0 drawn near the tangent to the target; sections 4.2.2 and 5.2).
    :param theta0: with a free entry orientation, draw it 'per_iteration' (Table 4.3) or
        'per_run' (Table 4.2).
    :param theta0_sigma_deg: std of the normal draw of theta0 around the tangent [deg];
        None draws sigma uniformly in `sigma_range_deg` each time (sigma_v). Used with bias4.
    :param goal_bias: probability of sampling P_rand in the target region.
    :param goal_fraction: connect-to-goal aims at points within this fraction of the goal
        radius (1 = anywhere in the region as the thesis; 0 = the target centre).
    :param sample_margin: padding of the 3D sampling box around start and target [m] (5.2).
    :param quorum: stop the forest once this fraction of its trees has a solution; the
        stragglers are the trees that wandered, whose paths are the long ones.
    """

    trees: int = 32
    max_iterations: int = 200
    bias: str = 'bias4'
    theta0: str = 'per_iteration'
    theta0_sigma_deg: float | None = None
    sigma_range_deg: tuple[float, float] = (10.0, 60.0)
    goal_bias: float = 0.1
    goal_fraction: float = 0.9
    sample_margin: float = 0.01
    time_budget_s: float | None = None
    quorum: float = 1.0


@dataclass(frozen=True)
class Problem:
    """
    A single-target planning problem.

    :param start: start pose (4, 4); with `free_orientation` only its position counts
        (the planner draws the entry orientation, thesis 4.2.2 and 5.2).
    :param goal: target position (3,) [m]
    :param goal_radius: the tip must end this close to the goal [m]
    :param kappa0: largest curvature [1/m]
    :param checker: validity of arcs (workspace, inflated obstacles)
    :param starts: (T, 3) entry points the trees start from, one per tree in turn; None:
        every tree starts at `start`
    """

    start: np.ndarray
    goal: np.ndarray
    goal_radius: float
    kappa0: float
    checker: ArcChecker
    free_orientation: bool = False
    planar: bool = False
    max_turn: float = 0.5 * np.pi
    kappa_min: float = 0.0
    starts: np.ndarray | None = None

    def tree_starts(self, trees: int) -> np.ndarray:
        """
        Return the start position of every tree, (trees, 3).

        With `starts` (entry points chosen over candidates or a region, scene.md) tree b
        starts at starts[b % len(starts)], in the orientation of `start`; else all at start.
        """
        if self.starts is None:
            return np.broadcast_to(self.start[:3, 3], (trees, 3)).copy()
        starts = np.asarray(self.starts, dtype=float).reshape(-1, 3)
        return starts[np.arange(trees) % len(starts)]


@dataclass(frozen=True)
class RRTResult:
    """The best path of the forest and per-tree statistics."""

    status: PlanStatus
    arcs: tuple[PathArc, ...]
    cost: float                     # path length [m] (inf when none)
    goal_error: float               # distance of the path's end to the goal [m]
    elapsed_s: float
    tree_costs: np.ndarray = field(repr=False)   # (trees,) inf where a tree failed
    tree_nodes: np.ndarray = field(repr=False)   # (trees,) nodes added per tree
    tree_iterations: np.ndarray = field(repr=False)  # (trees,) iterations until done
    tree_paths: tuple[tuple[PathArc, ...], ...] = field(default=(), repr=False)

    @property
    def ok(self) -> bool:
        """Whether the path reaches the goal region."""
        return self.status is PlanStatus.EXACT


def _sample_ball(rng: np.random.Generator, n: int, radius: float, planar: bool) -> np.ndarray:
    """Uniform points in a ball (disc in the plane x = 0) of `radius`, shape (n, 3)."""
    if radius <= 0.0:
        return np.zeros((n, 3))
    dim = 2 if planar else 3
    v = rng.normal(size=(n, dim))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    v *= radius * rng.random((n, 1)) ** (1.0 / dim)
    if planar:
        return np.concatenate([np.zeros((n, 1)), v], axis=1)
    return v


class _Forest:
    """Node arrays of `trees` RRTs grown in lock-step; slot 0 of each tree is the root."""

    def __init__(self, trees: int, capacity: int, start: np.ndarray,
                 positions: np.ndarray) -> None:
        self.pos = np.zeros((trees, capacity, 3))
        self.rot = np.zeros((trees, capacity, 3, 3))
        self.start_rot = np.zeros((trees, capacity, 3, 3))  # frame before each node's arc
        self.parent = np.full((trees, capacity), -1, dtype=np.int64)
        self.cost = np.zeros((trees, capacity))
        self.arc = np.zeros((trees, capacity, 3))  # (length, curvature, phi) into the node
        self.pos[:, 0] = positions
        self.rot[:, 0] = start[:3, :3]
        self.count = np.ones(trees, dtype=np.int64)

    def add(self, trees: np.ndarray, parents: np.ndarray, start_rot: np.ndarray,
            arcs: np.ndarray, ends: np.ndarray) -> np.ndarray:
        """Append one node to each of `trees`; return the new node indices."""
        idx = self.count[trees]
        self.pos[trees, idx] = ends[:, :3, 3]
        self.rot[trees, idx] = ends[:, :3, :3]
        self.start_rot[trees, idx] = start_rot
        self.parent[trees, idx] = parents
        self.cost[trees, idx] = self.cost[trees, parents] + arcs[:, 0]
        self.arc[trees, idx] = arcs
        self.count[trees] += 1
        return idx

    def path(self, tree: int, node: int) -> list[PathArc]:
        """Return the arcs from the root to `node` (parent pointers; the thesis uses BFS)."""
        arcs = []
        while node > 0:
            length, curvature, phi = self.arc[tree, node]
            parent = self.parent[tree, node]
            start = make_pose(self.start_rot[tree, node], self.pos[tree, parent])
            end = make_pose(self.rot[tree, node], self.pos[tree, node])
            arcs.append(PathArc(start, float(length), float(curvature), float(phi), end))
            node = parent
        return arcs[::-1]


class _Sampler:
    """P_rand and entry-orientation draws for one problem and configuration."""

    def __init__(self, problem: Problem, config: RRTConfig, rng: np.random.Generator,
                 starts: np.ndarray) -> None:
        self.problem = problem
        self.config = config
        self.rng = rng
        ws = problem.checker.workspace
        lo = np.array(ws.min, dtype=float)
        hi = np.array(ws.max, dtype=float)
        goal = np.asarray(problem.goal, dtype=float)
        if config.bias == 'bias4':
            if problem.planar:
                # 4.2.2: limit the height of the sampled point to around the target's.
                hi[2] = min(hi[2], goal[2] + problem.goal_radius)
            else:
                # 5.2: the box spanned by start(s) and target, padded where it is thin.
                box_lo = np.minimum(starts.min(axis=0), goal) - config.sample_margin
                box_hi = np.maximum(starts.max(axis=0), goal) + config.sample_margin
                lo, hi = np.maximum(lo, box_lo), np.minimum(hi, box_hi)
        if problem.planar:
            lo[0] = hi[0] = 0.0
        self.lo, self.hi = lo, hi
        # The tangent of each tree: from its own start to the target.
        chord = goal - starts
        self.tangent = chord / np.maximum(np.linalg.norm(chord, axis=1, keepdims=True), 1e-12)
        if problem.starts is None:   # one start: one nominal frame
            self.nominal = np.broadcast_to(frame_from_direction(self.tangent[0]),
                                           (len(starts), 3, 3))
        else:
            self.nominal = np.array([frame_from_direction(t) for t in self.tangent])
        self.heading = np.arctan2(self.tangent[:, 1], self.tangent[:, 2])

    def points(self, n: int) -> np.ndarray:
        """Draw P_rand for n trees, shape (n, 3)."""
        p = self.lo + (self.hi - self.lo) * self.rng.random((n, 3))
        if self.config.bias != 'none' and self.config.goal_bias > 0.0:
            to_goal = self.rng.random(n) < self.config.goal_bias
            k = int(np.count_nonzero(to_goal))
            if k:
                p[to_goal] = self.goal_points(k)
        return p

    def goal_points(self, n: int) -> np.ndarray:
        """Draw points of the target region used as connect-to-goal aims, shape (n, 3)."""
        radius = self.problem.goal_radius * self.config.goal_fraction
        return self.problem.goal + _sample_ball(self.rng, n, radius, self.problem.planar)

    def _sigma(self, n: int) -> np.ndarray:
        if self.config.theta0_sigma_deg is not None:
            return np.full(n, np.radians(self.config.theta0_sigma_deg))
        lo, hi = np.radians(self.config.sigma_range_deg)
        return self.rng.uniform(lo, hi, n)

    def orientations(self, trees: np.ndarray) -> np.ndarray:
        """Draw entry orientations R0 of `trees` (indices), shape (n, 3, 3)."""
        n = len(trees)
        normal = self.config.bias == 'bias4' or self.config.theta0_sigma_deg is not None
        if self.problem.planar:
            if normal:
                theta0 = self.heading[trees] + self._sigma(n) * self.rng.normal(size=n)
            else:
                theta0 = self.rng.uniform(-0.5 * np.pi, 0.5 * np.pi, n)
            return planar_rotation(theta0)
        if normal:
            # 5.2: three elementary rotations of the nominal single-arc frame, normal noise.
            sigma = self._sigma(n)
            a, b = sigma * self.rng.normal(size=n), sigma * self.rng.normal(size=n)
            c = self.rng.uniform(-np.pi, np.pi, n)  # roll is free: the first phi sets the bevel
            return self.nominal[trees] @ rot_x(a) @ rot_y(b) @ rot_z(c)
        # Unbiased: a direction uniform in the hemisphere about +z.
        v = self.rng.normal(size=(n, 3))
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        v[:, 2] = np.abs(v[:, 2])
        return np.array([frame_from_direction(d) for d in v])


def _check_endpoints(problem: Problem) -> PlanStatus | None:
    checker = problem.checker
    start = problem.start[:3, 3][None] if problem.starts is None else \
        np.asarray(problem.starts, dtype=float).reshape(-1, 3)
    if not checker.workspace.contains(start).all() or (
            len(checker.obstacles) and checker.obstacles.distance(start).min() < 0.0):
        return PlanStatus.INVALID_START
    goal = np.asarray(problem.goal, dtype=float)[None]
    if not checker.workspace.contains(goal)[0]:
        return PlanStatus.INVALID_GOAL
    if len(checker.obstacles) and (
            checker.obstacles.distance(goal)[0] < checker.clearance - problem.goal_radius):
        return PlanStatus.INVALID_GOAL  # the whole goal region is inside an obstacle
    return None


def st_rrt(problem: Problem, config: RRTConfig, rng: np.random.Generator) -> RRTResult:
    """
    Grow `config.trees` RRTs toward the goal and return the shortest path found.

    Each tree stops at its first solution, as ST-RRT does; the forest stops when every tree
    has, after `max_iterations`, or when `time_budget_s` is spent.
    """
    t0 = time.perf_counter()
    B, K = config.trees, config.max_iterations
    invalid = _check_endpoints(problem)
    none = np.full(B, np.inf)
    if invalid is not None:
        return RRTResult(invalid, (), np.inf, np.inf, time.perf_counter() - t0, none,
                         np.zeros(B, int), np.zeros(B, int))
    positions = problem.tree_starts(B)
    sampler = _Sampler(problem, config, rng, positions)
    forest = _Forest(B, K + 1, problem.start, positions)
    checker, planar = problem.checker, problem.planar
    goal = np.asarray(problem.goal, dtype=float)
    connect = config.bias != 'none'
    free = problem.free_orientation
    if free and config.theta0 == 'per_run':
        forest.rot[:, 0] = sampler.orientations(np.arange(B))
    # Solutions: the node the final arc leaves from, and that arc (None: the node is in goal).
    sol_cost = np.full(B, np.inf)
    sol_node = np.full(B, -1, dtype=np.int64)
    sol_arc = np.zeros((B, 3))
    iterations = np.zeros(B, dtype=np.int64)
    done = np.zeros(B, dtype=bool)
    slots = np.arange(K + 1)
    needed = max(1, int(np.ceil(config.quorum * B)))
    for it in range(K):
        active = np.flatnonzero(~done)
        if active.size == 0 or B - active.size >= needed:
            break
        if config.time_budget_s is not None and time.perf_counter() - t0 > config.time_budget_s:
            break
        iterations[active] += 1
        n_act = active.size
        p_rand = sampler.points(n_act)
        if free and config.theta0 == 'per_iteration':
            forest.rot[active, 0] = sampler.orientations(active)
        # Connect-to-goal candidates: every new node (bias2), and the root whenever its
        # orientation is new (a direct single arc from the entry is the best path there is).
        cand_trees, cand_nodes = [], []
        if connect and (it == 0 or (free and config.theta0 == 'per_iteration')):
            cand_trees.append(active)
            cand_nodes.append(np.zeros(n_act, dtype=np.int64))
        m = int(forest.count[active].max())
        arcs = arc_to_point_rp(forest.rot[active, :m], forest.pos[active, :m],
                               p_rand[:, None, :], planar)
        ok = reachable(arcs, problem.kappa0, problem.max_turn, problem.kappa_min)
        ok &= slots[None, :m] < forest.count[active, None]
        dist = np.where(ok, arcs.length, np.inf)
        near = np.argmin(dist, axis=1)
        rows = np.arange(n_act)
        has = np.isfinite(dist[rows, near])
        if has.any():
            trees, near, rows = active[has], near[has], rows[has]
            arc = np.stack([arcs.length[rows, near], arcs.curvature[rows, near],
                            arcs.phi[rows, near]], axis=1)
            start = make_pose(forest.rot[trees, near], forest.pos[trees, near])
            valid = checker.arcs_valid(start, arc[:, 0], arc[:, 1], arc[:, 2])
            if valid.any():
                trees, near, arc, start = trees[valid], near[valid], arc[valid], start[valid]
                ends = start @ arc_transform(arc[:, 0], arc[:, 1], arc[:, 2])
                new = forest.add(trees, near, start[:, :3, :3], arc, ends)
                # P_new in P_target: the new node itself reached the goal region.
                in_goal = np.linalg.norm(ends[:, :3, 3] - goal, axis=1) <= problem.goal_radius
                if in_goal.any():
                    t = trees[in_goal]
                    sol_cost[t] = forest.cost[t, new[in_goal]]
                    sol_node[t] = new[in_goal]
                    sol_arc[t] = 0.0
                    done[t] = True
                if connect:
                    cand_trees.append(trees[~in_goal])
                    cand_nodes.append(new[~in_goal])
        if not cand_trees:
            continue
        t, nodes = np.concatenate(cand_trees), np.concatenate(cand_nodes)
        keep = ~done[t]
        t, nodes = t[keep], nodes[keep]
        if t.size == 0:
            continue
        # bias2: try to connect the candidates to random points of the target region.
        aims = sampler.goal_points(t.size)
        garc = arc_to_point_rp(forest.rot[t, nodes], forest.pos[t, nodes], aims, planar)
        reach = reachable(garc, problem.kappa0, problem.max_turn, problem.kappa_min)
        if not reach.any():
            continue
        t, nodes = t[reach], nodes[reach]
        g = np.stack([garc.length[reach], garc.curvature[reach], garc.phi[reach]], axis=1)
        poses = make_pose(forest.rot[t, nodes], forest.pos[t, nodes])
        good = checker.arcs_valid(poses, g[:, 0], g[:, 1], g[:, 2])
        t, nodes, g = t[good], nodes[good], g[good]
        # A tree may have two candidates (root and new node): keep its shorter solution.
        cost = forest.cost[t, nodes] + g[:, 0]
        order = np.lexsort((cost, t))
        first = np.ones(order.size, dtype=bool)
        first[1:] = t[order][1:] != t[order][:-1]
        pick = order[first]
        t, nodes, g = t[pick], nodes[pick], g[pick]
        sol_cost[t] = cost[pick]
        sol_node[t] = nodes
        sol_arc[t] = g
        done[t] = True
    return _result(problem, forest, sol_cost, sol_node, sol_arc, iterations,
                   time.perf_counter() - t0)


def _result(problem: Problem, forest: _Forest, sol_cost: np.ndarray, sol_node: np.ndarray,
            sol_arc: np.ndarray, iterations: np.ndarray, elapsed: float) -> RRTResult:
    goal = np.asarray(problem.goal, dtype=float)
    nodes = forest.count - 1
    solved = np.flatnonzero(np.isfinite(sol_cost))
    # The final connect-to-goal arcs of every solved tree, in one transform.
    final_start = make_pose(forest.rot[solved, sol_node[solved]],
                            forest.pos[solved, sol_node[solved]])
    final_end = final_start @ arc_transform(sol_arc[solved, 0], sol_arc[solved, 1],
                                            sol_arc[solved, 2])
    paths = []
    for i, b in enumerate(solved):
        path = forest.path(b, int(sol_node[b]))
        if sol_arc[b, 0] > 0.0:
            length, curvature, phi = sol_arc[b]
            path.append(PathArc(final_start[i], float(length), float(curvature), float(phi),
                                final_end[i]))
        paths.append(tuple(path))
    if solved.size:
        best = int(np.argmin(sol_cost[solved]))
        arcs = paths[best]
        error = float(np.linalg.norm(arcs[-1].end[:3, 3] - goal))
        return RRTResult(PlanStatus.EXACT, arcs, float(sol_cost[solved[best]]), error, elapsed,
                         sol_cost, nodes, iterations, tuple(paths))
    if nodes.max() == 0:
        return RRTResult(PlanStatus.INFEASIBLE if forest.count.max() == 1 else
                         PlanStatus.TIMEOUT, (), np.inf, np.inf, elapsed, sol_cost, nodes,
                         iterations)
    # Best effort: the node nearest the goal over the forest.
    d = np.linalg.norm(forest.pos - goal, axis=2)
    d[np.arange(d.shape[1])[None, :] >= forest.count[:, None]] = np.inf
    d[:, 0] = np.inf
    b, node = np.unravel_index(int(np.argmin(d)), d.shape)
    arcs = tuple(forest.path(int(b), int(node)))
    return RRTResult(PlanStatus.APPROXIMATE, arcs, float(forest.cost[b, node]),
                     float(d[b, node]), elapsed, sol_cost, nodes, iterations)


def single_arcs(poses: np.ndarray, goals: np.ndarray, kappa0: float, checker: ArcChecker,
                planar: bool, max_turn: float = 0.5 * np.pi, kappa_min: float = 0.0,
                max_length: float = np.inf) -> tuple[ArcToPoint, np.ndarray]:
    """
    Return the single arcs from every pose to every goal and which are collision-free.

    This is collision_free_reachable of MT-RRT (4.3, 5.4), vectorized over (poses x goals).

    :param poses: (P, 4, 4); goals: (G, 3)
    :returns: the (P, G) arcs and a (P, G) bool mask of reachable, collision-free ones
    """
    poses = np.asarray(poses, dtype=float).reshape(-1, 4, 4)
    goals = np.asarray(goals, dtype=float).reshape(-1, 3)
    arcs = arc_to_point(poses[:, None], goals[None, :], planar)
    ok = reachable(arcs, kappa0, max_turn, kappa_min) & (arcs.length <= max_length)
    ok &= arcs.length > 0.0
    pi, gi = np.nonzero(ok)
    if pi.size:
        valid = checker.arcs_valid(poses[pi], arcs.length[pi, gi], arcs.curvature[pi, gi],
                                   arcs.phi[pi, gi])
        ok[pi[~valid], gi[~valid]] = False
    return arcs, ok
