"""
Simulated ultrasound needle-tip tracker (thesis 5.1.1, [99]).

The thesis fabricates the tracked tip pose from the model's nominal pose and random values,
at the tracker's 25 Hz. Here a measurement is the true pose with Gaussian position noise per
axis and a small random rotation (axis-angle, Gaussian per axis) applied in the tip frame;
targets and obstacle centres get Gaussian noise of their own. The random generator is
passed in, so runs are reproducible.

Truth side (docs/world.md, `world.tracker`): the noise is the actual one, not the datasheet's.
A 5-DOF tracker (electromagnetic, ultrasound needle tracking) sees the tip position and the
needle axis but not the roll about it: the orientation it reports is the minimal rotation
taking world +z onto the measured axis (the z column of the noisy 6-DOF orientation), so its
roll carries nothing of the bevel. A sample taken at t keeps the stamp t and is delivered at
t + latency_s; a fraction dropout_rate of the samples is never delivered. `sample()` draws in a
fixed order, the same in the in-process loop and the tracker node: tip (position, then
orientation), one vector per obstacle, the targets, then one uniform of the dropout generator
(a sample is measured whether or not it is dropped, so a dropout changes no other sample).
"""

from __future__ import annotations

from dataclasses import dataclass
import math

import numpy as np
from scipy.spatial.transform import Rotation

from .scene import Obstacle

# Tracked orientations when the scene gives position noise only: an ultrasound tracker infers
# the tip frame from the needle's shape (1 deg per rotation-vector axis; core.closed_loop).
DEFAULT_ORIENTATION_NOISE = math.radians(1.0)  # [rad]


@dataclass(frozen=True)
class TrackerConfig:
    """
    Tracker rate and noise.

    :ivar rate_hz: sample rate [Hz]
    :ivar position_noise: tip position noise, standard deviation per axis [m]
    :ivar orientation_noise: tip orientation noise, standard deviation per rotation-vector
        axis [rad]
    :ivar target_noise: target / obstacle position noise per axis [m]; None uses
        `position_noise`
    :ivar dof: 6 (full pose) or 5 (position and axis: the roll is not observed)
    :ivar latency_s: delivery delay of every sample [s]
    :ivar dropout_rate: fraction of samples never delivered
    """

    rate_hz: float = 25.0
    position_noise: float = 0.0
    orientation_noise: float = 0.0
    target_noise: float | None = None
    dof: int = 6
    latency_s: float = 0.0
    dropout_rate: float = 0.0

    def __post_init__(self) -> None:
        """Refuse a non-positive rate, negative noise or latency, a bad dof or dropout rate."""
        if not (self.rate_hz > 0.0 and math.isfinite(self.rate_hz)):
            raise ValueError(f'rate_hz must be positive, got {self.rate_hz}')
        if self.dof not in (5, 6):
            raise ValueError(f'dof must be 5 or 6, got {self.dof}')
        if not (self.latency_s >= 0.0 and math.isfinite(self.latency_s)):
            raise ValueError(f'latency_s must be finite and >= 0, got {self.latency_s}')
        if not 0.0 <= self.dropout_rate < 1.0:
            raise ValueError(f'dropout_rate must be in [0, 1), got {self.dropout_rate}')
        noises = [self.position_noise, self.orientation_noise]
        if self.target_noise is not None:
            noises.append(self.target_noise)
        if not all(n >= 0.0 and math.isfinite(n) for n in noises):
            raise ValueError('noise standard deviations must be finite and >= 0')


@dataclass(frozen=True, eq=False)
class TrackerSample:
    """
    One tracker sample: what was measured at `stamp` and when it arrives.

    :ivar stamp: acquisition time [s] (the stamp it carries)
    :ivar delivery: when it is delivered [s], stamp + latency
    :ivar tip: (4, 4) measured tip pose
    :ivar targets: (n, 3) measured target positions [m]
    :ivar obstacles: the obstacles as measured
    :ivar dropped: whether it never arrives
    """

    stamp: float
    delivery: float
    tip: np.ndarray
    targets: np.ndarray
    obstacles: tuple
    dropped: bool


def axis_rotation(axis: np.ndarray) -> np.ndarray:
    """
    Return the minimal rotation taking world +z onto `axis` (what a 5-DOF tracker reports).

    :param axis: (3,) direction, normalized here
    :returns: (3, 3); for -z, the half turn about world x
    """
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a)
    c = float(a[2])
    if c < -1.0 + 1e-12:
        return np.diag([1.0, -1.0, -1.0])
    v = np.array([-a[1], a[0], 0.0])  # z x a
    vx = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


def _rotvec_matrices(rotvec: np.ndarray) -> np.ndarray:
    """
    Return the rotation matrices (k, 3, 3) of rotation vectors (k, 3), as scipy's Rotation.

    One vector (the tracker node's sample at every tick) in floats: the operations of scipy's
    from_rotvec and as_matrix in their order, so the same bits (test_tracker), 10x faster.
    """
    if len(rotvec) != 1:
        return Rotation.from_rotvec(rotvec).as_matrix()
    x, y, z = rotvec[0].tolist()
    angle = math.sqrt(x * x + y * y + z * z)
    if angle <= 1e-3:  # scipy's Taylor series of sin(angle / 2) / angle
        angle2 = angle * angle
        scale = 0.5 - angle2 / 48.0 + angle2 * angle2 / 3840.0
    else:
        scale = math.sin(angle / 2.0) / angle
    x, y, z, w = scale * x, scale * y, scale * z, math.cos(angle / 2.0)
    x2, y2, z2, w2 = x * x, y * y, z * z, w * w
    xy, zw, xz, yw, yz, xw = x * y, z * w, x * z, y * w, y * z, x * w
    return np.array([[[x2 - y2 - z2 + w2, 2.0 * (xy - zw), 2.0 * (xz + yw)],
                      [2.0 * (xy + zw), -x2 + y2 - z2 + w2, 2.0 * (yz - xw)],
                      [2.0 * (xz - yw), 2.0 * (yz + xw), -x2 - y2 + z2 + w2]]])


def _nearest_rotation(matrix: np.ndarray) -> np.ndarray:
    """
    Return the rotation closest to `matrix` in the Frobenius norm (polar decomposition).

    :param matrix: (3, 3), or (k, 3, 3) for k at once
    """
    u, _, vt = np.linalg.svd(matrix)
    flip = np.linalg.det(u @ vt) < 0.0
    u[..., :, -1] = np.where(flip[..., None], -u[..., :, -1], u[..., :, -1])
    return u @ vt


class UltrasoundTracker:
    """Turn true poses and positions into noisy tracker measurements."""

    def __init__(self, config: TrackerConfig, rng: np.random.Generator,
                 dropout_rng: np.random.Generator | None = None) -> None:
        """
        Create a tracker.

        :param config: rate and noise
        :param rng: the source of all noise
        :param dropout_rng: the source of dropouts (one uniform per sample); None: a fixed
            default_rng(0) (only matters with a dropout rate)
        """
        self._config = config
        self._rng = rng
        self._dropout_rng = np.random.default_rng(0) if dropout_rng is None else dropout_rng
        self._target_noise = (config.position_noise if config.target_noise is None
                              else config.target_noise)
        self._layouts: dict[tuple[int, int], tuple[list[int], np.ndarray]] = {}

    @property
    def config(self) -> TrackerConfig:
        """The tracker's configuration."""
        return self._config

    def measure_tip(self, true_pose: np.ndarray) -> np.ndarray:
        """
        Return one noisy measurement of the tip pose.

        :param true_pose: (4, 4) tip frame in `world`
        :returns: (4, 4) pose; its rotation is orthonormal with determinant 1, and with zero
            noise it equals `true_pose` (6 DOF) or has its axis (5 DOF)
        """
        pose = np.array(true_pose, dtype=float)
        if pose.shape != (4, 4):
            raise ValueError(f'expected a (4, 4) pose, got shape {pose.shape}')
        config = self._config
        position = (self._rng.normal(0.0, config.position_noise, (1, 3))
                    if config.position_noise > 0.0 else None)
        rotvec = (self._rng.normal(0.0, config.orientation_noise, (1, 3))
                  if config.orientation_noise > 0.0 else None)
        return self._perturbed(pose[None], position, rotvec)[0]

    def _perturbed(self, poses: np.ndarray, position: np.ndarray | None,
                   rotvec: np.ndarray | None) -> np.ndarray:
        """
        Return the tip poses (k, 4, 4) measured with the given noise draws.

        :param position: (k, 3) position noise [m], None: none
        :param rotvec: (k, 3) orientation noise (rotation vectors in the tip frame) [rad],
            None: none
        """
        poses = poses.copy()
        if position is not None:
            poses[:, :3, 3] += position
        if rotvec is not None:
            # Perturb in the tip frame, then project back onto SO(3) against round-off.
            poses[:, :3, :3] = _nearest_rotation(poses[:, :3, :3] @ _rotvec_matrices(rotvec))
        if self._config.dof == 5:
            for pose in poses:
                pose[:3, :3] = axis_rotation(pose[:3, 2])
        return poses

    def sample(self, stamp: float, true_pose: np.ndarray, true_obstacles: tuple,
               true_targets: np.ndarray) -> TrackerSample:
        """
        Measure everything at `stamp`, in the draw order of the module docstring.

        :param stamp: acquisition time [s]
        :param true_pose: (4, 4) true tip pose at stamp
        :param true_obstacles: the true obstacles at stamp (snapshots)
        :param true_targets: (n, 3) true target positions at stamp [m]
        """
        return self.sample_many([stamp], [true_pose], [true_obstacles], [true_targets])[0]

    def sample_many(self, stamps, true_poses, true_obstacles, true_targets
                    ) -> list[TrackerSample]:
        """
        Measure everything at each of the stamps: `sample` at each in turn, at once.

        The draws are those of `sample` one stamp after the other (a generator's normals come
        one after the other whatever the size of the call), so the samples are the same to
        the bit; the rotations of all stamps are computed together.

        :param stamps: (k,) acquisition times [s]
        :param true_poses: (k, 4, 4) true tip poses
        :param true_obstacles: k tuples: the true obstacles at each stamp (snapshots)
        :param true_targets: (k, n, 3) true target positions [m]
        """
        k = len(stamps)
        if k == 0:
            return []
        poses = np.array(true_poses, dtype=float)
        if poses.shape != (k, 4, 4):
            raise ValueError(f'expected {k} (4, 4) poses, got shape {poses.shape}')
        targets = np.array(true_targets, dtype=float)
        if len(targets) != k or targets.shape[-1:] != (3,):
            raise ValueError(f'expected {k} (..., 3) positions, got shape {targets.shape}')
        obstacles = [tuple(o) for o in true_obstacles]
        m = len(obstacles[0])
        config = self._config
        widths, sigmas = self._layout(m, targets[0].size)
        noise = self._rng.standard_normal((k, sigmas.size)) * sigmas
        bounds = np.cumsum([0] + widths).tolist()
        draws = [noise[:, a:b] for a, b in zip(bounds, bounds[1:])]
        tips = self._perturbed(poses, draws[0] if widths[0] else None,
                               draws[1] if widths[1] else None)
        if widths[3]:
            targets += draws[3].reshape(targets.shape)
        moved = np.zeros((k, m, 3))
        if widths[2]:
            moved += draws[2].reshape(moved.shape)
        dropped = self._dropout_rng.random(k) < config.dropout_rate
        return [TrackerSample(float(stamp), float(stamp) + config.latency_s, tips[i],
                              targets[i], self._moved(obstacles[i], moved[i]), bool(dropped[i]))
                for i, stamp in enumerate(stamps)]

    def _layout(self, m: int, n: int) -> tuple[list[int], np.ndarray]:
        """
        Return the widths of one stamp's draws and their standard deviations.

        Per stamp: tip position, tip orientation, the m obstacles, the n target coordinates
        (the module docstring); kept per (m, n), as a node samples one stamp at a time.
        """
        layout = self._layouts.get((m, n))
        if layout is None:
            config = self._config
            widths = [3 if config.position_noise > 0.0 else 0,
                      3 if config.orientation_noise > 0.0 else 0,
                      3 * m if self._target_noise > 0.0 else 0,
                      n if self._target_noise > 0.0 else 0]
            sigmas = np.repeat([config.position_noise, config.orientation_noise,
                                self._target_noise, self._target_noise], widths)
            layout = self._layouts[(m, n)] = (widths, sigmas)
        return layout

    def measure_points(self, true_positions: np.ndarray) -> np.ndarray:
        """
        Return noisy measurements of targets or obstacle centres.

        :param true_positions: (n, 3) positions [m] (any (..., 3) shape)
        :returns: same shape, plus N(0, target_noise) per axis
        """
        positions = np.array(true_positions, dtype=float)
        if positions.shape[-1:] != (3,):
            raise ValueError(f'expected (..., 3) positions, got shape {positions.shape}')
        if self._target_noise > 0.0:
            positions += self._rng.normal(0.0, self._target_noise, positions.shape)
        return positions

    def measure_obstacles(self, obstacles: tuple[Obstacle, ...]) -> tuple[Obstacle, ...]:
        """
        Return the obstacles as measured: each moved by one measure_points draw.

        Polygons (2D scenes, the (y, z) plane) move in y and z only.

        :param obstacles: the obstacles at the sample time (Obstacle.at)
        """
        if not obstacles:
            return ()
        return self._moved(obstacles, self.measure_points(np.zeros((len(obstacles), 3))))

    @staticmethod
    def _moved(obstacles: tuple[Obstacle, ...], noise: np.ndarray) -> tuple[Obstacle, ...]:
        """Return the obstacles moved by their noise (m, 3) [m] (polygons in y and z)."""
        out = []
        for obstacle, delta in zip(obstacles, noise):
            if obstacle.kind == 'polygon':
                delta = np.array([0.0, delta[1], delta[2]])
            out.append(Obstacle(
                obstacle.name, obstacle.kind,
                box_min=None if obstacle.box_min is None else obstacle.box_min + delta,
                box_max=None if obstacle.box_max is None else obstacle.box_max + delta,
                center=None if obstacle.center is None else obstacle.center + delta,
                radius=obstacle.radius,
                vertices=None if obstacle.vertices is None else obstacle.vertices + delta[1:]))
        return tuple(out)

    def skip_samples(self, count: int, n_obstacles: int, n_targets: int) -> np.ndarray:
        """
        Draw and discard the noise and dropouts of `count` samples, in the order of `sample`.

        A tracker restarted in the middle of a run calls this with the number of samples
        taken before it came back, so every later sample gets the noise it would have had.
        The draws are those of measure_tip, measure_obstacles, measure_points and the
        dropout uniform, in order.

        :returns: (count,) bool: which of them were dropped
        """
        config, rng = self._config, self._rng
        dropped = np.zeros(max(int(count), 0), dtype=bool)
        for k in range(len(dropped)):
            if config.position_noise > 0.0:
                rng.normal(0.0, config.position_noise, 3)
            if config.orientation_noise > 0.0:
                rng.normal(0.0, config.orientation_noise, 3)
            if self._target_noise > 0.0:
                if n_obstacles:
                    rng.normal(0.0, self._target_noise, (n_obstacles, 3))
                rng.normal(0.0, self._target_noise, (n_targets, 3))
            dropped[k] = self._dropout_rng.random() < config.dropout_rate
        return dropped

    def sample_times(self, t0: float, t1: float) -> np.ndarray:
        """
        Return the tracker's sample stamps in [t0, t1).

        Stamps are k / rate_hz for integers k, computed from k so they never drift.

        :param t0: start [s]
        :param t1: end [s], excluded
        :returns: (m,) stamps [s], increasing
        """
        rate = self._config.rate_hz
        first = math.ceil(t0 * rate)
        # Correct the float products at the edges: the test is on k / rate itself.
        while (first - 1) / rate >= t0:
            first -= 1
        while first / rate < t0:
            first += 1
        last = math.ceil(t1 * rate)
        while (last - 1) / rate >= t1:
            last -= 1
        while last / rate < t1:
            last += 1
        return np.arange(first, max(last, first)) / rate
