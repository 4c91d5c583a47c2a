"""Run reports (contracts/topics.md): nearest-sample errors, cut length, clearance, latencies."""

import json
from types import SimpleNamespace

import numpy as np
import pytest

from needle_steering.core import kinematics
from needle_steering.core.datatypes import Event
from needle_steering.core.report import (
    compute_report, cut_length, format_report, latency_summary, min_obstacle_clearance,
    nearest_indices, report_from_record)
from needle_steering.core.scene import Motion, Obstacle

REPORT_KEYS = ['scene', 'strategy', 'seed', 'targets', 'insertion_length_m',
               'min_obstacle_clearance_m', 'replan_latency_s', 'duration_s']


def series(duration=4.0, rate=25.0):
    """Tip along +z at 5 mm/s, two targets with distinct positions at each sample."""
    stamps = np.arange(0.0, duration + 1e-9, 1.0 / rate)
    tip = np.column_stack([np.zeros_like(stamps), np.zeros_like(stamps), 0.005 * stamps])
    targets = np.stack([tip + [0.001, 0.0, 0.0],
                        tip + [0.0, 0.002, 0.0] + 0.003 * stamps[:, None]], axis=1)
    return stamps, tip, targets


def test_nearest_indices_prefers_the_earlier_sample_on_a_tie():
    stamps = np.array([0.0, 1.0, 2.0, 4.0])
    assert nearest_indices(stamps, [-1.0, 0.4, 0.5, 0.6, 3.0, 3.1, 9.0]).tolist() == [
        0, 0, 0, 1, 2, 3, 3]
    assert nearest_indices(np.array([2.0]), 7.0) == 0


def test_error_comes_from_the_samples_nearest_the_event():
    stamps, tip, targets = series()
    # 1.01 s is nearest the 1.00 s sample (0.04 s apart); the target moves, the tip moves.
    events = [{'event': 'target_reached', 'target': 'B', 'stamp': 1.01},
              {'event': 'target_reached', 'target': 'A', 'stamp': 2.03},
              {'event': 'target_reached', 'target': 'A', 'stamp': 3.0},  # a repeat: ignored
              {'event': 'procedure_done', 'stamp': 4.0}]
    report = compute_report('s', 'multi', 3, stamps, tip, stamps, targets, ['A', 'B'], events,
                            0.002, [0.01, 0.02], 4.0, insertion_length_m=0.02)
    assert list(report) == REPORT_KEYS
    a, b = report['targets']
    assert a == {'name': 'A', 'reached': True, 'error_m': pytest.approx(0.001),
                 'reach_time_s': 2.03}
    k = 25  # the 1.00 s sample
    expected = np.linalg.norm(tip[k] - targets[k, 1])
    assert b['error_m'] == pytest.approx(expected, abs=1e-12)
    # Not the sample after it.
    assert abs(np.linalg.norm(tip[k + 1] - targets[k + 1, 1]) - expected) > 1e-5
    assert report['insertion_length_m'] == 0.02
    assert report['min_obstacle_clearance_m'] == 0.002


def test_tip_and_targets_are_sampled_separately_and_sorted():
    stamps, tip, targets = series()
    # Targets at 1 Hz only, and the tip samples shuffled (bag receive order).
    coarse = np.arange(0, len(stamps), 25)
    order = np.random.default_rng(3).permutation(len(stamps))
    events = [{'event': 'target_reached', 'target': 'B', 'stamp': 1.45}]
    report = compute_report('s', None, None, stamps[order], tip[order], stamps[coarse],
                            targets[coarse], ['A', 'B'], events, None, None, 4.0,
                            insertion_length_m=0.0)
    tip_k = int(np.argmin(abs(stamps - 1.45)))  # 1.44 s
    expected = np.linalg.norm(tip[tip_k] - targets[25, 1])  # target sample at 1 s
    assert report['targets'][1]['error_m'] == pytest.approx(expected, abs=1e-12)


def test_unreached_and_unknown_targets():
    stamps, tip, targets = series()
    events = [{'event': 'target_unreachable', 'target': 'A', 'stamp': 1.0},
              {'event': 'target_reached', 'target': 'Z', 'stamp': 1.0}]
    report = compute_report('s', 'sequential', 0, stamps, tip, stamps, targets, ['A', 'B'],
                            events, None, [], 4.0, insertion_length_m=0.0)
    assert report['targets'] == [
        {'name': 'A', 'reached': False, 'error_m': None, 'reach_time_s': None},
        {'name': 'B', 'reached': False, 'error_m': None, 'reach_time_s': None}]
    assert report['min_obstacle_clearance_m'] is None
    assert report['replan_latency_s'] == {'p50': None, 'p95': None, 'max': None}
    json.dumps(report, allow_nan=False)


def test_latency_percentiles():
    rng = np.random.default_rng(0)
    values = rng.exponential(0.02, 101)
    summary = latency_summary(values)
    assert summary['p50'] == pytest.approx(np.median(values))
    assert summary['p95'] == pytest.approx(np.percentile(values, 95))
    assert summary['max'] == values.max()
    assert latency_summary([0.1, np.nan]) == {'p50': 0.1, 'p95': 0.1, 'max': 0.1}
    assert latency_summary(None)['p95'] is None


def test_clearance_to_a_moving_sphere_and_a_box():
    stamps = np.linspace(0.0, 10.0, 101)
    tip = np.column_stack([np.zeros(101), np.zeros(101), 0.001 * stamps])
    # The sphere comes towards the needle's axis at 1 mm/s: at t the gap is 6 - t - 2 mm.
    sphere = Obstacle('S', 'sphere', center=[0.006, 0.0, 0.005], radius=0.002,
                      motion=Motion('linear', velocity=[-0.001, 0.0, 0.0]))
    box = Obstacle('B', 'box', box_min=[-0.01, 0.004, 0.0], box_max=[0.01, 0.006, 0.01])
    assert min_obstacle_clearance([box], stamps, tip) == pytest.approx(0.004)
    # At t = 10 s the centre is 4 mm past the axis at z = 5 mm, the tip at z = 10 mm.
    d = np.hypot(0.006 - 0.001 * stamps, 0.001 * stamps - 0.005) - 0.002
    assert min_obstacle_clearance([sphere, box], stamps, tip) == pytest.approx(d.min())
    assert d.min() < 0.0  # it went through the needle
    assert min_obstacle_clearance([], stamps, tip) is None


def test_cut_length_counts_forward_motion_only():
    z = np.array([0.0, 0.0, 1.0])
    down = np.linspace(0.0, 0.010, 51)[:, None] * z                 # insert 10 mm
    back = np.linspace(0.010, 0.005, 38)[1:, None] * z              # retract 5 mm, other steps
    turn = np.array([0.0, 1.0, 1.0]) / np.sqrt(2.0)
    branch = 0.005 * z + np.linspace(0.0, 0.007, 36)[1:, None] * turn  # a 7 mm branch
    home = np.vstack([branch[::-1][1:], down[:26][::-1]])           # full retraction
    again = down[1:]                                                # re-insertion: cuts again
    path = np.vstack([down, back, branch, home, again])
    length, states = cut_length(path)
    assert length == pytest.approx(0.010 + 0.007 + 0.010, abs=1e-9)
    np.testing.assert_allclose(states, [0.005 * z], atol=1e-12)
    assert cut_length(path[:1]) == (0.0, pytest.approx(np.zeros((0, 3))))


def test_cut_length_on_arcs_retraced_at_other_samples():
    start = np.eye(4)
    trunk = kinematics.arc_points(start, np.array(0.04), np.array(20.0), np.array(0.0), 201)
    pose = kinematics.arc_transform(0.025, 20.0, 0.0)
    # Retract 15 mm along the arc sampled at 0.13 mm, then a 20 mm branch bent the other way.
    s = np.linspace(0.04, 0.025, 116)
    back = np.array([kinematics.arc_transform(v, 20.0, 0.0)[:3, 3] for v in s])[1:]
    branch = kinematics.arc_points(pose, np.array(0.02), np.array(20.0), np.array(np.pi), 101)
    length, states = cut_length(np.vstack([trunk, back, branch[1:]]))
    chord_loss = 0.06 - length  # chords are shorter than arcs
    assert 0.0 <= chord_loss < 1e-6
    np.testing.assert_allclose(states, [pose[:3, 3]], atol=1e-9)


def test_report_from_record_and_summary():
    stamps, tip, targets = series(2.0)
    poses = np.broadcast_to(np.eye(4), (len(stamps), 4, 4)).copy()
    poses[:, :3, 3] = tip
    record = SimpleNamespace(
        scene='demo', strategy='multi', seed=7, delta=1.0, stamps=stamps, true_tip=poses,
        measured_tip=poses, true_targets=targets, target_names=['A', 'B'],
        events=[Event('procedure_started', 0.0, extra={'strategy': 'multi', 'seed': 7}),
                Event('target_reached', 1.2, 'A'), Event('procedure_done', 2.0)],
        commands=[], applied=[], kappa_estimate=np.zeros((0, 2)), kappa_true=np.zeros((0, 2)),
        replan_latency_s=np.array([0.01, 0.03]), min_obstacle_clearance=0.0042,
        insertion_length=0.01, duration_s=2.0, path_points=tip,
        retraction_states=np.zeros((0, 3)))
    report = report_from_record(record)
    assert list(report) == REPORT_KEYS
    assert report['seed'] == 7 and report['strategy'] == 'multi'
    assert report['targets'][0]['error_m'] == pytest.approx(0.001)
    assert not report['targets'][1]['reached']
    assert report['replan_latency_s']['max'] == 0.03
    text = format_report(report)
    assert 'targets reached 1/2' in text
    assert 'A  reached at    1.20 s, error 1.000 mm' in text
    assert 'B  not reached' in text
    assert 'insertion length 1.00 cm' in text
    assert 'min obstacle clearance 4.20 mm' in text
    assert 'p95 29.0 ms' in text
    json.dumps(report, allow_nan=False)
