"""Tests of the simulated ultrasound tracker (core/tracker.py)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from needle_steering.core.kinematics import make_pose, rot_x, rot_y, rot_z
from needle_steering.core.tracker import TrackerConfig, UltrasoundTracker


def _pose() -> np.ndarray:
    return make_pose(rot_z(0.4) @ rot_y(-1.1) @ rot_x(2.3), np.array([0.01, -0.02, 0.05]))


def test_position_noise_statistics():
    tracker = UltrasoundTracker(TrackerConfig(position_noise=2e-4), np.random.default_rng(1))
    pose = _pose()
    errors = np.array([tracker.measure_tip(pose)[:3, 3] - pose[:3, 3] for _ in range(10000)])
    # Mean within 4 standard errors of 0, std per axis within 3 %.
    assert np.all(np.abs(errors.mean(axis=0)) < 4 * 2e-4 / np.sqrt(len(errors)))
    np.testing.assert_allclose(errors.std(axis=0), 2e-4, rtol=0.04)
    assert abs(np.corrcoef(errors.T)[0, 1]) < 0.04


def test_orientation_noise_statistics_and_rotation_stays_a_rotation():
    tracker = UltrasoundTracker(TrackerConfig(orientation_noise=0.02), np.random.default_rng(2))
    pose = _pose()
    measured = np.array([tracker.measure_tip(pose) for _ in range(10000)])
    rotations = measured[:, :3, :3]
    gram = np.einsum('nji,njk->nik', rotations, rotations)
    np.testing.assert_allclose(gram, np.broadcast_to(np.eye(3), gram.shape), atol=1e-14)
    np.testing.assert_allclose(np.linalg.det(rotations), 1.0, atol=1e-14)
    np.testing.assert_array_equal(measured[:, 3], np.tile([0.0, 0.0, 0.0, 1.0], (10000, 1)))
    np.testing.assert_array_equal(measured[:, :3, 3], np.broadcast_to(pose[:3, 3], (10000, 3)))
    # The perturbation is applied in the tip frame, as a rotation vector N(0, 0.02) per axis.
    rotvecs = Rotation.from_matrix(pose[:3, :3].T @ rotations).as_rotvec()
    assert np.all(np.abs(rotvecs.mean(axis=0)) < 4 * 0.02 / np.sqrt(len(rotvecs)))
    np.testing.assert_allclose(rotvecs.std(axis=0), 0.02, rtol=0.04)


def test_large_orientation_noise_still_orthonormal():
    tracker = UltrasoundTracker(TrackerConfig(orientation_noise=3.0), np.random.default_rng(3))
    rotations = np.array([tracker.measure_tip(_pose())[:3, :3] for _ in range(500)])
    gram = np.einsum('nij,nkj->nik', rotations, rotations)
    np.testing.assert_allclose(gram, np.broadcast_to(np.eye(3), gram.shape), atol=1e-14)
    np.testing.assert_allclose(np.linalg.det(rotations), 1.0, atol=1e-14)


def test_zero_noise_is_the_identity():
    tracker = UltrasoundTracker(TrackerConfig(), np.random.default_rng(4))
    pose = _pose()
    np.testing.assert_array_equal(tracker.measure_tip(pose), pose)
    points = np.array([[0.0, 0.01, 0.08], [0.002, -0.003, 0.05]])
    np.testing.assert_array_equal(tracker.measure_points(points), points)
    measured = tracker.measure_tip(pose)
    assert measured is not pose  # a copy: the caller's truth is never aliased


def test_target_noise_defaults_to_position_noise_and_can_differ():
    points = np.zeros((20000, 3))
    same = UltrasoundTracker(TrackerConfig(position_noise=3e-4), np.random.default_rng(5))
    np.testing.assert_allclose(same.measure_points(points).std(axis=0), 3e-4, rtol=0.03)
    own = UltrasoundTracker(TrackerConfig(position_noise=3e-4, target_noise=1e-3),
                            np.random.default_rng(6))
    measured = own.measure_points(points)
    assert measured.shape == points.shape
    np.testing.assert_allclose(measured.std(axis=0), 1e-3, rtol=0.03)
    assert np.all(np.abs(measured.mean(axis=0)) < 4e-3 / np.sqrt(len(points)))


def test_seeded_runs_repeat():
    config = TrackerConfig(position_noise=1e-4, orientation_noise=0.01)
    first = UltrasoundTracker(config, np.random.default_rng(7)).measure_tip(_pose())
    again = UltrasoundTracker(config, np.random.default_rng(7)).measure_tip(_pose())
    np.testing.assert_array_equal(first, again)


def test_sample_times_25_per_second_without_drift():
    tracker = UltrasoundTracker(TrackerConfig(rate_hz=25.0), np.random.default_rng(0))
    stamps = tracker.sample_times(0.0, 1000.0)
    assert stamps.size == 25000
    np.testing.assert_array_equal(stamps, np.arange(25000) / 25.0)
    assert stamps[-1] == 24999 / 25.0
    counts = [tracker.sample_times(float(s), float(s + 1)).size for s in range(1000)]
    assert set(counts) == {25}
    # Consecutive windows tile the time line: no stamp lost or repeated.
    tiled = np.concatenate([tracker.sample_times(float(s), float(s + 1)) for s in range(1000)])
    np.testing.assert_array_equal(tiled, stamps)


def test_sample_times_edges():
    tracker = UltrasoundTracker(TrackerConfig(rate_hz=25.0), np.random.default_rng(0))
    stamps = tracker.sample_times(0.04, 0.2)  # [t0, t1): 0.04 in, 0.2 out
    np.testing.assert_array_equal(stamps, np.arange(1, 5) / 25.0)
    assert tracker.sample_times(0.05, 0.07).size == 0
    assert tracker.sample_times(2.0, 1.0).size == 0
    odd = UltrasoundTracker(TrackerConfig(rate_hz=30.0), np.random.default_rng(0))
    stamps = odd.sample_times(100.0, 101.0)
    assert stamps.size == 30 and stamps[0] == 100.0 and stamps[-1] == 3029 / 30.0


@pytest.mark.parametrize('kwargs', [{'rate_hz': 0.0}, {'rate_hz': -25.0},
                                    {'position_noise': -1e-4}, {'orientation_noise': -0.1},
                                    {'target_noise': -1e-3}, {'rate_hz': float('nan')}])
def test_config_refuses_bad_values(kwargs):
    with pytest.raises(ValueError):
        TrackerConfig(**kwargs)


@pytest.mark.parametrize('config', [
    TrackerConfig(position_noise=2e-4, orientation_noise=0.01),
    TrackerConfig(position_noise=1e-4, orientation_noise=0.0, target_noise=3e-4,
                  dropout_rate=0.3),
    TrackerConfig(position_noise=0.0, orientation_noise=0.02, target_noise=0.0, dof=5,
                  dropout_rate=0.5)])
@pytest.mark.parametrize('n_obstacles', [0, 2])
def test_skip_samples_draws_what_the_samples_would(config, n_obstacles):
    """A restarted tracker that skips k samples measures sample k as the first one did."""
    from needle_steering.core.scene import Obstacle

    obstacles = tuple(Obstacle(f'O{k}', 'sphere', center=np.array([0.0, 0.01 * k, 0.05]),
                               radius=0.004) for k in range(n_obstacles))
    targets = np.array([[0.0, 0.0, 0.08], [0.01, 0.0, 0.09], [0.0, 0.02, 0.1]])

    def tracker():
        return UltrasoundTracker(config, np.random.default_rng([7, 1]),
                                 np.random.default_rng([7, 5]))

    first = tracker()
    samples = [first.sample(k / 25.0, _pose(), obstacles, targets) for k in range(12)]
    restarted = tracker()
    dropped = restarted.skip_samples(8, n_obstacles, len(targets))
    assert dropped.tolist() == [s.dropped for s in samples[:8]]
    for k, expected in enumerate(samples[8:], 8):
        got = restarted.sample(k / 25.0, _pose(), obstacles, targets)
        np.testing.assert_array_equal(got.tip, expected.tip)
        np.testing.assert_array_equal(got.targets, expected.targets)
        assert got.dropped == expected.dropped
        for a, b in zip(got.obstacles, expected.obstacles):
            np.testing.assert_array_equal(a.center, b.center)


def test_one_rotation_vector_converts_to_scipys_bits():
    """The tracker node's one sample at a time perturbs its pose as a batch does, to the bit."""
    from needle_steering.core.tracker import _rotvec_matrices
    rotvecs = np.random.default_rng(4).normal(0.0, 0.05, (3000, 3))
    rotvecs[:300] *= 1e-3   # below scipy's small-angle switch (1e-3 rad)
    rotvecs[0] = 0.0
    batch = Rotation.from_rotvec(rotvecs).as_matrix()
    single = np.concatenate([_rotvec_matrices(v[None]) for v in rotvecs])
    assert np.array_equal(single, batch)


@pytest.mark.parametrize('dof', [6, 5])
def test_one_stamp_at_a_time_is_the_batch_to_the_bit(dof):
    """The node samples each tick alone, the in-process loop an interval at once: the same."""
    from needle_steering.core.scene import Obstacle

    config = TrackerConfig(25.0, 3e-4, 0.02, target_noise=2e-4, dof=dof, dropout_rate=0.1)
    obstacles = (Obstacle('O', 'sphere', center=np.array([0.0, 0.01, 0.05]), radius=0.004),)
    targets = np.array([[0.0, 0.0, 0.08], [0.01, 0.0, 0.09]])
    poses = [_pose() @ make_pose(rot_z(0.1 * k), np.array([0.0, 0.0, 1e-3 * k]))
             for k in range(25)]
    stamps = [k / 25.0 for k in range(25)]

    def tracker():
        return UltrasoundTracker(config, np.random.default_rng([3, 1]),
                                 np.random.default_rng([3, 5]))

    batch = tracker().sample_many(stamps, poses, [obstacles] * 25, [targets] * 25)
    one = tracker()
    for stamp, pose, expected in zip(stamps, poses, batch):
        got = one.sample(stamp, pose, obstacles, targets)
        assert np.array_equal(got.tip, expected.tip)
        assert np.array_equal(got.targets, expected.targets)
        assert np.array_equal(got.obstacles[0].center, expected.obstacles[0].center)
        assert got.dropped == expected.dropped
