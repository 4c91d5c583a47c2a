"""
`needle-steering study`: many closed-loop runs on a Dask cluster (contracts/study.md).

A study is the cross product of scenes, worlds, strategies and seeds; each element is one
in-process closed-loop run, a task of its own (study_run.run_task) with the scene sent as
text, so workers on other machines need the package and nothing else. By default the tasks
go to a local Dask cluster (one worker process per core); `--scheduler` sends them to an
existing one. Rows are appended to DIR/results.csv as runs finish, so an interrupted study
loses no finished run, and a rerun with the same DIR runs only the rows that are missing.
DIR/summary.md and the figures of the realism ladder (study_summary) are made from every row
of the study at the end.
"""

from __future__ import annotations

import argparse
import csv
from dataclasses import dataclass
import hashlib
import io
import json
import math
import numbers
import os
from pathlib import Path
import sys
import time


from .cmdline import BadInput, int_arg, RunFailure
from .core.plan import write_json_atomic
from .core.scene import SceneError
from .core.scene_checks import describe, load_strict_yaml
from .study_run import COLUMNS, format_cell, IDEAL, parse_row, RunTask, scene_from_text

STRATEGIES = ('multi', 'sequential')
# world.md's presets; the world model's own list when it is there.
KNOWN_WORLDS = ('ideal', 'clinical', 'hard')
RESULTS, SUMMARY, INPUTS = 'results.csv', 'summary.md', 'inputs.json'
CONNECT_TIMEOUT = '20s'  # to reach a --scheduler
_TOP_KEYS = ('name', 'scenes', 'worlds', 'strategies', 'seeds', 'delta')


@dataclass(frozen=True)
class StudyScene:
    """A scene of a study: as written in the study file, its file, text and name."""

    given: str
    path: str
    text: str
    name: str
    targets: int
    target_radius: float


@dataclass(frozen=True)
class Study:
    """A validated study file (contracts/study.md)."""

    name: str
    source: str
    scenes: tuple[StudyScene, ...]
    worlds: tuple[str, ...]
    strategies: tuple[str, ...]
    seeds: tuple[int, ...]
    delta: float

    def tasks(self) -> list[RunTask]:
        """
        Return every run of the study.

        Seeds vary slowest, so that the rows of an interrupted study cover every scene,
        world and strategy about equally.
        """
        return [RunTask(scene.name, scene.path, scene.text, world, strategy, seed, self.delta,
                        scene.targets)
                for seed in self.seeds for scene in self.scenes for world in self.worlds
                for strategy in self.strategies]


# --- The study file ------------------------------------------------------------------------------

def read_text(path: str) -> str:
    """Return a UTF-8 text file's content; a file that cannot be read is a SceneError."""
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise SceneError(path, 'no such file') from None
    except IsADirectoryError:
        raise SceneError(path, 'is a directory, not a file') from None
    except OSError as exc:
        raise SceneError(path, f'cannot read: {exc.strerror or exc}') from None
    try:
        return data.decode('utf-8-sig')
    except UnicodeDecodeError as exc:
        raise SceneError(path, f'not UTF-8 text (byte 0x{data[exc.start]:02x} at offset '
                               f'{exc.start})') from None


def _integer(value: object, path: str, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise SceneError(path, f'expected an integer, got {describe(value)}')
    if value < low:
        raise SceneError(path, f'must be at least {low}, got {value}')
    return value


def _names(value: object, path: str, allowed: tuple[str, ...] | None = None,
           noun: str = '') -> tuple[str, ...]:
    """Check a non-empty list of distinct non-empty strings (from `allowed` when given)."""
    if not isinstance(value, list):
        raise SceneError(path, f'expected a list, got {describe(value)}')
    if not value:
        raise SceneError(path, 'expected at least one entry')
    seen: dict[str, int] = {}
    for i, item in enumerate(value):
        if not isinstance(item, str) or not item:
            raise SceneError(f'{path}[{i}]', f'expected a non-empty string, got '
                                             f'{describe(item)}')
        if allowed is not None and item not in allowed:
            raise SceneError(f'{path}[{i}]', f'unknown {noun} {item!r} '
                                             f'(allowed: {", ".join(allowed)})')
        if item in seen:
            raise SceneError(f'{path}[{i}]', f'{item!r} is also {path}[{seen[item]}]')
        seen[item] = i
    return tuple(value)


def known_worlds() -> tuple[str, ...]:
    """Return the world presets this build knows (world.md), the world model's when present."""
    try:
        from .core.world import PRESETS
    except ImportError:
        return KNOWN_WORLDS
    return tuple(PRESETS)


def parse_study(doc: object, source: str) -> dict:
    """
    Validate a loaded study document; return its fields (scene paths as written).

    :raises SceneError: naming the key path of the first broken rule
    """
    if doc is None:
        raise SceneError(source, 'empty study file')
    if not isinstance(doc, dict):
        raise SceneError(source, f'expected a mapping at the top level, got {describe(doc)}')
    for key in doc:
        if key not in _TOP_KEYS:
            raise SceneError(str(key), f'unknown key (allowed: {", ".join(_TOP_KEYS)})')
    for key in ('scenes', 'seeds'):
        if key not in doc:
            raise SceneError(key, 'required key missing')
    name = doc.get('name', Path(source).stem)
    if not isinstance(name, str) or not name:
        raise SceneError('name', f'expected a non-empty string, got {describe(name)}')
    scenes = _names(doc['scenes'], 'scenes')
    worlds = _names(doc.get('worlds', [IDEAL]), 'worlds', known_worlds(), 'world')
    strategies = _names(doc.get('strategies', ['multi']), 'strategies', STRATEGIES,
                        'strategy')
    seeds = doc['seeds']
    if not isinstance(seeds, dict):
        raise SceneError('seeds', f'expected a mapping {{start, count}}, got {describe(seeds)}')
    for key in seeds:
        if key not in ('start', 'count'):
            raise SceneError(f'seeds.{key}', 'unknown key (allowed: start, count)')
    if 'count' not in seeds:
        raise SceneError('seeds.count', 'required key missing')
    start = _integer(seeds.get('start', 0), 'seeds.start', 0)
    count = _integer(seeds['count'], 'seeds.count', 1)
    delta = doc.get('delta', 1.0)
    if isinstance(delta, bool) or not isinstance(delta, numbers.Real):
        raise SceneError('delta', f'expected a number of seconds, got {describe(delta)}')
    if not (delta > 0.0 and math.isfinite(delta)):
        raise SceneError('delta', f'must be a positive number of seconds, got {delta}')
    return {'name': name, 'scenes': scenes, 'worlds': worlds, 'strategies': strategies,
            'seeds': tuple(range(start, start + count)), 'delta': float(delta)}


def load_study(path: str) -> Study:
    """
    Read and validate a study file and every scene of it, in every world of it.

    :raises SceneError: for a study file that breaks a rule (its key path)
    :raises BadInput: for a scene that does not load (named by its entry and file)
    """
    text = read_text(path)
    doc = load_strict_yaml(text, path)
    spec = parse_study(doc, path)
    base = Path(path).parent
    scenes, names = [], {}
    for i, given in enumerate(spec['scenes']):
        file = str(base / given)
        try:
            scene_text = read_text(file)
            parsed = [scene_from_text(scene_text, file, world) for world in spec['worlds']]
        except SceneError as exc:
            where = f'worlds: {exc}' if exc.key_path == 'world' else str(exc)
            raise BadInput(f'scenes[{i}] ({given}) does not load, the study does not start: '
                           f'{where}') from None
        scene = parsed[0]
        if scene.name in names:
            raise BadInput(f'scenes[{i}] ({given}): scene name {scene.name!r} is also the name '
                           f'of scenes[{names[scene.name]}]; results.csv names scenes by name')
        names[scene.name] = i
        scenes.append(StudyScene(given, file, scene_text, scene.name, len(scene.targets),
                                 float(scene.target_radius)))
    return Study(spec['name'], path, tuple(scenes), spec['worlds'], spec['strategies'],
                 spec['seeds'], spec['delta'])


# --- results.csv ---------------------------------------------------------------------------------

def read_results(path: Path) -> dict[tuple, dict]:
    """
    Return the rows of a results.csv by (scene, world, strategy, seed); {} when there is none.

    A last line cut short (the study was killed while writing it) is dropped and cut from the
    file, so that rows appended later start on a line of their own.

    :raises BadInput: for a file that is not a study's results.csv
    """
    if not path.exists():
        return {}
    data = path.read_bytes()
    if data and not data.endswith(b'\n'):
        data = data[:data.rfind(b'\n') + 1]
        with open(path, 'r+b') as stream:
            stream.truncate(len(data))
    try:
        reader = csv.DictReader(io.StringIO(data.decode('utf-8'), newline=''))
        if reader.fieldnames is None:
            return {}
        if tuple(reader.fieldnames) != COLUMNS:
            raise BadInput(f'{path}: not the results.csv of a study (columns '
                           f'{", ".join(reader.fieldnames)})')
        rows = {}
        for line, cells in enumerate(reader, start=2):
            try:
                row = parse_row(cells)
            except (TypeError, ValueError):
                raise BadInput(f'{path}: line {line} is not a row of results') from None
            rows[(row['scene'], row['world'], row['strategy'], row['seed'])] = row
        return rows
    except (UnicodeDecodeError, csv.Error) as exc:
        raise BadInput(f'{path}: not the results.csv of a study ({exc})') from None


class ResultsWriter:
    """Append rows to results.csv, each written and flushed to disk as its run finishes."""

    def __init__(self, path: Path) -> None:
        new = not path.exists() or path.stat().st_size == 0
        self._stream = open(path, 'a', newline='', encoding='utf-8')
        self._writer = csv.writer(self._stream, lineterminator='\n')
        if new:
            self._writer.writerow(COLUMNS)
            self._sync()

    def append(self, row: dict) -> None:
        """Write one row."""
        self._writer.writerow([format_cell(row[c]) for c in COLUMNS])
        self._sync()

    def _sync(self) -> None:
        self._stream.flush()
        os.fsync(self._stream.fileno())

    def close(self) -> None:
        """Close the file."""
        self._stream.close()


def check_inputs(out: Path, study: Study) -> dict:
    """
    Return DIR/inputs.json as this study leaves it, refusing a DIR of another study.

    Rows are only reused when they came from the same scene text and the same delta; a DIR
    may gain scenes, worlds, strategies and seeds (a larger study picks up the rows it has).

    :raises BadInput: when DIR's rows were made with another delta or another scene text
    """
    doc = {'delta': study.delta, 'scenes': {}}
    path = out / INPUTS
    if path.exists():
        try:
            doc = json.loads(path.read_text())
            doc['scenes'] = dict(doc['scenes'])
            old_delta = float(doc['delta'])
        except (OSError, ValueError, KeyError, TypeError):
            raise BadInput(f'{path}: not the inputs.json of a study') from None
        if old_delta != study.delta:
            raise BadInput(f'--out {out}: its rows were run with delta {old_delta:g} s, this '
                           f'study has {study.delta:g} s; use another --out')
    for scene in study.scenes:
        digest = hashlib.sha256(scene.text.encode('utf-8')).hexdigest()
        if doc['scenes'].setdefault(scene.name, digest) != digest:
            raise BadInput(f'--out {out}: its rows of scene {scene.name!r} were run from '
                           f'another version of {scene.given}; use another --out')
    return doc


# --- Progress ------------------------------------------------------------------------------------

def _clock(seconds: float) -> str:
    seconds = int(round(seconds))
    return f'{seconds // 3600:d}:{seconds // 60 % 60:02d}:{seconds % 60:02d}'


class Progress:
    """A progress bar on a stream: runs done, failed, elapsed, estimated time left."""

    def __init__(self, total: int, stream=None, width: int = 24) -> None:
        self.total, self.done, self.failed = total, 0, 0
        self.stream = sys.stderr if stream is None else stream
        self.tty = hasattr(self.stream, 'isatty') and self.stream.isatty()
        self.width = width
        self.t0 = time.monotonic()
        self._shown_tenth = -1

    def line(self) -> str:
        """Return the bar's text now."""
        elapsed = time.monotonic() - self.t0
        fill = int(self.width * self.done / self.total) if self.total else self.width
        left = (elapsed / self.done * (self.total - self.done)) if self.done else None
        return (f'[{"#" * fill}{"." * (self.width - fill)}] {self.done}/{self.total} runs, '
                f'{self.failed} failed, {_clock(elapsed)} elapsed, '
                f'{"ETA " + _clock(left) if left is not None else "ETA --:--:--"}')

    def update(self, failed: bool) -> None:
        """Count one finished run and redraw (on a file: a line at every tenth)."""
        self.done += 1
        self.failed += bool(failed)
        if self.tty:
            print('\r' + self.line(), end='', file=self.stream, flush=True)
        elif self.done * 10 // max(self.total, 1) > self._shown_tenth:
            self._shown_tenth = self.done * 10 // max(self.total, 1)
            print(self.line(), file=self.stream, flush=True)

    def close(self) -> None:
        """End the bar's line."""
        if self.tty:
            print(file=self.stream, flush=True)


# --- Running -------------------------------------------------------------------------------------

def _client(scheduler: str | None, workers: int | None):
    """Return (a dask.distributed Client, the LocalCluster it owns or None)."""
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise RunFailure('studies need dask.distributed: pip install '
                         '"needle_steering[study]" (or distributed)') from None
    if scheduler is not None:
        try:
            return Client(scheduler, timeout=CONNECT_TIMEOUT), None
        except (OSError, TimeoutError, ValueError) as exc:
            raise RunFailure(f'cannot reach the Dask scheduler {scheduler}: '
                             f'{" ".join(str(exc).split())}') from None
    import logging

    import dask
    # No dashboard here, so no use for the worker's stack sampler (every 10 ms, about 5 % of
    # the CPU of a study of short runs, measured: BENCHMARKS.md); the nannies pass it on.
    with dask.config.set({'distributed.worker.profile.enabled': False}):
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               host='127.0.0.1', dashboard_address=None,
                               silence_logs=logging.ERROR)
    return Client(cluster), cluster


def run_study(study: Study, out: Path, scheduler: str | None = None,
              workers: int | None = None, progress_stream=None) -> dict:
    """
    Run every missing run of `study`, appending its rows to out/results.csv.

    :param study: the validated study
    :param out: the output directory (made when missing)
    :param scheduler: address of an existing Dask scheduler; None: a local cluster
    :param workers: worker processes of the local cluster; None: one per core
    :param progress_stream: where the progress bar goes (None: stderr)
    :returns: {'rows': every row of the study by key, 'ran': runs made now, 'lost': runs the
        cluster lost (no row written: a rerun makes them), 'wall_s': time of the runs}
    """
    results = out / RESULTS
    rows = read_results(results)
    inputs = check_inputs(out, study)
    todo = [task for task in study.tasks() if task.key not in rows]
    t0 = time.perf_counter()
    lost: list[str] = []
    if todo:
        # The cluster first: a scheduler that cannot be reached leaves no DIR behind.
        client, cluster = _client(scheduler, workers)
        writer = None
        try:
            out.mkdir(parents=True, exist_ok=True)
            write_json_atomic(out / INPUTS, inputs)
            writer = ResultsWriter(results)
            bar = Progress(len(todo), progress_stream)
            try:
                _gather(client, todo, rows, writer, bar, lost)
            finally:
                bar.close()
        finally:
            if writer is not None:
                writer.close()
            client.close()
            if cluster is not None:
                cluster.close()
    out.mkdir(parents=True, exist_ok=True)
    keys = {task.key for task in study.tasks()}
    return {'rows': {k: r for k, r in rows.items() if k in keys}, 'ran': len(todo) - len(lost),
            'lost': lost, 'wall_s': time.perf_counter() - t0}


def _gather(client, todo: list[RunTask], rows: dict, writer: ResultsWriter, bar: Progress,
            lost: list[str]) -> None:
    from distributed import as_completed

    from .study_run import run_task

    futures = client.map(run_task, todo, pure=False)
    task_of = {future.key: task for future, task in zip(futures, todo)}
    for future in as_completed(futures):
        task = task_of[future.key]
        try:
            row = future.result()
        except Exception as exc:  # noqa: BLE001 - the cluster lost the run (e.g. KilledWorker)
            lost.append(f'{task.key}: {type(exc).__name__}: {" ".join(str(exc).split())}')
            bar.update(failed=True)
            continue
        finally:
            future.release()
        rows[task.key] = row
        writer.append(row)
        bar.update(failed=bool(row['error']))


# --- Command line --------------------------------------------------------------------------------

def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of `needle-steering study` to `parser`."""
    parser.add_argument('study', help='study YAML file (contracts/study.md)')
    parser.add_argument('--out', required=True, metavar='DIR',
                        help='results.csv, summary.md and figures go here; a rerun with the '
                             'same DIR runs only the missing rows')
    parser.add_argument('--scheduler', metavar='ADDRESS',
                        help='an existing Dask scheduler (tcp://HOST:PORT); default: a local '
                             'cluster on this machine')
    parser.add_argument('--workers', type=int_arg(1), metavar='N',
                        help='worker processes of the local cluster (default: one per core)')


def _check_out(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise BadInput(f'--out {out}: not a directory')
    existing = out
    while not existing.exists():
        existing = existing.parent
    if not os.access(existing, os.W_OK):
        raise BadInput(f'--out {out}: cannot write there')


def run(args: argparse.Namespace) -> int:
    """Run `needle-steering study`; return the exit code."""
    from .study_summary import write_figures, write_summary
    if args.scheduler is not None and args.workers is not None:
        raise BadInput('--workers sets the local cluster; with --scheduler the cluster has the '
                       'workers it has')
    out = Path(args.out)
    _check_out(out)
    study = load_study(args.study)
    read_results(out / RESULTS)  # a DIR that is not a study's is refused before any work
    if out.is_dir():
        check_inputs(out, study)
    total = len(study.tasks())
    cores = len(os.sched_getaffinity(0)) if hasattr(os, 'sched_getaffinity') else os.cpu_count()
    workers = args.workers or cores or 1
    where = (f'scheduler {args.scheduler}' if args.scheduler
             else f'a local cluster of {workers} worker(s)')
    print(f'study {study.name}: {len(study.scenes)} scene(s) x {len(study.worlds)} world(s) x '
          f'{len(study.strategies)} strateg{"y" if len(study.strategies) == 1 else "ies"} x '
          f'{len(study.seeds)} seed(s) = {total} runs, on {where}', flush=True)
    outcome = run_study(study, out, args.scheduler, None if args.scheduler else workers)
    rows = outcome['rows']
    done_before = len(rows) - outcome['ran']
    print(f'{outcome["ran"]} run(s) made in {outcome["wall_s"]:.1f} s, {done_before} already in '
          f'{out / RESULTS}')
    write_summary(out / SUMMARY, study, rows)
    figures = write_figures(out, study, rows)
    print(f'summary written to {out / SUMMARY}; figures: '
          f'{", ".join(str(f) for f in figures) or "none (no completed run)"}')
    failed = sum(1 for r in rows.values() if r['error'])
    for line in outcome['lost'][:5]:
        print(f'needle-steering study: lost by the cluster: {line}', file=sys.stderr)
    if outcome['lost']:
        print(f'needle-steering study: {len(outcome["lost"])} run(s) lost by the cluster (no '
              f'row written): run the study again to make them', file=sys.stderr)
    if failed:
        print(f'needle-steering study: {failed} of {len(rows)} run(s) failed (the error column '
              f'of {out / RESULTS})', file=sys.stderr)
    return 1 if failed or outcome['lost'] else 0
