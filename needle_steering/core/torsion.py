"""
The bevel's roll as the controller estimates it: a torsion model and an observer (thesis 6.2).

A thin needle in tissue does not turn its tip with its base: torsional friction along the
shaft makes the tip lag (Reed, Okamura and Cowan, "Modeling and control of needles with
torsional friction", more than 45 deg at 10 cm in phantoms). Imaging and electromagnetic
trackers see the tip's position and axis but not its roll, and the device's encoder reports
the base's roll only. So the controller keeps

- a play (backlash) model of the shaft: the tip roll stays put while the base roll is within
  b of it, and otherwise trails it by exactly b, with b = beta x depth; its state is the
  normalized lag sigma in [-1, 1] (base minus tip = sigma b). Duty-cycle spinning turns the
  base by whole turns forward, which leaves the tip b behind (sigma = 1);
- a slowly wandering offset delta: what the tissue does to the bevel beyond the play;
- a Kalman filter over (delta, beta) fed by the bending direction of the tracked path: in an
  interval that bends, the tracked axis turns toward the bevel's -y, so the angle between
  where it turned and where the model expected it to turn measures the error of the modelled
  tip roll. The tip's offset from the commanded roll is delta - sigma beta depth, linear in
  the state (H = [1, -sigma depth]); depth varies along the procedure, which separates the
  two.

Commands are compensated with it (`base_rotation`): a wanted tip rotation is turned into the
base rotation that gives it through the play, so that plans are made for the tip.
"""

from __future__ import annotations

from dataclasses import dataclass
import math

import numpy as np

DEG_PER_CM = math.radians(1.0) / 0.01   # [rad/m] per deg/cm


@dataclass(frozen=True)
class TorsionConfig:
    """
    Parameters of the torsion observer.

    :param beta_prior_std: prior std of the backlash per depth [rad/m] (2.5 deg/cm)
    :param delta_prior_std: prior std of the roll offset [rad]
    :param delta_walk_std: random walk of the offset per observed interval [rad]
    :param beta_walk_std: random walk of the backlash per observed interval [rad/m]
    :param beta_bounds: the backlash kept within [rad/m]
    :param gate_sigma: observations this many sigmas off are dropped
    :param min_bend: intervals whose tracked axis turned less than this are not used [rad]
    """

    beta_prior_std: float = 2.5 * DEG_PER_CM
    delta_prior_std: float = math.radians(5.0)
    delta_walk_std: float = math.radians(2.0)
    beta_walk_std: float = 0.05 * DEG_PER_CM
    beta_bounds: tuple[float, float] = (0.0, 10.0 * DEG_PER_CM)
    gate_sigma: float = 4.0
    min_bend: float = math.radians(0.5)


def _wrap(angle: float) -> float:
    return float(math.atan2(math.sin(angle), math.cos(angle)))


class TorsionObserver:
    """The play model of the shaft and the filter over (delta, beta) (module docstring)."""

    def __init__(self, config: TorsionConfig | None = None) -> None:
        """Start with the needle out: no lag, no offset, beta at its prior."""
        self._cfg = TorsionConfig() if config is None else config
        self.x = np.zeros(2)                                   # delta [rad], beta [rad/m]
        self.p = np.diag([self._cfg.delta_prior_std ** 2, self._cfg.beta_prior_std ** 2])
        self.sigma = 0.0
        self.observations = 0

    @property
    def config(self) -> TorsionConfig:
        """The observer's parameters."""
        return self._cfg

    @property
    def beta(self) -> float:
        """Estimated backlash per inserted depth [rad/m]."""
        return float(self.x[1])

    def play(self, depth: float) -> float:
        """Return the backlash b at an insertion depth [m], [rad]."""
        return max(self.beta, 0.0) * max(depth, 0.0)

    def offset(self, depth: float) -> float:
        """Return the tip roll minus the commanded roll at `depth` [m], [rad]."""
        return float(self.x[0] - self.sigma * self.play(depth))

    def base_rotation(self, tip_rotation: float, spinning: bool, depth: float) -> float:
        """
        Return the base rotation that turns the tip by `tip_rotation` [rad], and apply it.

        :param spinning: the interval duty-cycles (its spins leave the tip b behind, so the
            bevel bends b behind the base whichever way it was turned)
        :param depth: insertion depth at the rotation [m]
        """
        b = self.play(depth)
        lag = self.sigma * b
        if spinning:
            base = tip_rotation + b - lag
            self.sigma = 1.0
        elif abs(tip_rotation) <= 1e-12:
            base = 0.0
        else:
            base = tip_rotation + math.copysign(b, tip_rotation) - lag
            self.sigma = math.copysign(1.0, tip_rotation) if b > 0.0 else self.sigma
        return _wrap(base) if abs(base) > math.pi else base

    def depth_changed(self, old: float, new: float) -> None:
        """Keep the lag when the play grows; clip it when retraction shrinks the play."""
        b_old, b_new = self.play(old), self.play(new)
        if b_new <= 1e-12:
            self.sigma = 0.0 if new <= 0.0 else self.sigma
            return
        self.sigma = float(np.clip(self.sigma * b_old / b_new, -1.0, 1.0))

    def observe(self, roll_error: float, variance: float, depth: float,
                sigma: float) -> bool:
        """
        Take one bending-direction measurement of the modelled tip roll's error.

        :param roll_error: true minus modelled tip roll, seen in one interval [rad]
        :param variance: its variance [rad^2]
        :param depth: insertion depth in that interval [m]
        :param sigma: the model's normalized lag in that interval
        :returns: whether it was used (not gated)
        """
        if not (math.isfinite(roll_error) and math.isfinite(variance) and variance > 0.0):
            return False
        cfg = self._cfg
        self.p = self.p + np.diag([cfg.delta_walk_std ** 2, cfg.beta_walk_std ** 2])
        h = np.array([1.0, -sigma * max(depth, 0.0)])
        z = roll_error + float(h @ self.x)           # the tip's offset as measured
        innovation = _wrap(z - float(h @ self.x))
        s = float(h @ self.p @ h) + variance
        if innovation * innovation > cfg.gate_sigma ** 2 * s:
            return False
        gain = self.p @ h / s
        self.x = self.x + gain * innovation
        self.p = (np.eye(2) - np.outer(gain, h)) @ self.p
        self.x[1] = float(np.clip(self.x[1], *cfg.beta_bounds))
        self.x[0] = _wrap(float(self.x[0]))
        self.observations += 1
        return True


def bending_roll_error(axes: np.ndarray, lengths: np.ndarray, frame: np.ndarray,
                       axis_noise: float) -> tuple[float, float, float]:
    """
    Return the roll error that the tracked axes of one bending interval show.

    In the tip frame at the interval's start (after its bevel rotation) the tracked axis
    turns toward -y as the tip advances: its lateral components grow as s g with
    g = k (sin e, -cos e), e the error of the frame's roll. A line fit of the lateral
    components against the path length s gives g.

    :param axes: (n, 3) tracked needle axes (unit) in `world`
    :param lengths: (n,) path length from the interval's start at each sample [m]
    :param frame: (4, 4) or (3, 3) modelled tip frame at the interval's start
    :param axis_noise: std of one tracked axis per lateral component [rad]
    :returns: (e [rad], its variance [rad^2], the turn |g| s_max [rad])
    """
    rotation = np.asarray(frame, dtype=float)[:3, :3]
    local = np.asarray(axes, dtype=float) @ rotation          # rows: R^T a
    s = np.asarray(lengths, dtype=float)
    if s.size < 5 or np.ptp(s) <= 0.0:
        return math.nan, math.inf, 0.0
    design = np.column_stack([np.ones_like(s), s])
    coef, *_ = np.linalg.lstsq(design, local[:, :2], rcond=None)
    g = coef[1]
    turn = float(np.linalg.norm(g) * np.ptp(s))
    if turn <= 0.0:
        return math.nan, math.inf, 0.0
    centred = s - s.mean()
    slope_var = axis_noise ** 2 / float(centred @ centred)
    error = math.atan2(float(g[0]), float(-g[1]))
    return error, slope_var / float(g @ g), turn
