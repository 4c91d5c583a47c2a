"""
Sound proof that a 2D target cannot be reached by a bevel-tip needle (thesis 4.3.2, Fig. 4.9).

MT-RRT_2D sets aside a target it cannot reach, but only after the RRT has spent its whole
iteration budget on it. This module answers first, for all targets of a scene at once:
`unreachable[t]` True is a proof that NO admissible path ends in the disc of target t; False
means "not proven" (reachable, or too hard for the chosen resolution).

Admissible paths
----------------
In the plane (y, z) a path is a C^1 curve p(s), s in [0, L], by arc length, whose heading
theta(s) (from +z toward +y; tangent (sin theta, cos theta)) is Lipschitz with |theta'| <=
kappa0 [1/m]. Duty cycling gives any curvature in [0, kappa0] (section 3.4) and the bevel can
flip, so this holds every chain of arcs of eqs. 4.1-4.2 and more: no limit on the turn of one
arc, the number of arcs or the length. p(0) is the entry, theta(0) is free or given, every p(s)
lies in the closed workspace box with `obstacles.distance(p(s)) >= margin`, and the path
reaches the target when |p(L) - target| <= target_radius.

The over-approximation
----------------------
Cells of side h (closed squares; the grid starts half a cell outside the workspace, so a cell
off the grid lies strictly outside it) times heading bins [i dth, (i + 1) dth], dth = 2 pi / n.
Paths are sampled at s_k = k ds with kappa0 ds < m dth (`turn_bins` m), so from one sample to
the next the heading moves into bin i + d, |d| <= m. On such a step the heading lies in both
cones, theta(s) in [max(th_i - kappa0 s, th_(i+d) - kappa0 (ds - s)),
min(th_(i+1) + kappa0 s, th_(i+d+1) + kappa0 (ds - s))]; integrating the min and max of sin and
cos over these intervals gives a box B(i, d) that holds the step's displacement (the midpoint
rule plus its error bound: the integrands are 2 kappa0-Lipschitz in s). The successors of
(cell c, bin i) are the cells covering c + B(i, d), each in bin i + d.

Lemma. Let R be the least set of (cell, bin) pairs that holds the cells and bins of the entry
state and is closed under successors into cells that are not blocked, where a cell is blocked
when distance(centre) < margin - h / sqrt(2) (distance is 1-Lipschitz, so then every point of
the cell collides). Then for every admissible path and every s_k <= L, the state
(p(s_k), theta(s_k)) lies in a pair of R.

Proof, by induction on k. k = 0 holds by construction. If the state at s_k lies in (c, i) of R,
theta(s_(k+1)) lies in some bin i + d, |d| <= m, and p(s_(k+1)) in c + B(i, d), so in one of the
covering cells; that cell is on the grid (p lies in the workspace) and not blocked (p is clear),
so the pair is in R. []

Refinements that only drop pairs no path can use: a transition (c, i, d) is dropped only when,
at an intermediate length sigma = j ds / q (`substeps` q), every cell covering
c + B_sigma(i, d) is blocked or lies beyond the grid in z, i.e. outside the workspace (this
stops long steps jumping over thin obstacles). The last, partial step from s_K
(K = floor(L / ds)) has a length sigma in one of `end_substeps` intervals of [0, ds); its end
lies in the workspace and in c + the hull of B_sigma(i) over that interval, with the path clear
at the earlier interval ends. A target is declared unreachable only if no pair of R can end in
its disc so: by the lemma every admissible path would end there, so none exists. Every bound
is rounded outward: boxes and the disc grow by a relative 1e-9, the step shrinks by as much.

Conservative, not exact: re-rounding to cells at each step lets R creep by up to a cell per step
(about h / ds rad of extra heading) and a bin adds one dth of turn once. The defaults (56 bins,
one per step, so ds = 5.6 mm, and h = 0.5 mm at kappa0 = 20 1/m) prove the target of Fig. 4.9,
1.5 mm behind its obstacle, and still would with a 3 mm target radius. The least fixed point is
computed by chaotic iteration over a work list of bins (any order reaches the same set), on
per-bin boolean grids stored row-flat with padding columns, so that z shifts are flat slices.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
import time

import numpy as np

TWO_PI = 2.0 * np.pi
_GROW = 1e-9  # relative outward rounding of every bound


@dataclass(frozen=True)
class UnreachabilityResult:
    """
    Outcome of `prove_unreachable_2d` for each target, in input order.

    `unreachable[t]` True is a proof; False means not proven. `reason[t]` says which.
    """

    unreachable: np.ndarray   # (n_targets,) bool
    reason: tuple[str, ...]
    elapsed_s: float          # wall time of the whole test [s]


@dataclass(frozen=True)
class _Grid:
    """Cells of side `cell` [m] from `origin` [m]; per-bin arrays are (ny, nz + pad) row-flat."""

    origin: np.ndarray  # (2,) [m], half a cell outside the workspace minimum
    cell: float         # [m]
    ny: int
    nz: int
    pad: int            # padding columns: absorb every z shift without wrapping into cells

    @property
    def row(self) -> int:
        return self.nz + self.pad

    @property
    def size(self) -> int:
        return self.ny * self.row

    def centres(self) -> np.ndarray:
        """Return cell centres as 3D points [0, y, z], shape (ny, nz, 3) [m]."""
        y = self.origin[0] + (np.arange(self.ny) + 0.5) * self.cell
        z = self.origin[1] + (np.arange(self.nz) + 0.5) * self.cell
        yy, zz = np.meshgrid(y, z, indexing='ij')
        return np.stack([np.zeros_like(yy), yy, zz], axis=-1)

    def flat(self, cells: np.ndarray, fill: bool) -> np.ndarray:
        """Return an (ny, nz) bool array row-flat with padding set to `fill`."""
        out = np.full((self.ny, self.row), fill)
        out[:, :self.nz] = cells
        return out.reshape(-1)


def _sin_range(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return min and max of sin over [lo, hi] elementwise (lo <= hi) [rad]."""
    s_lo, s_hi = np.sin(lo), np.sin(hi)
    low, high = np.minimum(s_lo, s_hi), np.maximum(s_lo, s_hi)
    # An interior peak pi/2 + 2 pi k or trough -pi/2 + 2 pi k inside [lo, hi].
    peak = np.pi / 2 + TWO_PI * np.ceil((lo - np.pi / 2) / TWO_PI) <= hi
    trough = -np.pi / 2 + TWO_PI * np.ceil((lo + np.pi / 2) / TWO_PI) <= hi
    return np.where(trough, -1.0, low), np.where(peak, 1.0, high)


def _displacement_box(theta_lo: np.ndarray, dth: float, kappa: float, sigma: np.ndarray,
                      shift: np.ndarray | None = None, step: float = 0.0,
                      nodes: int = 48) -> np.ndarray:
    """
    Return outer bounds of the displacement after arc length `sigma`.

    The heading starts in [theta_lo, theta_lo + dth] and turns at most kappa per metre; with
    `shift` it also ends, at arc length `step`, in the bin shifted by `shift` bins.

    :param theta_lo: bin start headings [rad], broadcast with `sigma` and `shift`
    :param sigma: arc lengths [m], >= 0
    :returns: shape (..., 4): dy_min, dy_max, dz_min, dz_max [m]
    """
    theta_lo, sigma = np.broadcast_arrays(np.asarray(theta_lo, float), np.asarray(sigma, float))
    if shift is not None:
        theta_lo, sigma, shift = np.broadcast_arrays(theta_lo, sigma, np.asarray(shift, float))
    s = sigma[..., None] * ((np.arange(nodes) + 0.5) / nodes)
    a = theta_lo[..., None]
    lo, hi = a - kappa * s, a + dth + kappa * s
    if shift is not None:
        b = a + shift[..., None] * dth
        lo = np.maximum(lo, b - kappa * (step - s))
        hi = np.maximum(np.minimum(hi, b + dth + kappa * (step - s)), lo)
    # Both interval ends move at most kappa per metre, so min / max of sin over the interval
    # are 2 kappa-Lipschitz in s: the midpoint rule errs by at most 2 kappa (sigma/n)^2 / 4 per
    # node.
    weight = sigma[..., None] / nodes
    err = 0.5 * kappa * sigma * sigma / nodes
    out = []
    for phase in (0.0, 0.5 * np.pi):   # sin for dy, cos = sin(. + pi/2) for dz
        low, high = _sin_range(lo + phase, hi + phase)
        out.append((low * weight).sum(-1) - err)
        out.append((high * weight).sum(-1) + err)
    box = np.stack(out, axis=-1)
    return box + _GROW * (np.abs(box) + sigma[..., None]) * np.array([-1.0, 1.0, -1.0, 1.0])


def _cover(box: np.ndarray, cell: float) -> np.ndarray:
    """
    Return the cell offsets covering a cell plus a displacement box, as int ranges.

    Cell a plus [lo, hi] lies in cells a + floor(lo / h) ... a + ceil(hi / h).

    :returns: shape (..., 4): oy_min, oy_max, oz_min, oz_max (inclusive)
    """
    q = box / cell
    return np.stack([np.floor(q[..., 0]), np.ceil(q[..., 1]),
                     np.floor(q[..., 2]), np.ceil(q[..., 3])], axis=-1).astype(np.int64)


class _BlockedWindows:
    """
    Which cell covers are blocked through and through, for any cover, in O(1) per query.

    For a cover of hy x hz cells starting at offset (oy, oz), the mask is the all-blocked
    window map of that size, read `oy * row + oz` further on (row-flat). Windows that reach off
    the grid in y count as not blocked: that only keeps transitions, which is sound.
    """

    def __init__(self, blocked: np.ndarray, grid: _Grid, reach_rows: int, reach_cols: int) -> None:
        """
        Index the blocked mask.

        :param blocked: row-flat bool, padding columns True (off the grid in z is outside)
        :param reach_rows: largest |oy| of any query; reach_cols: largest |oz|
        """
        self._row = grid.row
        self._size = grid.size
        # Margins of False around each map make every shifted read a plain slice.
        self._margin = (reach_rows + 1) * grid.row + reach_cols + 1
        self._maps: dict[tuple[int, int], np.ndarray] = {}
        self._blocked = blocked

    def _map(self, hy: int, hz: int) -> np.ndarray:
        key = (hy, hz)
        if key not in self._maps:
            along_z = self._blocked.copy()
            for k in range(1, hz):
                shifted = np.ones_like(along_z)
                shifted[:self._size - k] = self._blocked[k:]
                along_z &= shifted
            window = along_z.copy()
            for k in range(1, hy):
                shifted = np.zeros_like(window)
                shifted[:self._size - k * self._row] = along_z[k * self._row:]
                window &= shifted
            padded = np.zeros(self._size + 2 * self._margin, dtype=bool)
            padded[self._margin:self._margin + self._size] = window
            self._maps[key] = padded
        return self._maps[key]

    def all_blocked(self, cover: np.ndarray) -> np.ndarray:
        """Return, per cell (row-flat), whether every cell of cell + cover is blocked."""
        oy0, oy1, oz0, oz1 = (int(v) for v in cover)
        start = self._margin + oy0 * self._row + oz0
        return self._map(oy1 - oy0 + 1, oz1 - oz0 + 1)[start:start + self._size]


def _heading_bins(heading: float | None, n_bins: int) -> np.ndarray:
    """Return the bins holding an initial heading [rad] (all bins when it is free)."""
    if heading is None:
        return np.arange(n_bins)
    x = (float(heading) % TWO_PI) / TWO_PI * n_bins
    near = np.array([math.floor(x - 1e-6), math.floor(x + 1e-6)]) % n_bins
    return np.unique(near)


def prove_unreachable_2d(entry: np.ndarray, entry_heading: float | None, targets: np.ndarray,
                         target_radius: float, kappa0: float, workspace_min: np.ndarray,
                         workspace_max: np.ndarray, obstacles, margin: float, *,
                         heading_bins: int = 56, turn_bins: int = 1, cell: float | None = None,
                         substeps: int = 4, end_substeps: int = 4,
                         max_cells: int = 250_000) -> UnreachabilityResult:
    """
    Prove targets unreachable for a planar bevel-tip needle (see the module docstring).

    :param entry: entry point [y, z] [m], shape (2,)
    :param entry_heading: initial heading [rad] from +z toward +y, or None when free
    :param targets: target centres [y, z] [m], shape (n, 2)
    :param target_radius: a path reaches a target when it ends this close [m]
    :param kappa0: largest path curvature [1/m]
    :param workspace_min: workspace box corner [y, z] [m], shape (2,)
    :param workspace_max: workspace box corner [y, z] [m], shape (2,)
    :param obstacles: an `ObstacleSet` (or any object whose `distance(points (..., 3))` is a
        1-Lipschitz signed distance, e.g. an exact one); points are [0, y, z]
    :param margin: a point collides when its distance is below this [m]
    :param heading_bins: number n of heading bins (bin width 2 pi / n)
    :param turn_bins: bins m the heading may cross per step (step ds = m 2 pi / (n kappa0))
    :param cell: cell side [m]; default 0.01 / kappa0, grown if the grid would exceed
        `max_cells`
    :param substeps: intermediate collision checks per step (stops jumps over thin obstacles)
    :param end_substeps: intervals of the last, partial step
    :param max_cells: largest number of grid cells (the cell is enlarged to fit; still sound)
    :returns: an `UnreachabilityResult`
    """
    start = time.perf_counter()
    entry = np.asarray(entry, dtype=float).reshape(2)
    targets = np.asarray(targets, dtype=float).reshape(-1, 2)
    lo_w = np.asarray(workspace_min, dtype=float).reshape(2)
    hi_w = np.asarray(workspace_max, dtype=float).reshape(2)
    if not kappa0 > 0.0 or not np.all(hi_w > lo_w) or heading_bins < 3 or turn_bins < 1:
        raise ValueError('need kappa0 > 0, workspace_max > workspace_min, heading_bins >= 3 '
                         'and turn_bins >= 1')
    if np.any(entry < lo_w - 1e-9) or np.any(entry > hi_w + 1e-9):
        raise ValueError(f'entry {entry.tolist()} lies outside the workspace')
    if len(targets) == 0:
        return UnreachabilityResult(np.zeros(0, dtype=bool), (), time.perf_counter() - start)
    n_bins, m = int(heading_bins), int(turn_bins)
    dth = TWO_PI / n_bins
    step = m * dth / kappa0 * (1.0 - _GROW)   # kappa0 step < m dth: heading moves < m bins
    h = 0.01 / kappa0 if cell is None else float(cell)   # 1 % of the smallest radius
    extent = hi_w - lo_w + 0.5 * h
    h = max(h, math.sqrt(float(np.prod(extent)) / max_cells))
    theta_lo = np.arange(n_bins) * dth
    shifts = np.arange(-m, m + 1)

    # Step boxes and their cell covers per (shift d, start bin i): (2m + 1, n, 4).
    step_box = _displacement_box(theta_lo[None, :], dth, kappa0, step, shifts[:, None], step)
    cover = _cover(step_box, h)
    sub_sigma = step * np.arange(1, substeps) / substeps
    sub_cover = _cover(_displacement_box(theta_lo[None, None, :], dth, kappa0,
                                         sub_sigma[:, None, None], shifts[None, :, None],
                                         step), h)                     # (q - 1, 2m + 1, n, 4)
    end_edges = step * np.arange(end_substeps + 1) / end_substeps
    # Hull of the last-step boxes over each interval: boxes at 5 arc lengths per interval,
    # widened by half their spacing (each bound is 1-Lipschitz in sigma).
    probe = np.linspace(end_edges[:-1], end_edges[1:], 5, axis=1)      # (e, 5)
    probe_box = _displacement_box(theta_lo[None, None, :], dth, kappa0, probe[..., None])
    half = 0.5 * (probe[:, 1] - probe[:, 0])[:, None]
    end_box = np.stack([probe_box[..., 0].min(1) - half, probe_box[..., 1].max(1) + half,
                        probe_box[..., 2].min(1) - half, probe_box[..., 3].max(1) + half],
                       axis=-1)                                        # (e, n, 4)
    end_cover = _cover(_displacement_box(theta_lo[None, :], dth, kappa0,
                                         end_edges[1:-1, None]), h)    # (e - 1, n, 4)

    pad = int(max(np.abs(cover[..., 2:]).max(), np.abs(sub_cover[..., 2:]).max(initial=0),
                  np.abs(end_cover[..., 2:]).max(initial=0))) + 1
    origin = lo_w - 0.5 * h
    ny, nz = (np.floor((hi_w - origin) / h) + 1).astype(int)
    grid = _Grid(origin=origin, cell=h, ny=int(ny), nz=int(nz), pad=pad)

    if len(obstacles):
        distance = np.asarray(obstacles.distance(grid.centres()))
        inside = distance < margin - h * math.sqrt(0.5) - 1e-12
    else:
        inside = np.zeros((grid.ny, grid.nz), dtype=bool)
    free = grid.flat(~inside, False)
    windows = None
    if inside.any():
        reach_rows = int(max(np.abs(sub_cover[..., :2]).max(initial=0),
                             np.abs(end_cover[..., :2]).max(initial=0)))
        windows = _BlockedWindows(grid.flat(inside, True), grid, reach_rows, pad)

    # Transitions (c, i, d) that would pass through blocked cells at an intermediate length.
    alive = None
    if windows is not None and substeps > 1:
        alive = np.ones((len(shifts), n_bins, grid.size), dtype=bool)
        for j in range(substeps - 1):
            for k in range(len(shifts)):
                for i in range(n_bins):
                    alive[k, i] &= ~windows.all_blocked(sub_cover[j, k, i])

    reach = _reachable_set(grid, free, alive, cover, shifts, entry,
                           _heading_bins(entry_heading, n_bins))
    possible = _end_in_discs(grid, reach, windows, end_cover, end_box, targets,
                             target_radius, lo_w, hi_w)
    settings = f'cell {h * 1e3:.3g} mm, {n_bins} heading bins, step {step * 1e3:.3g} mm'
    reasons = tuple(
        (f'not proven: the over-approximated reachable set ({settings}) meets the target disc'
         if p else
         f'unreachable: no path of curvature <= {kappa0:g} 1/m ends within '
         f'{target_radius * 1e3:.3g} mm (over-approximated reachable set, {settings})')
        for p in possible)
    return UnreachabilityResult(unreachable=~possible, reason=reasons,
                                elapsed_s=time.perf_counter() - start)


def _reachable_set(grid: _Grid, free: np.ndarray, alive: np.ndarray | None,
                   cover: np.ndarray, shifts: np.ndarray, entry: np.ndarray,
                   entry_bins: np.ndarray) -> np.ndarray:
    """
    Return the least closed set R of the lemma, shape (n_bins, size) row-flat bool.

    Chaotic iteration (any order reaches the same least fixed point): `pending` holds states of
    R not yet expanded, and a bin is expanded over the row band of its pending states only.

    :param alive: (2m + 1, n_bins, size) transitions not crossing blocked cells, or None (all)
    :param cover: (2m + 1, n_bins, 4) cell offsets of each step
    """
    n_bins = cover.shape[1]
    row = grid.row
    reach = np.zeros((n_bins, grid.size), dtype=bool)
    # Every cell holding the entry (two per axis when it lies on a cell edge).
    rel = (entry - grid.origin) / grid.cell
    cells = []
    for axis, count in enumerate((grid.ny, grid.nz)):
        near = {math.floor(rel[axis] - 1e-9), math.floor(rel[axis] + 1e-9)}
        cells.append([c for c in near if 0 <= c < count])
    for a in cells[0]:
        for b in cells[1]:
            reach[entry_bins, a * row + b] = True
    pending = reach.copy()
    rows_any = np.empty(grid.ny, dtype=bool)
    steps = [[(k, (i + int(d)) % n_bins, *(int(v) for v in cover[k, i]))
              for k, d in enumerate(shifts)] for i in range(n_bins)]
    active = set(int(i) for i in entry_bins)
    ascending = True
    while active:
        # Sweep the bins up, then down: a turn to i + d is then often expanded in the same sweep.
        for i in sorted(active, reverse=not ascending):
            active.discard(i)
            np.any(pending[i].reshape(grid.ny, row), axis=1, out=rows_any)
            hit = np.flatnonzero(rows_any)
            if hit.size == 0:
                continue
            r0, r1 = int(hit[0]), int(hit[-1]) + 1
            source = pending[i, r0 * row:r1 * row].copy()
            pending[i, r0 * row:r1 * row] = False
            for k, j, oy0, oy1, oz0, oz1 in steps[i]:
                src = source if alive is None else source & alive[k, i, r0 * row:r1 * row]
                # Rows [q0, q1) receive the cover of rows [r0, r1).
                q0, q1 = max(0, r0 + oy0), min(grid.ny, r1 + oy1)
                if q0 >= q1:
                    continue
                n = (q1 - q0) * row
                band = np.zeros(n, dtype=bool)
                for oy in range(oy0, oy1 + 1):
                    d0, d1 = max(q0, r0 + oy), min(q1, r1 + oy)
                    if d0 < d1:
                        band[(d0 - q0) * row:(d1 - q0) * row] |= \
                            src[(d0 - oy - r0) * row:(d1 - oy - r0) * row]
                wide = np.zeros(n, dtype=bool)
                for oz in range(oz0, oz1 + 1):   # flat shifts spill only into padding columns
                    if oz >= 0:
                        wide[oz:] |= band[:n - oz]
                    else:
                        wide[:n + oz] |= band[-oz:]
                wide &= free[q0 * row:q1 * row]
                into = reach[j, q0 * row:q1 * row]
                np.greater(wide, into, out=wide)   # new states: wide and not yet in R
                if wide.any():
                    into |= wide
                    pending[j, q0 * row:q1 * row] |= wide
                    active.add(j)
        ascending = not ascending
    return reach


def _end_in_discs(grid: _Grid, reach: np.ndarray, windows: _BlockedWindows | None,
                  end_cover: np.ndarray, end_box: np.ndarray, targets: np.ndarray,
                  radius: float, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """
    Return, per target, whether some state of R may end its last step in the target disc.

    :param end_cover: (e - 1, n, 4) covers of the positions at the inner interval ends
    :param end_box: (e, n, 4) displacement hulls of the e intervals of the last step
    :param low: workspace minimum [y, z] [m]; high: workspace maximum
    """
    n_bins = reach.shape[0]
    h = grid.cell
    r = radius * (1.0 + _GROW) + 1e-12
    possible = np.zeros(len(targets), dtype=bool)
    usable = reach.copy()
    for e in range(end_box.shape[0]):
        if e > 0 and windows is not None:
            # The path is clear at the earlier interval ends.
            for i in range(n_bins):
                usable[i] &= ~windows.all_blocked(end_cover[e - 1, i])
        cells = usable.reshape(n_bins, grid.ny, grid.row)[:, :, :grid.nz]
        box = end_box[e]                                               # (n, 4)
        for t, target in enumerate(targets):
            if possible[t]:
                continue
            # Cells whose box c + B can meet the disc for some bin, per axis.
            rel = target - grid.origin
            a0 = max(0, math.floor((rel[0] - r - box[:, 1].max()) / h) - 1)
            a1 = min(grid.ny, math.ceil((rel[0] + r - box[:, 0].min()) / h) + 1)
            b0 = max(0, math.floor((rel[1] - r - box[:, 3].max()) / h) - 1)
            b1 = min(grid.nz, math.ceil((rel[1] + r - box[:, 2].min()) / h) + 1)
            if a0 >= a1 or b0 >= b1:
                continue
            # End point boxes c + B, cut to the workspace (the end point lies in it).
            y_lo = grid.origin[0] + np.arange(a0, a1) * h
            z_lo = grid.origin[1] + np.arange(b0, b1) * h
            y0 = np.maximum(y_lo + box[:, 0:1], low[0])
            y1 = np.minimum(y_lo + h + box[:, 1:2], high[0])
            z0 = np.maximum(z_lo + box[:, 2:3], low[1])
            z1 = np.minimum(z_lo + h + box[:, 3:4], high[1])
            gap_y = np.where(y0 <= y1, np.maximum(np.maximum(y0 - target[0], target[0] - y1),
                                                  0.0), np.inf)
            gap_z = np.where(z0 <= z1, np.maximum(np.maximum(z0 - target[1], target[1] - z1),
                                                  0.0), np.inf)
            meets = gap_y[:, :, None] ** 2 + gap_z[:, None, :] ** 2 <= r * r
            possible[t] = bool((meets & cells[:, a0:a1, b0:b1]).any())
    return possible


def prove_scene_unreachable(scene, t: float = 0.0, **resolution) -> UnreachabilityResult:
    """
    Run `prove_unreachable_2d` on a 2D `Scene` (core.scene), targets and obstacles at time t.

    :param scene: a scene with `dimension` 2
    :param t: time of the snapshot [s] (0 = preoperative)
    :param resolution: keyword options of `prove_unreachable_2d`
    """
    if scene.dimension != 2:
        raise ValueError('prove_scene_unreachable needs a 2D scene')
    heading = None
    if scene.entry_direction is not None:
        heading = math.atan2(scene.entry_direction[1], scene.entry_direction[2])
    return prove_unreachable_2d(
        scene.entry_position[1:], heading, scene.target_positions(t)[:, 1:],
        scene.target_radius, scene.kappa0, scene.workspace.min[1:], scene.workspace.max[1:],
        scene.obstacles_at(t), scene.safety_margin, **resolution)
