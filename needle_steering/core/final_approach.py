"""
The final approach and its verification: the last interval of an insertion (thesis 5.3).

The last interval inserts the single arc that stops the tip at the target, predicted for the
interval's end and aimed beyond it by a lead learnt from earlier near misses (tissue pushes
a target ahead of the needle). Nothing corrects it afterwards, so an interval after its end,
once the target has been seen on both sides of that moment, the tip estimate at the end is
compared with where the target was then: within `reach_fraction` of the target radius it is
reached, else missed and tried again later.

- `final_arc`: the arc (and duty cycle) of the last interval;
- `HorizonError`: how far the targets' predictions a final approach's horizon ahead erred,
  measured once the tracker saw those instants (it sets how long the last interval is);
- `ReachVerifier`: the approaches not verified yet, their verdicts and the lead.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
import math
from typing import Callable

import numpy as np

from .datatypes import IntervalCommand
from .kinematics import arc_transform
from .steering_law import CurvatureBudget
from .target_motion import MotionPredictor
from .tip_estimation import command_motion, turn

_EPS_T = 1e-6   # [s] stamps closer than this are the same instant
_EPS_D = 1e-7   # [m] depths closer than this are the same depth


def aim_beyond(start: np.ndarray, goal: np.ndarray, lead: float) -> np.ndarray:
    """Return the goal moved `lead` [m] further along the line from the tip `start` to it."""
    if lead <= 0.0:
        return goal
    ahead = goal - start[:3, 3]
    return goal + lead * ahead / max(float(np.linalg.norm(ahead)), _EPS_D)


def plan_end(start: np.ndarray, arcs: list) -> np.ndarray:
    """Return the tip position at the end of a chain of arcs from the pose `start` (3,) [m]."""
    end = start
    for arc in arcs:
        end = end @ arc_transform(*arc)
    return end[:3, 3]


def final_arc(start: np.ndarray, goal: np.ndarray, kappa: float, longest: float,
              previous_end: np.ndarray | None, single: Callable, closest_arc: Callable,
              curv: CurvatureBudget, stamp: float, delta: float) -> tuple:
    """
    Return the last interval: the single arc that stops the tip at the goal.

    This step cannot be corrected any more, so its duty cycle comes from the best estimate
    of kappa_max, not from the low one that makes the others over-steer. When the new
    estimate leaves no such arc, the arc to where the previous plan ended, then the arc that
    ends nearest the goal (best effort).

    :param start: X_nest, the tip pose the interval starts from (4, 4)
    :param goal: the point to stop at (3,) [m]
    :param kappa: the curvature the arc may use [1/m]
    :param longest: the longest arc accepted as reaching it [m]
    :param previous_end: where the previous plan ended (3,) [m], or None
    :param single: single(start, goal, kappa, strict) -> [arc] or None, collision-checked
    :param closest_arc: closest_arc(start, goal, kappa, max_length) -> ([arc] or None, miss)
    :param curv: the curvature budget (duty cycles and the still phases' curvature)
    :param stamp: the interval's start [s]
    :param delta: its duration [s]
    :returns: (length [m], curvature [1/m], phi [rad], alpha)
    """
    arcs = single(start, goal, kappa, strict=False)
    exact = arcs is not None and arcs[0][0] <= longest
    if not exact and previous_end is not None:
        arcs = single(start, previous_end, kappa, strict=False)
        exact = arcs is not None and arcs[0][0] <= longest
        goal = previous_end if exact else goal
    if not exact:
        arcs, _ = closest_arc(start, goal, kappa, longest)
    if arcs is None:
        arcs = [(0.0, 0.0, 0.0)]
    length, curvature, phi = arcs[0]
    alpha = curv.alpha_for(curvature)
    if exact:
        # The duty cycle's straight spins lag the equivalent arc (by up to a few hundredths
        # of a millimetre): aim off by what the duty-cycled motion would miss.
        aim = goal
        for _ in range(2):
            probe = IntervalCommand(stamp, delta, 'insert', length, phi, alpha)
            end = start @ turn(phi) @ command_motion(probe, curv.still)
            aim = aim + (goal - end[:3, 3])
            better = single(start, aim, kappa, strict=False)
            if better is None:
                break
            length, curvature, phi = better[0]
            alpha = curv.alpha_for(curvature)
    return length, curvature, phi, alpha


class HorizonError:
    """
    The error of the targets' predictions a final approach's horizon ahead, as it turned out.

    Every update predicts where the targets will be when a final approach planned now would
    end; once the tracker has seen that instant on both sides (`MotionPredictor.around`),
    the prediction's error is kept. Their root mean square says how far the last interval
    must be able to correct sideways: a periodic motion is predicted to some 0.04 mm, a
    breathing that varies breath by breath and a target the needle pushes to 0.5-1 mm.

    :param window_s: the targets are seen from their samples within this of an instant [s]
    :param memory: the errors kept (per target and instant)
    """

    def __init__(self, window_s: float, memory: int = 200) -> None:
        """Start with nothing predicted and nothing measured."""
        self._window = float(window_s)
        self._due: deque[tuple[float, np.ndarray]] = deque()
        self._errors: deque[float] = deque(maxlen=memory)

    @property
    def count(self) -> int:
        """The errors measured so far (kept)."""
        return len(self._errors)

    def predicted(self, t: float, points: np.ndarray) -> None:
        """Take the targets predicted for time t [s], (n, 3) [m]."""
        if not self._due or t > self._due[-1][0] + _EPS_T:
            self._due.append((float(t), np.array(points, dtype=float)))

    def resolve(self, targets: MotionPredictor) -> None:
        """Measure the predictions whose instant the tracker has seen on both sides."""
        while self._due and targets.count and \
                self._due[0][0] + self._window <= targets.latest_stamp:
            t, points = self._due.popleft()
            seen = targets.around(t, self._window)
            if seen is not None and seen.shape == points.shape:
                self._errors.extend(np.linalg.norm(seen - points, axis=1).tolist())

    def rms(self) -> float:
        """Return the root mean square of the errors measured [m] (0 before any)."""
        if not self._errors:
            return 0.0
        return math.sqrt(float(np.mean(np.square(self._errors))))


@dataclass
class Approach:
    """A final approach not verified yet."""

    target: int
    end: float                          # the end of its interval [s]
    from_entry: bool
    lead: float                         # [m]
    tip: np.ndarray | None = None       # the tip estimate at the end (None before it)


@dataclass(frozen=True)
class Verdict:
    """A verified final approach: reached or missed, by the estimated error."""

    target: int
    end: float
    from_entry: bool
    error: float                        # [m]
    reached: bool
    along: float = 0.0                  # the target's offset along the tip's axis [m]
    lateral: float = 0.0                # and across it [m]


class ReachVerifier:
    """
    The final approaches issued and not verified yet, their verification, and the lead.

    :param target_radius: the scene's target radius [m]
    :param reach_fraction: reached within this fraction of it (ProcedureConfig)
    :param window_s: the target is seen from its samples within this of an end [s]
    :param delta: the interval [s]
    :param lead_after: the near misses measured before approaches take a lead
    :param lead_noise: the least spread assumed of their shortfalls [m]
    :param max_lead: the largest lead [m]
    """

    def __init__(self, target_radius: float, reach_fraction: float, window_s: float,
                 delta: float, lead_after: int, lead_noise: float, max_lead: float) -> None:
        """Start with no approach and no shortfall measured."""
        self._radius = float(target_radius)
        self._fraction = float(reach_fraction)
        self._window = float(window_s)
        self._delta = float(delta)
        self._lead_after = int(lead_after)
        self._lead_noise = float(lead_noise)
        self._max_lead = float(max_lead)
        self.pending: list[Approach] = []
        self.leads: list[float] = []

    def expect(self, target: int, end: float, from_entry: bool, lead: float) -> None:
        """Take a final approach just issued, ending at `end` [s]."""
        self.pending.append(Approach(target, end, from_entry, lead))

    def take_back(self, end: float) -> int | None:
        """Forget the approach ending at `end` [s] (not executed); return its target."""
        taken = [p for p in self.pending if abs(p.end - end) <= _EPS_T]
        if not taken:
            return None
        self.pending.remove(taken[0])
        return taken[0].target

    def verify(self, now: float, estimate: np.ndarray,
               targets: MotionPredictor) -> list[Verdict]:
        """
        Return the verdicts on the approaches whose target has been seen around their end.

        At the end of an approach the newest target samples are a latency old, and a target
        the needle pushes was still moving ahead: the prediction at the end lags the push (by
        some 0.3 mm along the needle, biopsy-3d-7-clinical). So the tip estimate of the end is
        kept and compared, one interval later, with where the target was at the end seen
        from the samples on both sides of it (`MotionPredictor.around`); the prediction when
        the tracker gave no samples there.
        """
        for pending in self.pending:
            if pending.tip is None and now >= pending.end - _EPS_T:
                pending.tip = estimate.copy()
        w = self._window
        verdicts = []
        while self.pending and self.pending[0].tip is not None:
            first = self.pending[0]
            if targets.latest_stamp < first.end + w and \
                    now < first.end + 2.0 * self._delta - _EPS_T:
                break       # not seen after the end yet
            target = targets.around(first.end, w) if targets.count else None
            if target is None:
                target = targets.predict(first.end)
            self.pending.pop(0)
            verdicts.append(self._verdict(first, target[first.target]))
        return verdicts

    def _verdict(self, approach: Approach, target: np.ndarray) -> Verdict:
        tip = approach.tip
        offset = target - tip[:3, 3]
        error = float(np.linalg.norm(offset))
        along = float(offset @ tip[:3, 2])
        lateral = math.sqrt(max(error * error - along * along, 0.0))
        # What an approach that went right sideways fell short along the needle: the lead it
        # would have needed. Sideways, not in all: a target pushed 2 mm ahead misses by 2 mm
        # along the needle, and counting only misses within 2 radii left the first of those
        # out (biopsy-3d-7-hard: two targets given up before a lead was learnt).
        if lateral <= 2.0 * self._radius and along <= self._max_lead:
            self.leads.append(approach.lead + along)
        return Verdict(approach.target, approach.end, approach.from_entry, error,
                       error <= self._fraction * self._radius, along, lateral)

    def lead(self) -> float:
        """
        Return how far beyond the predicted target final approaches aim [m].

        Tissue pushes a target ahead of the needle as the tip nears it, so an approach aimed
        at where the target is seen stops short along the needle. Every verified approach
        that ended near the needle's line through the target (within two target radii
        sideways: a far lateral miss went wrong for other reasons) says how much lead it
        would have needed (the lead it had plus the
        estimated shortfall along the needle axis); the lead is their median once it is
        beyond its standard error (nothing while the shortfalls are within their noise, nor
        before `lead_after` of them), never negative: the needle pushes, it does not pull.
        Measured after the approach (`verify`), one shortfall is already worth following:
        the first target is otherwise missed and given up before the lead is learnt.
        """
        if len(self.leads) < self._lead_after:
            return 0.0
        needs = np.array(self.leads[-20:])
        sem = 1.25 * max(float(np.std(needs)), self._lead_noise) / math.sqrt(needs.size)
        need = float(np.median(needs))
        # A lead beyond the noise is followed whole: one less its standard error stopped
        # short by that error on every approach (0.3 mm, biopsy-3d-7-clinical).
        return float(np.clip(need, 0.0, self._max_lead)) if need > sem else 0.0
