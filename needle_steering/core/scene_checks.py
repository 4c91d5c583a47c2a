"""
The checks that every part of a scene file shares, each problem a SceneError naming the key path.

A strict YAML loader (no duplicate keys; YAML 1.2 floats such as 1e-3), key paths
(`targets[2].motion.period`), and typed values: mappings with their allowed keys, lists,
finite numbers, vectors of a scene's dimension and their lift to 3D, boxes and points inside
the workspace. core.scene_yaml (the scene), core.entry_scene (its `entry`), core.world (its
`world`) and the study files use them; the records they build live in core.scene.
"""

from __future__ import annotations

from collections.abc import Mapping
import math
import numbers
import re

import numpy as np
import yaml

from .scene import SceneError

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


def describe(value: object) -> str:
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


def load_strict_yaml(text: str, source: str) -> object:
    """
    Return the document of a YAML text read strictly (_StrictLoader).

    :raises SceneError: at `source`, one line: the YAML error with its line and column, or
        nesting too deep
    """
    try:
        return yaml.load(text, Loader=_StrictLoader)
    except yaml.YAMLError as exc:
        raise SceneError(source, _yaml_message(exc)) from None
    except RecursionError:
        raise SceneError(source, 'YAML nesting too deep') from None


def _mapping(value: object, path: str, required: tuple[str, ...] = (),
             optional: tuple[str, ...] = (), what: str = '') -> Mapping:
    """Check a mapping: no unknown keys, then no missing required keys."""
    if not isinstance(value, Mapping):
        raise SceneError(path, f'expected a mapping, got {describe(value)}')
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
        raise SceneError(path, f'expected a list, got {describe(value)}')
    return list(value)


def _number(value: object, path: str) -> float:
    """Return a finite number as float; bools and strings are not numbers."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise SceneError(path, f'expected a number, got {describe(value)}')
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
        raise SceneError(path, f'expected a list of {n} numbers, got {describe(value)}')
    if len(value) != n:
        raise SceneError(path, f'expected {n} numbers, got {len(value)}')
    return np.array([_number(item, f'{path}[{i}]') for i, item in enumerate(value)])


def _name(value: object, path: str) -> str:
    if not isinstance(value, str) or not value.strip():
        raise SceneError(path, f'expected a non-empty string, got {describe(value)}')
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
