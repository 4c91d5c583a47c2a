"""
The scene's records (workspace, needle, entry, targets, obstacles, tissue, tracker) and geometry.

A scene (docs/scene.md) is one procedure. core.scene_yaml reads a scene file into these
records (`load_scene`, `parse_scene`) and refuses any broken rule with one `SceneError`
(defined here, raised by every part of the parsing) naming the key path, before anything runs.

Everything is lifted to 3D at load time: a 2D vector [y, z] is the point [0, y, z] of the plane
x = 0; 2D workspaces and boxes span all x, and polygons are measured in the (y, z) plane, so
2D obstacles are prisms along x. `ObstacleSet` stacks the obstacles of one time into arrays, so
the planners' hot loops test many points against every obstacle in a few numpy calls.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
import math
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .world import World

TWO_PI = 2.0 * np.pi
MOTION_KINDS = ('linear', 'sinusoid')
OBSTACLE_KINDS = ('box', 'sphere', 'polygon')
# Points per chunk are chosen so that one intermediate array holds about this many numbers.
_CHUNK_NUMBERS = 1 << 21


class SceneError(ValueError):
    """
    A scene that breaks a rule of docs/scene.md.

    `str(e)` is one line, `'{key_path}: {message}'`. For problems with the file itself
    (missing, not UTF-8, YAML syntax, empty, not a mapping) `key_path` is the file path.
    """

    def __init__(self, key_path: str, message: str) -> None:
        self.key_path = key_path
        self.message = ' '.join(message.split())
        super().__init__(f'{key_path}: {self.message}')


# --- Records ----------------------------------------------------------------------------------

def _frozen_vector(value, shape: tuple[int, ...], what: str) -> np.ndarray:
    """Return a read-only float copy of `value`, checked to have `shape`."""
    out = np.array(value, dtype=float)
    if out.shape != shape:
        raise ValueError(f'{what}: expected shape {shape}, got {out.shape}')
    out.flags.writeable = False
    return out


@dataclass(frozen=True, eq=False)
class Motion:
    """
    Prescribed motion of a target or obstacle (docs/scene.md).

    `linear` moves by velocity * t; `sinusoid` adds amplitude * sin(2 pi t / period + phase)
    per axis, so at t = 0 it is already amplitude * sin(phase) from the given position.
    """

    kind: str                                                           # 'linear' | 'sinusoid'
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))   # (3,) [m/s]
    amplitude: np.ndarray = field(default_factory=lambda: np.zeros(3))  # (3,) [m]
    period: float = math.inf                                            # [s]
    phase: float = 0.0                                                  # [rad]

    def __post_init__(self) -> None:
        if self.kind not in MOTION_KINDS:
            raise ValueError(f'unknown motion kind {self.kind!r}')
        if self.kind == 'sinusoid' and not 0.0 < self.period < math.inf:
            raise ValueError('a sinusoid needs a positive, finite period')
        object.__setattr__(self, 'velocity', _frozen_vector(self.velocity, (3,), 'velocity'))
        object.__setattr__(self, 'amplitude', _frozen_vector(self.amplitude, (3,), 'amplitude'))

    def offset(self, t: float | np.ndarray) -> np.ndarray:
        """
        Return the displacement at time t.

        :param t: seconds since the procedure began [s], scalar or shape (n,)
        :returns: shape (3,) for a scalar t, else (n, 3) [m]
        """
        t = np.asarray(t, dtype=float)[..., None]
        if self.kind == 'linear':
            return t * self.velocity
        return np.sin(TWO_PI * t / self.period + self.phase) * self.amplitude


@dataclass(frozen=True, eq=False)
class Target:
    """
    A target: `position` [m] is the file's position lifted to 3D (the centre of a sinusoid).

    Use `position_at(t)` for where it is at time t [s].
    """

    name: str
    position: np.ndarray  # (3,) [m]
    motion: Motion | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, 'position', _frozen_vector(self.position, (3,), 'position'))

    def position_at(self, t: float) -> np.ndarray:
        """Return the position at time t [s], shape (3,) [m]."""
        if self.motion is None:
            return self.position
        return self.position + self.motion.offset(float(t))


@dataclass(frozen=True, eq=False)
class Obstacle:
    """
    One obstacle: a box, a sphere (circle in 2D, centre at x = 0) or a 2D polygon.

    In 2D the box x bounds are -inf / +inf and polygon vertices are [y, z] [m].
    """

    name: str
    kind: str                           # 'box' | 'sphere' | 'polygon'
    box_min: np.ndarray | None = None   # (3,) [m]
    box_max: np.ndarray | None = None   # (3,) [m]
    center: np.ndarray | None = None    # (3,) [m]
    radius: float | None = None         # [m]
    vertices: np.ndarray | None = None  # (n, 2) [y, z] [m]
    motion: Motion | None = None

    def __post_init__(self) -> None:
        if self.kind == 'box':
            object.__setattr__(self, 'box_min', _frozen_vector(self.box_min, (3,), 'box_min'))
            object.__setattr__(self, 'box_max', _frozen_vector(self.box_max, (3,), 'box_max'))
        elif self.kind == 'sphere':
            object.__setattr__(self, 'center', _frozen_vector(self.center, (3,), 'center'))
            object.__setattr__(self, 'radius', float(self.radius))
        elif self.kind == 'polygon':
            vertices = np.array(self.vertices, dtype=float)
            if vertices.ndim != 2 or vertices.shape[0] < 3 or vertices.shape[1] != 2:
                raise ValueError(f'vertices: expected shape (n >= 3, 2), got {vertices.shape}')
            object.__setattr__(self, 'vertices', _frozen_vector(vertices, vertices.shape,
                                                                'vertices'))
        else:
            raise ValueError(f'unknown obstacle kind {self.kind!r}')

    def at(self, t: float) -> Obstacle:
        """
        Return the obstacle at time t [s]: translated by its motion, as a static snapshot.

        A static obstacle returns itself.
        """
        if self.motion is None:
            return self
        return translated(self, self.motion.offset(float(t)))


class ObstacleSet:
    """
    All obstacles of a scene at one time, as stacked arrays for vectorized tests.

    Distances are signed (negative inside) and exact Euclidean: to spheres, to boxes, and to
    polygons in the (y, z) plane (a 2D polygon is a prism along x).
    """

    def __init__(self, obstacles: Sequence[Obstacle]) -> None:
        self.obstacles = tuple(obstacles)
        self.names = tuple(o.name for o in self.obstacles)
        kinds = np.array([o.kind for o in self.obstacles], dtype=object)
        spheres = [o for o in self.obstacles if o.kind == 'sphere']
        boxes = [o for o in self.obstacles if o.kind == 'box']
        polygons = [o for o in self.obstacles if o.kind == 'polygon']
        # Output columns of each kind, so distances() keeps the obstacles' order.
        self._sphere_cols = np.flatnonzero(kinds == 'sphere')
        self._box_cols = np.flatnonzero(kinds == 'box')
        self._polygon_cols = np.flatnonzero(kinds == 'polygon')
        self._centers = np.array([o.center for o in spheres], dtype=float).reshape(-1, 3)
        self._radii = np.array([o.radius for o in spheres], dtype=float)
        self._box_min = np.array([o.box_min for o in boxes], dtype=float).reshape(-1, 3)
        self._box_max = np.array([o.box_max for o in boxes], dtype=float).reshape(-1, 3)
        # Edges of all polygons in one (polygons, edges, 2) array. Shorter polygons are padded
        # with zero-length edges at their first vertex, which change neither the nearest edge
        # nor the crossing count, so reductions run along a regular axis.
        edges = max((len(o.vertices) for o in polygons), default=0)
        a = np.zeros((len(polygons), edges, 2))
        b = np.zeros((len(polygons), edges, 2))
        for k, polygon in enumerate(polygons):
            count = len(polygon.vertices)
            a[k], b[k] = polygon.vertices[0], polygon.vertices[0]
            a[k, :count] = polygon.vertices
            b[k, :count] = np.roll(polygon.vertices, -1, axis=0)
        d = b - a
        length_sq = np.einsum('pek,pek->pe', d, d)
        # Zero-length edges reduce to their point: projection t = 0.
        inv_length_sq = np.divide(1.0, length_sq, out=np.zeros_like(length_sq),
                                  where=length_sq > 0.0)
        # dy/dz of each edge, for the crossing test; horizontal edges never straddle a ray.
        slope = np.divide(d[..., 0], d[..., 1], out=np.zeros_like(length_sq),
                          where=d[..., 1] != 0.0)
        # Each (polygons, edges, 1), to broadcast against (points,).
        self._edge_ay, self._edge_az = a[..., 0, None], a[..., 1, None]
        self._edge_dy, self._edge_dz = d[..., 0, None], d[..., 1, None]
        self._edge_bz = b[..., 1, None]
        self._edge_inv_length_sq = inv_length_sq[..., None]
        self._edge_slope = slope[..., None]
        width = 3 * (len(spheres) + 2 * len(boxes)) + 8 * a[..., 0].size + 1
        self._chunk = max(1, _CHUNK_NUMBERS // width)

    def __len__(self) -> int:
        return len(self.obstacles)

    def distances(self, points: np.ndarray) -> np.ndarray:
        """
        Return the signed distance of points to each obstacle, in obstacle order.

        :param points: shape (..., 3) [m]
        :returns: shape (..., len(self)) [m], negative inside
        """
        flat, shape = self._flatten(points)
        out = np.empty((flat.shape[0], len(self)))
        for rows in self._chunks(flat.shape[0]):
            for cols, block in self._kind_distances(flat[rows]):
                out[rows, cols] = block.T
        return out.reshape(shape + (len(self),))

    def distance(self, points: np.ndarray) -> np.ndarray:
        """
        Return the signed distance to the nearest obstacle surface.

        :param points: shape (..., 3) [m]
        :returns: shape (...) [m], negative inside, +inf when there are no obstacles
        """
        flat, shape = self._flatten(points)
        out = np.full(flat.shape[0], np.inf)
        for rows in self._chunks(flat.shape[0]):
            for _, block in self._kind_distances(flat[rows]):
                np.minimum(out[rows], block.min(axis=0), out=out[rows])
        return out.reshape(shape)

    def collides(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """
        Return whether points are inside the obstacles inflated by `margin` [m], shape (...).

        Margin 0 tests the obstacles themselves; a point on a surface does not collide.
        """
        return self.distance(points) < margin

    @staticmethod
    def _flatten(points: np.ndarray) -> tuple[np.ndarray, tuple[int, ...]]:
        points = np.asarray(points, dtype=float)
        if points.shape[-1:] != (3,):
            raise ValueError(f'points must have shape (..., 3), got {points.shape}')
        return points.reshape(-1, 3), points.shape[:-1]

    def _chunks(self, count: int) -> list[slice]:
        """Split point rows into chunks that bound the (obstacles x points) intermediates."""
        return [slice(start, start + self._chunk) for start in range(0, count, self._chunk)]

    def _kind_distances(self, p: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """
        Return (output columns, signed distances) per obstacle kind present.

        Arrays are obstacle-major, shape (obstacles of the kind, points), so that every
        operation runs over long contiguous rows instead of tiny coordinate axes.
        """
        px, py, pz = np.ascontiguousarray(p.T)
        blocks = []
        if self._sphere_cols.size:
            cx, cy, cz = self._centers.T[:, :, None]
            dx, dy, dz = px - cx, py - cy, pz - cz
            blocks.append((self._sphere_cols,
                           np.sqrt(dx * dx + dy * dy + dz * dz) - self._radii[:, None]))
        if self._box_cols.size:
            blocks.append((self._box_cols, self._box_distances(px, py, pz)))
        if self._polygon_cols.size:
            blocks.append((self._polygon_cols, self._polygon_distances(py, pz)))
        return blocks

    def _box_distances(self, px: np.ndarray, py: np.ndarray, pz: np.ndarray) -> np.ndarray:
        """Return the exact signed distance to boxes, shape (boxes, points)."""
        # Per axis, q > 0 is the gap outside the slab and q < 0 the depth inside it; infinite
        # 2D x bounds give q = -inf, which drops that axis out of both terms.
        lo, hi = self._box_min.T[:, :, None], self._box_max.T[:, :, None]
        qx = np.maximum(lo[0] - px, px - hi[0])
        qy = np.maximum(lo[1] - py, py - hi[1])
        qz = np.maximum(lo[2] - pz, pz - hi[2])
        gx, gy, gz = np.maximum(qx, 0.0), np.maximum(qy, 0.0), np.maximum(qz, 0.0)
        outside = np.sqrt(gx * gx + gy * gy + gz * gz)
        inside = np.minimum(np.maximum(np.maximum(qx, qy), qz), 0.0)
        return outside + inside

    def _polygon_distances(self, py: np.ndarray, pz: np.ndarray) -> np.ndarray:
        """Return the signed distance to polygons in the (y, z) plane, shape (polygons, points)."""
        ry, rz = py - self._edge_ay, pz - self._edge_az
        dy, dz = self._edge_dy, self._edge_dz
        t = np.clip((ry * dy + rz * dz) * self._edge_inv_length_sq, 0.0, 1.0)
        fy, fz = ry - t * dy, rz - t * dz
        unsigned = np.sqrt((fy * fy + fz * fz).min(axis=1))
        # Crossing number (even-odd rule) of a ray from the point toward +y.
        straddles = (self._edge_az > pz) != (self._edge_bz > pz)
        inside = np.logical_xor.reduce(straddles & (ry < rz * self._edge_slope), axis=1)
        return np.where(inside, -unsigned, unsigned)


@dataclass(frozen=True, eq=False)
class Workspace:
    """Axis-aligned box the needle must stay inside [m]; in 2D the x bounds are -inf / +inf."""

    min: np.ndarray  # noqa: A003 (3,) [m]
    max: np.ndarray  # noqa: A003 (3,) [m]

    def __post_init__(self) -> None:
        object.__setattr__(self, 'min', _frozen_vector(self.min, (3,), 'min'))
        object.__setattr__(self, 'max', _frozen_vector(self.max, (3,), 'max'))

    def contains(self, points: np.ndarray, tol: float = 1e-9) -> np.ndarray:
        """Return whether points (..., 3) [m] lie in the box grown by `tol` [m], shape (...)."""
        points = np.asarray(points, dtype=float)
        return np.all((points >= self.min - tol) & (points <= self.max + tol), axis=-1)


@dataclass(frozen=True)
class Tissue:
    """
    How the tissue perturbs the needle in closed-loop runs.

    :param kappa_layers: (z_min [m], z_max [m], scale) bands of the natural curvature
        multiplier; () is homogeneous tissue
    :param kappa_noise: relative std of the per-interval curvature perturbation
    :param phi_noise: std of the per-interval bevel-orientation perturbation [rad]
    """

    kappa_layers: tuple[tuple[float, float, float], ...] = ()
    kappa_noise: float = 0.0
    phi_noise: float = 0.0

    def scale_at(self, z: np.ndarray | float) -> np.ndarray | float:
        """
        Return the curvature multiplier at depth z [m]: 1.0 outside every band.

        Bands are closed intervals; where two touch, the first in file order wins.
        """
        z_arr = np.asarray(z, dtype=float)
        if not self.kappa_layers:
            out = np.ones_like(z_arr)
        else:
            bands = np.array(self.kappa_layers, dtype=float)
            inside = (z_arr[..., None] >= bands[:, 0]) & (z_arr[..., None] <= bands[:, 1])
            out = np.where(inside.any(axis=-1), bands[inside.argmax(axis=-1), 2], 1.0)
        return float(out) if out.ndim == 0 else out


@dataclass(frozen=True)
class Tracking:
    """
    The simulated tip tracker of closed-loop runs.

    :param rate_hz: measurement rate [Hz]
    :param position_noise: std per axis [m]
    :param orientation_noise: std of the orientation error [rad] (project key
        `orientation_noise_deg`)
    """

    rate_hz: float = 25.0
    position_noise: float = 0.0
    orientation_noise: float = 0.0


@dataclass(frozen=True, eq=False)
class Scene:
    """A validated scene, all in 3D world coordinates and SI units (see the module docstring)."""

    name: str
    dimension: int                      # 2 or 3
    workspace: Workspace
    entry_position: np.ndarray          # (3,) [m]
    entry_direction: np.ndarray | None  # (3,) unit, or None when the planner chooses
    kappa0: float                       # natural curvature [1/m]
    max_turn: float                     # largest orientation change in one arc [rad]
    target_radius: float                # [m]
    safety_margin: float                # [m]
    targets: tuple[Target, ...]
    obstacles: tuple[Obstacle, ...]
    tissue: Tissue = field(default_factory=Tissue)
    tracking: Tracking = field(default_factory=Tracking)
    has_tissue: bool = False            # whether the file gave `tissue`
    has_tracking: bool = False          # whether the file gave `tracking`
    # The simulated truth (core.world); None only in a preoperative scene. A scene built
    # without one gets the ideal world of its tissue, motions and tracking.
    world: World | None = None
    is_preoperative: bool = False       # made by preoperative(): what the controllers get
    # Entry choice (scene.md): the planner starts each insertion at one of these points or
    # anywhere in this box; entry_position is then the nominal point (the candidate nearest
    # to their centroid, or the region's centre) for code that needs a single one.
    entry_candidates: np.ndarray | None = None  # (K, 3) [m]
    entry_region: Workspace | None = None       # box, may be flat; 2D: x = 0
    _obstacles_t0: ObstacleSet = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, 'targets', tuple(self.targets))
        object.__setattr__(self, 'obstacles', tuple(self.obstacles))
        object.__setattr__(self, 'entry_position',
                           _frozen_vector(self.entry_position, (3,), 'entry_position'))
        if self.entry_direction is not None:
            direction = _frozen_vector(self.entry_direction, (3,), 'entry_direction')
            object.__setattr__(self, 'entry_direction', direction)
        if self.entry_candidates is not None:
            candidates = np.asarray(self.entry_candidates, dtype=float)
            object.__setattr__(self, 'entry_candidates', _frozen_vector(
                candidates, (len(candidates), 3), 'entry_candidates'))
        object.__setattr__(self, '_obstacles_t0',
                           ObstacleSet([o.at(0.0) for o in self.obstacles]))
        if self.is_preoperative:
            object.__setattr__(self, 'world', None)
        elif self.world is None:
            from .world import parse_world
            object.__setattr__(self, 'world', parse_world(
                None, kappa0=self.kappa0, tissue=self.tissue, tracking=self.tracking,
                targets=self.targets, obstacles=self.obstacles))

    def preoperative(self) -> Scene:
        """
        Return what the controllers get: the scene without its world (docs/world.md).

        Targets and obstacles are at their t = 0 positions without motion, there is no
        tissue, `tracking` holds the datasheet values, and `world` is None.
        """
        if self.is_preoperative:
            return self
        targets = tuple(Target(t.name, t.position_at(0.0)) for t in self.targets)
        obstacles = tuple(replace(o.at(0.0), motion=None) for o in self.obstacles)
        return replace(self, targets=targets, obstacles=obstacles, tissue=Tissue(),
                       tracking=Tracking(self.tracking.rate_hz, self.tracking.position_noise,
                                         self.tracking.orientation_noise),
                       has_tissue=False, world=None, is_preoperative=True)

    @property
    def planar(self) -> bool:
        """Whether this is a 2D scene (the plane x = 0)."""
        return self.dimension == 2

    def target_names(self) -> list[str]:
        """Return the target names in scene order."""
        return [target.name for target in self.targets]

    def target_positions(self, t: float = 0.0) -> np.ndarray:
        """Return the target positions at time t [s], shape (n, 3) [m], in scene order."""
        return np.array([target.position_at(t) for target in self.targets]).reshape(-1, 3)

    def obstacles_at(self, t: float = 0.0) -> ObstacleSet:
        """Return the obstacles at time t [s]; the t = 0 set (and any static set) is cached."""
        if t == 0.0 or all(o.motion is None for o in self.obstacles):
            return self._obstacles_t0
        return ObstacleSet([o.at(t) for o in self.obstacles])

    def to_world(self, vec) -> np.ndarray:
        """Return a scene vector ([y, z] in 2D, [x, y, z] in 3D), shape (..., d), in 3D."""
        vec = np.asarray(vec, dtype=float)
        if vec.shape[-1:] != (self.dimension,):
            raise ValueError(f'expected {self.dimension} numbers, got shape {vec.shape}')
        if self.planar:
            return np.concatenate([np.zeros(vec.shape[:-1] + (1,)), vec], axis=-1)
        return vec.copy()

    def from_world(self, p) -> list[float]:
        """Return world points (..., 3) as scene vectors ([y, z] in 2D), as (nested) lists."""
        p = np.asarray(p, dtype=float)
        return (p[..., 1:] if self.planar else p).tolist()


def translated(obstacle: Obstacle, delta: np.ndarray) -> Obstacle:
    """Return the obstacle moved by delta (3,) [m], without motion (a static snapshot)."""
    return Obstacle(
        obstacle.name, obstacle.kind,
        box_min=None if obstacle.box_min is None else obstacle.box_min + delta,
        box_max=None if obstacle.box_max is None else obstacle.box_max + delta,
        center=None if obstacle.center is None else obstacle.center + delta,
        radius=obstacle.radius,
        vertices=None if obstacle.vertices is None else obstacle.vertices + delta[1:])
