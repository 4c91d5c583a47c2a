"""
The steering law: how far the controller trusts kappa_max, and the shortest path to a point.

kappa_max estimates lag the tissue by several intervals and miss by 15 % at depth
band changes (biopsy-3d-7-moving), and an under-steered turn cannot always be made up while
an over-steered one can. So duty cycles come from kappa_low, a low quantile of the recent
estimates (the softer band just left); plans use kappa_plan = kappa_low (1 - r), the reserve
r twice the relative spread of the recent estimates within `reserve_bounds` (3 % in the
homogeneous scene, up to 20 % in the banded one), and new branches count on 10 % less per
earlier miss of their target; corrections may use up to `kappa_reserve` of the estimate,
and the final interval's duty cycle comes from the estimate itself (nothing corrects it).

`turn_then_straight` is the path each insertion interval replans (5.3): the shortest one to a
point, its turning first, so that the approach is straight and every bending direction is
left for corrections.
"""

from __future__ import annotations

import math

import numpy as np

from .duty_cycle import DutyCycleModel

_EPS_D = 1e-7   # [m] lengths below this are no motion
_REACH_MISSES = 3   # misses after which a branch keeps no more curvature back


class CurvatureBudget:
    """
    The curvatures the procedure counts on, from the history of kappa_max estimates.

    :param memory_s: estimates of this last time span [s] are kept
    :param quantile: kappa_low is the lower of the estimate and this quantile of the kept ones
    :param reserve_bounds: bounds of the fraction of kappa_low plans keep in reserve
    :param reserve_gain: the reserve is this many relative standard deviations of the kept
        estimates
    :param kappa_reserve: corrections and final approaches may use up to this fraction of
        the estimate
    """

    def __init__(self, kappa0: float, memory_s: float, quantile: float,
                 reserve_bounds: tuple[float, float], reserve_gain: float,
                 kappa_reserve: float) -> None:
        """Start from the nominal kappa0 [1/m] with no history."""
        self.kappa = float(kappa0)
        self._memory = float(memory_s)
        self._quantile = float(quantile)
        self._bounds = reserve_bounds
        self._gain = float(reserve_gain)
        self._kappa_reserve = float(kappa_reserve)
        self._history: list[float] = []
        self._stamps: list[float] = []
        self.duty = DutyCycleModel()

    def observe(self, now: float, kappa_max: float | None,
                duty: DutyCycleModel | None = None) -> None:
        """
        Take the estimator's kappa_max [1/m] at `now` [s] (ignored when not positive).

        :param duty: the duty-cycle relation the estimator has learnt (None: keep the last)
        """
        if duty is not None and math.isfinite(duty.power) and duty.power > 0.0:
            self.duty = duty
        if kappa_max is not None and math.isfinite(kappa_max) and kappa_max > 0.0:
            self.kappa = float(kappa_max)
        self._history.append(self.kappa)
        self._stamps.append(now)
        while self._stamps[0] < now - self._memory:
            self._stamps.pop(0)
            self._history.pop(0)

    def low(self) -> float:
        """
        Return the curvature the tissue can be counted on for: duty cycles come from it.

        A low quantile of the recent kappa_max estimates: the tissue ahead may be the softer
        band just left, and an under-steered turn cannot always be made up while an
        over-steered one can (the plan straightens it out).
        """
        recent = np.quantile(self._history, self._quantile) if self._history else self.kappa
        return min(self.kappa, float(recent))

    def reserve(self) -> float:
        """
        Return the fraction of the curvature plans keep back for corrections.

        It grows with the spread of the recent estimates (twice their relative standard
        deviation, within `reserve_bounds`): a homogeneous tissue whose estimates agree keeps
        little back for reaching targets, a banded one more, so that a branch begun at the
        edge of what it can reach can still be steered when the tissue turns out softer.
        """
        history = np.array(self._history or [self.kappa])
        spread = float(np.std(history) / max(np.mean(history), 1e-12))
        lo, hi = self._bounds
        return min(max(self._gain * spread, lo), hi)

    def plan(self) -> float:
        """Return the curvature new plans use [1/m]: kappa_low less the reserve."""
        return self.low() * (1.0 - self.reserve())

    def reach(self, attempts: int = 0) -> float:
        """
        Return the curvature a new branch may count on: each earlier miss keeps 10 % more.

        Up to three misses: a target missed for its motion's prediction, not for the
        curvature, would otherwise be left to trunks from the entry (after ten misses a
        branch could count on 35 % of the plan's curvature).
        """
        return self.plan() * 0.9 ** min(attempts, _REACH_MISSES)

    def high(self) -> float:
        """Return the curvature corrections may use: kappa_low, up to the estimate's reserve."""
        return max(self.low(), self._kappa_reserve * self.kappa)

    def optimistic(self) -> float:
        """
        Return the most the tissue may bend at, as far as the estimates tell [1/m].

        The estimate plus the reserve (their relative spread, twice): a branch is given up
        only when even this cannot reach its target.
        """
        return self.kappa * (1.0 + self.reserve())

    def alpha_for(self, curvature: float, kappa_max: float | None = None) -> float:
        """Return the duty cycle that bends at `curvature` [1/m] (default: at the estimate)."""
        return float(self.duty.alpha_for(curvature, self.kappa if kappa_max is None
                                         else kappa_max))

    def still(self, alpha: float) -> float:
        """Return the still phases' curvature at duty cycle alpha, at the estimate [1/m]."""
        return self.duty.still_curvature(alpha, self.kappa)

    def final(self) -> float:
        """Return the curvature a final approach may use (nothing corrects it afterwards)."""
        return self._kappa_reserve * self.kappa


def turn_then_straight(start: np.ndarray, goal: np.ndarray, kappa: float,
                       max_turn: float = 0.5 * np.pi, planar: bool = False) -> list | None:
    """
    Return the shortest path from a tip pose to a point: an arc of curvature kappa, then straight.

    It reaches exactly the points a single arc of curvature <= kappa reaches (those outside
    the turning circle, eq. 5.1) and is the shortest way there. In the bending plane (lateral
    a toward the point, forward b) the circle's centre is (R, 0), R = 1 / kappa; after
    turning by psi the tangent (sin psi, cos psi) points at the goal when
    (a - R) cos psi - b sin psi + R = 0.

    :param start: tip pose (4, 4)
    :param goal: point (3,) [m]
    :param kappa: curvature of the turn [1/m], > 0
    :param max_turn: largest turn [rad]
    :param planar: 2D scene (plane x = 0, phi in {0, pi})
    :returns: [(length [m], curvature [1/m], phi [rad]), ...] (the turn, then the straight
        part, either omitted when empty), or None when the goal is inside the turning circle,
        needs more than `max_turn` or is the start itself
    """
    local = start[:3, :3].T @ (np.asarray(goal, dtype=float) - start[:3, 3])
    if planar:
        a, phi = abs(local[1]), (math.pi if local[1] > 0.0 else 0.0)
    else:
        a, phi = math.hypot(local[0], local[1]), math.atan2(local[0], -local[1])
    b = float(local[2])
    radius = 1.0 / kappa
    if (a - radius) ** 2 + b * b < radius * radius:
        return None
    p, q = a - radius, -b
    base = math.atan2(q, p)
    spread = math.acos(max(-1.0, min(1.0, -radius / math.hypot(p, q))))
    best = None
    for psi in ((base + spread) % (2.0 * math.pi), (base - spread) % (2.0 * math.pi)):
        if psi > 2.0 * math.pi - 1e-9:
            psi = 0.0
        straight = ((a - radius * (1.0 - math.cos(psi))) * math.sin(psi)
                    + (b - radius * math.sin(psi)) * math.cos(psi))
        if straight >= -1e-9 and (best is None or psi < best[0]):
            best = (psi, max(straight, 0.0))
    if best is None or best[0] > max_turn + 1e-9:
        return None
    psi, straight = best
    arcs = [(radius * psi, kappa, phi)] if psi * radius > _EPS_D else []
    if straight > _EPS_D:
        arcs.append((straight, 0.0, 0.0 if arcs else phi))
    return arcs or None
