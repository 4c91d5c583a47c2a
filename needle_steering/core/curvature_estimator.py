"""
Online estimation of the needle's maximum curvature from tracked tip positions (appendix B).

The thesis (appendix B, Fig. 5.1) fits, per duty-cycle interval ("sub-trajectory", 1 s, 25
tracked positions), a plane by PCA through an SVD and a circle by least squares in that plane,
turns kappa_d into a measurement of the natural curvature kappa_max = kappa_d / (1 - alpha)
(section 3.4.2, kappa = kappa0 (1 - alpha)) and smooths it with a Kalman filter.
`fit_plane_pca` and `fit_circle` are that fit; `window_intervals=1` runs the estimator so.

Which window. One interval (5 mm, kappa 17 1/m) bends by a sagitta of l^2 kappa / 8 =
0.053 mm, half the tracker noise of 0.1 mm per axis: the Cramer-Rao bound of kappa from one
such arc is 21.5 1/m even with its plane known. Measured kappa_max (truth 17 1/m, random
bevel rotations between intervals, 40 seeds x 8 intervals, mean +- std):

    window                                       0.1 mm per axis    0.02 mm
    1 interval, PCA + Kasa (x^2 + y^2 normed)       476 +- 153       54 +- 48
    1 interval, PCA + fit_circle                     23 +- 17        16.3 +- 5.2
    1.5 intervals, PCA + fit_circle                 11.7 +- 7.5      12.9 +- 3.4
    2 intervals, PCA + fit_circle                    9.3 +- 6.3       9.7 +- 6.1
    3 intervals, arc chain (below)                  17.1 +- 2.5
    6 intervals, arc chain                          17.0 +- 0.68
    8 intervals, arc chain                          17.0 +- 0.49

A PCA + circle window longer than one interval mixes two bevel planes and is biased low.
The information is in the lever: bending accumulates over several intervals, and between
intervals the bevel turns by the commanded phi. So the window is a chain of arcs
(`fit_arc_chain`) with known duty cycles and bevel rotations and one unknown kappa_max. Its
Cramer-Rao bound over 10 intervals at 0.1 mm is 0.16 1/m with phi known but 1.04 1/m (6 %)
with phi unknown, so every interval is closed with its commanded phi. The Kalman filter over
these windows, prior 20 1/m, truth 17 1/m, 0.1 mm, after 10 intervals, worst of 20 seeds:
1 interval (appendix B) 54 %, 4 intervals 5.5 %, 6 intervals 4.0 %, 8 intervals 3.3 %; a step
17 -> 20 1/m stays within 5 % after 5.5 intervals with 6 (median of 20 seeds; 4 to 6 for
most, 12 for the worst two), 6.5 with 8.
The default is 6 intervals (30 mm). With the scene's tracker (0.2 mm), +-5 % tissue noise per
interval, 3 deg bevel noise, duty cycles in [0, 0.6] and a 0.85 depth band, the RMS error is
6.4 %. Each interval enters `window_intervals` overlapping windows, so each window's variance
is inflated by that count: the filter then counts the data once.

The Kalman filter (filterpy's functional API) runs on kappa_max with a random-walk process
noise per interval (depth bands change kappa by +-15 %) and measurement noise
R = n var(fit) + (tissue_rel_std kappa)^2: the fit's covariance sigma^2 (A^T A)^-1, sigma from
its residuals, times the overlap n, plus the per-interval tissue variability (+-5 %), which
the next interval does not repeat. An interval whose own residuals are far above the tracker
noise (a jump, a lost needle) is dropped from the window (it stays as a gap that still
bends); a measurement outside a Mahalanobis gate on the innovation leaves kappa unchanged.
Time is passed in (stamps [s]); nothing here reads a clock, so a node can wrap it.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
import math

import numpy as np

from .duty_cycle import DutyCycleLearner, DutyCycleModel


def _kalman():
    """
    Return filterpy's functional predict and update.

    Imported when the first estimator is built: filterpy.kalman imports scipy.stats (about
    1 s), which the nodes that only need CurvatureEstimate (ros/conversions) should not pay.
    """
    from filterpy.kalman import predict, update
    return predict, update


_MAD_TO_STD = 1.4826  # std of a normal distribution per median absolute deviation
# [m]: far below an ultrasound tracker's noise, above the chain model's own misfit (the spins
# of a duty cycle leave ~3 um), so exact data do not trip the residual gate.
_NOISE_FLOOR = 1e-5
_FIT_NOISE_MEMORY = 10   # chain fits whose residual noise says how noisy the tracker is
_FIT_NOISE_AFTER = 3     # fits before that is trusted over the configured noise


# --- Appendix B: PCA plane and circle fit of one sub-trajectory --------------------------------

@dataclass(frozen=True)
class CircleFit:
    """
    A circle fitted to 3D points through their PCA plane.

    :ivar curvature: 1/r [1/m], >= 0; near 0 for collinear points
    :ivar radius: r [m] (inf when the curvature is 0)
    :ivar rms: root mean square distance of the points to the fitted circle, in 3D [m]
    :ivar variance: variance of the curvature [1/m^2] from the fit's residuals
    :ivar n: number of points
    :ivar normal: unit normal of the fitted plane, shape (3,)
    :ivar center: circle centre [m], shape (3,) (inf components when the curvature is 0)
    """

    curvature: float
    radius: float
    rms: float
    variance: float
    n: int
    normal: np.ndarray
    center: np.ndarray


def fit_plane_pca(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    Fit a plane by PCA through an SVD (appendix B algorithm, lines 6-8).

    :param points: shape (n, 3) [m]
    :returns: mean (3,) [m], basis (3, 2) of the first two principal directions (its first
        column is the direction of largest spread) and the unit normal (3,), with
        (basis[:, 0], basis[:, 1], normal) right-handed
    """
    points = np.asarray(points, dtype=float)
    mean = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - mean, full_matrices=False)
    basis = vt[:2].T
    normal = np.cross(basis[:, 0], basis[:, 1])
    return mean, basis, normal


def _karimaki_distance(xy: np.ndarray, params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """
    Return signed distances of 2D points to a circle and their Jacobian.

    The circle is (rho, phi, d) of Karimaki (1991): signed curvature rho, direction phi and
    signed distance d of its point closest to the origin. With P = rho/2 |x|^2
    - (1 + rho d)(x sin phi - y cos phi) + rho d^2/2 + d the distance is 2P / (1 + S),
    S = sqrt(1 + 2 rho P): exact, and finite for a straight line (rho = 0).
    """
    rho, phi, d = params
    x, y = xy[:, 0], xy[:, 1]
    sin_phi, cos_phi = math.sin(phi), math.cos(phi)
    across = x * sin_phi - y * cos_phi
    p = 0.5 * rho * (x * x + y * y) - (1.0 + rho * d) * across + 0.5 * rho * d * d + d
    s = np.sqrt(np.maximum(1.0 + 2.0 * rho * p, 0.0))
    dist = 2.0 * p / (1.0 + s)
    # d dist/d P = 1/S; rho also enters S directly: d dist/d rho|_P = -2 P^2 / (S (1+S)^2).
    s_safe = np.maximum(s, 1e-12)
    jac = np.empty((xy.shape[0], 3))
    jac[:, 0] = ((0.5 * (x * x + y * y) - d * across + 0.5 * d * d) / s_safe
                 - 2.0 * p * p / (s_safe * (1.0 + s) ** 2))
    jac[:, 1] = -(1.0 + rho * d) * (x * cos_phi + y * sin_phi) / s_safe
    jac[:, 2] = (1.0 + rho * d - rho * across) / s_safe
    return dist, jac


def _algebraic_circle(xy: np.ndarray) -> np.ndarray:
    """
    Return a Kasa-type algebraic circle fit as Karimaki parameters (rho, phi, d).

    Kasa's fit minimizes sum (A |x|^2 + B x + C y + D)^2 with A = 1, which has no solution
    for a straight line. In the PCA frame the chord lies along x, so the y coefficient C is
    never 0 for an arc shorter than a full turn: normalizing C = 1 instead keeps the same
    algebraic distance but makes the straight line the regular solution A = 0.
    """
    x, y = xy[:, 0], xy[:, 1]
    design = np.column_stack([x * x + y * y, x, np.ones_like(x)])
    (a, b, d), *_ = np.linalg.lstsq(design, -y, rcond=None)
    c = 1.0
    disc = b * b + c * c - 4.0 * a * d
    if not disc > 0.0:
        a = 0.0
        disc = b * b + c * c
    scale = 1.0 / math.sqrt(disc)  # Pratt normalization B^2 + C^2 - 4 A D = 1
    a, b, c, d = a * scale, b * scale, c * scale, d * scale
    norm_bc = math.hypot(b, c)
    # A = rho/2, (B, C) = (1 + rho d)(-sin phi, cos phi), D = rho d^2/2 + d.
    return np.array([2.0 * a, math.atan2(-b, c), 2.0 * d / (norm_bc + 1.0)])


def fit_circle(points: np.ndarray, iterations: int = 5) -> CircleFit:
    """
    Fit a circle to 3D points of one sub-trajectory (appendix B).

    The points are projected onto their PCA plane; an algebraic (Kasa-type) fit starts a few
    Gauss-Newton steps on the geometric distances. Measured on 2000 arcs each (kappa 17 1/m,
    mean +- std): Kasa's usual x^2 + y^2 normalization is biased on short arcs (5 mm at
    0.005 mm noise: 18.50 +- 1.06, here 17.01 +- 1.07; at 0.1 mm 476 vs 23). The
    Gauss-Newton steps remove the algebraic fit's bias on long arcs (50 mm at 1 mm: 16.74 ->
    17.07; 80 mm at 2 mm: 16.57 -> 17.07), change nothing on short ones, and give the
    geometric covariance the filter needs. The Karimaki parametrization keeps collinear
    points regular: they give kappa near 0 with the large variance the data allow.

    :param points: shape (n, 3) [m], n >= 3, finite
    :param iterations: Gauss-Newton steps after the algebraic fit
    :raises ValueError: on fewer than 3 points or non-finite values
    """
    points = np.asarray(points, dtype=float)
    if points.ndim != 2 or points.shape[1] != 3 or points.shape[0] < 3:
        raise ValueError(f'expected (n >= 3, 3) points, got shape {points.shape}')
    if not np.all(np.isfinite(points)):
        raise ValueError('points must be finite')
    n = points.shape[0]
    mean, basis, normal = fit_plane_pca(points)
    local = points - mean
    xy = local @ basis
    out_of_plane = local @ normal
    spread = float(np.max(np.abs(xy[:, 0])))
    if spread == 0.0:  # all points coincide: no curvature information at all
        return CircleFit(0.0, math.inf, 0.0, math.inf, n, normal, np.full(3, math.inf))
    # Work in units of the spread so that the normal equations stay well conditioned.
    params = _algebraic_circle(xy / spread)
    for _ in range(iterations):
        dist, jac = _karimaki_distance(xy / spread, params)
        step, *_ = np.linalg.lstsq(jac, -dist, rcond=None)
        params = params + step
        if np.max(np.abs(step)) < 1e-15 * (1.0 + np.max(np.abs(params))):
            break
    dist, jac = _karimaki_distance(xy / spread, params)
    dist = dist * spread
    rho = params[0] / spread
    rms = float(np.sqrt(np.mean(dist * dist + out_of_plane * out_of_plane)))
    if n > 3:
        sigma2 = float(dist @ dist) / (n - 3)  # [m^2]
        try:
            # The Jacobian is in units of the spread: var(rho) = sigma^2 cov / spread^4.
            cov = np.linalg.inv(jac.T @ jac)
            variance = sigma2 * float(cov[0, 0]) / spread ** 4
        except np.linalg.LinAlgError:
            variance = math.inf
    else:
        variance = math.inf
    curvature = abs(float(rho))
    if curvature > 0.0:
        # Centre (-B, -C) / 2A of the Pratt form, in units of the spread.
        rho_s, phi, d_s = params
        center2 = (1.0 + rho_s * d_s) / rho_s * np.array([math.sin(phi), -math.cos(phi)])
        center = mean + basis @ (center2 * spread)
        radius = 1.0 / curvature
    else:
        center = np.full(3, math.inf)
        radius = math.inf
    return CircleFit(curvature, radius, rms, variance, n, normal, center)


# --- Windowed chain of arcs with known bevel rotations -----------------------------------------

@dataclass(frozen=True)
class ChainFit:
    """
    kappa_max fitted to a window of consecutive intervals (a chain of arcs).

    :ivar curvature: kappa_max [1/m], >= 0, corrected for the bias of a norm
    :ivar variance: its variance [1/m^2] from the fit's residuals
    :ivar rms: RMS lateral residual of all points [m]
    :ivar rms_last: RMS lateral residual of the last interval's points [m] (nan if none)
    :ivar noise: robust (median absolute deviation) estimate of the position noise [m]
    :ivar n: number of points
    """

    curvature: float
    variance: float
    rms: float
    rms_last: float
    noise: float
    n: int


def _rot2(angle: np.ndarray) -> np.ndarray:
    """Return 2D rotation matrices, shape (..., 2, 2)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def _knot(u: np.ndarray, t: np.ndarray, boundary: float, neighbours: int) -> float:
    """Return u at time `boundary` from a line fitted to the `neighbours` nearest samples."""
    nearest = np.argsort(np.abs(t - boundary))[:neighbours]
    tn, un = t[nearest], u[nearest]
    dt = tn - tn.mean()
    spread = float(dt @ dt)
    if spread == 0.0:
        return float(un.mean())
    return float(un.mean() + (dt @ un) / spread * (boundary - tn.mean()))


def fit_arc_chain(points: list[np.ndarray], stamps: list[np.ndarray], boundaries: np.ndarray,
                  alphas: np.ndarray, phis: np.ndarray, grid: int = 400,
                  neighbours: int = 8) -> ChainFit:
    """
    Fit kappa_max to consecutive intervals whose bevel rotations and duty cycles are known.

    Interval j bends with curvature kappa_max (1 - alpha_j) in the lateral direction
    R(Phi_j) e, Phi_j the sum of phis[1..j] (phis[0] is absorbed in e). In the window's PCA
    frame (u along the needle, right-handed lateral w) the tip path is a graph w(u) with
    w'' = m(u) g, g = kappa_max e: linear in (w(0), w'(0), g). m carries the duty cycle, the
    rotation and the slope factor (1 + |w'|^2)(I + w' w'^T) / sqrt(1 + (w'.e)^2) of a graph's
    curvature, taken from a first pass with m = (1 - alpha) R. Knots lie at u of the interval
    boundaries (from the stamps), so an interval without points (a dropped one) still bends.

    :param points: per interval, (n_j, 3) positions [m] (n_j may be 0)
    :param stamps: per interval, (n_j,) stamps [s]
    :param boundaries: (len(points) + 1,) interval boundary stamps [s]
    :param alphas: (len(points),) duty-cycle factors
    :param phis: (len(points),) bevel rotations at the start of each interval [rad]
    :param grid: integration grid size for the slope factor
    :param neighbours: samples used to place a knot
    :raises ValueError: with fewer than 5 points
    """
    counts = np.array([len(p) for p in points])
    all_points = np.concatenate([np.reshape(p, (-1, 3)) for p in points])
    t = np.concatenate([np.ravel(s) for s in stamps]).astype(float)
    n = all_points.shape[0]
    if n < 5:
        raise ValueError(f'need at least 5 points, got {n}')
    if not np.all(np.isfinite(all_points)) or not np.all(np.isfinite(t)):
        raise ValueError('points and stamps must be finite')
    mean = all_points.mean(axis=0)
    local = all_points - mean
    _, _, vt = np.linalg.svd(local, full_matrices=False)
    e1 = vt[0]
    u = local @ e1
    if np.ptp(u) == 0.0:
        raise ValueError('the points do not move')
    if np.dot(u, t - t.mean()) < 0.0:  # u grows along the insertion
        e1, u = -e1, -u
    e2 = vt[1] - e1 * np.dot(vt[1], e1)
    e2 /= np.linalg.norm(e2)
    lateral = np.column_stack([local @ e2, local @ np.cross(e1, e2)])

    # Knots: u at the inner boundaries; the outer ones are the data's ends.
    knots = np.array([_knot(u, t, b, neighbours) for b in np.asarray(boundaries)[1:-1]])
    knots = np.concatenate([[u.min()], np.clip(knots, u.min(), u.max()), [u.max()]])
    knots = np.maximum.accumulate(knots)
    tau = np.unique(np.concatenate([np.linspace(knots[0], knots[-1], grid), knots]))
    mid = 0.5 * (tau[1:] + tau[:-1])
    dtau = np.diff(tau)
    piece = np.clip(np.searchsorted(knots, mid, side='right') - 1, 0, len(points) - 1)
    phi_cum = np.cumsum(np.concatenate([[0.0], np.asarray(phis, dtype=float)[1:]]))
    bend = _rot2(phi_cum) * (1.0 - np.asarray(alphas, dtype=float))[:, None, None]
    cell = np.clip(np.searchsorted(tau, u, side='right') - 1, 0, len(dtau) - 1)
    du = u - tau[cell]
    target = lateral.reshape(2 * n)

    def solve(m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Least squares for w'' = m g on every grid cell; the double integral is exact."""
        first = np.concatenate([np.zeros((1, 2, 2)), np.cumsum(m * dtau[:, None, None], 0)])
        second = np.concatenate([np.zeros((1, 2, 2)), np.cumsum(
            (first[:-1] + 0.5 * m * dtau[:, None, None]) * dtau[:, None, None], 0)])
        design = np.zeros((n, 2, 6))
        design[:, 0, 0] = design[:, 1, 1] = 1.0
        design[:, 0, 2] = design[:, 1, 3] = u - knots[0]
        design[:, :, 4:] = (second[cell] + first[cell] * du[:, None, None]
                            + 0.5 * m[cell] * (du * du)[:, None, None])
        design = design.reshape(2 * n, 6)
        coef, *_ = np.linalg.lstsq(design, target, rcond=None)
        return coef, design, first

    coef, design, first = solve(bend[piece])
    # Second pass: the graph's slope factor from the first pass's slopes and direction.
    g = coef[4:]
    slope = coef[None, 2:4] + np.einsum('cij,j->ci', 0.5 * (first[1:] + first[:-1]), g)
    direction = np.einsum('cij,j->ci', _rot2(phi_cum)[piece], g) / max(np.linalg.norm(g), 1e-300)
    along = np.einsum('ci,ci->c', slope, direction)
    factor = (1.0 + np.einsum('ci,ci->c', slope, slope)) / np.sqrt(1.0 + along * along)
    outer = np.eye(2) + slope[:, :, None] * slope[:, None, :]
    coef, design, _ = solve(factor[:, None, None] * outer @ bend[piece])
    residual = (target - design @ coef).reshape(n, 2)
    sq = np.sum(residual * residual, axis=1)
    dof = max(2 * n - 6, 1)
    sigma2 = float(np.sum(sq)) / dof
    rms = math.sqrt(float(np.mean(sq)) / 2.0)
    last = slice(n - counts[-1], n)
    rms_last = math.sqrt(float(np.mean(sq[last])) / 2.0) if counts[-1] else math.nan
    noise = _MAD_TO_STD * float(np.median(np.abs(residual)))
    bends = np.linalg.norm(design[:, 4:], axis=0)
    if not np.all(bends > 1e-12 * np.linalg.norm(design[:, :2])):
        return ChainFit(0.0, math.inf, rms, rms_last, noise, n)  # nothing bends: no kappa
    try:
        cov = sigma2 * np.linalg.inv(design.T @ design)[4:, 4:]
    except np.linalg.LinAlgError:
        return ChainFit(0.0, math.inf, rms, rms_last, noise, n)
    g = coef[4:]
    norm_g = float(np.linalg.norm(g))
    if norm_g > 0.0:
        d = g / norm_g
        radial = float(d @ cov @ d)
        across = float(np.trace(cov)) - radial
    else:
        radial = across = 0.5 * float(np.trace(cov))
    # |g| is a norm of a noisy 2D vector, biased up by the variance across it (Rice).
    curvature = math.sqrt(max(norm_g * norm_g - across, 0.0))
    return ChainFit(curvature, radial, rms, rms_last, noise, n)


# --- Kalman filter on kappa_max ----------------------------------------------------------------

@dataclass(frozen=True)
class CurvatureEstimate:
    """
    The filter's estimate of the needle's maximum curvature after an interval.

    :ivar kappa: kappa_max [1/m]
    :ivar variance: its variance [1/m^2]
    :ivar stamp: end of the interval it includes [s] (nan before the first one)
    :ivar accepted: whether this interval's measurement updated the filter
    :ivar measurement: the kappa_max measured from the window [1/m], None if none was made
    :ivar reason: why nothing was accepted ('' when accepted): 'too few points', 'bad input',
        'fit failed', 'residual', 'straight', 'window filling', 'gate'
    """

    kappa: float
    variance: float
    stamp: float
    accepted: bool
    measurement: float | None
    reason: str = ''


@dataclass(frozen=True)
class _Interval:
    """One closed interval of the window; `points` is empty when it was dropped."""

    points: np.ndarray  # (n, 3) [m]
    stamps: np.ndarray  # (n,) [s]
    start: float        # [s]
    end: float          # [s]
    alpha: float
    phi: float          # bevel rotation at its start [rad]


class CurvatureEstimator:
    """
    Estimate kappa_max online from tracked tip positions, one duty-cycle interval at a time.

    Messages in, estimate out: feed positions with `add_position` and end every interval with
    `close_interval` (or pass an interval's points to `update_from_points`). Every close
    predicts the filter by one interval and, when the window yields a valid measurement,
    updates it.
    """

    def __init__(self, kappa0_prior: float, prior_std: float | None = None,
                 process_std: float | None = None, gate_sigma: float = 3.0,
                 min_points: int = 5, window_intervals: int = 6, min_window: int = 3,
                 tissue_rel_std: float = 0.05, position_noise: float | None = None,
                 residual_gate: float = 2.0, min_bend: float = 0.05,
                 recover_after: int = 3, interval: float = 1.0,
                 learn_duty_cycle: bool = True) -> None:
        """
        Create the estimator.

        :param kappa0_prior: prior kappa_max [1/m] (the scene's kappa0)
        :param prior_std: prior standard deviation [1/m]; 0.25 kappa0_prior by default
        :param process_std: random-walk standard deviation per interval [1/m];
            0.05 kappa0_prior by default
        :param gate_sigma: Mahalanobis gate on the innovation [sigma]
        :param min_points: fewest valid positions an interval needs
        :param window_intervals: intervals per fit; 1 is appendix B's single sub-trajectory
            PCA + circle fit
        :param min_window: intervals with points a chain fit needs before it measures
        :param tissue_rel_std: relative per-interval variability of the tissue's curvature
        :param position_noise: tracker noise per axis [m]; learnt from the fits when None
        :param residual_gate: drop an interval whose RMS residual exceeds this many times
            the position noise
        :param min_bend: skip measurements of intervals with 1 - alpha below this
        :param recover_after: after this many gated measurements in a row the filter takes
            the next one with its variance widened by the innovation: overlapping windows
            that keep disagreeing mean the tissue changed, not that the tracker glitched
        :param interval: duration [s] of a first interval given as bare points
        :param learn_duty_cycle: learn the power of the duty-cycle relation online
            (`duty_cycle.DutyCycleLearner`); False keeps the thesis' kappa0 (1 - alpha)
        """
        if not (kappa0_prior > 0.0 and math.isfinite(kappa0_prior)):
            raise ValueError('kappa0_prior must be positive')
        self._kf_predict, self._kf_update = _kalman()
        if window_intervals < 1 or min_window < 1 or min_points < 5:
            raise ValueError('window_intervals and min_window must be >= 1, min_points >= 5')
        self._kappa0 = float(kappa0_prior)
        self._prior_std = 0.25 * self._kappa0 if prior_std is None else float(prior_std)
        self._process_std = 0.05 * self._kappa0 if process_std is None else float(process_std)
        self._gate = float(gate_sigma)
        self._min_points = int(min_points)
        self._window_size = int(window_intervals)
        self._min_window = min(int(min_window), self._window_size)
        self._tissue = float(tissue_rel_std)
        self._position_noise = position_noise
        self._residual_gate = float(residual_gate)
        self._min_bend = float(min_bend)
        self._recover_after = int(recover_after)
        self._interval = float(interval)
        self._duty = DutyCycleLearner() if learn_duty_cycle else None
        # The robust residual noise of the latest fits, accepted or not: what the tracker
        # actually gives (a sensor is often noisier than its datasheet). Kept over resets.
        self._fit_noise: deque[float] = deque(maxlen=_FIT_NOISE_MEMORY)
        self.reset()

    def reset(self, kappa0_prior: float | None = None, prior_std: float | None = None) -> None:
        """Forget all data; restart from the prior (optionally a new one)."""
        if kappa0_prior is not None:
            self._kappa0 = float(kappa0_prior)
            if prior_std is None:
                prior_std = 0.25 * self._kappa0
        if prior_std is not None:
            self._prior_std = float(prior_std)
        self._x = np.array([self._kappa0])
        self._p = np.array([[self._prior_std ** 2]])
        self._window: deque[_Interval] = deque(maxlen=self._window_size)
        self._buffer: list[tuple[float, np.ndarray]] = []
        self._last_stamp: float | None = None
        self._noise_history: deque[float] = deque(maxlen=10)
        self._gated = 0
        self._estimate = CurvatureEstimate(self._kappa0, self._prior_std ** 2, math.nan, False,
                                           None, 'no data')

    @property
    def estimate(self) -> CurvatureEstimate:
        """The latest estimate."""
        return self._estimate

    @property
    def duty_model(self) -> DutyCycleModel:
        """The duty-cycle relation learnt so far (kappa_max is its value at alpha = 0)."""
        return self._duty.model if self._duty is not None else DutyCycleModel()

    @property
    def duty_power_std(self) -> float:
        """The standard deviation of the learnt power (its prior's when nothing was learnt)."""
        return self._duty.power_std if self._duty is not None else 0.0

    @property
    def duty_fits(self) -> int:
        """How many curvature fits the duty-cycle relation rests on."""
        return self._duty.count if self._duty is not None else 0

    def _bend(self, alpha: float) -> float:
        """Return the fraction of kappa_max that duty cycle alpha bends at."""
        return float(self.duty_model.bend(alpha))

    def add_position(self, stamp: float, position: np.ndarray) -> None:
        """
        Buffer one tracked tip position.

        Non-finite positions and positions older than the last closed interval are dropped.

        :param stamp: measurement time [s]
        :param position: (3,) tip position [m] in `world`
        """
        position = np.asarray(position, dtype=float).reshape(-1)
        stamp = float(stamp)
        if position.shape != (3,) or not (np.all(np.isfinite(position))
                                          and math.isfinite(stamp)):
            return
        if self._last_stamp is not None and stamp < self._last_stamp:
            return
        self._buffer.append((stamp, position))

    def close_interval(self, stamp: float, alpha: float, phi: float = 0.0) -> CurvatureEstimate:
        """
        End the interval at `stamp`: fit the window, predict and update the filter.

        Positions stamped at or after `stamp` stay buffered for the next interval.

        :param stamp: end of the interval [s]
        :param alpha: duty-cycle factor the controller applied in it
        :param phi: bevel rotation the controller applied at its start [rad]
        """
        stamp = float(stamp)
        inside = [(t, p) for t, p in self._buffer if t < stamp]
        self._buffer = [(t, p) for t, p in self._buffer if t >= stamp]
        if inside:
            stamps = np.array([t for t, _ in inside])
            points = np.array([p for _, p in inside])
        else:
            stamps, points = np.zeros(0), np.zeros((0, 3))
        start = self._last_stamp if self._last_stamp is not None else (
            float(stamps.min()) if stamps.size else stamp - self._interval)
        with np.errstate(all='ignore'):  # garbage gives non-finite results, rejected below
            return self._close(points, stamps, start, stamp, alpha, phi)

    def update_from_points(self, points: np.ndarray, alpha: float, stamp: float,
                           phi: float = 0.0, stamps: np.ndarray | None = None
                           ) -> CurvatureEstimate:
        """
        Close an interval given its positions directly (the position buffer is not used).

        :param points: (n, 3) positions [m] in time order; non-finite rows are dropped
        :param alpha: duty-cycle factor applied in the interval
        :param stamp: end of the interval [s]
        :param phi: bevel rotation applied at its start [rad]
        :param stamps: (n,) stamps [s]; by default spread evenly over the interval, the first
            at its start
        """
        stamp = float(stamp)
        start = self._last_stamp if self._last_stamp is not None else stamp - self._interval
        points = np.asarray(points, dtype=float)
        if points.ndim != 2 or points.shape[1] != 3:
            points = np.zeros((0, 3))
        with np.errstate(all='ignore'):  # garbage gives non-finite results, rejected below
            if stamps is None:
                stamps = start + (stamp - start) * np.arange(len(points)) / max(len(points), 1)
            stamps = np.asarray(stamps, dtype=float).reshape(-1)
            if stamps.shape[0] != points.shape[0]:
                points, stamps = np.zeros((0, 3)), np.zeros(0)
            return self._close(points, stamps, start, stamp, alpha, phi)

    # -- internals ---------------------------------------------------------------------------

    def _close(self, points: np.ndarray, stamps: np.ndarray, start: float, end: float,
               alpha: float, phi: float) -> CurvatureEstimate:
        # One predict per interval: a random walk for depth-banded tissue.
        self._x, self._p = self._kf_predict(self._x, self._p, F=np.eye(1),
                                            Q=np.array([[self._process_std ** 2]]))
        alpha, phi = float(alpha), float(phi)
        if math.isfinite(end):
            self._last_stamp = end
        if not all(math.isfinite(v) for v in (alpha, phi, start, end)):
            self._window.clear()  # the chain model needs every interval's alpha and phi
            return self._reject(end, 'bad input')
        alpha = min(max(alpha, 0.0), 1.0)
        valid = np.all(np.isfinite(points), axis=1) & np.isfinite(stamps)
        points, stamps = points[valid], stamps[valid]
        if points.shape[0] < self._min_points:
            self._window.append(_Interval(np.zeros((0, 3)), np.zeros(0), start, end, alpha, phi))
            return self._reject(end, 'too few points')
        order = np.argsort(stamps, kind='stable')
        self._window.append(_Interval(points[order], stamps[order], start, end, alpha, phi))
        if self._window_size == 1:
            return self._measure_circle(end)
        return self._measure_chain(end)

    def _measure_circle(self, stamp: float) -> CurvatureEstimate:
        """Appendix B: one sub-trajectory, PCA plane and circle, kappa_max = kappa_d/(1-a)."""
        interval = self._window[-1]
        try:
            fit = fit_circle(interval.points)
        except (ValueError, np.linalg.LinAlgError):
            return self._reject(stamp, 'fit failed')
        per_axis = fit.rms / math.sqrt(2.0)  # 3D distance: in-plane and normal components
        if not self._residual_ok(per_axis, per_axis):
            return self._reject(stamp, 'residual')
        self._noise_history.append(per_axis)
        factor = self._bend(interval.alpha)
        if factor < self._min_bend:
            return self._reject(stamp, 'straight')
        return self._update(stamp, fit.curvature / factor, fit.variance / factor ** 2, 1)

    def _measure_chain(self, stamp: float) -> CurvatureEstimate:
        """Fit the window's chain of arcs; drop the newest interval if its residuals jump."""
        window = list(self._window)
        try:
            fit = fit_arc_chain(
                [w.points for w in window], [w.stamps for w in window],
                np.array([window[0].start] + [w.end for w in window]),
                np.array([1.0 - self._bend(w.alpha) for w in window]),
                np.array([w.phi for w in window]))
        except (ValueError, np.linalg.LinAlgError):
            self._drop_newest()
            return self._reject(stamp, 'fit failed')
        if math.isfinite(fit.noise):
            self._fit_noise.append(fit.noise)
        if not self._residual_ok(fit.rms_last, fit.noise):
            self._drop_newest()
            return self._reject(stamp, 'residual')
        self._noise_history.append(fit.rms)
        if self._bend(window[-1].alpha) < self._min_bend:
            return self._reject(stamp, 'straight')
        with_points = sum(1 for w in window if w.points.shape[0])
        if with_points < self._min_window:
            return self._reject(stamp, 'window filling')
        estimate = self._update(stamp, fit.curvature, fit.variance, with_points)
        if estimate.accepted and self._duty is not None:
            alphas = np.array([w.alpha for w in window])
            self._duty.add(alphas, np.array([self._bend(a) for a in alphas]), fit.curvature,
                           fit.variance * with_points)
        return estimate

    def _residual_ok(self, rms: float, fallback_noise: float) -> bool:
        """
        Compare an RMS residual with the tracker noise (configured, learnt, or robust).

        The configured noise (a datasheet's) is the least assumed: when the median robust
        residual noise of the latest fits is above it, the tracker is noisier than said and
        the gate widens to it (biopsy-3d-7-hard, 0.5 mm per axis against a 0.2 mm datasheet:
        every fit was dropped and kappa_max stayed at its first estimate, 20 % high). A jump
        is still one interval far above the median.
        """
        if not (math.isfinite(rms) and math.isfinite(fallback_noise)):
            return False
        if self._position_noise is not None:
            noise = float(self._position_noise)
            if len(self._fit_noise) >= _FIT_NOISE_AFTER:
                noise = max(noise, float(np.median(self._fit_noise)))
        elif self._noise_history:
            noise = float(np.median(self._noise_history))
        else:
            noise = fallback_noise
        return bool(rms <= self._residual_gate * max(noise, _NOISE_FLOOR))

    def _drop_newest(self) -> None:
        """Keep the newest interval in the window as a gap: it still bends, but has no data."""
        bad = self._window.pop()
        self._window.append(_Interval(np.zeros((0, 3)), np.zeros(0), bad.start, bad.end,
                                      bad.alpha, bad.phi))

    def _update(self, stamp: float, z: float, fit_variance: float,
                overlap: int) -> CurvatureEstimate:
        """Gate and apply one kappa_max measurement (R = overlap var + tissue variability)."""
        if not (math.isfinite(z) and math.isfinite(fit_variance)):
            return self._reject(stamp, 'fit failed')
        r = overlap * fit_variance + (self._tissue * float(self._x[0])) ** 2
        innovation = z - float(self._x[0])
        s = float(self._p[0, 0]) + r
        if not innovation * innovation <= self._gate ** 2 * s:
            self._gated += 1
            if self._gated <= self._recover_after:
                return self._reject(stamp, 'gate', z)
            self._p = self._p + innovation * innovation
        self._gated = 0
        self._x, self._p = self._kf_update(self._x, self._p, np.array([z]), np.array([[r]]),
                                           H=np.eye(1))
        self._estimate = CurvatureEstimate(float(self._x[0]), float(self._p[0, 0]), stamp, True,
                                           z)
        return self._estimate

    def _reject(self, stamp: float, reason: str, z: float | None = None) -> CurvatureEstimate:
        self._estimate = CurvatureEstimate(float(self._x[0]), float(self._p[0, 0]), stamp,
                                           False, z, reason)
        return self._estimate
