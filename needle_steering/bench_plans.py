"""
Bench sections of whole multi-target plans: quality, cost against a budget, entry choice.

`plan_quality`: MT-RRT on the five scenes of the issue at the default effort, seeds
seed..seed+n-1: mean cost, median whole-plan time, and whether every plan is valid
(core.plan.validate_plan). `plan_budget`: the same planner given a wall-clock budget
(`plan --budget`), on the first `budget_runs` seeds, up to 10 s: the gap of the default to
the 10 s plan. `entry_choice`: the scenes with `entry.candidates` or `entry.region` against
the same targets from their single entry point, MT-RRT and the sequential planner.
"""

from __future__ import annotations

import time

import numpy as np

from .bench_cells import _f, _plan_cell, _scene, _table, stats
from .core.multi_target import default_config, plan_scene
from .core.plan import validate_plan

PLAN_SCENES = ('prostate-10', 'workspace-small', 'workspace-large', 'biopsy-3d-7',
               'homogeneous-3d-5-moving')
BUDGETS_S = (0.05, 0.1, 0.3, 1.0, 3.0, 10.0)
# (scene with an entry choice, the same targets from one entry point)
ENTRY_SCENES = (('template-prostate-10', 'prostate-10'), ('region-biopsy-3d-7', 'biopsy-3d-7'))


def budget_run(task: tuple) -> dict:
    """One whole plan: (scene, strategy, budget [s] or None for the default effort, seed)."""
    name, strategy, budget, seed = task
    scene = _scene(name)
    config = default_config(scene)
    if budget is not None:
        config = config.with_budget(budget)
    cpu = time.process_time()
    plan = plan_scene(scene, strategy, config, seed)
    cpu = time.process_time() - cpu
    problems = validate_plan(plan, scene)
    return {'cost_m': plan.insertion_length, 'time_s': plan.planning_time_s, 'cpu_s': cpu,
            'reached': len(plan.reached), 'unreached': list(plan.unreached),
            'valid': not problems, 'problems': problems[:3]}


def _cells(runner, tasks: list[tuple], sizes: list[int]) -> list[list[dict]]:
    results = runner.map(budget_run, tasks)
    bounds = np.cumsum([0] + sizes)
    return [results[a:b] for a, b in zip(bounds[:-1], bounds[1:])]


def _cell(runs: list[dict], **fields) -> dict:
    cell = _plan_cell(runs, **fields)
    cell['cpu_s'] = stats(r['cpu_s'] for r in runs)
    cell['invalid'] = sum(not r['valid'] for r in runs)
    cell['problems'] = [p for r in runs for p in r['problems']][:5]
    return cell


def plan_quality(runner, config) -> dict:
    """MT-RRT at the default effort on the issue's five scenes."""
    n = config.count(100)
    tasks = [(s, 'multi', None, config.seed + i) for s in PLAN_SCENES for i in range(n)]
    cells = [_cell(runs, scene=s)
             for s, runs in zip(PLAN_SCENES, _cells(runner, tasks, [n] * len(PLAN_SCENES)))]
    return {'runs': n, 'seeds': [config.seed, config.seed + n - 1], 'cells': cells}


def plan_budget(runner, config) -> dict:
    """Cost against a wall-clock budget (anytime), and the default's gap to the 10 s plan."""
    n = max(1, config.budget_runs // 10 if config.quick else config.budget_runs)
    budgets = (None,) + (BUDGETS_S[:3] if config.quick else BUDGETS_S)
    specs = [(s, b) for s in PLAN_SCENES for b in budgets]
    tasks = [(s, 'multi', b, config.seed + i) for s, b in specs for i in range(n)]
    results = _cells(runner, tasks, [n] * len(specs))
    scenes = []
    for k, scene in enumerate(PLAN_SCENES):
        cells = [_cell(results[k * len(budgets) + j], budget_s=b)
                 for j, b in enumerate(budgets)]
        default, longest = cells[0]['cost_m']['mean'], cells[-1]['cost_m']['mean']
        gap = None if default is None or not longest else default / longest - 1.0
        scenes.append({'scene': scene, 'cells': cells, 'gap_to_longest': gap,
                       'longest_budget_s': budgets[-1]})
    return {'runs': n, 'seeds': [config.seed, config.seed + n - 1],
            'budgets_s': list(budgets), 'scenes': scenes}


def entry_choice(runner, config) -> dict:
    """Entry chosen over candidates / a region against the single entry point."""
    n = config.count(100)
    specs = [(s, strategy) for pair in ENTRY_SCENES for s in pair
             for strategy in ('multi', 'sequential')]
    tasks = [(s, strategy, None, config.seed + i) for s, strategy in specs for i in range(n)]
    results = iter(_cells(runner, tasks, [n] * len(specs)))
    out = []
    for chosen, single in ENTRY_SCENES:
        row = {'scene': chosen, 'single_entry_scene': single}
        for scene, key in ((chosen, 'chosen'), (single, 'single')):
            for strategy in ('multi', 'sequential'):
                row[f'{key}_{strategy}'] = _cell(next(results), scene=scene,
                                                 strategy=strategy)
        for strategy in ('multi', 'sequential'):
            a = row[f'chosen_{strategy}']['cost_m']['mean']
            b = row[f'single_{strategy}']['cost_m']['mean']
            row[f'cost_ratio_{strategy}'] = None if a is None or not b else a / b
        out.append(row)
    return {'runs': n, 'seeds': [config.seed, config.seed + n - 1], 'scenes': out}


# --- Markdown ------------------------------------------------------------------------------

def md_plan_quality(s: dict) -> list[str]:
    """Markdown of `plan_quality`."""
    out = [f'### Whole plans at the default effort (MT-RRT, {s["runs"]} runs, seeds '
           f'{s["seeds"][0]}..{s["seeds"][1]})', '']
    rows = [[c['scene'], _f(c['cost_m']['mean'], 2, 100), _f(c['cost_m']['std'], 2, 100),
             _f(c['time_s']['median'], 1, 1e3), _f(c['time_s']['p95'], 1, 1e3),
             _f(c['cpu_s']['median'], 1, 1e3), _f(c['unreached_mean'], 2),
             f'{c["invalid"]}/{c["n"]}'] for c in s['cells']]
    return out + _table(['scene', 'cost mean [cm]', 'cost std [cm]', 'time median [ms]',
                         'time p95 [ms]', 'CPU median [ms]', 'unreached', 'invalid'], rows)


def md_plan_budget(s: dict) -> list[str]:
    """Markdown of `plan_budget`."""
    labels = ['default' if b is None else f'{b:g} s' for b in s['budgets_s']]
    out = [f'### Cost against a time budget (MT-RRT, `plan --budget`; {s["runs"]} runs, '
           f'seeds {s["seeds"][0]}..{s["seeds"][1]})', '',
           'Mean cost [cm] (median planning time [ms]); gap: default / longest budget - 1.', '']
    rows = []
    for e in s['scenes']:
        rows.append([e['scene']] + [f'{_f(c["cost_m"]["mean"], 2, 100)} '
                                    f'({_f(c["time_s"]["median"], 0, 1e3)})'
                                    for c in e['cells']] +
                    [_f(e['gap_to_longest'] and e['gap_to_longest'] * 100, 1) + ' %'])
    return out + _table(['scene'] + labels + ['gap'], rows)


def _cost_time(c: dict) -> str:
    return f'{_f(c["cost_m"]["mean"], 2, 100)} ({_f(c["time_s"]["median"], 1, 1e3)})'


def md_entry_choice(s: dict) -> list[str]:
    """Markdown of `entry_choice`."""
    out = [f'### Entry point chosen over candidates / a region ({s["runs"]} runs, seeds '
           f'{s["seeds"][0]}..{s["seeds"][1]})', '',
           'Mean cost [cm] (median time [ms]); ratio: chosen / single entry point.', '']
    rows = []
    for e in s['scenes']:
        for strategy in ('multi', 'sequential'):
            a, b = e[f'chosen_{strategy}'], e[f'single_{strategy}']
            rows.append([e['scene'] if strategy == 'multi' else '', strategy, _cost_time(a),
                         _cost_time(b),
                         _f(e[f'cost_ratio_{strategy}'], 3),
                         f'{a["invalid"] + b["invalid"]}/{a["n"] + b["n"]}'])
    return out + _table(['scene', 'planner', 'chosen entry', 'single entry', 'ratio',
                         'invalid'], rows)


def figure_plan_budget(s: dict, ax) -> None:
    """Draw the mean cost of each scene against the budget, relative to the longest budget."""
    budgets = s['budgets_s']
    for e in s['scenes']:
        x, y = [], []
        for b, c in zip(budgets, e['cells']):
            if c['cost_m']['mean'] is None:
                continue
            x.append(c['time_s']['median'] if b is None else b)
            y.append(c['cost_m']['mean'] * 100)
        line, = ax.plot(x[1:], y[1:], 'o-', label=e['scene'])
        ax.plot(x[:1], y[:1], 's', color=line.get_color(), ms=8)
    ax.set_xscale('log')
    ax.set_xlabel('budget [s] (square: default effort, at its median time)')
    ax.set_ylabel('mean insertion length [cm]')
    ax.set_title('MT-RRT: cost against the time budget')
    ax.legend(fontsize=8)
