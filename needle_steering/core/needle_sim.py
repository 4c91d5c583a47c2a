"""
The needle in tissue: the simulation truth of the closed loop (thesis Fig. 5.1, 5.3).

Per interval the insertion device turns the base of the needle by phi, then inserts with
duty-cycled spinning (section 3.4.2, eqs. 3.15-3.16): the truth integrates the v/omega profile
of `kinematics.interval_profile` itself, phase by phase. Spinning phases go straight (the
omega >> v limit of eq. 3.16, one full turn of the base each); still phases bend at the true
curvature

    kappa0 (1 + kappa0_error) * tissue.scale_at(z) * (1 + N(0, kappa_noise)) * (1 - alpha)^(p - 1)

with z the tip's depth at each instant (a still phase that crosses a layer boundary is split
there) and p the world's duty_cycle_power: over an interval, whose still phases are the
fraction 1 - alpha of it, the path bends on average at kappa (1 - alpha)^p (docs/world.md; the
short still phases of a fast duty cycle do not develop the full curvature). The noise factor
is drawn once per insertion interval and the base rotation gets N(0, phi_noise), the thesis'
"randomly manipulated kappa_model and phi_model" (5.3, Fig. 5.4), in that order: phi, kappa.
Retraction pulls the tip back along the very path it cut (4.3.1).

Torsion (`world.torsion_backlash_deg_per_cm`, Reed, Okamura and Cowan). The tip's roll follows
the base's with backlash b = backlash x inserted depth: kept as the lag = base - tip roll, a
base rotation adds to the lag and the lag is then held within [-b, b]; while the base turns
at omega the lag is clip(lag0 + omega tau, -b(tau), b(tau)), which is exact for every
motion the device makes (spinning while inserting, a still base while retracting). So a
duty-cycle spin leaves the tip b behind the base, a retraction pulls the lag in, and the needle
out of the tissue has no lag. The base's rotations (the device's encoder) are the commanded
phi; the per-interval phi noise is a drift of the drive the tip follows. Without backlash the
tip roll is the drive's, as before.

The shaft is kept as pieces (straight or circular, eq. 5.5) whose frames were stored with the
tip roll at their creation; the frame at depth d is the stored one turned by the tip roll
applied since, so retracting and reinserting needs no re-integration.

The controller's model of the same motion is core.tip_estimation's `interval_motion`; the
truth does not use it.

Nothing but the tracker may read this object: it is the truth.
"""

from __future__ import annotations

import math

import numpy as np

from .anatomy import Anatomy
from .datatypes import AppliedInterval, Event, IntervalCommand
from .entry_choice import is_entry_point
from .kinematics import arc_transform, interval_profile, make_pose, rot_z
from .multi_target import entry_pose

# Spacing of the path samples kept for plots and of the workspace test of a new piece [m].
_SAMPLE_STEP = 2e-4
# Depths within this of 0 are out of the tissue [m] (sums of commanded lengths round).
_DEPTH_TOL = 1e-9


def _turn(angle: np.ndarray | float) -> np.ndarray:
    """Return rigid transforms (..., 4, 4) turning about the tip's z axis by `angle` [rad]."""
    angle = np.asarray(angle, dtype=float)
    return make_pose(rot_z(angle), np.zeros(angle.shape + (3,)))


class NeedleInTissue:
    """
    The simulated needle, tissue and anatomy: commands in, true motion out.

    Time is passed in with each command (its stamp); nothing reads a clock. Hard limits: the
    workspace box (an insertion that would leave it stops at the boundary), the maximum
    insertion depth along the needle, the maximum speed (length per duration). Commands whose
    `seq` is not above the last executed one are refused and reported as a hold.
    """

    def __init__(self, scene, rng: np.random.Generator, max_depth: float | None = None,
                 max_speed: float = 0.02, anatomy: Anatomy | None = None) -> None:
        """
        Create the needle at the scene's entry, out of the tissue.

        :param scene: a core.scene.Scene with its world (not a preoperative scene)
        :param rng: the source of the tissue's perturbations
        :param max_depth: largest insertion depth along the needle [m]; None: no limit
            beyond the workspace
        :param max_speed: largest insertion or retraction speed [m/s]
        :param anatomy: the run's true anatomy; None: Anatomy(scene.world, 0)
        :raises ValueError: for a scene without its world
        """
        if scene.world is None:
            raise ValueError('NeedleInTissue needs the whole scene, not its preoperative part')
        self._scene = scene
        self._world = scene.world
        self._tissue = scene.world.tissue
        self._anatomy = Anatomy(scene.world) if anatomy is None else anatomy
        self._rng = rng
        self._backlash = self._world.backlash_per_m   # [rad/m]
        self._max_depth = math.inf if max_depth is None else float(max_depth)
        self._max_speed = float(max_speed)
        self._base = entry_pose(scene)     # entry frame, stored at roll 0
        self._base_roll = 0.0
        self._roll = 0.0                   # the tip's roll so far [rad]
        self._drive = 0.0                  # the roll the tip follows: encoder + drift [rad]
        self._lag = 0.0                    # drive - tip roll [rad], within the backlash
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
        # time, and its roll segments (start time, duration, omega, lag at start, depth at
        # start, speed) for the tip roll within it.
        self._t0 = -math.inf
        self._duration = 0.0
        self._d0 = 0.0
        self._speed = 0.0
        self._t_stop = -math.inf
        self._segments: list[tuple[float, float, float, float, float, float]] = []

    # -- state ----------------------------------------------------------------------------------

    @property
    def world(self):
        """The world this needle lives in (core.world.World)."""
        return self._world

    @property
    def anatomy(self) -> Anatomy:
        """The run's true anatomy."""
        return self._anatomy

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
    def tip_lag(self) -> float:
        """How far the tip roll trails the drive after the latest interval [rad]."""
        return self._lag

    @property
    def insertion_length(self) -> float:
        """True forward length cut so far [m] (insertions only)."""
        return self._insertion_length

    @property
    def true_kappa_history(self) -> np.ndarray:
        """Return (K, 2) rows [interval start stamp [s], true natural curvature [1/m]]."""
        return np.array(self._kappa_history, dtype=float).reshape(-1, 2)

    def targets_at(self, t: float | np.ndarray) -> np.ndarray:
        """
        Return the true target positions at time(s) t [s], pushed by the needle.

        :param t: scalar or (T,), each >= the latest interval's start
        :returns: (n, 3) or (T, n, 3) [m], scene order
        """
        if self._world.deformation.target_push <= 0.0:
            return self._anatomy.target_positions(t)
        return self._anatomy.target_positions(t, self.pose_at(t), self._depths_at(t) > 0.0)

    def obstacles_at(self, t: float):
        """Return the true obstacles at time t [s] (a core.scene.ObstacleSet)."""
        return self._anatomy.obstacle_set(t)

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

    @property
    def entry(self) -> np.ndarray:
        """The entry point the needle enters (or entered) the tissue at, (3,) [m]."""
        return self._base[:3, 3].copy()

    def aim_problem(self, rotation: np.ndarray, position: np.ndarray | None = None) -> str:
        """Return why `aim(rotation, position)` would be refused ('' when it would not)."""
        rotation = np.asarray(rotation, dtype=float)
        if self._depth > 0.0:
            return f'the needle is in the tissue ({self._depth * 1e3:.3f} mm deep)'
        if rotation.shape != (3, 3) or not np.all(np.isfinite(rotation)) or \
                not np.allclose(rotation.T @ rotation, np.eye(3), atol=1e-6):
            return 'the orientation is not a rotation'
        if position is not None and not is_entry_point(self._scene, position):
            return ('the position is not an entry point of the scene (its entry, candidates '
                    'or region)')
        return ''

    def aim(self, rotation: np.ndarray, position: np.ndarray | None = None) -> bool:
        """
        Orient the needle, and move it to an entry point, before it enters the tissue.

        The insertion device points the needle guide (thesis 5.2: the planner chooses the
        entry orientation R0) and, with entry candidates or a region (scene.md), moves it to
        the entry point of the next insertion. Refused while the needle is in the tissue (it
        must be fully retracted to move) and for a point that is no entry point.

        :param rotation: (3, 3) tip orientation in `world`
        :param position: (3,) the entry point [m]; None: where the needle is
        :returns: whether the needle was aimed
        """
        if self.aim_problem(rotation, position):
            return False
        where = self._base[:3, 3] if position is None else np.asarray(position, dtype=float)
        self._base = make_pose(np.asarray(rotation, dtype=float), where)
        self._base_roll = self._roll
        self._s0, self._len, self._kappa = np.zeros(0), np.zeros(0), np.zeros(0)
        self._frames, self._piece_roll = np.zeros((0, 4, 4)), np.zeros(0)
        return True

    def move_entry(self, stamp: float, rotation: np.ndarray,
                   position: np.ndarray | None = None) -> Event:
        """
        Aim (and move) the needle as the device's typed entry command says; return its event.

        'entry_set' (the entry point and direction the next insertion starts with) or
        'entry_refused' (with the reason and the depth), the device's log on needle/events.
        """
        problem = self.aim_problem(rotation, position)
        if problem or not self.aim(rotation, position):
            return Event('entry_refused', float(stamp), None,
                         {'reason': problem or 'refused', 'depth_m': float(self._depth)})
        return Event('entry_set', float(stamp), None,
                     {'position_m': [float(v) for v in self._base[:3, 3]],
                      'direction': [float(v) for v in self._base[:3, 2]]})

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
        self._d0, self._speed, self._t_stop, self._segments = (self._depth, 0.0, self._t0, [])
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
            self._segments = [(self._t0, duration, 0.0, self._lag, self._depth, self._speed)]
            self._depth = max(self._depth - length, 0.0)
            self._extend_path = False
            if self._backlash > 0.0:
                self._set_lag(self._lag_at(self._t_stop))
            return AppliedInterval(command.stamp, command.duration, 'retract', length, 0.0, 0.0,
                                   self._depth, command.seq)
        alpha = float(np.clip(command.alpha, 0.0, 1.0))
        length = min(length, max(self._max_depth - self._depth, 0.0))
        executed = self._insert(length, alpha, float(command.phi), duration)
        return AppliedInterval(command.stamp, command.duration, 'insert', executed,
                               float(command.phi), alpha, self._depth, command.seq)

    def _set_lag(self, lag: float) -> None:
        """Set the tip's lag behind the drive, and the tip roll with it."""
        self._lag = float(lag)
        self._roll = self._drive - self._lag

    def _insert(self, length: float, alpha: float, phi: float, duration: float) -> float:
        """Cut the interval's pieces, stopping at the workspace boundary; return the length."""
        self._truncate(self._depth)
        tip = self._pose_at_depth(np.array([self._depth]))[0]
        # Thesis 5.3: the bevel rotation and the curvature of each interval are perturbed.
        phi_true = phi + self._rng.normal(0.0, self._tissue.phi_noise)
        scale = self._tissue.scale_at(float(tip[2, 3]))
        noise = 1.0 + self._rng.normal(0.0, self._tissue.kappa_noise)
        kappa_true = max(self._world.kappa0 * scale * noise, 0.0)
        self._kappa_history.append((self._t0, kappa_true))
        # Still phases bend at kappa (1 - alpha)^(p - 1): on average kappa (1 - alpha)^p.
        duty = 1.0 if self._world.duty_cycle_power == 1.0 else \
            (1.0 - alpha) ** (self._world.duty_cycle_power - 1.0)

        def curvature(layer_scale: float) -> float:
            return max(self._world.kappa0 * layer_scale * noise, 0.0) * duty

        lag_before = self._lag
        self._drive += phi_true
        b0 = self._backlash * self._depth
        self._set_lag(_clip_lag(self._lag + phi_true, b0))
        # The tip turns with the drive, less what the backlash takes up.
        tip_turn = phi_true if self._lag == lag_before else phi_true - (self._lag - lag_before)
        phases = [p for p in interval_profile(max(length, 0.0), alpha, 0.0, duration)
                  if p.duration > 0.0]
        self._speed = length / duration
        self._t_stop = self._t0 + duration
        # The tip's roll through the interval, phase by phase.
        t, depth, lag = self._t0, self._depth, self._lag
        lags = []
        for phase in phases:
            omega = phase.omega if phase.spinning else 0.0
            self._segments.append((t, phase.duration, omega, lag, depth, phase.v))
            lags.append(lag)
            depth += phase.v * phase.duration
            t += phase.duration
            if omega != 0.0:
                lag = _clip_lag(lag + omega * phase.duration, self._backlash * depth)
        if length <= 0.0:
            self._set_lag(lag)
            return 0.0
        frame = tip @ _turn(tip_turn)
        depth = self._depth
        pieces = []
        for phase, lag_start, next_lag in zip(phases, lags, lags[1:] + [lag]):
            piece = phase.v * phase.duration
            if piece <= 0.0:
                continue
            roll = self._drive - lag_start
            if phase.spinning:
                pieces.append((depth, piece, 0.0, frame, roll))
                frame = frame @ arc_transform(piece, 0.0, 0.0)
            else:
                for s0, part, kappa, start in self._still_pieces(depth, piece, curvature,
                                                                 frame):
                    pieces.append((s0, part, kappa, start, roll))
                    frame = start @ arc_transform(part, kappa, 0.0)
            depth += piece
            if next_lag != lag_start:
                frame = frame @ _turn(lag_start - next_lag)  # the tip trails the spin
        executed = self._clip_to_workspace(pieces)
        if executed < length:
            self._t_stop = self._t0 + executed / self._speed
            lag = self._lag_at(self._t_stop)
        self._set_lag(lag)
        self._depth += executed
        self._insertion_length += executed
        self._record_path(pieces, executed)
        return executed

    def _still_pieces(self, s0: float, length: float, curvature_in,
                      frame: np.ndarray) -> list:
        """
        Return a still phase's arcs, split where the tip enters another tissue layer.

        :param curvature_in: the phase's curvature [1/m] as a function of the layer scale
        :returns: (start depth, length, curvature, start frame) per arc
        """
        tissue = self._tissue
        scale = tissue.scale_at(float(frame[2, 3]))
        if not tissue.kappa_layers:
            return [(s0, length, curvature_in(scale), frame)]
        out = []
        while length > 0.0:
            curvature = curvature_in(scale)
            n = max(2, int(math.ceil(length / _SAMPLE_STEP)) + 1)
            s = np.linspace(0.0, length, n)
            z = (frame @ arc_transform(s, curvature, 0.0))[:, 2, 3]
            changed = np.asarray(tissue.scale_at(z)) != scale
            if not changed.any():
                out.append((s0, length, curvature, frame))
                break
            first = int(np.argmax(changed))
            lo, hi = s[first - 1], s[first]
            for _ in range(50):
                mid = 0.5 * (lo + hi)
                z_mid = (frame @ arc_transform(mid, curvature, 0.0))[2, 3]
                lo, hi = (mid, hi) if tissue.scale_at(float(z_mid)) == scale else (lo, mid)
            if hi <= 0.0 or hi >= length:
                out.append((s0, length, curvature, frame))
                break
            out.append((s0, hi, curvature, frame))
            frame = frame @ arc_transform(hi, curvature, 0.0)
            s0, length = s0 + hi, length - hi
            scale = tissue.scale_at(float(frame[2, 3]))
        return out

    def _clip_to_workspace(self, pieces: list) -> float:
        """Append pieces up to the first point outside the workspace; return their length."""
        workspace = self._scene.workspace
        executed = 0.0
        for s0, length, curvature, frame, roll in pieces:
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
                    self._append_piece(s0, lo, curvature, frame, roll)
                return executed + lo
            self._append_piece(s0, length, curvature, frame, roll)
            executed += length
        return executed

    def _append_piece(self, s0: float, length: float, curvature: float,
                      frame: np.ndarray, roll: float) -> None:
        self._s0 = np.append(self._s0, s0)
        self._len = np.append(self._len, length)
        self._kappa = np.append(self._kappa, curvature)
        self._frames = np.concatenate([self._frames, frame[None]])
        self._piece_roll = np.append(self._piece_roll, roll)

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

    def _depths_at(self, t: np.ndarray) -> np.ndarray:
        """Return the tip's depth at times in the latest interval or after it, (n,) [m]."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        if self._speed == 0.0 or not np.isfinite(self._t0):
            return np.full(t.shape, self._depth)
        moving = np.minimum(t, self._t_stop) - self._t0
        return np.clip(self._d0 + self._speed * np.maximum(moving, 0.0),
                       min(self._d0, self._depth), max(self._d0, self._depth))

    def _lag_at(self, t: float) -> float:
        """Return the tip's lag behind the drive at time t of the latest interval [rad]."""
        lag = self._lag
        for start, duration, omega, lag0, depth0, v in self._segments:
            if t < start:
                break
            tau = min(t - start, duration)
            lag = _clip_lag(lag0 + omega * tau, self._backlash * max(depth0 + v * tau, 0.0))
        return lag

    def _roll_offsets(self, t: np.ndarray) -> np.ndarray:
        """
        Return the tip roll at times t of the latest interval minus its roll at the end, (n,).

        A spinning phase turns the drive at omega (whole turns: only the part in progress
        counts) and the tip follows with its lag; after the motion ends the offset is 0.
        """
        out = np.zeros(t.shape)
        for start, duration, omega, lag0, depth0, v in self._segments:
            inside = (t >= start) & (t < start + duration) & (t < self._t_stop)
            if not inside.any():
                continue
            tau = t[inside] - start
            if self._backlash > 0.0:
                lag = np.clip(lag0 + omega * tau, -self._backlash * np.maximum(depth0 + v * tau,
                                                                               0.0),
                              self._backlash * np.maximum(depth0 + v * tau, 0.0))
                out[inside] = omega * tau - lag + self._lag
            elif omega != 0.0:
                out[inside] = omega * tau
        return out

    def pose_at(self, t: float | np.ndarray) -> np.ndarray:
        """
        Return the true tip pose at times in the latest interval or after it.

        The depth moves at the interval's constant speed until the motion ends; during a
        spinning phase the tip frame turns about its tangent, behind the base by its lag. At
        the interval's start stamp the bevel rotation has already been applied.

        :param t: stamp(s) [s], each >= the latest interval's start
        :returns: (4, 4) for a scalar, else (n, 4, 4)
        :raises ValueError: for a time before the latest interval
        """
        scalar = np.ndim(t) == 0
        t = np.atleast_1d(np.asarray(t, dtype=float))
        if np.any(t < self._t0 - 1e-9):
            raise ValueError('pose_at: time before the interval being executed')
        poses = self._pose_at_depth(self._depths_at(t))
        if self._segments:
            spin = self._roll_offsets(t)
            if np.any(spin != 0.0):
                poses = poses @ _turn(spin)
        return poses[0] if scalar else poses


def _clip_lag(lag: float, backlash: float) -> float:
    """Return the lag held within [-backlash, backlash] [rad]."""
    return min(max(lag, -backlash), backlash)
