"""
Validity of arcs: inside the workspace and clear of margin-inflated obstacles.

The thesis checks 50 equally spaced points per arc (section 4.2.2). Here the points are spaced
by at most `step` instead, which makes the check sound rather than sampled: every point of the
arc lies within step/2 of a checked point, so requiring a clearance of max(margin, step/2) at
the checked points keeps the whole arc outside the true obstacles, and the arc can leave the
workspace between two points by at most its sagitta kappa step^2 / 8 (0.6 um at 0.5 mm, 20 1/m).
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
    :param step: largest spacing of checked points along an arc [m]
    """

    obstacles: object
    workspace: object
    margin: float = 0.0
    step: float = 5e-4

    @property
    def clearance(self) -> float:
        """Clearance the checked points need so that the whole arc is clear [m]."""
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

        Points are laid per arc (about length/step each, not the longest arc's count for all),
        flattened into one array so that the test is a single pass of numpy calls.

        :param start: start poses (K, 4, 4)
        :param length: (K,) [m]; curvature (K,) [1/m]; phi (K,) [rad]
        """
        length = np.asarray(length, dtype=float).reshape(-1)
        if length.size == 0:
            return np.zeros(0, dtype=bool)
        start = np.asarray(start, dtype=float).reshape(-1, 4, 4)
        curvature = np.broadcast_to(np.asarray(curvature, dtype=float), length.shape)
        phi = np.broadcast_to(np.asarray(phi, dtype=float), length.shape)
        # The start point of each arc was checked as the end of its parent (or is the entry,
        # which lies on the workspace boundary), so points k = 1..n of each arc are tested.
        n = np.maximum(1, np.ceil(length / self.step).astype(np.int64))
        owner = np.repeat(np.arange(length.size), n)
        first = np.cumsum(n) - n
        k = np.arange(owner.size) - first[owner] + 1
        s = length[owner] * (k / n[owner])
        local = arc_local_position(s, curvature[owner])
        turned = start[:, :3, :3] @ rot_z(phi)
        points = start[owner, :3, 3] + np.einsum('tij,tj->ti', turned[owner], local)
        return np.logical_and.reduceat(self.points_valid(points), first)
