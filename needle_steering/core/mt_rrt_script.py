"""
The MT-RRT_3D script (thesis 5.4): which target next, and from which retraction state.

The real-time multi-target planner reaches the targets from two levels of retraction states.
First a trunk from the entry to the farthest target (of the forest's shortest paths, the one
that leaves the least to insert for the others: `_choose_trunk`). Then, retracting along it
state by state (`retraction_spacing` apart, equally spaced along the executed path), every
target a single collision-free arc reaches from that state (S_r1); and from each branch cut
so, the states along that branch (S_r2). What is left when the needle is out starts another
trunk. The sequential baseline (thesis Fig. 4.5) inserts and retracts once per target.

A script is a generator: it yields goals (`Goal`: insert toward a target, or retract to a
depth) and receives each insertion's outcome ('approach' once it reached its final approach).
`MTRRTScript` is mixed into core.procedure.ReplanningProcedure, which steers toward each goal
(steering law, final approach) and whose estimates the script reads: the unvisited targets and
their attempts, the targets' predicted positions, X_nest (the tip's estimated pose at the next
boundary), kappa_max and the arc checker (`arc_solving.ArcSolver`). It never changes them.
"""

from __future__ import annotations

from dataclasses import dataclass
import math

import numpy as np

from .entry_choice import nearest_entry
from .intercept import Parking
from .multi_target import retraction_states
from .rrt import single_arcs

DEPTH_EPS = 1e-7  # [m] depths closer than this are the same depth


@dataclass
class Goal:
    """What the script asked for: insert toward a target, or retract to a depth."""

    kind: str                          # 'insert' | 'retract'
    target: int = -1
    depth: float = 0.0
    from_entry: bool = False
    started: bool = False
    final_issued: bool = False
    arrival: float | None = None       # start of the final interval, once fixed [s]
    intercept: bool = False            # the final approach parks at the target's centre
    parking: Parking | None = None     # once parked, waiting for the target to pass


class MTRRTScript:
    """The scripts of ReplanningProcedure (`strategy` multi or sequential) and what they ask."""

    def _farthest(self) -> int:
        positions = self._targets.predict(self._t_next)
        return max(sorted(self._unvisited), key=lambda j: self._entry_distance(positions[j]))

    def _entry_distance(self, point: np.ndarray) -> float:
        """Return the distance of a point from its nearest entry point [m]."""
        return float(np.linalg.norm(point - nearest_entry(self._scene, point)))

    def _retraction_depths(self, deepest: float, shallowest: float,
                           inclusive: bool) -> list[float]:
        """
        Return the retraction states: depths from `deepest` up, `retraction_spacing` apart.

        Equally spaced along the executed path (5.4), so they fall between the estimated
        interval ends when the speed varies; the shaft model interpolates its frames there.
        """
        spacing = self._cfg.retraction_spacing
        count = int(math.floor((deepest - shallowest) / spacing + 1e-9))
        out = [deepest - k * spacing for k in range(count + 1)]
        out = [d for d in out if d > shallowest + DEPTH_EPS]
        if inclusive:
            out.append(shallowest)
        return out

    def _reachable_from(self, candidates: list[int] | None = None) -> list[int]:
        """
        Return the unvisited targets a single collision-free arc reaches from X_nest.

        Closest first; targets that failed `max_attempts` times are left to a trunk.
        """
        order = sorted(j for j in (self._unvisited if candidates is None
                                   else set(candidates) & self._unvisited)
                       if self._attempts[j] < self._cfg.max_attempts)
        if not order:
            return []
        now_positions = self._targets.predict(self._t_next)[order]
        lengths = np.linalg.norm(now_positions - self._log.x_nest[:3, 3], axis=1)
        for _ in range(2):
            goals = np.array([self._goal_at(j, float(length))
                              for j, length in zip(order, lengths)])
            arcs, ok = single_arcs(self._log.x_nest[None], goals, self._kappa_reach(),
                                   self._arcs.checker(), self._planar, self._scene.max_turn)
            ok &= np.array([arcs.curvature[0, c] <= self._kappa_reach(j) * (1.0 + 1e-9)
                            for c, j in enumerate(order)])
            lengths = np.where(np.isfinite(arcs.length[0]), arcs.length[0], lengths)
        ranked = sorted((float(arcs.length[0, c]), j) for c, j in enumerate(order) if ok[0, c])
        return [j for _, j in ranked]

    def _choose_trunk(self, paths: list, j: int) -> tuple:
        """
        Keep the trunk that leaves the least to insert (the preoperative MT-RRT's choice).

        Each of the shortest forest paths is scored by its length, the single arcs its
        retraction states give to the other unvisited targets (greedily, deepest state
        first, closest target first) and the entry distance of the targets left over.
        """
        paths = paths[:max(1, self._cfg.trunk_candidates)]
        others = sorted(self._unvisited - {j})
        if not others:
            return paths[0]
        now = self._targets.predict(self._t_next)
        goals = np.array([self._goal_at(k, self._entry_distance(now[k])) for k in others])
        states = [retraction_states(p, self._cfg.retraction_spacing) for p in paths]
        arcs, ok = single_arcs(np.concatenate(states), goals, self._kappa_reach(),
                               self._arcs.checker(), self._planar, self._scene.max_turn)
        lengths = np.where(ok, arcs.length, np.inf)
        offsets = np.cumsum([0] + [len(s) for s in states])
        best = None
        for c, path in enumerate(paths):
            score = sum(a.length for a in path)
            left = set(range(len(others)))
            for row in range(offsets[c], offsets[c + 1]):
                for col in np.argsort(lengths[row], kind='stable'):
                    if not np.isfinite(lengths[row, col]):
                        break
                    if col in left:
                        left.discard(col)
                        score += float(lengths[row, col])
            score += sum(self._entry_distance(goals[k]) for k in left)
            if best is None or score < best[0]:
                best = (score, path)
        return best[1]

    def _open(self) -> bool:
        """Whether targets are left: unvisited, or approached and not verified yet."""
        return bool(self._unvisited or self._reach.pending)

    def _script_multi(self):
        """MT-RRT_3D on current positions (5.4); yields goals, receives their outcomes."""
        while self._unvisited:
            yield Goal('retract', depth=0.0)
            if not self._unvisited:
                break
            outcome = yield Goal('insert', self._farthest(), from_entry=True)
            if outcome != 'approach':
                continue
            # Fully retracted, an insertion from the entry may choose its entry point (and
            # orientation) again: with candidates or a region it is a new trunk, not a branch.
            for depth in self._retraction_depths(self._approach_depth, 0.0,
                                                 inclusive=not self._entry_choice):
                if not self._open():
                    break
                yield Goal('retract', depth=depth)
                queue = self._reachable_from()
                while queue and self._unvisited:
                    q = queue.pop(0)
                    if q not in self._reachable_from([q]):
                        continue
                    outcome = yield Goal('insert', q)
                    if outcome == 'approach':
                        yield from self._second_level(depth)
                    yield Goal('retract', depth=depth)
                    queue = self._reachable_from(queue)
        yield Goal('retract', depth=0.0)
        if self._unvisited:
            yield from self._script_multi()

    def _second_level(self, root: float):
        """Retract along the branch just cut and reach what its states reach (S_r2)."""
        for depth in self._retraction_depths(self._approach_depth, root, inclusive=False):
            if not self._open():
                return
            yield Goal('retract', depth=depth)
            for q in self._reachable_from():
                if q not in self._reachable_from([q]):
                    continue
                yield Goal('insert', q)
                yield Goal('retract', depth=depth)

    def _script_sequential(self):
        """One full insertion and retraction per target, in scene order (Fig. 4.5)."""
        while self._unvisited:
            j = min(self._unvisited)
            yield Goal('retract', depth=0.0)
            yield Goal('insert', j, from_entry=True)
            yield Goal('retract', depth=0.0)
