"""Closed-loop runs in one process (core/closed_loop.py): the issue's acceptance, a few seeds."""

from pathlib import Path

import numpy as np
import pytest

from needle_steering.core.closed_loop import run_closed_loop, RunRecord, targeting_errors
from needle_steering.core.procedure_config import ProcedureConfig
from needle_steering.core.scene_yaml import load_scene, parse_scene

SCENES = Path(__file__).resolve().parent.parent / 'config' / 'scenes'


def _load(name: str):
    return load_scene(str(SCENES / f'{name}.yaml'))


def _short_scene():
    """Two breathing targets 3-4 cm deep, one obstacle, banded noisy tissue."""
    return parse_scene({
        'name': 'short-2-moving', 'dimension': 3,
        'workspace': {'min': [-0.02, -0.02, 0.0], 'max': [0.02, 0.02, 0.06]},
        'entry': {'position': [0.0, 0.0, 0.0]},
        'needle': {'kappa0': 20.0},
        'safety_margin': 0.0005,
        'targets': [
            {'name': 'T1', 'position': [0.006, -0.004, 0.042],
             'motion': {'kind': 'sinusoid', 'amplitude': [0.0015, 0.001, 0.0005],
                        'period': 5.0, 'phase': 1.0}},
            {'name': 'T2', 'position': [0.001, 0.004, 0.03],
             'motion': {'kind': 'sinusoid', 'amplitude': [-0.001, 0.0015, 0.001],
                        'period': 5.0, 'phase': 4.0}},
        ],
        'obstacles': [{'name': 'O1',
                       'sphere': {'center': [-0.003, -0.002, 0.02], 'radius': 0.0025}}],
        'tissue': {'kappa_layers': [{'z_min': 0.0, 'z_max': 0.02, 'scale': 1.0},
                                    {'z_min': 0.02, 'z_max': 0.06, 'scale': 0.9}],
                   'kappa_noise': 0.05, 'phi_noise_deg': 3.0},
        'tracking': {'rate_hz': 25, 'position_noise': 0.0002},
    })


def _check_record(record: RunRecord, scene) -> dict[str, float]:
    """Check the record's shapes and bookkeeping; return the targeting errors."""
    n, t = len(scene.targets), record.stamps.size
    assert record.stamps[0] == 0.0 and np.all(np.diff(record.stamps) > 0.0)
    assert record.true_tip.shape == record.measured_tip.shape == (t, 4, 4)
    assert record.true_targets.shape == (t, n, 3)
    assert record.target_names == scene.target_names()
    assert record.kappa_estimate.shape == record.kappa_true.shape
    np.testing.assert_array_equal(record.kappa_estimate[:, 0], record.kappa_true[:, 0])
    assert record.replan_latency_s.shape == (len(record.commands),)
    assert len(record.applied) == len(record.commands) - 1
    inserted = sum(a.length for a in record.applied if a.kind == 'insert')
    assert record.insertion_length == pytest.approx(inserted)
    assert record.path_points.shape[1] == 3 and record.retraction_states.shape[1] == 3
    assert record.events[-1].event == 'procedure_done'
    assert record.duration_s == pytest.approx(record.events[-1].stamp)
    # The true tip never entered an obstacle (sampled at the tracker's rate).
    assert record.min_obstacle_clearance >= 0.0
    # The needle is out at the end (the last tracker sample may precede the last interval's
    # end by a fraction of a sample period).
    moved = [a for a in record.applied if a.kind != 'hold']
    assert moved[-1].kind == 'retract' and moved[-1].depth == 0.0
    assert np.linalg.norm(record.true_tip[-1, :3, 3] - scene.entry_position) <= \
        moved[-1].length / moved[-1].duration / 25.0 + 1e-9
    return targeting_errors(record)


def _run_reaching_all(name: str, seed: int, mean: float, largest: float):
    """Run a scene (multi); check every target reached within these errors [m]."""
    scene = _load(name)
    record = run_closed_loop(scene, 'multi', seed)
    errors = _check_record(record, scene)
    assert sorted(errors) == sorted(scene.target_names())
    values = np.array(list(errors.values()))
    assert values.mean() <= mean and values.max() <= largest
    return scene, record, errors


def _hard_run_reaching_all(seed: int):
    """Run biopsy-3d-7-hard; check every target reached within the hard bar's errors."""
    return _run_reaching_all('biopsy-3d-7-hard', seed, 1e-3, 2e-3)


@pytest.mark.parametrize('seed', [0, 1])
def test_biopsy_reaches_every_moving_target_accurately(seed):
    _, record, _ = _run_reaching_all('biopsy-3d-7-moving', seed, 5e-4, 1e-3)
    # The tissue is banded: the true curvature per interval spans the bands (Fig. 5.4).
    assert record.kappa_true[:, 1].min() < 18.0 < 21.0 < record.kappa_true[:, 1].max()
    # Reinsertions from retraction states: the tree-like path of MT-RRT.
    assert len(record.retraction_states) >= 3
    assert np.isnan(record.path_points).any()


def test_homogeneous_multi_target_cuts_less_than_sequential():
    scene = _load('homogeneous-3d-5-moving')
    multi = run_closed_loop(scene, 'multi', 0)
    sequential = run_closed_loop(scene, 'sequential', 0)
    for record in (multi, sequential):
        errors = _check_record(record, scene)
        assert sorted(errors) == sorted(scene.target_names())
        assert max(errors.values()) <= 1e-3
    # Fig. 5.6: 36 % less over 50 runs in the thesis; this seed's ratio.
    assert multi.insertion_length / sequential.insertion_length <= 0.66
    entries = [e for e in sequential.events if e.event == 'entry_aim']
    assert len(entries) == len(scene.targets)


def test_same_seed_same_run():
    scene = _short_scene()
    first, second = (run_closed_loop(scene, 'multi', 3) for _ in range(2))
    assert [e.to_dict() for e in first.events] == [e.to_dict() for e in second.events]
    assert first.commands == second.commands and first.applied == second.applied
    np.testing.assert_array_equal(first.true_tip, second.true_tip)
    np.testing.assert_array_equal(first.measured_tip, second.measured_tip)
    np.testing.assert_array_equal(first.kappa_estimate, second.kappa_estimate)
    other = run_closed_loop(scene, 'multi', 4)
    assert not np.array_equal(other.measured_tip[:25], first.measured_tip[:25])


def test_short_intervals_keep_accuracy_and_report_latency():
    scene = _short_scene()
    record = run_closed_loop(scene, 'multi', 0, delta=0.1)
    errors = _check_record(record, scene)
    assert sorted(errors) == ['T1', 'T2']
    assert max(errors.values()) <= 1e-3
    assert record.delta == 0.1
    # One latency per interval, all recorded (their size depends on the machine).
    assert record.replan_latency_s.size == len(record.commands) > 300
    assert np.all(record.replan_latency_s > 0.0)
    # Commands are one tenth of a second long and about 0.5 mm.
    inserts = [c.length for c in record.commands if c.kind == 'insert' and c.length > 0.0]
    assert np.median(inserts) == pytest.approx(5e-4, rel=0.3)


def test_targeting_error_is_true_tip_to_true_target_at_the_reach_stamp():
    scene = _short_scene()
    record = run_closed_loop(scene, 'sequential', 1)
    errors = targeting_errors(record)
    for event in record.events:
        if event.event != 'target_reached':
            continue
        k = int(np.argmin(np.abs(record.stamps - event.stamp)))
        j = record.target_names.index(event.target)
        expected = np.linalg.norm(record.true_tip[k, :3, 3] - scene.targets[j].position_at(
            record.stamps[k]))
        assert errors[event.target] == pytest.approx(expected)
        # The procedure's own estimate of it is close to the truth.
        assert abs(event.extra['estimated_error_m'] - errors[event.target]) < 3e-4


def test_2d_closed_loop_reaches_every_target_of_prostate_10():
    """The 2D loop keeps the bevel side between replans (it zig-zagged when it lost it)."""
    scene = _load('prostate-10')
    record = run_closed_loop(scene, 'multi', seed=2)
    errors = _check_record(record, scene)
    assert sorted(errors) == sorted(scene.target_names())
    assert max(errors.values()) <= scene.target_radius
    # The tip stays in the plane of the scene.
    assert np.abs(record.true_tip[:, 0, 3]).max() <= 1e-9


def test_hard_world_waits_for_each_breathing_target_at_its_centre():
    # biopsy-3d-7-hard seed 2: final approaches aimed at the target predicted 2 s ahead
    # reached 4 of 7 in 600 s; parked at the centre, waiting for the passes, all 7.
    scene, record, errors = _hard_run_reaching_all(2)
    reached = [e for e in record.events if e.event == 'target_reached']
    for event in reached:
        # Declared at a pass chosen within a hold: the true tip still from the hold's start.
        still = (record.stamps >= np.floor(event.stamp)) & (record.stamps <= event.stamp)
        tips = record.true_tip[still, :3, 3]
        assert still.sum() >= 1 and np.ptp(tips, axis=0).max() < 1e-9
    assert sum(abs(e.stamp - round(e.stamp)) > 1e-6 for e in reached) >= 5
    assert any(e.event == 'pass_missed' for e in record.events)
    old = run_closed_loop(scene, 'multi', 2, config=ProcedureConfig(intercept_above=0.0))
    assert len(targeting_errors(old)) < len(errors)
    assert all(e.event != 'pass_missed' for e in old.events)


def test_hard_world_retries_a_missed_target_from_its_branch():
    # biopsy-3d-7-hard: seed 9 reached 2 of 7 in 600 s when every miss kept 10 % more
    # curvature back and three misses sent a target to trunks from the entry. Since the
    # waiting at the centre seed 9 misses no target more than three times; seed 5 does.
    _, record, _ = _hard_run_reaching_all(5)
    assert record.retries > 0 and record.duration_s < 600.0
    misses = {}
    for event in record.events:
        if event.event == 'target_missed':
            misses[event.target] = misses.get(event.target, 0) + 1
    # A target missed more than three times was reached all the same.
    assert max(misses.values()) > 3
