"""
Bench sections of chapter 5 (3D): MT-RRT_3D against sequential insertions, ST-IRRT replanning.

`mt_rrt_3d`: whole plans of both planners on the 3D scenes with the targets at t = 0 (Fig.
5.6). `replanning_3d`: ST-IRRT from tip poses along planned paths, 3-6 cm before their target
(the workload of the closed loop), against an unhurried reference replan from the same pose.
"""

from __future__ import annotations

from dataclasses import asdict, replace
import functools

import numpy as np

from .bench_cells import (_cell_id, _checker, _f, _md_versus, _ratio_rows, _scene, _versus,
                          _table, stats)
from .core.kinematics import arc_transform
from .core.multi_target import default_config, plan_scene
from .core.rrt import Problem, RRTConfig, st_rrt

SCENES_3D = ('biopsy-3d-7', 'homogeneous-3d-5-moving')
REPLAN_WINDOW = (0.03, 0.06)  # remaining path length to the target of a replanning pose [m]
THESIS_56_COST_RATIO = 0.64  # Fig. 5.6: the cost "drops by an average of 36%"


# --- Runs (module level, so worker processes can run them) -----------------------------------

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


# --- Sections ----------------------------------------------------------------------------------

def mt_rrt_3d(runner, config) -> dict:
    """MT-RRT_3D against sequential insertions (targets at t = 0), Fig. 5.6."""
    n = config.count(100)
    thesis = {'homogeneous-3d-5-moving': {'cost_ratio': THESIS_56_COST_RATIO}}
    return {'runs': n, 'seeds': [config.seed, config.seed + n - 1],
            'scenes': _versus(runner, config, SCENES_3D, n, thesis)}


def replanning_3d(runner, config) -> dict:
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


# --- Markdown ----------------------------------------------------------------------------------

def md_mt_rrt_3d(s: dict) -> list[str]:
    """Markdown of `mt_rrt_3d`."""
    out = [f'### 3D: MT-RRT_3D against sequential insertions (targets at t = 0; {s["runs"]} '
           f'runs, seeds {s["seeds"][0]}..{s["seeds"][1]})', '',
           'Thesis, Fig. 5.6 (homogeneous tissue, five moving targets): the cost drops by 36% '
           'on average.', '']
    out += _md_versus(s['scenes'], False) + ['']
    return out + _ratio_rows(s['scenes'], lambda e: e.get('thesis', {}).get('cost_ratio'))


def md_replanning_3d(s: dict) -> list[str]:
    """Markdown of `replanning_3d`."""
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
