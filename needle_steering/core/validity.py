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

from .kinematics import arc_points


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

        :param start: start poses (K, 4, 4)
        :param length: (K,) [m]; curvature (K,) [1/m]; phi (K,) [rad]
        """
        length = np.asarray(length, dtype=float)
        if length.size == 0:
            return np.zeros(0, dtype=bool)
        n = max(2, int(np.ceil(float(np.max(length)) / self.step)) + 1)
        points = arc_points(start, length, curvature, phi, n)
        # The start point of each arc was checked as the end of its parent (or is the entry,
        # which lies on the workspace boundary), so it is skipped.
        return np.all(self.points_valid(points[:, 1:]), axis=-1)
