"""
Unit quaternions (x, y, z, w) to and from rotation matrices, vectorized.

What ROS messages carry (geometry_msgs/Quaternion). scipy's Rotation does the same, but
importing scipy.spatial costs a node process about 0.6 s of start-up and each call some
100 us on a single pose; these are the same algorithms in plain Python per pose: the
matrix to quaternion conversion picks the best-conditioned of the four candidate formulas (Markley,
"Unit quaternion from rotation matrix", J. Guidance 31(2), 2008; scipy's method too) and
normalizes, so a matrix that is not quite orthonormal gets the nearby rotation's quaternion.
"""

from __future__ import annotations

import math

import numpy as np


def quaternion_from_rotation(m) -> tuple[float, float, float, float]:
    """
    Return the unit quaternion (x, y, z, w), canonical, of one rotation matrix.

    Canonical: w > 0, or w = 0 and the first non-zero of x, y, z positive (scipy's form).

    :param m: 3x3 nested sequence of floats (e.g. `matrix.tolist()`)
    """
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = m
    trace = m00 + m11 + m22
    # The largest of x, y, z or w carries the division (the best-conditioned formula).
    largest = max(m00, m11, m22, trace)
    if largest == trace:
        q = [m21 - m12, m02 - m20, m10 - m01, 1.0 + trace]
    elif largest == m00:
        q = [1.0 - trace + 2.0 * m00, m10 + m01, m20 + m02, m21 - m12]
    elif largest == m11:
        q = [m01 + m10, 1.0 - trace + 2.0 * m11, m21 + m12, m02 - m20]
    else:
        q = [m02 + m20, m12 + m21, 1.0 - trace + 2.0 * m22, m10 - m01]
    norm = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    x, y, z, w = (v / norm for v in q)
    lead = w if w != 0.0 else x if x != 0.0 else y if y != 0.0 else z
    return (-x, -y, -z, -w) if lead < 0.0 else (x, y, z, w)


def rotation_from_quaternion(x: float, y: float, z: float, w: float) -> list[list[float]]:
    """
    Return the rotation matrix (nested lists) of a quaternion (x, y, z, w), normalized first.

    A zero or non-finite quaternion raises ValueError.
    """
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    if not (math.isfinite(norm) and norm >= 1e-12):
        raise ValueError('quaternion with zero or non-finite norm')
    x, y, z, w = x / norm, y / norm, z / norm, w / norm
    return [[1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - z * w), 2.0 * (x * z + y * w)],
            [2.0 * (x * y + z * w), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - x * w)],
            [2.0 * (x * z - y * w), 2.0 * (y * z + x * w), 1.0 - 2.0 * (x * x + y * y)]]


def quaternions_from_rotations(rotations: np.ndarray) -> np.ndarray:
    """
    Return unit quaternions (x, y, z, w), canonical (w >= 0), for rotation matrices.

    :param rotations: shape (..., 3, 3)
    :returns: shape (..., 4)
    """
    rotations = np.asarray(rotations, dtype=float)
    # One scalar conversion per matrix: ROS messages carry a few poses, where numpy's
    # per-call overhead would dominate.
    quats = [quaternion_from_rotation(m) for m in rotations.reshape(-1, 3, 3).tolist()]
    return np.array(quats, dtype=float).reshape(rotations.shape[:-2] + (4,))


def rotations_from_quaternions(quaternions: np.ndarray) -> np.ndarray:
    """
    Return rotation matrices for quaternions (x, y, z, w), normalized first.

    :param quaternions: shape (..., 4); a zero or non-finite quaternion raises ValueError
    :returns: shape (..., 3, 3)
    """
    quaternions = np.asarray(quaternions, dtype=float)
    matrices = [rotation_from_quaternion(*q) for q in quaternions.reshape(-1, 4).tolist()]
    return np.array(matrices, dtype=float).reshape(quaternions.shape[:-1] + (3, 3))


def rotation_from_rotvec(rotvec) -> np.ndarray:
    """
    Return the rotation matrix of a rotation vector (axis times angle [rad]), (3, 3).

    scipy's from_rotvec(...).as_matrix() step by step (its small-angle series below 1e-3
    rad, its quaternion-to-matrix products), so the result is the same to the bit
    (test_quaternions.py checks it).
    """
    x, y, z = (float(c) for c in rotvec)
    angle = math.sqrt(x * x + y * y + z * z)
    if angle <= 1e-3:
        a2 = angle * angle
        scale = 0.5 - a2 / 48 + a2 * a2 / 3840
    else:
        scale = math.sin(angle / 2) / angle
    qx, qy, qz, qw = scale * x, scale * y, scale * z, math.cos(angle / 2)
    x2, y2, z2, w2 = qx * qx, qy * qy, qz * qz, qw * qw
    xy, zw, xz, yw, yz, xw = qx * qy, qz * qw, qx * qz, qy * qw, qy * qz, qx * qw
    return np.array([[x2 - y2 - z2 + w2, 2 * (xy - zw), 2 * (xz + yw)],
                     [2 * (xy + zw), -x2 + y2 - z2 + w2, 2 * (yz - xw)],
                     [2 * (xz - yw), 2 * (yz + xw), -x2 - y2 + z2 + w2]])
