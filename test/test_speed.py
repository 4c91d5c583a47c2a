"""The speed section (speed.py, `needle-steering bench --suite speed`): run against simulate."""

import copy

import pytest

from needle_steering import speed

REPORT = {'targets': [{'name': 'T1', 'reached': True, 'error_m': 1.3e-4, 'reach_time_s': 17.0},
                      {'name': 'T2', 'reached': False, 'error_m': None, 'reach_time_s': None}],
          'insertion_length_m': 0.0404, 'duration_s': 29.0}


def test_agreement_is_the_issues_tolerances():
    assert speed.agrees(REPORT, copy.deepcopy(REPORT))
    changed = copy.deepcopy(REPORT)
    changed['targets'][0]['error_m'] += 0.5e-9
    changed['insertion_length_m'] += 0.5e-9  # the commands' ns rounding
    assert speed.agrees(changed, REPORT)
    for path, value in ((('targets', 0, 'error_m'), 1.3e-4 + 2e-9),
                        (('targets', 0, 'reach_time_s'), 18.0),
                        (('targets', 1, 'reached'), True),
                        (('insertion_length_m',), 0.0405), (('duration_s',), 30.0)):
        other = copy.deepcopy(REPORT)
        target = other
        for key in path[:-1]:
            target = target[key]
        target[path[-1]] = value
        assert not speed.agrees(other, REPORT), path


@pytest.mark.ros
@pytest.mark.timeout(600)
def test_one_round_of_short_3d_2_measures_both_and_agrees():
    result = speed.speed('short-3d-2', seed=0, rounds=1)
    (row,) = result['rounds']
    assert row['exits'] == [0, 0] and row['stalls'] == 0
    assert row['same_report']  # the lockstep run is the in-process run
    assert row['simulate_s'] > 0 and row['run_s'] > row['loop_s'] > 0
    assert 0 < row['startup_s'] < row['run_s']
    # From the command's start: the orchestrator's part, and the imports and checks before it.
    assert row['startup_s'] < row['command_startup_s'] < row['run_s']
    assert {'processes_started', 'endpoints_matched', 'run_ended', 'bag_closed'} <= set(
        row['phases'])
    text = '\n'.join(speed.markdown(result))
    assert '| 1 |' in text and 'yes' in text and 'Median ratio' in text
