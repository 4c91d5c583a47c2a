"""
What the bench sections share: their runs' scenes, the worker pool, cell statistics, Markdown.

Every cell is a list of independent runs (bench.py's docstring). A section is a function
f(runner, config) -> dict of a chapter module (bench_2d, bench_3d, bench_plans), with
`runner` a _Runner and `config` a bench.BenchConfig; its Markdown a function of that dict.
"""

from __future__ import annotations

from dataclasses import replace
import functools
import multiprocessing
import zlib

import numpy as np

from .cmdline import scene_path
from .core.multi_target import checker_for, default_config, plan_scene
from .core.scene_yaml import load_scene


# --- Runs (module level, so worker processes can run them) -----------------------------------

def _cell_id(name: str) -> int:
    return zlib.crc32(name.encode())


@functools.lru_cache(maxsize=None)
def _scene(name: str):
    return load_scene(scene_path(name))


@functools.lru_cache(maxsize=None)
def _checker(name: str):
    scene = _scene(name)
    return checker_for(scene, default_config(scene))


def _plan_run(task: tuple) -> dict:
    """One whole plan: (scene, strategy, kappa_min [1/m], seed)."""
    name, strategy, kappa_min, seed = task
    scene = _scene(name)
    plan = plan_scene(scene, strategy, replace(default_config(scene), kappa_min=kappa_min),
                      seed)
    return {'cost_m': plan.insertion_length, 'time_s': plan.planning_time_s,
            'reached': len(plan.reached), 'unreached': list(plan.unreached)}


class _Runner:
    """Map runs over worker processes (or in this process with one job)."""

    def __init__(self, jobs: int) -> None:
        self.jobs = jobs
        self._pool = None
        if jobs > 1:
            self._pool = multiprocessing.get_context('spawn').Pool(jobs)

    def map(self, fn, tasks: list) -> list:
        if self._pool is None:
            return [fn(t) for t in tasks]
        return self._pool.map(fn, tasks, chunksize=max(1, len(tasks) // (64 * self.jobs)))

    def close(self) -> None:
        if self._pool is not None:
            self._pool.close()
            self._pool.join()


# --- Statistics --------------------------------------------------------------------------------

def stats(values) -> dict:
    """Return n, mean, std (ddof 1, the thesis' StDev), min, median, p95, max of finite values."""
    v = np.array([x for x in values if x is not None and np.isfinite(x)], dtype=float)
    if v.size == 0:
        return {'n': 0, 'mean': None, 'std': None, 'min': None, 'median': None, 'p95': None,
                'max': None}
    return {'n': int(v.size), 'mean': float(v.mean()),
            'std': float(v.std(ddof=1)) if v.size > 1 else None, 'min': float(v.min()),
            'median': float(np.median(v)), 'p95': float(np.percentile(v, 95)),
            'max': float(v.max())}


def _ratio(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None or b == 0.0 else a / b


def _plan_cell(runs: list[dict], **fields) -> dict:
    unreached: dict[str, int] = {}
    for r in runs:
        for name in r['unreached']:
            unreached[name] = unreached.get(name, 0) + 1
    return dict(fields, n=len(runs), cost_m=stats(r['cost_m'] for r in runs),
                time_s=stats(r['time_s'] for r in runs), unreached=unreached,
                unreached_mean=float(np.mean([len(r['unreached']) for r in runs])),
                runs={k: [r[k] for r in runs] for k in ('cost_m', 'time_s')})


def _plan_cells(runner, config, specs: list[tuple]) -> list[list[dict]]:
    """Run cells of whole plans; specs: (scene, strategy, kappa_min, runs)."""
    tasks, sizes = [], []
    for scene, strategy, kappa_min, n in specs:
        tasks += [(scene, strategy, kappa_min, config.seed + i) for i in range(n)]
        sizes.append(n)
    results = runner.map(_plan_run, tasks)
    bounds = np.cumsum([0] + sizes)
    return [results[a:b] for a, b in zip(bounds[:-1], bounds[1:])]


def _versus(runner, config, scenes: tuple[str, ...], n: int,
            thesis: dict | None = None) -> list[dict]:
    """MT-RRT against the sequential planner on each scene, with the same seeds."""
    specs = [(s, strategy, 0.0, n) for s in scenes for strategy in ('multi', 'sequential')]
    results = _plan_cells(runner, config, specs)
    out = []
    for i, scene in enumerate(scenes):
        multi = _plan_cell(results[2 * i], strategy='multi')
        seq = _plan_cell(results[2 * i + 1], strategy='sequential')
        entry = {'scene': scene, 'multi': multi, 'sequential': seq,
                 'cost_ratio': _ratio(multi['cost_m']['mean'], seq['cost_m']['mean']),
                 'time_ratio': _ratio(multi['time_s']['mean'], seq['time_s']['mean'])}
        if thesis and scene in thesis:
            entry['thesis'] = thesis[scene]
        out.append(entry)
    return out


# --- Markdown ----------------------------------------------------------------------------------

def _f(value, digits: int = 2, scale: float = 1.0) -> str:
    if value is None:
        return '-'
    return f'{value * scale:.{digits}f}'


def _vs(ours, thesis, digits: int = 2, scale: float = 1.0) -> str:
    """Return 'ours (thesis)'."""
    text = _f(ours, digits, scale)
    return text if thesis is None else f'{text} ({thesis:g})'


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    lines = ['| ' + ' | '.join(header) + ' |', '|' + '---|' * len(header)]
    return lines + ['| ' + ' | '.join(row) + ' |' for row in rows]


def _md_versus(entries: list[dict], thesis_cols: bool) -> list[str]:
    rows = []
    for e in entries:
        for strategy in ('multi', 'sequential'):
            c = e[strategy]
            th = e.get('thesis', {}).get(strategy) if thesis_cols else None
            rows.append([e['scene'] if strategy == 'multi' else '', strategy,
                         _vs(c['cost_m']['mean'], th and th[0], 2, 100),
                         _vs(c['cost_m']['std'], th and th[1], 2, 100),
                         _vs(c['time_s']['mean'], th and th[2], 1, 1e3),
                         _vs(c['time_s']['std'], th and th[3], 1, 1e3),
                         _f(c['time_s']['median'], 1, 1e3), _f(c['time_s']['p95'], 1, 1e3),
                         _f(c['unreached_mean'], 2)])
    return _table(['scene', 'planner', 'cost mean [cm]', 'cost std [cm]', 'time mean [ms]',
                   'time std [ms]', 'time median [ms]', 'time p95 [ms]', 'unreached'], rows)


def _ratio_rows(entries: list[dict], thesis_of) -> list[str]:
    rows = [[e['scene'], _vs(e['cost_ratio'], thesis_of(e), 3), _f(e['time_ratio'], 3)]
            for e in entries]
    return _table(['scene', 'cost ratio multi/sequential', 'time ratio multi/sequential'], rows)
