"""
Bench sections of chapter 4 (2D): single ST-RRT trees and whole MT-RRT_2D plans.

Tables 4.1-4.3 (single ST-RRT trees on the scene of Fig. 4.4), the best-of-N forest of a full
insertion, Table 4.4 and Fig. 4.8 (MT-RRT against the sequential planner), the unreachable
target of Fig. 4.9, and Figs. 4.11/4.12 (a lower bound kappa_min on the curvature, section
4.4). Single-tree runs draw from np.random.default_rng([seed, cell, i]) (cell: a CRC of the
cell's name); whole plans use the seeds seed..seed+n-1.
"""

from __future__ import annotations

from dataclasses import asdict

import numpy as np

from .bench_cells import (_cell_id, _checker, _f, _md_versus, _plan_cell, _plan_cells,
                          _ratio, _ratio_rows, _scene, _table, _versus, _vs, stats)
from .core.multi_target import default_config, entry_pose
from .core.rrt import Problem, RRTConfig, st_rrt

# Fig. 4.4: T_io = (1, 8.5) cm in front of the obstacle, T_bo = (4, 8.5) cm behind it.
TARGETS_2D = (('T_io', 'fig4-4-in-front'), ('T_bo', 'fig4-4-behind'))
WORKSPACES_2D = ('workspace-small', 'workspace-large', 'prostate-10')
KAPPA_MIN_SCENES = ('workspace-small', 'workspace-large')
# Section 4.4: kappa_min 0..0.18 1/cm with kappa0 = 0.2 1/cm, i.e. 0..18 1/m with 20 1/m.
KAPPA_MIN = (0.0, 5.0, 10.0, 15.0, 18.0)
SIGMAS_42 = (None, 10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 'v')  # None: uniform; 'v': sigma_v

# The thesis' numbers (cost [cm], time [s] in 4.1, [ms] elsewhere).
THESIS_41 = {  # (radius [m], target): cost mean, std; time mean, std; N_nds mean, std
    (0.001, 'T_io'): (8.68, 0.105, 21.82, 80.64, 1667.66, 1390.28),
    (0.001, 'T_bo'): (9.87, 0.331, 32.41, 108.58, 1702.84, 1388.71),
    (0.002, 'T_io'): (8.71, 0.15, 0.88, 0.40, 498.74, 511.85),
    (0.002, 'T_bo'): (9.99, 0.39, 0.99, 0.49, 674.14, 676.46),
}
THESIS_42 = {  # target: metric: one value per column of SIGMAS_42
    'T_io': {'cost': (8.80, 8.65, 8.70, 8.73, 8.72, 8.75, 8.73, 8.72),
             'time': (242, 64.7, 92.8, 101.2, 233.4, 241.1, 247.4, 173.4),
             'nodes': (302.73, 8.02, 57.42, 75.18, 279.7, 291.9, 306.5, 188.6),
             'failures': (45, 0, 8, 10, 42, 45, 51, 30)},
    'T_bo': {'cost': (10.53, 9.82, 9.93, 9.97, 10.16, 10.15, 10.16, 10.04),
             'time': (201.4, 48.6, 45.4, 59, 59.6, 74.6, 98.3, 66.7),
             'nodes': (238.4, 18.6, 13.4, 36.6, 33.5, 60.6, 97.2, 49),
             'failures': (34, 0, 0, 4, 5, 10, 20, 7)},
}
THESIS_43 = {  # (target, bias): cost mean, std; time mean, std; N_nds mean, std (no failure)
    ('T_io', 'bias2'): (8.71, 0.14, 53.68, 9.66, 17.64, 19.65),
    ('T_io', 'bias4'): (8.69, 0.13, 37.40, 5.69, 8.17, 5.82),
    ('T_bo', 'bias2'): (10.16, 0.41, 53.40, 10.02, 15.85, 19.80),
    ('T_bo', 'bias4'): (9.99, 0.39, 39.27, 7.23, 11.27, 10.13),
}
THESIS_44 = {  # scene: strategy: cost mean, std; time mean, std
    'workspace-small': {'multi': (35.89, 2.13, 361.49, 87.75),
                        'sequential': (54.06, 0.10, 979.08, 107.85)},
    'workspace-large': {'multi': (70.10, 3.64, 133.56, 56.05),
                        'sequential': (108.66, 0.28, 544.32, 62.57)},
}
THESIS_412_TIME_RATIO_18 = {'workspace-small': 157.0, 'workspace-large': 145.0}


# --- Runs (module level, so worker processes can run them) -----------------------------------

def _rrt_run(task: tuple) -> dict:
    """One ST-RRT call from the entry of a one-target scene: (scene, radius, config, key)."""
    name, radius, config, key = task
    scene = _scene(name)
    problem = Problem(entry_pose(scene), scene.target_positions(0.0)[0], radius, scene.kappa0,
                      _checker(name), free_orientation=scene.entry_direction is None,
                      planar=scene.planar, max_turn=scene.max_turn)
    result = st_rrt(problem, config, np.random.default_rng(key))
    return {'ok': result.ok, 'cost_m': result.cost if result.ok else None,
            'time_s': result.elapsed_s, 'nodes': int(result.tree_nodes.sum()),
            'iterations': int(result.tree_iterations.max()),
            'trees_solved': int(np.isfinite(result.tree_costs).sum())}


def _rrt_cell(runs: list[dict], **fields) -> dict:
    """Summarize single-tree runs: cost over the successes, time and nodes over all runs."""
    return dict(fields, n=len(runs), failures=sum(not r['ok'] for r in runs),
                cost_m=stats(r['cost_m'] for r in runs),
                time_s=stats(r['time_s'] for r in runs),
                nodes=stats(r['nodes'] for r in runs),
                runs={k: [r[k] for r in runs] for k in ('cost_m', 'time_s', 'nodes')})


# --- Sections ----------------------------------------------------------------------------------

def _single_tree(bias: str, theta0: str, sigma, iterations: int) -> RRTConfig:
    """One tree per run, as the thesis counts runs in Tables 4.1-4.3."""
    return RRTConfig(trees=1, max_iterations=iterations, bias=bias, theta0=theta0,
                     theta0_sigma_deg=sigma, quorum=1.0)


def _rrt_cells(runner, config, specs: list[tuple]) -> list[list[dict]]:
    """Run cells of single-tree runs; specs: (cell name, scene, radius, RRTConfig, runs)."""
    tasks, sizes = [], []
    for cell, scene, radius, rrt, n in specs:
        cid = _cell_id(cell)
        tasks += [(scene, radius, rrt, [config.seed, cid, i]) for i in range(n)]
        sizes.append(n)
    results = runner.map(_rrt_run, tasks)
    bounds = np.cumsum([0] + sizes)
    return [results[a:b] for a, b in zip(bounds[:-1], bounds[1:])]


def table4_1(runner, config) -> dict:
    """Table 4.1: no biasing, target radius 1 and 2 mm, K = 10000 as the thesis."""
    n, k = config.count(100), config.k41
    labels = [(radius, target, scene) for radius in (0.001, 0.002) for target, scene in TARGETS_2D]
    specs = [(f'table4_1/{target}/{radius}', scene, radius,
              _single_tree('none', 'per_iteration', None, k), n)
             for radius, target, scene in labels]
    cells = [_rrt_cell(runs, target=target, scene=scene, radius_m=radius,
                       thesis=THESIS_41[radius, target])
             for (radius, target, scene), runs in zip(labels, _rrt_cells(runner, config, specs))]
    return {'iterations': k, 'runs': n, 'cells': cells}


def table4_2(runner, config) -> dict:
    """Table 4.2: theta0 drawn once per run, uniformly (bias2) or normally (bias4)."""
    n, k = config.count(100), config.iterations
    specs, labels = [], []
    for target, scene in TARGETS_2D:
        for column, sigma in enumerate(SIGMAS_42):
            if sigma is None:
                rrt = _single_tree('bias2', 'per_run', None, k)
            else:
                rrt = _single_tree('bias4', 'per_run', None if sigma == 'v' else sigma, k)
            label = {None: 'uniform', 'v': 'sigma_v'}.get(sigma) or f'sigma={sigma:g} deg'
            specs.append((f'table4_2/{target}/{label}', scene, 0.001, rrt, n))
            labels.append((target, scene, column, label))
    cells = []
    for (target, scene, column, label), runs in zip(labels, _rrt_cells(runner, config, specs)):
        thesis = {m: v[column] for m, v in THESIS_42[target].items()}
        cells.append(_rrt_cell(runs, target=target, scene=scene, sampling=label,
                               thesis=thesis))
    return {'iterations': k, 'runs': n, 'cells': cells}


def table4_3(runner, config) -> dict:
    """Table 4.3: bias2 against bias4, theta0 drawn at every iteration."""
    n, k = config.count(500), config.iterations
    specs, labels = [], []
    for target, scene in TARGETS_2D:
        for bias in ('bias2', 'bias4'):
            specs.append((f'table4_3/{target}/{bias}', scene, 0.001,
                          _single_tree(bias, 'per_iteration', None, k), n))
            labels.append((target, scene, bias))
    cells = [_rrt_cell(runs, target=t, scene=s, bias=b, thesis=THESIS_43[t, b])
             for (t, s, b), runs in zip(labels, _rrt_cells(runner, config, specs))]
    return {'iterations': k, 'runs': n, 'cells': cells}


def best_of_n(runner, config) -> dict:
    """Time the forest the planner uses for a full insertion (PlannerConfig().rrt)."""
    n = config.count(100)
    rrt = default_config(_scene(TARGETS_2D[0][1])).rrt
    specs = [(f'best_of_n/{t}', s, 0.001, rrt, n) for t, s in TARGETS_2D]
    cells = []
    for (target, scene), runs in zip(TARGETS_2D, _rrt_cells(runner, config, specs)):
        cell = _rrt_cell(runs, target=target, scene=scene)
        cell['trees_solved'] = stats(r['trees_solved'] for r in runs)
        cells.append(cell)
    return {'rrt': asdict(rrt), 'runs': n, 'cells': cells}


def table4_4(runner, config) -> dict:
    """Table 4.4 and Fig. 4.8: MT-RRT_2D against sequential insertions."""
    n = config.count(100)
    return {'runs': n, 'seeds': [config.seed, config.seed + n - 1],
            'scenes': _versus(runner, config, WORKSPACES_2D, n, THESIS_44)}


def unreachable(runner, config) -> dict:
    """Fig. 4.9: a target right behind an obstacle is set aside; the whole plan's time."""
    n = config.count(100)
    name = 'unreachable-behind-obstacle'
    results = _plan_cells(runner, config, [(name, s, 0.0, n) for s in ('multi', 'sequential')])
    return {'scene': name, 'runs': n,
            'multi': _plan_cell(results[0], strategy='multi'),
            'sequential': _plan_cell(results[1], strategy='sequential')}


def kappa_min(runner, config) -> dict:
    """Figs. 4.11/4.12: MT-RRT with kappa_min <= kappa <= kappa0, ratios to kappa_min = 0."""
    n = config.count(100)
    n18 = n if config.kappa18_runs is None else min(n, config.kappa18_runs)
    specs = [(s, 'multi', k, n18 if k == KAPPA_MIN[-1] else n)
             for s in KAPPA_MIN_SCENES for k in KAPPA_MIN]
    results = iter(_plan_cells(runner, config, specs))
    scenes = []
    for scene in KAPPA_MIN_SCENES:
        cells = [_plan_cell(next(results), kappa_min=k) for k in KAPPA_MIN]
        base = cells[0]
        for cell in cells:
            cell['cost_ratio'] = _ratio(cell['cost_m']['mean'], base['cost_m']['mean'])
            cell['time_ratio'] = _ratio(cell['time_s']['mean'], base['time_s']['mean'])
        scenes.append({'scene': scene, 'cells': cells,
                       'thesis_time_ratio_18': THESIS_412_TIME_RATIO_18[scene]})
    return {'runs': n, 'runs_kappa_min_18': n18, 'kappa0': _scene(KAPPA_MIN_SCENES[0]).kappa0,
            'scenes': scenes}


# --- Markdown ----------------------------------------------------------------------------------

def md_table4_1(s: dict) -> list[str]:
    """Markdown of `table4_1`."""
    out = [f'### Table 4.1: no biasing (one tree per run, K = {s["iterations"]}, '
           f'{s["runs"]} runs per cell)', '',
           'ours (thesis); cost over the successful runs, time and nodes over all runs.', '']
    rows = []
    for c in s['cells']:
        th = c['thesis']
        rows.append([f'{c["radius_m"] * 1e3:g} mm', c['target'],
                     _vs(c['cost_m']['mean'], th[0], 2, 100),
                     _vs(c['cost_m']['std'], th[1], 3, 100),
                     _vs(c['time_s']['mean'], th[2], 3), _vs(c['time_s']['std'], th[3], 3),
                     _vs(c['nodes']['mean'], th[4], 1), _vs(c['nodes']['std'], th[5], 1),
                     f'{c["failures"]}/{c["n"]}'])
    return out + _table(['radius', 'target', 'cost mean [cm]', 'cost std [cm]',
                         'time mean [s]', 'time std [s]', 'N_nds mean', 'N_nds std',
                         'failures'], rows)


def md_table4_2(s: dict) -> list[str]:
    """Markdown of `table4_2`."""
    out = [f'### Table 4.2: theta0 drawn once per run (one tree, K = {s["iterations"]}, '
           f'{s["runs"]} runs, r = 1 mm)', '',
           'uniform: bias2; sigma: bias4 with a normal theta0 about the tangent; sigma_v: '
           'sigma uniform in 10-60 deg. ours (thesis).', '']
    header = ['target', 'metric'] + [c['sampling'] for c in s['cells'][:len(SIGMAS_42)]]
    rows = []
    for t in range(len(s['cells']) // len(SIGMAS_42)):
        cells = s['cells'][t * len(SIGMAS_42):(t + 1) * len(SIGMAS_42)]
        target = cells[0]['target']
        rows.append([target, 'cost [cm]'] + [_vs(c['cost_m']['mean'], c['thesis']['cost'], 2,
                                                 100) for c in cells])
        rows.append(['', 'time [ms]'] + [_vs(c['time_s']['mean'], c['thesis']['time'], 1,
                                             1e3) for c in cells])
        rows.append(['', 'N_nds'] + [_vs(c['nodes']['mean'], c['thesis']['nodes'], 1)
                                     for c in cells])
        rows.append(['', 'N_fail'] + [f'{c["failures"]} ({c["thesis"]["failures"]})'
                                      for c in cells])
    return out + _table(header, rows)


def md_table4_3(s: dict) -> list[str]:
    """Markdown of `table4_3`."""
    out = [f'### Table 4.3: bias2 against bias4 (one tree, theta0 per iteration, '
           f'K = {s["iterations"]}, {s["runs"]} runs, r = 1 mm)', '',
           'ours (thesis); the thesis had no failure.', '']
    rows = []
    for c in s['cells']:
        th = c['thesis']
        rows.append([c['target'], c['bias'], _vs(c['cost_m']['mean'], th[0], 2, 100),
                     _vs(c['cost_m']['std'], th[1], 2, 100),
                     _vs(c['time_s']['mean'], th[2], 2, 1e3),
                     _vs(c['time_s']['std'], th[3], 2, 1e3),
                     _vs(c['nodes']['mean'], th[4], 2), _vs(c['nodes']['std'], th[5], 2),
                     f'{c["failures"]}/{c["n"]}'])
    return out + _table(['target', 'bias', 'cost mean [cm]', 'cost std [cm]', 'time mean [ms]',
                         'time std [ms]', 'N_nds mean', 'N_nds std', 'failures'], rows)


def md_best_of_n(s: dict) -> list[str]:
    """Markdown of `best_of_n`."""
    r = s['rrt']
    out = [f'### Best-of-N reference: the forest of a full insertion (PlannerConfig().rrt: '
           f'{r["trees"]} trees, K = {r["max_iterations"]}, {r["bias"]}, quorum {r["quorum"]}; '
           f'{s["runs"]} runs, r = 1 mm)', '']
    rows = [[c['target'], _f(c['cost_m']['mean'], 2, 100), _f(c['cost_m']['std'], 3, 100),
             _f(c['time_s']['mean'], 1, 1e3), _f(c['time_s']['median'], 1, 1e3),
             _f(c['time_s']['p95'], 1, 1e3), _f(c['nodes']['mean'], 1),
             _f(c['trees_solved']['mean'], 1), f'{c["failures"]}/{c["n"]}'] for c in s['cells']]
    return out + _table(['target', 'cost mean [cm]', 'cost std [cm]', 'time mean [ms]',
                         'time median [ms]', 'time p95 [ms]', 'nodes (all trees)',
                         'trees solved', 'failures'], rows)


def md_table4_4(s: dict) -> list[str]:
    """Markdown of `table4_4`."""
    out = [f'### Table 4.4 / Fig. 4.8: MT-RRT_2D against sequential insertions ({s["runs"]} '
           f'runs, seeds {s["seeds"][0]}..{s["seeds"][1]})', '', 'ours (thesis).', '']
    out += _md_versus(s['scenes'], True) + ['']

    def thesis_ratio(e):
        th = e.get('thesis')
        return None if th is None else round(th['multi'][0] / th['sequential'][0], 3)
    return out + _ratio_rows(s['scenes'], thesis_ratio)


def md_unreachable(s: dict) -> list[str]:
    """Markdown of `unreachable`."""
    out = [f'### Fig. 4.9: unreachable target behind an obstacle ({s["scene"]}, {s["runs"]} '
           'runs)', '']
    rows = []
    for strategy in ('multi', 'sequential'):
        c = s[strategy]
        aside = ', '.join(f'{k} x{v}' for k, v in sorted(c['unreached'].items())) or 'none'
        rows.append([strategy, _f(c['time_s']['median'], 1, 1e3), _f(c['time_s']['max'], 1, 1e3),
                     _f(c['cost_m']['mean'], 2, 100), aside])
    return out + _table(['planner', 'time median [ms]', 'time max [ms]', 'cost mean [cm]',
                         'set aside (runs)'], rows)


def md_kappa_min(s: dict) -> list[str]:
    """Markdown of `kappa_min`."""
    out = [f'### Figs. 4.11 / 4.12: lower bound kappa_min on the curvature (kappa0 = '
           f'{s["kappa0"]:g} 1/m; {s["runs"]} runs, {s["runs_kappa_min_18"]} at kappa_min = '
           f'{KAPPA_MIN[-1]:g} 1/m)', '',
           'Ratios to the mean at kappa_min = 0. The thesis gives the time ratios at 18 1/m '
           '(0.18 1/cm) only: 157 (small), 145 (large).', '']
    rows = []
    for e in s['scenes']:
        for c in e['cells']:
            last = c['kappa_min'] == KAPPA_MIN[-1]
            rows.append([e['scene'], f'{c["kappa_min"]:g} ({c["kappa_min"] / 100:g})',
                         str(c['n']), _f(c['cost_m']['mean'], 2, 100), _f(c['cost_ratio'], 3),
                         _f(c['time_s']['mean'], 1, 1e3),
                         _vs(c['time_ratio'], e['thesis_time_ratio_18'] if last else None, 2),
                         _f(c['unreached_mean'], 2)])
    return out + _table(['scene', 'kappa_min [1/m] ([1/cm])', 'runs', 'cost mean [cm]',
                         'cost ratio', 'time mean [ms]', 'time ratio', 'unreached'], rows)
