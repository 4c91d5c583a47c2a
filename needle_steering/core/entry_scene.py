"""
A scene's `entry` key: one position, candidates or a region (scene.md), and its direction.

core.scene_yaml parses the rest of a scene and calls these; core.entry_choice is what the planners
make of the entry points. Every problem is a SceneError naming the key path, like the rest of
a scene's.
"""

from __future__ import annotations

import numpy as np

from .scene import SceneError, Workspace
from .scene_checks import _axes, _check_inside, _lift, _list, _mapping, _vector

ENTRY_POINTS = ('position', 'candidates', 'region')


def parse_entry(value: object, low: np.ndarray, high: np.ndarray, dimension: int) -> tuple:
    """
    Return (entry mapping, nominal position, candidates (K, 3) or None, region or None).

    `entry` has exactly one of position, candidates and region (scene.md); every point, and
    the region, lies inside the workspace. Vectors come back lifted to 3D but the nominal
    position, which the caller lifts.
    """
    entry = _mapping(value, 'entry', (), ENTRY_POINTS + ('direction',))
    given = [k for k in ENTRY_POINTS if k in entry]
    if not given:
        raise SceneError('entry.position', 'required key missing (or give entry.candidates '
                                           'or entry.region instead)')
    if len(given) > 1:
        raise SceneError(f'entry.{given[1]}', f'give only one of entry.{given[0]} and '
                                              f'entry.{given[1]} (scene.md: exactly one of '
                                              'position, candidates, region)')
    if 'position' in entry:
        position = _vector(entry['position'], 'entry.position', dimension)
        _check_inside(position, low, high, 'entry.position', dimension)
        return entry, position, None, None
    if 'candidates' in entry:
        items = _list(entry['candidates'], 'entry.candidates')
        if not items:
            raise SceneError('entry.candidates', 'expected at least one point')
        points = []
        for i, item in enumerate(items):
            point = _vector(item, f'entry.candidates[{i}]', dimension)
            _check_inside(point, low, high, f'entry.candidates[{i}]', dimension)
            points.append(point)
        points = np.array(points)
        nominal = points[int(np.argmin(np.linalg.norm(points - points.mean(axis=0), axis=1)))]
        return entry, nominal, np.array([_lift(p, dimension) for p in points]), None
    region = _mapping(entry['region'], 'entry.region', ('min', 'max'))
    lo = _vector(region['min'], 'entry.region.min', dimension)
    hi = _vector(region['max'], 'entry.region.max', dimension)
    for axis, a, b in zip(_axes(dimension), lo, hi):
        if b < a:
            raise SceneError('entry.region.max', f'must be >= entry.region.min on every axis '
                                                 f'({axis}: {b:g} < {a:g})')
    _check_inside(lo, low, high, 'entry.region.min', dimension)
    _check_inside(hi, low, high, 'entry.region.max', dimension)
    box = Workspace(_lift(lo, dimension), _lift(hi, dimension))
    return entry, 0.5 * (lo + hi), None, box


def parse_entry_direction(entry: dict, dimension: int) -> np.ndarray | None:
    """Return the unit entry direction (3,) of an `entry` mapping, None without one."""
    if 'direction' not in entry:
        return None
    direction = _lift(_vector(entry['direction'], 'entry.direction', dimension), dimension)
    norm = float(np.linalg.norm(direction))
    if norm == 0.0:
        raise SceneError('entry.direction', 'must not be zero')
    return direction / norm


def check_entry_outside_obstacles(scene) -> None:
    """
    Refuse an entry point strictly inside an obstacle at t = 0 (a SceneError).

    Every candidate is checked; of a region its centre (the nominal entry), of a position
    the position. On the surface or within the safety margin is accepted: margins are for
    the planners.
    """
    if scene.entry_candidates is not None:
        points = [(f'entry.candidates[{i}]', p) for i, p in enumerate(scene.entry_candidates)]
    elif scene.entry_region is not None:
        points = [('entry.region', scene.entry_position)]   # its centre, the nominal entry
    else:
        points = [('entry.position', scene.entry_position)]
    for path, point in points:
        inside = scene.obstacles_at(0.0).distances(point) < 0.0
        if inside.any():
            hit = scene.obstacles[int(np.argmax(inside))].name
            what = 'centre ' if path == 'entry.region' else ''
            raise SceneError(path, f'{what}inside obstacle {hit!r} at t = 0')
