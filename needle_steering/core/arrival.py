"""
The arrival timing of the replanning procedure (thesis 5.3): when the tip reaches a target.

A target moves, so where an insertion aims depends on when the tip gets there. The
procedure (core.procedure.ReplanningProcedure) asks this every interval:

- `commit`: the intervals left until the tip reaches the target, the arrival instant fixed
  when an insertion starts (with respiratory gating) and re-fixed only when the speed would
  change by more than half;
- `intervals_for` and `goal_at`: the intervals a length takes and the target predicted at
  that arrival;
- `share` and `final_length`: how the remaining length is shared over the intervals left,
  and how long the last one is (against the error of the predictions, `HorizonError`).

Lengths are [m], times [s]; `t_next` is the start of the next interval.
"""

from __future__ import annotations

import math

import numpy as np

from .final_approach import HorizonError
from .mt_rrt_script import Goal
from .procedure_config import ProcedureConfig
from .steering_law import CurvatureBudget
from .target_motion import MotionPredictor


class ArrivalTiming:
    """
    The arrival of each insertion at its target and the intervals' share of the length.

    It reads the procedure's target predictor, horizon error and curvature budget (never
    changes them); the only state it sets is a goal's fixed arrival (`Goal.arrival`).
    """

    def __init__(self, config: ProcedureConfig, step: float, delta: float,
                 targets: MotionPredictor, horizon: HorizonError,
                 curvature: CurvatureBudget) -> None:
        """
        Create the timing for the procedure's interval and estimates.

        :param config: the procedure's parameters (`stretch_sigmas`, `final_stretch`,
            `gate_max_wait`, `gate_speed` are read)
        :param step: v Delta, an interval's insertion at the commanded speed [m]
        :param delta: interval Delta [s]
        :param targets: the predictor of the targets' motion
        :param horizon: the error the final approaches' predictions turned out to have
        :param curvature: the curvature budget (`final` is read)
        """
        self._cfg = config
        self._step = float(step)
        self._delta = float(delta)
        self._targets = targets
        self._horizon = horizon
        self._curv = curvature

    def intervals_for(self, length: float) -> int:
        """Intervals needed to insert `length` [m], the last `final_length` long."""
        return max(1, int(math.ceil((length - self.final_length()) / self._step + 1.0
                                    - 1e-9)))

    def final_length(self) -> float:
        """
        Return how long the last interval of an insertion is [m].

        Its one arc, planned against the target predicted about 2 s ahead, corrects kappa
        l^2 / 2 sideways; long enough for `stretch_sigmas` times the root mean square error
        those predictions turned out to have (`HorizonError`), between v Delta and
        `final_stretch` v Delta. A long last interval also carries the error of kappa_max
        further (with final_stretch 2 always, the ideal world's mean error rose from 0.14
        to 0.17 mm); an even share (v Delta) corrects only 0.2 mm at kappa 15 1/m, so
        that the clinical world's final approaches mostly fell back on the plan made an
        interval earlier, against a prediction 3 s ahead.
        """
        sigma = self._horizon.rms()
        kappa = max(self._curv.final(), 1e-6)
        length = math.sqrt(2.0 * self._cfg.stretch_sigmas * sigma / kappa)
        return min(max(length, self._step), self._cfg.final_stretch * self._step)

    def share(self, rest: float, left: int) -> float:
        """
        Return the next interval's length when `left` intervals share `rest` [m].

        The last one is kept `final_length` long.
        """
        if left <= 1:
            return rest
        per = (rest - self.final_length()) / (left - 1)
        return per if per >= 0.5 * self._step else rest / left

    def goal_at(self, j: int, length: float, t_next: float) -> np.ndarray:
        """Target j predicted when a path of `length` [m] from X_nest would reach it."""
        arrival = t_next + self.intervals_for(length) * self._delta
        return self._targets.predict(arrival)[j]

    def commit(self, goal: Goal, rest: float, t_next: float) -> int:
        """
        Return the intervals left until the tip reaches the target, fixing the arrival time.

        A target moves up to 3 mm/s, so the position aimed at depends on when the tip gets
        there. Re-deciding that instant every interval (from the remaining length) lets it
        toggle by one interval, and the aimed position by millimetres, from one plan to the
        next. So an insertion fixes its arrival instant when it starts and the remaining
        intervals share the remaining length (the speed adapts); it is fixed again only
        when that would change the speed by more than half.

        Respiratory gating: a breathing target is where it is least certain while it moves
        fastest (breathing varies cycle by cycle, and the tip can correct only a fraction of
        a millimetre sideways in its last interval), so the arrival may be put off by up to
        `gate_max_wait` intervals, inserting slower, to an instant at which the target is
        predicted slower than `gate_speed`, or at least a quarter slower than at the
        earliest arrival (the ends of a breath).
        """
        if goal.arrival is not None:
            left = max(1, int(round((goal.arrival - t_next) / self._delta)) + 1)
            # The intervals before the last share what the last's stretch leaves: an even
            # share put the check's edge where two intervals are left (15 mm), and the
            # arrival re-fixed there moved the target aimed at by millimetres.
            share = (rest - self.final_length()) / max(left - 1, 1)
            if left == 1 or (0.5 * self._step <= rest / left and share <= 1.5 * self._step):
                return left
        left = self.still_arrival(goal.target, self.intervals_for(rest), rest, t_next)
        goal.arrival = t_next + (left - 1) * self._delta
        return left

    def still_arrival(self, j: int, earliest: int, rest: float, t_next: float) -> int:
        """Return the intervals to arrival that `commit`'s gating chooses."""
        if self._targets.count == 0 or self._cfg.gate_max_wait <= 0:
            return earliest
        options = [k for k in range(earliest, earliest + self._cfg.gate_max_wait + 1)
                   if k == earliest or rest / k >= 0.5 * self._step]
        speeds = [self.target_speed(j, t_next + k * self._delta) for k in options]
        best = int(np.argmin(speeds))
        if speeds[0] <= self._cfg.gate_speed or speeds[0] <= 1.25 * speeds[best]:
            return earliest
        return options[best]

    def target_speed(self, j: int, t: float) -> float:
        """Return the predicted speed of target j at time t [m/s]."""
        h = 0.1
        return float(np.linalg.norm(self._targets.predict(t + h)[j]
                                    - self._targets.predict(t - h)[j])) / (2.0 * h)
