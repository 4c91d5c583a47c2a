"""
The commands of the replanning procedure (thesis 5.3): what it issued, and X_nest from them.

Every interval the procedure (core.procedure.ReplanningProcedure) issues the command of the
interval after the one in flight. `CommandLog` keeps the record of the commands issued that
the tip estimator carries tracked poses with (`TipEstimator.issued`), and from it:

- `predict`: X_nest, the tip pose (with its depth and roll) predicted at the end of the
  interval in flight: the estimate moved by the command in flight with the latest kappa_max;
- `issue` and `hold`: an interval's command, with the depth and roll it leaves, the base
  rotation that turns the tip as planned through the shaft's play (`TorsionObserver`) and,
  for the first insertion after a retraction, the start of a new branch (the estimator's run);
- `aim`: the 'entry_aim' event that points the needle before an insertion from the entry
  (an interval command only turns the bevel), read back by `entry_aim`;
- `take_back`: a command the device did not execute, a hold in the record from then on.

Lengths [m], angles [rad], times [s].
"""

from __future__ import annotations

from dataclasses import replace
from typing import Callable

import numpy as np

from .datatypes import Event, IntervalCommand
from .kinematics import interval_profile, make_pose
from .tip_estimation import (command_motion, Issued, planarize, Run, TipEstimator, turn,
                             wrap_angle)

TAKE_BACK = 16   # commands back that take_back looks (a replanner late by many intervals)
_EPS_T = 1e-6    # [s] stamps closer than this are the same instant


def entry_aim(event: Event) -> tuple[np.ndarray, np.ndarray | None]:
    """Return the (rotation (3, 3), entry point (3,) or None) an 'entry_aim' event asks for."""
    position = event.extra.get('position')
    return (np.array(event.extra['rotation'], dtype=float),
            None if position is None else np.array(position, dtype=float))


class CommandLog:
    """
    The commands issued, X_nest predicted from them, and the branches they cut.

    It writes the tip estimator's record of commands (`issued`), its run, shaft and torsion
    model at the moments a command changes them; the estimator updates the estimate.
    """

    def __init__(self, estimator: TipEstimator, entry: np.ndarray, delta: float,
                 planar: bool) -> None:
        """
        Create the log with the needle out of the tissue, pointed as `entry` (4, 4).

        :param estimator: the procedure's tip estimator
        :param delta: interval Delta [s]
        :param planar: 2D scene
        """
        self._est = estimator
        self._delta = float(delta)
        self._planar = planar
        self._seq = 0
        self._inserted = False
        self.x_nest = entry
        self.depth_nest = 0.0
        self.roll_nest = 0.0
        self.branches: list[list[np.ndarray]] = []   # estimated tip positions of each run

    @property
    def inserted(self) -> bool:
        """Whether an insertion has been issued."""
        return self._inserted

    def predict(self, estimate: np.ndarray, in_flight: IntervalCommand | None, now: float,
                still: Callable[[float], float]) -> None:
        """
        Predict X_nest: the estimate moved by the command in flight with the latest kappa_max.

        :param estimate: the tip pose estimated at `now` (4, 4)
        :param in_flight: the command being executed in [now, now + Delta), None if none
        :param still: the curvature of the still phases at a duty cycle [1/m]
        """
        est = self._est
        self.x_nest, self.depth_nest, self.roll_nest = estimate, est.depth_now, est.roll_now
        if est.run is not None and est.run.covers(now):
            est.shaft.record(est.depth_now, estimate, est.roll_now)
            self.branches[-1].append(estimate[:3, 3].copy())
        est.shaft.provisional = None
        if in_flight is None or in_flight.kind == 'hold':
            return
        if in_flight.kind == 'insert':
            issued = est.issued_for(in_flight)
            tip_phi = in_flight.phi if issued is None else issued.turn
            self.x_nest = estimate @ turn(tip_phi) @ command_motion(in_flight, still)
            if self._planar:
                self.x_nest = planarize(self.x_nest)
            self.depth_nest = est.depth_now + in_flight.length
            self.roll_nest = est.roll_now + tip_phi
            est.shaft.provisional = (self.depth_nest, self.x_nest, self.roll_nest)
        elif in_flight.kind == 'retract':
            self.depth_nest = max(est.depth_now - in_flight.length, 0.0)
            self.x_nest = est.shaft.pose(self.depth_nest, est.roll_now)

    def issue(self, t_next: float, kind: str, length: float = 0.0, phi: float = 0.0,
              alpha: float = 0.0) -> IntervalCommand:
        """
        Issue the command of the interval starting at `t_next` [s], planned from X_nest.

        :param kind: 'insert', 'retract' or 'hold'
        :param length: the insertion or retraction [m]
        :param phi: the tip's bevel rotation [rad] (insert); the command carries the base's
        :param alpha: the duty cycle (insert)
        """
        self._seq += 1
        cmd = IntervalCommand(t_next, self._delta, kind, float(length), wrap_angle(phi),
                              float(alpha), self._seq)
        phases = []
        tip_phi, sigma = cmd.phi, 0.0
        est, depth = self._est, self.depth_nest
        torsion = est.torsion
        if kind == 'insert':
            # Plans are made for the tip; the base turns so that the tip turns so.
            spinning = cmd.alpha >= 1e-3 and cmd.length > 0.0
            base = torsion.base_rotation(cmd.phi, spinning, depth)
            sigma = torsion.sigma
            torsion.depth_changed(depth, depth + cmd.length)
            cmd = replace(cmd, phi=base)
            self._inserted = True
            if est.run is None or est.run.end is not None:
                # A new branch from here: the shaft beyond is gone, its root is known.
                est.shaft.truncate(depth)
                est.shaft.record(depth, self.x_nest.copy(), self.roll_nest)
                est.run = Run(t_next, self.x_nest.copy(), depth)
                est.estimate = (t_next, self.x_nest.copy())
                self.branches.append([self.x_nest[:3, 3].copy()])
            after, roll = depth + cmd.length, self.roll_nest + tip_phi
            phases = [p for p in interval_profile(cmd.length, cmd.alpha, 0.0, cmd.duration)
                      if p.duration > 0.0]
        elif kind == 'retract':
            if est.run is not None and est.run.end is None:
                est.run.end = cmd.stamp
            after, roll = depth - cmd.length, self.roll_nest
            torsion.depth_changed(depth, max(after, 0.0))
        else:
            after, roll = depth, self.roll_nest
        est.issued.append(Issued(cmd, after, roll, phases, tip_phi, depth, sigma))
        if len(est.issued) > 4096:
            est.issued = est.issued[-2048:]
        return cmd

    def hold(self, t_next: float) -> IntervalCommand:
        """Issue a hold for the interval starting at `t_next` [s]: depth and roll stay."""
        ended = self._est.issued[-1] if self._est.issued else None
        self._seq += 1
        cmd = IntervalCommand(t_next, self._delta, 'hold', seq=self._seq)
        depth = ended.depth_after if ended else 0.0
        roll = ended.roll_after if ended else 0.0
        self._est.issued.append(Issued(cmd, depth, roll))
        return cmd

    def aim(self, start: np.ndarray, t_next: float, point: bool) -> Event:
        """
        Point the needle as `start` (4, 4) before an insertion from the entry.

        X_nest becomes `start`, the shaft starts there.

        :param point: whether the device also moves the needle to start's position (a
            choice of entry points)
        :returns: the 'entry_aim' event that tells the device
        """
        rotation, position = start[:3, :3], start[:3, 3]
        aim = make_pose(rotation, position)
        extra = {'rotation': rotation.tolist()}
        if point:
            extra['position'] = position.tolist()
        self._est.shaft.reset(aim, self.roll_nest)
        self.x_nest = aim
        return Event('entry_aim', t_next, None, extra)

    def take_back(self, stamp: float) -> tuple[IntervalCommand, float] | None:
        """
        Make the motion stamped `stamp` a hold in the record: the device did not execute it.

        The depth and roll of the commands issued after it are what they are without it; a
        run it ended goes on.

        :returns: the hold that replaces it and the depth the motion would have added [m]
            (negative for a retraction), or None when no motion stamped `stamp` is among
            the last `TAKE_BACK` issued
        """
        record = self._est.issued
        newest = len(record) - 1
        index = next((i for i in range(newest, max(newest - TAKE_BACK, -1), -1)
                      if abs(record[i].cmd.stamp - stamp) <= _EPS_T), None)
        if index is None or record[index].cmd.kind == 'hold':
            return None
        issued = record[index]
        before = record[index - 1] if index > 0 else None
        depth = before.depth_after if before else 0.0
        roll = before.roll_after if before else 0.0
        d_depth, d_roll = issued.depth_after - depth, issued.roll_after - roll
        hold = IntervalCommand(issued.cmd.stamp, issued.cmd.duration, 'hold', seq=issued.cmd.seq)
        record[index] = Issued(hold, depth, roll)
        for later in record[index + 1:]:
            later.depth_after -= d_depth
            later.roll_after -= d_roll
        run = self._est.run
        if issued.cmd.kind == 'retract' and run is not None and run.end is not None and \
                abs(run.end - stamp) <= _EPS_T:
            run.end = None
        return hold, d_depth
