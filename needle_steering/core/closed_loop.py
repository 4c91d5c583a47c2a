"""
The closed loop of thesis Fig. 5.1 in one process, on simulated time (Monte Carlo runs).

    NeedleInTissue --true poses--> UltrasoundTracker --tracked poses--> CurvatureEstimator
          ^                                 |                               | kappa_max
          |                                 +--tracked anatomy--+           v
          +------------ IntervalCommand <----------- ReplanningProcedure <--+

Interval k runs [k Delta, (k + 1) Delta]. At its start the procedure is given the newest
tracked data and the command in flight (planned in k - 1) and returns the command for k + 1;
the device executes the command in flight while the tracker samples the truth at its rate;
the samples of (k Delta, (k + 1) Delta] are taken during interval k (the one at its end shows
the pose before the next interval's bevel rotation). The curvature estimator closes an
estimation interval with the duty cycle and bevel rotation the device reports having applied.
Nothing sleeps: time is the loop's counter. Every random source is a generator derived from
the seed (np.random.default_rng([seed, k])), so a seed gives the same run.

Tracker orientation noise: the scenes give position noise only; tracked orientations get
`orientation_noise` (default 1 deg per rotation-vector axis, an ultrasound tracker infers the
tip frame from the needle's shape), unless the scene's tracking sets orientation_noise_deg.
Targets and obstacles are measured with the tracker's position noise at every sample, in this
order: tip, then one noise vector per obstacle (an obstacle moves as a whole), then targets.

The curvature estimator fits duty-cycle intervals of about one second (appendix B: 25 tracked
positions). With Delta < 1 s, consecutive insertion intervals are grouped into one estimation
interval of round(1 s / Delta) intervals, with their length-weighted mean duty cycle and the
sum of their bevel rotations (phi is small while the plan is followed). A retraction or hold
ends the chain of arcs the estimator fits: it restarts its window from its current estimate.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
import math

import numpy as np

from .curvature_estimator import CurvatureEstimator
from .datatypes import AnatomyMeasurement, AppliedInterval, Event, IntervalCommand, TipMeasurement
from .needle_sim import NeedleInTissue
from .procedure import ProcedureConfig, ReplanningProcedure
from .scene import ObstacleSet
from .tracker import TrackerConfig, UltrasoundTracker

DEFAULT_ORIENTATION_NOISE = math.radians(1.0)   # [rad], see the module docstring
_EPS_T = 1e-9


@dataclass
class RunRecord:
    """
    Everything one closed-loop run did, for reports and plots (docs/topics.md).

    :ivar stamps: (T,) tracker sample times [s], from 0
    :ivar true_tip: (T, 4, 4) true tip pose at each stamp
    :ivar measured_tip: (T, 4, 4) tracked tip pose at each stamp
    :ivar true_targets: (T, n, 3) true target positions at each stamp [m]
    :ivar target_names: scene order
    :ivar events: the procedure's events in order (target_reached, target_unreachable,
        procedure_done, entry_aim)
    :ivar commands: every command the procedure issued
    :ivar applied: every interval the device executed
    :ivar kappa_estimate: (K, 2) [interval start stamp [s], kappa_max estimate [1/m] handed
        to the procedure then], one row per executed insertion interval
    :ivar kappa_true: (K, 2) [the same stamps, the true natural curvature drawn for that
        interval [1/m]]
    :ivar replan_latency_s: (U,) wall time of each procedure update [s]
    :ivar min_obstacle_clearance: smallest distance of the true tip to a true obstacle
        surface over the stamps [m], negative inside, inf without obstacles
    :ivar insertion_length: true forward length cut [m]
    :ivar duration_s: simulated time when the procedure finished (or stopped) [s]
    :ivar path_points: (N, 3) true needle path for plots [m], each run of insertions one
        polyline, polylines separated by a row of NaN
    :ivar retraction_states: (m, 3) true tip positions where a retraction ended and a
        reinsertion began [m]
    """

    scene: str
    strategy: str
    seed: int
    delta: float
    stamps: np.ndarray
    true_tip: np.ndarray
    measured_tip: np.ndarray
    true_targets: np.ndarray
    target_names: list[str]
    events: list[Event]
    commands: list[IntervalCommand]
    applied: list[AppliedInterval]
    kappa_estimate: np.ndarray
    kappa_true: np.ndarray
    replan_latency_s: np.ndarray
    min_obstacle_clearance: float
    insertion_length: float
    duration_s: float
    path_points: np.ndarray
    retraction_states: np.ndarray


def targeting_errors(record: RunRecord) -> dict[str, float]:
    """
    Return the targeting error of each reached target (docs/topics.md).

    The distance between the true tip and the true target at the tracker sample nearest to
    the target_reached stamp.

    :returns: target name -> error [m]
    """
    out = {}
    index = {name: i for i, name in enumerate(record.target_names)}
    for event in record.events:
        if event.event != 'target_reached':
            continue
        k = int(np.argmin(np.abs(record.stamps - event.stamp)))
        j = index[event.target]
        out[event.target] = float(np.linalg.norm(record.true_tip[k, :3, 3]
                                                 - record.true_targets[k, j]))
    return out


def _target_positions(scene, stamps: np.ndarray) -> np.ndarray:
    """Return the true target positions at stamps, (T, n, 3) [m]."""
    out = np.empty((stamps.size, len(scene.targets), 3))
    for j, target in enumerate(scene.targets):
        out[:, j] = target.position if target.motion is None else \
            target.position + target.motion.offset(stamps)
    return out


class _Clearance:
    """Smallest signed distance of tip positions to the moving true obstacles."""

    def __init__(self, scene) -> None:
        self._sets = [(ObstacleSet([o.at(0.0)]), o.motion) for o in scene.obstacles]
        self.value = math.inf

    def add(self, stamps: np.ndarray, points: np.ndarray) -> None:
        """Take tip positions (n, 3) [m] at stamps (n,) [s] into the minimum."""
        for obstacles, motion in self._sets:
            # Distance to an obstacle moved by m(t) is the distance of p - m(t) to it at 0.
            shifted = points if motion is None else points - (motion.offset(stamps)
                                                              - motion.offset(0.0))
            self.value = min(self.value, float(obstacles.distance(shifted).min()))


def run_closed_loop(scene, strategy: str = 'multi', seed: int = 0, delta: float = 1.0,
                    max_time: float | None = None, config: ProcedureConfig | None = None,
                    budget_s: float | None = None, orientation_noise: float | None = None,
                    estimator_interval_s: float = 1.0, max_depth: float | None = None,
                    max_speed: float = 0.02, estimator_options: dict | None = None) -> RunRecord:
    """
    Run one closed-loop procedure on simulated time and record it.

    :param scene: a core.scene.Scene
    :param strategy: 'multi' or 'sequential'
    :param seed: the run's seed (tissue, tracker and planner generators derive from it)
    :param delta: interval Delta [s]
    :param max_time: stop after this simulated time [s]; None: 600 s
    :param config: the procedure's parameters
    :param budget_s: ST-IRRT time budget per interval [s]; None: no time limit, the planners'
        iteration limits bound the work, so that a seed gives the same run on any machine
        (the latencies recorded show whether it would keep a real-time deadline); a budget
        emulates the deadline and makes the run depend on the machine's speed
    :param orientation_noise: tracked orientation noise [rad]; None: the scene's, or 1 deg
    :param estimator_interval_s: length of a curvature-estimation interval [s]
    :param max_depth: the device's largest insertion depth [m]; None: no limit
    :param max_speed: the device's largest speed [m/s]
    :param estimator_options: keyword arguments of the CurvatureEstimator (window, noises)
    """
    max_time = 600.0 if max_time is None else float(max_time)
    tracking = scene.tracking
    if orientation_noise is None:
        orientation_noise = tracking.orientation_noise or DEFAULT_ORIENTATION_NOISE
    cfg = ProcedureConfig() if config is None else config
    if cfg.position_noise is None:
        cfg = replace(cfg, position_noise=tracking.position_noise)
    sim = NeedleInTissue(scene, np.random.default_rng([seed, 0]), max_depth, max_speed)
    tracker = UltrasoundTracker(TrackerConfig(tracking.rate_hz, tracking.position_noise,
                                              orientation_noise),
                                np.random.default_rng([seed, 1]))
    procedure = ReplanningProcedure(scene, strategy, np.random.default_rng([seed, 2]), delta,
                                    math.inf if budget_s is None else budget_s, cfg)
    estimator = CurvatureEstimator(scene.kappa0, position_noise=tracking.position_noise or None,
                                   interval=estimator_interval_s, **(estimator_options or {}))
    group = max(1, int(round(estimator_interval_s / delta)))

    stamps, true_tip, measured_tip, true_targets = [], [], [], []
    clearance = _Clearance(scene)
    events: list[Event] = []
    commands: list[IntervalCommand] = []
    applied: list[AppliedInterval] = []
    kappa_estimate, kappa_true, retraction_states = [], [], []
    latest_tip: TipMeasurement | None = None
    latest_anatomy: AnatomyMeasurement | None = None
    pending: list[AppliedInterval] = []     # insertion intervals of the open estimation group
    chain_broken = False

    def sample(t_values: np.ndarray) -> list[tuple[float, np.ndarray]]:
        """Track the truth at the stamps; return the tracked (stamp, position) pairs."""
        nonlocal latest_tip, latest_anatomy
        if t_values.size == 0:
            return []
        poses = sim.pose_at(t_values)
        clearance.add(t_values, poses[:, :3, 3])
        all_targets = _target_positions(scene, t_values)
        for t, pose, targets in zip(t_values, poses, all_targets):
            t = float(t)
            measured = tracker.measure_tip(pose)
            obstacles = tracker.measure_obstacles(tuple(o.at(t) for o in scene.obstacles))
            anatomy = AnatomyMeasurement(t, tracker.measure_points(targets), obstacles)
            latest_tip = TipMeasurement(t, measured)
            latest_anatomy = anatomy
            procedure.observe_tip(latest_tip)
            procedure.observe_anatomy(anatomy)
            stamps.append(t)
            true_tip.append(pose)
            measured_tip.append(measured)
            true_targets.append(targets)
        return [(s, p[:3, 3]) for s, p in zip(stamps[-t_values.size:],
                                              measured_tip[-t_values.size:])]

    def close_group(end: float) -> None:
        """End an estimation interval: the group's mean duty cycle, its summed rotations."""
        if not pending:
            return
        lengths = np.array([a.length for a in pending])
        alphas = np.array([a.alpha for a in pending])
        alpha = float(np.average(alphas, weights=lengths)) if lengths.sum() > 0.0 else 1.0
        estimator.close_interval(end, alpha, float(sum(a.phi for a in pending)))
        pending.clear()

    sample(np.array([0.0]))
    in_flight: IntervalCommand | None = None
    aim: np.ndarray | None = None
    previous_kind = 'hold'
    k = 0
    t = 0.0
    while t < max_time - _EPS_T:
        kappa = estimator.estimate.kappa
        command, step_events = procedure.update(t, latest_tip, latest_anatomy, kappa,
                                                in_flight)
        events.extend(step_events)
        commands.append(command)
        if procedure.done:
            break
        # The device executes the command in flight during [t, t + Delta].
        if aim is not None:
            sim.aim(aim)
            aim = None
        if in_flight is None:
            in_flight = IntervalCommand(t, delta, 'hold', seq=-1)
        depth_before = sim.depth
        result = sim.execute(in_flight)
        applied.append(result)
        if result.kind == 'insert':
            if previous_kind == 'retract' and depth_before > 0.0:
                retraction_states.append(sim.pose_at(t)[:3, 3])
            kappa_estimate.append((t, kappa))
            kappa_true.append((t, float(sim.true_kappa_history[-1, 1])))
        t_end = (k + 1) * delta
        every = tracker.sample_times(t, t_end + 0.5 / tracking.rate_hz)
        positions = sample(every[(every > t + _EPS_T) & (every <= t_end + _EPS_T)])
        # Curvature estimation over insertion intervals only (a chain of arcs).
        if result.kind == 'insert':
            if chain_broken:
                estimate = estimator.estimate
                estimator.reset(estimate.kappa, math.sqrt(estimate.variance))
                chain_broken = False
            for s, position in positions:
                estimator.add_position(s, position)
            pending.append(result)
            if len(pending) >= group:
                close_group(t_end)
        else:
            close_group(t)
            chain_broken = True
        previous_kind = result.kind if result.kind != 'hold' else previous_kind
        for event in step_events:
            if event.event == 'entry_aim':
                aim = np.array(event.extra['rotation'], dtype=float)
        in_flight = command
        k += 1
        t = k * delta

    return RunRecord(
        scene=scene.name, strategy=strategy, seed=seed, delta=float(delta),
        stamps=np.array(stamps), true_tip=np.array(true_tip),
        measured_tip=np.array(measured_tip), true_targets=np.array(true_targets),
        target_names=scene.target_names(), events=events, commands=commands, applied=applied,
        kappa_estimate=np.array(kappa_estimate, dtype=float).reshape(-1, 2),
        kappa_true=np.array(kappa_true, dtype=float).reshape(-1, 2),
        replan_latency_s=np.array(procedure.replan_latencies),
        min_obstacle_clearance=clearance.value, insertion_length=sim.insertion_length,
        duration_s=float(t), path_points=sim.path_points(),
        retraction_states=np.array(retraction_states, dtype=float).reshape(-1, 3))
