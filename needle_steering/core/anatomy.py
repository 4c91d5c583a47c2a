"""
The true anatomy of a closed-loop run: target and obstacle motion, breathing, tissue push.

Truth side (docs/world.md): only the simulated hardware reads this module.

Motion. `linear` and `sinusoid` motions are the scene's (contracts/scene.md). With
`world.breathing`, a sinusoid varies cycle by cycle: its phase psi(t) runs from the scene's
`phase` at t = 0 and each cycle (psi from 2 pi k to 2 pi (k + 1)) lasts `period` f_k with
amplitude `amplitude` g_k, f_k and g_k log-normal with mean 1 and relative stds
`period_jitter` and `amplitude_jitter`. The offset is g_k amplitude sin(psi): cycles change at
sin(psi) = 0, so the motion stays continuous. Cycle factors come from
np.random.default_rng([seed, BREATHING_STREAM, j]) for motion j (targets, then obstacles, in
scene order), drawn cycle after cycle (period factor, then amplitude factor), so any query
order gives the same motion. Without jitter a motion is exactly the scene's.

Push (`world.deformation`). Quasi-static: the push is a function of the true tip pose at that
instant, so it grows as the tip advances and relaxes as it retracts, along the same law. With
P0 the target's unpushed position, p and z the tip position and axis, a = (P0 - p) . z its
distance ahead of the tip and d its distance from the axis line, a target with d < R
(`push_radius`) and the needle in the tissue is moved by u along z, with
c = target_push (1 - d / R) and

    u = clip(c (R - a) / (R + c), 0, c)

That is the rule of docs/world.md with the distance ahead taken to the pushed target (a + u):
u grows linearly from 0, when the pushed target is R ahead of the tip, to c, when the tip
touches it; it stays c while the tip is beyond it (the target is held on the needle) and
relaxes along the same law as the tip retracts. Obstacles are not pushed.
"""

from __future__ import annotations

import math

import numpy as np

from .scene import Motion, Obstacle, ObstacleSet, translated
from .world import BREATHING_STREAM, World

TWO_PI = 2.0 * np.pi
_CYCLE_BLOCK = 64  # cycles drawn at a time


def _lognormal_std(relative_std: float) -> float:
    """Return sigma of the log-normal factor with mean 1 and this relative std."""
    return math.sqrt(math.log1p(relative_std * relative_std))


class JitteredSinusoid:
    """A sinusoid motion whose period and amplitude change every cycle (module docstring)."""

    def __init__(self, motion: Motion, period_jitter: float, amplitude_jitter: float,
                 rng: np.random.Generator) -> None:
        """Create the motion; cycles are drawn from `rng` as far as they are asked for."""
        self._motion = motion
        self._rng = rng
        self._sp = _lognormal_std(period_jitter)
        self._sa = _lognormal_std(amplitude_jitter)
        self._k0 = math.floor(motion.phase / TWO_PI)
        self._starts = np.zeros(0)     # time each cycle starts [s] (the first: -inf)
        self._periods = np.zeros(0)    # [s]
        self._gains = np.zeros(0)
        self._end = -math.inf          # time the last drawn cycle ends [s]

    def _draw(self, count: int) -> None:
        factors = self._rng.standard_normal((count, 2))
        periods = self._motion.period * np.exp(self._sp * factors[:, 0] - 0.5 * self._sp ** 2)
        gains = np.exp(self._sa * factors[:, 1] - 0.5 * self._sa ** 2)
        starts = np.empty(count)
        end = self._end
        for i in range(count):
            if not np.isfinite(end):
                # The first cycle is under way at t = 0: it ends when psi reaches 2 pi (k0 + 1).
                left = (TWO_PI * (self._k0 + 1) - self._motion.phase) / TWO_PI
                starts[i] = -math.inf
                end = left * periods[i]
            else:
                starts[i] = end
                end = end + periods[i]
        self._starts = np.concatenate([self._starts, starts])
        self._periods = np.concatenate([self._periods, periods])
        self._gains = np.concatenate([self._gains, gains])
        self._end = end

    def offset(self, t: float | np.ndarray) -> np.ndarray:
        """Return the displacement at time(s) t [s]: (3,) for a scalar, else (n, 3) [m]."""
        t = np.asarray(t, dtype=float)
        latest = float(np.max(t)) if t.size else 0.0
        while self._end <= latest:
            self._draw(_CYCLE_BLOCK)
        k = np.searchsorted(self._starts, t, side='right') - 1
        k = np.maximum(k, 0)
        ends = np.where(k == 0, (TWO_PI * (self._k0 + 1) - self._motion.phase) / TWO_PI
                        * self._periods[0], self._starts[k] + self._periods[k])
        # psi runs 2 pi per cycle; at the cycle's end it is 2 pi (k0 + k + 1).
        psi = TWO_PI * (self._k0 + k + 1) - TWO_PI * (ends - t) / self._periods[k]
        return (self._gains[k] * np.sin(psi))[..., None] * self._motion.amplitude


class Anatomy:
    """The true targets and obstacles of a run at any time (module docstring)."""

    def __init__(self, world: World, seed: int = 0) -> None:
        """
        Create the anatomy of a world.

        :param world: the scene's world (core.world.World)
        :param seed: the run's seed (breathing cycles)
        """
        self._world = world
        self._targets = world.targets
        self._obstacles = world.obstacles
        breathing = world.breathing
        jitter = breathing.period_jitter > 0.0 or breathing.amplitude_jitter > 0.0

        def model(motion: Motion | None, j: int):
            if motion is None or motion.kind != 'sinusoid' or not jitter:
                return motion
            return JitteredSinusoid(motion, breathing.period_jitter, breathing.amplitude_jitter,
                                    np.random.default_rng([seed, BREATHING_STREAM, j]))

        n = len(self._targets)
        self._target_motion = [model(t.motion, j) for j, t in enumerate(self._targets)]
        self._obstacle_motion = [model(o.motion, n + j) for j, o in enumerate(self._obstacles)]
        self._rest = np.array([t.position for t in self._targets]).reshape(-1, 3)
        self._static_set = (ObstacleSet([o.at(0.0) for o in self._obstacles])
                            if all(o.motion is None for o in self._obstacles) else None)

    @property
    def target_count(self) -> int:
        """Number of targets."""
        return len(self._targets)

    def rest_target_positions(self, t: float | np.ndarray) -> np.ndarray:
        """
        Return the targets moved by their motion, not pushed: (n, 3) or (T, n, 3) [m].

        :param t: time(s) [s], scalar or (T,)
        """
        scalar = np.ndim(t) == 0
        stamps = np.atleast_1d(np.asarray(t, dtype=float))
        out = np.empty((stamps.size, len(self._targets), 3))
        for j, (target, motion) in enumerate(zip(self._targets, self._target_motion)):
            out[:, j] = target.position if motion is None else \
                target.position + motion.offset(stamps)
        return out[0] if scalar else out

    def target_positions(self, t: float | np.ndarray, tip_poses: np.ndarray | None = None,
                         in_tissue: np.ndarray | bool = True) -> np.ndarray:
        """
        Return the true targets: moved, then pushed by the needle (module docstring).

        :param t: time(s) [s], scalar or (T,)
        :param tip_poses: the true tip pose(s) at t, (4, 4) or (T, 4, 4); None: no push
        :param in_tissue: whether the needle is in the tissue at t, scalar or (T,)
        :returns: (n, 3) for a scalar t, else (T, n, 3) [m]
        """
        rest = self.rest_target_positions(t)
        push = self._world.deformation
        if tip_poses is None or push.target_push <= 0.0 or not len(self._targets):
            return rest
        scalar = rest.ndim == 2
        rest3 = rest[None] if scalar else rest
        poses = np.asarray(tip_poses, dtype=float).reshape(-1, 4, 4)
        p, z = poses[:, None, :3, 3], poses[:, None, :3, 2]
        r = rest3 - p
        ahead = np.einsum('tnk,tnk->tn', r, np.broadcast_to(z, r.shape))
        d = np.linalg.norm(r - ahead[..., None] * z, axis=-1)
        radius = push.push_radius
        c = push.target_push * np.clip(1.0 - d / radius, 0.0, None)
        u = np.clip(c * (radius - ahead) / (radius + c), 0.0, c)
        u = u * np.broadcast_to(np.asarray(in_tissue, dtype=float).reshape(-1, 1), u.shape)
        out = rest3 + u[..., None] * z
        return out[0] if scalar else out

    def obstacle_offsets(self, t: np.ndarray) -> np.ndarray:
        """Return each obstacle's displacement from its file position, (T, m, 3) [m]."""
        stamps = np.atleast_1d(np.asarray(t, dtype=float))
        out = np.zeros((stamps.size, len(self._obstacles), 3))
        for j, motion in enumerate(self._obstacle_motion):
            if motion is not None:
                out[:, j] = motion.offset(stamps)
        return out

    def obstacles_at(self, t: float) -> tuple[Obstacle, ...]:
        """Return the true obstacles at time t [s], as static snapshots."""
        out = []
        for obstacle, motion in zip(self._obstacles, self._obstacle_motion):
            if motion is None or isinstance(motion, Motion):
                out.append(obstacle.at(t))
            else:
                out.append(translated(obstacle, motion.offset(float(t))))
        return tuple(out)

    def obstacle_set(self, t: float) -> ObstacleSet:
        """Return the true obstacles at time t [s] as an ObstacleSet."""
        if self._static_set is not None:
            return self._static_set
        return ObstacleSet(self.obstacles_at(t))


class TrueClearance:
    """Signed distances of tip positions to the moving true obstacles (the world side)."""

    def __init__(self, world: World, anatomy: Anatomy) -> None:
        """Take the world's obstacles and the anatomy that moves them."""
        self._sets = [(ObstacleSet([o.at(0.0)]), o.motion is not None) for o in world.obstacles]
        self._anatomy = anatomy
        self._at_zero = anatomy.obstacle_offsets(np.zeros(1))[0]
        self.names = tuple(o.name for o in world.obstacles)

    def distances(self, stamps: np.ndarray, points: np.ndarray) -> np.ndarray:
        """
        Return the distance of each tip position to each obstacle, (n, m) [m] (< 0 inside).

        :param stamps: (n,) [s]
        :param points: (n, 3) [m], the tip at each stamp
        """
        points = np.asarray(points, dtype=float).reshape(-1, 3)
        out = np.empty((len(points), len(self._sets)))
        offsets = self._anatomy.obstacle_offsets(stamps) if self._sets else None
        for j, (obstacles, moving) in enumerate(self._sets):
            # Distance to an obstacle moved by m(t) is the distance of p - m(t) to it at 0.
            shifted = points if not moving else points - (offsets[:, j] - self._at_zero[j])
            out[:, j] = obstacles.distance(shifted)
        return out
