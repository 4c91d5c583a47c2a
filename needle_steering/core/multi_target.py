"""
Preoperative multi-target planning: MT-RRT (thesis 4.3 and 5.4) and the sequential baseline.

MT-RRT, in the shape of the pseudocode:

    while S_T != {}:
        T_RRT <- farthest_target(P_0, S_T)               Euclidean
        P <- ST-RRT(P_0, T_RRT)                          best of many trees
        S_r <- retraction_states(T_RRT, P, P_0)          equally spaced along each arc
        for r_i in S_r:                                   from the target back to the entry
            Q_reach <- collision_free_reachable(r_i, S_T)
            while Q_reach:
                q_near <- closest_target(r_i, Q_reach)   arc length
                insert r_i -> q_near                     a single arc
                second level: targets reachable from q_near (2D, Fig. 4.6), or from the
                retraction states r_i2 along that branch (3D, MT-RRT_3D)

The sequential planner (Fig. 4.5) plans each target with its own full insertion and
retraction. Both write a core.plan.Plan. The same code serves 2D (plane x = 0) and 3D.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
import time

import numpy as np

from .kinematics import arc_transform, frame_from_direction, make_pose
from .plan import Plan, PlanBuilder
from .rrt import PathArc, PlanStatus, Problem, RRTConfig, RRTResult, single_arcs, st_rrt
from .entry_choice import (entry_points, entry_starts, has_entry_choice, nearest_entry,
                           root_options)
from .tree_search import SearchTree
from .validity import ArcChecker


@dataclass(frozen=True)
class PlannerConfig:
    """
    Parameters of the multi-target and sequential planners.

    :param rrt: the ST-RRT forest used for each full insertion
    :param retraction_spacing: distance between retraction states along an arc [m]
    :param branch_max_length: longest single arc accepted from a retraction state [m]
        (4.3.1: "the length of each circular arc is further limited")
    :param second_level: 'target' tries the remaining targets from each reached target
        (MT-RRT_2D, Fig. 4.6); 'branch' from every retraction state along the branch
        (MT-RRT_3D, S_r2)
    :param candidates: how many of the forest's paths to the first target are tried as the
        trunk; the one with the smallest whole-plan insertion length is kept
    :param diversity: entry directions closer than this [rad] count as one route when the
        candidates are picked
    :param kappa_min: lower bound on path curvature (section 4.4); 0 = duty cycling
    :param retry_factor: budget multiplier of the second ST-RRT attempt before a target is
        set aside as unreachable
    :param first_attempt_iterations: iterations of the first attempt at a full insertion
    :param search: 'tree' grows the plan cheapest arc first from every state of the tree and
        improves it by cutting and regrowing (core.tree_search); 'thesis' branches off the
        trunk's retraction states deepest first, as the pseudocode of 4.3
    :param entry_tree_factor: with entry candidates or a region, a full insertion's forest
        has this many times the trees (they start at the entry points in turn)
    :param full_candidates: of the `candidates` trunks, how many (best by a quick bound)
        are grown into whole trees to pick the trunk ('tree')
    :param improve_passes: sweeps of the cut-and-regrow local search ('tree')
    :param budget_s: wall-clock budget [s] of an anytime search: new forests and trunks are
        tried until it is spent and the shortest plan is kept; None: one round (the default
        effort, the same plan for a seed on any machine)
    """

    rrt: RRTConfig = RRTConfig(trees=32, max_iterations=200, quorum=0.5)
    retraction_spacing: float = 0.005
    branch_max_length: float = np.inf
    second_level: str = 'target'
    candidates: int = 8
    diversity: float = np.radians(2.0)
    kappa_min: float = 0.0
    collision_step: float = 5e-4
    retry_factor: int = 3
    first_attempt_iterations: int = 30
    unreachable_test: bool = True
    search: str = 'tree'
    entry_tree_factor: int = 1
    full_candidates: int = 1
    improve_passes: int = 1
    budget_s: float | None = None

    def with_budget(self, seconds: float | None) -> 'PlannerConfig':
        """Return this configuration with an anytime budget (`plan --budget SECONDS`)."""
        return replace(self, budget_s=seconds)


@dataclass
class _Branch:
    """A single arc from a retraction state to a target, and what hangs off it."""

    state: int                 # index into the trunk's retraction states
    target: int                # scene target index
    arc: tuple[float, float, float]
    second: list = field(default_factory=list)   # (branch state k, target, arc)


def checker_for(scene, config: PlannerConfig, t: float = 0.0) -> ArcChecker:
    """Return the arc checker for the scene at time t (obstacles inflated by the margin)."""
    return ArcChecker(scene.obstacles_at(t), scene.workspace, scene.safety_margin,
                      config.collision_step)


def entry_pose(scene) -> np.ndarray:
    """Return the entry frame: along `entry.direction`, or the thesis' X_0 = [I | P_0]."""
    if scene.entry_direction is not None:
        return make_pose(frame_from_direction(scene.entry_direction), scene.entry_position)
    return make_pose(np.eye(3), scene.entry_position)


def _split(arc: PathArc, spacing: float) -> list[np.ndarray]:
    """Return the poses at the piece ends of one arc (as PlanBuilder.add_path splits it)."""
    pieces = max(1, int(np.ceil(arc.length / spacing - 1e-9)))
    lengths = arc.length * np.arange(1, pieces + 1) / pieces
    turned = arc.start @ arc_transform(0.0, 0.0, arc.phi)
    return list(turned @ arc_transform(lengths, arc.curvature, 0.0))


def retraction_states(arcs: tuple[PathArc, ...], spacing: float) -> np.ndarray:
    """
    Return the retraction states of a path, from the target back to the entry, (R, 4, 4).

    They are the ends of the pieces each arc is split into (equally spaced per arc, 4.3.1,
    exactly as PlanBuilder.add_path splits it), then the entry pose itself.
    """
    length = np.array([a.length for a in arcs])
    pieces = np.maximum(1, np.ceil(length / spacing - 1e-9)).astype(np.int64)
    owner = np.repeat(np.arange(len(arcs)), pieces)
    k = np.arange(owner.size) - np.repeat(np.cumsum(pieces) - pieces, pieces) + 1
    turned = np.array([a.start for a in arcs]) @ arc_transform(0.0, 0.0, [a.phi for a in arcs])
    curvature = np.array([a.curvature for a in arcs])
    ends = turned[owner] @ arc_transform(length[owner] * k / pieces[owner], curvature[owner],
                                         0.0)
    return np.concatenate([ends[::-1], arcs[0].start[None]])


class _Planner:
    """One planning call over a scene: the shared state of MT-RRT and the sequential plan."""

    def __init__(self, scene, config: PlannerConfig, rng: np.random.Generator) -> None:
        self.scene = scene
        self.config = config
        self.rng = rng
        self.checker = checker_for(scene, config)
        self.targets = scene.target_positions(0.0)
        self.names = scene.target_names()
        self.planar = scene.dimension == 2
        self.start = entry_pose(scene)
        self.choice = has_entry_choice(scene)   # trunks start at the entry points in turn
        self.unreached: list[str] = []
        self._proven: np.ndarray | None = None

    def problem(self, goal: np.ndarray, start: np.ndarray | None = None) -> Problem:
        free = start is None and self.scene.entry_direction is None
        starts = self.entry_starts(goal) if start is None and self.choice else None
        return Problem(self.start if start is None else start, goal, self.scene.target_radius,
                       self.scene.kappa0, self.checker, free_orientation=free,
                       planar=self.planar, max_turn=self.scene.max_turn,
                       kappa_min=self.config.kappa_min, starts=starts)

    def entry_starts(self, goal: np.ndarray) -> np.ndarray:
        """
        Return the entry points the trees of a full insertion start from, (n, 3).

        Candidates: all of them, nearest to the goal first (the forest's trees take them in
        turn). A region: its point nearest to the goal, then points drawn uniformly in it.
        Points inside an inflated obstacle are left out.
        """
        region = getattr(self.scene, 'entry_region', None)
        if region is None:
            points = entry_points(self.scene)
            points = points[np.argsort(np.linalg.norm(points - goal, axis=1), kind='stable')]
        else:
            n = self.config.rrt.trees * self.config.entry_tree_factor
            lo, hi = np.asarray(region.min), np.asarray(region.max)
            drawn = lo + (hi - lo) * self.rng.random((n - 1, 3))
            points = np.concatenate([nearest_entry(self.scene, goal)[None], drawn])
        obstacles = self.checker.obstacles
        if len(obstacles):
            free = obstacles.distance(points) >= self.checker.margin
            points = points[free] if free.any() else points[:1]
        return points

    def proven_unreachable(self, j: int) -> bool:
        """Whether target j is provably unreachable (computed once for all targets)."""
        if not self.config.unreachable_test or not self.planar or self.choice:
            return False
        if self._proven is None:
            from .unreachability import prove_unreachable_2d
            heading = None
            if self.scene.entry_direction is not None:
                d = self.scene.entry_direction
                heading = float(np.arctan2(d[1], d[2]))
            result = prove_unreachable_2d(
                self.scene.entry_position[1:], heading, self.targets[:, 1:],
                self.scene.target_radius, self.scene.kappa0, self.scene.workspace.min[1:],
                self.scene.workspace.max[1:], self.scene.obstacles_at(0.0),
                self.scene.safety_margin)
            self._proven = np.asarray(result.unreachable, dtype=bool)
        return bool(self._proven[j])

    def full_insertion(self, j: int) -> RRTResult | None:
        """ST-RRT from the entry to target j; None when it is set aside (4.3.2, Fig. 4.9)."""
        problem = self.problem(self.targets[j])
        rrt = self.config.rrt
        if self.choice:   # the trees share out the entry points: more of them
            rrt = replace(rrt, trees=rrt.trees * self.config.entry_tree_factor)
        # A short first attempt: a forest that finds nothing in it is either facing an
        # unreachable target (the prover settles that quickly) or a hard one (full retry).
        first = replace(rrt, max_iterations=min(rrt.max_iterations,
                                                self.config.first_attempt_iterations))
        result = st_rrt(problem, first, self.rng)
        if result.ok:
            return result
        if result.status in (PlanStatus.INVALID_GOAL, PlanStatus.INVALID_START):
            return None
        if self.proven_unreachable(j):
            return None
        retry = replace(rrt, max_iterations=rrt.max_iterations * self.config.retry_factor)
        result = st_rrt(problem, retry, self.rng)
        return result if result.ok else None

    def reach_table(self, states: np.ndarray, order: list[int]) -> tuple[object, np.ndarray]:
        """Return the single arcs from states (S, 4, 4) to targets `order`, and which are ok."""
        cfg = self.config
        return single_arcs(states, self.targets[order], self.scene.kappa0, self.checker,
                           self.planar, self.scene.max_turn, cfg.kappa_min,
                           cfg.branch_max_length)

    def reach_all(self, states: np.ndarray, cols: np.ndarray) -> tuple:
        """Return the single arcs from states (S, 4, 4) to targets `cols`, and which are ok."""
        cfg = self.config
        return single_arcs(states, self.targets[cols], self.scene.kappa0, self.checker,
                           self.planar, self.scene.max_turn, cfg.kappa_min,
                           cfg.branch_max_length)

    def entry_distance(self, j: int) -> float:
        """Return the distance of target j from its nearest entry point [m]."""
        t = self.targets[j]
        return float(np.linalg.norm(t - nearest_entry(self.scene, t)))

    def branch_states(self, start: np.ndarray, arc: tuple[float, float, float]) -> np.ndarray:
        """Second-level states of a branch, deepest (its target) first (S_r2 of MT-RRT_3D)."""
        end = start @ arc_transform(*arc)
        if self.config.second_level != 'branch':
            return end[None]
        return np.array(_split(PathArc(start, *arc, end), self.config.retraction_spacing)[::-1])

    def second_table(self, states: np.ndarray, table: tuple[object, np.ndarray],
                     order: list[int]) -> tuple | None:
        """
        Return the second-level arcs from the end of every feasible branch (2D mode).

        The 2D second level leaves from the branch's target only (Fig. 4.6), so the arcs of
        all of them are one vectorized call; None in 3D mode (computed per branch).
        """
        arcs, ok = table
        ri, ci = np.nonzero(ok)
        if self.config.second_level == 'branch' or not ri.size:
            return None
        ends = states[ri] @ arc_transform(arcs.length[ri, ci], arcs.curvature[ri, ci],
                                          arcs.phi[ri, ci])
        rows = np.full(ok.shape, -1, dtype=np.int64)
        rows[ri, ci] = np.arange(ri.size)
        return self.reach_table(ends, order), rows

    def branch_out(self, states: np.ndarray, remaining: set[int], order: list[int],
                   table: tuple[object, np.ndarray], pre: tuple | None = None,
                   offset: int = 0) -> tuple[list[_Branch], float]:
        """
        Reach what can be reached from the retraction states, greedily (MT-RRT lines 8-27).

        :param states: retraction states (R, 4, 4), deepest first
        :param remaining: targets not yet reached; updated in place
        :param order: target index of each table column
        :param table: `reach_table(states, order)`
        :param pre: `second_table` of these states (2D), indexed by (offset + r, column)
        :returns: the branches and their insertion length [m]
        """
        arcs, ok = table
        if pre is None and offset == 0:
            pre = self.second_table(states, table, order)
        branches, cost = [], 0.0
        for r in range(len(states)):
            q_reach = [c for c in np.flatnonzero(ok[r]) if order[c] in remaining]
            while q_reach:
                c = min(q_reach, key=lambda c: arcs.length[r, c])
                q_reach.remove(c)
                remaining.discard(order[c])
                branch = _Branch(r, order[c], (float(arcs.length[r, c]),
                                               float(arcs.curvature[r, c]),
                                               float(arcs.phi[r, c])))
                if pre is None:
                    cost += branch.arc[0] + self._second_level(states[r], branch, remaining)
                else:
                    (arcs2, ok2), rows = pre
                    f = rows[offset + r, c]
                    cost += branch.arc[0] + self._take_second(
                        branch, remaining, order, arcs2.length[f:f + 1],
                        arcs2.curvature[f:f + 1], arcs2.phi[f:f + 1], ok2[f:f + 1])
                branches.append(branch)
                q_reach = [c for c in q_reach if order[c] in remaining]
        return branches, cost

    def _second_level(self, start: np.ndarray, branch: _Branch, remaining: set[int]) -> float:
        """Reach targets from the retraction states along a branch (3D, S_r2 of MT-RRT_3D)."""
        if not remaining:
            return 0.0
        order = sorted(remaining)
        arcs, ok = self.reach_table(self.branch_states(start, branch.arc), order)
        return self._take_second(branch, remaining, order, arcs.length, arcs.curvature,
                                 arcs.phi, ok)

    @staticmethod
    def _take_second(branch: _Branch, remaining: set[int], order: list[int],
                     length: np.ndarray, curvature: np.ndarray, phi: np.ndarray,
                     ok: np.ndarray) -> float:
        """Take every reachable remaining target from each second-level state, closest first."""
        cost = 0.0
        for k in range(ok.shape[0]):
            for c in sorted(np.flatnonzero(ok[k]), key=lambda c: length[k, c]):
                if order[c] not in remaining:
                    continue
                remaining.discard(order[c])
                branch.second.append((k, order[c], (float(length[k, c]),
                                                    float(curvature[k, c]), float(phi[k, c]))))
                cost += float(length[k, c])
        return cost

    def commit_trunk(self, builder: PlanBuilder, target: int, arcs: tuple[PathArc, ...],
                     branches: list[_Branch]) -> None:
        """Write one trunk, its branches and second-level arcs into the plan."""
        spacing = self.config.retraction_spacing
        ids = builder.add_path(None, arcs, spacing)
        for sid in ids:
            builder.insert(sid)
        builder.reach(self.names[target])
        state_ids = ids[::-1] + [None]   # retraction states, deepest first; None = entry
        states = retraction_states(arcs, spacing)
        for b in branches:
            parent = state_ids[b.state]
            arc = PathArc(states[b.state], *b.arc, states[b.state] @ arc_transform(*b.arc))
            split = spacing if self.config.second_level == 'branch' else None
            pieces = builder.add_path(parent, (arc,), split)
            for sid in pieces:
                builder.insert(sid)
            builder.reach(self.names[b.target])
            branch_states = pieces[::-1]
            for k, j, arc2 in b.second:
                seg = builder.segments[branch_states[k]]
                sid = builder.add_segment(seg.id, seg.end, *arc2)
                builder.insert(sid)
                builder.reach(self.names[j])


def _diverse(paths, n: int, angle: float) -> list:
    """
    Pick up to n trunks, shortest first, preferring ones that leave the entry differently.

    Trunks of one forest that start within `angle` of each other take the same route, so
    their branching is much the same; spreading the candidates over routes (e.g. either side
    of an obstacle) finds better whole plans for the same evaluation cost.
    """
    paths = sorted(paths, key=lambda p: sum(a.length for a in p))
    picked, rest = [], []
    for p in paths:
        z = p[0].start[:3, 2]
        if all(np.dot(z, q[0].start[:3, 2]) < np.cos(angle) for q in picked):
            picked.append(p)
        else:
            rest.append(p)
    return (picked + rest)[:n]


def _rows(arcs, rows: slice):
    """Return the rows of an ArcToPoint table."""
    return type(arcs)(arcs.length[rows], arcs.curvature[rows], arcs.phi[rows], arcs.theta[rows])


def plan_multi_target(scene, config: PlannerConfig, rng: np.random.Generator) -> Plan:
    """
    Plan a tree-like path to every reachable target (MT-RRT_2D / MT-RRT_3D).

    With `config.budget_s` the search is anytime: rounds of new forests run until the budget
    is spent (at least one round), and the shortest plan is returned.
    """
    if config.search == 'thesis':
        return _plan_thesis(scene, config, rng)
    if config.search != 'tree':
        raise ValueError(f'unknown search {config.search!r}')
    t0 = time.perf_counter()
    planner = _Planner(scene, config, rng)
    # With an entry choice, first as from the nominal entry point alone (then moved), so
    # that the plan is never longer than the single entry's for a seed; then free.
    best = _tree_round(planner, config, nominal=planner.choice)
    rounds = 1
    if planner.choice:
        found = _tree_round(planner, config)
        rounds += 1
        if _better(found, best):
            best = found
    if config.budget_s is not None:
        end = t0 + config.budget_s
        deadline = lambda: time.perf_counter() >= end  # noqa: E731
        best[0].improve(ANYTIME_PASSES, deadline)
        # Anytime: new forests, more trunks grown in full, the local search to its end, then
        # random cuts of a few edges at once (ruin and recreate).
        wider = replace(config, candidates=2 * config.candidates,
                        full_candidates=max(3, config.full_candidates),
                        improve_passes=ANYTIME_PASSES)
        while not deadline():
            found = _tree_round(planner, wider, deadline, nominal=planner.choice and rounds % 2)
            if found is None:
                break
            rounds += 1
            _perturb(found[0], rng, deadline)
            if _better(found, best):
                best = found
    tree, unreached = best
    builder = PlanBuilder()
    tree.write(builder, planner.names)
    elapsed = time.perf_counter() - t0
    return builder.build(scene.name, scene.dimension, scene.kappa0, 'multi-target', unreached,
                         elapsed, {'search_rounds': rounds})


ANYTIME_PASSES = 50      # local-search sweeps of the anytime search (it stops at no gain)
PERTURB_TRIES = 30       # random multi-edge cuts tried per anytime round


def _perturb(tree: SearchTree, rng: np.random.Generator, deadline) -> None:
    """Cut two or three random edges at once and regrow; keep what shortens the tree."""
    for _ in range(PERTURB_TRIES):
        if deadline():
            return
        live = [e for e in range(len(tree.edges)) if tree.alive[e]
                and tree.edges[e].parent is not None]
        if len(live) < 2:
            return
        k = min(len(live), int(rng.integers(2, 4)))
        if tree.try_regrow([int(e) for e in rng.choice(live, k, replace=False)]):
            tree.improve(1, deadline)


def _better(a: tuple, b: tuple) -> bool:
    """Whether round a beats round b: fewer targets set aside, then a shorter tree."""
    return (len(a[1]), a[0].length) < (len(b[1]), b[0].length)


def _tree_round(planner: _Planner, config: PlannerConfig, deadline=None,
                nominal: bool = False) -> tuple[SearchTree, list[str]] | None:
    """
    Run one round of the tree search: trunks, cheapest attachment, local search.

    Trunks go to the farthest targets left. Returns the tree and the names of the targets
    set aside; None when the deadline came before the tree was whole.

    `nominal` (a scene with entry candidates or a region): the tree is grown from the
    nominal entry point, as from a single one, and then the local search may move every
    insertion to any entry point; this round is never worse than the single entry's.

    As MT-RRT: while targets remain, the farthest one gets a full insertion (ST-RRT forest);
    its shortest few routes are each tried as the trunk with everything then attachable
    grown onto the tree, and the one leaving the least to insert is kept.
    """
    choice = planner.choice
    roots = root_options(planner.scene, planner.checker, planner.targets, config,
                         nominal=nominal and choice)
    tree = SearchTree(planner.reach_all, len(planner.targets), config.retraction_spacing, roots)
    planner.choice = choice and not nominal
    try:
        grown = _grow_trunks(planner, config, tree, deadline)
    finally:
        planner.choice = choice
    if grown is None:
        return None
    tree.improve(config.improve_passes, deadline)
    if nominal and choice:
        tree.roots = root_options(planner.scene, planner.checker, planner.targets, config)
        tree.improve(config.improve_passes, deadline)
    return tree, grown


def _grow_trunks(planner: _Planner, config: PlannerConfig, tree: SearchTree,
                 deadline) -> list[str] | None:
    """Add trunks to the farthest targets left and grow; return the targets set aside."""
    remaining = set(range(len(planner.targets)))
    unreached: list[str] = []
    while remaining:
        if deadline is not None and deadline():
            return None
        far = max(remaining, key=planner.entry_distance)
        result = planner.full_insertion(far)
        if result is None:
            remaining.discard(far)
            unreached.append(planner.names[far])
            continue
        paths = _diverse(result.tree_paths, max(1, config.candidates), config.diversity)
        rest = remaining - {far}
        if len(paths) > config.full_candidates and rest:
            paths = _rank_trunks(planner, paths, sorted(rest))[:max(1, config.full_candidates)]
        best = None
        for arcs in paths:
            mark = tree.mark()
            tree.add_path(arcs, far)
            left = tree.grow(rest)
            # A target left over costs at least its distance from the entry later.
            score = tree.length + sum(planner.entry_distance(j) for j in left)
            if best is None or score < best[0]:
                best = (score, arcs)
            tree.undo(mark)
        tree.add_path(best[1], far)
        remaining = tree.grow(rest)
    return unreached


def _rank_trunks(planner: _Planner, paths: list, order: list[int]) -> list:
    """
    Return candidate trunks, best first, by a quick bound on their whole plan.

    Score: the trunk, plus for each other target the shortest single arc from one of the
    trunk's retraction states (or its entry distance): one vectorized reachability test for
    every candidate, before the few best are grown in full.
    """
    spacing = planner.config.retraction_spacing
    states = [retraction_states(arcs, spacing) for arcs in paths]
    arcs_all, ok = planner.reach_all(np.concatenate(states), np.asarray(order))
    cost = np.where(ok, arcs_all.length, np.inf)
    fallback = np.array([planner.entry_distance(j) for j in order])
    scores, offset = [], 0
    for arcs, st in zip(paths, states):
        best = cost[offset:offset + len(st)].min(axis=0)
        offset += len(st)
        scores.append(sum(a.length for a in arcs) + float(np.minimum(best, fallback).sum()))
    return [paths[i] for i in np.argsort(scores, kind='stable')]


def choose_entry(scene, goal: np.ndarray, others: np.ndarray, rng: np.random.Generator,
                 config: PlannerConfig | None = None, checker: ArcChecker | None = None
                 ) -> tuple[np.ndarray, tuple[PathArc, ...]] | None:
    """
    Choose where a new insertion toward `goal` enters: the hook of a closed-loop procedure.

    One ST-RRT forest whose trees start at the entry points (candidates, or points of the
    region; the one entry point otherwise) grows to `goal`; its shortest few routes are
    ranked by the whole-plan bound of MT-RRT's trunk choice (the route, plus the shortest
    single arc from its retraction states to each of `others`, or their entry distance).

    :param goal: (3,) [m] the target the insertion aims at (e.g. predicted to its arrival)
    :param others: (n, 3) [m] the targets still to visit after it
    :returns: (entry frame (4, 4) of the chosen route, the route's arcs), None if no route
    """
    config = config or default_config(scene)
    checker = checker or checker_for(scene, config)
    goal = np.asarray(goal, dtype=float)
    others = np.asarray(others, dtype=float).reshape(-1, 3)
    problem = Problem(entry_pose(scene), goal, scene.target_radius, scene.kappa0, checker,
                      free_orientation=scene.entry_direction is None, planar=scene.planar,
                      max_turn=scene.max_turn, kappa_min=config.kappa_min,
                      starts=entry_starts(scene, goal, rng, config.rrt.trees, checker))
    result = st_rrt(problem, replace(config.rrt, max_iterations=config.rrt.max_iterations *
                                     config.retry_factor), rng)
    if not result.ok:
        return None
    paths = _diverse(result.tree_paths, max(1, config.candidates), config.diversity)
    best = None
    for arcs in paths:
        score = sum(a.length for a in arcs)
        if len(others):
            states = retraction_states(arcs, config.retraction_spacing)
            table, ok = single_arcs(states, others, scene.kappa0, checker, scene.planar,
                                    scene.max_turn, config.kappa_min, config.branch_max_length)
            fallback = np.array([np.linalg.norm(t - nearest_entry(scene, t)) for t in others])
            near = np.where(ok, table.length, np.inf).min(axis=0)
            score += float(np.minimum(near, fallback).sum())
        if best is None or score < best[0]:
            best = (score, arcs)
    arcs = best[1]
    return arcs[0].start, arcs


def _plan_thesis(scene, config: PlannerConfig, rng: np.random.Generator) -> Plan:
    """MT-RRT as the pseudocode of 4.3: branches off the trunk, deepest state first."""
    t0 = time.perf_counter()
    planner = _Planner(scene, config, rng)
    builder = PlanBuilder()
    remaining = set(range(len(planner.targets)))
    origin = scene.entry_position
    while remaining:
        far = max(remaining, key=lambda j: np.linalg.norm(planner.targets[j] - origin))
        result = planner.full_insertion(far)
        remaining.discard(far)
        if result is None:
            planner.unreached.append(planner.names[far])
            continue
        # Try the shortest few trunks of the forest; keep the cheapest whole plan.
        paths = _diverse(result.tree_paths, max(1, config.candidates), config.diversity)
        all_states = [retraction_states(arcs, config.retraction_spacing) for arcs in paths]
        order = sorted(remaining)
        if order:
            # One vectorized reachability test for the retraction states of every candidate.
            stacked = np.concatenate(all_states)
            arcs_all, ok_all = planner.reach_table(stacked, order)
            pre = planner.second_table(stacked, (arcs_all, ok_all), order)
        best, offset = None, 0
        for arcs, states in zip(paths, all_states):
            left = set(remaining)
            branches, cost = [], 0.0
            if order:
                rows = slice(offset, offset + len(states))
                table = (_rows(arcs_all, rows), ok_all[rows])
                branches, cost = planner.branch_out(states, left, order, table, pre, offset)
            offset += len(states)
            trunk = sum(a.length for a in arcs)
            # Rank by the length still needed: a trunk that leaves targets unreached will cost
            # at least their distance from the entry later.
            rest = sum(np.linalg.norm(planner.targets[j] - origin) for j in left)
            score = trunk + cost + rest
            if best is None or score < best[0]:
                best = (score, arcs, branches, left)
        _, arcs, branches, remaining = best
        planner.commit_trunk(builder, far, arcs, branches)
    elapsed = time.perf_counter() - t0
    return builder.build(scene.name, scene.dimension, scene.kappa0, 'multi-target',
                         planner.unreached, elapsed)


def plan_sequential(scene, config: PlannerConfig, rng: np.random.Generator) -> Plan:
    """Plan one full insertion and retraction per target (today's practice, Fig. 4.5)."""
    t0 = time.perf_counter()
    planner = _Planner(scene, config, rng)
    builder = PlanBuilder()
    for j in range(len(planner.targets)):
        result = planner.full_insertion(j)
        if result is None:
            planner.unreached.append(planner.names[j])
            continue
        for sid in builder.add_path(None, result.arcs):
            builder.insert(sid)
        builder.reach(planner.names[j])
        builder.move_to(None)
    elapsed = time.perf_counter() - t0
    return builder.build(scene.name, scene.dimension, scene.kappa0, 'sequential',
                         planner.unreached, elapsed)


def plan_scene(scene, strategy: str = 'multi', config: PlannerConfig | None = None,
               seed: int | None = None) -> Plan:
    """
    Plan a scene preoperatively (targets and obstacles at t = 0).

    :param strategy: 'multi' (MT-RRT) or 'sequential'
    """
    if config is None:
        config = default_config(scene)
    rng = np.random.default_rng(seed)
    if strategy == 'multi':
        plan = plan_multi_target(scene, config, rng)
    elif strategy == 'sequential':
        plan = plan_sequential(scene, config, rng)
    else:
        raise ValueError(f'unknown strategy {strategy!r}')
    plan.extras['seed'] = seed
    return plan


# Local-search sweeps with entry candidates or a region: an insertion moved to another entry
# point pays only once the branches are regrown around it, which takes a few sweeps (from one
# entry point the first sweep already converges; template-prostate-10, seeds 0-99: 29.96 cm
# with 1, 28.75 cm with 5, the same as with 20 on seeds 0-5).
ENTRY_CHOICE_PASSES = 5


def default_config(scene) -> PlannerConfig:
    """Return the planner configuration tuned for the scene's dimension and entry."""
    config = PlannerConfig(second_level='branch') if scene.dimension == 3 else PlannerConfig()
    if has_entry_choice(scene):
        config = replace(config, improve_passes=ENTRY_CHOICE_PASSES)
    return config
