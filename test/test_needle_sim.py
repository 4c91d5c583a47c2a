"""Tests of the simulated needle in tissue (core/needle_sim.py)."""

import math

import numpy as np
import pytest

from needle_steering.core.datatypes import IntervalCommand
from needle_steering.core.kinematics import (arc_transform, execute_profile, interval_profile,
                                             make_pose, rot_x, rot_z)
from needle_steering.core.needle_sim import NeedleInTissue
from needle_steering.core.tip_estimation import interval_motion, spin_angle
from needle_steering.core.scene_yaml import parse_scene


def _scene(tissue=None, workspace_max_z=0.1):
    doc = {
        'name': 'sim-test', 'dimension': 3,
        'workspace': {'min': [-0.05, -0.05, 0.0], 'max': [0.05, 0.05, workspace_max_z]},
        'entry': {'position': [0.0, 0.0, 0.0]},
        'needle': {'kappa0': 20.0},
        'targets': [{'name': 'T1', 'position': [0.0, 0.0, 0.5 * workspace_max_z]}],
    }
    if tissue is not None:
        doc['tissue'] = tissue
    return parse_scene(doc)


def _insert(sim, seq, length=0.005, alpha=0.0, phi=0.0, stamp=None, duration=1.0):
    stamp = float(seq - 1) if stamp is None else stamp
    return sim.execute(IntervalCommand(stamp, duration, 'insert', length, phi, alpha, seq))


@pytest.mark.parametrize('alpha', [0.0, 0.3, 0.7, 1.0])
def test_duty_cycled_insertion_bends_at_kappa0_times_one_minus_alpha(alpha):
    sim = NeedleInTissue(_scene(), np.random.default_rng(0))
    applied = _insert(sim, 1, 0.01, alpha, 0.4)
    assert applied.kind == 'insert' and applied.length == pytest.approx(0.01)
    assert applied.alpha == alpha and applied.phi == 0.4
    # The tangent turns by exactly kappa0 (1 - alpha) l: spins are straight, still parts bend.
    np.testing.assert_allclose(sim.tip_pose[:3, :3], rot_z(0.4) @ rot_x(20.0 * (1.0 - alpha)
                                                                        * 0.01), atol=1e-12)
    # The position is the duty-cycled one: near the equivalent arc (4 periods lag it by half a
    # spin, here <= 0.06 mm) and eq. 3.16 integrated with a finite spin rate.
    profile = interval_profile(0.01, alpha, 0.0, 1.0)
    exact = rot_z(0.4) @ interval_motion(profile, 20.0, np.array([1.0]))[0, :3, 3]
    np.testing.assert_allclose(sim.tip_pose[:3, 3], exact, atol=1e-12)
    arc = arc_transform(0.01, 20.0 * (1.0 - alpha), 0.4)
    assert np.linalg.norm(sim.tip_pose[:3, 3] - arc[:3, 3]) < 6e-5
    helix = execute_profile(np.eye(4), interval_profile(0.01, alpha, 0.4, 1.0), 20.0)
    assert np.linalg.norm(sim.tip_pose[:3, 3] - helix[:3, 3]) < 1e-4
    assert sim.insertion_length == pytest.approx(0.01)
    assert sim.depth == pytest.approx(0.01)


def test_true_curvature_follows_the_depth_band_and_is_drawn_once_per_interval():
    tissue = {'kappa_layers': [{'z_min': 0.0, 'z_max': 0.004, 'scale': 1.0},
                               {'z_min': 0.004, 'z_max': 0.1, 'scale': 0.5}]}
    sim = NeedleInTissue(_scene(tissue), np.random.default_rng(0))
    _insert(sim, 1, 0.005)       # starts in the first band: kappa 20, then 10 from z = 4 mm
    _insert(sim, 2, 0.005)       # starts at z ~ 5 mm: kappa 10
    history = sim.true_kappa_history
    np.testing.assert_allclose(history, [[0.0, 20.0], [1.0, 10.0]])
    # The curvature is the band's at each instant: the first arc ends where z = 4 mm.
    s_cross = math.asin(0.004 * 20.0) / 20.0
    first = arc_transform(s_cross, 20.0, 0.0) @ arc_transform(0.005 - s_cross, 10.0, 0.0)
    expected = first @ arc_transform(0.005, 10.0, 0.0)   # alpha = 0: no spinning, exact arcs
    np.testing.assert_allclose(sim.tip_pose, expected, atol=1e-12)


def test_tissue_noise_is_seeded():
    tissue = {'kappa_noise': 0.05, 'phi_noise_deg': 3.0}
    runs = []
    for _ in range(2):
        sim = NeedleInTissue(_scene(tissue), np.random.default_rng(7))
        for k in range(1, 4):
            _insert(sim, k, 0.005, 0.2, 0.1)
        runs.append((sim.true_kappa_history, sim.tip_pose))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    np.testing.assert_array_equal(runs[0][1], runs[1][1])
    assert np.std(runs[0][0][:, 1]) > 0.0


def test_retraction_retraces_the_cut_path_and_keeps_it_under_bevel_rotations():
    sim = NeedleInTissue(_scene(), np.random.default_rng(0))
    stamps = np.linspace(0.0, 3.0, 301)[1:]
    cut = []
    for k in range(1, 4):
        _insert(sim, k, 0.005, 0.2 * k, 0.7 * k)
        cut.append(sim.pose_at(stamps[(stamps > k - 1) & (stamps <= k)]))
    cut = np.concatenate(cut)
    depth = sim.depth
    applied = sim.execute(IntervalCommand(3.0, 1.0, 'retract', 0.012, seq=4))
    assert applied.kind == 'retract' and applied.length == pytest.approx(0.012)
    assert applied.depth == pytest.approx(depth - 0.012)
    assert sim.insertion_length == pytest.approx(0.015)   # retraction cuts nothing
    back = sim.pose_at(np.linspace(3.0, 4.0, 50))
    # Every retraced position lies on the path cut before (sampled every 0.05 mm), with the
    # tangent it had there.
    gaps = np.linalg.norm(back[:, None, :3, 3] - cut[None, :, :3, 3], axis=2)
    nearest = np.argmin(gaps, axis=1)
    assert gaps[np.arange(len(back)), nearest].max() < 2.6e-5
    cos = np.einsum('ni,ni->n', back[:, :3, 2], cut[nearest, :3, 2])
    assert cos.min() > np.cos(np.radians(0.2))
    # After retracting 12 mm of 15 the tip is where it was at 3 mm: 0.6 s into the first
    # interval, spinning aside.
    np.testing.assert_allclose(sim.tip_pose[:3, 3], cut[59, :3, 3], atol=1e-12)


def test_rolling_the_shaft_does_not_move_the_path():
    sim = NeedleInTissue(_scene(), np.random.default_rng(0))
    _insert(sim, 1, 0.01, 0.0, 0.0)
    sim.execute(IntervalCommand(1.0, 1.0, 'retract', 0.005, seq=2))
    before = sim.tip_pose
    _insert(sim, 3, 0.0, 0.0, 1.2, stamp=2.0)     # a bevel rotation with no insertion
    after = sim.tip_pose
    np.testing.assert_allclose(after[:3, 3], before[:3, 3], atol=1e-12)
    np.testing.assert_allclose(after[:3, :3], before[:3, :3] @ rot_z(1.2), atol=1e-12)


def test_reinsertion_after_retraction_cuts_a_new_branch():
    sim = NeedleInTissue(_scene(), np.random.default_rng(0))
    _insert(sim, 1, 0.01, 0.0, 0.0)
    sim.execute(IntervalCommand(1.0, 1.0, 'retract', 0.005, seq=2))
    root = sim.tip_pose
    _insert(sim, 3, 0.005, 0.0, math.pi, stamp=2.0)
    expected = root @ arc_transform(0.005, 20.0, math.pi)
    np.testing.assert_allclose(sim.tip_pose[:3, 3], expected[:3, 3], atol=1e-5)
    assert sim.insertion_length == pytest.approx(0.015)
    points = sim.path_points()
    gap = np.flatnonzero(np.isnan(points).any(axis=1))
    assert gap.size == 1                                     # two polylines
    np.testing.assert_allclose(points[gap[0] - 1], arc_transform(0.01, 20.0, 0.0)[:3, 3],
                               atol=1e-12)
    np.testing.assert_allclose(points[gap[0] + 1], root[:3, 3], atol=1e-12)
    np.testing.assert_allclose(points[-1], sim.tip_pose[:3, 3], atol=1e-12)


def test_insertion_stops_at_the_workspace_boundary():
    sim = NeedleInTissue(_scene(workspace_max_z=0.012), np.random.default_rng(0))
    applied = _insert(sim, 1, 0.01, 1.0)       # straight: reaches z = 10 mm
    assert applied.length == pytest.approx(0.01)
    applied = _insert(sim, 2, 0.01, 1.0)
    assert applied.length == pytest.approx(0.002, abs=1e-9)
    assert sim.tip_pose[2, 3] == pytest.approx(0.012, abs=1e-9)
    assert sim.depth == pytest.approx(0.012)
    # The motion stops when the boundary is hit, part-way into the interval.
    assert sim.pose_at(1.5)[2, 3] == pytest.approx(0.012, abs=1e-9)
    assert sim.pose_at(1.1)[2, 3] == pytest.approx(0.011, abs=1e-9)


def test_maximum_depth_and_speed():
    sim = NeedleInTissue(_scene(), np.random.default_rng(0), max_depth=0.007, max_speed=0.004)
    assert _insert(sim, 1, 0.01, 1.0).length == pytest.approx(0.004)     # speed
    assert _insert(sim, 2, 0.01, 1.0).length == pytest.approx(0.003)     # depth
    assert _insert(sim, 3, 0.01, 1.0).length == 0.0
    assert sim.depth == pytest.approx(0.007)
    applied = sim.execute(IntervalCommand(3.0, 1.0, 'retract', 0.01, seq=4))
    assert applied.length == pytest.approx(0.004)
    applied = sim.execute(IntervalCommand(4.0, 1.0, 'retract', 0.01, seq=5))
    assert applied.length == pytest.approx(0.003) and sim.depth == 0.0


def test_commands_with_an_old_seq_are_refused():
    sim = NeedleInTissue(_scene(), np.random.default_rng(0))
    _insert(sim, 5)
    pose = sim.tip_pose
    for seq in (5, 3):
        applied = _insert(sim, seq, stamp=1.0)
        assert applied.kind == 'hold' and applied.length == 0.0 and applied.seq == seq
        np.testing.assert_array_equal(sim.tip_pose, pose)
    assert _insert(sim, 6, stamp=2.0).kind == 'insert'
    bad = IntervalCommand(3.0, 1.0, 'insert', float('nan'), seq=7)
    assert sim.execute(bad).kind == 'hold'


def test_pose_at_interpolates_within_the_interval():
    sim = NeedleInTissue(_scene(), np.random.default_rng(0))
    _insert(sim, 1, 0.008, 0.0, 0.3, stamp=10.0, duration=2.0)
    half = sim.pose_at(11.0)
    expected = arc_transform(0.004, 20.0, 0.3)
    np.testing.assert_allclose(half, expected, atol=1e-12)
    np.testing.assert_allclose(sim.pose_at(10.0), make_pose(rot_z(0.3), np.zeros(3)),
                               atol=1e-12)
    np.testing.assert_allclose(sim.pose_at(20.0), sim.tip_pose, atol=1e-12)
    assert sim.pose_at(np.array([10.5, 11.0, 11.5])).shape == (3, 4, 4)
    with pytest.raises(ValueError):
        sim.pose_at(9.0)


def test_spinning_turns_the_tip_frame_about_its_tangent():
    phases = [p for p in interval_profile(0.005, 0.5, 0.0, 1.0) if p.duration > 0.0]
    # First period: spin for 0.125 s (one turn), then still.
    np.testing.assert_allclose(spin_angle(phases, np.array([0.0625, 0.2])),
                               [math.pi, 0.0], atol=1e-12)
    sim = NeedleInTissue(_scene(), np.random.default_rng(0))
    _insert(sim, 1, 0.005, 0.5, 0.0)
    mid_spin = sim.pose_at(0.0625)
    assert mid_spin[:3, 2] @ np.array([0.0, 0.0, 1.0]) == pytest.approx(1.0)
    np.testing.assert_allclose(mid_spin[:3, 0], [-1.0, 0.0, 0.0], atol=1e-9)


def test_aim_only_outside_the_tissue():
    sim = NeedleInTissue(_scene(), np.random.default_rng(0))
    rotation = rot_z(0.2) @ np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    assert sim.aim(rotation)
    np.testing.assert_allclose(sim.tip_pose[:3, :3], rotation)
    _insert(sim, 1, 0.005, 1.0)
    np.testing.assert_allclose(sim.tip_pose[:3, 3], 0.005 * rotation[:, 2], atol=1e-12)
    assert not sim.aim(np.eye(3))
    assert not NeedleInTissue(_scene(), np.random.default_rng(0)).aim(2.0 * np.eye(3))


def test_targets_and_obstacles_move_per_the_scene():
    doc = {
        'name': 'moving', 'dimension': 3,
        'workspace': {'min': [-0.05, -0.05, 0.0], 'max': [0.05, 0.05, 0.1]},
        'entry': {'position': [0.0, 0.0, 0.0]}, 'needle': {'kappa0': 20.0},
        'targets': [{'name': 'T1', 'position': [0.0, 0.0, 0.05],
                     'motion': {'kind': 'linear', 'velocity': [0.001, 0.0, 0.0]}}],
        'obstacles': [{'name': 'O1', 'sphere': {'center': [0.0, 0.01, 0.03], 'radius': 0.002},
                       'motion': {'kind': 'linear', 'velocity': [0.0, 0.001, 0.0]}}],
    }
    sim = NeedleInTissue(parse_scene(doc), np.random.default_rng(0))
    np.testing.assert_allclose(sim.targets_at(2.0), [[0.002, 0.0, 0.05]])
    assert sim.obstacles_at(2.0).distance(np.array([0.0, 0.012, 0.03])) == \
        pytest.approx(-0.002)
