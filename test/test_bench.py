"""The benchmark suite: Table 4.3 and Table 4.4 paths with tiny run counts, outputs, CLI."""

import json
import math

import numpy as np
import pytest

from needle_steering import bench, bench_2d, bench_3d
from needle_steering.cmdline import scene_path
from needle_steering.core.multi_target import plan_scene
from needle_steering.core.scene_yaml import load_scene

CONFIG = bench.BenchConfig(sections=('table4_3', 'table4_4'), runs=3, jobs=1, iterations=200,
                           seed=5)


def _positive(x):
    return x is not None and math.isfinite(x) and x > 0.0


@pytest.fixture(scope='module')
def results():
    return bench.run_bench(CONFIG)


def test_table4_3_cells(results):
    section = results['sections']['table4_3']
    assert 'error' not in section
    assert section['runs'] == 3 and section['iterations'] == 200
    cells = {(c['target'], c['bias']): c for c in section['cells']}
    assert set(cells) == {(t, b) for t in ('T_io', 'T_bo') for b in ('bias2', 'bias4')}
    for (target, _), c in cells.items():
        scene = load_scene(scene_path(dict(bench_2d.TARGETS_2D)[target]))
        chord = np.linalg.norm(scene.target_positions(0.0)[0] - scene.entry_position)
        # A failure is a run without a path: exactly the runs that have no cost.
        assert c['n'] == 3
        assert c['failures'] == sum(cost is None for cost in c['runs']['cost_m'])
        assert len(c['runs']['time_s']) == 3
        assert all(_positive(t) for t in c['runs']['time_s'])
        # A tree may reach the target straight from its root: no node added.
        assert _positive(c['time_s']['mean']) and c['nodes']['mean'] >= 0.0
        if c['failures'] < 3:
            # The straight line to the target region bounds any path's length from below.
            assert chord - scene.target_radius <= c['cost_m']['mean'] < 2 * chord


def test_table4_4_scenes(results):
    section = results['sections']['table4_4']
    assert 'error' not in section
    assert section['seeds'] == [5, 7]
    assert [e['scene'] for e in section['scenes']] == list(bench_2d.WORKSPACES_2D)
    for e in section['scenes']:
        for strategy in ('multi', 'sequential'):
            c = e[strategy]
            assert c['n'] == 3
            assert all(_positive(v) for v in c['runs']['cost_m'] + c['runs']['time_s'])
            assert c['unreached'] == {}
        # Retracting partway beats full insertions (thesis 4.3.2).
        assert 0.0 < e['cost_ratio'] < 1.0 and _positive(e['time_ratio'])


def test_plan_runs_match_the_plan_command_seeds(results):
    scene = load_scene(scene_path('workspace-small'))
    first = results['sections']['table4_4']['scenes'][0]['multi']['runs']['cost_m'][0]
    assert first == pytest.approx(plan_scene(scene, 'multi', seed=5).insertion_length)


def test_single_tree_runs_repeat_for_a_seed(results):
    again = bench.run_bench(bench.BenchConfig(sections=('table4_3',), runs=3, jobs=1,
                                              iterations=200, seed=5))
    for a, b in zip(results['sections']['table4_3']['cells'],
                    again['sections']['table4_3']['cells']):
        assert a['runs']['cost_m'] == b['runs']['cost_m']
        assert a['runs']['nodes'] == b['runs']['nodes']


def test_outputs_are_strict_json_markdown_and_figures(results, tmp_path):
    paths = bench.write_outputs(results, tmp_path)
    names = {p.name for p in paths}
    assert {'results.json', 'results.md', 'fig4_8.png'} <= names

    def no_constants(name):
        raise AssertionError(f'{name} in results.json')
    doc = json.loads((tmp_path / 'results.json').read_text(), parse_constant=no_constants)
    assert doc['format'] == bench.FORMAT
    assert doc['machine']['cores'] >= 1 and doc['machine']['numpy'] == np.__version__
    assert set(doc['sections']) == {'table4_3', 'table4_4'}
    markdown = (tmp_path / 'results.md').read_text()
    assert '### Table 4.3' in markdown and '(8.69)' in markdown and '(35.89)' in markdown
    assert (tmp_path / 'fig4_8.png').read_bytes()[:4] == b'\x89PNG'


def test_replanning_poses_lie_on_the_plan_with_the_target_ahead():
    scene = load_scene(scene_path('biopsy-3d-7'))
    plan = plan_scene(scene, 'multi', seed=0)
    paths = bench_3d.target_paths(plan)
    assert sorted(name for name, _ in paths) == sorted(plan.reached)
    for _, segments in paths:
        total = sum(s.length for s in segments)
        assert np.allclose(bench_3d.pose_along(segments, total), segments[-1].end)
        assert np.allclose(bench_3d.pose_along(segments, 0.0)[:3, 3], scene.entry_position)
    rng = np.random.default_rng(0)
    for _ in range(20):
        name, pose, remaining = bench_3d.replan_pose(plan, rng)
        assert bench_3d.REPLAN_WINDOW[0] <= remaining <= bench_3d.REPLAN_WINDOW[1]
        target = scene.target_positions(0.0)[scene.target_names().index(name)]
        # Along an arc the chord is shorter than the path, and the reach ends within 1 mm.
        assert np.linalg.norm(target - pose[:3, 3]) <= remaining + scene.target_radius


def test_scene_path_and_bad_options():
    assert scene_path('prostate-10').name == 'prostate-10.yaml'
    assert scene_path('prostate-10.yaml') == scene_path('prostate-10')
    with pytest.raises(FileNotFoundError):
        scene_path('no-such-scene')
    with pytest.raises(ValueError):
        bench.run_bench(bench.BenchConfig(sections=('table9',)))
    for argv in (['--jobs', '0'], ['--seed', '-1'], ['--only', 'table9'], ['--replan-budget',
                                                                           'x']):
        with pytest.raises(SystemExit) as exc:
            bench.main(argv)
        assert exc.value.code == 2
