"""
`needle-steering study` (contracts/study.md): real closed-loop runs on Dask clusters.

The study of these tests is 2 short scenes x 2 strategies x 4 seeds = 16 runs (two strategies
stand in for two worlds until the world model lands: only 'ideal' runs in this build). It is
run once on a local cluster of 2 worker processes, then again on a `dask scheduler` with two
`dask worker` processes on 127.0.0.1, and the rows must be equal, wall time aside.
"""

import csv
import io
import os
from pathlib import Path
import shutil
import subprocess
import sys
import time

import pytest

pytest.importorskip('distributed')

from needle_steering import cli, study, study_run  # noqa: E402
from needle_steering.study_run import COLUMNS, RunTask  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
SCENES = (ROOT / 'config' / 'scenes' / 'short-3d-2.yaml',
          ROOT / 'test' / 'scenes_study' / 'short-3d-1.yaml')
STUDY = """\
name: two-short
scenes: [scenes/short-3d-2.yaml, scenes/short-3d-1.yaml]
worlds: [ideal]
strategies: [multi, sequential]
seeds: {start: 3, count: 4}
"""
KEYS = {(scene, 'ideal', strategy, seed) for scene in ('short-3d-2', 'short-3d-1')
        for strategy in ('multi', 'sequential') for seed in range(3, 7)}


def write_study(directory: Path, text: str = STUDY) -> Path:
    """Write the study file and a copy of its scenes (paths relative to the study file)."""
    (directory / 'scenes').mkdir(parents=True, exist_ok=True)
    for scene in SCENES:
        shutil.copy(scene, directory / 'scenes' / scene.name)
    path = directory / 'study.yaml'
    path.write_text(text)
    return path


def read_rows(out: Path) -> dict:
    with open(out / 'results.csv', newline='') as stream:
        reader = csv.DictReader(stream)
        assert tuple(reader.fieldnames) == COLUMNS
        rows = list(reader)
    by_key = {(r['scene'], r['world'], r['strategy'], int(r['seed'])): r for r in rows}
    assert len(by_key) == len(rows), 'a run has two rows'
    return by_key


def without_wall(rows: dict) -> dict:
    return {k: {c: v for c, v in r.items() if c != 'wall_s'} for k, r in rows.items()}


@pytest.fixture(scope='module')
def local_study(tmp_path_factory):
    """Run the 16-run study on a local cluster of 2 workers; return (dir, study file, s)."""
    base = tmp_path_factory.mktemp('study')
    path = write_study(base)
    t0 = time.perf_counter()
    assert cli.main(['study', str(path), '--out', str(base / 'out'), '--workers', '2']) == 0
    return base, path, time.perf_counter() - t0


@pytest.mark.timeout(240)
def test_a_study_gives_one_row_per_run(local_study):
    base, _, _ = local_study
    out = base / 'out'
    rows = read_rows(out)
    assert set(rows) == KEYS
    for row in rows.values():
        assert row['error'] == ''
        assert int(row['targets']) == (2 if row['scene'] == 'short-3d-2' else 1)
        assert int(row['reached']) == int(row['targets'])
        assert 0.0 < float(row['error_mean_m']) <= float(row['error_max_m']) < 1e-3
        assert 0.02 < float(row['insertion_length_m']) < 0.1
        assert float(row['min_clearance_m']) > 0.0
        assert float(row['duration_s']) > 0.0 and int(row['retries']) >= 0
    summary = (out / 'summary.md').read_text()
    for scene in ('short-3d-2', 'short-3d-1'):
        for strategy in ('multi', 'sequential'):
            assert f'| {scene} | ideal | {strategy} | 4 | 100.0 % ' in summary
    for name in ('targeting-error.png', 'reach-rate.png'):
        assert (out / name).read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'


@pytest.mark.timeout(240)
def test_a_row_is_the_run_simulate_makes(local_study):
    from needle_steering.simulate import simulate_one
    base, _, _ = local_study
    row = read_rows(base / 'out')[('short-3d-1', 'ideal', 'sequential', 5)]
    report = simulate_one((str(SCENES[1]), 'sequential', 5, 1.0, False)).report
    assert float(row['insertion_length_m']) == report['insertion_length_m']
    assert float(row['error_max_m']) == max(t['error_m'] for t in report['targets'])
    assert float(row['duration_s']) == report['duration_s']


@pytest.mark.timeout(240)
def test_a_rerun_runs_nothing_new(local_study, monkeypatch, capsys):
    base, path, first_s = local_study
    out = base / 'out'
    before = (out / 'results.csv').read_bytes()

    def no_cluster(*args):
        raise AssertionError('a complete study started a cluster')

    monkeypatch.setattr(study, '_client', no_cluster)
    capsys.readouterr()
    t0 = time.perf_counter()
    assert cli.main(['study', str(path), '--out', str(out)]) == 0
    again_s = time.perf_counter() - t0
    assert (out / 'results.csv').read_bytes() == before
    assert '0 run(s) made' in capsys.readouterr().out
    print(f'first run {first_s:.1f} s, rerun {again_s:.2f} s')


def in_process_client(*args):
    """Return a Dask cluster of one worker thread in this process (monkeypatches apply)."""
    from distributed import Client, LocalCluster
    cluster = LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                           dashboard_address=None)
    return Client(cluster), cluster


def fake_run(scene, strategy, seed, delta):
    """Return a fast stand-in for a run: the real run of the scene's seed 0, made once."""
    if scene.name not in FAKE:
        FAKE[scene.name] = REAL_RUN(scene, 'multi', 0, delta)
    return FAKE[scene.name]


FAKE = {}
REAL_RUN = study_run._run_closed_loop


@pytest.mark.timeout(120)
def test_an_interrupted_study_resumes_with_the_missing_rows(local_study, tmp_path, monkeypatch):
    base, path, _ = local_study
    out = tmp_path / 'out'
    shutil.copytree(base / 'out', out)
    lines = (out / 'results.csv').read_text().splitlines(keepends=True)
    kept = lines[:1] + lines[1:9]
    # Killed while writing: the last line is cut short.
    (out / 'results.csv').write_text(''.join(kept) + lines[9][:25])
    missing = set(read_rows(base / 'out')) - set(
        read_rows_text(''.join(kept)))
    made = []

    def record(scene, strategy, seed, delta):
        made.append((scene.name, strategy, seed))
        return fake_run(scene, strategy, seed, delta)

    monkeypatch.setattr(study, '_client', in_process_client)
    monkeypatch.setattr(study_run, '_run_closed_loop', record)
    assert cli.main(['study', str(path), '--out', str(out)]) == 0
    assert sorted(made) == sorted((s, st, seed) for s, _, st, seed in missing)
    rows = read_rows(out)
    assert set(rows) == KEYS
    assert (out / 'results.csv').read_text().startswith(''.join(kept))


def read_rows_text(text: str) -> dict:
    reader = csv.DictReader(io.StringIO(text))
    return {(r['scene'], r['world'], r['strategy'], int(r['seed'])): r for r in reader}


@pytest.mark.timeout(120)
def test_a_failed_run_is_a_row_with_its_error(tmp_path, monkeypatch, capsys):
    path = write_study(tmp_path, STUDY.replace('count: 4', 'count: 2'))

    def broken(scene, strategy, seed, delta):
        if seed == 4 and strategy == 'sequential':
            raise RuntimeError('tip left the\nworkspace')
        return fake_run(scene, strategy, seed, delta)

    monkeypatch.setattr(study, '_client', in_process_client)
    monkeypatch.setattr(study_run, '_run_closed_loop', broken)
    out = tmp_path / 'out'
    assert cli.main(['study', str(path), '--out', str(out)]) == 1
    rows = read_rows(out)
    assert len(rows) == 8
    failed = {k: r for k, r in rows.items() if r['error']}
    assert set(failed) == {('short-3d-2', 'ideal', 'sequential', 4),
                           ('short-3d-1', 'ideal', 'sequential', 4)}
    for row in failed.values():
        assert row['error'] == 'RuntimeError: tip left the workspace'
        assert row['reached'] == '' and row['targets'] in ('1', '2')
    assert '2 of 8 run(s) failed' in capsys.readouterr().err
    summary = (out / 'summary.md').read_text()
    assert '## Failed runs (2)' in summary
    assert '| short-3d-1 | ideal | sequential | 2 | 100.0 % (1/1) |' in summary


@pytest.mark.parametrize('text, message', [
    (STUDY + 'seed: 3\n', "seed: unknown key (allowed: name, scenes, worlds, strategies, "
                          "seeds, delta)"),
    (STUDY.replace('count: 4', 'count: 0'), 'seeds.count: must be at least 1, got 0'),
    (STUDY.replace('{start: 3, count: 4}', '{start: 3, n: 4}'), 'seeds.n: unknown key'),
    (STUDY.replace('[multi, sequential]', '[multi, greedy]'),
     "strategies[1]: unknown strategy 'greedy' (allowed: multi, sequential)"),
    (STUDY.replace('[ideal]', '[ideal, moon]'), "worlds[1]: unknown world 'moon'"),
    (STUDY.replace('[ideal]', '[ideal, ideal]'), "worlds[1]: 'ideal' is also worlds[0]"),
    (STUDY.replace('name: two-short\n', ''). replace('scenes: ', 'scene: '),
     'scene: unknown key'),
    (STUDY + 'delta: -1\n', 'delta: must be a positive number of seconds, got -1'),
    (STUDY + 'name: again\n', 'name: duplicate key (first at line 1, again at line 6)'),
    ('[1, 2]\n', 'expected a mapping at the top level, got a list of 2'),
])
def test_a_bad_study_file_exits_two_naming_the_key(tmp_path, capsys, text, message):
    path = write_study(tmp_path, text)
    out = tmp_path / 'out'
    assert cli.main(['study', str(path), '--out', str(out)]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count('\n') == 1 and 'Traceback' not in err
    assert not out.exists()


def test_a_scene_that_does_not_load_is_refused(tmp_path, capsys):
    path = write_study(tmp_path, STUDY.replace('scenes/short-3d-1.yaml', 'scenes/bad.yaml'))
    text = SCENES[1].read_text().replace('kappa0: 20.0', 'kappa0: -20.0')
    (tmp_path / 'scenes' / 'bad.yaml').write_text(text)
    out = tmp_path / 'out'
    assert cli.main(['study', str(path), '--out', str(out)]) == 2
    err = capsys.readouterr().err
    assert ('scenes[1] (scenes/bad.yaml) does not load, the study does not start: '
            'needle.kappa0: must be positive') in err
    assert not out.exists()
    path.write_text(STUDY.replace('scenes/short-3d-1.yaml', 'scenes/nope.yaml'))
    assert cli.main(['study', str(path), '--out', str(out)]) == 2
    assert 'scenes[1] (scenes/nope.yaml)' in capsys.readouterr().err
    assert not out.exists()


def test_a_world_this_build_cannot_run_is_refused(tmp_path, capsys):
    import inspect
    from needle_steering.core.scene_yaml import parse_scene
    if 'world' in inspect.signature(parse_scene).parameters:
        pytest.skip('the world model is here: clinical runs')
    path = write_study(tmp_path, STUDY.replace('[ideal]', '[ideal, clinical]'))
    assert cli.main(['study', str(path), '--out', str(tmp_path / 'out')]) == 2
    assert "preset 'clinical' needs the world model" in capsys.readouterr().err


def test_another_studys_directory_is_refused(local_study, tmp_path, capsys):
    base, _, _ = local_study
    out = tmp_path / 'out'
    shutil.copytree(base / 'out', out)
    path = write_study(tmp_path, STUDY + 'delta: 0.5\n')
    before = sorted(p.name for p in out.iterdir())
    assert cli.main(['study', str(path), '--out', str(out)]) == 2
    assert 'its rows were run with delta 1 s, this study has 0.5 s' in capsys.readouterr().err
    path = write_study(tmp_path)
    scene = tmp_path / 'scenes' / 'short-3d-1.yaml'
    scene.write_text(scene.read_text().replace('0.025]', '0.026]'))
    assert cli.main(['study', str(path), '--out', str(out)]) == 2
    assert "rows of scene 'short-3d-1' were run from another version" in capsys.readouterr().err
    (out / 'results.csv').write_text('a,b\n1,2\n')
    assert cli.main(['study', str(path), '--out', str(out)]) == 2
    assert 'not the results.csv of a study' in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == before


def test_a_task_needs_no_file(tmp_path):
    """A worker gets the scene as text: the file it came from need not exist there."""
    task = RunTask('short-3d-1', str(tmp_path / 'gone.yaml'), SCENES[1].read_text(), 'ideal',
                   'multi', 0, 1.0, 1)
    row = study_run.run_task(task)
    assert row['error'] == '' and row['reached'] == 1
    broken = study_run.run_task(RunTask('x', 'x.yaml', 'name: [', 'ideal', 'multi', 0, 1.0, 1))
    assert broken['error'].startswith('SceneError: x.yaml: YAML error at line 1')


def test_the_progress_bar():
    stream = io.StringIO()
    bar = study.Progress(4, stream)
    for failed in (False, True, False, False):
        bar.update(failed)
    lines = stream.getvalue().splitlines()
    assert len(lines) == 4
    assert lines[0].startswith('[######..................] 1/4 runs, 0 failed, 0:00:00 elapsed')
    assert lines[-1].startswith('[########################] 4/4 runs, 1 failed')
    assert lines[-1].endswith('ETA 0:00:00')


def _start(argv: list[str], cwd: Path, log: Path) -> subprocess.Popen:
    with open(log, 'w') as stream:
        return subprocess.Popen(argv, cwd=cwd, stdout=stream, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_dask_scheduler_and_two_workers_give_the_same_rows(local_study, tmp_path):
    from distributed import Client
    base, path, _ = local_study
    dask = str(Path(sys.executable).with_name('dask'))
    file = tmp_path / 'scheduler.json'
    procs = [_start([dask, 'scheduler', '--host', '127.0.0.1', '--port', '0',
                     '--no-dashboard', '--scheduler-file', str(file)], tmp_path,
                    tmp_path / 'scheduler.log')]
    try:
        deadline = time.monotonic() + 120
        while not file.exists() and time.monotonic() < deadline:
            assert procs[0].poll() is None, (tmp_path / 'scheduler.log').read_text()
            time.sleep(0.2)
        for k in range(2):
            # Workers start elsewhere: they read no file of the study.
            home = tmp_path / f'worker-{k}'
            home.mkdir()
            procs.append(_start([dask, 'worker', '--scheduler-file', str(file), '--host',
                                 '127.0.0.1', '--nthreads', '1', '--no-dashboard',
                                 '--local-directory', str(home)], home, home / 'log'))
        with Client(scheduler_file=str(file), timeout='60s') as client:
            client.wait_for_workers(2, timeout=120)
            address = client.scheduler.address
        assert address.startswith('tcp://127.0.0.1:')
        out = tmp_path / 'out'
        assert cli.main(['study', str(path), '--out', str(out), '--scheduler', address]) == 0
        assert without_wall(read_rows(out)) == without_wall(read_rows(base / 'out'))
    finally:
        for proc in reversed(procs):
            proc.terminate()
        for proc in reversed(procs):
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def test_workers_and_scheduler_exclude_each_other(tmp_path, capsys):
    path = write_study(tmp_path)
    assert cli.main(['study', str(path), '--out', str(tmp_path / 'o'), '--workers', '2',
                     '--scheduler', 'tcp://127.0.0.1:1']) == 2
    with pytest.raises(SystemExit, match='2'):
        cli.main(['study', str(path), '--out', str(tmp_path / 'o'), '--workers', '0'])
    err = capsys.readouterr().err
    assert '--workers sets the local cluster' in err and 'must be at least 1, got 0' in err
    assert not (tmp_path / 'o').exists()
    assert os.path.exists(path)


def test_the_realism_ladder_study_file():
    import yaml
    path = ROOT / 'config' / 'studies' / 'realism-ladder.yaml'
    spec = study.parse_study(yaml.safe_load(path.read_text()), str(path))
    assert spec['worlds'] == ('ideal', 'clinical', 'hard')
    assert spec['strategies'] == ('multi', 'sequential') and len(spec['seeds']) == 50
    for scene in spec['scenes']:
        assert (path.parent / scene).is_file()
    assert len(study.load_study(str(path)).tasks()) == 600


def test_a_scheduler_out_of_reach_exits_one_leaving_nothing(tmp_path, monkeypatch, capsys):
    import socket
    with socket.socket() as sock:  # a port of 127.0.0.1 that nothing listens on
        sock.bind(('127.0.0.1', 0))
        port = sock.getsockname()[1]
    monkeypatch.setattr(study, 'CONNECT_TIMEOUT', '1s')
    path = write_study(tmp_path)
    out = tmp_path / 'out'
    assert cli.main(['study', str(path), '--out', str(out), '--scheduler',
                     f'tcp://127.0.0.1:{port}']) == 1
    assert f'cannot reach the Dask scheduler tcp://127.0.0.1:{port}' in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.timeout(300)
def test_worlds_are_a_dimension_of_the_study(tmp_path):
    """Two worlds x two seeds of one scene: four rows, the clinical ones the clinical runs."""
    from needle_steering.simulate import simulate_one
    text = STUDY.replace('scenes: [scenes/short-3d-2.yaml, scenes/short-3d-1.yaml]',
                         'scenes: [scenes/short-3d-1.yaml]')
    text = text.replace('[ideal]', '[ideal, clinical]').replace('[multi, sequential]',
                                                                '[multi]')
    text = text.replace('count: 4', 'count: 2')
    path = write_study(tmp_path, text)
    assert cli.main(['study', str(path), '--out', str(tmp_path / 'out'), '--workers', '2']) == 0
    rows = read_rows(tmp_path / 'out')
    assert set(rows) == {('short-3d-1', world, 'multi', seed)
                         for world in ('ideal', 'clinical') for seed in (3, 4)}
    for seed in (3, 4):
        report = simulate_one((str(SCENES[1]), 'multi', seed, 1.0, False, 'clinical')).report
        row = rows[('short-3d-1', 'clinical', 'multi', seed)]
        assert row['error'] == ''
        assert float(row['insertion_length_m']) == report['insertion_length_m']
        assert int(row['retries']) == report['retries']
        assert row != rows[('short-3d-1', 'ideal', 'multi', seed)]
