"""
Intraoperative replanning procedure: the controller of the closed loop (thesis 5.3, 5.4).

Every interval Delta_k the device executes the command planned during Delta_{k-1} while this
object plans Delta_{k+1} (5.3) from

- X_nest, the tip pose predicted at the end of the interval in flight: the tip pose estimated
  from the latest tracked poses, moved by the command in flight with the latest kappa_max;
- the targets' positions predicted for the moment the tip will get there, and the obstacles,
  from the tracked anatomy;
- kappa_max from the curvature estimator (appendix B).

It runs the whole MT-RRT_3D procedure (5.4) on these current positions: the farthest target
first (ST-IRRT from the entry, entry orientation chosen like the preoperative planner, the
trunk among the forest's shortest paths that leaves the least to insert for the others), then
retraction to the retraction states of the executed trunk, reinsertion to the closest
collision-free reachable target, the second level along that branch (S_r2), and a new trunk
when the entry is reached with targets left; finally a full retraction. `sequential` is the
traditional practice: one full insertion and retraction per target, in scene order. Before
the first insertion the anatomy is watched for `warmup_s` (two breathing periods: see the
target motion below).

Each insertion interval re-plans from X_nest to the target's position predicted for the
arrival instant, which an insertion fixes when it starts (re-deciding it every interval lets
it toggle by one interval, and the aimed position by millimetres: the targets move up to
3 mm/s); the remaining intervals share the remaining length. The path is the shortest one to
a point, turn-then-straight: it reaches what a single arc reaches and does its turning
first, so the approach is straight and every bending direction is left for corrections. A
trunk keeps the shape it was chosen for until its last `approach_length`. When obstacles
block the direct paths: the previous plan re-anchored, the single arc and ST-IRRT within the
time budget, the shortest (in free tissue ST-IRRT cannot beat the turn-then-straight path,
so it is grown only for blocked paths). When nothing reaches the target (noise close to it,
a target breathing into an obstacle's shadow) the previous plan is followed while it is
clear and ends near the target; otherwise the approach is given up and the target tried
later (after `max_attempts` only by a trunk of its own, given up after
`max_entry_failures` of those). Only the first part is executed: one arc (bevel rotation
phi of the plan's first arc, duty cycle alpha = 1 - kappa_arc / kappa, section 3.4). The last
interval inserts exactly the single arc to the target (aimed off by what the duty cycle's
straight spins miss), so that the tip stops at the target at the interval's end; at that
moment `target_reached` is declared if the estimated tip is within `reach_fraction` of the
target radius of the estimated target, else the target is missed and tried again later.

Curvature. kappa_max estimates lag the tissue by several intervals and miss by 15 % at depth
band changes (biopsy-3d-7-moving), and an under-steered turn cannot always be made up while
an over-steered one can. So duty cycles come from kappa_low, a low quantile of the recent
estimates (the softer band just left); plans use kappa_plan = kappa_low (1 - r), the reserve
r twice the relative spread of the recent estimates within `reserve_bounds` (3 % in the
homogeneous scene, up to 20 % in the banded one), and new branches count on 10 % less per
earlier miss of their target; corrections may use up to `kappa_reserve` of the estimate,
and the final interval's duty cycle comes from the estimate itself (nothing corrects it).

The tip pose estimate. One tracked pose has 0.2 mm noise per axis (0.35 mm in 3D), as much
as the targeting error allowed, so the estimate is a smoother over the last
`smoothing_window_s` of the current insertion run: every tracked pose is carried to now
through the commanded motion (duty-cycled at the latest kappa_max; the spinning turns the
measured bevel) and averaged, rotations first (chordal mean),
then positions with that rotation, together with the previous estimate carried the same
way as a prior. 25 poses give 0.04 mm per axis; carrying them over 5 mm with a 10 % kappa
error moves them by l^2 dkappa / 2 = 0.02 mm. Poses far (`jump`) from the robust median of
the carried ones are dropped; when the newest tracked pose is missing, NaN, old or such a
jump, no command is issued on it: the next interval is a hold.

Target motion. Each target's (and obstacle's) tracked position is fitted over the last
`history_s` with a constant velocity plus a sinusoid whose period is searched (breathing),
chosen over the line by BIC once two periods have been seen; a line after 10 s, before that
the latest position. Mean (p95) error of the position predicted 2 s ahead, 0.2 mm tracker
noise at 25 Hz, all targets, 5 seeds, from 15 s to 60 s:

    scene                      hold latest       line             sinusoid + line (this)
    biopsy-3d-7-moving         3.71 (5.79) mm    2.12 (3.30) mm   0.038 (0.076) mm
    homogeneous-3d-5-moving    0.151 (0.257) mm  0.029 (0.056) mm 0.029 (0.056) mm

1 s and 5 s ahead: 0.037 and 0.042 mm (biopsy). Before the 5 s breathing is identified
(about 10 s) the latest position is held: 3.7 mm mean error 2 s ahead; extrapolating a line
or a sinusoid fitted to part of a cycle did worse (up to 7 mm).

Messages in, messages out: tracked poses and anatomy go in through `observe_tip`,
`observe_anatomy` (any rate) and `update` (once per interval, with the clock's time), which
returns the next command and the events. The random generator is passed in. The device is
told where to point the needle before an insertion from the entry by an 'entry_aim' event
(extra 'rotation': the 3x3 tip orientation), since an interval command only turns the bevel.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
import math
import time

import numpy as np

from .datatypes import AnatomyMeasurement, Event, IntervalCommand, TipMeasurement
from .kinematics import (arc_local_position, arc_points, arc_to_point, arc_transform,
                         duty_cycle_for_curvature, interval_profile, make_pose,
                         planar_rotation, reachable, rot_z)
from .multi_target import entry_pose, retraction_states
from .needle_sim import interval_motion
from .rrt import PathArc, Problem, RRTConfig, single_arcs, st_rrt
from .scene import Obstacle, ObstacleSet
from .validity import ArcChecker

_EPS_T = 1e-6   # [s] stamps closer than this are the same instant
_EPS_D = 1e-7   # [m] depths closer than this are the same depth
_TAKE_BACK = 16  # commands back that not_executed looks (a replanner late by many intervals)


@dataclass(frozen=True)
class ProcedureConfig:
    """
    Parameters of the replanning procedure.

    :param speed: insertion speed v [m/s]; an interval inserts v Delta
    :param retract_speed: retraction speed [m/s]; None: `speed`
    :param budget_s: ST-IRRT time budget per interval [s]; None: 0.25 Delta
    :param kappa_memory_s: kappa_max estimates of this last time span [s] give kappa_low
        and the spread
    :param kappa_quantile: kappa_low is the lower of the estimate and this quantile of the
        kept ones
    :param reserve_bounds: bounds of the fraction of kappa_low plans keep in reserve
    :param reserve_gain: the reserve is this many relative standard deviations of the kept
        estimates
    :param kappa_reserve: corrections and final approaches may use up to this fraction of
        the estimate
    :param final_stretch: the last interval may insert up to this many v Delta
    :param goal_radius: goal region of the replanning ST-IRRT [m]; its connect-to-goal aims
        at the target's centre
    :param rrt: forest of each interval's ST-IRRT and of a new branch
    :param entry_rrt: forest of an insertion from the entry (its trunk candidates)
    :param rrt_retry_s: an interval's ST-IRRT that found nothing is not run again for this
        long [s]
    :param retry_factor: iteration multiplier of the second try from the entry
    :param trunk_candidates: shortest forest paths scored as the trunk (multi)
    :param retraction_spacing: distance between retraction states along the path [m]
    :param approach_length: a trunk's last arc keeps its shape until this much is left [m]
    :param final_zone: this close (path length) a re-plan that finds no arc keeps the
        previous plan [m]
    :param smoothing_window_s: tracked poses older than this are not averaged [s]
    :param position_noise: the tracker's position noise per axis [m]; None: the scene's
    :param orientation_noise: the tracker's orientation noise per axis [rad]
    :param prior_position_std: weight of the carried previous estimate, as a std [m]
    :param prior_orientation_std: the same for its orientation [rad]
    :param max_age_s: the newest tracked data must be this recent [s]; None: 3 samples
    :param jump: a tracked position this far from the robust fit is an outlier [m]
    :param max_rotation_jump: a tracked orientation this far from the robust mean is an
        outlier [rad]
    :param max_attempts: a target missed or aborted this often is left to a trunk of its own
    :param max_entry_failures: a target is given up when this many insertions of it from
        the entry missed or were aborted
    :param reach_fraction: a target is declared reached when the estimated tip ends within
        this fraction of the scene's target radius of the estimated target (the estimates
        err by about 0.1 mm: this keeps the true error within the radius); else it is
        missed and tried again
    :param motion_model: 'auto' (sinusoid + line when it pays), 'linear' or 'constant'
    :param warmup_s: the anatomy is watched this long before the first insertion [s]: two
        periods of a 5 s breathing, the least from which it is predicted (held positions of
        targets breathing by +-3 mm miss by 3.7 mm on average)
    :param history_s: anatomy history used by the motion fits [s]
    :param collision_step: spacing of the fine obstacle check [m]
    :param plan_clearance: new paths keep this much more than the safety margin from
        obstacles [m] (paths being followed, the margin)
    """

    speed: float = 0.005
    retract_speed: float | None = None
    budget_s: float | None = None
    kappa_memory_s: float = 30.0
    kappa_quantile: float = 0.1
    reserve_bounds: tuple[float, float] = (0.03, 0.2)
    reserve_gain: float = 2.0
    kappa_reserve: float = 0.95
    final_stretch: float = 1.25
    goal_radius: float = 2e-4
    rrt: RRTConfig = RRTConfig(trees=16, max_iterations=100, quorum=0.5, goal_fraction=0.0)
    entry_rrt: RRTConfig = RRTConfig(trees=64, max_iterations=200, quorum=0.75,
                                     goal_fraction=0.0)
    rrt_retry_s: float = 1.0
    retry_factor: int = 3
    trunk_candidates: int = 32
    retraction_spacing: float = 0.005
    approach_length: float = 0.02
    final_zone: float = 0.006
    smoothing_window_s: float = 1.0
    position_noise: float | None = None
    orientation_noise: float = math.radians(1.0)
    prior_position_std: float = 1e-4
    prior_orientation_std: float = math.radians(2.0)
    max_age_s: float | None = None
    jump: float = 0.003
    max_rotation_jump: float = math.radians(20.0)
    max_attempts: int = 3
    max_entry_failures: int = 2
    reach_fraction: float = 0.6
    motion_model: str = 'auto'
    warmup_s: float = 10.0
    history_s: float = 30.0
    collision_step: float = 5e-4
    plan_clearance: float = 2.5e-4


# --- Motion of tracked points -----------------------------------------------------------------

class MotionPredictor:
    """
    Predict tracked points (targets, obstacle centres) from their measurement history.

    Least squares over bins of `bin_s` of the last `history_s`: per point a line c + v t plus,
    when it pays (BIC) and `cycles` periods are in the data, a sinusoid a sin(w t) +
    b cos(w t) whose w is searched on a grid of periods from `min_period_s` to the span / 1.2
    and refined; the search is redone when the span has grown by a quarter or every 5 s. The
    line is used after `line_after_s` of data, before that the latest position; a trend is
    not extrapolated further ahead than the data reach back (a short history's slope is
    mostly the curve of a motion not yet seen whole).
    """

    def __init__(self, model: str = 'auto', history_s: float = 30.0, bin_s: float = 0.2,
                 min_period_s: float = 1.0, line_after_s: float = 10.0,
                 cycles: float = 2.0) -> None:
        """
        Create an empty predictor.

        :param model: 'auto', 'linear' or 'constant'
        """
        if model not in ('auto', 'linear', 'constant'):
            raise ValueError(f'unknown motion model {model!r}')
        self._model = model
        self._history = float(history_s)
        self._bin = float(bin_s)
        self._min_period = float(min_period_s)
        self._line_after = float(line_after_s)
        self._cycles = float(cycles)
        self._t: list[float] = []
        self._p: list[np.ndarray] = []
        self._fit: tuple | None = None
        self._fitted_at = -math.inf
        self._cache: dict[float, np.ndarray] = {}
        self._omega: np.ndarray | None = None
        self._searched_at = -math.inf
        self._searched_span = 0.0

    @property
    def count(self) -> int:
        """Number of measurements kept."""
        return len(self._t)

    @property
    def latest_stamp(self) -> float:
        """Stamp of the newest measurement [s] (-inf when none)."""
        return self._t[-1] if self._t else -math.inf

    @property
    def span(self) -> float:
        """Time covered by the measurements kept [s]."""
        return self._t[-1] - self._t[0] if self._t else 0.0

    def add(self, stamp: float, points: np.ndarray) -> None:
        """Add one measurement of all points, (n, 3) [m]; older or non-finite ones are dropped."""
        points = np.asarray(points, dtype=float)
        if not (math.isfinite(stamp) and np.all(np.isfinite(points))):
            return
        if self._t and (stamp <= self._t[-1] or points.shape != self._p[-1].shape):
            return
        self._t.append(float(stamp))
        self._p.append(points.reshape(-1, 3).copy())
        while self._t[0] < stamp - self._history - self._bin:
            self._t.pop(0)
            self._p.pop(0)
        # Refit once per bin: a fit on data a fraction of a bin old predicts the same.
        if self._fit is None or stamp >= self._fitted_at + self._bin:
            self._fit = None
            self._cache = {}

    def predict(self, t: float) -> np.ndarray:
        """Return the points predicted at time t [s], (n, 3) [m]."""
        if not self._t:
            raise ValueError('no measurements')
        t = float(t)
        if t not in self._cache:
            self._cache[t] = self._predict(t)
        return self._cache[t].copy()

    def _predict(self, t: float) -> np.ndarray:
        if self._fit is None:
            self._fit = self._fit_history()
            self._fitted_at = self._t[-1]
        t_ref, latest, line, sinusoid, use, span = self._fit
        if line is None or span < self._line_after and not np.any(use):
            return latest.copy()
        tau = t - t_ref
        # Trends are not extrapolated further ahead than the data reach back.
        drift = min(tau, span)
        out = line[0] + line[1] * drift if span >= self._line_after else latest.copy()
        if sinusoid is not None and np.any(use):
            omega, coef = sinusoid
            basis = np.stack([np.ones_like(omega), np.full_like(omega, drift),
                              np.sin(omega * tau), np.cos(omega * tau)], axis=1)
            fitted = np.einsum('nk,nkd->nd', basis, coef)
            out = np.where(use[:, None], fitted, out)
        return out

    def _bins(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t = np.array(self._t)
        p = np.array(self._p)
        index = np.floor((t - t[0]) / self._bin).astype(np.int64)
        starts = np.flatnonzero(np.r_[True, np.diff(index) > 0])
        counts = np.diff(np.r_[starts, t.size]).astype(float)
        tb = np.add.reduceat(t, starts) / counts
        pb = np.add.reduceat(p.reshape(t.size, -1), starts, axis=0) / counts[:, None]
        return tb, pb.reshape(tb.size, -1, 3), counts

    def _fit_history(self) -> tuple:
        tb, pb, w = self._bins()
        t_ref = tb[-1]
        tau = tb - t_ref
        span = float(tb[-1] - tb[0])
        recent = tau >= -self._bin
        latest = np.einsum('b,bnd->nd', w[recent], pb[recent]) / w[recent].sum()
        n = pb.shape[1]
        if tb.size < 4 or self._model == 'constant':
            return t_ref, latest, None, None, np.zeros(n, bool), span
        pts = pb.transpose(1, 0, 2)                                 # (n, B, 3)
        lin = np.stack([np.ones_like(tau), tau], axis=1)            # (B, 2)
        line, rss_line = _weighted_lsq(lin, pts, w)
        line = line.transpose(1, 0, 2)                              # (2, n, 3)
        if self._model == 'linear' or span < 1.5 * self._min_period:
            return t_ref, latest, line, None, np.zeros(n, bool), span
        if (self._omega is None or tb[-1] - self._searched_at
                >= min(5.0, 0.25 * self._searched_span)):
            self._omega = self._search_omega(lin, tau, pts, w, span)
            self._searched_at, self._searched_span = tb[-1], span
        omega = self._omega
        design = np.concatenate([np.broadcast_to(lin, (n,) + lin.shape),
                                 np.sin(omega[:, None] * tau)[..., None],
                                 np.cos(omega[:, None] * tau)[..., None]], axis=-1)
        coef, rss = _weighted_lsq(design, pts, w)
        m = 3 * tb.size
        with np.errstate(divide='ignore'):
            bic_line = m * np.log(np.maximum(rss_line, 1e-300) / m) + 6 * np.log(m)
            bic_sine = m * np.log(np.maximum(rss, 1e-300) / m) + 13 * np.log(m)
        use = (bic_sine < bic_line) & (self._cycles * 2.0 * np.pi / omega <= span)
        return t_ref, latest, line, (omega, coef), use, span

    def _search_omega(self, lin: np.ndarray, tau: np.ndarray, pts: np.ndarray, w: np.ndarray,
                      span: float) -> np.ndarray:
        """
        Return the best angular frequency per point [rad/s]: a grid, then two finer ones.

        A frequency off by 0.5 % drifts the phase of a 5 s period by a tenth of a radian over
        a 30 s history, a third of a millimetre at the amplitudes of breathing.
        """
        omega = 2.0 * np.pi / np.geomspace(self._min_period, span / 1.2, 48)
        design = np.concatenate([np.broadcast_to(lin, (omega.size,) + lin.shape),
                                 np.sin(omega[:, None] * tau)[..., None],
                                 np.cos(omega[:, None] * tau)[..., None]], axis=-1)
        _, rss = _weighted_lsq(design[:, None], pts[None], w)          # (G, n)
        best = np.argmin(rss, axis=0)
        lo = omega[np.minimum(best + 1, omega.size - 1)]
        hi = omega[np.maximum(best - 1, 0)]
        rows = np.arange(pts.shape[0])
        for _ in range(2):
            fine = lo[:, None] + (hi - lo)[:, None] * np.linspace(0.0, 1.0, 17)   # (n, F)
            design = np.concatenate([np.broadcast_to(lin, fine.shape + lin.shape),
                                     np.sin(fine[..., None] * tau)[..., None],
                                     np.cos(fine[..., None] * tau)[..., None]], axis=-1)
            _, rss = _weighted_lsq(design, pts[:, None], w)            # (n, F)
            best = np.argmin(rss, axis=1)
            step = (hi - lo) / 16.0
            lo, hi = fine[rows, best] - step, fine[rows, best] + step
        return fine[rows, best]


def _weighted_lsq(design: np.ndarray, y: np.ndarray, w: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """
    Solve weighted least squares, batched.

    :param design: (..., B, k)
    :param y: (..., B, 3), broadcast against design's leading axes
    :param w: (B,) weights
    :returns: coefficients (..., k, 3) and the weighted residual sum of squares (...)
    """
    weighted = design * w[:, None]
    normal = np.swapaxes(weighted, -1, -2) @ design
    # A whisker of ridge keeps aliased designs (a period sampled at its own rate) solvable.
    k = normal.shape[-1]
    ridge = 1e-12 * np.trace(normal, axis1=-2, axis2=-1)[..., None, None] / k
    coef = np.linalg.solve(normal + ridge * np.eye(k), np.swapaxes(weighted, -1, -2) @ y)
    residual = y - design @ coef
    return coef, np.einsum('b,...bd->...', w, residual * residual)


# --- Geometry helpers -------------------------------------------------------------------------

def _project_rotations(m: np.ndarray) -> np.ndarray:
    """Return the rotations nearest to matrices (..., 3, 3) (polar decomposition)."""
    u, _, vt = np.linalg.svd(m)
    d = np.sign(np.linalg.det(u @ vt))
    u[..., :, -1] *= d[..., None]
    return u @ vt


def _inverse(pose: np.ndarray) -> np.ndarray:
    """Return inverses of rigid transforms (..., 4, 4)."""
    r = np.swapaxes(pose[..., :3, :3], -1, -2)
    return make_pose(r, -np.einsum('...ij,...j->...i', r, pose[..., :3, 3]))


def _turn(angle: np.ndarray | float) -> np.ndarray:
    """Return rigid transforms (..., 4, 4) turning about the tip's z axis by `angle` [rad]."""
    angle = np.asarray(angle, dtype=float)
    return make_pose(rot_z(angle), np.zeros(angle.shape + (3,)))


def _wrap(angle: float) -> float:
    return float(math.atan2(math.sin(angle), math.cos(angle)))


def _reference_point(obstacle: Obstacle) -> np.ndarray:
    """Return the point tracked for an obstacle's motion (centre), (3,) [m]."""
    if obstacle.kind == 'sphere':
        return np.array(obstacle.center, dtype=float)
    if obstacle.kind == 'box':
        lo, hi = np.asarray(obstacle.box_min), np.asarray(obstacle.box_max)
        finite = np.isfinite(lo) & np.isfinite(hi)
        return np.where(finite, 0.5 * (np.where(finite, lo, 0.0) + np.where(finite, hi, 0.0)),
                        0.0)
    vertices = np.asarray(obstacle.vertices)
    return np.concatenate([[0.0], vertices.mean(axis=0)])


def _translated(obstacle: Obstacle, delta: np.ndarray) -> Obstacle:
    """Return the obstacle moved by delta (3,) [m], as a static snapshot."""
    return Obstacle(
        obstacle.name, obstacle.kind,
        box_min=None if obstacle.box_min is None else obstacle.box_min + delta,
        box_max=None if obstacle.box_max is None else obstacle.box_max + delta,
        center=None if obstacle.center is None else obstacle.center + delta,
        radius=obstacle.radius,
        vertices=None if obstacle.vertices is None else obstacle.vertices + delta[1:])


def turn_then_straight(start: np.ndarray, goal: np.ndarray, kappa: float,
                       max_turn: float = 0.5 * np.pi, planar: bool = False) -> list | None:
    """
    Return the shortest path from a tip pose to a point: an arc of curvature kappa, then straight.

    It reaches exactly the points a single arc of curvature <= kappa reaches (those outside
    the turning circle, eq. 5.1) and is the shortest way there. In the bending plane (lateral
    a toward the point, forward b) the circle's centre is (R, 0), R = 1 / kappa; after
    turning by psi the tangent (sin psi, cos psi) points at the goal when
    (a - R) cos psi - b sin psi + R = 0.

    :param start: tip pose (4, 4)
    :param goal: point (3,) [m]
    :param kappa: curvature of the turn [1/m], > 0
    :param max_turn: largest turn [rad]
    :param planar: 2D scene (plane x = 0, phi in {0, pi})
    :returns: [(length [m], curvature [1/m], phi [rad]), ...] (the turn, then the straight
        part, either omitted when empty), or None when the goal is inside the turning circle,
        needs more than `max_turn` or is the start itself
    """
    local = start[:3, :3].T @ (np.asarray(goal, dtype=float) - start[:3, 3])
    if planar:
        a, phi = abs(local[1]), (math.pi if local[1] > 0.0 else 0.0)
    else:
        a, phi = math.hypot(local[0], local[1]), math.atan2(local[0], -local[1])
    b = float(local[2])
    radius = 1.0 / kappa
    if (a - radius) ** 2 + b * b < radius * radius:
        return None
    p, q = a - radius, -b
    base = math.atan2(q, p)
    spread = math.acos(max(-1.0, min(1.0, -radius / math.hypot(p, q))))
    best = None
    for psi in ((base + spread) % (2.0 * math.pi), (base - spread) % (2.0 * math.pi)):
        if psi > 2.0 * math.pi - 1e-9:
            psi = 0.0
        straight = ((a - radius * (1.0 - math.cos(psi))) * math.sin(psi)
                    + (b - radius * math.sin(psi)) * math.cos(psi))
        if straight >= -1e-9 and (best is None or psi < best[0]):
            best = (psi, max(straight, 0.0))
    if best is None or best[0] > max_turn + 1e-9:
        return None
    psi, straight = best
    arcs = [(radius * psi, kappa, phi)] if psi * radius > _EPS_D else []
    if straight > _EPS_D:
        arcs.append((straight, 0.0, 0.0 if arcs else phi))
    return arcs or None


# --- Internal records -------------------------------------------------------------------------

@dataclass
class _Issued:
    """A command this procedure issued, with its nominal effect."""

    cmd: IntervalCommand
    depth_after: float     # nominal insertion depth at its end [m]
    roll_after: float      # sum of commanded bevel rotations at its end [rad]
    phases: list = field(default_factory=list)   # duty-cycle profile (insert)


@dataclass
class _Run:
    """A run of insertions (and holds) without retraction: where smoothing applies."""

    start: float           # stamp of its first command [s]
    root: np.ndarray       # tip pose there, before that command (4, 4)
    depth: float           # insertion depth there [m]
    end: float | None = None   # stamp of the retraction that ends it [s]

    def covers(self, t: float) -> bool:
        """Whether tracked poses up to t belong to the run (after its start, until its end)."""
        return t > self.start + _EPS_T and (self.end is None or t <= self.end + _EPS_T)


@dataclass
class _Plan:
    """The remaining arcs of the latest plan, from `start`."""

    target: int
    trunk: bool
    start: np.ndarray                  # (4, 4)
    arcs: list                         # (length [m], curvature [1/m], phi [rad])


@dataclass
class _Goal:
    """What the script asked for: insert toward a target, or retract to a depth."""

    kind: str                          # 'insert' | 'retract'
    target: int = -1
    depth: float = 0.0
    from_entry: bool = False
    started: bool = False
    final_issued: bool = False
    arrival: float | None = None       # start of the final interval, once fixed [s]


class _Shaft:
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
            return frame @ _turn(roll_now - roll)
        # Between two estimates: the arc through the deeper one's position.
        i = int(np.searchsorted(depths, depth) - 1)
        i = min(max(i, 0), len(entries) - 2)
        (da, fa, ra), (db, fb, _) = entries[i], entries[i + 1]
        arc = arc_to_point(fa, fb[:3, 3])
        f = (depth - da) / max(db - da, _EPS_D)
        pose = fa @ arc_transform(float(arc.length) * f, float(arc.curvature), float(arc.phi))
        return pose @ _turn(-float(arc.phi)) @ _turn(roll_now - ra)


# --- The procedure ----------------------------------------------------------------------------

class ReplanningProcedure:
    """
    Replan every interval and issue the next interval's command (thesis 5.3, MT-RRT_3D).

    Never sees the truth: only tracked tip poses, tracked anatomy and kappa_max.
    """

    def __init__(self, scene, strategy: str = 'multi', rng: np.random.Generator | None = None,
                 delta: float = 1.0, budget_s: float | None = None,
                 config: ProcedureConfig | None = None) -> None:
        """
        Create the procedure for a scene (its geometry and the tracker's noise spec).

        :param scene: a core.scene.Scene (the procedure reads its workspace, entry, needle,
            target names and radius, safety margin and tracking spec, never its motions)
        :param strategy: 'multi' (MT-RRT_3D) or 'sequential'
        :param rng: random generator of the planners
        :param delta: interval Delta [s]
        :param budget_s: ST-IRRT budget per interval [s]; overrides the config's
        :param config: the remaining parameters
        """
        if strategy not in ('multi', 'sequential'):
            raise ValueError(f'unknown strategy {strategy!r}')
        if not (delta > 0.0 and math.isfinite(delta)):
            raise ValueError('delta must be positive')
        self._scene = scene
        self._strategy = strategy
        self._rng = np.random.default_rng() if rng is None else rng
        self._delta = float(delta)
        cfg = ProcedureConfig() if config is None else config
        self._cfg = cfg
        self._budget = (budget_s if budget_s is not None else
                        cfg.budget_s if cfg.budget_s is not None else 0.25 * self._delta)
        self._entry_budget = max(self._budget, 0.5 * self._delta)
        self._step = cfg.speed * self._delta
        self._retract_step = (cfg.retract_speed or cfg.speed) * self._delta
        noise = cfg.position_noise
        if noise is None:
            noise = scene.tracking.position_noise
        self._sigma_p = max(float(noise), 1e-5)
        self._sigma_o = max(float(cfg.orientation_noise), 1e-4)
        self._max_age = (cfg.max_age_s if cfg.max_age_s is not None
                         else 3.0 / scene.tracking.rate_hz + _EPS_T)
        self._planar = scene.planar
        self._names = scene.target_names()
        n = len(self._names)
        self._unvisited = set(range(n))
        self._attempts = np.zeros(n, dtype=int)
        self._entry_failures = np.zeros(n, dtype=int)
        self._targets = MotionPredictor(cfg.motion_model, cfg.history_s)
        self._obstacle_refs = MotionPredictor(cfg.motion_model, cfg.history_s)
        self._obstacles: tuple = tuple(o.at(0.0) for o in scene.obstacles)
        self._obstacle_ref_latest = np.array([_reference_point(o) for o in self._obstacles]
                                             ).reshape(-1, 3)
        self._tips: list[tuple[float, np.ndarray]] = []
        self._last_tip_stamp = -math.inf
        self._kappa = scene.kappa0
        self._kappa_history: list[float] = []
        self._kappa_stamps: list[float] = []
        self._issued: list[_Issued] = []
        self._seq = 0
        self._roll = 0.0
        self._depth_issued = 0.0
        self._run: _Run | None = None
        self._estimate: tuple[float, np.ndarray] | None = None
        self._shaft = _Shaft()
        self._shaft.reset(entry_pose(scene), 0.0)
        self._plan: _Plan | None = None
        self._display: tuple[np.ndarray, list] | None = None
        self._branches: list[list[np.ndarray]] = []
        self._goal: _Goal | None = None
        self._outcome: str | None = None
        self._script = (self._script_multi() if strategy == 'multi'
                        else self._script_sequential())
        self._script_done = False
        self._pending: tuple[int, float, bool] | None = None
        self._approach_depth = 0.0
        self._done = False
        self._issued_insert = False
        self._rrt_failed_at = -math.inf
        self._checker_cache: tuple[float, ArcChecker] | None = None
        self._x_nest = entry_pose(scene)
        self._depth_nest = 0.0
        self._roll_nest = 0.0
        self._t_next = 0.0
        self._events: list[Event] = []
        self.replan_latencies: list[float] = []

    # -- public state -------------------------------------------------------------------------

    @property
    def done(self) -> bool:
        """Whether the procedure has finished (every target reached or given up, retracted)."""
        return self._done

    @property
    def unvisited(self) -> list[str]:
        """Names of the targets not reached yet (and not given up)."""
        return [self._names[j] for j in sorted(self._unvisited)]

    def planned_path(self, step: float = 5e-4) -> np.ndarray:
        """
        Return the tip path of the latest plan, from the X_nest it was planned from.

        :param step: spacing of the points [m]
        :returns: (n, 3) [m]; empty when nothing is planned
        """
        if self._display is None:
            return np.zeros((0, 3))
        pose, arcs = self._display
        points = [pose[None, :3, 3]]
        for length, curvature, phi in arcs:
            n = max(2, int(math.ceil(length / step)) + 1)
            points.append(arc_points(pose, np.array(length), np.array(curvature),
                                     np.array(phi), n)[1:])
            pose = pose @ arc_transform(length, curvature, phi)
        return np.concatenate(points)

    def tree_segments(self) -> list[np.ndarray]:
        """Return the executed tree as estimated: one (m, 3) polyline [m] per branch."""
        return [np.array(b) for b in self._branches if len(b) >= 2]

    # -- messages in --------------------------------------------------------------------------

    def observe_tip(self, measurement: TipMeasurement) -> None:
        """Take one tracked tip pose (any rate); old or malformed ones are ignored."""
        if measurement is None:
            return
        pose = np.asarray(measurement.pose, dtype=float)
        stamp = float(measurement.stamp)
        if pose.shape != (4, 4) or not math.isfinite(stamp) or stamp <= self._last_tip_stamp:
            return
        self._last_tip_stamp = stamp
        if np.all(np.isfinite(pose)):
            self._tips.append((stamp, pose))

    def observe_anatomy(self, measurement: AnatomyMeasurement) -> None:
        """Take one tracked anatomy measurement (targets in scene order, obstacles)."""
        if measurement is None:
            return
        targets = np.asarray(measurement.targets, dtype=float).reshape(-1, 3)
        if targets.shape[0] != len(self._names):
            return
        self._targets.add(float(measurement.stamp), targets)
        obstacles = tuple(measurement.obstacles)
        if len(obstacles) == len(self._obstacles) and obstacles:
            refs = np.array([_reference_point(o) for o in obstacles])
            if np.all(np.isfinite(refs)):
                count = self._obstacle_refs.count
                self._obstacle_refs.add(float(measurement.stamp), refs)
                if self._obstacle_refs.count > count:
                    self._obstacles, self._obstacle_ref_latest = obstacles, refs

    def not_executed(self, stamp: float) -> IntervalCommand | None:
        """
        Take back the motion stamped `stamp`: the device did not execute it.

        A device refuses a command that comes after its interval began (a missed deadline) and
        holds instead; its joint state says so. From then on that interval counts as a hold:
        the needle's depth and roll, and those after it of the commands issued since, are
        what they are without it; a smoothing run it ended goes on; a final approach not yet
        verified is made again (its target is unvisited again). Later commands were planned
        from the wrong place: the next updates replan from the measured tip.

        :returns: the hold that replaces it (pass it as `update`'s in-flight command when it
            is that one), or None when no motion stamped `stamp` is among the last
            `_TAKE_BACK` issued
        """
        newest = len(self._issued) - 1
        index = next((i for i in range(newest, max(newest - _TAKE_BACK, -1), -1)
                      if abs(self._issued[i].cmd.stamp - stamp) <= _EPS_T), None)
        if index is None or self._issued[index].cmd.kind == 'hold':
            return None
        issued = self._issued[index]
        before = self._issued[index - 1] if index > 0 else None
        depth = before.depth_after if before else 0.0
        roll = before.roll_after if before else 0.0
        d_depth, d_roll = issued.depth_after - depth, issued.roll_after - roll
        hold = IntervalCommand(issued.cmd.stamp, issued.cmd.duration, 'hold', seq=issued.cmd.seq)
        self._issued[index] = _Issued(hold, depth, roll)
        for later in self._issued[index + 1:]:
            later.depth_after -= d_depth
            later.roll_after -= d_roll
        self._depth_issued -= d_depth
        self._roll -= d_roll
        if issued.cmd.kind == 'retract' and self._run is not None and \
                self._run.end is not None and abs(self._run.end - stamp) <= _EPS_T:
            self._run.end = None
        if self._pending is not None and abs(self._pending[1] - (stamp + self._delta)) <= _EPS_T:
            # Its final approach, not verified yet: approach the target again.
            j = self._pending[0]
            self._pending = None
            self._unvisited.add(j)
            if self._goal is not None and self._goal.target == j:
                self._goal.final_issued = False
                self._goal.arrival = None
        return hold

    # -- the interval step --------------------------------------------------------------------

    def update(self, now: float, tip: TipMeasurement | None, anatomy: AnatomyMeasurement | None,
               kappa_max: float, in_flight: IntervalCommand | None
               ) -> tuple[IntervalCommand, list[Event]]:
        """
        Plan the interval after the one in flight and return its command.

        :param now: the clock's time [s], the start of the interval in flight
        :param tip: the newest tracked tip pose
        :param anatomy: the newest tracked anatomy
        :param kappa_max: the curvature estimator's kappa_max [1/m]
        :param in_flight: the command being executed in [now, now + Delta), None if none
        :returns: the command for [now + Delta, now + 2 Delta) and the events of this step
        """
        t0 = time.perf_counter()
        now = float(now)
        self._events = []
        self.observe_tip(tip)
        self.observe_anatomy(anatomy)
        if kappa_max is not None and math.isfinite(kappa_max) and kappa_max > 0.0:
            self._kappa = float(kappa_max)
        self._kappa_history.append(self._kappa)
        self._kappa_stamps.append(now)
        while self._kappa_stamps[0] < now - self._cfg.kappa_memory_s:
            self._kappa_stamps.pop(0)
            self._kappa_history.pop(0)
        self._checker_cache = None
        self._t_next = now + self._delta
        self._tips = [s for s in self._tips
                      if s[0] >= now - 3.0 * max(self._cfg.smoothing_window_s, self._delta)]
        estimate, latest_ok = self._estimate_tip(now, tip)
        self._verify_reach(now, estimate)
        if self._done:
            command = self._issue_hold()
        elif not (latest_ok and self._anatomy_ok(now, anatomy)) or self._targets.count == 0:
            command = self._issue_hold()
        elif not self._issued_insert and self._targets.span < self._cfg.warmup_s - _EPS_T:
            # Watch the anatomy move before the first insertion (see `warmup_s`).
            command = self._issue_hold()
        else:
            self._predict_nest(estimate, in_flight, now)
            command = self._next_command(in_flight)
        self.replan_latencies.append(time.perf_counter() - t0)
        return command, self._events

    # -- estimation ---------------------------------------------------------------------------

    def _ended(self, now: float) -> _Issued | None:
        """Return the newest issued command that has ended by `now`."""
        for issued in reversed(self._issued):
            if issued.cmd.stamp + issued.cmd.duration <= now + _EPS_T:
                return issued
        return None

    def _estimate_tip(self, now: float, tip: TipMeasurement | None
                      ) -> tuple[np.ndarray, bool]:
        """Return the tip pose estimated at `now` and whether the newest tracked pose is good."""
        ended = self._ended(now)
        depth = ended.depth_after if ended else 0.0
        roll = ended.roll_after if ended else 0.0
        self._depth_now, self._roll_now = depth, roll
        nominal = self._shaft.pose(depth, roll)
        fresh = (tip is not None and math.isfinite(float(tip.stamp))
                 and float(tip.stamp) >= now - self._max_age
                 and np.all(np.isfinite(np.asarray(tip.pose, dtype=float))))
        run = self._run
        if run is None or not run.covers(now) or self._estimate is None:
            if fresh:
                # Outside a run the needle moves at most one retraction step per interval.
                allowed = self._cfg.jump + self._retract_step
                fresh = bool(np.linalg.norm(np.asarray(tip.pose)[:3, 3] - nominal[:3, 3])
                             <= allowed)
            return nominal, fresh
        t_prev, prior_anchor = self._estimate
        tau = max(run.start, min(now - self._cfg.smoothing_window_s, t_prev))
        commands = []
        for issued in reversed(self._issued):
            if issued.cmd.stamp + issued.cmd.duration <= tau + _EPS_T or \
                    issued.cmd.stamp < run.start - _EPS_T:
                break
            if issued.cmd.stamp < now - _EPS_T:
                commands.append(issued)
        commands.reverse()
        samples = [(s, p) for s, p in self._tips if max(tau, run.start) + _EPS_T < s
                   <= now + _EPS_T]
        stamps = np.array([now, t_prev] + [s for s, _ in samples])
        nominal_poses = self._nominal(commands, stamps)
        x_now, x_prev = nominal_poses[0], nominal_poses[1]
        prior = prior_anchor @ _inverse(x_prev) @ x_now
        if not samples:
            estimate = prior
            bad_latest = False
        else:
            stamps = stamps[2:]
            measured = np.array([p for _, p in samples])
            carry = _inverse(nominal_poses[2:]) @ x_now   # sample -> now
            estimate, kept = self._combine(prior, measured, carry)
            bad_latest = tip is not None and not kept[np.argmax(stamps)] and \
                abs(stamps.max() - float(tip.stamp)) <= _EPS_T
        if self._planar:
            estimate = self._planarize(estimate)
        self._estimate = (now, estimate)
        return estimate, fresh and not bad_latest

    def _combine(self, prior: np.ndarray, measured: np.ndarray, carry: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
        """Average carried measurements with the prior; return the pose and the kept mask."""
        offset = np.einsum('nji,nj->ni', carry[:, :3, :3], carry[:, :3, 3])  # R_T^T p_T
        position = measured[:, :3, 3] + np.einsum('ij,nj->ni', prior[:3, :3], offset)
        centre = np.median(position, axis=0)
        rotations = measured[:, :3, :3] @ carry[:, :3, :3]
        # Gate rotations around their own robust mean, not the prior: the prior may be off.
        mean = _project_rotations(np.median(rotations, axis=0))
        cos = (np.einsum('nij,ij->n', rotations, mean) - 1.0) / 2.0
        kept = (np.linalg.norm(position - centre, axis=1) <= self._cfg.jump) & (
            cos > math.cos(self._cfg.max_rotation_jump))
        if not kept.any():
            return prior, kept
        w_o = 1.0 / self._sigma_o ** 2
        w_r = 1.0 / self._cfg.prior_orientation_std ** 2
        rotation = _project_rotations(w_o * rotations[kept].sum(axis=0) + w_r * prior[:3, :3])
        position = measured[kept, :3, 3] + np.einsum('ij,nj->ni', rotation, offset[kept])
        w_p = 1.0 / self._sigma_p ** 2
        w_q = 1.0 / self._cfg.prior_position_std ** 2
        mean = (w_p * position.sum(axis=0) + w_q * prior[:3, 3]) / (w_p * kept.sum() + w_q)
        return make_pose(rotation, mean), kept

    def _nominal(self, commands: list[_Issued], stamps: np.ndarray) -> np.ndarray:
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
                turned = cumulative @ _turn(cmd.phi)
                motion = interval_motion(issued.phases, self._kappa,
                                         np.append(stamps[inside] - cmd.stamp, cmd.duration))
                out[inside] = turned @ motion[:-1]
                cumulative = turned @ motion[-1]
            elif inside.any():
                out[inside] = cumulative
            out[stamps > end + _EPS_T] = cumulative
        out[stamps <= first + _EPS_T] = np.eye(4)
        return out

    @staticmethod
    def _planarize(pose: np.ndarray) -> np.ndarray:
        """Return the pose projected on the plane x = 0 (2D scenes)."""
        tangent = pose[:3, 2]
        heading = math.atan2(tangent[1], tangent[2])
        return make_pose(planar_rotation(heading), np.array([0.0, pose[1, 3], pose[2, 3]]))

    def _anatomy_ok(self, now: float, anatomy: AnatomyMeasurement | None) -> bool:
        if anatomy is None or not float(anatomy.stamp) >= now - self._max_age:
            return False
        return bool(np.all(np.isfinite(np.asarray(anatomy.targets, dtype=float))))

    def _predict_nest(self, estimate: np.ndarray, in_flight: IntervalCommand | None,
                      now: float) -> None:
        """X_nest: the estimate moved by the command in flight with the latest kappa_max."""
        self._x_nest, self._depth_nest, self._roll_nest = (
            estimate, self._depth_now, self._roll_now)
        if self._run is not None and self._run.covers(now):
            self._shaft.record(self._depth_now, estimate, self._roll_now)
            self._branches[-1].append(estimate[:3, 3].copy())
        self._shaft.provisional = None
        if in_flight is None or in_flight.kind == 'hold':
            return
        if in_flight.kind == 'insert':
            self._x_nest = estimate @ _turn(in_flight.phi) @ self._motion(in_flight)
            if self._planar:
                self._x_nest = self._planarize(self._x_nest)
            self._depth_nest = self._depth_now + in_flight.length
            self._roll_nest = self._roll_now + in_flight.phi
            self._shaft.provisional = (self._depth_nest, self._x_nest, self._roll_nest)
        elif in_flight.kind == 'retract':
            self._depth_nest = max(self._depth_now - in_flight.length, 0.0)
            self._x_nest = self._shaft.pose(self._depth_nest, self._roll_now)

    def _motion(self, cmd: IntervalCommand) -> np.ndarray:
        """Return the duty-cycled motion of an insertion after its bevel rotation, (4, 4)."""
        phases = [p for p in interval_profile(cmd.length, float(np.clip(cmd.alpha, 0.0, 1.0)),
                                              0.0, cmd.duration) if p.duration > 0.0]
        return interval_motion(phases, self._kappa, np.array([cmd.duration]))[0]

    def _verify_reach(self, now: float, estimate: np.ndarray) -> None:
        """At the end of a final approach: declare the target reached, or missed."""
        if self._pending is None or now < self._pending[1] - _EPS_T:
            return
        j, end, from_entry = self._pending
        self._pending = None
        target = self._targets.predict(now)[j]
        error = float(np.linalg.norm(estimate[:3, 3] - target))
        if error <= self._cfg.reach_fraction * self._scene.target_radius:
            self._events.append(Event('target_reached', end, self._names[j],
                                      {'estimated_error_m': error}))
            return
        self._unvisited.add(j)
        self._failed(j, from_entry, 'missed', now)

    # -- commands -----------------------------------------------------------------------------

    def _issue(self, kind: str, length: float = 0.0, phi: float = 0.0,
               alpha: float = 0.0) -> IntervalCommand:
        self._seq += 1
        cmd = IntervalCommand(self._t_next, self._delta, kind, float(length), _wrap(phi),
                              float(alpha), self._seq)
        phases = []
        if kind == 'insert':
            self._issued_insert = True
            if self._run is None or self._run.end is not None:
                # A new branch from here: the shaft beyond is gone, its root is known.
                self._shaft.truncate(self._depth_nest)
                self._shaft.record(self._depth_nest, self._x_nest.copy(), self._roll_nest)
                self._run = _Run(self._t_next, self._x_nest.copy(), self._depth_nest)
                self._estimate = (self._t_next, self._x_nest.copy())
                self._branches.append([self._x_nest[:3, 3].copy()])
            self._depth_issued = self._depth_nest + cmd.length
            self._roll = self._roll_nest + cmd.phi
            phases = [p for p in interval_profile(cmd.length, cmd.alpha, 0.0, cmd.duration)
                      if p.duration > 0.0]
        elif kind == 'retract':
            if self._run is not None and self._run.end is None:
                self._run.end = cmd.stamp
            self._depth_issued = self._depth_nest - cmd.length
            self._roll = self._roll_nest
        else:
            self._depth_issued, self._roll = self._depth_nest, self._roll_nest
        self._issued.append(_Issued(cmd, self._depth_issued, self._roll, phases))
        if len(self._issued) > 4096:
            self._issued = self._issued[-2048:]
        return cmd

    def _issue_hold(self) -> IntervalCommand:
        ended = self._issued[-1] if self._issued else None
        self._seq += 1
        cmd = IntervalCommand(self._t_next, self._delta, 'hold', seq=self._seq)
        depth = ended.depth_after if ended else 0.0
        roll = ended.roll_after if ended else 0.0
        self._issued.append(_Issued(cmd, depth, roll))
        return cmd

    def _next_command(self, in_flight: IntervalCommand | None) -> IntervalCommand:
        """Advance the script until a goal yields a command."""
        for _ in range(64 + 8 * len(self._names)):
            if self._goal is None:
                if self._script_done:
                    break
                try:
                    self._goal = self._script.send(self._outcome)
                except StopIteration:
                    self._script_done = True
                    break
                self._outcome = None
            command = self._goal_step(self._goal)
            if command is not None:
                return command
            self._goal = None
        moving = in_flight is not None and in_flight.kind != 'hold'
        if self._script_done and not moving and self._depth_nest <= _EPS_D and not self._done:
            self._done = True
            self._events.append(Event('procedure_done', self._t_next - self._delta))
        return self._issue_hold()

    def _goal_step(self, goal: _Goal) -> IntervalCommand | None:
        """Return the goal's next command, or None with `_outcome` set when it is complete."""
        if goal.kind == 'retract':
            remaining = self._depth_nest - goal.depth
            if remaining <= _EPS_D:
                self._outcome = 'done'
                return None
            return self._issue('retract', min(self._retract_step, remaining))
        if goal.final_issued:
            self._outcome = 'approach'
            return None
        first = not goal.started
        goal.started = True
        if first:
            command = self._start_insertion(goal)
        else:
            command = self._insertion_step(goal)
        if command is None:
            self._plan = None
            if first and goal.from_entry:
                self._give_up(goal.target, 'no plan from the entry', self._t_next - self._delta)
            elif not first:
                self._failed(goal.target, goal.from_entry, 'aborted', self._t_next - self._delta)
            self._outcome = 'failed'
        return command

    def _failed(self, j: int, from_entry: bool, reason: str, stamp: float) -> None:
        """
        Count a missed or aborted approach of target j.

        After `max_attempts` failures new branches leave the target to a trunk of its own
        from the entry; it is given up only when `max_entry_failures` of those failed.
        """
        self._attempts[j] += 1
        if from_entry:
            self._entry_failures[j] += 1
            if self._entry_failures[j] >= self._cfg.max_entry_failures:
                self._give_up(j, reason, stamp)

    def _give_up(self, j: int, reason: str, stamp: float) -> None:
        self._unvisited.discard(j)
        self._events.append(Event('target_unreachable', stamp, self._names[j],
                                  {'reason': reason}))

    # -- planning -----------------------------------------------------------------------------

    def _checker(self, strict: bool = True) -> ArcChecker:
        """
        Return the arc checker with the obstacles predicted at the next interval's start.

        New paths keep `plan_clearance` more than the scene's safety margin from them; a
        path already followed (and a final approach) only the margin, so that a plan hugging
        an obstacle is not dropped for the noise of the next estimate.
        """
        if self._checker_cache is None:
            obstacles = self._obstacles
            if obstacles and self._obstacle_refs.count:
                refs = self._obstacle_refs.predict(self._t_next)
                obstacles = tuple(_translated(o, r - m) for o, r, m in
                                  zip(obstacles, refs, self._obstacle_ref_latest))
            obstacles = ObstacleSet(obstacles)
            margin = self._scene.safety_margin
            self._checker_cache = tuple(
                ArcChecker(obstacles, self._scene.workspace, m, self._cfg.collision_step)
                for m in (margin + self._cfg.plan_clearance, margin))
        return self._checker_cache[0 if strict else 1]

    def _kappa_low(self) -> float:
        """
        Return the curvature the tissue can be counted on for: duty cycles come from it.

        A low quantile of the recent kappa_max estimates: the tissue ahead may be the softer
        band just left, and an under-steered turn cannot always be made up while an
        over-steered one can (the plan straightens it out).
        """
        recent = np.quantile(self._kappa_history, self._cfg.kappa_quantile) \
            if self._kappa_history else self._kappa
        return min(self._kappa, float(recent))

    def _kappa_duty(self) -> float:
        return self._kappa_low()

    def _reserve(self) -> float:
        """
        Return the fraction of the curvature plans keep back for corrections.

        It grows with the spread of the recent estimates (twice their relative standard
        deviation, within `reserve_bounds`): a homogeneous tissue whose estimates agree keeps
        little back for reaching targets, a banded one more, so that a branch begun at the
        edge of what it can reach can still be steered when the tissue turns out softer.
        """
        history = np.array(self._kappa_history or [self._kappa])
        spread = float(np.std(history) / max(np.mean(history), 1e-12))
        lo, hi = self._cfg.reserve_bounds
        return min(max(self._cfg.reserve_gain * spread, lo), hi)

    def _kappa_plan(self) -> float:
        return self._kappa_low() * (1.0 - self._reserve())

    def _kappa_reach(self, j: int | None = None) -> float:
        """Curvature a new branch to target j may count on: each miss keeps 10 % more back."""
        attempts = 0 if j is None else int(self._attempts[j])
        return self._kappa_plan() * 0.9 ** attempts

    def _kappa_hi(self) -> float:
        # Corrections may use the whole of the low estimate, and up to the estimate's reserve.
        return max(self._kappa_low(), self._cfg.kappa_reserve * self._kappa)

    def _intervals_for(self, length: float) -> int:
        """Intervals needed to insert `length` [m], the last up to final_stretch v Delta."""
        return max(1, int(math.ceil(length / self._step - (self._cfg.final_stretch - 1.0)
                                    - 1e-9)))

    def _goal_at(self, j: int, length: float) -> np.ndarray:
        """Target j predicted when a path of `length` [m] from X_nest would reach it."""
        arrival = self._t_next + self._intervals_for(length) * self._delta
        return self._targets.predict(arrival)[j]

    def _problem(self, start: np.ndarray, goal: np.ndarray, kappa: float,
                 free: bool = False) -> Problem:
        return Problem(start, goal, self._cfg.goal_radius, kappa, self._checker(),
                       free_orientation=free, planar=self._planar,
                       max_turn=self._scene.max_turn)

    def _rrt(self, problem: Problem, config: RRTConfig, budget: float):
        return st_rrt(problem, replace(config, time_budget_s=budget), self._rng)

    def _chain_valid(self, start: np.ndarray, arcs: list, kappa: float,
                     strict: bool = True) -> bool:
        """Whether a chain of arcs from `start` is reachable at `kappa` and collision-free."""
        poses = [start]
        for length, curvature, phi in arcs[:-1]:
            poses.append(poses[-1] @ arc_transform(length, curvature, phi))
        a = np.array(arcs, dtype=float).reshape(-1, 3)
        if np.any(a[:, 1] > kappa * (1.0 + 1e-9)) or np.any(a[:, 0] < 0.0):
            return False
        moving = a[:, 0] > 0.0
        if not moving.any():
            return bool(self._checker(strict).points_valid(start[None, :3, 3])[0])
        return bool(self._checker(strict).arcs_valid(
            np.array(poses)[moving], a[moving, 0], a[moving, 1], a[moving, 2]).all())

    def _single(self, start: np.ndarray, goal: np.ndarray, kappa: float,
                strict: bool = True) -> list | None:
        """Return the single arc from a pose to a point, if reachable and collision-free."""
        arc = arc_to_point(start, goal, self._planar)
        if not (bool(reachable(arc, kappa, self._scene.max_turn)) and float(arc.length) > 0.0):
            return None
        arcs = [(float(arc.length), float(arc.curvature), float(arc.phi))]
        return arcs if self._chain_valid(start, arcs, kappa, strict) else None

    def _turn_then_straight(self, start: np.ndarray, goal: np.ndarray,
                            kappa: float) -> list | None:
        """Return the turn-then-straight path from a pose to a point, if collision-free."""
        arcs = turn_then_straight(start, goal, kappa, self._scene.max_turn, self._planar)
        return arcs if arcs is not None and self._chain_valid(start, arcs, kappa) else None

    def _repaired(self, goal: np.ndarray, kappa: float) -> list | None:
        """Return the previous plan's rest from X_nest, its last arc re-solved to the goal."""
        plan = self._plan
        if plan is None or not plan.arcs:
            return None
        pose = self._x_nest
        for length, curvature, phi in plan.arcs[:-1]:
            pose = pose @ arc_transform(length, curvature, phi)
        # A trunk keeps its shape (its retraction states were chosen for the branches) until
        # the approach, which turns first and then goes straight.
        shape = plan.trunk and self._length(plan.arcs) > self._cfg.approach_length
        last = (self._single(pose, goal, kappa) if shape else None) or \
            self._turn_then_straight(pose, goal, kappa) or self._single(pose, goal, kappa)
        if last is None:
            return None
        arcs = list(plan.arcs[:-1]) + last
        return arcs if self._chain_valid(self._x_nest, arcs, kappa) else None

    def _closest_arc(self, start: np.ndarray, goal: np.ndarray, kappa: float,
                     max_length: float) -> tuple[list | None, float]:
        """
        Return the collision-free arc of at most `max_length` ending nearest the goal.

        The best effort when no arc reaches the goal: bend toward it, kappa <= `kappa`.

        :returns: the arc (None when every candidate collides) and its end's distance to
            the goal [m]
        """
        local = start[:3, :3].T @ (goal - start[:3, 3])
        phi = math.atan2(local[0], -local[1])
        if self._planar:
            phi = math.pi if local[1] > 0.0 else 0.0
        rho = math.hypot(local[0], local[1])
        aim = np.array([0.0, -rho, local[2]])
        # A coarse grid of (curvature, length), then a fine one around its best point.
        kappas, lengths = np.linspace(0.0, kappa, 33), np.linspace(0.0, max_length, 65)
        points = arc_local_position(lengths[None, :], kappas[:, None])        # (K, S, 3)
        k, s = np.unravel_index(int(np.argmin(np.linalg.norm(points - aim, axis=-1))),
                                points.shape[:2])
        kappas = np.clip(kappas[k] + (kappas[1] - kappas[0]) * np.linspace(-1.0, 1.0, 17),
                         0.0, kappa)
        lengths = np.clip(lengths[s] + (lengths[1] - lengths[0]) * np.linspace(-1.0, 1.0, 33),
                          lengths[1], max_length)   # a step moves: zero length is no step
        points = arc_local_position(lengths[None, :], kappas[:, None])
        dist = np.linalg.norm(points - aim, axis=-1).ravel()
        order = np.argsort(dist, kind='stable')[:16]
        k, s = np.unravel_index(order, (kappas.size, lengths.size))
        ok = self._checker(strict=False).arcs_valid(
            np.broadcast_to(start, (order.size, 4, 4)), lengths[s], kappas[k],
            np.full(order.size, phi))
        if not ok.any():
            return None, math.inf
        i = int(np.argmax(ok))
        return [(float(lengths[s[i]]), float(kappas[k[i]]), phi)], float(dist[order[i]])

    @staticmethod
    def _length(arcs: list | None) -> float:
        return math.inf if arcs is None else float(sum(a[0] for a in arcs))

    def _start_insertion(self, goal: _Goal) -> IntervalCommand | None:
        """Plan a new insertion (from the entry or a retraction state) and issue its step."""
        j = goal.target
        free = goal.from_entry and self._scene.entry_direction is None
        start = entry_pose(self._scene) if free else self._x_nest
        distance = float(np.linalg.norm(self._targets.predict(self._t_next)[j] - start[:3, 3]))
        target = self._goal_at(j, 1.05 * distance)
        problem = self._problem(start, target, self._kappa_plan(), free)
        # A trunk's forest is large (its shape decides the branches); a branch's is the
        # interval's, next to its single arc and turn-then-straight path.
        forest = self._cfg.entry_rrt if goal.from_entry else self._cfg.rrt
        result = self._rrt(problem, forest, self._entry_budget)
        if not result.ok and goal.from_entry:
            retry = replace(self._cfg.entry_rrt, max_iterations=self._cfg.entry_rrt.max_iterations
                            * self._cfg.retry_factor)
            result = self._rrt(problem, retry, self._cfg.retry_factor * self._entry_budget)
        paths = sorted(result.tree_paths, key=lambda p: sum(a.length for a in p)) \
            if result.ok else []
        if not free:
            for arcs in (self._single(start, target, self._kappa_plan()),
                         self._turn_then_straight(start, target, self._kappa_plan())):
                if arcs is not None:
                    paths.append(self._path_arcs(start, arcs))
        if not paths:
            return None
        trunk = goal.from_entry and self._strategy == 'multi'
        if trunk:
            path = self._choose_trunk(paths, j)
        else:
            path = min(paths, key=lambda p: sum(a.length for a in p))
        arcs = [(a.length, a.curvature, a.phi) for a in path]
        if free:
            rotation = path[0].start[:3, :3]
            aim = make_pose(rotation, self._scene.entry_position)
            self._events.append(Event('entry_aim', self._t_next, None,
                                      {'rotation': rotation.tolist()}))
            self._shaft.reset(aim, self._roll_nest)
            self._x_nest = aim
        self._plan = _Plan(j, trunk, self._x_nest, arcs)
        rest = self._length(arcs)
        left = self._commit(goal, rest)
        if left != self._intervals_for(1.05 * distance):
            # The plan aimed at where the target is after a guess of the intervals; re-aim
            # it at where it is at the arrival now fixed.
            better = self._replan(self._plan, self._targets.predict(
                self._t_next + left * self._delta)[j], rest)
            if better is not None:
                self._plan = _Plan(j, trunk, self._x_nest, better)
                rest = self._length(better)
        if left == 1:
            return self._final_approach(j, self._targets.predict(self._t_next + self._delta)[j],
                                        rest)
        return self._step_along(self._plan, rest / left)

    @staticmethod
    def _path_arcs(start: np.ndarray, arcs: list) -> tuple:
        """Return (length, curvature, phi) arcs from `start` as PathArc records."""
        out = []
        for length, curvature, phi in arcs:
            end = start @ arc_transform(length, curvature, phi)
            out.append(PathArc(start, length, curvature, phi, end))
            start = end
        return tuple(out)

    def _choose_trunk(self, paths: list, j: int) -> tuple:
        """
        Keep the trunk that leaves the least to insert (the preoperative MT-RRT's choice).

        Each of the shortest forest paths is scored by its length, the single arcs its
        retraction states give to the other unvisited targets (greedily, deepest state
        first, closest target first) and the entry distance of the targets left over.
        """
        paths = paths[:max(1, self._cfg.trunk_candidates)]
        others = sorted(self._unvisited - {j})
        if not others:
            return paths[0]
        entry = self._scene.entry_position
        now = self._targets.predict(self._t_next)
        goals = np.array([self._goal_at(k, float(np.linalg.norm(now[k] - entry)))
                          for k in others])
        states = [retraction_states(p, self._cfg.retraction_spacing) for p in paths]
        arcs, ok = single_arcs(np.concatenate(states), goals, self._kappa_reach(),
                               self._checker(), self._planar, self._scene.max_turn)
        lengths = np.where(ok, arcs.length, np.inf)
        offsets = np.cumsum([0] + [len(s) for s in states])
        best = None
        for c, path in enumerate(paths):
            score = sum(a.length for a in path)
            left = set(range(len(others)))
            for row in range(offsets[c], offsets[c + 1]):
                for col in np.argsort(lengths[row], kind='stable'):
                    if not np.isfinite(lengths[row, col]):
                        break
                    if col in left:
                        left.discard(col)
                        score += float(lengths[row, col])
            score += sum(float(np.linalg.norm(goals[k] - entry)) for k in left)
            if best is None or score < best[0]:
                best = (score, path)
        return best[1]

    def _commit(self, goal: _Goal, rest: float) -> int:
        """
        Return the intervals left until the tip reaches the target, fixing the arrival time.

        A target moves up to 3 mm/s, so the position aimed at depends on when the tip gets
        there. Re-deciding that instant every interval (from the remaining length) lets it
        toggle by one interval, and the aimed position by millimetres, from one plan to the
        next. So an insertion fixes its arrival instant when it starts and the remaining
        intervals share the remaining length (the speed adapts); it is fixed again only
        when that would change the speed by more than half.
        """
        if goal.arrival is not None:
            left = max(1, int(round((goal.arrival - self._t_next) / self._delta)) + 1)
            if left == 1 or 0.5 * self._step <= rest / left <= 1.5 * self._step:
                return left
        left = self._intervals_for(rest)
        goal.arrival = self._t_next + (left - 1) * self._delta
        return left

    def _insertion_step(self, goal: _Goal) -> IntervalCommand | None:
        """Replan from X_nest toward the target and issue the next interval's command."""
        j = goal.target
        previous = self._plan if self._plan is not None and self._plan.target == j else None
        self._plan = previous
        soon = self._targets.predict(self._t_next + self._delta)[j]
        rest = self._length(previous.arcs) if previous else float(
            arc_to_point(self._x_nest, soon, self._planar).length)
        left = self._commit(goal, rest)
        target = self._targets.predict(self._t_next + left * self._delta)[j]
        if left == 1:
            return self._final_approach(j, target, max(rest, self._step), previous)
        arcs = self._replan(previous, target, rest)
        if arcs is not None:
            self._plan = _Plan(j, previous.trunk if previous else False, self._x_nest, arcs)
        elif previous is not None and self._keep_previous(previous, target, rest):
            # Close to the target the noise of a new estimate can ask for more curvature than
            # there is (2 e / d^2), and a target moving behind an obstacle's margin can leave
            # no new path: keep to the plan made earlier while it is clear.
            self._plan = _Plan(j, previous.trunk, self._x_nest, list(previous.arcs))
        else:
            # Nothing reaches the target: go on bending toward it only while that still ends
            # within half the accepted error, else give this approach up (it would cut tissue
            # for a miss).
            kappa_hi = self._kappa_hi()
            _, miss = self._closest_arc(self._x_nest, target, kappa_hi, 1.2 * rest)
            arcs, _ = self._closest_arc(self._x_nest, target, kappa_hi, self._step)
            if miss > 0.5 * self._cfg.reach_fraction * self._scene.target_radius or \
                    arcs is None or arcs[0][0] <= 0.0:
                return None
            self._plan = _Plan(j, False, self._x_nest, arcs)
        return self._step_along(self._plan, self._length(self._plan.arcs) / left)

    def _keep_previous(self, previous: _Plan, target: np.ndarray, rest: float) -> bool:
        """Whether the previous plan, re-anchored at X_nest, is clear and still good enough."""
        if not previous.arcs or not self._chain_valid(self._x_nest, previous.arcs,
                                                      self._kappa_hi(), strict=False):
            return False
        if rest <= self._cfg.final_zone:
            return True
        end = self._x_nest
        for arc in previous.arcs:
            end = end @ arc_transform(*arc)
        miss = float(np.linalg.norm(end[:3, 3] - target))
        return miss <= self._cfg.reach_fraction * self._scene.target_radius

    def _replan(self, previous: _Plan | None, target: np.ndarray, rest: float) -> list | None:
        """
        Return the arcs from X_nest to the target for the rest of the insertion.

        A trunk keeps its shape (its last arc re-solved) while more than `approach_length`
        is left: its retraction states were chosen for the branches. Otherwise the shortest
        path, the turn-then-straight one, which also leaves the approach straight. When
        obstacles block it: the previous plan re-anchored, the single arc and ST-IRRT, the
        shortest of them; then the same with the curvature reserve.
        """
        kappa_plan = self._kappa_plan()
        if previous is not None and previous.trunk and rest > self._cfg.approach_length:
            repaired = self._repaired(target, kappa_plan)
            if repaired is not None:
                return repaired
        shortest = self._turn_then_straight(self._x_nest, target, kappa_plan)
        if shortest is not None:
            return shortest
        candidates = [arcs for arcs in (self._repaired(target, kappa_plan),
                                        self._single(self._x_nest, target, kappa_plan))
                      if arcs is not None]
        # A forest that found nothing is not regrown for `rrt_retry_s` (the previous plan,
        # if clear, is followed meanwhile): at Delta = 0.1 s it would take most intervals.
        if self._budget > 0.0 and self._t_next >= self._rrt_failed_at + self._cfg.rrt_retry_s \
                - _EPS_T:
            result = self._rrt(self._problem(self._x_nest, target, kappa_plan), self._cfg.rrt,
                               self._budget)
            if result.ok:
                candidates.append([(a.length, a.curvature, a.phi) for a in result.arcs])
            else:
                self._rrt_failed_at = self._t_next
        if not candidates:
            kappa_hi = self._kappa_hi()
            candidates = [arcs for arcs in (self._repaired(target, kappa_hi),
                                            self._turn_then_straight(self._x_nest, target,
                                                                     kappa_hi))
                          if arcs is not None]
        return min(candidates, key=self._length) if candidates else None

    def _final_approach(self, j: int, goal: np.ndarray, rest: float,
                        previous: _Plan | None = None) -> IntervalCommand:
        """
        Return the last interval: the single arc that stops the tip at the target.

        This step cannot be corrected any more, so its duty cycle comes from the best
        estimate of kappa_max, not from the low one that makes the others over-steer. When
        the new estimate leaves no such arc, the arc to where the previous plan ended, then
        the arc that ends nearest the target (best effort).
        """
        kappa = self._cfg.kappa_reserve * self._kappa
        longest = 1.2 * max(rest, self._cfg.final_stretch * self._step)
        arcs = self._single(self._x_nest, goal, kappa, strict=False)
        exact = arcs is not None and arcs[0][0] <= longest
        if not exact and previous is not None and previous.arcs:
            end = previous.start
            for arc in previous.arcs:
                end = end @ arc_transform(*arc)
            arcs = self._single(self._x_nest, end[:3, 3], kappa, strict=False)
            exact = arcs is not None and arcs[0][0] <= longest
            goal = end[:3, 3] if exact else goal
        if not exact:
            arcs, _ = self._closest_arc(self._x_nest, goal, kappa, longest)
        if arcs is None:
            arcs = [(0.0, 0.0, 0.0)]
        length, curvature, phi = arcs[0]
        alpha = float(duty_cycle_for_curvature(curvature, self._kappa))
        if exact:
            # The duty cycle's straight spins lag the equivalent arc (by up to a few hundredths
            # of a millimetre): aim off by what the duty-cycled motion would miss.
            aim = goal
            for _ in range(2):
                probe = IntervalCommand(self._t_next, self._delta, 'insert', length, phi, alpha)
                end = self._x_nest @ _turn(phi) @ self._motion(probe)
                aim = aim + (goal - end[:3, 3])
                better = self._single(self._x_nest, aim, kappa, strict=False)
                if better is None:
                    break
                length, curvature, phi = better[0]
                alpha = float(duty_cycle_for_curvature(curvature, self._kappa))
        self._display = (self._x_nest, [(length, curvature, phi)])
        self._plan = None
        self._goal.final_issued = True
        self._pending = (j, self._t_next + self._delta, self._goal.from_entry)
        self._unvisited.discard(j)
        self._approach_depth = self._depth_nest + length
        return self._issue('insert', length, phi, alpha)

    def _step_along(self, plan: _Plan, step: float) -> IntervalCommand:
        """
        Issue one interval, v Delta along the plan; keep the rest as the plan.

        An interval executes one arc (one bevel rotation, one duty cycle): when the plan's
        first arc is shorter than the step, the interval spreads that arc's turn over the
        step (same bevel plane, same change of heading, curvature kappa l1 / step), so that
        a short hard turn is not overshot into a zig-zag.
        """
        self._display = (plan.start, list(plan.arcs))
        step = min(step, self._length(plan.arcs))
        pose, rest, arcs = plan.start, step, list(plan.arcs)
        while arcs and arcs[0][0] <= rest + _EPS_D:
            length, curvature, phi = arcs.pop(0)
            pose = pose @ arc_transform(length, curvature, phi)
            rest -= length
        if arcs and rest > _EPS_D:
            length, curvature, phi = arcs[0]
            pose = pose @ arc_transform(rest, curvature, phi)
            arcs[0] = (length - rest, curvature, 0.0)
        length, curvature, phi = plan.arcs[0]
        if length < step - _EPS_D:
            curvature *= length / step
        length = step
        plan.start, plan.arcs = pose, arcs
        alpha = float(duty_cycle_for_curvature(curvature, self._kappa_duty()))
        return self._issue('insert', length, phi, alpha)

    # -- the procedure scripts ----------------------------------------------------------------

    def _farthest(self) -> int:
        positions = self._targets.predict(self._t_next)
        return max(sorted(self._unvisited),
                   key=lambda j: float(np.linalg.norm(positions[j] - self._scene.entry_position)))

    def _retraction_depths(self, deepest: float, shallowest: float,
                           inclusive: bool) -> list[float]:
        """
        Return the retraction states: depths from `deepest` up, `retraction_spacing` apart.

        Equally spaced along the executed path (5.4), so they fall between the estimated
        interval ends when the speed varies; the shaft model interpolates its frames there.
        """
        spacing = self._cfg.retraction_spacing
        count = int(math.floor((deepest - shallowest) / spacing + 1e-9))
        out = [deepest - k * spacing for k in range(count + 1)]
        out = [d for d in out if d > shallowest + _EPS_D]
        if inclusive:
            out.append(shallowest)
        return out

    def _reachable_from(self, candidates: list[int] | None = None) -> list[int]:
        """
        Return the unvisited targets a single collision-free arc reaches from X_nest.

        Closest first; targets that failed `max_attempts` times are left to a trunk.
        """
        order = sorted(j for j in (self._unvisited if candidates is None
                                   else set(candidates) & self._unvisited)
                       if self._attempts[j] < self._cfg.max_attempts)
        if not order:
            return []
        now_positions = self._targets.predict(self._t_next)[order]
        lengths = np.linalg.norm(now_positions - self._x_nest[:3, 3], axis=1)
        for _ in range(2):
            goals = np.array([self._goal_at(j, float(length))
                              for j, length in zip(order, lengths)])
            arcs, ok = single_arcs(self._x_nest[None], goals, self._kappa_reach(),
                                   self._checker(), self._planar, self._scene.max_turn)
            ok &= np.array([arcs.curvature[0, c] <= self._kappa_reach(j) * (1.0 + 1e-9)
                            for c, j in enumerate(order)])
            lengths = np.where(np.isfinite(arcs.length[0]), arcs.length[0], lengths)
        ranked = sorted((float(arcs.length[0, c]), j) for c, j in enumerate(order) if ok[0, c])
        return [j for _, j in ranked]

    def _script_multi(self):
        """MT-RRT_3D on current positions (5.4); yields goals, receives their outcomes."""
        while self._unvisited:
            yield _Goal('retract', depth=0.0)
            if not self._unvisited:
                break
            outcome = yield _Goal('insert', self._farthest(), from_entry=True)
            if outcome != 'approach':
                continue
            for depth in self._retraction_depths(self._approach_depth, 0.0, inclusive=True):
                if not self._unvisited:
                    break
                yield _Goal('retract', depth=depth)
                queue = self._reachable_from()
                while queue and self._unvisited:
                    q = queue.pop(0)
                    if q not in self._reachable_from([q]):
                        continue
                    outcome = yield _Goal('insert', q)
                    if outcome == 'approach':
                        yield from self._second_level(depth)
                    yield _Goal('retract', depth=depth)
                    queue = self._reachable_from(queue)
        yield _Goal('retract', depth=0.0)
        if self._unvisited:
            yield from self._script_multi()

    def _second_level(self, root: float):
        """Retract along the branch just cut and reach what its states reach (S_r2)."""
        for depth in self._retraction_depths(self._approach_depth, root, inclusive=False):
            if not self._unvisited:
                return
            yield _Goal('retract', depth=depth)
            for q in self._reachable_from():
                if q not in self._reachable_from([q]):
                    continue
                yield _Goal('insert', q)
                yield _Goal('retract', depth=depth)

    def _script_sequential(self):
        """One full insertion and retraction per target, in scene order (Fig. 4.5)."""
        while self._unvisited:
            j = min(self._unvisited)
            yield _Goal('retract', depth=0.0)
            yield _Goal('insert', j, from_entry=True)
            yield _Goal('retract', depth=0.0)
