"""
Intraoperative replanning procedure: the controller of the closed loop (thesis 5.3, 5.4).

Every interval Delta_k the device executes the command planned during Delta_{k-1} while this
object plans Delta_{k+1} (5.3) from

- X_nest, the tip pose predicted at the end of the interval in flight: the tip pose estimated
  from the latest tracked poses, moved by the command in flight with the latest kappa_max;
- the targets' positions predicted for the moment the tip will get there, and the obstacles,
  from the tracked anatomy;
- kappa_max from the curvature estimator (appendix B).

It runs the whole MT-RRT_3D procedure (5.4) on these current positions: the farthest target
first (ST-IRRT from the entry, entry orientation chosen like the preoperative planner, the
trunk among the forest's shortest paths that leaves the least to insert for the others), then
retraction to the retraction states of the executed trunk, reinsertion to the closest
collision-free reachable target, the second level along that branch (S_r2), and a new trunk
when the entry is reached with targets left; finally a full retraction. `sequential` is the
traditional practice: one full insertion and retraction per target, in scene order. Before
the first insertion the anatomy is watched for `warmup_s` (two breathing periods: see the
target motion below).

Each insertion interval re-plans from X_nest to the target's position predicted for the
arrival instant, which an insertion fixes when it starts (re-deciding it every interval lets
it toggle by one interval, and the aimed position by millimetres: the targets move up to
3 mm/s); the remaining intervals share the remaining length. The path is the shortest one to
a point, turn-then-straight: it reaches what a single arc reaches and does its turning
first, so the approach is straight and every bending direction is left for corrections. A
trunk keeps the shape it was chosen for until its last `approach_length`. When obstacles
block the direct paths: the previous plan re-anchored, the single arc and ST-IRRT within the
time budget, the shortest (in free tissue ST-IRRT cannot beat the turn-then-straight path,
so it is grown only for blocked paths). When nothing reaches the target (noise close to it,
a target breathing into an obstacle's shadow) the previous plan is followed while it is
clear and ends near the target; otherwise the approach is given up and the target tried
later (after `max_attempts` only by a trunk of its own, given up after
`max_entry_failures` of those). Only the first part is executed: one arc (bevel rotation
phi of the plan's first arc, duty cycle alpha = 1 - kappa_arc / kappa, section 3.4). The last
interval inserts exactly the single arc to the target (aimed off by what the duty cycle's
straight spins miss), so that the tip stops at the target at the interval's end; once the
target has been seen on both sides of that moment (an interval later) `target_reached` is
declared, stamped with it, if the estimated tip then was within `reach_fraction` of the
target radius of the target, else the target is missed and tried again later. When the
targets' predictions seconds ahead err (breaths that vary), a breathing target's insertion
aims at its centre instead and its last interval parks the tip there, to wait for the
target to pass (`intercept`).

The parts it is made of, one responsibility each:

- `tip_estimation`: the record of the commands issued, the shaft model and the smoother of
  tracked tip poses (the tip state the controller knows), with the controller's motion
  model of an interval;
- `commands`: the commands issued (`CommandLog`: the depth and roll each leaves, the base
  rotation through the shaft's play, a new branch's start, the entry aim, a command the
  device did not execute taken back) and X_nest predicted with the command in flight;
- `target_motion`: the targets' and obstacles' motion predicted from their tracked history;
- `steering_law`: how far kappa_max is trusted (kappa_low, the reserve) and the
  turn-then-straight path each interval replans;
- `final_approach`: the last interval's single arc, its verification an interval later
  and the lead beyond the predicted target;
- `arc_solving`: the paths a replan chooses from (the single arc, turn-then-straight, the
  previous plan repaired, the closest arc, ST-IRRT problems), checked against the
  obstacles predicted for the next interval;
- `arrival`: when the tip reaches a moving target (the arrival fixed, respiratory gating),
  how the remaining length is shared over the intervals and how long the last one is;
- `intercept`: the final approach of a breathing target that parks the tip at the target's
  centre and waits for it to pass, when the predictions seconds ahead err;
- `mt_rrt_script`: the MT-RRT_3D script (5.4), which target next and from which retraction
  state;
- `procedure_config`: the parameters (`ProcedureConfig`) and the runs that chose them;
- this module: the goals of the script, their plans and commands, every interval.

Messages in, messages out: tracked poses and anatomy go in through `observe_tip`,
`observe_anatomy` (any rate) and `update` (once per interval, with the clock's time), which
returns the next command and the events. The random generator is passed in. The device is
told where to point the needle before an insertion from the entry by an 'entry_aim' event
(extra 'rotation': the 3x3 tip orientation), since an interval command only turns the bevel.
With entry candidates or a region (scene.md) every insertion from the entry (a new trunk,
after a full retraction) also chooses its entry point: the trunk's forest starts its trees
at the entry points in turn and the trunk choice scores the targets left by their distance
from the nearest entry point; the event's extra 'position' is the point, where the device
moves the needle before the insertion.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
import math
import time

import numpy as np

from .arc_solving import ArcSolver, path_arcs, plan_length
from .arrival import ArrivalTiming
from .commands import CommandLog
from .datatypes import AnatomyMeasurement, Event, IntervalCommand, TipMeasurement
from .duty_cycle import DutyCycleModel
from .entry_choice import entry_starts, has_entry_choice, nearest_entry
from .final_approach import aim_beyond, final_arc, HorizonError, plan_end, ReachVerifier
from .intercept import intercepts, next_pass, Parking
from .kinematics import arc_points, arc_to_point, arc_transform
from .mt_rrt_script import DEPTH_EPS as _EPS_D, Goal, MTRRTScript
from .multi_target import entry_pose
from .procedure_config import ProcedureConfig
from .steering_law import CurvatureBudget
from .target_motion import MotionPredictor, reference_point, translated
from .tip_estimation import TipEstimator

_EPS_T = 1e-6   # [s] stamps closer than this are the same instant


# --- Internal records -------------------------------------------------------------------------

@dataclass
class _Plan:
    """The remaining arcs of the latest plan, from `start`."""

    target: int
    trunk: bool
    start: np.ndarray                  # (4, 4)
    arcs: list                         # (length [m], curvature [1/m], phi [rad])


# --- The procedure ----------------------------------------------------------------------------

class ReplanningProcedure(MTRRTScript):
    """
    Replan every interval and issue the next interval's command (thesis 5.3, MT-RRT_3D).

    Never sees the truth: only tracked tip poses, tracked anatomy and kappa_max.
    """

    def __init__(self, scene, strategy: str = 'multi', rng: np.random.Generator | None = None,
                 delta: float = 1.0, budget_s: float | None = None,
                 config: ProcedureConfig | None = None) -> None:
        """
        Create the procedure for a scene (its geometry and the tracker's noise spec).

        :param scene: a core.scene.Scene (the procedure reads its workspace, entry, needle,
            target names and radius, safety margin and tracking spec, never its motions)
        :param strategy: 'multi' (MT-RRT_3D) or 'sequential'
        :param rng: random generator of the planners
        :param delta: interval Delta [s]
        :param budget_s: ST-IRRT budget per interval [s]; overrides the config's
        :param config: the remaining parameters
        """
        if strategy not in ('multi', 'sequential'):
            raise ValueError(f'unknown strategy {strategy!r}')
        if not (delta > 0.0 and math.isfinite(delta)):
            raise ValueError('delta must be positive')
        self._scene = scene
        self._strategy = strategy
        self._rng = np.random.default_rng() if rng is None else rng
        self._delta = float(delta)
        cfg = ProcedureConfig() if config is None else config
        self._cfg = cfg
        self._budget = (budget_s if budget_s is not None else
                        cfg.budget_s if cfg.budget_s is not None else 0.25 * self._delta)
        self._entry_budget = max(self._budget, 0.5 * self._delta)
        self._step = cfg.speed * self._delta
        self._retract_step = (cfg.retract_speed or cfg.speed) * self._delta
        noise = cfg.position_noise
        if noise is None:
            noise = scene.tracking.position_noise
        self._max_age = (cfg.max_age_s if cfg.max_age_s is not None
                         else 3.0 / scene.tracking.rate_hz + _EPS_T)
        self._planar = scene.planar
        self._entry_choice = has_entry_choice(scene)
        self._names = scene.target_names()
        n = len(self._names)
        self._unvisited = set(range(n))
        self._attempts = np.zeros(n, dtype=int)
        self._entry_failures = np.zeros(n, dtype=int)
        self._targets = MotionPredictor(cfg.motion_model, cfg.history_s,
                                        local_cycles=cfg.local_cycles,
                                        phase_cycles=cfg.phase_cycles)
        self._obstacle_refs = MotionPredictor(cfg.motion_model, cfg.history_s,
                                              local_cycles=cfg.local_cycles,
                                              phase_cycles=cfg.phase_cycles)
        self._obstacles: tuple = tuple(o.at(0.0) for o in scene.obstacles)
        self._obstacle_ref_latest = np.array([reference_point(o) for o in self._obstacles]
                                             ).reshape(-1, 3)
        self._est = TipEstimator(entry_pose(scene), cfg, max(float(noise), 1e-5),
                                 max(float(cfg.orientation_noise), 1e-4), self._max_age,
                                 self._retract_step, self._planar)
        self._curv = CurvatureBudget(scene.kappa0, cfg.kappa_memory_s, cfg.kappa_quantile,
                                     cfg.reserve_bounds, cfg.reserve_gain, cfg.kappa_reserve)
        self._log = CommandLog(self._est, entry_pose(scene), self._delta, self._planar)
        self._plan: _Plan | None = None
        self._display: tuple[np.ndarray, list] | None = None
        self._goal: Goal | None = None
        self._outcome: str | None = None
        self._script = (self._script_multi() if strategy == 'multi'
                        else self._script_sequential())
        self._script_done = False
        self._reach = ReachVerifier(scene.target_radius, cfg.reach_fraction,
                                    cfg.verify_window_s, self._delta, cfg.lead_after,
                                    cfg.lead_noise, cfg.max_lead)
        self._horizon = HorizonError(cfg.verify_window_s)
        self._accept = cfg.reach_fraction * scene.target_radius
        self._arrival = ArrivalTiming(cfg, self._step, self._delta, self._targets,
                                      self._horizon, self._curv)
        self._approach_depth = 0.0
        self._done = False
        self._rrt_failed_at = -math.inf
        self._arcs = ArcSolver(scene.workspace, scene.safety_margin, scene.max_turn, cfg,
                               self._planar, self._predicted_obstacles, self._rng)
        self._t_next = 0.0
        self._events: list[Event] = []
        self.replan_latencies: list[float] = []

    # -- public state -------------------------------------------------------------------------

    @property
    def done(self) -> bool:
        """Whether the procedure has finished (every target reached or given up, retracted)."""
        return self._done

    @property
    def unvisited(self) -> list[str]:
        """Names of the targets not reached yet (and not given up)."""
        return [self._names[j] for j in sorted(self._unvisited)]

    def planned_path(self, step: float = 5e-4) -> np.ndarray:
        """
        Return the tip path of the latest plan, from the X_nest it was planned from.

        :param step: spacing of the points [m]
        :returns: (n, 3) [m]; empty when nothing is planned
        """
        if self._display is None:
            return np.zeros((0, 3))
        pose, arcs = self._display
        points = [pose[None, :3, 3]]
        for length, curvature, phi in arcs:
            n = max(2, int(math.ceil(length / step)) + 1)
            points.append(arc_points(pose, np.array(length), np.array(curvature),
                                     np.array(phi), n)[1:])
            pose = pose @ arc_transform(length, curvature, phi)
        return np.concatenate(points)

    def tree_segments(self) -> list[np.ndarray]:
        """Return the executed tree as estimated: one (m, 3) polyline [m] per branch."""
        return [np.array(b) for b in self._log.branches if len(b) >= 2]

    # -- messages in --------------------------------------------------------------------------

    def observe_tip(self, measurement: TipMeasurement) -> None:
        """Take one tracked tip pose (any rate); old or malformed ones are ignored."""
        if measurement is None:
            return
        self._est.observe(float(measurement.stamp), np.asarray(measurement.pose, dtype=float))

    def observe_anatomy(self, measurement: AnatomyMeasurement) -> None:
        """Take one tracked anatomy measurement (targets in scene order, obstacles)."""
        if measurement is None:
            return
        targets = np.asarray(measurement.targets, dtype=float).reshape(-1, 3)
        if targets.shape[0] != len(self._names):
            return
        self._targets.add(float(measurement.stamp), targets)
        obstacles = tuple(measurement.obstacles)
        if len(obstacles) == len(self._obstacles) and obstacles:
            refs = np.array([reference_point(o) for o in obstacles])
            if np.all(np.isfinite(refs)):
                count = self._obstacle_refs.count
                self._obstacle_refs.add(float(measurement.stamp), refs)
                if self._obstacle_refs.count > count:
                    self._obstacles, self._obstacle_ref_latest = obstacles, refs

    def not_executed(self, stamp: float) -> IntervalCommand | None:
        """
        Take back the motion stamped `stamp`: the device did not execute it.

        A device refuses a command that comes after its interval began (a missed deadline) and
        holds instead; its joint state says so. From then on that interval counts as a hold:
        the needle's depth and roll, and those after it of the commands issued since, are
        what they are without it; a smoothing run it ended goes on; a final approach not yet
        verified is made again (its target is unvisited again). Later commands were planned
        from the wrong place: the next updates replan from the measured tip.

        :returns: the hold that replaces it (pass it as `update`'s in-flight command when it
            is that one), or None when no motion stamped `stamp` is among the last
            `commands.TAKE_BACK` issued (`CommandLog.take_back`)
        """
        taken = self._log.take_back(stamp)
        if taken is None:
            return None
        hold, d_depth = taken
        j = self._reach.take_back(stamp + self._delta)
        parking = self._goal.parking if self._goal is not None else None
        if j is None and parking is not None and \
                abs(parking.still_from - (stamp + self._delta)) <= _EPS_T:
            if parking.waited == 0 and parking.passes == 0:
                self._goal.parking = None       # the final approach itself
                j = self._goal.target
            else:
                parking.still_from = stamp      # a nudge not made: the tip was still
                parking.lead -= d_depth
        if j is not None:
            # Its final approach, not verified yet: approach the target again.
            self._unvisited.add(j)
            if self._goal is not None and self._goal.target == j:
                self._goal.final_issued = False
                self._goal.arrival = None
        return hold

    # -- the interval step --------------------------------------------------------------------

    def update(self, now: float, tip: TipMeasurement | None, anatomy: AnatomyMeasurement | None,
               kappa_max: float, in_flight: IntervalCommand | None,
               duty: DutyCycleModel | None = None) -> tuple[IntervalCommand, list[Event]]:
        """
        Plan the interval after the one in flight and return its command.

        :param now: the clock's time [s], the start of the interval in flight
        :param tip: the newest tracked tip pose
        :param anatomy: the newest tracked anatomy
        :param kappa_max: the curvature estimator's kappa_max [1/m]
        :param in_flight: the command being executed in [now, now + Delta), None if none
        :param duty: the duty-cycle relation the estimator learnt (None: the last one given,
            at first the thesis' linear one)
        :returns: the command for [now + Delta, now + 2 Delta) and the events of this step
        """
        t0 = time.perf_counter()
        now = float(now)
        self._events = []
        self.observe_tip(tip)
        self.observe_anatomy(anatomy)
        self._curv.observe(now, kappa_max, duty)
        self._arcs.new_interval()
        self._t_next = now + self._delta
        self._est.forget_before(now - 3.0 * max(self._cfg.smoothing_window_s, self._delta))
        estimate, latest_ok = self._est.update(now, tip, self._curv.still)
        self._verify_reach(now, estimate)
        if self._done:
            command = self._log.hold(self._t_next)
        elif not (latest_ok and self._anatomy_ok(now, anatomy)) or self._targets.count == 0:
            command = self._log.hold(self._t_next)
        elif not self._log.inserted and self._targets.span < self._cfg.warmup_s - _EPS_T:
            # Watch the anatomy move before the first insertion (see `warmup_s`).
            command = self._log.hold(self._t_next)
        else:
            self._log.predict(estimate, in_flight, now, self._curv.still)
            command = self._next_command(in_flight)
        self.replan_latencies.append(time.perf_counter() - t0)
        return command, self._events

    # -- estimation ---------------------------------------------------------------------------

    def _anatomy_ok(self, now: float, anatomy: AnatomyMeasurement | None) -> bool:
        if anatomy is None or not float(anatomy.stamp) >= now - self._est.max_age(now):
            return False
        return bool(np.all(np.isfinite(np.asarray(anatomy.targets, dtype=float))))

    def _verify_reach(self, now: float, estimate: np.ndarray) -> None:
        """Declare each final approach reached or missed (`ReachVerifier.verify`)."""
        for verdict in self._reach.verify(now, estimate, self._targets):
            j = verdict.target
            goal = self._goal
            parking = goal.parking if goal is not None and goal.target == j else None
            if verdict.reached:
                self._events.append(Event('target_reached', verdict.end, self._names[j],
                                          {'estimated_error_m': verdict.error}))
                if parking is not None:
                    parking.reached = True
            elif parking is not None:
                # A pass the parked tip missed: it waits for the next (`intercept`).
                parking.missed(verdict, self._accept, self._cfg.nudge_min)
                self._events.append(Event('pass_missed', verdict.end, self._names[j],
                                          {'estimated_error_m': verdict.error,
                                           'along_m': verdict.along}))
            else:
                self._unvisited.add(j)
                self._failed(j, verdict.from_entry, 'missed', now, verdict.error)

    # -- the script's goals -------------------------------------------------------------------

    def _next_command(self, in_flight: IntervalCommand | None) -> IntervalCommand:
        """Advance the script until a goal yields a command."""
        for _ in range(64 + 8 * len(self._names)):
            if self._goal is None:
                if self._script_done:
                    break
                try:
                    self._goal = self._script.send(self._outcome)
                except StopIteration:
                    self._script_done = True
                    break
                self._outcome = None
            command = self._goal_step(self._goal)
            if command is not None:
                return command
            self._goal = None
        moving = in_flight is not None and in_flight.kind != 'hold'
        if self._script_done and not moving and self._log.depth_nest <= _EPS_D and not self._done \
                and not self._reach.pending:
            self._done = True
            self._events.append(Event('procedure_done', self._t_next - self._delta))
        return self._log.hold(self._t_next)

    def _goal_step(self, goal: Goal) -> IntervalCommand | None:
        """Return the goal's next command, or None with `_outcome` set when it is complete."""
        if goal.kind == 'retract':
            remaining = self._log.depth_nest - goal.depth
            if remaining <= _EPS_D:
                self._outcome = 'done'
                return None
            return self._log.issue(self._t_next, 'retract', min(self._retract_step, remaining))
        if goal.final_issued and goal.parking is not None:
            return self._wait_for_pass(goal)
        if goal.final_issued:
            self._outcome = 'approach'
            return None
        first = not goal.started
        goal.started = True
        if first:
            command = self._start_insertion(goal)
        else:
            command = self._insertion_step(goal)
        if command is None:
            self._plan = None
            if first and goal.from_entry:
                self._give_up(goal.target, 'no plan from the entry', self._t_next - self._delta)
            elif not first:
                self._failed(goal.target, goal.from_entry, 'aborted', self._t_next - self._delta)
            self._outcome = 'failed'
        return command

    def _failed(self, j: int, from_entry: bool, reason: str, stamp: float,
                error: float | None = None) -> None:
        """
        Count a missed or aborted approach of target j.

        After `max_attempts` failures new branches leave the target to a trunk of its own
        from the entry; it is given up only when `max_entry_failures` of those failed.
        """
        self._attempts[j] += 1
        extra = {'reason': reason}
        if error is not None:
            extra['estimated_error_m'] = error
        self._events.append(Event('target_missed', stamp, self._names[j], extra))
        if from_entry:
            self._entry_failures[j] += 1
            if self._entry_failures[j] >= self._cfg.max_entry_failures:
                self._give_up(j, reason, stamp)

    def _give_up(self, j: int, reason: str, stamp: float) -> None:
        self._unvisited.discard(j)
        self._events.append(Event('target_unreachable', stamp, self._names[j],
                                  {'reason': reason}))

    # -- planning -----------------------------------------------------------------------------

    def _predicted_obstacles(self) -> tuple:
        """Return the obstacles predicted at the next interval's start (the arc checker's)."""
        obstacles = self._obstacles
        if obstacles and self._obstacle_refs.count:
            refs = self._obstacle_refs.predict(self._t_next)
            obstacles = tuple(translated(o, r - m) for o, r, m in
                              zip(obstacles, refs, self._obstacle_ref_latest))
        return obstacles

    def _kappa_reach(self, j: int | None = None) -> float:
        """Curvature a new branch to target j may count on: each miss keeps 10 % more back."""
        return self._curv.reach(0 if j is None else int(self._attempts[j]))

    def _goal_at(self, j: int, length: float) -> np.ndarray:
        """Target j predicted when a path of `length` [m] from X_nest would reach it."""
        if self._intercepts(j):
            arrival = self._t_next + self._arrival.intervals_for(length) * self._delta
            return self._targets.centre(arrival)[j]
        return self._arrival.goal_at(j, length, self._t_next)

    def _intercepts(self, j: int) -> bool:
        """Whether target j's final approach parks at its centre (`intercept.intercepts`)."""
        return intercepts(self._cfg.intercept_above, self._horizon, self._targets, j)

    def _aim(self, goal: Goal, t: float) -> np.ndarray:
        """Return where the goal's insertion aims for an arrival at t [s]."""
        if goal.intercept:
            return self._targets.centre(t)[goal.target]
        return self._targets.predict(t)[goal.target]

    def _repaired(self, goal: np.ndarray, kappa: float) -> list | None:
        """Return the latest plan from X_nest, its last arc re-solved (`ArcSolver.repaired`)."""
        plan = self._plan
        return None if plan is None else self._arcs.repaired(self._log.x_nest, plan.arcs,
                                                             plan.trunk, goal, kappa)

    def _start_insertion(self, goal: Goal) -> IntervalCommand | None:
        """Plan a new insertion (from the entry or a retraction state) and issue its step."""
        j = goal.target
        goal.intercept = self._intercepts(j)
        free = goal.from_entry and self._scene.entry_direction is None
        # With entry candidates or a region, a new insertion from the entry chooses its entry
        # point too: the trees start at the entry points in turn (scene.md, entry_choice).
        choice = goal.from_entry and self._entry_choice
        start = entry_pose(self._scene) if free else self._log.x_nest
        now = self._targets.predict(self._t_next)[j]
        near = nearest_entry(self._scene, now) if choice else start[:3, 3]
        distance = float(np.linalg.norm(now - near))
        target = self._goal_at(j, 1.05 * distance)
        problem = self._arcs.problem(start, target, self._curv.plan(), free)
        if choice:
            problem = replace(problem, starts=entry_starts(
                self._scene, target, self._rng, self._cfg.entry_rrt.trees, self._arcs.checker()))
        # A trunk's forest is large (its shape decides the branches); a branch's is the
        # interval's, next to its single arc and turn-then-straight path.
        forest = self._cfg.entry_rrt if goal.from_entry else self._cfg.rrt
        result = self._arcs.rrt(problem, forest, self._entry_budget)
        if not result.ok and goal.from_entry:
            retry = replace(self._cfg.entry_rrt, max_iterations=self._cfg.entry_rrt.max_iterations
                            * self._cfg.retry_factor)
            result = self._arcs.rrt(problem, retry, self._cfg.retry_factor * self._entry_budget)
        paths = sorted(result.tree_paths, key=lambda p: sum(a.length for a in p)) \
            if result.ok else []
        if not free:
            for arcs in (self._arcs.single(start, target, self._curv.plan()),
                         self._arcs.turn_then_straight(start, target, self._curv.plan())):
                if arcs is not None:
                    paths.append(path_arcs(start, arcs))
        if not paths:
            return None
        trunk = goal.from_entry and self._strategy == 'multi'
        if trunk:
            path = self._choose_trunk(paths, j)
        else:
            path = min(paths, key=lambda p: sum(a.length for a in p))
        arcs = [(a.length, a.curvature, a.phi) for a in path]
        if free or choice:
            self._events.append(self._log.aim(path[0].start, self._t_next, choice))
        self._plan = _Plan(j, trunk, self._log.x_nest, arcs)
        rest = plan_length(arcs)
        left = self._arrival.commit(goal, rest, self._t_next)
        if left != self._arrival.intervals_for(1.05 * distance):
            # The plan aimed at where the target is after a guess of the intervals; re-aim
            # it at where it is at the arrival now fixed.
            better = self._replan(self._plan, self._aim(goal, self._t_next
                                                        + left * self._delta), rest)
            if better is not None:
                self._plan = _Plan(j, trunk, self._log.x_nest, better)
                rest = plan_length(better)
        if left == 1:
            return self._final_approach(j, self._aim(goal, self._t_next + self._delta), rest)
        return self._step_along(self._plan, self._arrival.share(rest, left))

    def _insertion_step(self, goal: Goal) -> IntervalCommand | None:
        """Replan from X_nest toward the target and issue the next interval's command."""
        j = goal.target
        previous = self._plan if self._plan is not None and self._plan.target == j else None
        self._plan = previous
        # The prediction a final approach planned now would aim at, to be measured later.
        self._horizon.resolve(self._targets)
        soon_all = self._targets.predict(self._t_next + self._delta)
        self._horizon.predicted(self._t_next + self._delta, soon_all)
        soon = soon_all[j]
        rest = plan_length(previous.arcs) if previous else float(
            arc_to_point(self._log.x_nest, soon, self._planar).length)
        left = self._arrival.commit(goal, rest, self._t_next)
        goal.intercept = goal.intercept or self._intercepts(j)
        target = self._aim(goal, self._t_next + left * self._delta)
        if left == 1:
            return self._final_approach(j, target, max(rest, self._step), previous)
        arcs = self._replan(previous, target, rest)
        if arcs is not None:
            self._plan = _Plan(j, previous.trunk if previous else False, self._log.x_nest, arcs)
        elif previous is not None and self._keep_previous(previous, target, rest):
            # Close to the target the noise of a new estimate can ask for more curvature than
            # there is (2 e / d^2), and a target moving behind an obstacle's margin can leave
            # no new path: keep to the plan made earlier while it is clear.
            self._plan = _Plan(j, previous.trunk, self._log.x_nest, list(previous.arcs))
        else:
            # Nothing reaches the target: go on bending toward it only while that still ends
            # within half the accepted error, else give this approach up (it would cut tissue
            # for a miss). The target it misses is a prediction, seconds ahead, that the next
            # ones move by their own error: an approach is not given up for a miss within
            # that (`HorizonError`; biopsy-3d-7-hard, 1.6 mm: 45 aborts in seeds 0-5, most
            # 14-18 mm from the target missing it by 0.5-1 mm).
            # The plan is the whole arc: its length is what is left to insert (a plan one
            # step long made the next interval the final approach, 10 to 40 mm short).
            tolerance = 0.5 * self._accept + self._horizon.rms()
            arcs, miss = self._arcs.closest_arc(self._log.x_nest, target, self._curv.high(),
                                                1.2 * rest)
            if miss > tolerance:
                # The tissue may bend more than estimated, by the estimates' spread: an
                # abort cuts 10-40 mm for nothing when it does (biopsy-3d-7-hard).
                arcs, miss = self._arcs.closest_arc(self._log.x_nest, target,
                                                    self._curv.optimistic(), 1.2 * rest)
            if miss > tolerance or arcs is None or arcs[0][0] <= 0.0:
                return None
            self._plan = _Plan(j, False, self._log.x_nest, arcs)
        return self._step_along(self._plan,
                                self._arrival.share(plan_length(self._plan.arcs), left))

    def _keep_previous(self, previous: _Plan, target: np.ndarray, rest: float) -> bool:
        """Whether the previous plan, re-anchored at X_nest, is clear and still good enough."""
        if not previous.arcs or not self._arcs.chain_valid(self._log.x_nest, previous.arcs,
                                                           self._curv.high(), strict=False):
            return False
        if rest <= self._cfg.final_zone:
            return True
        miss = float(np.linalg.norm(plan_end(self._log.x_nest, previous.arcs) - target))
        return miss <= self._accept

    def _replan(self, previous: _Plan | None, target: np.ndarray, rest: float) -> list | None:
        """
        Return the arcs from X_nest to the target for the rest of the insertion.

        A trunk keeps its shape (its last arc re-solved) while more than `approach_length`
        is left: its retraction states were chosen for the branches. Otherwise the shortest
        path, the turn-then-straight one, which also leaves the approach straight. When
        obstacles block it: the previous plan re-anchored, the single arc and ST-IRRT, the
        shortest of them; then the same with the curvature reserve.
        """
        kappa_plan = self._curv.plan()
        if previous is not None and previous.trunk and rest > self._cfg.approach_length:
            repaired = self._repaired(target, kappa_plan)
            if repaired is not None:
                return repaired
        shortest = self._arcs.turn_then_straight(self._log.x_nest, target, kappa_plan)
        if shortest is not None:
            return shortest
        candidates = [arcs for arcs in (self._repaired(target, kappa_plan),
                                        self._arcs.single(self._log.x_nest, target, kappa_plan))
                      if arcs is not None]
        # A forest that found nothing is not regrown for `rrt_retry_s` (the previous plan,
        # if clear, is followed meanwhile): at Delta = 0.1 s it would take most intervals.
        if self._budget > 0.0 and self._t_next >= self._rrt_failed_at + self._cfg.rrt_retry_s \
                - _EPS_T:
            result = self._arcs.rrt(self._arcs.problem(self._log.x_nest, target, kappa_plan),
                                    self._cfg.rrt, self._budget)
            if result.ok:
                candidates.append([(a.length, a.curvature, a.phi) for a in result.arcs])
            else:
                self._rrt_failed_at = self._t_next
        if not candidates:
            kappa_hi = self._curv.high()
            candidates = [arcs for arcs in (self._repaired(target, kappa_hi),
                                            self._arcs.turn_then_straight(
                                                self._log.x_nest, target, kappa_hi))
                          if arcs is not None]
        return min(candidates, key=plan_length) if candidates else None

    def _final_approach(self, j: int, goal: np.ndarray, rest: float,
                        previous: _Plan | None = None) -> IntervalCommand:
        """Issue the last interval (`final_approach.final_arc`), aimed the lead beyond."""
        lead = self._reach.lead()
        goal = aim_beyond(self._log.x_nest, goal, lead)
        # The plan's rest is short by an interval the device refused: the chord counts too.
        longest = 1.2 * max(rest, self._arrival.final_length(),
                            float(np.linalg.norm(goal - self._log.x_nest[:3, 3])))
        previous_end = (plan_end(previous.start, previous.arcs)
                        if previous is not None and previous.arcs else None)
        length, curvature, phi, alpha = final_arc(
            self._log.x_nest, goal, self._curv.final(), longest, previous_end, self._arcs.single,
            self._arcs.closest_arc, self._curv, self._t_next, self._delta)
        self._display = (self._log.x_nest, [(length, curvature, phi)])
        self._plan = None
        self._goal.final_issued = True
        if self._goal.intercept:
            self._goal.parking = Parking(self._t_next + self._delta, lead)
        else:
            self._reach.expect(j, self._t_next + self._delta, self._goal.from_entry, lead)
        self._unvisited.discard(j)
        self._approach_depth = self._log.depth_nest + length
        return self._log.issue(self._t_next, 'insert', length, phi, alpha)

    def _wait_for_pass(self, goal: Goal) -> IntervalCommand | None:
        """Hold the parked tip for its target's pass (`intercept.Parking`); None when done."""
        j, parking = goal.target, goal.parking
        now = self._t_next - self._delta
        coming = (next_pass(self._targets, j, self._log.x_nest, now, self._delta)
                  if now >= parking.still_from - _EPS_T else None)
        action, value = parking.step(now, any(p.target == j for p in self._reach.pending),
                                     coming, self._accept, self._cfg.nudge_min,
                                     self._cfg.intercept_passes, self._delta)
        if action in ('reached', 'missed'):
            goal.parking = None
            if action == 'missed':
                self._unvisited.add(j)
                self._failed(j, goal.from_entry, 'missed', now, parking.error)
            self._outcome = 'approach'
            return None
        if action == 'fire':
            self._reach.expect(j, value, goal.from_entry, parking.lead)
            return self._log.hold(self._t_next)
        # At most an interval's move (the device's speed limit), the rest at the next pass.
        value = float(np.clip(value, -self._retract_step, self._step))
        if action == 'nudge' and (value < 0.0 or self._arcs.chain_valid(
                self._log.x_nest, [(value, 0.0, 0.0)], self._curv.high())):
            # Along the needle by the shortfall (straight: full duty cycle), if clear.
            parking.lead += value
            parking.still_from = self._t_next + self._delta
            if value < 0.0:
                return self._log.issue(self._t_next, 'retract', min(-value, self._log.depth_nest))
            return self._log.issue(self._t_next, 'insert', value, 0.0, 1.0)
        return self._log.hold(self._t_next)

    def _step_along(self, plan: _Plan, step: float) -> IntervalCommand:
        """
        Issue one interval, v Delta along the plan; keep the rest as the plan.

        An interval executes one arc (one bevel rotation, one duty cycle): when the plan's
        first arc is shorter than the step, the interval spreads that arc's turn over the
        step (same bevel plane, same change of heading, curvature kappa l1 / step), so that
        a short hard turn is not overshot into a zig-zag.
        """
        self._display = (plan.start, list(plan.arcs))
        step = min(step, plan_length(plan.arcs))
        pose, rest, arcs = plan.start, step, list(plan.arcs)
        while arcs and arcs[0][0] <= rest + _EPS_D:
            length, curvature, phi = arcs.pop(0)
            pose = pose @ arc_transform(length, curvature, phi)
            rest -= length
        if arcs and rest > _EPS_D:
            length, curvature, phi = arcs[0]
            pose = pose @ arc_transform(rest, curvature, phi)
            arcs[0] = (length - rest, curvature, 0.0)
        length, curvature, phi = plan.arcs[0]
        if length < step - _EPS_D:
            curvature *= length / step
        length = step
        plan.start, plan.arcs = pose, arcs
        alpha = self._curv.alpha_for(curvature, self._curv.low())
        return self._log.issue(self._t_next, 'insert', length, phi, alpha)

    # -- the procedure scripts ----------------------------------------------------------------
