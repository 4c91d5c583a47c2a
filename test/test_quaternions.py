"""core.quaternions against scipy's Rotation (the algorithms they replace in the nodes)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from needle_steering.core.quaternions import (quaternion_from_rotation,
                                              quaternions_from_rotations, rotation_from_rotvec,
                                              rotations_from_quaternions)


def test_matrix_to_quaternion_matches_scipy_canonical():
    rotations = Rotation.random(500, random_state=3).as_matrix()
    # Half turns: w = 0, each branch of the best-conditioned formula, and the identity.
    special = np.array([np.eye(3), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]),
                        np.diag([-1.0, -1.0, 1.0])])
    matrices = np.concatenate([rotations, special])
    expected = Rotation.from_matrix(matrices).as_quat(canonical=True)
    assert quaternions_from_rotations(matrices) == pytest.approx(expected, abs=1e-15)
    assert quaternions_from_rotations(matrices.reshape(2, -1, 3, 3)).shape == (2, 252, 4)


def test_nearly_orthonormal_matrix_gets_the_nearby_rotation():
    rotation = Rotation.from_rotvec([0.3, -1.2, 2.0])
    noisy = rotation.as_matrix() + np.random.default_rng(0).normal(scale=1e-9, size=(3, 3))
    q = quaternion_from_rotation(noisy.tolist())
    assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-15)
    assert np.array(q) == pytest.approx(rotation.as_quat(canonical=True), abs=1e-8)


def test_quaternion_to_matrix_normalizes_and_matches_scipy():
    quats = Rotation.random(200, random_state=4).as_quat() * 3.0  # not unit
    assert rotations_from_quaternions(quats) == pytest.approx(
        Rotation.from_quat(quats).as_matrix(), abs=1e-15)
    round_trip = quaternions_from_rotations(rotations_from_quaternions(quats))
    assert round_trip == pytest.approx(Rotation.from_quat(quats).as_quat(canonical=True),
                                       abs=1e-14)
    for bad in ([0.0, 0.0, 0.0, 0.0], [np.nan, 0.0, 0.0, 1.0]):
        with pytest.raises(ValueError, match='norm'):
            rotations_from_quaternions(np.array(bad))


def test_rotation_vector_to_matrix_is_scipys_to_the_bit():
    rng = np.random.default_rng(5)
    # The tracker's noise (1-5 deg), the small-angle series (< 1e-3 rad), large turns.
    for scale in (np.radians(1.0), np.radians(5.0), 1e-4, 1.0, 3.0):
        for rotvec in rng.normal(0.0, scale, size=(2000, 3)):
            assert np.array_equal(rotation_from_rotvec(rotvec),
                                  Rotation.from_rotvec(rotvec).as_matrix()), rotvec
    assert np.array_equal(rotation_from_rotvec([0.0, 0.0, 0.0]), np.eye(3))
