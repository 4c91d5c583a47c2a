"""The world's truth models: torsion, true curvature, tracker, breathing, tissue push."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from needle_steering.core.anatomy import Anatomy, JitteredSinusoid
from needle_steering.core.datatypes import IntervalCommand
from needle_steering.core.kinematics import make_pose, rot_x, rot_z
from needle_steering.core.needle_sim import NeedleInTissue
from needle_steering.core.scene import Motion
from needle_steering.core.scene_yaml import parse_scene
from needle_steering.core.tracker import axis_rotation, TrackerConfig, UltrasoundTracker


def _scene(world=None, targets=None):
    doc = {
        'name': 'truth-test', 'dimension': 3,
        'workspace': {'min': [-0.05, -0.05, 0.0], 'max': [0.05, 0.05, 0.1]},
        'entry': {'position': [0.0, 0.0, 0.0]},
        'needle': {'kappa0': 20.0},
        'targets': targets or [{'name': 'T1', 'position': [0.0, 0.0, 0.05]}],
        'tracking': {'rate_hz': 25, 'position_noise': 0.0002},
    }
    if world is not None:
        doc['world'] = world
    return parse_scene(doc)


def _insert(sim, seq, length, alpha=0.0, phi=0.0):
    return sim.execute(IntervalCommand(float(seq - 1), 1.0, 'insert', length, phi, alpha, seq))


def _relative_roll(sim, twin):
    """Return the tip roll relative to a torsion-free twin given the same commands [deg]."""
    r = twin.tip_pose[:3, :3].T @ sim.tip_pose[:3, :3]
    np.testing.assert_allclose(r[2], [0.0, 0.0, 1.0], atol=1e-9)   # the same axis
    return math.degrees(math.atan2(r[1, 0], r[0, 0]))


def test_true_curvature_is_the_real_kappa0_times_the_duty_cycle_power():
    sim = NeedleInTissue(_scene({'kappa0_error': -0.1, 'duty_cycle_power': 1.5}),
                         np.random.default_rng(0))
    _insert(sim, 1, 0.01, alpha=0.5)
    # Tangent turn over the interval: kappa0 (1 + e) (1 - alpha)^p l.
    expected = 20.0 * 0.9 * 0.5 ** 1.5 * 0.01
    np.testing.assert_allclose(sim.tip_pose[:3, :3], rot_x(expected), atol=1e-12)
    np.testing.assert_allclose(sim.true_kappa_history[:, 1], [18.0])


def test_backlash_holds_the_tip_roll_within_b_of_the_base():
    sim = NeedleInTissue(_scene({'torsion_backlash_deg_per_cm': 10.0}), np.random.default_rng(0))
    twin = NeedleInTissue(_scene(), np.random.default_rng(0))
    steps = [
        (lambda n, k: _insert(n, k, 0.01), 0.0),   # 1 cm: b = 10 deg
        (lambda n, k: _insert(n, k, 0.0, phi=math.radians(30.0)), -10.0),  # trails by b
        (lambda n, k: _insert(n, k, 0.0, phi=math.radians(-5.0)), -5.0),   # within the play
        (lambda n, k: _insert(n, k, 0.0, phi=math.radians(-20.0)), 10.0),  # through it
        # Retracting to 5 mm halves b: the lag is pulled in to 5 deg.
        (lambda n, k: n.execute(IntervalCommand(k - 1.0, 1.0, 'retract', 0.005, seq=k)), 5.0),
    ]
    for k, (step, expected) in enumerate(steps, start=1):
        step(sim, k)
        step(twin, k)
        assert _relative_roll(sim, twin) == pytest.approx(expected, abs=1e-9)
        assert -math.degrees(sim.tip_lag) == pytest.approx(expected, abs=1e-9)
    # The tip stayed put through the -5 deg rotation: 20 deg from the start in both frames.
    np.testing.assert_allclose(sim.tip_pose[:3, 3], twin.tip_pose[:3, 3], atol=1e-15)


def test_duty_cycle_spinning_leaves_the_tip_b_behind_the_base():
    sim = NeedleInTissue(_scene({'torsion_backlash_deg_per_cm': 4.0}), np.random.default_rng(0))
    twin = NeedleInTissue(_scene(), np.random.default_rng(0))
    for needle in (sim, twin):
        _insert(needle, 1, 0.01)
        _insert(needle, 2, 0.005, alpha=0.5)      # spins at 1.0 .. 1.44 cm: lag -> b
    # The last spin ends 7/8 into the interval, at 1.4375 cm: b = 5.75 deg.
    b = math.radians(4.0 * 1.4375)
    assert sim.tip_lag == pytest.approx(b, abs=1e-12)
    # Mid-spin the tip turns with the base (tracked 6-DOF poses see it).
    poses = sim.pose_at(np.linspace(1.0, 2.0, 101))
    assert np.ptp(np.arctan2(poses[:, 1, 0], poses[:, 0, 0])) > 3.0
    # The still phases bend toward the lagging bevel: the path leaves the twin's plane.
    assert abs(sim.tip_pose[0, 3]) > 1e-6 and abs(twin.tip_pose[0, 3]) < 1e-15


def test_no_backlash_out_of_the_tissue():
    sim = NeedleInTissue(_scene({'torsion_backlash_deg_per_cm': 10.0}), np.random.default_rng(0))
    twin = NeedleInTissue(_scene(), np.random.default_rng(0))
    for needle in (sim, twin):
        _insert(needle, 1, 0.0, phi=1.0)          # depth 0: b = 0, the tip follows exactly
    assert _relative_roll(sim, twin) == pytest.approx(0.0, abs=1e-12)


def test_five_dof_tracker_reports_the_axis_and_no_roll():
    tracker = UltrasoundTracker(TrackerConfig(25.0, 0.0, 0.0, dof=5), np.random.default_rng(0))
    base = make_pose(rot_x(0.3) @ rot_z(0.2), np.array([0.01, 0.0, 0.05]))
    rolled = base @ make_pose(rot_z(1.1), np.zeros(3))
    a, b = tracker.measure_tip(base), tracker.measure_tip(rolled)
    np.testing.assert_allclose(a, b, atol=1e-12)              # the roll is invisible
    np.testing.assert_allclose(a[:3, 2], base[:3, 2], atol=1e-12)
    np.testing.assert_allclose(a[:3, 3], base[:3, 3])
    np.testing.assert_allclose(a[:3, :3], axis_rotation(base[:3, 2]), atol=1e-12)
    np.testing.assert_allclose(a[:3, :3].T @ a[:3, :3], np.eye(3), atol=1e-12)
    # Minimal: it turns about z x axis, by the angle between them.
    rotvec = Rotation.from_matrix(a[:3, :3]).as_rotvec()
    normal = np.cross([0.0, 0.0, 1.0], base[:3, 2])
    np.testing.assert_allclose(rotvec, normal / np.linalg.norm(normal)
                               * math.acos(base[2, 2]), atol=1e-12)
    np.testing.assert_allclose(axis_rotation(np.array([0.0, 0.0, 1.0])), np.eye(3))
    np.testing.assert_allclose(axis_rotation(np.array([0.0, 0.0, -1.0]))[:, 2], [0, 0, -1])


def test_tracker_samples_are_delayed_and_dropped_in_a_fixed_draw_order():
    config = TrackerConfig(25.0, 0.001, 0.01, latency_s=0.08, dropout_rate=0.3)
    plain = UltrasoundTracker(TrackerConfig(25.0, 0.001, 0.01), np.random.default_rng(5))
    lossy = UltrasoundTracker(config, np.random.default_rng(5), np.random.default_rng(9))
    pose = make_pose(np.eye(3), np.array([0.0, 0.0, 0.02]))
    targets = np.zeros((2, 3))
    drops = []
    for k in range(200):
        a = lossy.sample(k / 25.0, pose, (), targets)
        b = plain.sample(k / 25.0, pose, (), targets)
        assert a.stamp == k / 25.0 and a.delivery == pytest.approx(k / 25.0 + 0.08)
        # Dropouts draw from their own generator: the noise is the same as without them.
        np.testing.assert_array_equal(a.tip, b.tip)
        np.testing.assert_array_equal(a.targets, b.targets)
        drops.append(a.dropped)
    assert not any(b.dropped for b in [plain.sample(0.0, pose, (), targets)])
    assert 0.2 < np.mean(drops) < 0.4


def test_push_grows_as_the_tip_approaches_and_relaxes_as_it_retracts():
    world = _scene({'deformation': {'target_push': 0.002, 'push_radius': 0.01}}).world
    anatomy = Anatomy(world)
    target = np.array([0.0, 0.0, 0.05])

    def pushed(tip_z, x=0.0, in_tissue=True):
        pose = make_pose(np.eye(3), np.array([x, 0.0, tip_z]))
        return anatomy.target_positions(0.0, pose, in_tissue)[0] - target

    c, radius = 0.002, 0.01
    assert np.allclose(pushed(0.035), 0.0)                      # 15 mm ahead: untouched
    for ahead in (0.008, 0.004, 0.0):
        expected = c * (radius - ahead) / (radius + c)
        np.testing.assert_allclose(pushed(0.05 - ahead), [0.0, 0.0, expected], atol=1e-15)
    np.testing.assert_allclose(pushed(0.05 + c), [0.0, 0.0, c])  # tip at the pushed target
    np.testing.assert_allclose(pushed(0.056), [0.0, 0.0, c])     # held on the needle
    # Off the axis by d: at most c (1 - d / R); beyond R nothing.
    np.testing.assert_allclose(pushed(0.06, x=0.005), [0.0, 0.0, c * 0.5])
    assert np.allclose(pushed(0.045, x=0.011), 0.0)
    assert np.allclose(pushed(0.049, in_tissue=False), 0.0)
    # Continuous in the tip's advance.
    zs = np.linspace(0.03, 0.06, 3001)
    u = np.array([pushed(z)[2] for z in zs])
    assert np.abs(np.diff(u)).max() < 2e-5


def test_needle_pushes_the_target_it_approaches():
    scene = _scene({'deformation': {'target_push': 0.001, 'push_radius': 0.01}},
                   targets=[{'name': 'T1', 'position': [0.0, 0.0, 0.02]}])
    sim = NeedleInTissue(scene, np.random.default_rng(0))
    assert np.allclose(sim.targets_at(0.0), [[0.0, 0.0, 0.02]])
    for k in range(1, 4):
        sim.execute(IntervalCommand(k - 1.0, 1.0, 'insert', 0.005, 0.0, 1.0, k))
    # 15 mm in, straight (alpha 1): the target 5 mm ahead moved along +z.
    moved = sim.targets_at(3.0)[0] - np.array([0.0, 0.0, 0.02])
    assert moved[2] == pytest.approx(0.001 * (0.01 - 0.005) / (0.01 + 0.001), rel=1e-6)
    assert np.allclose(moved[:2], 0.0, atol=1e-9)


def test_breathing_jitter_varies_each_cycle_continuously_and_is_seeded():
    motion = Motion('sinusoid', amplitude=np.array([0.002, 0.0, 0.0]), period=4.0, phase=1.0)
    a = JitteredSinusoid(motion, 0.2, 0.25, np.random.default_rng([3, 4, 0]))
    b = JitteredSinusoid(motion, 0.2, 0.25, np.random.default_rng([3, 4, 0]))
    t = np.linspace(0.0, 200.0, 200001)
    x = a.offset(t)[:, 0]
    # Query order does not matter: the late times first, then the rest.
    np.testing.assert_array_equal(b.offset(t[::-1])[::-1, 0], x)
    assert x[0] > 0.0 and x[0] == a.offset(0.0)[0]            # g_0 A sin(phase)
    assert np.abs(np.diff(x)).max() < 2e-5                      # continuous
    ups = t[1:][(x[:-1] < 0.0) & (x[1:] >= 0.0)]
    periods = np.diff(ups)
    assert 3.3 < periods.mean() < 4.7 and 0.1 * 4.0 < periods.std() < 0.35 * 4.0
    peaks = [np.abs(x[(t >= lo) & (t < hi)]).max() for lo, hi in zip(ups[:-1], ups[1:])]
    assert 0.1 < np.std(peaks) / np.mean(peaks) < 0.45
    plain = Anatomy(_scene(targets=[{'name': 'T1', 'position': [0.0, 0.0, 0.05], 'motion': {
        'kind': 'sinusoid', 'amplitude': [0.002, 0.0, 0.0], 'period': 4.0, 'phase': 1.0}}]
        ).world)
    np.testing.assert_array_equal(plain.rest_target_positions(2.5)[0],
                                  [0.002 * math.sin(2 * math.pi * 2.5 / 4.0 + 1.0), 0.0, 0.05])
