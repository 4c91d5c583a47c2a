"""
Replanner node: the multi-target replanning procedure of thesis 5.3-5.4 (MT-RRT_3D).

A thin shell over core.procedure.ReplanningProcedure. Controller side: it sees the needle and
the anatomy only through the tracker (`/needle/tip_pose`, `/needle/targets`,
`/needle/obstacles`) and the curvature estimator (`/needle/kappa_max`); it never subscribes to
a simulation-truth topic. The device's joint state (`/needle/joint_states`, its encoders)
tells it which motions were not executed (a late command, refused: the device held); those
are taken back from the procedure (ReplanningProcedure.not_executed).

Time. Intervals are [k delta, (k + 1) delta) on the node clock. At boundary t = k delta the
procedure is updated with the newest measurements stamped at or before t and the command in
flight, and returns the command for the interval after it, [t + delta, t + 2 delta): the
device has a whole interval to receive it. The update runs as soon as the measurements of t
are in (a tip pose and an anatomy sample stamped at or after t, and, after the first update,
the kappa_max estimate of boundary t, and with a motion in flight the device's joint state
at t when a device publishes one), so it sees exactly what the in-process loop
(core.closed_loop) gives the procedure; if they do not come, a timer runs it `fallback_s`
after t with what there is, and the procedure holds on stale data. Every tracked pose and
anatomy sample is also passed to the procedure in stamp order (its smoother and its motion
predictor use them all); poses with non-finite values are rejected and counted.

Out: `/needle/command` (conversions.interval_command_to_msg), `/needle/plan` (nav_msgs/Path
of the latest plan, latched), `/needle/plan_markers` (the estimated executed tree),
`/needle/events` (`procedure_started` first, then the procedure's events),
`/needle/update_started` (std_msgs/Header stamped t as an update at t begins: the lockstep
clock then goes on through the interval while it plans) and, after every update, a
`/diagnostics` status with `replan_latency_s` (wall time of that update) and
`deadline_misses`: an update misses its deadline when its command goes out more than
delta / 2 after the boundary, on the node clock or in wall time (WARN, counted, logged).

With a tracker that publishes `/needle/tracker_status` (latency, dropouts), "the measurements
of t are in" means instead: the tracker says it has processed t, and the pose and anatomy it
had delivered by then have arrived. The update then sees what the in-process loop gives the
procedure at t: every sample delivered by t. The node is built from the scene's preoperative
part only (Scene.preoperative: no motion, no tissue, the datasheet noise, no world).

Fault injection (off by default; for the fault tests): `fault_delay_s` more wall seconds of
planning in every update at a boundary in [`fault_delay_start`, `fault_delay_start` +
`fault_delay_duration`), as a planner that overruns its deadline.
"""

from __future__ import annotations

import math
import sys
import time

from geometry_msgs.msg import PoseArray, PoseStamped, Vector3Stamped
import numpy as np
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.exceptions import InvalidParameterValueException
from rclpy.node import Node
from std_msgs.msg import Header
from visualization_msgs.msg import MarkerArray

from . import graph
from .clock_ticks import create_ticks
from .conversions import (diagnostics_to_msg, duty_from_msg, event_to_msg,
                          interval_command_to_msg, kappa_from_msg, markers_to_obstacles,
                          nanoseconds_to_stamp, plan_tree_to_cdr, pose_from_msg, pose_to_msg,
                          positions_from_pose_array, positions_to_path_cdr, seconds_to_stamp,
                          stamp_to_nanoseconds, tracker_status_from_msg)
from .node_main import (declare_delta, declare_preoperative_scene, declare_seed, Endpoints,
                        float_range, read_only, run_node)
from .qos import recording_qos, TOPIC_QOS
from ..core.commands import entry_aim
from ..core.datatypes import AnatomyMeasurement, IntervalCommand, TipMeasurement
from ..core.kinematics import make_pose
from ..core.procedure import ProcedureConfig, ReplanningProcedure

NODE_NAME = 'replanner'
STRATEGIES = ('multi', 'sequential')
DIAGNOSTICS_PERIOD_S = 1.0
RNG_STREAM = 2  # np.random.default_rng([seed, 2]), as core.closed_loop
EVENTS_TOPIC = '/needle/events'
_NS_PER_S = 10**9
# Fallback updates are one per timer tick; a clock further ahead than this many intervals
# (another time base) skips to its own interval instead.
MAX_CATCH_UP = 10
_JOINT_HISTORY = 16  # boundaries of joint state and commands sent kept
_STILL = 1e-9  # [m/s] an insertion speed this small: the device did not move
_OUT = 1e-6  # [m] an insertion depth this small: the needle is out


class ReplannerNode(Node):
    """Replan once per interval from the tracked measurements and issue the next command."""

    def __init__(self, **kwargs) -> None:
        """
        Declare the parameters, create the procedure and subscribe to the measurements.

        :param kwargs: passed to Node (context=, parameter_overrides=, cli_args=, ...)
        :raises SceneError: scene_file missing or malformed
        :raises ParameterException: a parameter of the wrong type, out of range or unknown
            strategy
        """
        super().__init__(NODE_NAME, **kwargs)
        self._scene = declare_preoperative_scene(
            self, 'scene YAML (docs/scene.md); the procedure gets its preoperative '
                  'part: geometry, entry, needle, targets at t = 0 and the tracking '
                  'datasheet, never the world')
        self._seed = declare_seed(
            self, 'random seed; the planners draw from default_rng([seed, 2])')
        delta = declare_delta(
            self, 'interval Delta [s]; one update at every k Delta of the node '
                  'clock')
        self._strategy = self.declare_parameter(
            'strategy', 'multi', read_only(
                'multi: MT-RRT_3D multi-target tree; sequential: one insertion and retraction '
                'per target')).value
        budget_fraction = self.declare_parameter(
            'budget_fraction', 0.25, read_only(
                'ST-IRRT time budget of an insertion update, as a fraction of delta (wall '
                'time); 0: none, the planners\' iteration limits bound it (as in process; the '
                'orchestrator\'s lockstep runs)', floating_point_range=float_range(0.0, 1.0))
        ).value
        speed = self.declare_parameter(
            'speed', 0.005, read_only(
                'insertion speed v [m/s]; an interval inserts v delta',
                floating_point_range=float_range(0.0001, 0.02))).value
        fallback_s = self.declare_parameter(
            'fallback_s', 0.08, ParameterDescriptor(
                description='update this long after a boundary [s] when its measurements '
                            'have not all come (the procedure then holds on stale data); '
                            'takes effect at once',
                floating_point_range=float_range(0.0, 10.0))).value
        self._delay_s = self.declare_parameter(
            'fault_delay_s', 0.0, ParameterDescriptor(
                description='fault injection: extra planning time of each update in the '
                            'window below [s] (wall time); 0: none',
                floating_point_range=float_range(0.0, 60.0))).value
        delay_start = self.declare_parameter(
            'fault_delay_start', 0.0, ParameterDescriptor(
                description='fault injection: first boundary of the delay window [s]')).value
        delay_duration = self.declare_parameter(
            'fault_delay_duration', 0.0, ParameterDescriptor(
                description='fault injection: length of the delay window [s]',
                floating_point_range=float_range(0.0, 1e6))).value
        self._delay_from_ns = round(delay_start * _NS_PER_S)
        self._delay_to_ns = self._delay_from_ns + round(delay_duration * _NS_PER_S)
        if self._strategy not in STRATEGIES:
            raise InvalidParameterValueException('strategy', self._strategy,
                                                 f'expected one of {", ".join(STRATEGIES)}')
        config = ProcedureConfig(speed=speed,
                                 position_noise=self._scene.tracking.position_noise)
        self._procedure = ReplanningProcedure(
            self._scene, self._strategy, np.random.default_rng([self._seed, RNG_STREAM]),
            delta, budget_fraction * delta if budget_fraction > 0.0 else math.inf, config)
        self._delta = delta
        self._delta_ns = round(delta * _NS_PER_S)
        self._fallback_ns = round(fallback_s * _NS_PER_S)
        self.add_on_set_parameters_callback(self._on_set_parameters)

        self._next_ns: int | None = None     # the boundary of the next update
        self._queue: list[tuple[int, int, object]] = []  # (stamp, order, measurement) > next
        self._tip: TipMeasurement | None = None          # newest observed (valid) pose
        self._anatomy: AnatomyMeasurement | None = None  # newest observed anatomy
        self._seen = {'tip': -math.inf, 'anatomy': -math.inf, 'kappa': -math.inf,
                      'duty': -math.inf}
        self._statuses: dict[int, int | None] = {}  # tracker status: stamp -> delivered
        self._targets: dict[int, np.ndarray] = {}
        self._obstacles: dict[int, tuple] = {}
        self._kappa = self._scene.kappa0
        self._duty = None
        self._in_flight: IntervalCommand | None = None
        self._depth = 0.0        # commanded insertion depth [m] (command trajectory positions)
        self._rotation = 0.0     # commanded shaft rotation [rad]
        self._updates = 0
        self._status_ns: int | None = None  # node clock time of the latest status
        self._counts = {'deadline_misses': 0, 'late_updates': 0, 'holds': 0,
                        'poses_received': 0, 'poses_rejected': 0, 'poses_repeated': 0,
                        'anatomy_repeated': 0, 'anatomy_received': 0,
                        'anatomy_rejected': 0, 'kappa_received': 0, 'kappa_rejected': 0,
                        'commands_not_executed': 0}
        # boundary [ns] -> (insertion depth there [m], insertion speed from it on [m/s])
        self._joints: dict[int, tuple[float, float]] = {}
        self._sent: dict[int, IntervalCommand] = {}  # boundary [ns] -> the command sent for it

        endpoints = Endpoints(self, NODE_NAME)
        self._command_pub = endpoints.publisher(graph.COMMAND)
        self._aim_pub = endpoints.publisher(graph.ENTRY_AIM)
        self._plan_pub = endpoints.publisher(graph.PLAN)
        self._markers_pub = endpoints.publisher(graph.PLAN_MARKERS)
        self._events_pub = endpoints.publisher(graph.EVENTS)
        self._diag_pub = endpoints.publisher(graph.DIAGNOSTICS)
        self._started_pub = endpoints.publisher(graph.UPDATE_STARTED)
        self._tip_sub = endpoints.subscription(graph.TIP_POSE, self._on_tip)
        # Targets and obstacles are latched (depth 1): a deeper queue keeps every sample.
        self._targets_sub = endpoints.subscription(
            graph.TARGETS, self._on_targets, recording_qos(TOPIC_QOS[graph.TARGETS]))
        self._obstacles_sub = endpoints.subscription(
            graph.OBSTACLES, self._on_obstacles, recording_qos(TOPIC_QOS[graph.OBSTACLES]))
        self._kappa_sub = endpoints.subscription(graph.KAPPA, self._on_kappa)
        self._duty_sub = endpoints.subscription(graph.DUTY, self._on_duty)
        # The device's joint state (its encoders, not the simulation truth) says whether it
        # executed a command: one that came late it refused, and held.
        self._joints_sub = endpoints.subscription(graph.JOINT_STATES, self._on_joints)
        # A queue of a whole interval's statuses: in lockstep the world goes on while it plans.
        self._status_sub = endpoints.subscription(
            graph.TRACKER_STATUS, self._on_status, recording_qos(TOPIC_QOS[graph.TRACKER_STATUS]))
        self._fallback_ticks = create_ticks(self, 1.0 / self._scene.tracking.rate_hz,
                                            self._on_fallback)
        self._diag_timer = self.create_timer(DIAGNOSTICS_PERIOD_S, self._on_diagnostics_tick)

    def _on_set_parameters(self, parameters) -> SetParametersResult:
        # Read-only ones never reach here (rclpy refuses them); these take effect at once.
        values = {p.name: p.value for p in parameters}
        if 'fallback_s' in values:
            self._fallback_ns = round(values['fallback_s'] * _NS_PER_S)
        if 'fault_delay_s' in values:
            self._delay_s = values['fault_delay_s']
        start = values.get('fault_delay_start', self._delay_from_ns / _NS_PER_S)
        duration = values.get('fault_delay_duration',
                              (self._delay_to_ns - self._delay_from_ns) / _NS_PER_S)
        self._delay_from_ns = round(start * _NS_PER_S)
        self._delay_to_ns = self._delay_from_ns + round(duration * _NS_PER_S)
        return SetParametersResult(successful=True)

    @property
    def procedure(self) -> ReplanningProcedure:
        """Return the procedure, to read its state: the node alone drives it."""
        return self._procedure

    @property
    def counts(self) -> dict[str, int]:
        """Deadline misses, late updates, holds; measurements received and rejected."""
        return dict(self._counts)

    # -- messages in ------------------------------------------------------------------------

    def _on_tip(self, msg: PoseStamped) -> None:
        stamp_ns = stamp_to_nanoseconds(msg.header.stamp)
        if stamp_ns <= self._seen['tip']:
            # A repeat (a restarted tracker sends its first sample again: respawn.py) or one
            # out of stamp order: observed already, or too late for the smoother.
            self._counts['poses_repeated'] += 1
            return
        self._seen['tip'] = stamp_ns
        try:
            pose = pose_from_msg(msg)
        except ValueError:  # zero or non-finite quaternion
            pose = None
        if pose is None or not np.all(np.isfinite(pose)):
            self._counts['poses_rejected'] += 1
        else:
            self._counts['poses_received'] += 1
            self._take(stamp_ns, TipMeasurement(stamp_ns / _NS_PER_S, pose))
        self._advance()

    def _on_targets(self, msg: PoseArray) -> None:
        positions = positions_from_pose_array(msg)
        if positions.shape[0] != len(self._scene.targets) or not np.all(np.isfinite(positions)):
            self._counts['anatomy_rejected'] += 1
            return
        stamp_ns = stamp_to_nanoseconds(msg.header.stamp)
        if stamp_ns <= self._seen['anatomy']:
            self._counts['anatomy_repeated'] += 1  # paired already (a repeat, as a tip pose)
            return
        self._targets[stamp_ns] = positions
        self._pair_anatomy()

    def _on_obstacles(self, msg: MarkerArray) -> None:
        try:
            obstacles = tuple(markers_to_obstacles(msg, planar=self._scene.planar))
        except ValueError:
            self._counts['anatomy_rejected'] += 1
            return
        stamp_ns = max((stamp_to_nanoseconds(m.header.stamp) for m in msg.markers),
                       default=None)
        if stamp_ns is None:  # a scene without obstacles: nothing to pair
            return
        if stamp_ns <= self._seen['anatomy']:
            return  # paired already (a repeat; counted with its targets)
        self._obstacles[stamp_ns] = obstacles
        self._pair_anatomy()

    def _pair_anatomy(self) -> None:
        """Make one anatomy sample of targets and obstacles of the same stamp."""
        need_obstacles = bool(self._scene.obstacles)
        for stamp_ns in sorted(self._targets):
            if need_obstacles and stamp_ns not in self._obstacles:
                continue
            targets = self._targets.pop(stamp_ns)
            obstacles = self._obstacles.pop(stamp_ns, ())
            self._seen['anatomy'] = max(self._seen['anatomy'], stamp_ns)
            self._counts['anatomy_received'] += 1
            self._take(stamp_ns, AnatomyMeasurement(stamp_ns / _NS_PER_S, targets, obstacles))
        # Unpaired samples older than the newest pair will never pair.
        for pending in (self._targets, self._obstacles):
            for stamp_ns in [s for s in pending if s <= self._seen['anatomy']]:
                del pending[stamp_ns]
        self._advance()

    def _on_kappa(self, msg: Vector3Stamped) -> None:
        estimate = kappa_from_msg(msg)
        if not (math.isfinite(estimate.kappa) and estimate.kappa > 0.0):
            self._counts['kappa_rejected'] += 1
            return
        self._kappa = estimate.kappa
        self._counts['kappa_received'] += 1
        self._seen['kappa'] = max(self._seen['kappa'], stamp_to_nanoseconds(msg.header.stamp))
        self._advance()

    def _on_duty(self, msg: Vector3Stamped) -> None:
        model = duty_from_msg(msg)
        if model is None:
            return
        self._duty = model
        self._seen['duty'] = max(self._seen['duty'], stamp_to_nanoseconds(msg.header.stamp))
        self._advance()

    def _on_joints(self, msg) -> None:
        if len(msg.velocity) < 1 or len(msg.position) < 1 or not (
                math.isfinite(msg.velocity[0]) and math.isfinite(msg.position[0])):
            return
        stamp_ns = stamp_to_nanoseconds(msg.header.stamp)
        if stamp_ns % self._delta_ns:
            return  # within an interval (a duty-cycle spin): only the boundaries count here
        self._joints[stamp_ns] = (float(msg.position[0]), float(msg.velocity[0]))
        for old in sorted(self._joints)[:-_JOINT_HISTORY]:
            del self._joints[old]
        self._check_executed(stamp_ns)
        self._advance()

    def _on_status(self, msg) -> None:
        stamp_ns, delivered_ns = tracker_status_from_msg(msg)
        self._statuses[stamp_ns] = delivered_ns
        for old in sorted(self._statuses)[:-_JOINT_HISTORY]:
            del self._statuses[old]
        if self._next_ns is None:
            # The first update is at the first boundary at or after the tracker's start.
            self._next_ns = -(-stamp_ns // self._delta_ns) * self._delta_ns
        self._advance()

    def _measured(self, t: int) -> bool:
        """Whether the measurements of boundary t [ns] are in (module docstring)."""
        if not self._statuses:
            if self._status_sub.get_publisher_count() > 0:
                return False  # a tracker that says when it is done: wait for it
            return self._seen['tip'] >= t and self._seen['anatomy'] >= t
        due = [s for s in self._statuses if s >= t]
        if not due:
            return False
        delivered = self._statuses[min(due)]
        return delivered is None or (self._seen['tip'] >= delivered
                                     and self._seen['anatomy'] >= delivered)

    def _check_executed(self, t_ns: int) -> None:
        """
        Take back the motion sent for boundary t_ns if the device's joint state shows it still.

        The device refuses a command that came late and holds: the procedure then counts
        that interval as a hold (ReplanningProcedure.not_executed). Without a joint state for
        t_ns the command counts as executed. A retraction with the needle already out is not
        taken back: the procedure's depth is then ahead of the device's, and it goes on
        retracting to zero (and is done) as before.
        """
        command, joints = self._sent.get(t_ns), self._joints.get(t_ns)
        if command is None or joints is None or command.kind == 'hold':
            return
        depth, speed = joints
        if abs(speed) > _STILL or command.kind == 'retract' and depth <= _OUT:
            return
        hold = self._procedure.not_executed(t_ns / _NS_PER_S)
        if hold is None:
            return
        self._sent[t_ns] = hold
        self._counts['commands_not_executed'] += 1
        self.get_logger().warning(f'the device did not execute the {command.kind} at '
                                  f'{t_ns / _NS_PER_S:g} s (it came late: the device held); '
                                  'replanning from there')
        if command.kind == 'insert':
            self._depth -= command.length
            self._rotation -= command.phi
        else:
            self._depth += command.length
        if self._in_flight is command:
            self._in_flight = hold

    def _take(self, stamp_ns: int, measurement: object) -> None:
        """Observe a measurement now if it is not after the next update, else queue it."""
        if self._next_ns is None:
            # The first update is at the first boundary at or after the first measurement.
            self._next_ns = -(-stamp_ns // self._delta_ns) * self._delta_ns
        if stamp_ns <= self._next_ns:
            self._observe(measurement)
        else:
            self._queue.append((stamp_ns, len(self._queue), measurement))

    def _observe(self, measurement: object) -> None:
        if isinstance(measurement, TipMeasurement):
            self._procedure.observe_tip(measurement)
            self._tip = measurement
        else:
            self._procedure.observe_anatomy(measurement)
            self._anatomy = measurement

    # -- updates ----------------------------------------------------------------------------

    def _ready(self) -> bool:
        t = self._next_ns
        if not self._measured(t):  # the usual answer within a clock step: checked first
            return False
        # kappa_max and the duty-cycle relation of boundary t; before any relation came (a
        # bag or an estimator without it, or its first message lost to a late match) the
        # thesis' linear one, which is also what the estimator starts from.
        kappa_ok = self._updates == 0 or self._seen['kappa'] >= t and (
            self._seen['duty'] >= t or self._duty is None)
        # Whether the motion in flight was executed: the device's joint state at t, when a
        # device publishes one (a bag without it, or no device: taken as executed).
        moving = self._in_flight is not None and self._in_flight.kind != 'hold'
        joints_ok = (not moving or t in self._joints
                     or self._joints_sub.get_publisher_count() == 0)
        return kappa_ok and joints_ok

    def _advance(self) -> None:
        if self._next_ns is None:
            return
        newest = min(self._seen['tip'], self._seen['anatomy'])
        if newest - self._next_ns > MAX_CATCH_UP * self._delta_ns:
            self.get_logger().warning(f'measurements jumped to {newest / _NS_PER_S:g} s: '
                                      f'updates from {self._next_ns / _NS_PER_S:g} s skipped')
            self._next_ns = int(newest) // self._delta_ns * self._delta_ns
        while self._ready():
            self._update()

    def _on_fallback(self) -> None:
        if self._next_ns is None:
            return
        now_ns = self.get_clock().now().nanoseconds
        if now_ns - self._next_ns > MAX_CATCH_UP * self._delta_ns:
            self.get_logger().warning(f'clock at {now_ns / _NS_PER_S:g} s, far after the next '
                                      f'update ({self._next_ns / _NS_PER_S:g} s): skipped ahead')
            self._next_ns = now_ns // self._delta_ns * self._delta_ns
        if now_ns >= self._next_ns + self._fallback_ns:
            # One update per tick, each with what there is (the procedure holds on stale data).
            self._counts['late_updates'] += 1
            self.get_logger().warning(f'measurements of {self._next_ns / _NS_PER_S:g} s '
                                      'incomplete: updating with what there is')
            self._update()

    def _update(self) -> None:
        """Update the procedure at the next boundary and publish what it gives."""
        t_ns = self._next_ns
        t = t_ns / _NS_PER_S
        wall0 = time.perf_counter()
        self._started_pub.publish(Header(stamp=nanoseconds_to_stamp(t_ns), frame_id='world'))
        if self._updates == 0:
            self._events_pub.publish(event_to_msg({
                'event': 'procedure_started', 'strategy': self._strategy, 'seed': self._seed,
                'scene': self._scene.name, 'delta': self._delta, 'stamp': t}))
        command, events = self._procedure.update(t, self._tip, self._anatomy, self._kappa,
                                                 self._in_flight, self._duty)
        if self._delay_s > 0.0 and self._delay_from_ns <= t_ns < self._delay_to_ns:
            time.sleep(self._delay_s)  # fault injection: planning that overruns its deadline
        for event in events:
            self._events_pub.publish(event_to_msg(event.to_dict()))
            if event.event == 'entry_aim':  # the device's typed command; the log keeps JSON
                rotation, position = entry_aim(event)
                aim = make_pose(rotation, self._scene.entry_position if position is None
                                else position)
                self._aim_pub.publish(pose_to_msg(aim, seconds_to_stamp(event.stamp)))
        self._command_pub.publish(interval_command_to_msg(command, self._depth, self._rotation))
        if command.kind == 'insert':
            self._depth += command.length
            self._rotation += command.phi
        elif command.kind == 'retract':
            self._depth -= command.length
        else:
            self._counts['holds'] += 1
        self._in_flight = command
        self._sent[round(command.stamp * _NS_PER_S)] = command
        for old in sorted(self._sent)[:-_JOINT_HISTORY]:
            del self._sent[old]
        self._check_executed(round(command.stamp * _NS_PER_S))  # a late one: held already
        self._updates += 1
        self._next_ns = t_ns + self._delta_ns
        wall_s = time.perf_counter() - wall0
        late_s = (self.get_clock().now().nanoseconds - t_ns) / _NS_PER_S
        missed = max(wall_s, late_s) > 0.5 * self._delta
        if missed:
            self._counts['deadline_misses'] += 1
            self.get_logger().warning(
                f'deadline missed at {t:g} s: command out {late_s:.3f} s (node clock) and '
                f'{wall_s:.3f} s (wall) after the boundary, limit {0.5 * self._delta:g} s')
        # Hundreds of poses each: as bytes (ros/cdr.py), 10x cheaper than rclpy's messages.
        self._plan_pub.publish(positions_to_path_cdr(self._procedure.planned_path(), t_ns))
        self._markers_pub.publish(plan_tree_to_cdr(self._procedure.tree_segments(), t_ns))
        self._publish_status('WARN' if missed else 'OK',
                             'deadline missed' if missed else 'replanning',
                             {'replan_latency_s': self._procedure.replan_latencies[-1],
                              'update_wall_s': wall_s, 'command_delay_s': late_s})
        # Measurements that waited for this update belong before the next one.
        queued = sorted(q for q in self._queue if q[0] <= self._next_ns)
        self._queue = [q for q in self._queue if q[0] > self._next_ns]
        for _, _, measurement in queued:
            self._observe(measurement)

    def _publish_status(self, level: str, message: str, extra: dict) -> None:
        values = {**extra, 'updates': self._updates, 'kappa_max': self._kappa,
                  'unvisited': len(self._procedure.unvisited), 'done': self._procedure.done,
                  **self._counts}
        now = self.get_clock().now()
        self._diag_pub.publish(diagnostics_to_msg(now, NODE_NAME, level, message, values))
        self._status_ns = now.nanoseconds

    def _on_diagnostics_tick(self) -> None:
        # Each update reports itself (one replan_latency_s per replanning); this fills gaps.
        quiet_ns = round(max(DIAGNOSTICS_PERIOD_S, self._delta) * _NS_PER_S) + self._fallback_ns
        now_ns = self.get_clock().now().nanoseconds
        if self._status_ns is None or now_ns - self._status_ns > quiet_ns:
            self._publish_status('WARN', 'waiting for measurements', {})


def main(args=None) -> int:
    """Run the node; exit code 2 (one error line, no traceback) on a bad parameter."""
    return run_node(ReplannerNode, NODE_NAME, args)


if __name__ == '__main__':
    sys.exit(main())
