"""
The tree of a multi-target plan as a search object: cheapest attachment and rewiring.

MT-RRT (thesis 4.3, 5.4) grows a trunk to the farthest target and branches single arcs off
its retraction states, deepest state first. Its plan is a Steiner-like tree whose cost is the
total insertion length, and the order the thesis takes the branches in leaves length on the
table. Here the tree is kept as edges, single arcs that may leave their parent anywhere, each
with retraction states equally spaced along it (the thesis' spacing, 4.3.1), and:

- `grow` attaches the remaining targets cheapest first (Prim's rule on the arc-length
  metric): the single arc from any retraction state of the whole tree (trunks, branches and
  their second levels), or a straight new insertion from an entry point when the entry
  orientation is free;
- `improve` is a local search: it cuts one edge with everything hanging off it and grows
  the cut targets back; the cut is kept when the whole tree gets shorter. Cutting a leaf
  rewires it to the best state the rest of the tree now offers (RRT*-style rewiring);
  cutting part of a trunk shortcuts the trunk's arc chain and re-hangs its branches.

Every change is an append; `mark` and `undo` take a trial back. `write` turns the tree into
a plan (core.plan.PlanBuilder): each edge is split where its children leave (plan.md lets a
branch leave only at a segment end), and the procedure drives every edge's deepest child
first, as the thesis retracts from the target back toward the entry.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .kinematics import arc_transform


@dataclass(frozen=True)
class Edge:
    """One single arc of the tree: from `start` (before the bevel turn) by (l, kappa, phi)."""

    parent: int | None    # edge it leaves from; None: a root (a new insertion from an entry)
    at: float             # arc length along the parent where it leaves [m]
    start: np.ndarray     # (4, 4)
    length: float         # [m]
    curvature: float      # [1/m]
    phi: float            # [rad]
    target: int | None    # index of the target reached at its end, or None


@dataclass(frozen=True)
class RootOptions:
    """
    The best single-arc new insertion from the entry points to each target.

    With a free entry orientation it is the straight line from the best entry point; with
    `entry.direction` the single arc from the entry frame.

    :param pose: (G, 4, 4) entry frame of the insertion to each target
    :param cost: (G,) its length [m], inf where none is collision-free
    :param curvature: (G,) [1/m]; phi: (G,) [rad]
    """

    pose: np.ndarray
    cost: np.ndarray
    curvature: np.ndarray
    phi: np.ndarray


def arc_poses(start: np.ndarray, s: np.ndarray, curvature: float, phi: float) -> np.ndarray:
    """Return the poses (n, 4, 4) at arc lengths `s` along one arc."""
    g = arc_transform(np.asarray(s, dtype=float), curvature, phi)
    return np.asarray(start, dtype=float) @ g


class SearchTree:
    """
    A plan tree under construction, with the single arcs from every state to every target.

    :param reach: reach(states (S, 4, 4), columns (C,)) -> (ArcToPoint (S, C), ok (S, C)):
        the collision-free single arcs to those targets (MT-RRT's collision_free_reachable);
        called lazily, for the states and targets a choice needs
    :param n_targets: G
    :param spacing: retraction states along an edge are at most this far apart [m]
    :param roots: single-arc new insertions from the entry, or None
    """

    def __init__(self, reach, n_targets: int, spacing: float,
                 roots: RootOptions | None = None) -> None:
        self.reach = reach
        self.n_targets = n_targets
        self.spacing = spacing
        self.roots = roots
        self.edges: list[Edge] = []
        self.alive: list[bool] = []
        self.children: list[list[int]] = []
        self.of_target = np.full(n_targets, -1, dtype=np.int64)   # edge reaching each target
        cap = 256
        self._n = 0
        self.pose = np.zeros((cap, 4, 4))
        self.state_edge = np.zeros(cap, dtype=np.int64)
        self.state_at = np.zeros(cap)
        self.state_alive = np.zeros(cap, dtype=bool)
        self.cost = np.full((cap, n_targets), np.inf)    # arc length, inf where not ok
        self.curv = np.zeros((cap, n_targets))            # its curvature [1/m]
        self.bevel = np.zeros((cap, n_targets))           # and phi [rad]
        self.known = np.zeros((cap, n_targets), dtype=bool)
        self.reach_calls = 0
        self.length = 0.0

    # --- growing and taking back ---------------------------------------------------------

    def mark(self) -> tuple:
        """Return a mark that `undo` takes the tree back to."""
        return (len(self.edges), self._n, self.length, self.of_target.copy())

    def undo(self, mark: tuple) -> None:
        """Take back every edge added since `mark`, and the length and targets then."""
        edges, n, length, of_target = mark
        for e in range(len(self.edges) - 1, edges - 1, -1):
            parent = self.edges[e].parent
            if parent is not None and parent < edges:
                self.children[parent].remove(e)
        del self.edges[edges:], self.alive[edges:], self.children[edges:]
        self._n = n
        self.length = length
        self.of_target[:] = of_target

    def _grow_states(self, extra: int) -> None:
        cap = len(self.state_edge)
        if self._n + extra <= cap:
            return
        new = max(2 * cap, self._n + extra)
        for name in ('pose', 'state_edge', 'state_at', 'state_alive', 'cost', 'curv', 'bevel',
                     'known'):
            old = getattr(self, name)
            grown = np.zeros((new,) + old.shape[1:], dtype=old.dtype)
            if name == 'cost':
                grown[:] = np.inf
            grown[:cap] = old
            setattr(self, name, grown)

    def add_edge(self, parent: int | None, at: float, start: np.ndarray, length: float,
                 curvature: float, phi: float, target: int | None) -> int:
        """Add one arc and its retraction states; return its index."""
        e = len(self.edges)
        self.edges.append(Edge(parent, float(at), np.asarray(start, dtype=float), float(length),
                               float(curvature), float(phi), target))
        self.alive.append(True)
        self.children.append([])
        if parent is not None:
            self.children[parent].append(e)
        if target is not None:
            self.of_target[target] = e
        self.length += float(length)
        pieces = max(1, int(np.ceil(length / self.spacing - 1e-9)))
        s = length * np.arange(1, pieces + 1) / pieces
        s[-1] = length
        if parent is None:
            s = np.concatenate([[0.0], s])    # the entry pose itself: a new insertion
        poses = arc_poses(start, s, curvature, phi)
        self._grow_states(len(s))
        rows = slice(self._n, self._n + len(s))
        self.pose[rows] = poses
        self.state_edge[rows] = e
        self.state_at[rows] = s
        self.state_alive[rows] = True
        self.known[rows] = False
        self._n += len(s)
        return e

    def ensure(self, rows: np.ndarray, cols: np.ndarray) -> None:
        """Compute the single arcs from states `rows` to targets `cols` not known yet."""
        if not rows.size or not cols.size:
            return
        missing = rows[~self.known[np.ix_(rows, cols)].all(axis=1)]
        if not missing.size:
            return
        self.reach_calls += 1
        arcs, ok = self.reach(self.pose[missing], cols)
        grid = np.ix_(missing, cols)
        self.cost[grid] = np.where(ok, arcs.length, np.inf)
        self.curv[grid] = arcs.curvature
        self.bevel[grid] = arcs.phi
        self.known[grid] = True

    def add_path(self, arcs, target: int) -> int:
        """Add a chain of arcs from an entry (rrt.PathArc), reaching `target` at its end."""
        parent, at = None, 0.0
        for k, a in enumerate(arcs):
            last = k == len(arcs) - 1
            parent = self.add_edge(parent, at, a.start, a.length, a.curvature, a.phi,
                                   target if last else None)
            at = a.length
        return parent

    def subtree(self, e: int) -> list[int]:
        """Return edge e and every edge that hangs off it."""
        out, stack = [], [e]
        while stack:
            k = stack.pop()
            out.append(k)
            stack.extend(self.children[k])
        return out

    def cut(self, e: int) -> tuple[list[int], list[int]]:
        """Cut edge e and its subtree; return the edges and the targets they reached."""
        edges = self.subtree(e)
        targets = []
        for k in edges:
            self.alive[k] = False
            self.length -= self.edges[k].length
            t = self.edges[k].target
            if t is not None:
                targets.append(t)
                self.of_target[t] = -1
        self.state_alive[:self._n][np.isin(self.state_edge[:self._n], edges)] = False
        parent = self.edges[e].parent
        if parent is not None:
            self.children[parent].remove(e)
        return edges, targets

    def revive(self, edges: list[int]) -> None:
        """Take back a `cut` (after `undo` to the mark made before it)."""
        for k in edges:
            self.alive[k] = True
        self.state_alive[:self._n][np.isin(self.state_edge[:self._n], edges)] = True
        parent = self.edges[edges[0]].parent
        if parent is not None:
            self.children[parent].append(edges[0])

    def grow(self, remaining) -> set[int]:
        """
        Attach targets, cheapest single arc first, until none can be; return those left.

        The candidates are every live retraction state of the tree and, with a free entry
        orientation, a straight new insertion from the entry.
        """
        left = set(int(j) for j in remaining)
        while left:
            cols = np.fromiter(sorted(left), dtype=np.int64)
            n = self._n
            live = np.flatnonzero(self.state_alive[:n])
            best, pick = np.inf, None
            if live.size:
                self.ensure(live, cols)
                sub = self.cost[np.ix_(live, cols)]
                flat = int(np.argmin(sub))
                r, c = divmod(flat, cols.size)
                if np.isfinite(sub[r, c]):
                    best, pick = float(sub[r, c]), ('state', int(live[r]), int(cols[c]))
            if self.roots is not None:
                rc = self.roots.cost[cols]
                c = int(np.argmin(rc))
                if rc[c] < best:
                    best, pick = float(rc[c]), ('root', None, int(cols[c]))
            if pick is None:
                break
            kind, row, j = pick
            if kind == 'root':
                self.add_edge(None, 0.0, self.roots.pose[j], best,
                              float(self.roots.curvature[j]), float(self.roots.phi[j]), j)
            else:
                e = int(self.state_edge[row])
                parent = None if self.edges[e].parent is None and self.state_at[row] == 0.0 \
                    else e
                curvature, phi = self.curv[row, j], self.bevel[row, j]
                self.add_edge(parent, float(self.state_at[row]), self.pose[row], best,
                              float(curvature), float(phi), j)
            left.discard(j)
        return left

    def improve(self, passes: int = 2, deadline=None) -> int:
        """
        Cut and regrow every target edge in turn while the tree gets shorter.

        :param passes: sweeps over the edges (a sweep with no gain ends the search)
        :param deadline: callable returning True when the time is up, or None
        :returns: the number of changes kept
        """
        kept = 0
        for _ in range(passes):
            gained = False
            for e in range(len(self.edges)):
                if deadline is not None and deadline():
                    return kept
                if e >= len(self.edges) or not self.alive[e] or self._is_sole_root(e):
                    continue
                if self.try_regrow([e]):
                    kept += 1
                    gained = True
            if not gained:
                break
        return kept

    def _is_sole_root(self, e: int) -> bool:
        """Whether e is the root of a chain no straight insertion could replace."""
        return self.edges[e].parent is None and self.roots is None

    def try_regrow(self, cut_edges: list[int]) -> bool:
        """Cut edges (disjoint subtrees) and regrow their targets; keep it if shorter."""
        before = self.length
        mark = self.mark()
        cuts, targets = [], []
        for e in cut_edges:
            if self.alive[e]:
                edges, t = self.cut(e)
                cuts.append(edges)
                targets += t
        if not cuts:
            return False
        left = self.grow(targets) if targets else set()
        if not left and self.length < before - 1e-9:
            return True
        self.undo(mark)
        for edges in reversed(cuts):
            self.revive(edges)
        return False

    # --- the plan --------------------------------------------------------------------------

    def reached(self) -> list[int]:
        """Return the targets the live tree reaches."""
        return [int(j) for j in np.flatnonzero(self.of_target >= 0)]

    def write(self, builder, names: list[str]) -> None:
        """Write the live tree into a PlanBuilder: segments and actions (plan.md)."""
        roots = [e for e, edge in enumerate(self.edges) if self.alive[e] and edge.parent is None]
        for e in roots:
            self._write_edge(builder, names, e, None)

    def _write_edge(self, builder, names: list[str], e: int, parent_sid: int | None) -> None:
        edge = self.edges[e]
        kids = sorted((k for k in self.children[e] if self.alive[k]),
                      key=lambda k: -self.edges[k].at)
        cuts = np.array(sorted({self.edges[k].at for k in kids
                                if self.edges[k].at < edge.length - 1e-9} | {edge.length}))
        start = edge.start if parent_sid is None else builder.segments[parent_sid].end
        sids, s0, phi, sid = [], 0.0, edge.phi, parent_sid
        for s in cuts:
            sid = builder.add_segment(sid, start, float(s - s0), edge.curvature, phi)
            builder.insert(sid)
            sids.append(sid)
            start, s0, phi = builder.segments[sid].end, s, 0.0
        if edge.target is not None:
            builder.reach(names[edge.target])
        for k in kids:
            piece = min(int(np.searchsorted(cuts, self.edges[k].at - 1e-9)), len(cuts) - 1)
            self._write_edge(builder, names, k, sids[piece])
