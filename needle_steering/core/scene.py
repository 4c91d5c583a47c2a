"""
Scene files: loading, validation, and the collision geometry of obstacles.

A scene (docs/scene.md) is one procedure: workspace, needle, entry point, targets and
obstacles, and for closed-loop runs the tissue and the tracker. `load_scene` reads a YAML file
and refuses any broken rule with one `SceneError` naming the key path, before anything runs
(the `entry` key is parsed by core.entry_scene, the `world` key by core.world).

Everything is lifted to 3D at load time: a 2D vector [y, z] is the point [0, y, z] of the plane
x = 0; 2D workspaces and boxes span all x, and polygons are measured in the (y, z) plane, so
2D obstacles are prisms along x. `ObstacleSet` stacks the obstacles of one time into arrays, so
the planners' hot loops test many points against every obstacle in a few numpy calls.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
import math
import numbers
import os
import re
from typing import TYPE_CHECKING

import numpy as np
import yaml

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


# --- YAML loading -----------------------------------------------------------------------------

_PLAIN_KEY = re.compile(r'[A-Za-z_][A-Za-z0-9_-]*\Z')


def _show(value: object, limit: int = 40) -> str:
    """Return a short one-line repr."""
    text = repr(value)
    return text if len(text) <= limit else text[:limit - 3] + '...'


def _key(path: str, key: object) -> str:
    """Return the key path of `key` inside the mapping at `path`."""
    if isinstance(key, str) and _PLAIN_KEY.match(key):
        return f'{path}.{key}' if path else key
    return f'{path}[{_show(key)}]'


def _describe(value: object) -> str:
    """Name a YAML value's type for messages, with the value when it is short."""
    if value is None:
        return 'null'
    if isinstance(value, bool):
        return f'bool {str(value).lower()}'
    if isinstance(value, str):
        return f'string {_show(value)}'
    if isinstance(value, Mapping):
        return 'a mapping'
    if isinstance(value, (list, tuple)):
        return f'a list of {len(value)}'
    if isinstance(value, numbers.Number):
        return _show(value)
    return type(value).__name__


class _StrictLoader(yaml.SafeLoader):
    """A SafeLoader that refuses duplicate mapping keys and reads YAML 1.2 floats like 1e-3."""

    def construct_document(self, node: yaml.Node) -> object:
        _check_duplicate_keys(node)
        return super().construct_document(node)


# PyYAML follows YAML 1.1, where 1e-3 and 1.0e5 are strings; YAML 1.2 (and every user) reads
# them as numbers.
_StrictLoader.add_implicit_resolver(
    'tag:yaml.org,2002:float',
    re.compile(r'^[-+]?[0-9][0-9_]*(?:\.[0-9_]*)?[eE][-+]?[0-9]+$'),
    list('-+0123456789'))

_MERGE_TAG = 'tag:yaml.org,2002:merge'


def _check_duplicate_keys(root: yaml.Node) -> None:
    """Raise SceneError at the key path of the first repeated key of any mapping."""
    stack = [(root, '')]
    seen_nodes = set()
    while stack:
        node, path = stack.pop()
        if id(node) in seen_nodes:  # aliases share nodes, and may be recursive
            continue
        seen_nodes.add(id(node))
        if isinstance(node, yaml.SequenceNode):
            stack.extend((item, f'{path}[{i}]') for i, item in enumerate(node.value))
        elif isinstance(node, yaml.MappingNode):
            first_lines = {}
            children = []
            for key_node, value_node in node.value:
                if not isinstance(key_node, yaml.ScalarNode) or key_node.tag == _MERGE_TAG:
                    continue
                child = _key(path, key_node.value)
                ident = (key_node.tag, key_node.value)
                line = key_node.start_mark.line + 1
                if ident in first_lines:
                    raise SceneError(child, f'duplicate key (first at line {first_lines[ident]},'
                                            f' again at line {line})')
                first_lines[ident] = line
                children.append((value_node, child))
            stack.extend(reversed(children))


def _yaml_message(exc: yaml.YAMLError) -> str:
    """Return a one-line description of a PyYAML error, with its line and column."""
    if isinstance(exc, yaml.reader.ReaderError):
        character = exc.character if isinstance(exc.character, int) else ord(exc.character)
        return (f'not a YAML text file: {exc.reason} (character #x{character:04x} at '
                f'position {exc.position})')
    if isinstance(exc, yaml.MarkedYAMLError):
        mark = exc.problem_mark or exc.context_mark
        where = f' at line {mark.line + 1}, column {mark.column + 1}' if mark else ''
        what = ', '.join(part for part in (exc.context, exc.problem) if part)
        return f'YAML error{where}: {what}'
    return f'YAML error: {exc}'


def load_scene(path: str | os.PathLike, world: str | None = None, world_keys=()) -> Scene:
    """
    Read, validate and return the scene in a YAML file.

    :param world: a world preset overriding the file's `world.preset` (the CLI's --world)
    :param world_keys: (key path, value) pairs set over the file's `world` keys, e.g.
        (('tracker.dof', 5),) (the CLI's --world-key)
    :raises SceneError: for a file that cannot be read or a scene that breaks a rule
    """
    source = os.fsdecode(os.fspath(path))
    try:
        with open(source, 'rb') as stream:
            data = stream.read()
    except FileNotFoundError:
        raise SceneError(source, 'no such file') from None
    except IsADirectoryError:
        raise SceneError(source, 'is a directory, not a scene file') from None
    except (OSError, ValueError) as exc:
        raise SceneError(source, f'cannot read: {getattr(exc, "strerror", None) or exc}') from None
    try:
        text = data.decode('utf-8-sig')
    except UnicodeDecodeError as exc:
        raise SceneError(source, f'not UTF-8 text (byte 0x{data[exc.start]:02x} at offset '
                                 f'{exc.start})') from None
    try:
        doc = yaml.load(text, Loader=_StrictLoader)
    except yaml.YAMLError as exc:
        raise SceneError(source, _yaml_message(exc)) from None
    except RecursionError:
        raise SceneError(source, 'YAML nesting too deep') from None
    return parse_scene(doc, source, world, world_keys)


# --- Validation -------------------------------------------------------------------------------

_TOP_REQUIRED = ('name', 'dimension', 'workspace', 'entry', 'needle', 'targets')
_TOP_OPTIONAL = ('target_radius', 'safety_margin', 'obstacles', 'tissue', 'tracking', 'world')


def _mapping(value: object, path: str, required: tuple[str, ...] = (),
             optional: tuple[str, ...] = (), what: str = '') -> Mapping:
    """Check a mapping: no unknown keys, then no missing required keys."""
    if not isinstance(value, Mapping):
        raise SceneError(path, f'expected a mapping, got {_describe(value)}')
    allowed = required + optional
    for key in value:
        if key not in allowed:
            raise SceneError(_key(path, key),
                             f'unknown key{what} (allowed: {", ".join(allowed)})')
    for key in required:
        if key not in value:
            raise SceneError(_key(path, key), 'required key missing')
    return value


def _list(value: object, path: str) -> list:
    if not isinstance(value, (list, tuple)):
        raise SceneError(path, f'expected a list, got {_describe(value)}')
    return list(value)


def _number(value: object, path: str) -> float:
    """Return a finite number as float; bools and strings are not numbers."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise SceneError(path, f'expected a number, got {_describe(value)}')
    try:
        number = float(value)
    except OverflowError:
        number = math.inf
    if not math.isfinite(number):
        raise SceneError(path, f'must be finite, got {number}')
    return number


def _positive(value: object, path: str) -> float:
    number = _number(value, path)
    if number <= 0.0:
        raise SceneError(path, f'must be positive, got {number:g}')
    return number


def _non_negative(value: object, path: str) -> float:
    number = _number(value, path)
    if number < 0.0:
        raise SceneError(path, f'must be >= 0, got {number:g}')
    return number


def _vector(value: object, path: str, n: int) -> np.ndarray:
    """Return a list of exactly n finite numbers as an array, shape (n,)."""
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if not isinstance(value, (list, tuple)):
        raise SceneError(path, f'expected a list of {n} numbers, got {_describe(value)}')
    if len(value) != n:
        raise SceneError(path, f'expected {n} numbers, got {len(value)}')
    return np.array([_number(item, f'{path}[{i}]') for i, item in enumerate(value)])


def _name(value: object, path: str) -> str:
    if not isinstance(value, str) or not value.strip():
        raise SceneError(path, f'expected a non-empty string, got {_describe(value)}')
    return value


def _axes(dimension: int) -> str:
    return 'yz' if dimension == 2 else 'xyz'


def _lift(vec: np.ndarray, dimension: int, x: float = 0.0) -> np.ndarray:
    """Return a scene vector in 3D: [y, z] -> [x, y, z] in 2D."""
    return np.concatenate([[x], vec]) if dimension == 2 else vec


def _check_increasing(low: np.ndarray, high: np.ndarray, path: str, low_name: str,
                      dimension: int) -> None:
    """Refuse a box whose max does not exceed its min on every axis."""
    for axis, lo, hi in zip(_axes(dimension), low, high):
        if not hi > lo:
            raise SceneError(path, f'must be greater than {low_name} on every axis '
                                   f'({axis}: {hi:g} <= {lo:g})')


def _check_inside(vec: np.ndarray, low: np.ndarray, high: np.ndarray, path: str,
                  dimension: int) -> None:
    """Refuse a point outside the workspace (closed box)."""
    for axis, v, lo, hi in zip(_axes(dimension), vec, low, high):
        if v < lo or v > hi:
            side = f'< workspace.min {lo:g}' if v < lo else f'> workspace.max {hi:g}'
            raise SceneError(path, f'outside the workspace ({axis} = {v:g} {side})')


def _parse_motion(value: object, path: str, dimension: int) -> Motion:
    if not isinstance(value, Mapping):
        raise SceneError(path, f'expected a mapping, got {_describe(value)}')
    if 'kind' not in value:
        raise SceneError(f'{path}.kind', 'required key missing')
    kind = value['kind']
    if kind == 'linear':
        _mapping(value, path, ('kind', 'velocity'), what=' for a linear motion')
        velocity = _vector(value['velocity'], f'{path}.velocity', dimension)
        return Motion('linear', velocity=_lift(velocity, dimension))
    if kind == 'sinusoid':
        _mapping(value, path, ('kind', 'amplitude', 'period'), ('phase',),
                 what=' for a sinusoid motion')
        amplitude = _vector(value['amplitude'], f'{path}.amplitude', dimension)
        period = _positive(value['period'], f'{path}.period')
        phase = _number(value.get('phase', 0.0), f'{path}.phase')
        return Motion('sinusoid', amplitude=_lift(amplitude, dimension), period=period,
                      phase=phase)
    shown = _show(kind) if isinstance(kind, str) else _describe(kind)
    raise SceneError(f'{path}.kind', f'unknown motion kind {shown} '
                                     f'(allowed: {", ".join(MOTION_KINDS)})')


def _parse_obstacle(value: object, path: str, dimension: int) -> Obstacle:
    spec = _mapping(value, path, ('name',), OBSTACLE_KINDS + ('motion',))
    name = _name(spec['name'], f'{path}.name')
    shapes = [kind for kind in OBSTACLE_KINDS if kind in spec]
    if len(shapes) != 1:
        got = ', '.join(shapes) if shapes else 'none'
        raise SceneError(path, f'give exactly one of box, sphere, polygon (got {got})')
    kind = shapes[0]
    shape_path = f'{path}.{kind}'
    motion = (_parse_motion(spec['motion'], f'{path}.motion', dimension)
              if 'motion' in spec else None)
    if kind == 'box':
        box = _mapping(spec['box'], shape_path, ('min', 'max'))
        low = _vector(box['min'], f'{shape_path}.min', dimension)
        high = _vector(box['max'], f'{shape_path}.max', dimension)
        _check_increasing(low, high, f'{shape_path}.max', 'box.min', dimension)
        return Obstacle(name, 'box', box_min=_lift(low, dimension, -math.inf),
                        box_max=_lift(high, dimension, math.inf), motion=motion)
    if kind == 'sphere':
        sphere = _mapping(spec['sphere'], shape_path, ('center', 'radius'))
        center = _vector(sphere['center'], f'{shape_path}.center', dimension)
        radius = _positive(sphere['radius'], f'{shape_path}.radius')
        return Obstacle(name, 'sphere', center=_lift(center, dimension), radius=radius,
                        motion=motion)
    if dimension != 2:
        raise SceneError(shape_path, f'polygons are 2D only (this scene has dimension '
                                     f'{dimension})')
    polygon = _mapping(spec['polygon'], shape_path, ('vertices',))
    vertices_path = f'{shape_path}.vertices'
    items = _list(polygon['vertices'], vertices_path)
    if len(items) < 3:
        raise SceneError(vertices_path, f'expected at least 3 vertices, got {len(items)}')
    vertices = np.array([_vector(v, f'{vertices_path}[{j}]', 2) for j, v in enumerate(items)])
    y, z = vertices[:, 0], vertices[:, 1]
    twice_area = np.dot(y, np.roll(z, -1)) - np.dot(z, np.roll(y, -1))  # shoelace formula
    extent = float(np.ptp(vertices, axis=0).max())
    if abs(twice_area) <= 1e-12 * extent * extent:
        raise SceneError(vertices_path, 'polygon has zero area')
    return Obstacle(name, 'polygon', vertices=vertices, motion=motion)


def _parse_tissue(value: object) -> Tissue:
    spec = _mapping(value, 'tissue', (), ('kappa_layers', 'kappa_noise', 'phi_noise_deg'))
    layers = []
    for i, item in enumerate(_list(spec.get('kappa_layers', []), 'tissue.kappa_layers')):
        path = f'tissue.kappa_layers[{i}]'
        layer = _mapping(item, path, ('z_min', 'z_max', 'scale'))
        z_min = _number(layer['z_min'], f'{path}.z_min')
        z_max = _number(layer['z_max'], f'{path}.z_max')
        if not z_max > z_min:
            raise SceneError(f'{path}.z_max', f'must be greater than z_min ({z_max:g} <= '
                                              f'{z_min:g})')
        scale = _positive(layer['scale'], f'{path}.scale')
        for j, (other_min, other_max, _) in enumerate(layers):
            if z_min < other_max and other_min < z_max:
                raise SceneError(path, f'overlaps tissue.kappa_layers[{j}] ({other_min:g} to '
                                       f'{other_max:g})')
        layers.append((z_min, z_max, scale))
    return Tissue(
        kappa_layers=tuple(layers),
        kappa_noise=_non_negative(spec.get('kappa_noise', 0.0), 'tissue.kappa_noise'),
        phi_noise=math.radians(
            _non_negative(spec.get('phi_noise_deg', 0.0), 'tissue.phi_noise_deg')))


def _parse_tracking(value: object) -> Tracking:
    spec = _mapping(value, 'tracking', (),
                    ('rate_hz', 'position_noise', 'orientation_noise_deg'))
    return Tracking(
        rate_hz=_positive(spec.get('rate_hz', 25.0), 'tracking.rate_hz'),
        position_noise=_non_negative(spec.get('position_noise', 0.0),
                                     'tracking.position_noise'),
        orientation_noise=math.radians(_non_negative(
            spec.get('orientation_noise_deg', 0.0), 'tracking.orientation_noise_deg')))


def parse_scene(doc: object, source: str = '<scene>', world: str | None = None,
                world_keys=()) -> Scene:
    """
    Validate a loaded YAML document and return the scene.

    :param doc: the document (nested dicts and lists, as yaml.safe_load returns)
    :param source: name used as the key path of document-level problems (the file path)
    :param world: a world preset (core.world.PRESET_NAMES) overriding the document's
        `world.preset`; None: the document's (ideal without a `world` key)
    :param world_keys: (key path, value) pairs set over the document's `world` keys
    :raises SceneError: naming the key path of the first broken rule
    """
    from .entry_scene import check_entry_outside_obstacles, parse_entry, parse_entry_direction
    from .world import check_preset, parse_world, with_keys
    if world is not None:
        check_preset(world)
    if doc is None:
        raise SceneError(source, 'empty scene file')
    if not isinstance(doc, Mapping):
        raise SceneError(source, f'expected a mapping at the top level, got {_describe(doc)}')
    spec = _mapping(doc, '', _TOP_REQUIRED, _TOP_OPTIONAL)
    name = _name(spec['name'], 'name')
    dimension = spec['dimension']
    if isinstance(dimension, bool) or dimension not in (2, 3) or isinstance(dimension, float):
        raise SceneError('dimension', f'expected 2 or 3, got {_describe(dimension)}')

    workspace = _mapping(spec['workspace'], 'workspace', ('min', 'max'))
    low = _vector(workspace['min'], 'workspace.min', dimension)
    high = _vector(workspace['max'], 'workspace.max', dimension)
    _check_increasing(low, high, 'workspace.max', 'workspace.min', dimension)

    needle = _mapping(spec['needle'], 'needle', ('kappa0',), ('max_turn_deg',))
    kappa0 = _positive(needle['kappa0'], 'needle.kappa0')
    max_turn_deg = _number(needle.get('max_turn_deg', 90.0), 'needle.max_turn_deg')
    if not 0.0 < max_turn_deg <= 180.0:
        raise SceneError('needle.max_turn_deg', f'must be in (0, 180], got {max_turn_deg:g}')

    entry, entry_position, entry_candidates, entry_region = parse_entry(
        spec['entry'], low, high, dimension)
    entry_direction = parse_entry_direction(entry, dimension)

    target_radius = _positive(spec.get('target_radius', 0.001), 'target_radius')
    safety_margin = _non_negative(spec.get('safety_margin', 0.0), 'safety_margin')

    targets = []
    target_index = {}
    items = _list(spec['targets'], 'targets')
    if not items:
        raise SceneError('targets', 'expected at least one target')
    for i, item in enumerate(items):
        path = f'targets[{i}]'
        target = _mapping(item, path, ('name', 'position'), ('motion',))
        target_name = _name(target['name'], f'{path}.name')
        if target_name in target_index:
            raise SceneError(f'{path}.name', f'duplicate target name {target_name!r} (also '
                                             f'targets[{target_index[target_name]}])')
        target_index[target_name] = i
        position = _vector(target['position'], f'{path}.position', dimension)
        _check_inside(position, low, high, f'{path}.position', dimension)
        motion = (_parse_motion(target['motion'], f'{path}.motion', dimension)
                  if 'motion' in target else None)
        targets.append(Target(target_name, _lift(position, dimension), motion))

    obstacles = []
    obstacle_index = {}
    for i, item in enumerate(_list(spec.get('obstacles', []), 'obstacles')):
        obstacle = _parse_obstacle(item, f'obstacles[{i}]', dimension)
        if obstacle.name in obstacle_index:
            raise SceneError(f'obstacles[{i}].name',
                             f'duplicate obstacle name {obstacle.name!r} (also '
                             f'obstacles[{obstacle_index[obstacle.name]}])')
        obstacle_index[obstacle.name] = i
        obstacles.append(obstacle)

    tissue = _parse_tissue(spec['tissue']) if 'tissue' in spec else Tissue()
    tracking = _parse_tracking(spec['tracking']) if 'tracking' in spec else Tracking()
    resolved = parse_world(with_keys(spec.get('world'), world_keys), kappa0=kappa0,
                           tissue=tissue, tracking=tracking, targets=tuple(targets),
                           obstacles=tuple(obstacles), preset=world)
    scene = Scene(
        name=name, dimension=dimension,
        workspace=Workspace(_lift(low, dimension, -math.inf), _lift(high, dimension, math.inf)),
        entry_position=_lift(entry_position, dimension), entry_direction=entry_direction,
        kappa0=kappa0, max_turn=math.radians(max_turn_deg), target_radius=target_radius,
        safety_margin=safety_margin, targets=tuple(targets), obstacles=tuple(obstacles),
        tissue=tissue, tracking=tracking, has_tissue='tissue' in spec,
        has_tracking='tracking' in spec, world=resolved,
        entry_candidates=entry_candidates, entry_region=entry_region)
    check_entry_outside_obstacles(scene)
    return scene


def translated(obstacle: Obstacle, delta: np.ndarray) -> Obstacle:
    """Return the obstacle moved by delta (3,) [m], without motion (a static snapshot)."""
    return Obstacle(
        obstacle.name, obstacle.kind,
        box_min=None if obstacle.box_min is None else obstacle.box_min + delta,
        box_max=None if obstacle.box_max is None else obstacle.box_max + delta,
        center=None if obstacle.center is None else obstacle.center + delta,
        radius=obstacle.radius,
        vertices=None if obstacle.vertices is None else obstacle.vertices + delta[1:])
