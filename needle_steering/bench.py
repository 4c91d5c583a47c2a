"""
The benchmark suite (`needle-steering bench`): the thesis' planning results, measured again.

2D (chapter 4): Tables 4.1-4.3 (single ST-RRT trees on the scene of Fig. 4.4), Table 4.4 and
Fig. 4.8 (MT-RRT against the sequential planner), the unreachable target of Fig. 4.9, and
Figs. 4.11/4.12 (a lower bound kappa_min on the curvature, section 4.4). 3D (chapter 5):
MT-RRT_3D against the sequential planner, and ST-IRRT replanning from poses along a plan,
the workload of the closed loop.

Every cell is a list of independent runs. Single-tree runs draw from
np.random.default_rng([seed, cell, i]) (cell: a CRC of the cell's name); whole plans use the
seeds seed..seed+n-1, as `needle-steering plan --seed` does. So every number but the times
repeats for a seed, whatever the number of worker processes. results.json holds SI units
(m, s) and every run; the Markdown shows the thesis' units next to the thesis' values.
"""

from __future__ import annotations

import argparse
from dataclasses import asdict, dataclass, replace
import functools
import multiprocessing
import os
from pathlib import Path
import platform
import subprocess
import sys
import time
import zlib

import numpy as np

from . import bench_plans
from .cmdline import int_arg, positive_float, scene_path
from .core.kinematics import arc_transform
from .core.multi_target import checker_for, default_config, entry_pose, plan_scene
from .core.plan import write_json_atomic
from .core.rrt import Problem, RRTConfig, st_rrt
from .core.scene import load_scene

FORMAT = 'needle-bench/1'

# Fig. 4.4: T_io = (1, 8.5) cm in front of the obstacle, T_bo = (4, 8.5) cm behind it.
TARGETS_2D = (('T_io', 'fig4-4-in-front'), ('T_bo', 'fig4-4-behind'))
WORKSPACES_2D = ('workspace-small', 'workspace-large', 'prostate-10')
KAPPA_MIN_SCENES = ('workspace-small', 'workspace-large')
# Section 4.4: kappa_min 0..0.18 1/cm with kappa0 = 0.2 1/cm, i.e. 0..18 1/m with 20 1/m.
KAPPA_MIN = (0.0, 5.0, 10.0, 15.0, 18.0)
SCENES_3D = ('biopsy-3d-7', 'homogeneous-3d-5-moving')
SIGMAS_42 = (None, 10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 'v')  # None: uniform; 'v': sigma_v
REPLAN_WINDOW = (0.03, 0.06)  # remaining path length to the target of a replanning pose [m]

SECTIONS_2D = ('table4_1', 'table4_2', 'table4_3', 'best_of_n', 'table4_4', 'unreachable',
               'kappa_min')
SECTIONS_3D = ('mt_rrt_3d', 'replanning_3d')
SECTIONS_PLANS = ('plan_quality', 'plan_budget', 'entry_choice')  # bench_plans (issue 12)
SECTIONS = SECTIONS_2D + SECTIONS_3D + SECTIONS_PLANS
# ROS runs of the node suite, not in 'all': `--suite soak` (soak.py), `--suite speed` (speed.py)
SECTIONS_ROS = ('soak', 'speed')
KNOWN_SECTIONS = SECTIONS + SECTIONS_ROS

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
THESIS_56_COST_RATIO = 0.64  # Fig. 5.6: the cost "drops by an average of 36%"


@dataclass(frozen=True)
class BenchConfig:
    """
    What the suite runs.

    :param sections: the sections to run, names from SECTIONS
    :param seed: base seed (non-negative)
    :param quick: divide the run counts by 10 (a smoke run)
    :param runs: run count of every cell instead of the thesis' counts
    :param jobs: worker processes; 1 runs everything in this process
    :param table41_iterations: K of Table 4.1; None: the thesis' 10000 (1000 with `quick`)
    :param iterations: K of the single trees of Tables 4.2 and 4.3
    :param kappa18_runs: runs of the kappa_min = 18 1/m cells; None: as the other cells
    :param replan_poses: replanning poses per 3D scene
    :param replan_plans: plans (seeds seed..) the replanning poses are taken from, per scene
    :param replan_budget_s: time budget of each replanning call [s]; None: no budget
    :param reference_trees: trees of the unhurried reference replan
    :param reference_iterations: iterations of the unhurried reference replan
    :param budget_runs: seeds of every budget of `plan_budget` (budgets up to 10 s)
    :param soak_runs: consecutive `needle-steering run`s of the soak section
    :param soak_scene: the scene they run
    """

    sections: tuple[str, ...] = SECTIONS
    seed: int = 0
    quick: bool = False
    runs: int | None = None
    jobs: int = 2
    table41_iterations: int | None = None
    iterations: int = 1000
    kappa18_runs: int | None = None
    replan_poses: int = 100
    replan_plans: int = 10
    replan_budget_s: float | None = None
    reference_trees: int = 256
    reference_iterations: int = 1000
    budget_runs: int = 10
    soak_runs: int = 20
    soak_scene: str = 'biopsy-3d-7-moving'

    def count(self, thesis_runs: int) -> int:
        """Return the run count of a cell the thesis ran `thesis_runs` times."""
        if self.runs is not None:
            return self.runs
        return max(1, thesis_runs // 10 if self.quick else thesis_runs)

    @property
    def k41(self) -> int:
        """K of Table 4.1."""
        if self.table41_iterations is not None:
            return self.table41_iterations
        return 1000 if self.quick else 10000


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


def _plan_run(task: tuple) -> dict:
    """One whole plan: (scene, strategy, kappa_min [1/m], seed)."""
    name, strategy, kappa_min, seed = task
    scene = _scene(name)
    plan = plan_scene(scene, strategy, replace(default_config(scene), kappa_min=kappa_min),
                      seed)
    return {'cost_m': plan.insertion_length, 'time_s': plan.planning_time_s,
            'reached': len(plan.reached), 'unreached': list(plan.unreached)}


def target_paths(plan) -> list[tuple[str, list]]:
    """
    Return the root-to-target chain of segments of every reach of a plan.

    :param plan: a core.plan.Plan
    :returns: (target name, segments root first) in the order the plan reaches them
    """
    index = {s.id: s for s in plan.segments}
    tip, out = None, []
    for action in plan.actions:
        if 'insert' in action:
            tip = action['insert']
        elif 'retract_to' in action:
            tip = action['retract_to']
        elif 'reach' in action:
            out.append((action['reach'], [index[s] for s in reversed(plan.ancestors(tip))]))
    return out


def pose_along(segments: list, s: float) -> np.ndarray:
    """Return the tip pose (4, 4) after inserting `s` [m] along a chain of segments."""
    ends = np.cumsum([seg.length for seg in segments])
    k = min(int(np.searchsorted(ends, s)), len(segments) - 1)
    seg = segments[k]
    return seg.start @ arc_transform(s - (ends[k] - seg.length), seg.curvature, seg.phi)


def replan_pose(plan, rng: np.random.Generator,
                window: tuple[float, float] = REPLAN_WINDOW) -> tuple[str, np.ndarray, float]:
    """
    Draw a tip pose on a plan at which the target it heads for is `window` [m] ahead.

    A root-to-target path of the plan is drawn uniformly among those long enough, then the
    remaining path length uniformly in `window`.

    :returns: target name, pose (4, 4), remaining path length [m]
    """
    paths = [(name, segs, sum(s.length for s in segs)) for name, segs in target_paths(plan)]
    paths = [p for p in paths if p[2] >= window[0]]
    if not paths:
        raise ValueError(f'no path of the plan is {window[0]} m long')
    name, segs, total = paths[int(rng.integers(len(paths)))]
    remaining = float(rng.uniform(window[0], min(window[1], total)))
    return name, pose_along(segs, total - remaining), remaining


@functools.lru_cache(maxsize=64)
def _replan_source(name: str, seed: int):
    """Return the MT-RRT plan the replanning poses of a scene and seed are taken from."""
    return plan_scene(_scene(name), 'multi', None, seed)


def _replan_run(task: tuple) -> dict:
    """
    ST-IRRT from a pose along a plan, then an unhurried reference from the same pose.

    Task: (scene, plan seed, key, planner config, reference config).
    """
    name, plan_seed, key, config, reference = task
    scene = _scene(name)
    rng = np.random.default_rng(key)
    target, pose, remaining = replan_pose(_replan_source(name, plan_seed), rng)
    goal = dict(zip(scene.target_names(), scene.target_positions(0.0)))[target]
    problem = Problem(pose, goal, scene.target_radius, scene.kappa0, _checker(name),
                      free_orientation=False, planar=scene.planar, max_turn=scene.max_turn)
    fast = st_rrt(problem, config, rng)
    best = st_rrt(problem, reference, rng)
    return {'target': target, 'remaining_m': remaining,
            'distance_m': float(np.linalg.norm(goal - pose[:3, 3])), 'ok': fast.ok,
            'status': fast.status.value, 'time_s': fast.elapsed_s,
            'cost_m': fast.cost if fast.ok else None,
            'reference_cost_m': best.cost if best.ok else None,
            'reference_time_s': best.elapsed_s}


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


def _rrt_cell(runs: list[dict], **fields) -> dict:
    """Summarize single-tree runs: cost over the successes, time and nodes over all runs."""
    return dict(fields, n=len(runs), failures=sum(not r['ok'] for r in runs),
                cost_m=stats(r['cost_m'] for r in runs),
                time_s=stats(r['time_s'] for r in runs),
                nodes=stats(r['nodes'] for r in runs),
                runs={k: [r[k] for r in runs] for k in ('cost_m', 'time_s', 'nodes')})


def _plan_cell(runs: list[dict], **fields) -> dict:
    unreached: dict[str, int] = {}
    for r in runs:
        for name in r['unreached']:
            unreached[name] = unreached.get(name, 0) + 1
    return dict(fields, n=len(runs), cost_m=stats(r['cost_m'] for r in runs),
                time_s=stats(r['time_s'] for r in runs), unreached=unreached,
                unreached_mean=float(np.mean([len(r['unreached']) for r in runs])),
                runs={k: [r[k] for r in runs] for k in ('cost_m', 'time_s')})


# --- Sections ----------------------------------------------------------------------------------

def _single_tree(bias: str, theta0: str, sigma, iterations: int) -> RRTConfig:
    """One tree per run, as the thesis counts runs in Tables 4.1-4.3."""
    return RRTConfig(trees=1, max_iterations=iterations, bias=bias, theta0=theta0,
                     theta0_sigma_deg=sigma, quorum=1.0)


def _rrt_cells(runner: _Runner, config: BenchConfig, specs: list[tuple]) -> list[list[dict]]:
    """Run cells of single-tree runs; specs: (cell name, scene, radius, RRTConfig, runs)."""
    tasks, sizes = [], []
    for cell, scene, radius, rrt, n in specs:
        cid = _cell_id(cell)
        tasks += [(scene, radius, rrt, [config.seed, cid, i]) for i in range(n)]
        sizes.append(n)
    results = runner.map(_rrt_run, tasks)
    bounds = np.cumsum([0] + sizes)
    return [results[a:b] for a, b in zip(bounds[:-1], bounds[1:])]


def table4_1(runner: _Runner, config: BenchConfig) -> dict:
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


def table4_2(runner: _Runner, config: BenchConfig) -> dict:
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


def table4_3(runner: _Runner, config: BenchConfig) -> dict:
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


def best_of_n(runner: _Runner, config: BenchConfig) -> dict:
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


def _plan_cells(runner: _Runner, config: BenchConfig, specs: list[tuple]) -> list[list[dict]]:
    """Run cells of whole plans; specs: (scene, strategy, kappa_min, runs)."""
    tasks, sizes = [], []
    for scene, strategy, kappa_min, n in specs:
        tasks += [(scene, strategy, kappa_min, config.seed + i) for i in range(n)]
        sizes.append(n)
    results = runner.map(_plan_run, tasks)
    bounds = np.cumsum([0] + sizes)
    return [results[a:b] for a, b in zip(bounds[:-1], bounds[1:])]


def _versus(runner: _Runner, config: BenchConfig, scenes: tuple[str, ...], n: int,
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


def table4_4(runner: _Runner, config: BenchConfig) -> dict:
    """Table 4.4 and Fig. 4.8: MT-RRT_2D against sequential insertions."""
    n = config.count(100)
    return {'runs': n, 'seeds': [config.seed, config.seed + n - 1],
            'scenes': _versus(runner, config, WORKSPACES_2D, n, THESIS_44)}


def unreachable(runner: _Runner, config: BenchConfig) -> dict:
    """Fig. 4.9: a target right behind an obstacle is set aside; the whole plan's time."""
    n = config.count(100)
    name = 'unreachable-behind-obstacle'
    results = _plan_cells(runner, config, [(name, s, 0.0, n) for s in ('multi', 'sequential')])
    return {'scene': name, 'runs': n,
            'multi': _plan_cell(results[0], strategy='multi'),
            'sequential': _plan_cell(results[1], strategy='sequential')}


def kappa_min(runner: _Runner, config: BenchConfig) -> dict:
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


def mt_rrt_3d(runner: _Runner, config: BenchConfig) -> dict:
    """MT-RRT_3D against sequential insertions (targets at t = 0), Fig. 5.6."""
    n = config.count(100)
    thesis = {'homogeneous-3d-5-moving': {'cost_ratio': THESIS_56_COST_RATIO}}
    return {'runs': n, 'seeds': [config.seed, config.seed + n - 1],
            'scenes': _versus(runner, config, SCENES_3D, n, thesis)}


def replanning_3d(runner: _Runner, config: BenchConfig) -> dict:
    """ST-IRRT from poses along planned paths, 3-6 cm before their target (closed loop)."""
    n = config.count(config.replan_poses)
    plans = max(1, min(config.replan_plans, n))
    tasks = []
    for scene in SCENES_3D:
        rrt = replace(default_config(_scene(scene)).rrt, time_budget_s=config.replan_budget_s)
        reference = RRTConfig(trees=config.reference_trees,
                              max_iterations=config.reference_iterations)
        cid = _cell_id(f'replanning_3d/{scene}')
        tasks += [(scene, config.seed + i % plans, [config.seed, cid, i], rrt, reference)
                  for i in range(n)]
    results = runner.map(_replan_run, tasks)
    cells = [_replan_cell(results[i * n:(i + 1) * n], scene=s) for i, s in enumerate(SCENES_3D)]
    cells.append(_replan_cell(results, scene='all'))
    return {'poses': n, 'plans': plans, 'window_m': list(REPLAN_WINDOW),
            'budget_s': config.replan_budget_s, 'rrt': asdict(tasks[0][3]),
            'reference': asdict(tasks[0][4]), 'cells': cells}


def _replan_cell(runs: list[dict], **fields) -> dict:
    quality = [r['cost_m'] / r['reference_cost_m'] for r in runs
               if r['cost_m'] is not None and r['reference_cost_m'] is not None]
    return dict(fields, n=len(runs), success=float(np.mean([r['ok'] for r in runs])),
                time_s=stats(r['time_s'] for r in runs), quality=stats(quality),
                reference_time_s=stats(r['reference_time_s'] for r in runs),
                remaining_m=stats(r['remaining_m'] for r in runs),
                runs={k: [r[k] for r in runs]
                      for k in ('target', 'status', 'time_s', 'cost_m', 'reference_cost_m',
                                'remaining_m', 'distance_m')})


SECTION_FUNCTIONS = {
    'table4_1': table4_1, 'table4_2': table4_2, 'table4_3': table4_3, 'best_of_n': best_of_n,
    'table4_4': table4_4, 'unreachable': unreachable, 'kappa_min': kappa_min,
    'mt_rrt_3d': mt_rrt_3d, 'replanning_3d': replanning_3d,
    'plan_quality': bench_plans.plan_quality, 'plan_budget': bench_plans.plan_budget,
    'entry_choice': bench_plans.entry_choice,
}


def _soak(runner: _Runner, config: BenchConfig) -> dict:
    from .soak import section
    return section(runner, config)


def _md_soak(s: dict) -> list[str]:
    from .soak import markdown
    return markdown(s)


SECTION_FUNCTIONS['soak'] = _soak


def _speed(runner: _Runner, config: BenchConfig) -> dict:
    from .speed import section
    return section(runner, config)


def _md_speed(s: dict) -> list[str]:
    from .speed import markdown
    return markdown(s)


SECTION_FUNCTIONS['speed'] = _speed


def machine_info() -> dict:
    """Return the platform, CPU model, core count and library versions."""
    import matplotlib
    import scipy
    cpu = platform.processor() or 'unknown'
    try:
        with open('/proc/cpuinfo') as f:
            for line in f:
                if line.startswith('model name'):
                    cpu = line.split(':', 1)[1].strip()
                    break
    except OSError:
        pass
    usable = len(os.sched_getaffinity(0)) if hasattr(os, 'sched_getaffinity') else None
    load = list(os.getloadavg()) if hasattr(os, 'getloadavg') else None
    return {'platform': platform.platform(), 'cpu': cpu, 'cores': os.cpu_count(),
            'cores_usable': usable, 'load_average': load, 'python': platform.python_version(),
            'numpy': np.__version__, 'scipy': scipy.__version__,
            'matplotlib': matplotlib.__version__}


def code_version() -> dict | None:
    """Return the git commit of the source tree and whether the package differs from it."""
    root = Path(__file__).resolve().parent.parent
    try:
        commit = subprocess.run(['git', '-C', str(root), 'rev-parse', 'HEAD'],
                                capture_output=True, text=True, timeout=10, check=True)
        status = subprocess.run(['git', '-C', str(root), 'status', '--porcelain', '--',
                                 'needle_steering'], capture_output=True, text=True,
                                timeout=10, check=True)
    except (OSError, subprocess.SubprocessError):
        return None  # an installed package, or no git
    return {'commit': commit.stdout.strip(), 'modified': bool(status.stdout.strip())}


def run_bench(config: BenchConfig, progress=None) -> dict:
    """
    Run the sections of `config` and return the results (the content of results.json).

    A section that raises is recorded as {'error': message}; the others still run.

    :param progress: a text stream for one line per section, or None
    """
    unknown = set(config.sections) - set(KNOWN_SECTIONS)
    if unknown:
        raise ValueError(f'unknown sections: {", ".join(sorted(unknown))}')
    t0 = time.perf_counter()
    results = {'format': FORMAT, 'machine': machine_info(), 'code': code_version(),
               'config': dict(asdict(config), sections=list(config.sections),
                              table41_iterations=config.k41),
               'started': time.strftime('%Y-%m-%dT%H:%M:%S%z'), 'sections': {}}
    runner = _Runner(config.jobs)
    try:
        for name in KNOWN_SECTIONS:
            if name not in config.sections:
                continue
            if progress is not None:
                print(f'bench: {name} ...', file=progress, flush=True)
            t = time.perf_counter()
            try:
                section = SECTION_FUNCTIONS[name](runner, config)
            except Exception as exc:  # one broken section must not cost the others
                section = {'error': f'{type(exc).__name__}: {exc}'}
            section['wall_s'] = time.perf_counter() - t
            results['sections'][name] = section
            if progress is not None:
                status = 'FAILED ' + section['error'] if 'error' in section else 'done'
                print(f'bench: {name} {status} in {section["wall_s"]:.1f} s', file=progress,
                      flush=True)
    finally:
        runner.close()
    results['wall_s'] = time.perf_counter() - t0
    # Other processes on the machine inflate the times; the load shows whether there were any.
    results['load_average_end'] = list(os.getloadavg()) if hasattr(os, 'getloadavg') else None
    return results


def _json_safe(value):
    """Replace non-finite floats (not valid JSON) by None, recursively."""
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, (float, np.floating)):
        return float(value) if np.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


# --- Markdown ----------------------------------------------------------------------------------

def _f(value, digits: int = 2, scale: float = 1.0) -> str:
    if value is None:
        return '-'
    return f'{value * scale:.{digits}f}'


def _vs(ours, thesis, digits: int = 2, scale: float = 1.0) -> str:
    """Return 'ours (thesis)'."""
    text = _f(ours, digits, scale)
    return text if thesis is None else f'{text} ({thesis:g})'


def _code(code) -> str:
    if code is None:
        return 'unknown (no git checkout)'
    return code['commit'][:12] + (' with uncommitted changes' if code['modified'] else '')


def _load(load) -> str:
    return '-' if load is None else ' / '.join(f'{v:.2f}' for v in load)


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    lines = ['| ' + ' | '.join(header) + ' |', '|' + '---|' * len(header)]
    return lines + ['| ' + ' | '.join(row) + ' |' for row in rows]


def _md_table4_1(s: dict) -> list[str]:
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


def _md_table4_2(s: dict) -> list[str]:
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


def _md_table4_3(s: dict) -> list[str]:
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


def _md_best_of_n(s: dict) -> list[str]:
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


def _md_table4_4(s: dict) -> list[str]:
    out = [f'### Table 4.4 / Fig. 4.8: MT-RRT_2D against sequential insertions ({s["runs"]} '
           f'runs, seeds {s["seeds"][0]}..{s["seeds"][1]})', '', 'ours (thesis).', '']
    out += _md_versus(s['scenes'], True) + ['']

    def thesis_ratio(e):
        th = e.get('thesis')
        return None if th is None else round(th['multi'][0] / th['sequential'][0], 3)
    return out + _ratio_rows(s['scenes'], thesis_ratio)


def _md_unreachable(s: dict) -> list[str]:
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


def _md_kappa_min(s: dict) -> list[str]:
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


def _md_mt_rrt_3d(s: dict) -> list[str]:
    out = [f'### 3D: MT-RRT_3D against sequential insertions (targets at t = 0; {s["runs"]} '
           f'runs, seeds {s["seeds"][0]}..{s["seeds"][1]})', '',
           'Thesis, Fig. 5.6 (homogeneous tissue, five moving targets): the cost drops by 36% '
           'on average.', '']
    out += _md_versus(s['scenes'], False) + ['']
    return out + _ratio_rows(s['scenes'], lambda e: e.get('thesis', {}).get('cost_ratio'))


def _md_replanning_3d(s: dict) -> list[str]:
    budget = 'none' if s['budget_s'] is None else f'{s["budget_s"]:g} s'
    r, ref = s['rrt'], s['reference']
    out = [f'### 3D: ST-IRRT replanning from poses along planned paths ({s["poses"]} poses per '
           f'scene from {s["plans"]} plans, target {s["window_m"][0] * 100:g}-'
           f'{s["window_m"][1] * 100:g} cm ahead)', '',
           f'Replanner: PlannerConfig().rrt ({r["trees"]} trees, K = {r["max_iterations"]}, '
           f'quorum {r["quorum"]}), fixed orientation, time budget {budget}. Quality: cost / '
           f'cost of an unhurried best-of-{ref["trees"]} (K = {ref["max_iterations"]}) from '
           'the same pose.', '']
    rows = [[c['scene'], str(c['n']), _f(c['success'] * 100, 1),
             _f(c['time_s']['median'], 1, 1e3), _f(c['time_s']['p95'], 1, 1e3),
             _f(c['time_s']['max'], 1, 1e3),
             _f(c['quality']['mean'], 4), _f(c['quality']['p95'], 4),
             _f(c['reference_time_s']['median'], 1, 1e3)] for c in s['cells']]
    return out + _table(['scene', 'poses', 'success [%]', 'time p50 [ms]', 'time p95 [ms]',
                         'time max [ms]', 'quality mean', 'quality p95',
                         'reference time p50 [ms]'], rows)


MARKDOWN = {
    'table4_1': _md_table4_1, 'table4_2': _md_table4_2, 'table4_3': _md_table4_3,
    'best_of_n': _md_best_of_n, 'table4_4': _md_table4_4, 'unreachable': _md_unreachable,
    'kappa_min': _md_kappa_min, 'mt_rrt_3d': _md_mt_rrt_3d, 'replanning_3d': _md_replanning_3d,
    'plan_quality': bench_plans.md_plan_quality, 'plan_budget': bench_plans.md_plan_budget,
    'entry_choice': bench_plans.md_entry_choice,
    'soak': _md_soak,
    'speed': _md_speed,
}


def render_markdown(results: dict) -> str:
    """Return the results as Markdown: the machine, then one table per section."""
    m, c = results['machine'], results['config']
    lines = ['# needle-steering bench', '',
             f'- machine: {m["platform"]}; CPU {m["cpu"]}; {m["cores"]} cores '
             f'({m["cores_usable"]} usable)',
             f'- python {m["python"]}, numpy {m["numpy"]}, scipy {m["scipy"]}, '
             f'matplotlib {m["matplotlib"]}',
             f'- seed {c["seed"]}, {c["jobs"]} worker processes' +
             (', quick (run counts / 10)' if c['quick'] else '') +
             (f', {c["runs"]} runs per cell' if c['runs'] is not None else ''),
             f'- started {results["started"]}, wall time {results.get("wall_s", 0.0):.1f} s; '
             f'load average (1, 5, 15 min) {_load(m["load_average"])} at the start, '
             f'{_load(results.get("load_average_end"))} at the end',
             f'- code: {_code(results.get("code"))}',
             '- thesis: Matlab R2018a on a 3.6 GHz Core i7; its times are for comparison of '
             'trends only']
    for name, section in results['sections'].items():
        lines += ['']
        if 'error' in section:
            lines += [f'### {name}: FAILED', '', f'`{section["error"]}`']
        else:
            lines += MARKDOWN[name](section)
        lines += ['', f'({name}: {section["wall_s"]:.1f} s wall)']
    return '\n'.join(lines) + '\n'


# --- Figures -----------------------------------------------------------------------------------

def write_figures(results: dict, out_dir: Path) -> list[Path]:
    """Write the PNG figures of the sections present; return their paths."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    sections = {k: v for k, v in results['sections'].items() if 'error' not in v}
    written = []

    def save(fig, name):
        path = out_dir / name
        fig.tight_layout()
        fig.savefig(path, dpi=120)
        plt.close(fig)
        written.append(path)

    if 'table4_4' in sections:
        entries = sections['table4_4']['scenes']
        fig, axes = plt.subplots(1, 2, figsize=(10, 4))
        for ax, key, title in ((axes[0], 'cost_m', 'cost'), (axes[1], 'time_s', 'time')):
            for k, (strategy, color) in enumerate((('multi', 'tab:blue'),
                                                   ('sequential', 'tab:orange'))):
                data = [[v / e['sequential'][key]['mean'] for v in e[strategy]['runs'][key]
                         if v is not None] for e in entries]
                box = ax.boxplot(data, positions=np.arange(len(entries)) * 3 + k, widths=0.8,
                                 patch_artist=True)
                for patch in box['boxes']:
                    patch.set_facecolor(color)
                box['boxes'][0].set_label('MT-RRT' if strategy == 'multi' else 'sequential')
            ax.set_xticks(np.arange(len(entries)) * 3 + 0.5, [e['scene'] for e in entries])
            ax.axhline(1.0, color='grey', lw=0.8, ls='--')
            ax.set_ylabel(f'{title} / sequential mean')
            ax.set_title(f'Fig. 4.8: {title}, normalized by the sequential mean', fontsize=10)
            ax.legend(fontsize=8)
        save(fig, 'fig4_8.png')
    if 'kappa_min' in sections:
        for name, key, title, log in (('fig4_11.png', 'cost_ratio', 'cost', False),
                                      ('fig4_12.png', 'time_ratio', 'planning time', True)):
            fig, ax = plt.subplots(figsize=(6, 4))
            for e in sections['kappa_min']['scenes']:
                k = [c['kappa_min'] for c in e['cells']]
                ax.plot(k, [c[key] for c in e['cells']], 'o-', label=e['scene'])
                if key == 'time_ratio':
                    ax.plot([KAPPA_MIN[-1]], [e['thesis_time_ratio_18']], 'x', ms=8,
                            label=f'{e["scene"]} (thesis)')
            if log:
                ax.set_yscale('log')
            ax.set_xlabel('kappa_min [1/m]')
            ax.set_ylabel(f'{title} / mean at kappa_min = 0')
            ax.set_title(f'Fig. {name[3:7].replace("_", ".")}: {title} ratio')
            ax.legend(fontsize=8)
            save(fig, name)
    if 'replanning_3d' in sections:
        fig, ax = plt.subplots(figsize=(6, 4))
        cells = sections['replanning_3d']['cells'][:-1]
        times = np.concatenate([np.array(c['runs']['time_s']) * 1e3 for c in cells])
        bins = np.geomspace(times.min() * 0.9, times.max() * 1.1, 40)  # a long tail
        for c in cells:
            ax.hist(np.array(c['runs']['time_s']) * 1e3, bins=bins, histtype='step', lw=1.5,
                    label=c['scene'])
        ax.set_xscale('log')
        ax.set_xlabel('replanning time [ms]')
        ax.set_ylabel('poses')
        ax.set_title('ST-IRRT replanning, target 3-6 cm ahead')
        ax.legend(fontsize=8)
        save(fig, 'replan_3d.png')
    if 'plan_budget' in sections:
        fig, ax = plt.subplots(figsize=(7, 4.5))
        bench_plans.figure_plan_budget(sections['plan_budget'], ax)
        save(fig, 'plan_budget.png')
    return written


def write_outputs(results: dict, out_dir: str | os.PathLike) -> list[Path]:
    """Write results.json, results.md and the figures to `out_dir`; return the paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / 'results.json', _json_safe(results))
    (out / 'results.md').write_text(render_markdown(results))
    return [out / 'results.json', out / 'results.md'] + write_figures(results, out)


# --- Command line ------------------------------------------------------------------------------

def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of `needle-steering bench` to `parser`."""
    parser.add_argument('--suite', choices=('2d', '3d', 'all', 'soak', 'speed'), default='all',
                        help='which sections to run (default: all, the planning sections; '
                        'soak: --soak-runs consecutive ROS runs of --soak-scene; speed: '
                        'whole `run` against whole `simulate` of --soak-scene, 3 rounds)')
    parser.add_argument('--only', action='append', choices=KNOWN_SECTIONS, metavar='SECTION',
                        help='run just this section (repeatable; overrides --suite): '
                        + ', '.join(KNOWN_SECTIONS))
    parser.add_argument('--soak-runs', type=int_arg(1), default=20, metavar='N',
                        help='consecutive `needle-steering run`s of the soak (default: 20)')
    parser.add_argument('--soak-scene', default='biopsy-3d-7-moving', metavar='SCENE',
                        help='the scene of the soak (default: biopsy-3d-7-moving)')
    parser.add_argument('--quick', action='store_true',
                        help='divide the run counts by 10 (a smoke run, under a minute)')
    parser.add_argument('--out', default='out/bench', metavar='DIR',
                        help='directory of results.json, results.md and the figures')
    parser.add_argument('--seed', type=int_arg(0), default=0, help='base seed')
    parser.add_argument('--jobs', type=int_arg(1), default=min(2, os.cpu_count() or 1),
                        help='worker processes (default: 2)')
    parser.add_argument('--runs', type=int_arg(1),
                        help="runs of every cell instead of the thesis' counts")
    parser.add_argument('--table41-iterations', type=int_arg(1), metavar='K',
                        help='K of Table 4.1 (default: 10000 as the thesis; 1000 with --quick)')
    parser.add_argument('--iterations', type=int_arg(1), default=1000, metavar='K',
                        help='K of the single trees of Tables 4.2 and 4.3 (default: 1000)')
    parser.add_argument('--kappa18-runs', type=int_arg(1), metavar='N',
                        help='runs of the kappa_min = 18 1/m cells (default: as the others)')
    parser.add_argument('--replan-poses', type=int_arg(1), default=100, metavar='N',
                        help='replanning poses per 3D scene (default: 100)')
    parser.add_argument('--replan-budget', type=positive_float, metavar='S',
                        help='time budget of each replanning call [s] (default: none)')
    parser.add_argument('--budget-runs', type=int_arg(1), default=10, metavar='N',
                        help='seeds per budget of plan_budget (default: 10; budgets up to 10 s)')


def config_from_args(args: argparse.Namespace) -> BenchConfig:
    """Return the BenchConfig of parsed `bench` options."""
    if args.only:
        sections = tuple(s for s in KNOWN_SECTIONS if s in args.only)
    else:
        sections = {'2d': SECTIONS_2D, '3d': SECTIONS_3D, 'all': SECTIONS,
                    'soak': ('soak',), 'speed': ('speed',)}[args.suite]
    return BenchConfig(sections=sections, seed=args.seed, quick=args.quick, runs=args.runs,
                       jobs=args.jobs, table41_iterations=args.table41_iterations,
                       iterations=args.iterations, kappa18_runs=args.kappa18_runs,
                       replan_poses=args.replan_poses, replan_budget_s=args.replan_budget,
                       budget_runs=args.budget_runs,
                       soak_runs=args.soak_runs, soak_scene=args.soak_scene)


def run(args: argparse.Namespace) -> int:
    """Run `needle-steering bench`; print the Markdown; return the exit code."""
    config = config_from_args(args)
    results = run_bench(config, progress=sys.stderr)
    print(render_markdown(results), end='', flush=True)
    try:
        paths = write_outputs(results, args.out)
    except OSError as exc:
        print(f'needle-steering bench: cannot write {args.out}: {exc}', file=sys.stderr)
        return 1
    print(f'bench: wrote {", ".join(map(str, paths))}', file=sys.stderr)
    failed = [name for name, s in results['sections'].items() if 'error' in s]
    if failed:
        print(f'needle-steering bench: failed sections: {", ".join(failed)}', file=sys.stderr)
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark suite as `python -m needle_steering.bench`."""
    parser = argparse.ArgumentParser(prog='needle-steering bench', description=__doc__.split(
        '\n')[1])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == '__main__':
    sys.exit(main())
