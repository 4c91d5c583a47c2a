"""
The soak (soak.py, `needle-steering bench --suite soak`): consecutive runs, the same report.

CI runs 2 runs of short-3d-2 (BENCHMARKS.md has 20 of biopsy-3d-7-moving); the comparison of
reports is checked on its own.
"""

import copy
from pathlib import Path

import pytest

from needle_steering import soak

REPORT = {'scene': 's', 'strategy': 'multi', 'seed': 0,
          'targets': [{'name': 'T1', 'reached': True, 'error_m': 1.5e-4, 'reach_time_s': 17.0}],
          'insertion_length_m': 0.04, 'min_obstacle_clearance_m': 7.9e-4,
          'replan_latency_s': {'p50': 0.002, 'p95': 0.02, 'max': 0.1}, 'duration_s': 29.0,
          'deadline_misses': 0, 'node_events': []}


def test_reports_compare_on_what_the_run_fixes():
    other = copy.deepcopy(REPORT)
    other['replan_latency_s'] = {'p50': 0.004, 'p95': 0.05, 'max': 0.4}  # wall clock
    other['deadline_misses'] = 1
    assert soak.same_report(REPORT, other)
    other['targets'][0]['error_m'] += 5e-10
    assert soak.same_report(REPORT, other)
    other['targets'][0]['error_m'] += 2e-9
    assert not soak.same_report(REPORT, other)
    other = copy.deepcopy(REPORT)
    other['targets'][0]['reach_time_s'] = 18.0
    assert not soak.same_report(REPORT, other)
    other = copy.deepcopy(REPORT)
    other['node_events'] = [{'event': 'node_died', 'node': 'replanner', 'stamp': 3.0}]
    assert not soak.same_report(REPORT, other)


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(900)
def test_two_consecutive_runs_give_the_same_report():
    # A loaded machine may hold a replanning update longer than the default 5 s a silent node
    # may hold the clock: the valve is not what is tested here.
    result = soak.soak('short-3d-2', runs=2, seed=1, options=('--stall-timeout', '120'))
    for run in result['runs']:
        assert run['exit'] == 0, run['warnings']
        assert run['stalls'] == 0, run['warnings']
        assert run['tracker_messages'] == run['tracker_expected'], run['warnings']
        assert run['same_report'], (run['report'], result['runs'][0]['report'])
    assert result['passed'] == 2
    assert all(t['reached'] for t in result['report']['targets'])
    assert 'Soak: 2 consecutive' in '\n'.join(soak.markdown(result))


def test_a_stalled_run_keeps_its_bag_and_stderr(tmp_path, monkeypatch):
    """A stall is rare (about one run in 60): the run that had one is kept to look into."""
    import subprocess

    bag = tmp_path / 'bag'

    def fake_run(*args, **kwargs):
        (bag / 'logs').mkdir(parents=True)
        (bag / 'logs' / 'startup.json').write_text('{}')
        stderr = ('warning: /needle/tracker_status fell silent 1 time(s) for 5 s; the clock '
                  'went on without it\n')
        return subprocess.CompletedProcess(args[0], 0, '', stderr)

    monkeypatch.setattr(soak.subprocess, 'run', fake_run)
    monkeypatch.setattr(soak.tempfile, 'mkdtemp', lambda prefix: str(tmp_path / prefix))
    run = soak.one_run('biopsy-3d-7-moving', 0, bag)
    assert run['stalls'] == 1 and run['report'] is None
    kept = Path(run['kept'])
    assert (kept / 'logs' / 'startup.json').exists()
    assert 'tracker_status fell silent' in (kept / 'run.stderr').read_text()
    bag2 = tmp_path / 'clean'
    monkeypatch.setattr(soak.subprocess, 'run', lambda *a, **k: subprocess.CompletedProcess(
        a[0], 0, '', ''))
    assert 'kept' not in soak.one_run('biopsy-3d-7-moving', 0, bag2)
