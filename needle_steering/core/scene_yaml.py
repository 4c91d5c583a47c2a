"""
Reading and validating scene files: `load_scene` (a YAML file) and `parse_scene` (a document).

Every broken rule of docs/scene.md is refused with one `SceneError` naming the key path, before
anything runs; the `entry` key is parsed by core.entry_scene, the `world` key by core.world,
and the checks they share are core.scene_checks. The records built here (`Scene`, `Target`,
`Obstacle`, ...) and the lift of 2D scenes to 3D are described in core.scene.
"""

from __future__ import annotations

from collections.abc import Mapping
import math
import os

import numpy as np

from .entry_scene import check_entry_outside_obstacles, parse_entry, parse_entry_direction
from .scene import (Motion, MOTION_KINDS, Obstacle, OBSTACLE_KINDS, Scene, SceneError, Target,
                    Tissue, Tracking, Workspace)
from .scene_checks import (_check_increasing, _check_inside, describe, _lift, _list, _mapping,
                           _name, _non_negative, _number, _positive, _show, _vector,
                           load_strict_yaml)
from .world import check_preset, parse_world, with_keys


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
    doc = load_strict_yaml(text, source)
    return parse_scene(doc, source, world, world_keys)


_TOP_REQUIRED = ('name', 'dimension', 'workspace', 'entry', 'needle', 'targets')
_TOP_OPTIONAL = ('target_radius', 'safety_margin', 'obstacles', 'tissue', 'tracking', 'world')


def _parse_motion(value: object, path: str, dimension: int) -> Motion:
    if not isinstance(value, Mapping):
        raise SceneError(path, f'expected a mapping, got {describe(value)}')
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
    shown = _show(kind) if isinstance(kind, str) else describe(kind)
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
    if world is not None:
        check_preset(world)
    if doc is None:
        raise SceneError(source, 'empty scene file')
    if not isinstance(doc, Mapping):
        raise SceneError(source, f'expected a mapping at the top level, got {describe(doc)}')
    spec = _mapping(doc, '', _TOP_REQUIRED, _TOP_OPTIONAL)
    name = _name(spec['name'], 'name')
    dimension = spec['dimension']
    if isinstance(dimension, bool) or dimension not in (2, 3) or isinstance(dimension, float):
        raise SceneError('dimension', f'expected 2 or 3, got {describe(dimension)}')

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
