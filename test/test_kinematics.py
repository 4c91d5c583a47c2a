"""Kinematics against the unicycle model (eqs. 3.12-3.16) and the arc inverse (5.2-5.4)."""

import numpy as np
import pytest

from needle_steering.core import kinematics as kin


def _random_pose(rng):
    rotation = kin.rot_z(rng.uniform(-np.pi, np.pi)) @ kin.rot_y(rng.uniform(-1, 1)) @ \
        kin.rot_x(rng.uniform(-1, 1))
    return kin.make_pose(rotation, rng.normal(scale=0.02, size=3))


def test_arc_transform_matches_unicycle_integration():
    """G(l, r, phi) of eq. 5.5 equals a pure rotation then pure insertion (eq. 3.14)."""
    rng = np.random.default_rng(1)
    for _ in range(200):
        length, kappa, phi = rng.uniform(1e-4, 0.08), rng.uniform(0.0, 20.0), \
            rng.uniform(-np.pi, np.pi)
        g = kin.integrate_unicycle(np.eye(4), 0.0, phi, kappa, 1.0)
        g = kin.integrate_unicycle(g, length, 0.0, kappa, 1.0)
        assert np.allclose(kin.arc_transform(length, kappa, phi), g, atol=1e-12)


def test_arc_transform_is_eq_5_5_elementwise():
    length, kappa, phi = 0.03, 12.0, 0.7
    theta, r = kappa * length, 1.0 / kappa
    c, s, ct, st = np.cos(phi), np.sin(phi), np.cos(theta), np.sin(theta)
    expected = np.array([
        [c, -s * ct, s * st, r * s * (1 - ct)],
        [s, c * ct, -c * st, -r * c * (1 - ct)],
        [0, st, ct, r * st],
        [0, 0, 0, 1]])
    assert np.allclose(kin.arc_transform(length, kappa, phi), expected, atol=1e-15)


def test_straight_arc_and_vectorization():
    g = kin.arc_transform(0.05, 0.0, 0.3)
    assert np.allclose(g[:3, 3], [0, 0, 0.05])
    many = kin.arc_transform(np.full(5, 0.02), np.linspace(0, 20, 5), np.zeros(5))
    assert many.shape == (5, 4, 4)
    for i, k in enumerate(np.linspace(0, 20, 5)):
        assert np.allclose(many[i], kin.arc_transform(0.02, k, 0.0))


def test_inverse_recovers_forward_arcs():
    """arc_to_point of the end of a random arc gives back (l, kappa, phi) (eqs. 5.2-5.4)."""
    rng = np.random.default_rng(2)
    for _ in range(300):
        pose = _random_pose(rng)
        length, kappa = rng.uniform(1e-3, 0.07), rng.uniform(0.05, 20.0)
        length = min(length, 0.5 * np.pi / kappa * 0.999)
        phi = rng.uniform(-np.pi, np.pi)
        end = pose @ kin.arc_transform(length, kappa, phi)
        arc = kin.arc_to_point(pose, end[:3, 3])
        assert arc.length == pytest.approx(length, rel=1e-9)
        assert arc.curvature == pytest.approx(kappa, rel=1e-9)
        assert np.allclose(pose @ kin.arc_transform(arc.length, arc.curvature, arc.phi), end,
                           atol=1e-12)
        assert kin.reachable(arc, 20.0)


def test_planar_inverse_has_phi_zero_or_pi():
    rng = np.random.default_rng(3)
    pose = kin.make_pose(kin.planar_rotation(0.2), [0, 0.01, 0.02])
    points = np.concatenate([np.zeros((100, 1)), rng.uniform(-0.05, 0.1, (100, 2))], axis=1)
    arcs = kin.arc_to_point(pose[None], points, planar=True)
    assert set(np.unique(arcs.phi)) <= {0.0, np.pi}
    ok = kin.reachable(arcs, 20.0)
    ends = pose @ kin.arc_transform(arcs.length[ok], arcs.curvature[ok], arcs.phi[ok])
    assert np.allclose(ends[:, :3, 3], points[ok], atol=1e-12)
    assert np.allclose(ends[:, 0, 3], 0.0)


def test_reachability_matches_eq_5_1():
    """Inside the volume p_z >= sqrt(2 r0 rho - rho^2) exactly when r >= r0 (eq. 5.1)."""
    rng = np.random.default_rng(4)
    kappa0 = 20.0
    r0 = 1 / kappa0
    p = rng.uniform([-0.06, -0.06, 0.0], [0.06, 0.06, 0.1], size=(5000, 3))
    rho = np.hypot(p[:, 0], p[:, 1])
    inside = p[:, 2] >= np.sqrt(np.maximum(2 * r0 * rho - rho ** 2, 0))
    arcs = kin.arc_to_point(np.eye(4), p)
    assert np.array_equal(kin.reachable(arcs, kappa0, max_turn=np.pi), inside)
    # The 90 deg turn limit removes the points past a quarter circle.
    quarter = kin.reachable(arcs, kappa0)
    assert np.all(arcs.theta[quarter] <= np.pi / 2 + 1e-12)
    assert quarter.sum() < inside.sum()


def test_arc_points_lie_on_the_arc():
    pose = kin.make_pose(kin.rot_x(0.3), [0.0, 0.01, 0.0])
    pts = kin.arc_points(pose, np.array(0.04), np.array(15.0), np.array(1.0), 9)
    assert pts.shape == (9, 3)
    assert np.allclose(pts[0], pose[:3, 3])
    assert np.allclose(pts[-1], (pose @ kin.arc_transform(0.04, 15.0, 1.0))[:3, 3])
    # Every point is at the radius from the circle centre.
    turned = pose[:3, :3] @ kin.rot_z(1.0)
    centre = pose[:3, 3] - turned[:, 1] / 15.0
    assert np.allclose(np.linalg.norm(pts - centre, axis=1), 1 / 15.0)


def test_duty_cycle_curvature_round_trip():
    """Check kappa = kappa0 (1 - alpha), section 3.4."""
    alpha = kin.duty_cycle_for_curvature(np.array([0.0, 5.0, 20.0, 30.0]), 20.0)
    assert np.allclose(alpha, [1.0, 0.75, 0.0, 0.0])
    assert np.allclose(kin.curvature_for_duty_cycle(alpha[:3], 20.0), [0.0, 5.0, 20.0])


@pytest.mark.parametrize('alpha', [0.0, 0.25, 0.5, 0.8, 1.0])
def test_duty_cycled_profile_gives_the_wanted_curvature(alpha):
    """Integrating eq. 3.16 over the v/omega profile of eq. 4.3 follows kappa0 (1 - alpha)."""
    kappa0, length, phi = 20.0, 0.005, 0.4
    phases = kin.interval_profile(length, alpha, phi, duration=1.0, periods=50)
    assert sum(p.duration for p in phases) == pytest.approx(1.0)
    assert all(p.v == pytest.approx(length) for p in phases if p.duration > 0)
    end = kin.execute_profile(np.eye(4), phases, kappa0)
    nominal = kin.arc_transform(length, kin.curvature_for_duty_cycle(alpha, kappa0), phi)
    # Duty cycling approximates the arc; finer periods approach it (Minhas et al. [16]).
    assert np.linalg.norm(end[:3, 3] - nominal[:3, 3]) < 2e-6
    assert np.allclose(end[:3, 2], nominal[:3, 2], atol=2e-3)
