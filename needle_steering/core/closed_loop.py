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
the seed (np.random.default_rng([seed, k]), streams in core.world), so a seed gives the same run.

The two sides (docs/world.md). The truth objects (NeedleInTissue, its Anatomy, the tracker) get
the whole scene and its world; the controllers (ReplanningProcedure, CurvatureEstimator) get
`scene.preoperative()` only: no motion, no tissue, the tracker's datasheet noise, no world.
Tracker samples reach the controllers at their delivery time (acquisition stamp + the world's
latency, stamps kept) and dropped samples never: at a boundary t the procedure has observed
every sample delivered by t, and the estimator closes an interval with the positions of it
delivered by its end (a later one is late for it, as in the estimator node).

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

from dataclasses import dataclass, field, replace
import math

import numpy as np

from .anatomy import Anatomy, TrueClearance
from .commands import entry_aim
from .curvature_estimator import CurvatureEstimator
from .datatypes import AnatomyMeasurement, AppliedInterval, Event, IntervalCommand, TipMeasurement
from .needle_sim import NeedleInTissue
from .procedure import ProcedureConfig, ReplanningProcedure
from .tracker import (DEFAULT_ORIENTATION_NOISE, TrackerConfig,  # noqa: F401 (re-exported)
                      TrackerSample, UltrasoundTracker)
from .world import DROPOUT_STREAM, PLANNER_STREAM, TISSUE_STREAM, TRACKER_STREAM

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
        procedure_done, entry_aim) and the device's entry_set / entry_refused (where each
        insertion from the entry starts: at the boundary the aim is applied)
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
    :ivar dropped: (T,) whether each tracker sample was dropped (never delivered)
    :ivar world: the world preset of the run (core.world)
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
    dropped: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    world: str = 'ideal'

    @property
    def retries(self) -> int:
        """Return the number of target_missed events (approaches that ended off target)."""
        return sum(1 for event in self.events if event.event == 'target_missed')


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


class _Clearance:
    """Smallest signed distance of tip positions to the moving true obstacles."""

    def __init__(self, world, anatomy: Anatomy) -> None:
        self._true = TrueClearance(world, anatomy)
        self.value = math.inf

    def add(self, stamps: np.ndarray, points: np.ndarray) -> None:
        """Take tip positions (n, 3) [m] at stamps (n,) [s] into the minimum."""
        distances = self._true.distances(stamps, points)
        if distances.size:
            self.value = min(self.value, float(distances.min()))


def run_closed_loop(scene, strategy: str = 'multi', seed: int = 0, delta: float = 1.0,
                    max_time: float | None = None, config: ProcedureConfig | None = None,
                    budget_s: float | None = None, orientation_noise: float | None = None,
                    estimator_interval_s: float = 1.0, max_depth: float | None = None,
                    max_speed: float = 0.02, estimator_options: dict | None = None) -> RunRecord:
    """
    Run one closed-loop procedure on simulated time and record it.

    :param scene: a core.scene.Scene, whole (the truth gets its world, the controllers
        scene.preoperative())
    :param strategy: 'multi' or 'sequential'
    :param seed: the run's seed (tissue, tracker and planner generators derive from it)
    :param delta: interval Delta [s]
    :param max_time: stop after this simulated time [s]; None: 600 s
    :param config: the procedure's parameters
    :param budget_s: ST-IRRT time budget per interval [s]; None: no time limit, the planners'
        iteration limits bound the work, so that a seed gives the same run on any machine
        (the latencies recorded show whether it would keep a real-time deadline); a budget
        emulates the deadline and makes the run depend on the machine's speed
    :param orientation_noise: the tracker's actual orientation noise [rad]; None: the
        scene's, or 1 deg
    :param estimator_interval_s: length of a curvature-estimation interval [s]
    :param max_depth: the device's largest insertion depth [m]; None: no limit
    :param max_speed: the device's largest speed [m/s]
    :param estimator_options: keyword arguments of the CurvatureEstimator (window, noises)
    """
    max_time = 600.0 if max_time is None else float(max_time)
    world = scene.world
    if world is None:
        raise ValueError('run_closed_loop needs the whole scene, not its preoperative part')
    # The controllers' side: the preoperative scene and the datasheet.
    preoperative = scene.preoperative()
    datasheet = preoperative.tracking
    cfg = ProcedureConfig() if config is None else config
    if cfg.position_noise is None:
        cfg = replace(cfg, position_noise=datasheet.position_noise)
    procedure = ReplanningProcedure(preoperative, strategy,
                                    np.random.default_rng([seed, PLANNER_STREAM]), delta,
                                    math.inf if budget_s is None else budget_s, cfg)
    estimator = CurvatureEstimator(preoperative.kappa0,
                                   position_noise=datasheet.position_noise or None,
                                   interval=estimator_interval_s, **(estimator_options or {}))
    # The truth's side: the world.
    truth = world.tracker
    if orientation_noise is None:
        orientation_noise = truth.orientation_noise or DEFAULT_ORIENTATION_NOISE
    anatomy = Anatomy(world, seed)
    sim = NeedleInTissue(scene, np.random.default_rng([seed, TISSUE_STREAM]), max_depth,
                         max_speed, anatomy)
    tracker = UltrasoundTracker(
        TrackerConfig(truth.rate_hz, truth.position_noise, orientation_noise, dof=truth.dof,
                      latency_s=truth.latency_s, dropout_rate=truth.dropout_rate),
        np.random.default_rng([seed, TRACKER_STREAM]),
        np.random.default_rng([seed, DROPOUT_STREAM]))
    group = max(1, int(round(estimator_interval_s / delta)))

    stamps, true_tip, measured_tip, true_targets, dropped = [], [], [], [], []
    inbox: list[TrackerSample] = []         # measured, not yet delivered, in delivery order
    clearance = _Clearance(world, anatomy)
    events: list[Event] = []
    commands: list[IntervalCommand] = []
    applied: list[AppliedInterval] = []
    kappa_estimate, kappa_true, retraction_states = [], [], []
    latest_tip: TipMeasurement | None = None
    latest_anatomy: AnatomyMeasurement | None = None
    pending: list[AppliedInterval] = []     # insertion intervals of the open estimation group
    chain_broken = False
    # The interval that ended at the next boundary: (start, its delivered positions, what the
    # device did, end).
    estimator_due: tuple[float, list, AppliedInterval, float] | None = None

    def sample(t_values: np.ndarray) -> None:
        """Track the truth at the stamps; queue the samples that will be delivered."""
        if t_values.size == 0:
            return
        poses = sim.pose_at(t_values)
        clearance.add(t_values, poses[:, :3, 3])
        all_targets = sim.targets_at(t_values)
        samples = tracker.sample_many([float(t) for t in t_values], poses,
                                      [anatomy.obstacles_at(float(t)) for t in t_values],
                                      all_targets)
        for t, pose, targets, measured in zip(t_values, poses, all_targets, samples):
            t = float(t)
            if not measured.dropped:
                inbox.append(measured)
            stamps.append(t)
            true_tip.append(pose)
            measured_tip.append(measured.tip)
            true_targets.append(targets)
            dropped.append(measured.dropped)

    def deliver(now: float) -> list[TrackerSample]:
        """Hand the procedure every sample delivered by `now`, in order; return them."""
        nonlocal latest_tip, latest_anatomy
        count = 0
        while count < len(inbox) and inbox[count].delivery <= now + _EPS_T:
            count += 1
        arrived = inbox[:count]
        del inbox[:count]
        for measured in arrived:
            latest_tip = TipMeasurement(measured.stamp, measured.tip)
            latest_anatomy = AnatomyMeasurement(measured.stamp, measured.targets,
                                                measured.obstacles)
            procedure.observe_tip(latest_tip)
            procedure.observe_anatomy(latest_anatomy)
        return arrived

    def close_interval(start: float, positions: list, result: AppliedInterval,
                       end: float) -> None:
        """Curvature estimation over insertion intervals only (a chain of arcs)."""
        nonlocal chain_broken
        if result.kind == 'insert':
            if chain_broken:
                estimate = estimator.estimate
                estimator.reset(estimate.kappa, math.sqrt(estimate.variance))
                chain_broken = False
            for s, position in positions:
                estimator.add_position(s, position)
            pending.append(result)
            if len(pending) >= group:
                close_group(end)
        else:
            close_group(start)
            chain_broken = True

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
    aim: tuple[np.ndarray, np.ndarray | None] | None = None
    previous_kind = 'hold'
    k = 0
    t = 0.0
    while t < max_time - _EPS_T:
        for measured in deliver(t):
            # The estimator's positions of the interval that ended at t came with it.
            if estimator_due is not None and estimator_due[0] < measured.stamp <= t + _EPS_T:
                estimator_due[1].append((measured.stamp, measured.tip[:3, 3]))
        if estimator_due is not None:
            close_interval(*estimator_due)
            estimator_due = None
        kappa = estimator.estimate.kappa
        command, step_events = procedure.update(t, latest_tip, latest_anatomy, kappa,
                                                in_flight, estimator.duty_model)
        events.extend(step_events)
        commands.append(command)
        if procedure.done:
            break
        # The device executes the command in flight during [t, t + Delta].
        if aim is not None:
            # The device's event: the entry point set for the next insertion, or refused.
            events.append(sim.move_entry(t, *aim))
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
        every = tracker.sample_times(t, t_end + 0.5 / truth.rate_hz)
        sample(every[(every > t + _EPS_T) & (every <= t_end + _EPS_T)])
        # The interval's positions are those delivered by its end: closed at the next boundary.
        estimator_due = (t, [], result, t_end)
        previous_kind = result.kind if result.kind != 'hold' else previous_kind
        for event in step_events:
            if event.event == 'entry_aim':
                aim = entry_aim(event)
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
        retraction_states=np.array(retraction_states, dtype=float).reshape(-1, 3),
        dropped=np.array(dropped, dtype=bool), world=world.preset)
