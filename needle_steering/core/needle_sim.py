"""
The needle in tissue: the simulation truth of the closed loop (thesis Fig. 5.1, 5.3).

Per interval the insertion device turns the bevel by phi, then inserts with duty-cycled
spinning (section 3.4.2, eqs. 3.15-3.16, `kinematics.interval_profile`): spinning phases go
straight (the omega >> v limit of eq. 3.16, one full turn each so the bevel comes back), the
still phases bend at the tissue's true natural curvature. That curvature is
kappa0 * tissue.scale_at(tip z) * (1 + N(0, kappa_noise)), drawn once per interval, and the
bevel rotation gets N(0, phi_noise): the thesis' "randomly manipulated kappa_model and
phi_model" (5.3, Fig. 5.4). Retraction pulls the tip back along the very path it cut (4.3.1).

The needle is torsionally stiff: a bevel rotation turns every frame of the shaft about its own
tangent and leaves the shape alone. The shaft is kept as pieces (straight or circular, eq. 5.5)
whose frames were stored with the shaft roll at their creation; the frame at depth d is the
stored one turned by the roll applied since, so retracting and reinserting needs no
re-integration.

Nothing but the tracker may read this object: it is the truth.
"""

from __future__ import annotations

import math

import numpy as np

from .datatypes import AppliedInterval, IntervalCommand
from .kinematics import arc_transform, interval_profile, make_pose, Phase, rot_z
from .multi_target import entry_pose

# Spacing of the path samples kept for plots and of the workspace test of a new piece [m].
_SAMPLE_STEP = 2e-4
# Depths within this of 0 are out of the tissue [m] (sums of commanded lengths round).
_DEPTH_TOL = 1e-9


def _turn(angle: np.ndarray | float) -> np.ndarray:
    """Return rigid transforms (..., 4, 4) turning about the tip's z axis by `angle` [rad]."""
    angle = np.asarray(angle, dtype=float)
    return make_pose(rot_z(angle), np.zeros(angle.shape + (3,)))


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
    local = arc_transform(speed[k] * tau, kappa[k], 0.0) @ _turn(omega[k] * tau)
    out = at_start[k] @ local
    out[t >= starts[-1]] = at_start[-1]
    return out


class NeedleInTissue:
    """
    The simulated needle, tissue and anatomy: commands in, true motion out.

    Time is passed in with each command (its stamp); nothing reads a clock. Hard limits: the
    workspace box (an insertion that would leave it stops at the boundary), the maximum
    insertion depth along the needle, the maximum speed (length per duration). Commands whose
    `seq` is not above the last executed one are refused and reported as a hold.
    """

    def __init__(self, scene, rng: np.random.Generator, max_depth: float | None = None,
                 max_speed: float = 0.02) -> None:
        """
        Create the needle at the scene's entry, out of the tissue.

        :param scene: a core.scene.Scene
        :param rng: the source of the tissue's perturbations
        :param max_depth: largest insertion depth along the needle [m]; None: no limit
            beyond the workspace
        :param max_speed: largest insertion or retraction speed [m/s]
        """
        self._scene = scene
        self._rng = rng
        self._max_depth = math.inf if max_depth is None else float(max_depth)
        self._max_speed = float(max_speed)
        self._base = entry_pose(scene)     # entry frame, stored at roll 0
        self._base_roll = 0.0
        self._roll = 0.0                   # total shaft roll applied so far [rad]
        # Shaft pieces from the entry: start depth, length, curvature, start frame, roll then.
        self._s0 = np.zeros(0)
        self._len = np.zeros(0)
        self._kappa = np.zeros(0)
        self._frames = np.zeros((0, 4, 4))
        self._piece_roll = np.zeros(0)
        self._depth = 0.0
        self._last_seq: int | None = None
        self._insertion_length = 0.0
        self._kappa_history: list[tuple[float, float]] = []
        self._paths: list[list[np.ndarray]] = []
        self._extend_path = False
        # The interval being executed: start, duration, start depth, signed speed, motion end
        # time, duty-cycle profile (spin angles).
        self._t0 = -math.inf
        self._duration = 0.0
        self._d0 = 0.0
        self._speed = 0.0
        self._t_stop = -math.inf
        self._phases: list[Phase] = []

    # -- state ----------------------------------------------------------------------------------

    @property
    def depth(self) -> float:
        """Insertion depth of the tip along the needle [m] after the latest interval."""
        return self._depth

    @property
    def motion(self) -> tuple[float, float, float]:
        """
        The latest interval's motion as the device's encoders see it: (start, stop, speed).

        The insertion axis moves at `speed` [m/s] (negative: retracting) from `start` until
        `stop` [s] (earlier than the interval's end when the workspace stopped it); the
        duty-cycle spins run on the same schedule until `stop`.
        """
        return self._t0, self._t_stop, self._speed

    @property
    def tip_pose(self) -> np.ndarray:
        """True tip pose (4, 4) at the end of the latest interval."""
        return self._pose_at_depth(np.array([self._depth]))[0]

    @property
    def insertion_length(self) -> float:
        """True forward length cut so far [m] (insertions only)."""
        return self._insertion_length

    @property
    def true_kappa_history(self) -> np.ndarray:
        """Return (K, 2) rows [interval start stamp [s], true natural curvature [1/m]]."""
        return np.array(self._kappa_history, dtype=float).reshape(-1, 2)

    def targets_at(self, t: float) -> np.ndarray:
        """Return the true target positions at time t [s], (n, 3) [m], scene order."""
        return self._scene.target_positions(t)

    def obstacles_at(self, t: float):
        """Return the true obstacles at time t [s] (a core.scene.ObstacleSet)."""
        return self._scene.obstacles_at(t)

    def path_points(self) -> np.ndarray:
        """
        Return the true path of every cut, for plots.

        :returns: (N, 3) positions [m]; each run of insertions without retraction in between
            is one polyline, polylines are separated by a row of NaN
        """
        rows: list[np.ndarray] = []
        for path in self._paths:
            if rows:
                rows.append(np.full((1, 3), np.nan))
            rows.append(np.concatenate(path))
        return np.concatenate(rows) if rows else np.zeros((0, 3))

    # -- motion ---------------------------------------------------------------------------------

    def aim(self, rotation: np.ndarray) -> bool:
        """
        Orient the needle at the entry point before it enters the tissue.

        The insertion device points the needle guide (thesis 5.2: the planner chooses the
        entry orientation R0). Refused while the needle is in the tissue.

        :param rotation: (3, 3) tip orientation in `world`
        :returns: whether the needle was aimed
        """
        rotation = np.asarray(rotation, dtype=float)
        if self._depth > 0.0 or rotation.shape != (3, 3) or not np.all(np.isfinite(rotation)):
            return False
        if not np.allclose(rotation.T @ rotation, np.eye(3), atol=1e-6):
            return False
        self._base = make_pose(rotation, self._scene.entry_position)
        self._base_roll = self._roll
        self._s0, self._len, self._kappa = np.zeros(0), np.zeros(0), np.zeros(0)
        self._frames, self._piece_roll = np.zeros((0, 4, 4)), np.zeros(0)
        return True

    def execute(self, command: IntervalCommand) -> AppliedInterval:
        """
        Execute one interval [stamp, stamp + duration] and report what was done.

        :param command: the interval's command
        :returns: the applied interval (kind 'hold' when refused)
        """
        duration = float(command.duration)
        refused = (not (duration > 0.0 and math.isfinite(duration))
                   or command.kind not in ('insert', 'retract', 'hold')
                   or not (command.length >= 0.0 and math.isfinite(command.length))
                   or not (math.isfinite(command.phi) and math.isfinite(command.alpha))
                   or (self._last_seq is not None and command.seq <= self._last_seq))
        self._t0, self._duration = float(command.stamp), max(duration, 0.0)
        self._d0, self._speed, self._t_stop, self._phases = self._depth, 0.0, self._t0, []
        if refused or command.kind == 'hold':
            if not refused:
                self._last_seq = command.seq
            return AppliedInterval(command.stamp, command.duration, 'hold', 0.0, 0.0, 0.0,
                                   self._depth, command.seq)
        self._last_seq = command.seq
        length = min(float(command.length), self._max_speed * duration)
        if command.kind == 'retract':
            length = min(length, self._depth)
            if self._depth - length <= _DEPTH_TOL:
                length = self._depth   # fully out: no sliver of depth from rounding
            self._speed = -length / duration
            self._t_stop = self._t0 + duration
            self._depth = max(self._depth - length, 0.0)
            self._extend_path = False
            return AppliedInterval(command.stamp, command.duration, 'retract', length, 0.0, 0.0,
                                   self._depth, command.seq)
        alpha = float(np.clip(command.alpha, 0.0, 1.0))
        length = min(length, max(self._max_depth - self._depth, 0.0))
        executed = self._insert(length, alpha, float(command.phi), duration)
        return AppliedInterval(command.stamp, command.duration, 'insert', executed,
                               float(command.phi), alpha, self._depth, command.seq)

    def _insert(self, length: float, alpha: float, phi: float, duration: float) -> float:
        """Cut the interval's pieces, stopping at the workspace boundary; return the length."""
        self._truncate(self._depth)
        tip = self._pose_at_depth(np.array([self._depth]))[0]
        # Thesis 5.3: the bevel rotation and the curvature of each interval are perturbed.
        phi_true = phi + self._rng.normal(0.0, self._scene.tissue.phi_noise)
        scale = self._scene.tissue.scale_at(float(tip[2, 3]))
        kappa_true = self._scene.kappa0 * scale * (
            1.0 + self._rng.normal(0.0, self._scene.tissue.kappa_noise))
        kappa_true = max(kappa_true, 0.0)
        self._kappa_history.append((self._t0, kappa_true))
        self._roll += phi_true
        self._phases = [p for p in interval_profile(max(length, 0.0), alpha, 0.0, duration)
                        if p.duration > 0.0]
        self._speed = length / duration
        self._t_stop = self._t0 + duration
        if length <= 0.0:
            return 0.0
        frame = tip @ _turn(phi_true)
        depth = self._depth
        pieces = []
        for phase in self._phases:
            piece = phase.v * phase.duration
            if piece <= 0.0:
                continue
            curvature = 0.0 if phase.spinning else kappa_true
            pieces.append((depth, piece, curvature, frame))
            frame = frame @ arc_transform(piece, curvature, 0.0)
            depth += piece
        executed = self._clip_to_workspace(pieces)
        if executed < length:
            self._t_stop = self._t0 + executed / self._speed
        self._depth += executed
        self._insertion_length += executed
        self._record_path(pieces, executed)
        return executed

    def _clip_to_workspace(self, pieces: list) -> float:
        """Append pieces up to the first point outside the workspace; return their length."""
        workspace = self._scene.workspace
        executed = 0.0
        for s0, length, curvature, frame in pieces:
            n = max(2, int(math.ceil(length / _SAMPLE_STEP)) + 1)
            s = np.linspace(0.0, length, n)
            points = (frame @ arc_transform(s, curvature, 0.0))[:, :3, 3]
            inside = workspace.contains(points)
            if not inside.all():
                # Bisect between the last sample inside and the first outside.
                first = int(np.argmin(inside))
                lo, hi = s[max(first - 1, 0)], s[first]
                for _ in range(40):
                    mid = 0.5 * (lo + hi)
                    p = (frame @ arc_transform(mid, curvature, 0.0))[:3, 3]
                    lo, hi = (mid, hi) if workspace.contains(p[None])[0] else (lo, mid)
                if lo > 0.0:
                    self._append_piece(s0, lo, curvature, frame)
                return executed + lo
            self._append_piece(s0, length, curvature, frame)
            executed += length
        return executed

    def _append_piece(self, s0: float, length: float, curvature: float,
                      frame: np.ndarray) -> None:
        self._s0 = np.append(self._s0, s0)
        self._len = np.append(self._len, length)
        self._kappa = np.append(self._kappa, curvature)
        self._frames = np.concatenate([self._frames, frame[None]])
        self._piece_roll = np.append(self._piece_roll, self._roll)

    def _truncate(self, depth: float) -> None:
        """Forget the shaft beyond `depth`: a new insertion cuts a new branch from there."""
        keep = self._s0 < depth
        self._s0, self._len, self._kappa = self._s0[keep], self._len[keep], self._kappa[keep]
        self._frames, self._piece_roll = self._frames[keep], self._piece_roll[keep]
        if self._len.size:
            self._len[-1] = min(self._len[-1], depth - self._s0[-1])

    def _record_path(self, pieces: list, executed: float) -> None:
        """Keep sampled true positions of the newly cut path, for plots."""
        if not self._extend_path or not self._paths:
            self._paths.append([self._pose_at_depth(np.array([self._depth - executed]))[0]
                                [None, :3, 3]])
        self._extend_path = True
        end = self._depth
        start = end - executed
        if executed > 0.0:
            n = max(2, int(math.ceil(executed / (2.5 * _SAMPLE_STEP))) + 1)
            depths = np.linspace(start, end, n)[1:]
            self._paths[-1].append(self._pose_at_depth(depths)[:, :3, 3])

    def _pose_at_depth(self, depths: np.ndarray) -> np.ndarray:
        """Return the current shaft's frames at depths (n,) [m], (n, 4, 4)."""
        depths = np.asarray(depths, dtype=float)
        if self._s0.size == 0:
            return np.broadcast_to(self._base @ _turn(self._roll - self._base_roll),
                                   depths.shape + (4, 4)).copy()
        i = np.clip(np.searchsorted(self._s0, depths, side='right') - 1, 0, self._s0.size - 1)
        s = np.clip(depths - self._s0[i], 0.0, self._len[i])
        local = arc_transform(s, self._kappa[i], 0.0)
        return self._frames[i] @ local @ _turn(self._roll - self._piece_roll[i])

    def pose_at(self, t: float | np.ndarray) -> np.ndarray:
        """
        Return the true tip pose at times in the latest interval or after it.

        The depth moves at the interval's constant speed until the motion ends; during a
        spinning phase the tip frame turns about its tangent. At the interval's start stamp
        the bevel rotation has already been applied.

        :param t: stamp(s) [s], each >= the latest interval's start
        :returns: (4, 4) for a scalar, else (n, 4, 4)
        :raises ValueError: for a time before the latest interval
        """
        scalar = np.ndim(t) == 0
        t = np.atleast_1d(np.asarray(t, dtype=float))
        if np.any(t < self._t0 - 1e-9):
            raise ValueError('pose_at: time before the interval being executed')
        if self._speed == 0.0 or not np.isfinite(self._t0):
            depths = np.full(t.shape, self._depth)
        else:
            moving = np.minimum(t, self._t_stop) - self._t0
            depths = np.clip(self._d0 + self._speed * np.maximum(moving, 0.0),
                             min(self._d0, self._depth), max(self._d0, self._depth))
        poses = self._pose_at_depth(depths)
        if self._phases:
            spin = np.where(t < self._t_stop, spin_angle(self._phases, t - self._t0), 0.0)
            if np.any(spin != 0.0):
                poses = poses @ _turn(spin)
        return poses[0] if scalar else poses
