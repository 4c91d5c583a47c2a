"""Tests of the online curvature estimator (core/curvature_estimator.py, thesis appendix B)."""

import math

from hypothesis import given, settings, strategies as st
import numpy as np
import pytest

from needle_steering.core import kinematics as kin
from needle_steering.core.curvature_estimator import (CurvatureEstimator, fit_arc_chain,
                                                      fit_circle, fit_plane_pca)

LENGTH = 5e-3   # inserted per interval [m]
SAMPLES = 25    # tracker samples per 1 s interval (25 Hz)


def _sample_profile(pose, phases, curvature, times):
    """Return the true poses at `times` [s] since the start of a duty-cycled profile."""
    out, elapsed, i = [], 0.0, 0
    for phase in phases:
        if phase.duration == 0.0:
            pose = pose @ kin.make_pose(kin.rot_z(phase.omega), np.zeros(3))
            continue
        while i < len(times) and times[i] < elapsed + phase.duration:
            out.append(kin.integrate_unicycle(pose, phase.v, phase.omega, curvature,
                                              times[i] - elapsed))
            i += 1
        pose = kin.integrate_unicycle(pose, phase.v, phase.omega, curvature, phase.duration)
        elapsed += phase.duration
    out.extend([pose] * (len(times) - i))
    return pose, np.array(out)


def _insertion(rng, kappas, alphas, duty_cycled=False):
    """
    Return true tip positions per interval and the bevel rotations used.

    Each interval turns the bevel by a random phi, then inserts LENGTH; its SAMPLES samples
    are at k / SAMPLES of the interval (the first at its start). Without duty cycling the
    interval is one arc of curvature kappa (1 - alpha) (eq. 5.5); with it, the v/omega
    profile of section 3.4.2 is integrated exactly.
    """
    pose = np.eye(4)
    points, phis = [], rng.uniform(-np.pi, np.pi, len(kappas))
    for kappa, alpha, phi in zip(kappas, alphas, phis):
        if duty_cycled:
            phases = kin.interval_profile(LENGTH, alpha, phi, 1.0)
            pose_end, poses = _sample_profile(pose, phases, kappa,
                                              np.arange(SAMPLES) / SAMPLES)
            points.append(poses[:, :3, 3])
        else:
            curvature = kappa * (1.0 - alpha)
            points.append(kin.arc_points(pose, np.float64(LENGTH), np.float64(curvature),
                                         np.float64(phi), SAMPLES + 1)[:-1])
            pose_end = pose @ kin.arc_transform(LENGTH, curvature, phi)
        pose = pose_end
    return points, phis


def _run(estimator, rng, points, alphas, phis, noise, start=0):
    """Feed noisy intervals; return the estimates."""
    estimates = []
    for k, (true, alpha, phi) in enumerate(zip(points, alphas, phis)):
        measured = true + rng.normal(0.0, noise, true.shape)
        estimates.append(estimator.update_from_points(measured, alpha, float(start + k + 1),
                                                      phi=phi))
    return estimates


# --- appendix B fits ---------------------------------------------------------------------------

def test_fit_plane_pca_finds_the_plane():
    rng = np.random.default_rng(0)
    rotation = kin.rot_z(0.3) @ kin.rot_x(1.0)
    local = np.column_stack([rng.uniform(-2, 2, 50), rng.uniform(-1, 1, 50), np.zeros(50)])
    points = local @ rotation.T + np.array([1.0, 2.0, 3.0])
    mean, basis, normal = fit_plane_pca(points)
    np.testing.assert_allclose(mean, points.mean(axis=0))
    np.testing.assert_allclose(basis.T @ basis, np.eye(2), atol=1e-12)
    np.testing.assert_allclose(np.cross(basis[:, 0], basis[:, 1]), normal, atol=1e-12)
    assert abs(normal @ rotation[:, 2]) == pytest.approx(1.0, abs=1e-12)
    assert abs(basis[:, 0] @ rotation[:, 0]) > 0.95  # the largest spread comes first


@pytest.mark.parametrize('length,curvature', [(5e-3, 17.0), (5e-3, 0.5), (2e-2, 17.0),
                                              (0.15, 17.0), (1e-3, 200.0)])
def test_fit_circle_recovers_exact_circles(length, curvature):
    start = kin.make_pose(kin.rot_x(0.3) @ kin.rot_y(0.7), np.array([0.01, -0.02, 0.03]))
    points = kin.arc_points(start, np.float64(length), np.float64(curvature),
                            np.float64(1.1), 25)
    fit = fit_circle(points)
    centre = start[:3, 3] + start[:3, :3] @ kin.rot_z(1.1) @ np.array([0.0, -1 / curvature, 0])
    assert fit.radius == pytest.approx(1.0 / curvature, rel=1e-9)
    assert fit.curvature == pytest.approx(curvature, rel=1e-9)
    np.testing.assert_allclose(fit.center, centre, atol=1e-9 / curvature)
    assert abs(fit.normal @ (start[:3, :3] @ kin.rot_z(1.1))[:, 0]) == pytest.approx(1.0)
    assert fit.rms < 1e-12 and fit.n == 25


def test_fit_circle_straight_points_give_zero_curvature_with_large_variance():
    line = kin.arc_points(np.eye(4), np.float64(LENGTH), np.float64(0.0), np.float64(0.0), 25)
    exact = fit_circle(line)
    assert exact.curvature < 1e-9 and exact.radius > 1e9
    noisy = fit_circle(line + np.random.default_rng(1).normal(0.0, 1e-4, line.shape))
    assert math.isfinite(noisy.curvature) and math.isfinite(noisy.variance)
    # Not garbage: within the noise, and the noise is large (5 mm at 0.1 mm: ~20 1/m).
    assert noisy.curvature < 3.0 * math.sqrt(noisy.variance)
    assert math.sqrt(noisy.variance) > 10.0


def test_fit_circle_variance_matches_the_scatter():
    rng = np.random.default_rng(2)
    fits = []
    for _ in range(400):
        arc = kin.arc_points(np.eye(4), np.float64(0.02), np.float64(17.0),
                             np.float64(rng.uniform(-np.pi, np.pi)), 25)
        fits.append(fit_circle(arc + rng.normal(0.0, 1e-4, arc.shape)))
    curvatures = np.array([f.curvature for f in fits])
    predicted = math.sqrt(np.median([f.variance for f in fits]))
    assert abs(curvatures.mean() - 17.0) < 0.3
    assert curvatures.std() == pytest.approx(predicted, rel=0.15)
    assert np.median([f.rms for f in fits]) == pytest.approx(math.sqrt(2) * 1e-4, rel=0.15)


def test_fit_circle_of_a_duty_cycled_interval_is_the_path_curvature():
    # kappa = kappa0 (1 - alpha) (section 3.4.2): 17 1/m at alpha 0.5 bends at 8.5 1/m.
    points, _ = _insertion(np.random.default_rng(3), [17.0], [0.5], duty_cycled=True)
    assert fit_circle(points[0]).curvature == pytest.approx(8.5, rel=0.01)


@pytest.mark.parametrize('points', [np.zeros((2, 3)), np.full((5, 3), np.nan), np.zeros((5, 2))])
def test_fit_circle_refuses_bad_points(points):
    with pytest.raises(ValueError):
        fit_circle(points)


# --- chain of arcs -----------------------------------------------------------------------------

def test_fit_arc_chain_recovers_exact_chains():
    for seed in range(5):
        rng = np.random.default_rng(seed)
        alphas = rng.uniform(0.0, 0.6, 6)
        points, phis = _insertion(rng, [17.0] * 6, alphas)
        stamps = [k + np.arange(SAMPLES) / SAMPLES for k in range(6)]
        fit = fit_arc_chain(points, stamps, np.arange(7.0), alphas, phis)
        assert fit.curvature == pytest.approx(17.0, rel=2e-3)
        assert fit.rms < 1e-6


def test_fit_arc_chain_bridges_an_interval_without_points():
    rng = np.random.default_rng(4)
    points, phis = _insertion(rng, [17.0] * 6, [0.0] * 6)
    stamps = [k + np.arange(SAMPLES) / SAMPLES for k in range(6)]
    points[3], stamps[3] = np.zeros((0, 3)), np.zeros(0)
    fit = fit_arc_chain(points, stamps, np.arange(7.0), np.zeros(6), phis)
    assert fit.curvature == pytest.approx(17.0, rel=5e-3)


def test_fit_arc_chain_straight_needle_gives_curvature_within_noise():
    rng = np.random.default_rng(5)
    points, phis = _insertion(rng, [0.0] * 6, [0.0] * 6)
    noisy = [p + rng.normal(0.0, 1e-4, p.shape) for p in points]
    stamps = [k + np.arange(SAMPLES) / SAMPLES for k in range(6)]
    fit = fit_arc_chain(noisy, stamps, np.arange(7.0), np.zeros(6), phis)
    assert fit.curvature < 3.0 * math.sqrt(fit.variance)
    assert fit.noise == pytest.approx(1e-4, rel=0.2)


# --- the estimator -----------------------------------------------------------------------------

def test_acceptance_constant_curvature_within_5_percent_after_10_intervals():
    # Issue acceptance: 0.1 mm per axis, 5 mm and 25 samples per interval, kappa 17 1/m,
    # alpha 0, random bevel rotations; the prior is the nominal kappa0 = 20 1/m.
    for seed in range(20):
        rng = np.random.default_rng(seed)
        points, phis = _insertion(rng, [17.0] * 10, [0.0] * 10)
        estimator = CurvatureEstimator(20.0)
        estimates = _run(estimator, rng, points, [0.0] * 10, phis, 1e-4)
        assert estimates[-1].kappa == pytest.approx(17.0, rel=0.05), seed
        assert estimator.estimate == estimates[-1]
        assert all(e.reason != 'residual' for e in estimates)


def test_duty_cycled_insertion_estimates_the_natural_curvature():
    # At alpha 0.5 the needle bends at 8.5 1/m, but kappa_max is 17 1/m. Half the bend is
    # half the information: measured over 20 seeds, 16 intervals, std 3.0 %, worst 7.2 %.
    finals = []
    for seed in range(8):
        rng = np.random.default_rng(100 + seed)
        points, phis = _insertion(rng, [17.0] * 16, [0.5] * 16, duty_cycled=True)
        estimates = _run(CurvatureEstimator(20.0), rng, points, [0.5] * 16, phis, 1e-4)
        assert estimates[-1].kappa == pytest.approx(17.0, rel=0.10), seed
        assert sum(e.accepted for e in estimates) >= 12
        finals.append(estimates[-1].kappa)
    assert np.mean(finals) == pytest.approx(17.0, rel=0.03)


def test_single_interval_appendix_b_mode_converges_with_a_precise_tracker():
    rng = np.random.default_rng(6)
    points, phis = _insertion(rng, [17.0] * 10, [0.5] * 10)
    estimator = CurvatureEstimator(20.0, window_intervals=1)
    estimates = _run(estimator, rng, points, [0.5] * 10, phis, 5e-6)
    assert all(e.accepted for e in estimates)
    assert estimates[-1].kappa == pytest.approx(17.0, rel=0.05)


@pytest.mark.parametrize('whole', [False, True])
def test_outlier_interval_is_rejected_and_leaves_the_estimate(whole):
    rng = np.random.default_rng(7)
    points, phis = _insertion(rng, [17.0] * 16, [0.0] * 16)
    estimator = CurvatureEstimator(20.0)
    _run(estimator, rng, points[:10], [0.0] * 10, phis[:10], 1e-4)
    before = estimator.estimate
    jumped = points[10] + rng.normal(0.0, 1e-4, points[10].shape)
    jump = 5e-3 * np.array([0.6, -0.8, 0.0])  # 5 mm
    if whole:
        jumped = jumped + jump
    else:
        jumped[12:] += jump
    outlier = estimator.update_from_points(jumped, 0.0, 11.0, phi=phis[10])
    assert not outlier.accepted and outlier.reason == 'residual'
    assert outlier.kappa == before.kappa and outlier.stamp == 11.0
    # The dropped interval stays a gap in the chain; the next ones are measured again.
    after = _run(estimator, rng, points[11:], [0.0] * 5, phis[11:], 1e-4, start=11)
    assert all(e.accepted for e in after)
    assert after[-1].kappa == pytest.approx(17.0, rel=0.05)


def test_gated_measurement_leaves_the_estimate_until_it_keeps_disagreeing():
    rng = np.random.default_rng(8)
    points, phis = _insertion(rng, [10.0] * 8, [0.0] * 8)
    estimator = CurvatureEstimator(20.0, prior_std=0.2, process_std=0.01, tissue_rel_std=0.0)
    estimates = _run(estimator, rng, points, [0.0] * 8, phis, 1e-5)
    measured = [e for e in estimates if e.measurement is not None]
    assert len(measured) == 6  # from the third interval on (min_window)
    gated, recovered = measured[:3], measured[3:]
    assert all(e.reason == 'gate' and not e.accepted and e.kappa == 20.0 for e in gated)
    assert all(e.measurement == pytest.approx(10.0, rel=0.1) for e in gated)
    # Three windows in a row disagree: the tissue changed, the filter follows.
    assert all(e.accepted for e in recovered)
    assert recovered[-1].kappa == pytest.approx(10.0, rel=0.05)


def test_non_finite_and_too_few_points_are_rejected():
    rng = np.random.default_rng(9)
    points, phis = _insertion(rng, [17.0] * 12, [0.0] * 12)
    estimator = CurvatureEstimator(20.0)
    _run(estimator, rng, points[:8], [0.0] * 8, phis[:8], 1e-4)
    before = estimator.estimate.kappa
    all_nan = estimator.update_from_points(np.full((25, 3), np.nan), 0.0, 9.0, phi=phis[8])
    assert not all_nan.accepted and all_nan.reason == 'too few points'
    assert all_nan.kappa == before
    few = estimator.update_from_points(points[9][:4], 0.0, 10.0, phi=phis[9])
    assert not few.accepted and few.reason == 'too few points' and few.kappa == before
    # Some NaN rows: they are dropped and the rest is used.
    partly = points[10] + rng.normal(0.0, 1e-4, points[10].shape)
    partly[[3, 7, 20]] = [np.nan, np.inf, -np.inf]
    assert estimator.update_from_points(partly, 0.0, 11.0, phi=phis[10]).accepted
    # Garbage of every other kind never raises.
    for bad in [np.zeros((0, 3)), np.zeros((25, 2)), np.zeros(3), np.zeros((25, 3))]:
        assert not estimator.update_from_points(bad, 0.0, 12.0).accepted
    assert estimator.update_from_points(points[11], float('nan'), 13.0).reason == 'bad input'
    assert math.isfinite(estimator.estimate.kappa)


def test_straight_insertion_gives_no_update():
    rng = np.random.default_rng(10)
    points, phis = _insertion(rng, [17.0] * 8, [1.0] * 8)
    estimator = CurvatureEstimator(20.0)
    estimates = _run(estimator, rng, points, [1.0] * 8, phis, 1e-4)
    assert all(not e.accepted and e.measurement is None for e in estimates)
    assert all(e.kappa == 20.0 for e in estimates)
    assert estimates[-1].reason == 'straight'
    assert estimates[-1].variance > estimates[0].variance  # only the prediction grows


def test_step_in_curvature_is_followed():
    # Depth bands: 17 -> 20 1/m. The 6-interval window needs about 6 intervals (measured:
    # median 5.5 of 20 seeds, 12 for the worst two) to stay within 5 %.
    for seed in range(3):
        rng = np.random.default_rng(200 + seed)
        kappas = [17.0] * 12 + [20.0] * 12
        points, phis = _insertion(rng, kappas, [0.0] * 24)
        estimates = _run(CurvatureEstimator(20.0), rng, points, [0.0] * 24, phis, 1e-4)
        kappa = np.array([e.kappa for e in estimates])
        assert kappa[11] == pytest.approx(17.0, rel=0.05)
        assert np.all(np.abs(kappa[21:] / 20.0 - 1.0) < 0.05), (seed, kappa[12:])


def test_buffered_positions_match_explicit_points():
    rng = np.random.default_rng(11)
    points, phis = _insertion(rng, [17.0] * 8, [0.2] * 8)
    noisy = [p + rng.normal(0.0, 1e-4, p.shape) for p in points]
    explicit, buffered = CurvatureEstimator(20.0), CurvatureEstimator(20.0)
    for k in range(8):
        stamps = k + np.arange(SAMPLES) / SAMPLES
        want = explicit.update_from_points(noisy[k], 0.2, float(k + 1), phi=phis[k])
        # From the second interval on, its first sample arrived before the last close.
        for stamp, position in list(zip(stamps, noisy[k]))[1 if k else 0:]:
            buffered.add_position(stamp, position)
        buffered.add_position(stamps[1], np.array([np.nan, 0.0, 0.0]))  # ignored
        if k + 1 < 8:  # a sample of the next interval arrives early: it waits
            buffered.add_position(k + 1.0, noisy[k + 1][0])
        got = buffered.close_interval(float(k + 1), 0.2, phi=phis[k])
        buffered.add_position(k + 0.5, noisy[k][0])  # late for a closed interval: dropped
        assert got.kappa == pytest.approx(want.kappa, rel=1e-9)
        assert got.accepted == want.accepted and got.reason == want.reason


def test_reset_restores_the_prior():
    rng = np.random.default_rng(12)
    points, phis = _insertion(rng, [17.0] * 6, [0.0] * 6)
    estimator = CurvatureEstimator(20.0, prior_std=4.0)
    _run(estimator, rng, points, [0.0] * 6, phis, 1e-4)
    assert estimator.estimate.kappa != 20.0
    estimator.reset()
    assert estimator.estimate.kappa == 20.0 and estimator.estimate.variance == 16.0
    assert math.isnan(estimator.estimate.stamp)
    estimator.reset(kappa0_prior=15.0)
    assert estimator.estimate.kappa == 15.0
    assert estimator.estimate.variance == pytest.approx((0.25 * 15.0) ** 2)


_values = st.floats(allow_nan=True, allow_infinity=True, width=64)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(
    st.integers(0, 30), st.sampled_from(['noise', 'same', 'line', 'huge', 'nan']),
    _values, _values, _values), min_size=1, max_size=8), st.integers(0, 2 ** 32 - 1))
def test_estimator_never_raises_on_garbage(intervals, seed):
    rng = np.random.default_rng(seed)
    estimator = CurvatureEstimator(20.0, window_intervals=3)
    for n, kind, alpha, phi, stamp in intervals:
        points = {'noise': rng.normal(0.0, 1e-3, (n, 3)),
                  'same': np.ones((n, 3)),
                  'line': np.outer(np.arange(n), [0.0, 0.0, 1e-4]),
                  'huge': rng.normal(0.0, 1e300, (n, 3)),
                  'nan': np.where(rng.random((n, 3)) < 0.3, np.nan, 1.0)}[kind]
        estimate = estimator.update_from_points(points, alpha, stamp, phi=phi)
        for position in points:
            estimator.add_position(stamp, position)
        estimate = estimator.close_interval(stamp, alpha, phi)
        assert math.isfinite(estimate.kappa) and estimate.variance >= 0.0


def test_a_tracker_noisier_than_its_datasheet_is_learnt_and_still_measures():
    # 0.5 mm per axis against a configured 0.2 mm (biopsy-3d-7-hard): with the configured
    # noise alone every fit failed the residual gate and kappa_max stayed at the prior.
    finals, accepted = [], []
    for seed in range(6):
        rng = np.random.default_rng(300 + seed)
        points, phis = _insertion(rng, [17.0] * 30, [0.0] * 30)
        estimator = CurvatureEstimator(20.0, position_noise=2e-4)
        estimates = _run(estimator, rng, points, [0.0] * 30, phis, 5e-4)
        accepted.append(sum(e.accepted for e in estimates))
        finals.append(estimates[-1].kappa)
    assert min(accepted) >= 15, accepted
    assert np.mean(finals) == pytest.approx(17.0, rel=0.08), finals


def test_a_jump_is_still_rejected_with_a_configured_noise():
    rng = np.random.default_rng(9)
    points, phis = _insertion(rng, [17.0] * 12, [0.0] * 12)
    estimator = CurvatureEstimator(20.0, position_noise=1e-4)
    _run(estimator, rng, points[:10], [0.0] * 10, phis[:10], 1e-4)
    jumped = points[10] + rng.normal(0.0, 1e-4, points[10].shape) + 5e-3 * np.array(
        [0.6, -0.8, 0.0])
    outlier = estimator.update_from_points(jumped, 0.0, 11.0, phi=phis[10])
    assert not outlier.accepted and outlier.reason == 'residual'
