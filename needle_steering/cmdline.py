"""
What every `needle-steering` subcommand shares: exit codes, errors, argument types, scenes.

The command modules (cli, bench, simulate, report_cli, run_cli, replay) import this module
and never each other's internals, so no two of them import each other (docs/cli.md).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
from pathlib import Path
import sys

EXIT_OK, EXIT_FAILURE, EXIT_BAD_INPUT = 0, 1, 2


class BadInput(Exception):
    """Input the user can fix; reported on one line with exit code 2."""


class RunFailure(Exception):
    """A failure of the run itself (e.g. ROS 2 cannot start); one line, exit code 1."""


def int_arg(low: int | None = None, high: int | None = None):
    """Return an argparse type: an integer in [low, high] (None: unbounded on that side)."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f'not an integer: {text!r}') from None
        if low is not None and value < low or high is not None and value > high:
            bounds = f'at least {low}' if high is None else f'in {low}..{high}'
            raise argparse.ArgumentTypeError(f'must be {bounds}, got {value}')
        return value

    return parse


def positive_float(text: str) -> float:
    """Argparse type: a positive, finite number."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'not a number: {text!r}') from None
    if not (value > 0.0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f'must be a positive number, got {text}')
    return value


def speed_arg(text: str) -> float | None:
    """Argparse type of --speed: a positive number, or 'max' (None: as fast as possible)."""
    return None if text == 'max' else positive_float(text)


def check_output(path: str | None, what: str) -> None:
    """Refuse an output path that cannot be written, before any work is done."""
    if path is None:
        return
    p = Path(path)
    if p.is_dir():
        raise BadInput(f'{what} {path}: is a directory')
    parent = p.parent if str(p.parent) else Path('.')
    existing = parent
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir() or not os.access(existing, os.W_OK):
        raise BadInput(f'{what} {path}: cannot write there')


def write_log_json(path: Path, data: object) -> None:
    """Write a log's JSON at once (a temporary file renamed): a reader never sees half."""
    tmp = path.with_suffix(path.suffix + '.tmp')
    tmp.write_text(json.dumps(data, indent=1) + '\n', encoding='utf8')
    tmp.replace(path)


def scene_path(name: str) -> Path:
    """
    Return the file of a packaged scene.

    Looks in config/scenes of the source tree next to the package, then in
    share/needle_steering/config/scenes of the install prefix.

    :param name: scene name, with or without `.yaml`
    :raises FileNotFoundError: when neither holds it
    """
    stem = name[:-5] if name.endswith('.yaml') else name
    places = (Path(__file__).resolve().parent.parent / 'config' / 'scenes',
              Path(sys.prefix) / 'share' / 'needle_steering' / 'config' / 'scenes')
    for place in places:
        path = place / f'{stem}.yaml'
        if path.is_file():
            return path
    raise FileNotFoundError(f'scene {stem!r} not found in {" or ".join(map(str, places))}')


def config_file(name: str) -> Path:
    """Return config/NAME of the source tree next to the package, else of the installed share."""
    source = Path(__file__).resolve().parents[1] / 'config' / name
    if source.exists():
        return source
    with contextlib.suppress(Exception):  # no ament index: the source path names the problem
        from ament_index_python.packages import get_package_share_directory
        return Path(get_package_share_directory('needle_steering')) / 'config' / name
    return source


def resolve_scene(text: str) -> str:
    """
    Return the scene file for a path or a packaged scene name ('biopsy-3d-7-moving').

    A text that is neither is returned as it is, so that loading it names the missing file.
    """
    if os.path.exists(text):
        return text
    try:
        return str(scene_path(text))
    except FileNotFoundError:
        return text
