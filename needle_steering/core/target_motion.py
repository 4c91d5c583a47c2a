"""
Motion of tracked points: targets and obstacle centres predicted from their history (5.3).

Each target's (and obstacle's) tracked position is fitted over the last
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
"""

from __future__ import annotations

import math

import numpy as np

from .scene import Obstacle, translated  # noqa: F401 (re-exported)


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
                 cycles: float = 2.0, local_cycles: float = 1.5, recent_s: float = 0.6,
                 bias_sigma: float = 3.0, phase_cycles: float = 0.0,
                 breath_variability: float = 0.15) -> None:
        """
        Create an empty predictor.

        :param model: 'auto', 'linear' or 'constant'
        :param local_cycles: breathing that varies cycle by cycle is refitted over this many
            of its latest periods (0: never); see `_local_refit`
        :param recent_s: the latest data whose mean residual corrects predictions [s]
            (0: none); see `_recent_bias`
        :param bias_sigma: the significance of that correction [standard errors]
        :param phase_cycles: breathing is tracked breath by breath over this many of its
            latest periods (0: never; it then falls back to `local_cycles`); see
            `_phase_refit`
        :param breath_variability: the prior relative std of one breath's rate and depth
            about the long fit's (`_phase_refit`)
        """
        if model not in ('auto', 'linear', 'constant'):
            raise ValueError(f'unknown motion model {model!r}')
        self._model = model
        self._history = float(history_s)
        self._bin = float(bin_s)
        self._min_period = float(min_period_s)
        self._line_after = float(line_after_s)
        self._cycles = float(cycles)
        self._local_cycles = float(local_cycles)
        self._recent = float(recent_s)
        self._bias_sigma = float(bias_sigma)
        self._phase_cycles = float(phase_cycles)
        self._variability = float(breath_variability)
        self._bias: np.ndarray | None = None
        self._samples = _Samples()
        self._fit: tuple | None = None
        self._fitted_at = -math.inf
        self._cache: dict[float, np.ndarray] = {}
        self._omega: np.ndarray | None = None
        self._searched_at = -math.inf
        self._searched_span = 0.0

    @property
    def _t(self) -> np.ndarray:
        """The stamps kept, (m,) ascending [s] (a view)."""
        return self._samples.t

    @property
    def _p(self) -> np.ndarray:
        """The measurements kept, (m, n, 3) [m] (a view)."""
        return self._samples.p

    @property
    def count(self) -> int:
        """Number of measurements kept."""
        return self._samples.count

    @property
    def latest_stamp(self) -> float:
        """Stamp of the newest measurement [s] (-inf when none)."""
        return self._samples.latest if self.count else -math.inf

    @property
    def span(self) -> float:
        """Time covered by the measurements kept [s]."""
        return float(self._t[-1] - self._t[0]) if self.count else 0.0

    def add(self, stamp: float, points: np.ndarray) -> None:
        """Add one measurement of all points, (n, 3) [m]; older or non-finite ones are dropped."""
        points = np.asarray(points, dtype=float)
        if not (math.isfinite(stamp) and np.all(np.isfinite(points))):
            return
        samples = self._samples
        if samples.count and (stamp <= samples.latest or points.shape != samples.shape):
            return
        samples.append(float(stamp), points.reshape(-1, 3))
        samples.drop_before(stamp - self._history - self._bin)
        # Refit once per bin: a fit on data a fraction of a bin old predicts the same.
        if self._fit is None or stamp >= self._fitted_at + self._bin:
            self._fit = None
            self._cache = {}

    def predict(self, t: float) -> np.ndarray:
        """Return the points predicted at time t [s], (n, 3) [m]."""
        if not self.count:
            raise ValueError('no measurements')
        t = float(t)
        if t not in self._cache:
            self._cache[t] = self._predict(t)
        return self._cache[t].copy()

    def _ensure_fit(self) -> None:
        if self._fit is None:
            self._fit = self._fit_history()
            self._fitted_at = self._samples.latest
            self._bias = self._recent_bias()

    def _predict(self, t: float) -> np.ndarray:
        self._ensure_fit()
        return self._evaluate(np.array([t]))[0] + self._bias

    def predict_many(self, times: np.ndarray) -> np.ndarray:
        """Return the points predicted at each of the times (m,) [s], (m, n, 3) [m]."""
        if not self.count:
            raise ValueError('no measurements')
        self._ensure_fit()
        return self._evaluate(np.asarray(times, dtype=float).reshape(-1)) + self._bias

    def breathing(self) -> np.ndarray:
        """Return which points move back and forth (a sinusoid fitted), (n,) bool."""
        if not self.count:
            return np.zeros(0, dtype=bool)
        self._ensure_fit()
        return np.array(self._fit[4], dtype=bool)

    def centre(self, t: float) -> np.ndarray:
        """
        Return where the points oscillate about at time t [s], (n, 3) [m].

        The fit without its sinusoid: a breathing point passes its centre twice a breath
        whatever the breath's depth and rate; a point that does not breathe, its prediction.
        """
        out = self.predict(t)
        t_ref, _, _, sinusoid, use, span = self._fit
        if sinusoid is not None and np.any(use):
            coef = sinusoid[1]
            drift = min(float(t) - t_ref, span)
            centre = coef[:, 0] + coef[:, 1] * drift + self._bias
            out = np.where(use[:, None], centre, out)
        return out

    def around(self, t: float, half_window: float) -> np.ndarray | None:
        """
        Return the points at time t [s] from the samples within `half_window` of it.

        The fit at t plus the mean residual of those samples: where the points were at t,
        seen from both sides (a prediction at t from samples before it lags a change such as
        a target pushed ahead of the needle). None while fewer than four samples are there.
        """
        t = float(t)
        stamps = self._t
        near = np.flatnonzero(np.abs(stamps - t) <= half_window)
        if len(near) < 4:
            return None
        self._ensure_fit()
        residual = np.mean(self._p[near] - self._evaluate(stamps[near]), axis=0)
        return self._evaluate(np.array([t]))[0] + residual

    def _recent_bias(self) -> np.ndarray:
        """
        Return the mean residual of the latest `recent_s` of data where it is significant.

        A fit over the whole history follows a fast recent change late: a target pushed
        ahead by the needle in its last seconds, a breath deeper than the ones before. Where
        the residuals of the latest samples are off by more than `bias_sigma` standard errors,
        their mean is added to the predictions.
        """
        n = self._p[-1].shape[0]
        first = int(np.searchsorted(self._t, self._t[-1] - self._recent))  # stamps ascend
        if self._recent <= 0.0 or self.count - first < 4:
            return np.zeros((n, 3))
        residual = self._p[first:] - self._evaluate(self._t[first:])
        mean = residual.mean(axis=0)                                          # residual (m, n, 3)
        se = residual.std(axis=0, ddof=1) / math.sqrt(len(residual))
        significant = np.linalg.norm(mean, axis=1) > self._bias_sigma * np.linalg.norm(se, axis=1)
        return np.where(significant[:, None], mean, 0.0)

    def _evaluate(self, times: np.ndarray) -> np.ndarray:
        """Return the fit at each of the times (m,) [s], (m, n, 3) [m]."""
        t_ref, latest, line, sinusoid, use, span = self._fit
        shape = (times.size,) + latest.shape
        if line is None or span < self._line_after and not np.any(use):
            return np.broadcast_to(latest, shape).copy()
        tau = times - t_ref
        # Trends are not extrapolated further ahead than the data reach back.
        drift = np.minimum(tau, span)
        out = (line[0] + line[1] * drift[:, None, None] if span >= self._line_after
               else np.broadcast_to(latest, shape))
        if sinusoid is not None and np.any(use):
            omega, coef = sinusoid
            phase = omega * tau[:, None]                                      # (m, n)
            basis = np.stack([np.ones_like(phase), np.broadcast_to(drift[:, None], phase.shape),
                              np.sin(phase), np.cos(phase)], axis=-1)        # (m, n, 4)
            fitted = np.einsum('mnk,nkd->mnd', basis, coef)
            out = np.where(use[:, None], fitted, out)
        return np.array(out)

    def _bins(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t, p = self._t, self._p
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
        if self._phase_cycles > 0.0 and np.any(use):
            omega, coef = self._phase_refit(tau, pts, w, omega, coef, use, span)
        elif self._local_cycles > 0.0 and np.any(use):
            omega, coef = self._local_refit(tau, pts, w, omega, coef)
        return t_ref, latest, line, (omega, coef), use, span

    def _phase_refit(self, tau: np.ndarray, pts: np.ndarray, w: np.ndarray, omega: np.ndarray,
                     coef: np.ndarray, use: np.ndarray, span: float
                     ) -> tuple[np.ndarray, np.ndarray]:
        """
        Track each breathing point's current breath: its phase, rate and depth.

        Breathing moves a point back and forth along a line (its principal axis about the
        long fit's centre), each breath at its own rate and depth. A fit over the whole
        history carries the phase of breaths long gone, and a free sinusoid over the latest
        breath (`_local_refit`) trades a steep start for a deeper, slower breath and
        extrapolates millimetres off. So the shape is the history's: the axis, and the
        amplitude sqrt(2) times the rms along it; over the latest `phase_cycles` periods
        only the phase, a rate factor r and a depth factor g are fitted (r and the phase on a
        grid, g in closed form), with a Gaussian prior of relative std `breath_variability`
        on r and g about 1 (breaths vary by some 10 to 20 %). Offline, biopsy-3d-7-clinical
        (0.3 mm noise, 80 ms latency, 10 % breath-to-breath jitter), 2.08 s ahead: mean (p95)
        error 0.93 (2.53) mm with `_local_refit`, 0.58 (1.57) mm with this; periodic motion,
        unchanged (0.037 mm). About 1 ms per point and fit.
        It replaces the long fit for a point whose residual over that window it lowers by a
        fifth or more.
        """
        omega, coef = omega.copy(), coef.copy()
        drift = np.minimum(tau, span)
        rates = np.linspace(0.75, 1.3, 23)
        phases = np.linspace(0.0, 2.0 * np.pi, 72, endpoint=False)
        weight = 1.0 / self._variability ** 2
        cp, sp = np.cos(phases), np.sin(phases)                                      # (P,)
        # Each point's shape from the whole history; the points whose window is the same
        # bins are searched together (the same arithmetic per element as one at a time).
        shapes, windows = {}, {}
        for j in np.flatnonzero(use):
            centre = coef[j, 0][None] + coef[j, 1][None] * drift[:, None]          # (B, 3)
            y = pts[j] - centre
            cov = np.einsum('b,bi,bk->ik', w, y, y) / w.sum()
            values, vectors = np.linalg.eigh(cov)
            axis = vectors[:, -1]
            amplitude = math.sqrt(2.0 * max(float(values[-1]), 1e-18))
            # Per-sample noise variance, from the residual across the axis.
            noise = max(float(np.sum(w[:, None] * (y @ vectors[:, :2]) ** 2)) / (2 * w.size),
                        1e-14)
            recent = tau >= -self._phase_cycles * 2.0 * np.pi / omega[j]
            if recent.sum() < 4:
                continue
            shapes[j] = (centre, axis, y @ axis, amplitude, noise)
            windows.setdefault(recent.tobytes(), (recent, []))[1].append(j)
        for recent, members in windows.values():
            t, ws = tau[recent], w[recent]
            s = np.array([shapes[j][2][recent] for j in members])[:, None]          # (J, 1, b)
            amplitude, noise = (np.array([shapes[j][k] for j in members])[:, None, None]
                                for k in (3, 4))                                    # (J, 1, 1)
            # The wave A sin(w r t + p) = A (sin(w r t) cos p + cos(w r t) sin p): its weighted
            # sums over the samples for every rate and phase from five sums per rate.
            angle = omega[members][:, None, None] * rates[:, None] * t              # (J, R, b)
            sin, cos = np.sin(angle), np.cos(angle)
            ss, sc, cc = (np.sum(ws * u * v, axis=-1)[..., None]
                          for u, v in ((sin, sin), (sin, cos), (cos, cos)))          # (J, R, 1)
            ys, yc = (np.sum(ws * s * u, axis=-1)[..., None] for u in (sin, cos))
            # The best depth for each rate and phase, and its cost (prior included).
            a = amplitude ** 2 * (cp * cp * ss + 2.0 * cp * sp * sc + sp * sp * cc) / noise
            b = amplitude * (cp * ys + sp * yc) / noise                              # (J, R, P)
            gain = np.clip((b + weight) / (a + weight), 0.5, 2.0)
            cost = (gain * gain * a - 2.0 * gain * b + weight * (gain - 1.0) ** 2
                    + weight * (rates[:, None] - 1.0) ** 2)
            best = np.argmin(cost.reshape(len(members), -1), axis=1)
            for j, index, gains in zip(members, best, gain):
                centre, axis, _, amplitude, _ = shapes[j]
                r, p = np.unravel_index(int(index), gains.shape)
                g = float(gains[r, p])
                new = (centre[recent]
                       + (amplitude * g * np.sin(omega[j] * rates[r] * t + phases[p]))[:, None]
                       * axis)
                basis = np.stack([np.ones_like(t), drift[recent], np.sin(omega[j] * t),
                                  np.cos(omega[j] * t)], axis=1)
                rss_long = np.sum(ws[:, None] * (pts[j, recent] - basis @ coef[j]) ** 2)
                rss_new = np.sum(ws[:, None] * (pts[j, recent] - new) ** 2)
                if rss_new < 0.8 * rss_long:
                    omega[j] = omega[j] * rates[r]
                    coef[j, 2] = amplitude * g * math.cos(phases[p]) * axis
                    coef[j, 3] = amplitude * g * math.sin(phases[p]) * axis
        return omega, coef

    def _local_refit(self, tau: np.ndarray, pts: np.ndarray, w: np.ndarray, omega: np.ndarray,
                     coef: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """
        Refit each point's sinusoid over its latest `local_cycles` periods where that fits better.

        Breathing is not periodic: each cycle lasts and reaches a little differently, so a fit
        over the whole history carries the phase of cycles long gone (10 % period jitter
        drifts it by 0.6 rad a cycle). The local fit searches the frequency within -20 % /
        +25 % of the long one over the latest cycles only; it replaces the long fit for a
        point whose residual over its latest cycle it lowers by a fifth or more (for a
        periodic motion both fit alike, and the long one, with more data, is kept).
        """
        n = pts.shape[0]
        window = self._local_cycles * 2.0 * np.pi / omega                     # (n,)
        w_local = w[None, :] * (tau[None, :] >= -window[:, None])             # (n, B)
        last = w[None, :] * (tau[None, :] >= -2.0 * np.pi / omega[:, None])   # latest cycle
        grid = omega[None, :] * np.geomspace(0.8, 1.25, 31)[:, None]         # (G, n)
        ones = np.ones((grid.shape[0], n, tau.size))
        design = np.stack([ones, ones * tau, np.sin(grid[..., None] * tau),
                           np.cos(grid[..., None] * tau)], axis=-1)           # (G, n, B, 4)
        local_coef, _ = _weighted_lsq(design, pts[None], w_local)
        residual = pts[None] - design @ local_coef
        rss_last = np.einsum('nb,gnbd->gn', last, residual * residual)
        best = np.argmin(rss_last, axis=0)
        rows = np.arange(n)
        long_design = design[0].copy()
        long_design[..., 2] = np.sin(omega[:, None] * tau)
        long_design[..., 3] = np.cos(omega[:, None] * tau)
        long_residual = pts - long_design @ coef
        long_rss = np.einsum('nb,nbd->n', last, long_residual * long_residual)
        # Data the long fit already follows to within 20 um (exact or periodic) keep it: a
        # short window's sinusoid extrapolates its noise.
        rms_long = np.sqrt(long_rss / np.maximum(3.0 * last.sum(axis=1), 1e-12))
        better = (rss_last[best, rows] < 0.8 * long_rss) & (rms_long > 2e-5)
        omega = np.where(better, grid[best, rows], omega)
        coef = np.where(better[:, None, None], local_coef[best, rows], coef)
        return omega, coef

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


class _Samples:
    """
    A predictor's measurement history: stamps and points in arrays that grow at the end.

    The fits read it as arrays once per bin; kept as lists, converting some 750 samples of
    (n, 3) each time cost more than the fit's arithmetic.
    """

    def __init__(self) -> None:
        self._t = np.empty(0)
        self._p = np.empty((0, 0, 3))
        self._first = 0
        self._end = 0
        self.latest = -math.inf     # the newest stamp [s]

    @property
    def shape(self) -> tuple[int, ...]:
        """The shape of one sample's points, (n, 3)."""
        return self._p.shape[1:]

    @property
    def count(self) -> int:
        """Number of samples kept."""
        return self._end - self._first

    @property
    def t(self) -> np.ndarray:
        """The stamps, (m,) [s] (a view)."""
        return self._t[self._first:self._end]

    @property
    def p(self) -> np.ndarray:
        """The points, (m, n, 3) [m] (a view)."""
        return self._p[self._first:self._end]

    def append(self, stamp: float, points: np.ndarray) -> None:
        """Add one sample, (n, 3) points (copied)."""
        if self.count == 0:
            self._first = self._end = 0
            if self._p.shape[1:] != points.shape:
                self._t, self._p = np.empty(64), np.empty((64,) + points.shape)
        if self._end == self._t.size:
            # Move the kept samples to the front; double the room when they fill half of it.
            size = self._t.size * (2 if 2 * self.count > self._t.size else 1)
            t, p = np.empty(size), np.empty((size,) + self._p.shape[1:])
            t[:self.count], p[:self.count] = self.t, self.p
            self._t, self._p, self._end, self._first = t, p, self.count, 0
        self._t[self._end] = stamp
        self._p[self._end] = points
        self._end += 1
        self.latest = stamp

    def drop_before(self, limit: float) -> None:
        """Forget the samples stamped before `limit` [s]."""
        if self._t[self._first] < limit:
            self._first += int(np.searchsorted(self.t, limit))


def _weighted_lsq(design: np.ndarray, y: np.ndarray, w: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """
    Solve weighted least squares, batched.

    :param design: (..., B, k)
    :param y: (..., B, 3), broadcast against design's leading axes
    :param w: (B,) weights, or (..., B) broadcast against design's leading axes
    :returns: coefficients (..., k, 3) and the weighted residual sum of squares (...)
    """
    weighted = design * w[..., None]
    normal = np.swapaxes(weighted, -1, -2) @ design
    # A whisker of ridge keeps aliased designs (a period sampled at its own rate) solvable.
    k = normal.shape[-1]
    ridge = 1e-12 * np.trace(normal, axis1=-2, axis2=-1)[..., None, None] / k
    coef = np.linalg.solve(normal + ridge * np.eye(k), np.swapaxes(weighted, -1, -2) @ y)
    residual = y - design @ coef
    return coef, np.sum(w[..., None] * residual * residual, axis=(-2, -1))


def reference_point(obstacle: Obstacle) -> np.ndarray:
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
