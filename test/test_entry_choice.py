"""Issue 12: the tree search, the anytime budget, and the entry chosen over candidates/region."""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from needle_steering.cli import main
from needle_steering.core import multi_target as mt
from needle_steering.core.plan import Plan, read_plan, validate_plan
from needle_steering.core.scene_yaml import load_scene

SCENES = Path(__file__).resolve().parents[1] / 'config' / 'scenes'


def _scene(name):
    return load_scene(SCENES / f'{name}.yaml')


def _roots(plan):
    return np.array([s.start[:3, 3] for s in plan.segments if s.parent is None])


def test_entry_keys_are_parsed():
    template, region = _scene('template-prostate-10'), _scene('region-biopsy-3d-7')
    assert template.entry_candidates.shape == (9, 3)
    np.testing.assert_allclose(template.entry_candidates[:, 1], np.linspace(-0.02, 0.02, 9),
                               atol=1e-12)
    assert template.entry_region is None
    # The nominal entry: the candidate nearest to the candidates' centroid.
    np.testing.assert_allclose(template.entry_position, [0.0, 0.0, 0.0])
    np.testing.assert_allclose(region.entry_region.min, [-0.01, -0.01, 0.0])
    np.testing.assert_allclose(region.entry_region.max, [0.01, 0.01, 0.0])
    assert region.entry_candidates is None
    single = _scene('prostate-10')
    assert single.entry_candidates is None and single.entry_region is None


@pytest.mark.parametrize('name', ['template-prostate-10', 'region-biopsy-3d-7'])
@pytest.mark.parametrize('strategy', ['multi', 'sequential'])
def test_entry_choice_plans_are_valid(name, strategy):
    scene = _scene(name)
    plan = mt.plan_scene(scene, strategy, seed=2)
    assert validate_plan(plan, scene) == []
    assert sorted(plan.reached) == sorted(scene.target_names())
    roots = _roots(plan)
    if scene.entry_candidates is not None:
        gaps = np.linalg.norm(roots[:, None] - scene.entry_candidates[None], axis=2).min(1)
        assert gaps.max() < 1e-9
    else:
        assert np.all(roots >= scene.entry_region.min - 1e-9)
        assert np.all(roots <= scene.entry_region.max + 1e-9)


def test_validator_refuses_a_root_off_the_candidates():
    scene = _scene('template-prostate-10')
    plan = mt.plan_scene(scene, 'sequential', seed=0)
    shift = np.eye(4)
    shift[1, 3] = 0.0025            # halfway between two template holes
    segments = [replace(s, start=shift @ s.start, end=shift @ s.end) for s in plan.segments]
    moved = Plan(**{**plan.__dict__, 'segments': segments})
    assert any('root does not start at the entry' in p for p in validate_plan(moved, scene))
    # The same root is fine for the single-entry scene only where it is the entry point.
    assert validate_plan(plan, scene) == []


@pytest.mark.parametrize('choice,single', [('template-prostate-10', 'prostate-10'),
                                           ('region-biopsy-3d-7', 'biopsy-3d-7')])
def test_entry_choice_is_never_longer_than_the_single_entry(choice, single):
    # The first round grows the single entry's tree, then may move insertions only if shorter.
    for seed in (0, 1):
        free = mt.plan_scene(_scene(choice), 'multi', seed=seed).insertion_length
        fixed = mt.plan_scene(_scene(single), 'multi', seed=seed).insertion_length
        assert free <= fixed + 1e-9


def test_tree_search_is_shorter_than_the_thesis_order():
    scene = _scene('prostate-10')
    thesis = replace(mt.default_config(scene), search='thesis')
    tree = [mt.plan_scene(scene, 'multi', seed=s).insertion_length for s in range(4)]
    old = [mt.plan_scene(scene, 'multi', thesis, seed=s).insertion_length for s in range(4)]
    assert np.mean(tree) < 0.9 * np.mean(old)


def test_search_tree_undo_and_regrow_keep_the_length_consistent():
    scene = _scene('workspace-small')
    planner = mt._Planner(scene, mt.default_config(scene), np.random.default_rng(3))
    tree, unreached = mt._tree_round(planner, planner.config)
    assert unreached == [] and sorted(tree.reached()) == list(range(len(scene.targets)))

    def total():
        return sum(e.length for e, alive in zip(tree.edges, tree.alive) if alive)

    assert tree.length == pytest.approx(total())
    before = tree.length
    mark = tree.mark()
    leaf = next(e for e in range(len(tree.edges)) if tree.alive[e] and tree.edges[e].target
                is not None and not tree.children[e])
    edges, targets = tree.cut(leaf)
    assert targets == [tree.edges[leaf].target] and tree.length < before
    tree.grow(targets)
    tree.undo(mark)
    tree.revive(edges)
    assert tree.length == pytest.approx(before) == pytest.approx(total())
    kept = tree.improve(2)
    assert tree.length <= before + 1e-12 and tree.length == pytest.approx(total())
    assert kept >= 0


def test_budget_keeps_the_best_plan(tmp_path):
    scene = _scene('workspace-small')
    default = mt.plan_scene(scene, 'multi', seed=4)
    anytime = mt.plan_scene(scene, 'multi', mt.default_config(scene).with_budget(0.3), seed=4)
    assert validate_plan(anytime, scene) == []
    assert anytime.insertion_length <= default.insertion_length + 1e-9
    assert anytime.extras['search_rounds'] >= 1
    out = tmp_path / 'p.json'
    assert main(['plan', str(SCENES / 'workspace-small.yaml'), '--budget', '0.05', '-o',
                 str(out)]) == 0
    assert validate_plan(read_plan(out), scene) == []
    with pytest.raises(SystemExit) as exit_info:
        main(['plan', str(SCENES / 'workspace-small.yaml'), '--budget', '0'])
    assert exit_info.value.code == 2


def test_choose_entry_hook_for_a_closed_loop_trunk():
    scene = _scene('template-prostate-10')
    targets = scene.target_positions(0.0)
    frame, arcs = mt.choose_entry(scene, targets[5], np.delete(targets, 5, axis=0),
                                  np.random.default_rng(0))
    gaps = np.linalg.norm(scene.entry_candidates - frame[:3, 3], axis=1)
    assert gaps.min() < 1e-12
    np.testing.assert_allclose(arcs[0].start, frame)
    assert np.linalg.norm(arcs[-1].end[:3, 3] - targets[5]) <= scene.target_radius + 1e-9
    checker = mt.checker_for(scene, mt.default_config(scene))
    assert all(checker.arcs_valid(a.start[None], a.length, a.curvature, a.phi)[0] for a in arcs)
    # One entry point: the hook enters there.
    single = _scene('prostate-10')
    frame, _ = mt.choose_entry(single, targets[0], targets[1:], np.random.default_rng(0))
    np.testing.assert_allclose(frame[:3, 3], single.entry_position)


def test_bench_plan_sections(tmp_path):
    from needle_steering import bench
    config = bench.BenchConfig(sections=('plan_quality', 'plan_budget'), runs=1, jobs=1,
                               budget_runs=1, quick=True)
    results = bench.run_bench(config)
    quality = results['sections']['plan_quality']
    assert [c['scene'] for c in quality['cells']] == list(bench.bench_plans.PLAN_SCENES)
    assert all(c['invalid'] == 0 and c['cost_m']['mean'] > 0.0 for c in quality['cells'])
    budget = results['sections']['plan_budget']
    assert budget['budgets_s'][0] is None and len(budget['scenes']) == 5
    paths = bench.write_outputs(results, tmp_path)
    assert 'plan_budget.png' in {p.name for p in paths}
    assert 'Cost against a time budget' in (tmp_path / 'results.md').read_text()


def test_template_holes_shorten_the_plan_by_regrowing_around_a_moved_insertion():
    # One sweep of the local search leaves seed 0 at the single entry's 30.05 cm: moving an
    # insertion to another hole pays only once the branches are regrown around it.
    scene = _scene('template-prostate-10')
    assert mt.default_config(scene).improve_passes == mt.ENTRY_CHOICE_PASSES > 1
    plan = mt.plan_scene(scene, 'multi', seed=0)
    single = mt.plan_scene(_scene('prostate-10'), 'multi', seed=0)
    assert validate_plan(plan, scene) == []
    assert plan.insertion_length <= 0.96 * single.insertion_length
    assert np.any(np.abs(_roots(plan)[:, 1]) > 1e-9)  # not from the nominal (centre) hole
