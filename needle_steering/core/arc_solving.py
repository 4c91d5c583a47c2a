"""
The arc solving of the replanning procedure (thesis 5.3): paths of arcs from a pose to a point.

Every interval the procedure (core.procedure.ReplanningProcedure) replans from X_nest with
the paths solved here, each checked against the obstacles predicted for the next interval's
start:

- `single`: the single arc to a point (eq. 5.1), if reachable and collision-free;
- `turn_then_straight`: the shortest path to a point (`steering_law.turn_then_straight`);
- `repaired`: a previous plan re-anchored at X_nest, its last arc re-solved;
- `closest_arc`: the best effort when nothing reaches the point, the arc ending nearest it;
- `problem` and `rrt`: the ST-IRRT problem toward a point and its forest (4.2.2);
- `chain_valid` and `checker`: the collision check of a chain of arcs.

Arcs are (length [m], curvature [1/m], phi [rad]) tuples; a path is a list of them.
"""

from __future__ import annotations

from dataclasses import replace
import math
from typing import Callable

import numpy as np

from .kinematics import arc_local_position, arc_to_point, arc_transform, reachable
from .procedure_config import ProcedureConfig
from .rrt import PathArc, Problem, RRTConfig, RRTResult, st_rrt
from .scene import ObstacleSet
from .steering_law import turn_then_straight
from .validity import ArcChecker


def plan_length(arcs: list | None) -> float:
    """Return the length of a chain of arcs [m]; inf for None (no path)."""
    return math.inf if arcs is None else float(sum(a[0] for a in arcs))


def path_arcs(start: np.ndarray, arcs: list) -> tuple:
    """Return (length, curvature, phi) arcs from `start` as PathArc records."""
    out = []
    for length, curvature, phi in arcs:
        end = start @ arc_transform(length, curvature, phi)
        out.append(PathArc(start, length, curvature, phi, end))
        start = end
    return tuple(out)


class ArcSolver:
    """
    The paths of the replanning procedure, checked against the predicted obstacles.

    The checkers are built once per interval (`new_interval` forgets them), from the
    obstacles the provider predicts for the next interval's start.
    """

    def __init__(self, workspace, safety_margin: float, max_turn: float,
                 config: ProcedureConfig, planar: bool, obstacles: Callable[[], tuple],
                 rng: np.random.Generator) -> None:
        """
        Create the solver for a scene's limits.

        :param workspace: the scene's workspace (a core.scene.Workspace)
        :param safety_margin: the scene's clearance from every obstacle surface [m]
        :param max_turn: the largest turn of one arc [rad]
        :param config: the procedure's parameters (`goal_radius`, `collision_step`,
            `plan_clearance`, `approach_length` are read)
        :param planar: 2D scene (plane x = 0, phi in {0, pi})
        :param obstacles: returns the obstacles predicted at the next interval's start
        :param rng: random generator of the ST-IRRT forests
        """
        self._workspace = workspace
        self._margin = float(safety_margin)
        self._max_turn = max_turn
        self._cfg = config
        self._planar = planar
        self._obstacles = obstacles
        self._rng = rng
        self._checkers: tuple[ArcChecker, ArcChecker] | None = None

    def new_interval(self) -> None:
        """Forget the checkers: the next interval's obstacles are predicted anew."""
        self._checkers = None

    def checker(self, strict: bool = True) -> ArcChecker:
        """
        Return the arc checker with the obstacles predicted at the next interval's start.

        New paths keep `plan_clearance` more than the scene's safety margin from them; a
        path already followed (and a final approach) only the margin, so that a plan hugging
        an obstacle is not dropped for the noise of the next estimate.
        """
        if self._checkers is None:
            obstacles = ObstacleSet(self._obstacles())
            margin = self._margin
            self._checkers = tuple(
                ArcChecker(obstacles, self._workspace, m, self._cfg.collision_step)
                for m in (margin + self._cfg.plan_clearance, margin))
        return self._checkers[0 if strict else 1]

    def problem(self, start: np.ndarray, goal: np.ndarray, kappa: float,
                free: bool = False) -> Problem:
        """Return the ST-IRRT problem from a pose (or, `free`, its position) to a point."""
        return Problem(start, goal, self._cfg.goal_radius, kappa, self.checker(),
                       free_orientation=free, planar=self._planar, max_turn=self._max_turn)

    def rrt(self, problem: Problem, config: RRTConfig, budget: float) -> RRTResult:
        """Grow the ST-IRRT forest of a problem within `budget` [s]."""
        return st_rrt(problem, replace(config, time_budget_s=budget), self._rng)

    def chain_valid(self, start: np.ndarray, arcs: list, kappa: float,
                    strict: bool = True) -> bool:
        """Whether a chain of arcs from `start` is reachable at `kappa` and collision-free."""
        poses = [start]
        for length, curvature, phi in arcs[:-1]:
            poses.append(poses[-1] @ arc_transform(length, curvature, phi))
        a = np.array(arcs, dtype=float).reshape(-1, 3)
        if np.any(a[:, 1] > kappa * (1.0 + 1e-9)) or np.any(a[:, 0] < 0.0):
            return False
        moving = a[:, 0] > 0.0
        if not moving.any():
            return bool(self.checker(strict).points_valid(start[None, :3, 3])[0])
        return bool(self.checker(strict).arcs_valid(
            np.array(poses)[moving], a[moving, 0], a[moving, 1], a[moving, 2]).all())

    def single(self, start: np.ndarray, goal: np.ndarray, kappa: float,
               strict: bool = True) -> list | None:
        """Return the single arc from a pose to a point, if reachable and collision-free."""
        arc = arc_to_point(start, goal, self._planar)
        if not (bool(reachable(arc, kappa, self._max_turn)) and float(arc.length) > 0.0):
            return None
        arcs = [(float(arc.length), float(arc.curvature), float(arc.phi))]
        return arcs if self.chain_valid(start, arcs, kappa, strict) else None

    def turn_then_straight(self, start: np.ndarray, goal: np.ndarray,
                           kappa: float) -> list | None:
        """Return the turn-then-straight path from a pose to a point, if collision-free."""
        arcs = turn_then_straight(start, goal, kappa, self._max_turn, self._planar)
        return arcs if arcs is not None and self.chain_valid(start, arcs, kappa) else None

    def repaired(self, start: np.ndarray, arcs: list | None, trunk: bool, goal: np.ndarray,
                 kappa: float) -> list | None:
        """
        Return a previous plan's arcs from `start` (X_nest), its last arc re-solved to the goal.

        :param arcs: the previous plan's remaining arcs (None: no plan)
        :param trunk: whether the plan is a trunk's
        """
        if not arcs:
            return None
        pose = start
        for length, curvature, phi in arcs[:-1]:
            pose = pose @ arc_transform(length, curvature, phi)
        # A trunk keeps its shape (its retraction states were chosen for the branches) until
        # the approach, which turns first and then goes straight.
        shape = trunk and plan_length(arcs) > self._cfg.approach_length
        last = (self.single(pose, goal, kappa) if shape else None) or \
            self.turn_then_straight(pose, goal, kappa) or self.single(pose, goal, kappa)
        if last is None:
            return None
        chain = list(arcs[:-1]) + last
        return chain if self.chain_valid(start, chain, kappa) else None

    def closest_arc(self, start: np.ndarray, goal: np.ndarray, kappa: float,
                    max_length: float) -> tuple[list | None, float]:
        """
        Return the collision-free arc of at most `max_length` ending nearest the goal.

        The best effort when no arc reaches the goal: bend toward it, kappa <= `kappa`.

        :returns: the arc (None when every candidate collides) and its end's distance to
            the goal [m]
        """
        local = start[:3, :3].T @ (goal - start[:3, 3])
        phi = math.atan2(local[0], -local[1])
        if self._planar:
            phi = math.pi if local[1] > 0.0 else 0.0
        rho = math.hypot(local[0], local[1])
        aim = np.array([0.0, -rho, local[2]])
        # A coarse grid of (curvature, length), then a fine one around its best point.
        kappas, lengths = np.linspace(0.0, kappa, 33), np.linspace(0.0, max_length, 65)
        points = arc_local_position(lengths[None, :], kappas[:, None])        # (K, S, 3)
        k, s = np.unravel_index(int(np.argmin(np.linalg.norm(points - aim, axis=-1))),
                                points.shape[:2])
        kappas = np.clip(kappas[k] + (kappas[1] - kappas[0]) * np.linspace(-1.0, 1.0, 17),
                         0.0, kappa)
        lengths = np.clip(lengths[s] + (lengths[1] - lengths[0]) * np.linspace(-1.0, 1.0, 33),
                          lengths[1], max_length)   # a step moves: zero length is no step
        points = arc_local_position(lengths[None, :], kappas[:, None])
        dist = np.linalg.norm(points - aim, axis=-1).ravel()
        order = np.argsort(dist, kind='stable')[:16]
        k, s = np.unravel_index(order, (kappas.size, lengths.size))
        ok = self.checker(strict=False).arcs_valid(
            np.broadcast_to(start, (order.size, 4, 4)), lengths[s], kappas[k],
            np.full(order.size, phi))
        if not ok.any():
            return None, math.inf
        i = int(np.argmax(ok))
        return [(float(lengths[s[i]]), float(kappas[k[i]]), phi)], float(dist[order[i]])
