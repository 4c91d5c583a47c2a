"""Planners: valid plans (docs/plan.md rules) for every scene, determinism, RRT behaviour."""

from dataclasses import replace
import json
from pathlib import Path
import subprocess
import sys

import numpy as np
import pytest

from needle_steering.core.kinematics import make_pose
from needle_steering.core.multi_target import checker_for, default_config, plan_scene
from needle_steering.core.plan import plan_from_dict, plan_to_dict, read_plan, validate_plan, \
    write_plan
from needle_steering.core.rrt import PlanStatus, Problem, st_rrt
from needle_steering.core.scene_yaml import load_scene, parse_scene

SCENES = Path(__file__).resolve().parents[1] / 'config' / 'scenes'
ALL = sorted(p.stem for p in SCENES.glob('*.yaml'))


@pytest.fixture(scope='module')
def plans():
    out = {}
    for name in ALL:
        scene = load_scene(SCENES / f'{name}.yaml')
        for strategy in ('multi', 'sequential'):
            out[name, strategy] = (scene, plan_scene(scene, strategy, seed=7))
    return out


@pytest.mark.parametrize('name', ALL)
@pytest.mark.parametrize('strategy', ['multi', 'sequential'])
def test_every_scene_gets_a_valid_plan(plans, name, strategy):
    scene, plan = plans[name, strategy]
    assert validate_plan(plan, scene) == []
    expected_unreached = ['T4'] if name == 'unreachable-behind-obstacle' else []
    assert plan.unreached == expected_unreached
    assert sorted(plan.reached + plan.unreached) == sorted(scene.target_names())
    assert plan.actions[-1] == {'retract_to': None}


@pytest.mark.parametrize('name', ['prostate-10', 'workspace-small', 'biopsy-3d-7'])
def test_multi_target_cuts_less_tissue_than_sequential(plans, name):
    multi = plans[name, 'multi'][1].insertion_length
    sequential = plans[name, 'sequential'][1].insertion_length
    assert multi < 0.75 * sequential


def test_same_seed_same_plan():
    scene = load_scene(SCENES / 'prostate-10.yaml')
    a, b = (plan_to_dict(plan_scene(scene, 'multi', seed=3)) for _ in range(2))
    for doc in (a, b):
        doc.pop('planning_time_s')
    assert a == b
    c = plan_to_dict(plan_scene(scene, 'multi', seed=4))
    c.pop('planning_time_s')
    assert c != a


def test_plan_json_round_trip(tmp_path, plans):
    scene, plan = plans['biopsy-3d-7', 'multi']
    path = tmp_path / 'plan.json'
    write_plan(plan, path)
    doc = json.loads(path.read_text())
    assert doc['format'] == 'needle-plan/1' and doc['dimension'] == 3
    assert doc['segments'][0]['parent'] is None
    again = read_plan(path)
    assert validate_plan(again, scene) == []
    assert plan_to_dict(again) == plan_to_dict(plan)
    assert list(tmp_path.iterdir()) == [path]  # no temp file left


def test_validator_finds_broken_plans(plans):
    """The checks can fail: each rule of docs/plan.md catches its own kind of damage."""
    scene, plan = plans['prostate-10', 'multi']
    doc = plan_to_dict(plan)

    def broken(edit):
        d = json.loads(json.dumps(doc))
        edit(d)
        return validate_plan(plan_from_dict(d), scene)

    def tight_radius(d):
        d['segments'][0]['radius'] = 0.01

    def moved_end(d):
        d['segments'][1]['end'][0][3] += 1e-3

    def wrong_cost(d):
        d['insertion_length'] += 0.01

    def wrong_target(d):
        reach = [a for a in d['actions'] if 'reach' in a]
        reach[0]['reach'], reach[1]['reach'] = reach[1]['reach'], reach[0]['reach']

    def bad_insert(d):
        d['actions'].insert(0, {'insert': len(d['segments']) - 1})

    for edit in (tight_radius, moved_end, wrong_cost, wrong_target, bad_insert):
        assert broken(edit), edit.__name__


def test_validator_catches_obstacle_and_workspace_violations():
    scene = load_scene(SCENES / 'fig4-4-in-front.yaml')
    plan = plan_scene(scene, 'multi', seed=1)
    doc = plan_to_dict(plan)
    # A straight root aimed through the obstacle box.
    from needle_steering.core.kinematics import arc_transform, frame_from_direction
    start = make_pose(frame_from_direction([0, 0.02, 0.055]), [0, 0, 0])
    doc['segments'][0]['start'] = start.tolist()
    doc['segments'][0]['radius'] = None
    doc['segments'][0]['length'] = 0.06
    doc['segments'][0]['phi'] = 0.0
    doc['segments'][0]['end'] = (start @ arc_transform(0.06, 0.0, 0.0)).tolist()
    problems = validate_plan(plan_from_dict(doc), scene)
    assert any('inside an obstacle' in p for p in problems)


def _random_scene(rng, dimension):
    """Return a valid random scene: targets ahead of the entry, a few obstacles off-axis."""
    n = int(rng.integers(3, 7))
    if dimension == 2:
        targets = [{'name': f'T{i}', 'position': [float(rng.uniform(-0.015, 0.015)),
                                                  float(rng.uniform(0.05, 0.09))]}
                   for i in range(n)]
        obstacles = [{'name': 'O1', 'sphere': {'center': [float(rng.choice([-1, 1]) * 0.03),
                                                          0.05], 'radius': 0.004}}]
        ws = {'min': [-0.05, 0.0], 'max': [0.05, 0.1]}
        entry = {'position': [0.0, 0.0]}
    else:
        targets = [{'name': f'T{i}', 'position': [float(v) for v in rng.uniform(
            [-0.012, -0.012, 0.05], [0.012, 0.012, 0.09])]} for i in range(n)]
        obstacles = [{'name': 'O1', 'sphere': {'center': [0.018, 0.018, 0.04],
                                               'radius': 0.004}}]
        ws = {'min': [-0.025, -0.025, 0.0], 'max': [0.025, 0.025, 0.1]}
        entry = {'position': [0.0, 0.0, 0.0]}
    return parse_scene({'name': f'random-{dimension}d', 'dimension': dimension,
                        'workspace': ws, 'entry': entry, 'needle': {'kappa0': 20.0},
                        'safety_margin': 0.0005, 'targets': targets, 'obstacles': obstacles})


@pytest.mark.parametrize('dimension', [2, 3])
def test_random_scenes_get_valid_plans(dimension):
    rng = np.random.default_rng(dimension)
    for k in range(4):
        scene = _random_scene(rng, dimension)
        for strategy in ('multi', 'sequential'):
            plan = plan_scene(scene, strategy, seed=k)
            assert validate_plan(plan, scene) == []
            assert plan.unreached == []


def test_entry_direction_is_respected():
    doc = {'name': 'fixed-entry', 'dimension': 3,
           'workspace': {'min': [-0.03, -0.03, 0.0], 'max': [0.03, 0.03, 0.1]},
           'entry': {'position': [0.0, 0.0, 0.0], 'direction': [0.0, 0.1, 1.0]},
           'needle': {'kappa0': 20.0},
           'targets': [{'name': 'A', 'position': [0.005, 0.01, 0.07]},
                       {'name': 'B', 'position': [-0.004, 0.0, 0.06]}]}
    scene = parse_scene(doc)
    plan = plan_scene(scene, 'multi', seed=2)
    assert validate_plan(plan, scene) == []
    roots = [s for s in plan.segments if s.parent is None]
    for s in roots:
        assert np.allclose(s.start[:3, 2], scene.entry_direction)


def test_st_rrt_single_target_cost_near_thesis():
    """bias4 best-of-forest in front of the obstacle: about Table 4.3's 8.69 cm."""
    scene = load_scene(SCENES / 'fig4-4-in-front.yaml')
    cfg = default_config(scene)
    problem = Problem(make_pose(np.eye(3), scene.entry_position), scene.target_positions()[0],
                      scene.target_radius, scene.kappa0, checker_for(scene, cfg),
                      free_orientation=True, planar=True)
    rng = np.random.default_rng(0)
    single = [st_rrt(problem, replace(cfg.rrt, trees=1, quorum=1.0), rng) for _ in range(40)]
    assert all(r.ok for r in single)
    mean = np.mean([r.cost for r in single])
    assert 0.0823 < mean < 0.0913   # within 5 % of 8.69 cm
    assert all(r.goal_error <= scene.target_radius for r in single)


def test_st_rrt_statuses():
    scene = load_scene(SCENES / 'fig4-4-behind.yaml')
    cfg = default_config(scene)
    checker = checker_for(scene, cfg)
    inside = np.array([0.0, 0.02, 0.055])
    problem = Problem(np.eye(4), inside, 0.001, 20.0, checker, free_orientation=True,
                      planar=True)
    assert st_rrt(problem, cfg.rrt, np.random.default_rng(0)).status is \
        PlanStatus.INVALID_GOAL
    # From a fixed pose looking away, a target behind the tip cannot be reached in budget.
    start = make_pose(np.eye(3), [0.0, 0.0, 0.05])
    behind = Problem(start, np.array([0.0, 0.0, 0.01]), 0.001, 20.0, checker, planar=True)
    result = st_rrt(behind, replace(cfg.rrt, max_iterations=30), np.random.default_rng(0))
    assert result.status in (PlanStatus.APPROXIMATE, PlanStatus.TIMEOUT, PlanStatus.INFEASIBLE)
    assert not result.ok


def test_core_never_imports_ros():
    core = Path(__file__).resolve().parents[1] / 'needle_steering' / 'core'
    for path in core.glob('*.py'):
        assert 'rclpy' not in path.read_text(), path
    code = ('import sys, importlib, pkgutil, needle_steering.core as c\n'
            'for m in pkgutil.iter_modules(c.__path__):\n'
            '    importlib.import_module("needle_steering.core." + m.name)\n'
            'bad = [m for m in sys.modules if m.split(".")[0] in ("rclpy", "rosidl_runtime_py")]\n'
            'assert not bad, bad\n')
    subprocess.run([sys.executable, '-c', code], check=True)
