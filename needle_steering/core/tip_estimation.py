"""
The tip's state as the controller knows it: its commands, its model of the shaft, the smoother.

One tracked pose has 0.2 mm noise per axis (0.35 mm in 3D), as much
as the targeting error allowed, so the estimate is a smoother over the last
`smoothing_window_s` of the current insertion run: every tracked pose is carried to now
through the commanded motion (duty-cycled at the latest kappa_max; the spinning turns the
measured bevel) and averaged, rotations first (chordal mean),
then positions with that rotation, together with the previous estimate carried the same
way as a prior. 25 poses give 0.04 mm per axis; carrying them over 5 mm with a 10 % kappa
error moves them by l^2 dkappa / 2 = 0.02 mm. Poses far (`jump`) from the robust median of
the carried ones are dropped; when the newest tracked pose is missing, NaN, old or such a
jump, no command is issued on it: the next interval is a hold.

The controller's motion model of an interval (`interval_motion`: spinning phases straight,
still phases on an arc at kappa_max, eq. 3.16 with omega >> v) lives here, apart from the
simulated truth, which integrates its own motion.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import math
from typing import Callable

import numpy as np

from .datatypes import IntervalCommand
from .kinematics import (arc_to_point, arc_transform, interval_profile, make_pose, Phase,
                         planar_rotation, rot_z)
from .torsion import bending_roll_error, TorsionObserver

_EPS_T = 1e-6   # [s] stamps closer than this are the same instant
_EPS_D = 1e-7   # [m] depths closer than this are the same depth


def project_rotations(m: np.ndarray) -> np.ndarray:
    """Return the rotations nearest to matrices (..., 3, 3) (polar decomposition)."""
    u, _, vt = np.linalg.svd(m)
    d = np.sign(np.linalg.det(u @ vt))
    u[..., :, -1] *= d[..., None]
    return u @ vt


def inverse_pose(pose: np.ndarray) -> np.ndarray:
    """Return inverses of rigid transforms (..., 4, 4)."""
    r = np.swapaxes(pose[..., :3, :3], -1, -2)
    return make_pose(r, -np.einsum('...ij,...j->...i', r, pose[..., :3, 3]))


def turn(angle: np.ndarray | float) -> np.ndarray:
    """Return rigid transforms (..., 4, 4) turning about the tip's z axis by `angle` [rad]."""
    angle = np.asarray(angle, dtype=float)
    return make_pose(rot_z(angle), np.zeros(angle.shape + (3,)))


def wrap_angle(angle: float) -> float:
    """Return the angle wrapped to (-pi, pi] [rad]."""
    return float(math.atan2(math.sin(angle), math.cos(angle)))


def spin_angle(phases: list[Phase], t: np.ndarray) -> np.ndarray:
    """
    Return the bevel's extra rotation from duty-cycle spinning at times into an interval.

    Spinning phases turn the shaft by whole turns (interval_profile), so only the part of the
    phase in progress counts; outside spinning phases the angle is 0. The zero-duration
    bevel rotation that may open a profile is not included (it is a lasting roll).

    :param phases: the interval's profile (`kinematics.interval_profile`)
    :param t: times since the interval's start [s], shape (n,)
    :returns: shape (n,) [rad]
    """
    t = np.asarray(t, dtype=float)
    out = np.zeros(t.shape)
    start = 0.0
    for phase in phases:
        end = start + phase.duration
        if phase.spinning and phase.duration > 0.0:
            inside = (t >= start) & (t < end)
            out[inside] = phase.omega * (t[inside] - start)
        start = end
    return out


def interval_motion(phases: list[Phase], curvature: float, t: np.ndarray) -> np.ndarray:
    """
    Return the tip's motion within a duty-cycled interval, relative to its start.

    Spinning phases go straight with the tip frame turning about its tangent, still phases
    bend at `curvature` (eq. 3.16 with omega >> v); the bevel rotation that may open the
    profile is not included (apply it before).

    :param phases: the interval's profile (`kinematics.interval_profile`)
    :param curvature: the needle's natural curvature in the tissue [1/m]
    :param t: times since the interval's start [s], shape (n,); later than the profile's end
        means its end
    :returns: (n, 4, 4)
    """
    t = np.atleast_1d(np.asarray(t, dtype=float))
    phases = [p for p in phases if p.duration > 0.0]
    if not phases:
        return np.broadcast_to(np.eye(4), t.shape + (4, 4)).copy()
    duration = np.array([p.duration for p in phases])
    speed = np.array([p.v for p in phases])
    omega = np.array([p.omega if p.spinning else 0.0 for p in phases])
    kappa = np.array([0.0 if p.spinning else curvature for p in phases])
    starts = np.concatenate([[0.0], np.cumsum(duration)])
    # Pose at the start of every phase: one batched arc per phase, then their products.
    ends = arc_transform(speed * duration, kappa, 0.0)
    at_start = np.empty((len(phases) + 1, 4, 4))
    at_start[0] = np.eye(4)
    for k in range(len(phases)):
        at_start[k + 1] = at_start[k] @ ends[k]
    k = np.clip(np.searchsorted(starts, t, side='right') - 1, 0, len(phases) - 1)
    tau = np.clip(t - starts[k], 0.0, duration[k])
    local = arc_transform(speed[k] * tau, kappa[k], 0.0) @ turn(omega[k] * tau)
    out = at_start[k] @ local
    out[t >= starts[-1]] = at_start[-1]
    return out


def minimal_rotation(axes: np.ndarray) -> np.ndarray:
    """
    Return the rotations taking world +z onto unit axes (..., 3) by the shortest way.

    This is what a 5-DOF tracker (position and axis, no roll) reports as an orientation.
    """
    a = np.asarray(axes, dtype=float)
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    x, y, z = a[..., 0], a[..., 1], a[..., 2]
    k = 1.0 / np.maximum(1.0 + z, 1e-12)
    out = np.empty(a.shape[:-1] + (3, 3))
    out[..., 0, 0], out[..., 0, 1], out[..., 0, 2] = 1.0 - k * x * x, -k * x * y, x
    out[..., 1, 0], out[..., 1, 1], out[..., 1, 2] = -k * x * y, 1.0 - k * y * y, y
    out[..., 2, 0], out[..., 2, 1], out[..., 2, 2] = -x, -y, z
    return out


def axis_only(rotations: np.ndarray, tol: float = 1e-7) -> np.ndarray:
    """Return which tracked orientations (..., 3, 3) carry no roll (5-DOF: minimal rotations)."""
    r = np.asarray(rotations, dtype=float)
    return np.all(np.abs(minimal_rotation(r[..., :, 2]) - r) <= tol, axis=(-2, -1))


def aligned(rotations: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """Return the rotations (..., 3, 3) turned the shortest way so that their z is `axes`."""
    r = np.asarray(rotations, dtype=float)
    a = np.asarray(axes, dtype=float)
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    z = r[..., :, 2]
    v = np.cross(z, a)
    c = np.einsum('...i,...i->...', z, a)
    vx = np.zeros(v.shape[:-1] + (3, 3))
    vx[..., 0, 1], vx[..., 0, 2], vx[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    vx = vx - np.swapaxes(vx, -1, -2)
    k = (1.0 / np.maximum(1.0 + c, 1e-12))[..., None, None]
    return (np.eye(3) + vx + vx @ vx * k) @ r


def command_motion(cmd: IntervalCommand, still: Callable[[float], float]) -> np.ndarray:
    """
    Return the duty-cycled motion of an insertion after its bevel rotation, (4, 4).

    :param still: the curvature of the still phases at a duty cycle [1/m]
        (`DutyCycleModel.still_curvature` at the current kappa_max)
    """
    alpha = float(np.clip(cmd.alpha, 0.0, 1.0))
    phases = [p for p in interval_profile(cmd.length, alpha, 0.0, cmd.duration)
              if p.duration > 0.0]
    return interval_motion(phases, still(alpha), np.array([cmd.duration]))[0]


def planarize(pose: np.ndarray) -> np.ndarray:
    """
    Return the pose projected on the plane x = 0 (2D scenes).

    The bevel side is kept: a tip whose x axis points along -x (bevel turned by pi) stays
    turned, else every replan would ask for the same half turn again and the needle would
    zig-zag instead of bending.
    """
    tangent = pose[:3, 2]
    heading = math.atan2(tangent[1], tangent[2])
    rotation = planar_rotation(heading)
    if pose[0, 0] < 0.0:
        rotation = rotation @ rot_z(math.pi)
    return make_pose(rotation, np.array([0.0, pose[1, 3], pose[2, 3]]))


@dataclass
class Issued:
    """A command this procedure issued, with its nominal effect."""

    cmd: IntervalCommand
    depth_after: float     # nominal insertion depth at its end [m]
    roll_after: float      # modelled tip roll at its end (sum of tip rotations) [rad]
    phases: list = field(default_factory=list)   # duty-cycle profile (insert)
    tip_phi: float | None = None   # the tip's rotation the base rotation cmd.phi gives [rad]
    depth_before: float = 0.0      # insertion depth at its start [m]
    sigma: float = 0.0             # the torsion model's normalized lag while it bends
    observed: bool = False         # its bending direction was given to the torsion observer

    @property
    def turn(self) -> float:
        """The tip's rotation at the start of the interval [rad]."""
        return self.cmd.phi if self.tip_phi is None else self.tip_phi


@dataclass
class Run:
    """A run of insertions (and holds) without retraction: where smoothing applies."""

    start: float           # stamp of its first command [s]
    root: np.ndarray       # tip pose there, before that command (4, 4)
    depth: float           # insertion depth there [m]
    end: float | None = None   # stamp of the retraction that ends it [s]

    def covers(self, t: float) -> bool:
        """Whether tracked poses up to t belong to the run (after its start, until its end)."""
        return t > self.start + _EPS_T and (self.end is None or t <= self.end + _EPS_T)


class Shaft:
    """
    The procedure's model of the needle in the tissue: estimated tip frames by depth.

    Frames are stored with the commanded roll at the time; the frame at depth d now is the
    stored one turned about its tangent by the roll commanded since (torsionally stiff).
    """

    def __init__(self) -> None:
        self.depths: list[float] = []
        self.frames: list[np.ndarray] = []
        self.rolls: list[float] = []
        self.provisional: tuple[float, np.ndarray, float] | None = None

    def reset(self, frame: np.ndarray, roll: float) -> None:
        """Start over with the needle out of the tissue, pointed as `frame`."""
        self.depths, self.frames, self.rolls = [0.0], [frame], [roll]
        self.provisional = None

    def truncate(self, depth: float) -> None:
        """Forget the frames deeper than `depth` [m] (a new branch starts there)."""
        while self.depths and self.depths[-1] > depth + _EPS_D:
            self.depths.pop()
            self.frames.pop()
            self.rolls.pop()

    def record(self, depth: float, frame: np.ndarray, roll: float) -> None:
        """Store the frame estimated at `depth` [m], replacing any at or beyond it."""
        while self.depths and self.depths[-1] >= depth - _EPS_D:
            self.depths.pop()
            self.frames.pop()
            self.rolls.pop()
        self.depths.append(depth)
        self.frames.append(frame)
        self.rolls.append(roll)

    def pose(self, depth: float, roll_now: float) -> np.ndarray:
        """
        Return the frame at `depth` [m] now, with the shaft turned to `roll_now` [rad].

        Between two stored frames: the arc from the shallower one through the deeper one's
        position (the duty-cycled path between them is within micrometres of it).
        """
        entries = list(zip(self.depths, self.frames, self.rolls))
        if self.provisional is not None and (not entries
                                             or self.provisional[0] > entries[-1][0] + _EPS_D):
            entries.append(self.provisional)
        depths = np.array([e[0] for e in entries])
        i = int(np.argmin(np.abs(depths - depth)))
        if abs(depths[i] - depth) <= 1e-6 or i == len(entries) - 1 and depth > depths[i]:
            d, frame, roll = entries[i]
            return frame @ turn(roll_now - roll)
        # Between two estimates: the arc through the deeper one's position.
        i = int(np.searchsorted(depths, depth) - 1)
        i = min(max(i, 0), len(entries) - 2)
        (da, fa, ra), (db, fb, _) = entries[i], entries[i + 1]
        arc = arc_to_point(fa, fb[:3, 3])
        f = (depth - da) / max(db - da, _EPS_D)
        pose = fa @ arc_transform(float(arc.length) * f, float(arc.curvature), float(arc.phi))
        return pose @ turn(-float(arc.phi)) @ turn(roll_now - ra)


class TipEstimator:
    """
    The smoother of tracked tip poses over the current insertion run (see the module).

    It keeps the commands issued (`issued`), the shaft model (`shaft`), the current run of
    insertions (`run`) and the latest estimate (`estimate`: stamp, pose); the procedure's
    command log (core.commands.CommandLog) issues commands into it.
    """

    def __init__(self, entry: np.ndarray, cfg, sigma_p: float, sigma_o: float,
                 max_age: float, retract_step: float, planar: bool) -> None:
        """
        Create the estimator with the needle out of the tissue, pointed as `entry` (4, 4).

        :param cfg: the procedure's ProcedureConfig (smoothing window, gates, priors)
        :param sigma_p: tracked position noise per axis [m]
        :param sigma_o: tracked orientation noise per axis [rad]
        :param max_age: the newest tracked pose must be this recent [s]
        :param retract_step: the longest retraction of one interval [m]
        :param planar: 2D scene
        """
        self._cfg = cfg
        self._sigma_p = sigma_p
        self._sigma_o = sigma_o
        self._max_age = max_age
        self._ages: list[float] = []
        self._retract_step = retract_step
        self._planar = planar
        self.tips: list[tuple[float, np.ndarray]] = []
        self.last_tip_stamp = -math.inf
        self.issued: list[Issued] = []
        self.run: Run | None = None
        self.estimate: tuple[float, np.ndarray] | None = None
        self.shaft = Shaft()
        self.shaft.reset(entry, 0.0)
        self.depth_now = 0.0
        self.roll_now = 0.0
        self.torsion = TorsionObserver()
        self.axis_only = False              # the newest tracked poses carry no roll (5-DOF)
        self._history: dict[float, np.ndarray] = {}   # estimates at interval starts

    def observe(self, stamp: float, pose: np.ndarray) -> None:
        """Take one tracked tip pose; old or malformed ones are ignored."""
        if pose.shape != (4, 4) or not math.isfinite(stamp) or stamp <= self.last_tip_stamp:
            return
        self.last_tip_stamp = stamp
        if np.all(np.isfinite(pose)):
            self.tips.append((stamp, pose))

    def issued_for(self, cmd: IntervalCommand | None) -> Issued | None:
        """Return the record of an issued command (by its seq), None if not found."""
        if cmd is None:
            return None
        for issued in reversed(self.issued[-64:]):
            if issued.cmd.seq == cmd.seq and abs(issued.cmd.stamp - cmd.stamp) <= _EPS_T:
                return issued
        return None

    def max_age(self, now: float, tip=None) -> float:
        """
        Return how old the newest tracked data may be at `now` [s].

        The configured age (a few sample periods) plus the tracker's latency as measured:
        the median age of the newest pose over the recent updates, up to 0.5 s. Samples
        keep their acquisition stamps, so a late sample is used where it was taken and
        carried to now by the commanded motion.
        """
        if tip is not None and math.isfinite(float(tip.stamp)):
            self._ages.append(max(now - float(tip.stamp), 0.0))
            del self._ages[:-25]
        latency = float(np.median(self._ages)) if self._ages else 0.0
        return self._max_age + min(latency, 0.5)

    def forget_before(self, t: float) -> None:
        """Drop tracked poses older than t [s]."""
        self.tips = [s for s in self.tips if s[0] >= t]

    def _ended(self, now: float) -> Issued | None:
        """Return the newest issued command that has ended by `now`."""
        for issued in reversed(self.issued):
            if issued.cmd.stamp + issued.cmd.duration <= now + _EPS_T:
                return issued
        return None

    def update(self, now: float, tip, still: Callable[[float], float]
               ) -> tuple[np.ndarray, bool]:
        """
        Return the tip pose estimated at `now` and whether the newest tracked pose is good.

        :param tip: the newest TipMeasurement (or None)
        :param still: the still phases' curvature at a duty cycle [1/m], which the
            commanded motion is carried with
        """
        ended = self._ended(now)
        depth = ended.depth_after if ended else 0.0
        roll = ended.roll_after if ended else 0.0
        self.depth_now, self.roll_now = depth, roll
        nominal = self.shaft.pose(depth, roll)
        fresh = (tip is not None and math.isfinite(float(tip.stamp))
                 and float(tip.stamp) >= now - self.max_age(now, tip)
                 and np.all(np.isfinite(np.asarray(tip.pose, dtype=float))))
        run = self.run
        if run is None or not run.covers(now) or self.estimate is None:
            if fresh:
                # Outside a run the needle moves at most one retraction step per interval.
                allowed = self._cfg.jump + self._retract_step
                fresh = bool(np.linalg.norm(np.asarray(tip.pose)[:3, 3] - nominal[:3, 3])
                             <= allowed)
            return nominal, fresh
        t_prev, prior_anchor = self.estimate
        tau = max(run.start, min(now - self._cfg.smoothing_window_s, t_prev))
        commands = []
        for issued in reversed(self.issued):
            if issued.cmd.stamp + issued.cmd.duration <= tau + _EPS_T or \
                    issued.cmd.stamp < run.start - _EPS_T:
                break
            if issued.cmd.stamp < now - _EPS_T:
                commands.append(issued)
        commands.reverse()
        samples = [(s, p) for s, p in self.tips if max(tau, run.start) + _EPS_T < s
                   <= now + _EPS_T]
        stamps = np.array([now, t_prev] + [s for s, _ in samples])
        nominal_poses = self._nominal(commands, stamps, still)
        x_now, x_prev = nominal_poses[0], nominal_poses[1]
        prior = prior_anchor @ inverse_pose(x_prev) @ x_now
        if not samples:
            estimate = prior
            bad_latest = False
        else:
            stamps = stamps[2:]
            measured = np.array([p for _, p in samples])
            carry = inverse_pose(nominal_poses[2:]) @ x_now   # sample -> now
            estimate, kept = self._combine(prior, measured, carry)
            bad_latest = tip is not None and not kept[np.argmax(stamps)] and \
                abs(stamps.max() - float(tip.stamp)) <= _EPS_T
        if self._planar:
            estimate = planarize(estimate)
        self.estimate = (now, estimate)
        estimate = self._observe_bending(now)
        return estimate, fresh and not bad_latest

    def _observe_bending(self, now: float) -> np.ndarray:
        """
        Give the bending directions of the insertions that ended to the torsion observer.

        Only axis-only (5-DOF) tracking needs it: a 6-DOF tracker's roll is fused directly.
        A correction of the modelled tip roll turns the estimate and every later roll.
        """
        estimate = self.estimate[1]
        self._history[round(now, 6)] = estimate.copy()
        for key in [k for k in self._history if k < now - 8.0]:
            del self._history[key]
        for issued in self.issued[-8:]:
            cmd = issued.cmd
            end = cmd.stamp + cmd.duration
            if issued.observed or cmd.kind != 'insert' or end > now + _EPS_T:
                continue
            if self.last_tip_stamp < end - 0.1 and now < end + cmd.duration - _EPS_T:
                continue          # its last samples are still on their way (latency)
            issued.observed = True
            start = self._history.get(round(cmd.stamp, 6))
            samples = [(s, p) for s, p in self.tips if cmd.stamp + _EPS_T < s <= end + _EPS_T]
            if start is None or len(samples) < 5 or not self.axis_only:
                continue
            before = self.torsion.offset(self.depth_now)
            frame = start[:3, :3] @ rot_z(issued.turn)
            stamps = np.array([s for s, _ in samples])
            axes = np.array([p[:3, 2] for _, p in samples])
            error, variance, bend = bending_roll_error(
                axes, cmd.length * (stamps - cmd.stamp) / cmd.duration, frame, self._sigma_o)
            if bend < self.torsion.config.min_bend:
                continue
            self.torsion.observe(error, variance, issued.depth_before, issued.sigma)
            correction = self.torsion.offset(self.depth_now) - before
            if abs(correction) > 0.0:
                estimate = estimate @ turn(correction)
                self.estimate = (now, estimate)
                self._history[round(now, 6)] = estimate.copy()
                for later in self.issued:
                    later.roll_after += correction
                self.roll_now += correction
        return estimate

    def _combine(self, prior: np.ndarray, measured: np.ndarray, carry: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
        """Average carried measurements with the prior; return the pose and the kept mask."""
        offset = np.einsum('nji,nj->ni', carry[:, :3, :3], carry[:, :3, 3])  # R_T^T p_T
        position = measured[:, :3, 3] + np.einsum('ij,nj->ni', prior[:3, :3], offset)
        centre = np.median(position, axis=0)
        measured_r = measured[:, :3, :3]
        roll_free = axis_only(measured_r)
        self.axis_only = bool(roll_free[-1])
        if roll_free.any():
            # No roll in these: take their axis, and the roll of the prior carried back.
            back = prior[:3, :3] @ np.swapaxes(carry[roll_free, :3, :3], -1, -2)
            measured_r = measured_r.copy()
            measured_r[roll_free] = aligned(back, measured_r[roll_free, :, 2])
        rotations = measured_r @ carry[:, :3, :3]
        # Gate rotations around their own robust mean, not the prior: the prior may be off.
        mean = project_rotations(np.median(rotations, axis=0))
        cos = (np.einsum('nij,ij->n', rotations, mean) - 1.0) / 2.0
        kept = (np.linalg.norm(position - centre, axis=1) <= self._cfg.jump) & (
            cos > math.cos(self._cfg.max_rotation_jump))
        if not kept.any():
            return prior, kept
        w_o = 1.0 / self._sigma_o ** 2
        w_r = 1.0 / self._cfg.prior_orientation_std ** 2
        rotation = project_rotations(w_o * rotations[kept].sum(axis=0) + w_r * prior[:3, :3])
        position = measured[kept, :3, 3] + np.einsum('ij,nj->ni', rotation, offset[kept])
        w_p = 1.0 / self._sigma_p ** 2
        w_q = 1.0 / self._cfg.prior_position_std ** 2
        mean = (w_p * position.sum(axis=0) + w_q * prior[:3, 3]) / (w_p * kept.sum() + w_q)
        return make_pose(rotation, mean), kept

    def _nominal(self, commands: list[Issued], stamps: np.ndarray,
                 still: Callable[[float], float]) -> np.ndarray:
        """
        Return the commanded motion's poses at stamps relative to the first command's start.

        Insertions are the duty-cycled motion at kappa_max after the bevel rotation (spinning
        turns the tip frame); holds do not move. A stamp at a command's start is the pose
        before it (the previous interval's end).
        """
        out = np.broadcast_to(np.eye(4), stamps.shape + (4, 4)).copy()
        if not commands:
            return out
        cumulative = np.eye(4)
        first = commands[0].cmd.stamp
        for issued in commands:
            cmd = issued.cmd
            end = cmd.stamp + cmd.duration
            inside = (stamps > cmd.stamp + _EPS_T) & (stamps <= end + _EPS_T)
            if cmd.kind == 'insert':
                turned = cumulative @ turn(issued.turn)
                motion = interval_motion(issued.phases, still(cmd.alpha),
                                         np.append(stamps[inside] - cmd.stamp, cmd.duration))
                out[inside] = turned @ motion[:-1]
                cumulative = turned @ motion[-1]
            elif inside.any():
                out[inside] = cumulative
            out[stamps > end + _EPS_T] = cumulative
        out[stamps <= first + _EPS_T] = np.eye(4)
        return out
