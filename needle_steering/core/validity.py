"""
Validity of arcs: inside the workspace and clear of margin-inflated obstacles.

The thesis checks 50 equally spaced points per arc (section 4.2.2). Here the check is sound
rather than sampled:
- Workspace: the extremes of each coordinate along an arc are found in closed form (a
  coordinate is a sinusoid of the turn angle), so containment is exact.
- Obstacles: every point of an arc lies within c/2 (arc length, hence Euclidean) of one of
  its points spaced c apart. A coarse pass (c = `coarse`) accepts an arc whose points all have
  clearance >= margin + c/2; around the few coarse points closer than that, a fine pass
  (c = `step`) over the half-spacing either side requires max(margin, step/2) at the
  checked points. Either way the whole arc stays at least margin (or, with margin 0,
  outside) from every obstacle.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .kinematics import arc_local_position, rot_z


@dataclass(frozen=True)
class ArcChecker:
    """
    Vectorized collision-free test of many arcs at once.

    :param obstacles: an `ObstacleSet` (obstacle positions at the planning time)
    :param workspace: a `Workspace`
    :param margin: clearance required from every obstacle surface [m] (the safety margin)
    :param step: spacing of checked points in the fine pass [m]
    :param coarse: spacing of checked points in the coarse pass [m]
    """

    obstacles: object
    workspace: object
    margin: float = 0.0
    step: float = 5e-4
    coarse: float = 4e-3

    @property
    def clearance(self) -> float:
        """Clearance the checked points of the fine pass need [m]."""
        return max(self.margin, 0.5 * self.step)

    def points_valid(self, points: np.ndarray) -> np.ndarray:
        """Return whether points (..., 3) are inside the workspace and clear, shape (...)."""
        ok = self.workspace.contains(points)
        if len(self.obstacles):
            ok &= self.obstacles.distance(points) >= self.clearance
        return ok

    def arcs_valid(self, start: np.ndarray, length: np.ndarray, curvature: np.ndarray,
                   phi: np.ndarray) -> np.ndarray:
        """
        Return whether each arc is valid, shape (K,).

        :param start: start poses (K, 4, 4)
        :param length: (K,) [m]; curvature (K,) [1/m]; phi (K,) [rad]
        """
        length = np.asarray(length, dtype=float).reshape(-1)
        if length.size == 0:
            return np.zeros(0, dtype=bool)
        start = np.asarray(start, dtype=float).reshape(-1, 4, 4)
        curvature = np.broadcast_to(np.asarray(curvature, dtype=float), length.shape)
        turned = start[:, :3, :3] @ rot_z(np.broadcast_to(np.asarray(phi, dtype=float),
                                                          length.shape))
        ok = self._inside_workspace(start[:, :3, 3], turned, length, curvature)
        if not len(self.obstacles) or not ok.any():
            return ok
        idx = np.flatnonzero(ok)
        dist, first = self._distances(start[idx, :3, 3], turned[idx], length[idx],
                                      curvature[idx], self.coarse)
        near = ~self._all_at_least((dist, first), self.margin + 0.5 * self.coarse)
        if not near.any():
            return ok
        # A checked point closer than the clearance fails its arc outright; around the other
        # close coarse points (within half the coarse spacing) the fine pass checks.
        ok[idx[~self._all_at_least((dist, first), self.clearance)]] = False
        n = np.diff(np.append(first, dist.size))
        owner = np.repeat(np.arange(idx.size), n)
        k = np.arange(dist.size) - first[owner]
        close = np.flatnonzero((dist < self.margin + 0.5 * self.coarse) & ok[idx[owner]])
        if close.size:
            arc = owner[close]
            spacing = length[idx[arc]] / (n[arc] - 1)
            s_mid = k[close] * spacing
            lo = np.maximum(s_mid - 0.5 * spacing, 0.0)
            hi = np.minimum(s_mid + 0.5 * spacing, length[idx[arc]])
            fine = self._interval_distances(start[idx[arc], :3, 3], turned[idx[arc]], lo, hi,
                                            curvature[idx[arc]], self.step)
            bad = np.unique(arc[~self._all_at_least(fine, self.clearance)])
            ok[idx[bad]] = False
        return ok

    def _interval_distances(self, position: np.ndarray, turned: np.ndarray, lo: np.ndarray,
                            hi: np.ndarray, curvature: np.ndarray,
                            spacing: float) -> tuple[np.ndarray, np.ndarray]:
        """Obstacle distances at points `spacing` apart over [lo, hi] of each arc (ends too)."""
        n = np.ceil((hi - lo) / spacing).astype(np.int64) + 1
        owner = np.repeat(np.arange(lo.size), n)
        first = np.cumsum(n) - n
        k = np.arange(owner.size) - first[owner]
        s = lo[owner] + (hi - lo)[owner] * (k / np.maximum(n[owner] - 1, 1))
        local = arc_local_position(s, curvature[owner])
        points = position[owner] + np.einsum('tij,tj->ti', turned[owner], local)
        return self.obstacles.distance(points), first

    def _inside_workspace(self, position: np.ndarray, turned: np.ndarray, length: np.ndarray,
                          curvature: np.ndarray) -> np.ndarray:
        """Exact containment: each coordinate is P + (-A (1 - cos t) + B sin t) / kappa."""
        a, b = turned[:, :, 1], turned[:, :, 2]   # (K, 3): world components of tip y and z
        # Interior extremes where -A sin t + B cos t = 0, i.e. t = atan2(B, A) (+ pi).
        t1 = np.mod(np.arctan2(b, a), 2.0 * np.pi)
        t2 = np.mod(t1 + np.pi, 2.0 * np.pi)
        with np.errstate(divide='ignore', invalid='ignore'):
            s1 = np.where(curvature[:, None] > 1e-12, t1 / curvature[:, None], np.inf)
            s2 = np.where(curvature[:, None] > 1e-12, t2 / curvature[:, None], np.inf)
        s = np.stack([np.zeros_like(s1), np.broadcast_to(length[:, None], s1.shape),
                      np.minimum(s1, length[:, None]), np.minimum(s2, length[:, None])], -1)
        local = arc_local_position(s, curvature[:, None, None])   # (K, 3, 4, 3)
        coord = position[:, :, None] + a[:, :, None] * local[..., 1] + \
            b[:, :, None] * local[..., 2]                         # (K, 3 axes, 4 candidates)
        lo, hi = np.asarray(self.workspace.min), np.asarray(self.workspace.max)
        tol = 1e-9
        return np.all((coord.min(-1) >= lo - tol) & (coord.max(-1) <= hi + tol), axis=1)

    def _distances(self, position: np.ndarray, turned: np.ndarray, length: np.ndarray,
                   curvature: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
        """Obstacle distances at points `spacing` apart along each arc (both ends included)."""
        n = np.ceil(length / spacing).astype(np.int64) + 1
        owner = np.repeat(np.arange(length.size), n)
        first = np.cumsum(n) - n
        k = np.arange(owner.size) - first[owner]
        s = length[owner] * (k / (n[owner] - 1))
        local = arc_local_position(s, curvature[owner])
        points = position[owner] + np.einsum('tij,tj->ti', turned[owner], local)
        return self.obstacles.distance(points), first

    @staticmethod
    def _all_at_least(dist_first: tuple[np.ndarray, np.ndarray], bound: float) -> np.ndarray:
        dist, first = dist_first
        return np.logical_and.reduceat(dist >= bound, first)
