"""`needle-steering simulate`: options, bad input, the summary, JSON reports and figures."""

import argparse
import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from needle_steering import simulate
from needle_steering.cli import BadInput
from needle_steering.core.datatypes import Event
from needle_steering.core.scene import SceneError

ROOT = Path(__file__).resolve().parents[1]
SCENES = ROOT / 'config' / 'scenes'
SCENE = str(SCENES / 'homogeneous-3d-5-moving.yaml')
REPORT_KEYS = ['scene', 'strategy', 'seed', 'targets', 'insertion_length_m',
               'min_obstacle_clearance_m', 'replan_latency_s', 'duration_s', 'deadline_misses',
               'retries', 'world', 'entries', 'entry_refusals']


def fake_errors(seed, n):
    """Return the targeting errors the fake run leaves, per target [m]."""
    return np.random.default_rng([seed, 1]).uniform(1e-4, 5e-4, n)


def fake_run(scene, strategy, seed, delta):
    """Return a RunRecord-shaped run: the tip jumps next to each target, 25 Hz for 6 s."""
    rng = np.random.default_rng(seed)
    names = scene.target_names()
    stamps = np.arange(0.0, 6.0 + 1e-9, 0.04)
    targets = np.stack([scene.target_positions(t) for t in stamps])
    tip = np.zeros((len(stamps), 3))
    tip[:, 2] = 0.01 * stamps
    errors = fake_errors(seed, len(names))
    reach = [25 * (k + 1) for k in range(len(names))]
    events = [Event('procedure_started', 0.0, extra={'strategy': strategy, 'seed': seed})]
    for k, i in enumerate(reach):
        tip[i] = targets[i, k] + [errors[k], 0.0, 0.0]
        events.append(Event('target_reached', float(stamps[i]), names[k]))
    events.append(Event('procedure_done', 6.0))
    poses = np.broadcast_to(np.eye(4), (len(stamps), 4, 4)).copy()
    poses[:, :3, 3] = tip
    k_stamps = np.arange(1.0, 6.0 + 1e-9, delta)
    kappa_true = 20.0 * (1.0 + 0.1 * np.sin(k_stamps))
    return SimpleNamespace(
        scene=scene.name, strategy=strategy, seed=seed, delta=delta, stamps=stamps,
        true_tip=poses, measured_tip=poses, true_targets=targets, target_names=names,
        events=events, commands=[], applied=[],
        kappa_estimate=np.column_stack(
            [k_stamps, kappa_true + rng.normal(0, 0.5, len(k_stamps))]),
        kappa_true=np.column_stack([k_stamps, kappa_true]),
        replan_latency_s=rng.uniform(0.01, 0.05, len(k_stamps)),
        min_obstacle_clearance=float(rng.uniform(1e-3, 3e-3)),
        insertion_length=(0.30 if strategy == 'multi' else 0.50) + 0.01 * rng.random(),
        duration_s=6.0, path_points=tip, retraction_states=tip[reach[:2]] - [0.0, 0.0, 0.01])


@pytest.fixture
def fake(monkeypatch):
    monkeypatch.setattr(simulate, '_run_closed_loop', fake_run)


def parse(argv):
    parser = argparse.ArgumentParser(prog='needle-steering simulate')
    simulate.add_arguments(parser)
    return parser.parse_args(argv)


def test_runs_are_seeded_ordered_and_reported(fake, tmp_path, capsys):
    out = tmp_path / 'sub' / 'runs.json'
    assert simulate.run(parse([SCENE, '--runs', '3', '--seed', '4', '--jobs', '1',
                               '--json', str(out)])) == 0
    text = capsys.readouterr().out
    doc = json.loads(out.read_text())
    assert doc['scene'] == 'homogeneous-3d-5-moving' and doc['strategy'] == 'multi'
    assert [r['seed'] for r in doc['runs']] == [4, 5, 6]
    for report in doc['runs']:
        assert list(report) == REPORT_KEYS
        errors = [t['error_m'] for t in report['targets']]
        np.testing.assert_allclose(errors, fake_errors(report['seed'], 5), atol=1e-12)
    errors = np.array([fake_errors(s, 5) for s in (4, 5, 6)])
    row = next(line.split() for line in text.splitlines() if line.split()[:1] == ['T3'])
    assert row == ['T3', '3/3', f'{errors[:, 2].mean() * 1e3:.3f}',
                   f'{errors[:, 2].max() * 1e3:.3f}']
    assert f'targeting error mean {errors.mean() * 1e3:.3f} mm' in text
    assert 'reach rate 15/15 (100.0 %)' in text
    assert 'insertion length mean 30.' in text
    assert 'replanning latency p50' in text and '(18 replannings)' in text
    assert 'wall time' in text and 'reports written to' in text
    # Same seeds, same reports.
    again = tmp_path / 'again.json'
    assert simulate.run(parse([SCENE, '--runs', '3', '--seed', '4', '--jobs', '1',
                               '--json', str(again)])) == 0
    assert json.loads(again.read_text()) == doc


def test_packaged_scene_name_and_sequential(fake, tmp_path, capsys):
    out = tmp_path / 'runs.json'
    assert simulate.run(parse(['homogeneous-3d-5-moving', '--strategy', 'sequential',
                               '--jobs', '1', '--json', str(out)])) == 0
    doc = json.loads(out.read_text())
    assert doc['strategy'] == 'sequential' and len(doc['runs']) == 1
    assert 'strategy sequential: 1 run(s)' in capsys.readouterr().out


@pytest.mark.parametrize('argv, message', [
    (['--runs', '0'], '--runs must be at least 1'),
    (['--delta', '0'], '--delta must be a positive'),
    (['--delta', '-0.5'], '--delta must be a positive'),
    (['--delta', 'nan'], '--delta must be a positive'),
    (['--jobs', '0'], '--jobs must be at least 1'),
])
def test_bad_options_are_bad_input(fake, tmp_path, argv, message):
    out = tmp_path / 'runs.json'
    with pytest.raises(BadInput, match=message):
        simulate.run(parse([SCENE, '--json', str(out)] + argv))
    assert not out.exists()


def test_bad_scene_and_output(fake, tmp_path):
    with pytest.raises(SceneError, match='no such file'):
        simulate.run(parse([str(tmp_path / 'nope.yaml'), '--jobs', '1']))
    bad = tmp_path / 'bad.yaml'
    bad.write_text('name: x\n')
    with pytest.raises(SceneError):
        simulate.run(parse([str(bad), '--jobs', '1']))
    with pytest.raises(BadInput, match='is a directory'):
        simulate.run(parse([SCENE, '--json', str(tmp_path)]))
    assert sorted(p.name for p in tmp_path.iterdir()) == ['bad.yaml']


def test_a_failing_run_exits_one(monkeypatch, tmp_path, capsys):
    def broken(scene, strategy, seed, delta):
        if seed == 1:
            raise RuntimeError('tip left the workspace')
        return fake_run(scene, strategy, seed, delta)

    monkeypatch.setattr(simulate, '_run_closed_loop', broken)
    out = tmp_path / 'runs.json'
    assert simulate.run(parse([SCENE, '--runs', '2', '--jobs', '1', '--json', str(out)])) == 1
    err = capsys.readouterr().err
    assert 'multi seed 1 failed: RuntimeError: tip left the workspace' in err
    assert not out.exists()


def test_figures(fake, tmp_path, capsys):
    one, many, both = tmp_path / 'one.png', tmp_path / 'many.png', tmp_path / 'both.png'
    assert simulate.run(parse([SCENE, '--jobs', '1', '--plot', str(one)])) == 0
    assert simulate.run(parse([SCENE, '--runs', '4', '--jobs', '1', '--plot', str(many)])) == 0
    out = tmp_path / 'both.json'
    assert simulate.run(parse([SCENE, '--runs', '3', '--jobs', '1', '--compare',
                               '--plot', str(both), '--json', str(out)])) == 0
    text = capsys.readouterr().out
    for png in (one, many, both):
        assert png.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    assert not list(tmp_path.glob('.*.tmp'))
    doc = json.loads(out.read_text())
    assert doc['strategy'] == 'multi' and doc['compare']['strategy'] == 'sequential'
    ratios = [m['insertion_length_m'] / s['insertion_length_m']
              for m, s in zip(doc['runs'], doc['compare']['runs'])]
    np.testing.assert_allclose(doc['compare']['cost_ratio'], ratios)
    assert 'insertion length multi / sequential: mean 0.6' in text


def test_cli_wiring_exits_two_on_bad_input(tmp_path, capsys):
    from needle_steering import cli
    assert cli.main(['simulate', SCENE, '--runs', '0']) == 2
    assert cli.main(['simulate', str(tmp_path / 'nope.yaml')]) == 2
    err = capsys.readouterr().err
    assert err.count('\n') == 2 and 'Traceback' not in err


@pytest.mark.timeout(120)
def test_one_real_run(monkeypatch, tmp_path, capsys):
    from needle_steering.core.closed_loop import targeting_errors

    records = []

    def keep(scene, strategy, seed, delta):
        records.append(real(scene, strategy, seed, delta))
        return records[-1]

    real = simulate._run_closed_loop
    monkeypatch.setattr(simulate, '_run_closed_loop', keep)
    out, png = tmp_path / 'runs.json', tmp_path / 'run.png'
    assert simulate.run(parse([SCENE, '--json', str(out), '--plot', str(png)])) == 0
    report = json.loads(out.read_text())['runs'][0]
    assert list(report) == REPORT_KEYS and report['seed'] == 0
    assert all(t['reached'] for t in report['targets'])
    # The report's nearest-sample errors are the closed loop's own.
    errors = targeting_errors(records[0])
    assert {t['name']: t['error_m'] for t in report['targets']} == pytest.approx(errors)
    assert max(errors.values()) <= 1e-3
    assert report['insertion_length_m'] == records[0].insertion_length
    assert report['min_obstacle_clearance_m'] is None  # the scene has no obstacles
    assert report['replan_latency_s']['p95'] > 0.0
    assert png.read_bytes()[:4] == b'\x89PNG'
    assert 'reach rate 5/5 (100.0 %)' in capsys.readouterr().out


@pytest.mark.timeout(180)
def test_real_runs_in_worker_processes_match_in_process_runs(tmp_path):
    """Both strategies, seed 0, in two spawned workers: the same reports as in process."""
    pooled = simulate.simulate_runs(SCENE, simulate.STRATEGIES, [0], jobs=2)
    local = simulate.simulate_runs(SCENE, simulate.STRATEGIES, [0], jobs=1)
    for strategy in simulate.STRATEGIES:
        a, b = pooled[strategy][0], local[strategy][0]
        assert not a.error and not b.error
        # Everything but the wall-clock latencies repeats.
        assert dict(a.report, replan_latency_s=None) == dict(b.report, replan_latency_s=None)
    ratio = simulate.cost_ratios(pooled['multi'], pooled['sequential'])
    assert ratio.shape == (1,) and 0.0 < ratio[0] < 1.0
