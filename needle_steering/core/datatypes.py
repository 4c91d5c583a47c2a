"""
Records exchanged by the closed-loop objects (thesis Fig. 5.1), all SI, frame `world`.

Every closed-loop object is "messages in, messages out" with time passed in, so the in-process
loop (`simulate`) and the ROS nodes drive the very same objects:

    NeedleInTissue   (simulation truth)  <- IntervalCommand          -> true tip poses, targets
    UltrasoundTracker                    <- true tip pose / targets  -> TipMeasurement, ...
    CurvatureEstimator                   <- TipMeasurement, AppliedInterval -> kappa_max
    ReplanningProcedure (controller)     <- measurements, kappa_max  -> IntervalCommand, events
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class IntervalCommand:
    """
    What the insertion device does during one interval [stamp, stamp + duration).

    `insert`: turn the bevel by `phi`, then insert `length` with duty cycle `alpha`
    (kappa = kappa_true (1 - alpha), section 3.4). `retract`: pull back `length` along the
    needle's own path (4.3.1). `hold`: do nothing (no fresh plan, stale data, a fault).
    """

    stamp: float               # [s] start of the interval
    duration: float            # Delta [s]
    kind: str                  # 'insert' | 'retract' | 'hold'
    length: float = 0.0        # [m], >= 0 (for retract: distance back along the path)
    phi: float = 0.0           # [rad] bevel rotation at the start (insert only)
    alpha: float = 0.0         # duty cycle in [0, 1] (insert only)
    seq: int = 0               # command number, increasing; the device refuses old ones


@dataclass(frozen=True)
class AppliedInterval:
    """What the device really executed in an interval, as it reports it (not the truth)."""

    stamp: float
    duration: float
    kind: str
    length: float              # [m] executed (may be less than commanded at a hard limit)
    phi: float
    alpha: float
    depth: float               # [m] inserted depth along the path at the interval's end
    seq: int = 0


@dataclass(frozen=True)
class TipMeasurement:
    """A tracked tip pose (tracker output)."""

    stamp: float               # [s]
    pose: np.ndarray           # (4, 4)


@dataclass(frozen=True)
class AnatomyMeasurement:
    """Tracked targets (scene order) and obstacle centres/boxes at one time."""

    stamp: float
    targets: np.ndarray        # (n_targets, 3) [m]
    obstacles: tuple = ()      # core.scene.Obstacle objects at their measured positions


@dataclass(frozen=True)
class Event:
    """A procedure event for /needle/events (docs/topics.md)."""

    event: str                 # 'target_reached' | 'target_unreachable' | 'procedure_done' | ...
    stamp: float
    target: str | None = None
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """Return the JSON object of docs/topics.md."""
        out = {'event': self.event, 'stamp': self.stamp}
        if self.target is not None:
            out['target'] = self.target
        out.update(self.extra)
        return out
