"""
`replay --record`, then `compare`: a fresh curvature estimator held to the sample bag.

The estimator (a real node process, use_sim_time) gets the sample bag's tracked tip poses,
joint states and tracker status; what it publishes is recorded by the replay itself and
compared with the estimates recorded in the bag: the same parameters agree, another window
does not, and `compare` says where. The fixtures are the plugin's (needle_steering.testing).
"""

from pathlib import Path

import pytest

from needle_steering.bagio import read_bag
from needle_steering.cli import main

ROOT = Path(__file__).resolve().parents[1]
BAG = ROOT / 'bags' / 'short-3d-2'
SCENE = ROOT / 'config' / 'scenes' / 'short-3d-2.yaml'
ESTIMATOR = 'needle_steering.ros.curvature_estimator_node'
KAPPA = '/needle/kappa_max'
# What the estimator subscribes to (ros/graph.py): tracked poses, the device's encoders and the
# tracker's progress.
REPLAYED = ['/needle/tip_pose', '/needle/joint_states', '/needle/tracker_status']
SPEED = 2.0  # the estimator gets every best-effort tip pose, also on a loaded machine

pytestmark = [pytest.mark.ros, pytest.mark.timeout(300)]


def _stamp_ns(message) -> int:
    return message.header.stamp.sec * 10**9 + message.header.stamp.nanosec


def test_recorded_estimates_agree_with_the_sample_bag(ros_node_process, bag_replay, tmp_path,
                                                      capsys):
    ros_node_process(ESTIMATOR, {'scene_file': SCENE})
    out = tmp_path / 'estimates'
    result = bag_replay(BAG, REPLAYED, speed=SPEED, wait_for=['curvature_estimator'],
                        record=out)
    assert 'recorded' in result.stderr
    recorded = read_bag(out)
    # What the graph said, not what was replayed: none of the replayed topics, no /clock.
    assert KAPPA in recorded.types and '/diagnostics' in recorded.types
    assert not set(recorded.types) & {*REPLAYED, '/clock', '/rosout', '/parameter_events'}
    # Log time is the replayed clock, and each estimate is logged at or after its boundary.
    span = read_bag(BAG, REPLAYED)
    first, last = span.messages[0].log_time_ns, span.messages[-1].log_time_ns
    kappas = recorded.topic(KAPPA)
    assert all(first <= m.log_time_ns <= last for m in recorded.messages)
    assert all(m.log_time_ns >= _stamp_ns(m.message) for m in kappas)
    assert main(['compare', str(BAG), str(out), '--topics', KAPPA]) == 0
    assert f'{KAPPA}: {len(read_bag(BAG, [KAPPA]).topic(KAPPA))} matched, 0 missing' in (
        capsys.readouterr().out)


def test_another_window_differs_and_compare_names_where(ros_node_process, bag_replay,
                                                        tmp_path, capsys):
    node = ros_node_process(ESTIMATOR, {'scene_file': SCENE, 'window_intervals': 3},
                            node_name='curvature_estimator')  # waits until it is in the graph
    assert node.alive
    out = tmp_path / 'estimates'
    result = bag_replay(BAG, REPLAYED, speed=SPEED, wait_for=['curvature_estimator'],
                        record=out, record_topics=[KAPPA])
    assert result.returncode == 0 and result.record == out
    assert set(read_bag(out).types) == {KAPPA}
    capsys.readouterr()
    assert main(['compare', str(BAG), str(out), '--topics', KAPPA]) == 1
    text = capsys.readouterr().out
    # The first stamp at which the two series differ, read from the bags independently.
    want = {_stamp_ns(m.message): m.message.vector for m in read_bag(BAG, [KAPPA]).topic(KAPPA)}
    got = {_stamp_ns(m.message): m.message.vector for m in read_bag(out).topic(KAPPA)}
    assert set(got) == set(want)  # the same boundaries, other estimates
    differing = sorted(t for t in want
                       if abs(want[t].x - got[t].x) > 1e-9 + 1e-9 * abs(want[t].x)
                       or abs(want[t].y - got[t].y) > 1e-9 + 1e-9 * abs(want[t].y)
                       or want[t].z != got[t].z)
    assert differing
    sec, nsec = divmod(differing[0], 10**9)
    assert f'{KAPPA}: ' in text and 'DIFFER' in text
    assert f'first difference at stamp {sec}.{nsec:09d} s, vector.' in text
    assert f'{len(differing)} differing' in text


def test_record_options_bad_input(tmp_path, capsys):
    (tmp_path / 'full').mkdir()
    (tmp_path / 'full' / 'x').write_text('x')
    assert main(['replay', str(BAG), '--record-topics', KAPPA]) == 2
    assert main(['replay', str(BAG), '--record', str(tmp_path / 'full')]) == 2
    assert main(['replay', str(BAG), '--record', str(tmp_path / 'o'), '--loop']) == 2
    assert main(['replay', str(BAG), '--record', str(BAG)]) == 2
    err = capsys.readouterr().err
    assert err.count('\n') == 4 and 'Traceback' not in err
    assert not (tmp_path / 'o').exists()
