"""
The duty-cycle relation as the controller knows it: kappa(alpha) = kappa_max (1 - alpha)^p.

The thesis models duty-cycled insertion as kappa = kappa0 (1 - alpha) (section 3.4, eq. 4.3)
and names its failure as future work (6.2: "not always linear ... h = alpha(k)"). Real
needles bend less than linearly at middling duty cycles, so the controller carries a power
p, 1 (the thesis) until the data say otherwise, and learns it online:

    log kappa_eff = log kappa_max + p log(1 - alpha)

is linear in (log kappa_max, p). Every accepted curvature fit gives one sample
(log(1 - alpha), log kappa_eff) with the duty cycle the window ran at; a weighted least
squares with a Gaussian prior on p (mean 1, std `prior_std`) gives p. Windows spanning
several duty cycles count at their bend-weighted mean of log(1 - alpha). With all samples at
one duty cycle the prior keeps p at 1, and kappa_max absorbs the difference: the plan's
curvature at that duty cycle is still right.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
import math

import numpy as np


@dataclass(frozen=True)
class DutyCycleModel:
    """
    kappa(alpha) = kappa_max (1 - alpha)^power, and its inverse.

    :ivar power: the exponent p (1: the thesis' linear model, eq. 3.16)
    """

    power: float = 1.0

    def bend(self, alpha: np.ndarray | float) -> np.ndarray:
        """Return the fraction (1 - alpha)^p of kappa_max a duty cycle alpha yields."""
        a = np.clip(np.asarray(alpha, dtype=float), 0.0, 1.0)
        return (1.0 - a) ** self.power

    def alpha_for(self, curvature: np.ndarray | float, kappa_max: float) -> np.ndarray:
        """Return the duty cycle that bends at `curvature` [1/m], clipped to [0, 1]."""
        ratio = np.clip(np.asarray(curvature, dtype=float) / kappa_max, 0.0, 1.0)
        return 1.0 - ratio ** (1.0 / self.power)

    def still_curvature(self, alpha: float, kappa_max: float) -> float:
        """
        Return the curvature of the still phases of an interval at duty cycle alpha [1/m].

        Spinning phases go straight, so the still fraction (1 - alpha) of the length bends at
        kappa_max (1 - alpha)^(p - 1) for the interval to bend kappa_max (1 - alpha)^p.
        """
        a = min(max(float(alpha), 0.0), 1.0)
        if a >= 1.0:
            return 0.0
        return float(kappa_max * (1.0 - a) ** (self.power - 1.0))


class DutyCycleLearner:
    """
    Learn the power p of the duty-cycle relation from curvature fits (module docstring).

    :param prior_std: std of the prior on p around 1
    :param bounds: p is kept within these
    :param memory: samples kept
    :param min_spread: std of log(1 - alpha) over the samples below which p stays at its
        prior (nothing to tell the power from)
    """

    def __init__(self, prior_std: float = 0.25, bounds: tuple[float, float] = (0.5, 3.0),
                 memory: int = 60, min_spread: float = 0.1) -> None:
        """Start at the thesis' linear model, p = 1."""
        self._prior_var = float(prior_std) ** 2
        self._bounds = bounds
        self._min_spread = float(min_spread)
        self._x: deque[float] = deque(maxlen=memory)
        self._y: deque[float] = deque(maxlen=memory)
        self._w: deque[float] = deque(maxlen=memory)
        self.model = DutyCycleModel(1.0)
        self.power_std = float(prior_std)

    @property
    def count(self) -> int:
        """Number of samples kept."""
        return len(self._x)

    def add(self, alphas: np.ndarray, weights: np.ndarray, kappa_max: float,
            variance: float) -> DutyCycleModel:
        """
        Take one curvature fit and refit p.

        :param alphas: the duty cycles of the fitted window's intervals
        :param weights: their weights (e.g. the length each bent)
        :param kappa_max: the fit's kappa_max under the current model [1/m]
        :param variance: its variance [1/m^2]
        :returns: the updated model
        """
        alphas = np.clip(np.asarray(alphas, dtype=float), 0.0, 1.0 - 1e-6)
        weights = np.asarray(weights, dtype=float)
        if not (kappa_max > 0.0 and math.isfinite(kappa_max) and math.isfinite(variance)
                and weights.sum() > 0.0):
            return self.model
        x = float(np.average(np.log1p(-alphas), weights=weights))
        # The fit's kappa_max times the current bend at x is the curvature the window saw.
        self._x.append(x)
        self._y.append(math.log(kappa_max) + self.model.power * x)
        self._w.append(kappa_max ** 2 / max(variance, 1e-12 * kappa_max ** 2))
        self._refit()
        return self.model

    def _refit(self) -> None:
        x, y, w = np.array(self._x), np.array(self._y), np.array(self._w)
        if x.size < 3:
            return
        w = w / w.max()
        spread = math.sqrt(float(np.average((x - np.average(x, weights=w)) ** 2, weights=w)))
        if spread < self._min_spread:
            return
        # Weighted least squares for (c, p) with the prior p ~ N(1, prior_std^2); the
        # weights are relative, so the residual scale comes from the data.
        design = np.column_stack([np.ones_like(x), x])
        normal = design.T @ (design * w[:, None])
        rhs = design.T @ (w * y)
        coef = np.linalg.solve(normal + np.diag([1e-9, 0.0]), rhs)
        residual = y - design @ coef
        scale = max(float(np.sum(w * residual ** 2) / max(x.size - 2, 1)), 1e-6)
        precision = normal / scale + np.diag([0.0, 1.0 / self._prior_var])
        coef = np.linalg.solve(precision, rhs / scale + np.array([0.0, 1.0 / self._prior_var]))
        lo, hi = self._bounds
        self.model = DutyCycleModel(float(np.clip(coef[1], lo, hi)))
        self.power_std = math.sqrt(float(np.linalg.inv(precision)[1, 1]))
