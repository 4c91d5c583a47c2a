"""
One run of a study (contracts/study.md), as a Dask worker executes it.

A `RunTask` carries the scene as its YAML text, so a worker on another machine needs the
package only, no shared file system. `run_task` parses the scene with the task's world, runs
the same in-process closed loop `needle-steering simulate` runs for that scene, world,
strategy and seed (core.closed_loop.run_closed_loop, no wall budget, so a seed gives the same
run on any machine), reports it as core.report does for `simulate`, and returns it as one
row of results.csv. A run that raises comes back as a row with its error, so one bad run does
not stop a study of thousands.

This module sits below the `study` command and imports the core only (and no Dask): it is
what a worker process imports.
"""

from __future__ import annotations

from dataclasses import dataclass
import functools
import inspect
import math
import time

import numpy as np

from .core.report import report_from_record
from .core.scene import Scene, SceneError
from .core.scene_checks import load_strict_yaml
from .core.scene_yaml import parse_scene

# The columns of results.csv, in contract order (study.md).
COLUMNS = ('scene', 'world', 'strategy', 'seed', 'targets', 'reached', 'error_mean_m',
           'error_max_m', 'insertion_length_m', 'min_clearance_m', 'duration_s', 'retries',
           'wall_s', 'error')
# The columns that name a run; the others are its outcome.
KEY_COLUMNS = ('scene', 'world', 'strategy', 'seed')
IDEAL = 'ideal'


@dataclass(frozen=True)
class RunTask:
    """
    One run of a study: a scene (as text), a world preset, a strategy and a seed.

    :ivar scene: the scene's name (the `scene` column)
    :ivar source: where the scene came from (the path in the study file), for messages
    :ivar text: the scene file's YAML text
    :ivar world: world preset (world.md) that overrides the scene's own
    :ivar strategy: 'multi' or 'sequential'
    :ivar seed: the run's seed
    :ivar delta: replanning interval Delta [s]
    :ivar targets: the scene's number of targets (so a failed row still says it)
    """

    scene: str
    source: str
    text: str
    world: str
    strategy: str
    seed: int
    delta: float
    targets: int

    @property
    def key(self) -> tuple[str, str, str, int]:
        """Return (scene, world, strategy, seed): what names the run in results.csv."""
        return self.scene, self.world, self.strategy, self.seed


def parse_scene_with_world(doc: object, source: str, world: str | None) -> Scene:
    """
    Return core.scene_yaml.parse_scene(doc, source, world=world).

    Until the world model (issue 9) gives parse_scene its `world` parameter, a preset other
    than None or 'ideal' cannot be honoured and is refused rather than silently run ideal.
    """
    if 'world' in inspect.signature(parse_scene).parameters:
        return parse_scene(doc, source, world=world)
    if world not in (None, IDEAL):
        raise SceneError('world', f'preset {world!r} needs the world model, which this build '
                                  f'of needle_steering does not have (only {IDEAL!r} runs)')
    return parse_scene(doc, source)


def scene_from_text(text: str, source: str, world: str | None = None) -> Scene:
    """
    Validate a scene file's text as core.scene_yaml.load_scene does and return the scene.

    :param text: the YAML text
    :param source: the file it came from (the key path of document-level problems)
    :param world: world preset overriding the scene's, or None
    :raises SceneError: naming the key path of the first broken rule
    """
    doc = load_strict_yaml(text, source)
    return parse_scene_with_world(doc, source, world)


@functools.lru_cache(maxsize=16)
def _scene(text: str, source: str, world: str) -> Scene:
    # A worker parses each (scene, world) once, not once per seed.
    return scene_from_text(text, source, world)


def _run_closed_loop(scene: Scene, strategy: str, seed: int, delta: float):
    """Run one closed loop (a seam: tests replace it by a fast fake)."""
    from .core.closed_loop import run_closed_loop
    return run_closed_loop(scene, strategy=strategy, seed=seed, delta=delta)


def _one_line(text: str) -> str:
    return ' '.join(str(text).split())


def row_from_report(task: RunTask, report: dict, retries: int, wall_s: float) -> dict:
    """
    Return the results.csv row of a completed run.

    The targeting error is the report's (topics.md: true tip to true target at the nearest
    samples of the `target_reached` event), over the targets the run reached; the mean and
    max are empty when it reached none, the clearance when the scene has no obstacles.
    """
    errors = [t['error_m'] for t in report['targets'] if t['reached']]
    return {
        'scene': task.scene, 'world': task.world, 'strategy': task.strategy,
        'seed': task.seed, 'targets': len(report['targets']), 'reached': len(errors),
        'error_mean_m': float(np.mean(errors)) if errors else None,
        'error_max_m': float(np.max(errors)) if errors else None,
        'insertion_length_m': float(report['insertion_length_m']),
        'min_clearance_m': report['min_obstacle_clearance_m'],
        'duration_s': float(report['duration_s']),
        'retries': int(retries), 'wall_s': float(wall_s), 'error': '',
    }


def failed_row(task: RunTask, error: str, wall_s: float | None = None) -> dict:
    """Return the row of a run that did not complete: its key, its targets and its error."""
    row = dict.fromkeys(COLUMNS)
    row.update(scene=task.scene, world=task.world, strategy=task.strategy, seed=task.seed,
               targets=task.targets, wall_s=wall_s, error=_one_line(error) or 'failed')
    return row


def run_task(task: RunTask) -> dict:
    """Run one study run on this process and return its results.csv row (never raises)."""
    t0 = time.perf_counter()
    try:
        scene = _scene(task.text, task.source, task.world)
        record = _run_closed_loop(scene, task.strategy, task.seed, task.delta)
        report = report_from_record(record)
        retries = sum(1 for e in record.events if e.event == 'target_missed')
        return row_from_report(task, report, retries, time.perf_counter() - t0)
    except Exception as exc:  # noqa: BLE001 - recorded in the row; the study goes on
        return failed_row(task, f'{type(exc).__name__}: {exc}', time.perf_counter() - t0)


# --- results.csv cells ---------------------------------------------------------------------------

_INT_COLUMNS = ('seed', 'targets', 'reached', 'retries')
_FLOAT_COLUMNS = ('error_mean_m', 'error_max_m', 'insertion_length_m', 'min_clearance_m',
                  'duration_s', 'wall_s')


def format_cell(value: object) -> str:
    """Return a value as its results.csv text: floats round-trip exactly, None is empty."""
    if value is None:
        return ''
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else ''
    return str(value)


def parse_row(cells: dict) -> dict:
    """Return a results.csv row (text cells) with numbers as numbers and empty cells None."""
    row = {}
    for column in COLUMNS:
        text = cells.get(column) or ''
        if column in _INT_COLUMNS:
            row[column] = int(text) if text else None
        elif column in _FLOAT_COLUMNS:
            row[column] = float(text) if text else None
        else:
            row[column] = text
    return row
