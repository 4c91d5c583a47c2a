"""
Bevel-tip needle kinematics on SE(3).

The unicycle model of thesis chapter 3 (eqs. 3.12-3.16) and its geometric form of section 5.2:
a path is a chain of circular arcs C_i = (l, r, phi) (eqs. 5.5, 5.6), each reachable from the
previous tip frame when r >= 1/kappa0 and 0 <= theta <= 90 deg (eqs. 5.1-5.4, 5.7).

Conventions (docs/plan.md): a pose is a 4x4 homogeneous matrix of the tip frame in
`world`; its z axis is the needle tangent, and with a fixed bevel the tip bends toward its own
-y axis. Arcs are parameterized by curvature kappa = 1/r [1/m] so that a straight segment is
kappa = 0 with no special case. All functions broadcast over leading axes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TWO_PI = 2.0 * np.pi


def rot_x(angle: np.ndarray | float) -> np.ndarray:
    """Return rotation matrices about x, shape (..., 3, 3)."""
    a = np.asarray(angle, dtype=float)
    c, s = np.cos(a), np.sin(a)
    out = np.zeros(a.shape + (3, 3))
    out[..., 0, 0] = 1.0
    out[..., 1, 1] = c
    out[..., 1, 2] = -s
    out[..., 2, 1] = s
    out[..., 2, 2] = c
    return out


def rot_y(angle: np.ndarray | float) -> np.ndarray:
    """Return rotation matrices about y, shape (..., 3, 3)."""
    a = np.asarray(angle, dtype=float)
    c, s = np.cos(a), np.sin(a)
    out = np.zeros(a.shape + (3, 3))
    out[..., 1, 1] = 1.0
    out[..., 0, 0] = c
    out[..., 0, 2] = s
    out[..., 2, 0] = -s
    out[..., 2, 2] = c
    return out


def rot_z(angle: np.ndarray | float) -> np.ndarray:
    """Return rotation matrices about z, shape (..., 3, 3)."""
    a = np.asarray(angle, dtype=float)
    c, s = np.cos(a), np.sin(a)
    out = np.zeros(a.shape + (3, 3))
    out[..., 2, 2] = 1.0
    out[..., 0, 0] = c
    out[..., 0, 1] = -s
    out[..., 1, 0] = s
    out[..., 1, 1] = c
    return out


def make_pose(rotation: np.ndarray, position: np.ndarray) -> np.ndarray:
    """Assemble homogeneous matrices from rotations (..., 3, 3) and positions (..., 3)."""
    rotation = np.asarray(rotation, dtype=float)
    position = np.asarray(position, dtype=float)
    shape = np.broadcast_shapes(rotation.shape[:-2], position.shape[:-1])
    out = np.zeros(shape + (4, 4))
    out[..., :3, :3] = rotation
    out[..., :3, 3] = position
    out[..., 3, 3] = 1.0
    return out


def frame_from_direction(direction: np.ndarray, x_hint: np.ndarray | None = None) -> np.ndarray:
    """
    Return a rotation whose z axis is `direction`.

    :param direction: needle tangent, shape (3,); normalized here.
    :param x_hint: preferred x axis (projected to be orthogonal); world x by default, which
        keeps planar (x = 0) paths in the plane.
    """
    z = np.asarray(direction, dtype=float)
    z = z / np.linalg.norm(z)
    x = np.array([1.0, 0.0, 0.0]) if x_hint is None else np.asarray(x_hint, dtype=float)
    x = x - z * np.dot(x, z)
    if np.linalg.norm(x) < 1e-9:
        x = np.array([0.0, 1.0, 0.0]) - z * z[1]
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


def planar_rotation(heading: np.ndarray | float) -> np.ndarray:
    """
    Return tip rotations for 2D headings in the (y, z) plane, shape (..., 3, 3).

    :param heading: angle [rad] of the tip tangent from +z toward +y (thesis theta, Fig. 4.1).
    """
    # Rx(-heading) maps z to (0, sin heading, cos heading); the tip x axis stays world x.
    return rot_x(-np.asarray(heading, dtype=float))


def _sinc(theta: np.ndarray) -> np.ndarray:
    """sin(theta) / theta, stable at 0."""
    return np.sinc(theta / np.pi)


def _versinc(theta: np.ndarray) -> np.ndarray:
    """(1 - cos(theta)) / theta, stable at 0."""
    half = 0.5 * theta
    return half * np.sinc(half / np.pi) ** 2


def arc_local_position(s: np.ndarray, curvature: np.ndarray) -> np.ndarray:
    """
    Return tip positions after arc length `s` on a circle in the (unturned) tip frame.

    (0, -r (1 - cos theta), r sin theta) with theta = kappa s (eq. 5.5), written with
    stable sinc forms so that kappa = 0 is the straight line (0, 0, s).
    """
    s = np.asarray(s, dtype=float)
    theta = np.asarray(curvature, dtype=float) * s
    shape = theta.shape
    out = np.zeros(shape + (3,))
    out[..., 1] = -s * _versinc(theta)
    out[..., 2] = s * _sinc(theta)
    return out


def arc_transform(length: np.ndarray | float, curvature: np.ndarray | float,
                  phi: np.ndarray | float) -> np.ndarray:
    """
    Return G(l, r, phi) of eq. 5.5: turn the bevel by phi about z, then travel l on the arc.

    :param length: arc length l [m], shape (...)
    :param curvature: kappa = 1/r [1/m] (0 for straight), shape (...)
    :param phi: bevel rotation [rad], shape (...)
    :returns: shape (..., 4, 4)
    """
    length, curvature, phi = np.broadcast_arrays(
        np.asarray(length, dtype=float), np.asarray(curvature, dtype=float),
        np.asarray(phi, dtype=float))
    rz = rot_z(phi)
    rotation = rz @ rot_x(curvature * length)
    position = np.einsum('...ij,...j->...i', rz, arc_local_position(length, curvature))
    return make_pose(rotation, position)


def chain(start: np.ndarray, arcs: list[tuple[float, float, float]]) -> np.ndarray:
    """
    Return the tip poses after each arc of a chain, eq. 5.6.

    :param start: start pose (4, 4)
    :param arcs: (length [m], curvature [1/m], phi [rad]) triples
    :returns: shape (len(arcs), 4, 4)
    """
    poses = []
    pose = np.asarray(start, dtype=float)
    for length, curvature, phi in arcs:
        pose = pose @ arc_transform(length, curvature, phi)
        poses.append(pose)
    return np.array(poses).reshape(-1, 4, 4)


def arc_points(start: np.ndarray, length: np.ndarray, curvature: np.ndarray, phi: np.ndarray,
               n: int) -> np.ndarray:
    """
    Return `n` equally spaced positions along arcs (both ends included).

    :param start: start poses, shape (..., 4, 4)
    :param length: shape (...) [m]; curvature shape (...) [1/m]; phi shape (...) [rad]
    :returns: shape (..., n, 3) [m]
    """
    start = np.asarray(start, dtype=float)
    length = np.asarray(length, dtype=float)
    fractions = np.linspace(0.0, 1.0, n)
    s = length[..., None] * fractions
    local = arc_local_position(s, np.asarray(curvature, dtype=float)[..., None])
    turned = start[..., :3, :3] @ rot_z(phi)
    return start[..., None, :3, 3] + np.einsum('...ij,...nj->...ni', turned, local)


@dataclass(frozen=True)
class ArcToPoint:
    """
    The single arc from tip frames to points (eqs. 5.2-5.4), with its reachability parts.

    All fields have the broadcast shape of the inputs.
    """

    length: np.ndarray     # l = r theta [m] (chord length when straight)
    curvature: np.ndarray  # kappa = 1/r [1/m]
    phi: np.ndarray        # bevel rotation [rad]
    theta: np.ndarray      # turn of the tangent [rad]; negative when the point is behind


def arc_to_point(pose: np.ndarray, point: np.ndarray, planar: bool = False) -> ArcToPoint:
    """
    Solve for the unique arc (l, r, phi) that takes tip frames to points.

    Eqs. 5.2-5.4 with [x, y, z] = R^T (P - p): r = (x^2+y^2+z^2) / (2 sqrt(x^2+y^2)),
    theta = atan2(z, r - sqrt(x^2+y^2)), phi = atan2(x, -y). Written in curvature form,
    kappa = 2 rho / (rho^2 + z^2) and theta = atan2(kappa z, 1 - kappa rho), so the straight
    case needs no division by zero. In 2D (planar=True) the point and frame share the plane
    x = 0 and phi is snapped to 0 or pi (eqs. 4.1-4.2).

    :param pose: tip frames, shape (..., 4, 4)
    :param point: target positions, shape (..., 3); broadcast against `pose`
    """
    pose = np.asarray(pose, dtype=float)
    return arc_to_point_rp(pose[..., :3, :3], pose[..., :3, 3], point, planar)


def arc_to_point_rp(rotation: np.ndarray, position: np.ndarray, point: np.ndarray,
                    planar: bool = False) -> ArcToPoint:
    """Do `arc_to_point` with frames given as rotations (..., 3, 3) and positions (..., 3)."""
    delta = np.asarray(point, dtype=float) - position
    local = np.einsum('...ji,...j->...i', rotation, delta)
    x, y, z = local[..., 0], local[..., 1], local[..., 2]
    if planar:
        rho = np.abs(y)
        phi = np.where(y > 0.0, np.pi, 0.0)
    else:
        rho = np.hypot(x, y)
        phi = np.arctan2(x, -y)
    chord_sq = rho * rho + z * z
    with np.errstate(invalid='ignore', divide='ignore'):
        curvature = np.where(chord_sq > 0.0, 2.0 * rho / chord_sq, 0.0)
    theta = np.arctan2(curvature * z, 1.0 - curvature * rho)
    chord = np.sqrt(chord_sq)
    half = 0.5 * theta
    # l = c (theta/2) / sin(theta/2): arc length from chord c and central angle theta.
    length = chord / np.sinc(half / np.pi)
    return ArcToPoint(length=length, curvature=curvature, phi=phi, theta=theta)


def reachable(arc: ArcToPoint, kappa0: float, max_turn: float = 0.5 * np.pi,
              kappa_min: float = 0.0) -> np.ndarray:
    """
    Return the reachability test of eqs. 5.1 and 5.7 for solved arcs.

    r >= 1/kappa0 (kappa <= kappa0), 0 <= theta <= max_turn, and kappa >= kappa_min for the
    lower curvature bound of section 4.4.
    """
    tol = 1e-12
    return ((arc.curvature <= kappa0 * (1.0 + 1e-9) + tol)
            & (arc.curvature >= kappa_min * (1.0 - 1e-9) - tol)
            & (arc.theta >= -1e-12) & (arc.theta <= max_turn + 1e-12))


def tip_twist(v: float, omega: float, curvature: float) -> np.ndarray:
    """
    Return the body-frame twist matrix of eq. 3.13 (4x4).

    :param v: insertion speed [m/s]
    :param omega: rotation speed about the shaft [rad/s]
    :param curvature: natural curvature of the needle in this tissue [1/m]
    """
    return np.array([
        [0.0, -omega, 0.0, 0.0],
        [omega, 0.0, -v * curvature, 0.0],
        [0.0, v * curvature, 0.0, v],
        [0.0, 0.0, 0.0, 0.0],
    ])


def integrate_unicycle(pose: np.ndarray, v: float, omega: float, curvature: float,
                       duration: float) -> np.ndarray:
    """Return g(t) = g(0) exp(t V^b) for constant inputs (eq. 3.14)."""
    from scipy.linalg import expm  # here: scipy.linalg costs every node 0.2-0.5 s of start-up
    return np.asarray(pose, dtype=float) @ expm(duration * tip_twist(v, omega, curvature))


# --- Duty-cycled spinning (section 3.4.2, eqs. 3.15, 4.3) -------------------------------------

def duty_cycle_for_curvature(curvature: np.ndarray | float, kappa0: float) -> np.ndarray:
    """Return alpha with kappa = kappa0 (1 - alpha), clipped to [0, 1] (section 3.4)."""
    return np.clip(1.0 - np.asarray(curvature, dtype=float) / kappa0, 0.0, 1.0)


def curvature_for_duty_cycle(alpha: np.ndarray | float, kappa0: float) -> np.ndarray:
    """Return the path curvature kappa0 (1 - alpha) [1/m] that duty cycle alpha yields."""
    return kappa0 * (1.0 - np.clip(np.asarray(alpha, dtype=float), 0.0, 1.0))


@dataclass(frozen=True)
class Phase:
    """One constant-input phase of an interval: v [m/s] and omega [rad/s] for `duration` [s]."""

    duration: float
    v: float
    omega: float
    spinning: bool


def interval_profile(length: float, alpha: float, phi: float, duration: float,
                     periods: int = 4, spin_turns: int = 1, rotate_time: float = 0.0,
                     min_alpha: float = 1e-3) -> list[Phase]:
    """
    Return the v/omega profile of one interval (eqs. 3.15, 4.3, Fig. 4.3).

    The bevel first turns by phi (in `rotate_time`, 0 = instantaneous), then the interval is
    split into `periods` duty-cycle periods T = T_spin + T_ins. v = l / duration throughout;
    in T_spin = alpha T the shaft spins `spin_turns` full turns (omega_spin = 2 k pi / T_spin,
    so the bevel comes back to the same angle); in T_ins it is still.

    :param length: insertion length of the interval [m]
    :param alpha: duty-cycle factor in [0, 1]
    :param phi: bevel rotation at the start of the interval [rad]
    :param duration: interval length Delta [s]
    """
    if duration <= 0.0:
        raise ValueError('duration must be positive')
    phases: list[Phase] = []
    phi = float(np.arctan2(np.sin(phi), np.cos(phi)))
    if rotate_time > 0.0 and phi != 0.0:
        phases.append(Phase(rotate_time, 0.0, phi / rotate_time, False))
    elif phi != 0.0:
        phases.append(Phase(0.0, 0.0, phi, False))  # impulse: rotate by phi in zero time
    insert_time = duration - rotate_time
    v = length / insert_time
    alpha = float(np.clip(alpha, 0.0, 1.0))
    if alpha < min_alpha:
        return phases + [Phase(insert_time, v, 0.0, False)]
    if alpha > 1.0 - min_alpha:
        period = insert_time / periods
        omega = TWO_PI * spin_turns / period
        return phases + [Phase(insert_time, v, omega, True)]
    period = insert_time / periods
    t_spin = alpha * period
    omega = TWO_PI * spin_turns / t_spin
    for _ in range(periods):
        phases.append(Phase(t_spin, v, omega, True))
        phases.append(Phase(period - t_spin, v, 0.0, False))
    return phases


def execute_profile(pose: np.ndarray, phases: list[Phase], curvature: float) -> np.ndarray:
    """
    Integrate the duty-cycled model (eq. 3.16) over a profile exactly.

    :param pose: start pose (4, 4)
    :param curvature: the needle's natural curvature in the tissue [1/m]
    :returns: end pose (4, 4)
    """
    pose = np.asarray(pose, dtype=float)
    for phase in phases:
        if phase.duration == 0.0:
            pose = pose @ make_pose(rot_z(phase.omega), np.zeros(3))
        else:
            pose = integrate_unicycle(pose, phase.v, phase.omega, curvature, phase.duration)
    return pose
