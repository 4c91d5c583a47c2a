"""
Waiting for a breathing target at its centre: a final approach that parks the tip (5.3).

Beyond the thesis. A breathing target passes its centre twice a breath, whatever that
breath's depth and rate, while its position seconds ahead is uncertain by millimetres when
breaths vary (biopsy-3d-7-hard: 1.65 mm root mean square 2.15 s ahead). So, when the
predictions a final approach's horizon ahead err by more than `intercept_above`
(`intercepts`), the insertion toward a breathing target aims at its centre and its last
interval stops the tip there. The tip then holds, and `Parking` decides, at each update:

- the instant of the next pass: the minimum of the target's predicted distance to the still
  tip within the interval in flight (`next_pass`: at most an interval plus the tracker's
  latency ahead), verified afterwards like a final approach's end (`ReachVerifier`);
- a move along the needle ("nudge") when a pass went by beyond the accepted error along the
  needle but within it sideways (tissue pushes the target ahead of the tip);
- that the approach is missed after `intercept_passes` passes missed or predicted to miss.

The procedure (core.procedure.ReplanningProcedure) turns the decisions into commands.
Lengths [m], times [s].
"""

from __future__ import annotations

from dataclasses import dataclass
import numpy as np

from .final_approach import HorizonError, Verdict
from .target_motion import MotionPredictor

HORIZON_COUNT = 20  # predictions measured before their error decides an approach's kind
PASS_SAMPLES = 26   # instants of an interval searched for a target's pass
WAIT_PER_PASS_S = 4.0  # [s] a parked tip holds per pass before it stops waiting
_EPS_T = 1e-6       # [s]


def intercepts(above: float, horizon: HorizonError, targets: MotionPredictor, j: int) -> bool:
    """
    Return whether target j's final approach parks at its centre.

    :param above: `intercept_above` [m] (0: never)
    :param horizon: the measured error of the predictions a final approach's horizon ahead
    :param targets: the targets' predictor (target j must be breathing)
    """
    if above <= 0.0 or horizon.count < HORIZON_COUNT or horizon.rms() <= above:
        return False
    breathing = targets.breathing()
    return bool(breathing.size > j and breathing[j])


@dataclass(frozen=True)
class Pass:
    """A target's predicted closest pass of the still tip."""

    stamp: float        # the instant of the least distance [s]
    distance: float     # [m]
    along: float        # where it comes closest to the needle's axis line: ahead of the tip [m]
    lateral: float      # and how close [m]


def next_pass(targets: MotionPredictor, j: int, tip: np.ndarray, now: float,
              delta: float) -> Pass | None:
    """
    Return target j's predicted pass of the still tip `tip` (4, 4) within [now, now + delta].

    None when the predicted distance has no minimum inside the interval (the pass is before
    or after it).
    """
    stamps = now + np.linspace(0.0, delta, PASS_SAMPLES)
    offsets = targets.predict_many(stamps)[:, j] - tip[:3, 3]
    distances = np.linalg.norm(offsets, axis=1)
    k = int(np.argmin(distances))
    if k == 0 or k == len(stamps) - 1:
        return None
    # A move along the needle changes the distance at the pass, not the distance from the
    # axis line where the target crosses it: that decides whether a nudge can help.
    along = offsets @ tip[:3, 2]
    across = np.sqrt(np.maximum(distances ** 2 - along ** 2, 0.0))
    c = int(np.argmin(across))
    return Pass(float(stamps[k]), float(distances[k]), float(along[c]), float(across[c]))


@dataclass
class Parking:
    """
    A parked final approach: the tip still from `still_from`, waiting for its target.

    :ivar still_from: when the tip is still from (the end of the last move) [s]
    :ivar lead: how far beyond the centre the tip stands, along the needle [m]
    :ivar passes: the passes missed or predicted to miss
    :ivar waited: how long it has held still [s]
    :ivar nudge: the move along the needle asked for [m] (0: none)
    :ivar reached: a pass was verified within the target
    :ivar error: the latest missed pass's estimated error [m]
    """

    still_from: float
    lead: float
    passes: int = 0
    waited: float = 0.0
    nudge: float = 0.0
    reached: bool = False
    error: float | None = None

    def missed(self, verdict: Verdict, accept: float, nudge_min: float) -> None:
        """Count a pass verified outside the target; one short along the needle is nudged."""
        self.passes += 1
        self.error = verdict.error
        if verdict.lateral <= accept and abs(verdict.along) > nudge_min:
            self.nudge = verdict.along

    def step(self, now: float, verifying: bool, coming: Pass | None, accept: float,
             nudge_min: float, max_passes: int, delta: float = 1.0) -> tuple[str, float]:
        """
        Return what the parked approach does this update.

        :param now: the start of the interval in flight [s]
        :param verifying: a pass of this target is not verified yet
        :param coming: `next_pass` within the interval in flight (None: none there)
        :param accept: the accepted error [m]
        :param delta: the interval [s]
        :returns: ('reached', 0), ('missed', 0), ('hold', 0), ('nudge', the move [m]) or
            ('fire', the pass's instant [s])
        """
        if self.reached:
            return 'reached', 0.0
        if verifying:
            return 'hold', 0.0
        if self.passes >= max_passes:
            return 'missed', 0.0
        if self.nudge:
            along, self.nudge = self.nudge, 0.0
            return 'nudge', along
        if now < self.still_from - _EPS_T:
            return 'hold', 0.0
        self.waited += delta
        if self.waited > WAIT_PER_PASS_S * max_passes + 1e-9:
            self.passes = max_passes        # the target stopped passing
        if coming is None:
            return 'hold', 0.0
        if coming.distance <= accept:
            return 'fire', coming.stamp
        # Predicted to go by too far: a miss along the needle is nudged away.
        self.passes += 1
        if coming.lateral <= accept and abs(coming.along) > nudge_min:
            self.nudge = coming.along
        return 'hold', 0.0
