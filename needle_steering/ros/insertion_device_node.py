"""
Insertion device node: the simulated needle in tissue, the only node that knows the truth.

A thin shell over core.needle_sim.NeedleInTissue. It executes each interval's command
(`/needle/command`, a trajectory_msgs/JointTrajectory of the duty-cycled v/omega profile,
conversions.interval_command_from_msg) on the simulated tissue, and publishes the truth:
`/sim/tip_pose` and `/sim/targets` at every multiple of `publish_period` on the node clock
(the tracking period by default), `/sim/scene` (the scene YAML, latched), its joint state
(`/needle/joint_states`: insertion depth [m] and shaft rotation [rad], at every interval
boundary) and `/diagnostics`.

Time. Intervals are [k delta, (k + 1) delta) on the node clock. At a boundary the device first
publishes the truth there (the pose at the end of the previous interval), then points the
needle if an `entry_aim` event (on `/needle/events`, from the replanner) is due, then executes
the command stamped at that boundary. A command is only ever executed at its own boundary: a
late one (arriving after its interval began), one off the interval grid or of another length
is refused and counted, and an interval without a command is a hold. Truth ticks are caught
up in order (a clock step above the period; on simulated time they run at every /clock step,
clock_ticks), so every stamp of the grid is published. A subscription of `/sim/tip_pose` that
matches after the first tick (a tracker restarted by the orchestrator, respawn.py) is handed
the newest truth again, same stamp, at once and REPUBLISH_COUNT - 1 more times in wall time
(best effort: the new reader may not know the device yet when the first copy arrives): the
topic is volatile, and without it the restarted tracker could not take the sample the lockstep
clock waits for. A repeat changes nothing for a subscriber that has it. The tissue's
randomness comes from np.random.default_rng([seed, 0]), as in the in-process loop
(core.closed_loop).

Safety. The hard limits (workspace, max_depth, max_speed) are NeedleInTissue's: a command it
refuses or shortens is reported in diagnostics (WARN) with what was applied. Watchdog: after
`watchdog_intervals` intervals without a fresh command the device reports the stale state
(WARN) and holds until a command arrives. When the true tip comes within the scene's
safety_margin of an obstacle, a `safety_margin_violation` event goes out on `/needle/events`
(once per approach; diagnostics ERROR while it lasts).
"""

from __future__ import annotations

import math
import sys

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseArray, PoseStamped
import numpy as np
from rcl_interfaces.msg import IntegerRange, ParameterDescriptor
from rclpy.clock import Clock, ClockType
from rclpy.event_handler import PublisherEventCallbacks
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from trajectory_msgs.msg import JointTrajectory

from .clock_ticks import create_ticks
from .conversions import (diagnostics_to_msg, event_from_msg, event_to_msg,
                          interval_command_from_msg, joint_state_to_msg, nanoseconds_to_stamp,
                          pose_to_msg, positions_to_pose_array, stamp_to_nanoseconds)
from .node_main import declare_delta, declare_scene, declare_seed, float_range, run_node
from .qos import COMMAND_TOPIC, JOINT_STATES_TOPIC, SCENE_TOPIC, TOPIC_QOS
from ..core.datatypes import IntervalCommand
from ..core.needle_sim import NeedleInTissue

NODE_NAME = 'insertion_device'
DIAGNOSTICS_PERIOD_S = 1.0
RNG_STREAM = 0  # np.random.default_rng([seed, 0]), as core.closed_loop
EVENTS_TOPIC = '/needle/events'
_NS_PER_S = 10**9
_COMMAND_QUEUE = 8       # commands kept for future boundaries
_LENGTH_TOL = 1e-12      # [m] an applied length this much shorter was limited
REPUBLISH_COUNT = 4      # copies of the newest truth for a late subscriber
REPUBLISH_PERIOD_S = 0.25  # wall [s] between them


class InsertionDeviceNode(Node):
    """Execute interval commands on the simulated needle and publish the truth."""

    def __init__(self, **kwargs) -> None:
        """
        Declare the parameters, create the simulated needle and start the truth timer.

        :param kwargs: passed to Node (context=, parameter_overrides=, cli_args=, ...)
        :raises SceneError: scene_file missing or malformed
        :raises ParameterException: a parameter of the wrong type or out of range
        """
        super().__init__(NODE_NAME, **kwargs)
        scene_file, self._scene = declare_scene(
            self, 'scene YAML (contracts/scene.md), including the tissue and the '
                  'target and obstacle motions (the truth)')
        seed = declare_seed(
            self, 'random seed; the tissue perturbations come from '
                  'default_rng([seed, 0])')
        delta = declare_delta(
            self, 'interval Delta [s]; commands run at k Delta on the node clock')
        publish_period = self.declare_parameter(
            'publish_period', 0.0, ParameterDescriptor(
                description='period of /sim/tip_pose and /sim/targets [s]; 0: the scene\'s '
                            'tracking period (the tracker samples each truth once); it should '
                            'divide the tracking period and delta',
                floating_point_range=float_range(0.0, 1.0))).value
        max_depth = self.declare_parameter(
            'max_depth', 0.0, ParameterDescriptor(
                description='largest insertion depth along the needle [m]; 0: no limit '
                            'beyond the workspace', floating_point_range=float_range(0.0, 10.0))
        ).value
        max_speed = self.declare_parameter(
            'max_speed', 0.02, ParameterDescriptor(
                description='largest insertion or retraction speed [m/s]',
                floating_point_range=float_range(0.0001, 1.0))).value
        self._watchdog_intervals = self.declare_parameter(
            'watchdog_intervals', 2, ParameterDescriptor(
                description='intervals without a fresh command before the watchdog reports '
                            'the device stale (it holds meanwhile)',
                integer_range=[IntegerRange(from_value=1, to_value=100, step=1)])).value
        with open(scene_file, encoding='utf-8-sig') as stream:
            scene_text = stream.read()
        self._sim = NeedleInTissue(self._scene, np.random.default_rng([seed, RNG_STREAM]),
                                   max_depth if max_depth > 0.0 else None, max_speed)
        self._delta_ns = round(delta * _NS_PER_S)
        tracker_ns = round(_NS_PER_S / self._scene.tracking.rate_hz)
        if publish_period <= 0.0:
            publish_period = tracker_ns / _NS_PER_S
        self._period_ns = round(publish_period * _NS_PER_S)
        if tracker_ns % self._period_ns or self._delta_ns % self._period_ns:
            self.get_logger().warning(
                f'publish_period {publish_period:g} s does not divide the tracker period '
                f'({tracker_ns / _NS_PER_S:g} s) and delta ({delta:g} s): the tracker will '
                'measure older truth')
        # The truth grid starts at the clock's time now (0 on simulated time before /clock).
        now_ns = self.get_clock().now().nanoseconds
        self._next_tick_ns = now_ns // self._period_ns * self._period_ns
        self._last_boundary_ns: int | None = None
        self._commands: dict[int, IntervalCommand] = {}
        self._aims: dict[int, np.ndarray] = {}
        self._rotation = 0.0            # shaft rotation: the bevel turns applied [rad]
        self._commanded_once = False
        self._without_command = 0       # intervals in a row without a fresh command
        self._in_margin = False
        self._min_clearance = math.inf
        self._counts = {'commands_received': 0, 'commands_executed': 0, 'commands_refused': 0,
                        'commands_limited': 0, 'commands_late': 0, 'commands_rejected': 0,
                        'aims_applied': 0, 'aims_refused': 0, 'safety_violations': 0}

        self._last_truth: PoseStamped | None = None
        self._republish_left = 0
        self._republish_timer = None
        self._tip_pub = self.create_publisher(
            PoseStamped, '/sim/tip_pose', TOPIC_QOS['/sim/tip_pose'],
            event_callbacks=PublisherEventCallbacks(matched=self._on_tip_matched))
        self._targets_pub = self.create_publisher(PoseArray, '/sim/targets',
                                                  TOPIC_QOS['/sim/targets'])
        self._scene_pub = self.create_publisher(String, SCENE_TOPIC, TOPIC_QOS[SCENE_TOPIC])
        self._joints_pub = self.create_publisher(JointState, JOINT_STATES_TOPIC,
                                                 TOPIC_QOS[JOINT_STATES_TOPIC])
        self._events_pub = self.create_publisher(String, EVENTS_TOPIC, TOPIC_QOS[EVENTS_TOPIC])
        self._diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics',
                                               TOPIC_QOS['/diagnostics'])
        self._command_sub = self.create_subscription(
            JointTrajectory, COMMAND_TOPIC, self._on_command, TOPIC_QOS[COMMAND_TOPIC])
        self._events_sub = self.create_subscription(
            String, EVENTS_TOPIC, self._on_event, TOPIC_QOS[EVENTS_TOPIC])
        self._scene_pub.publish(String(data=scene_text))
        self._ticks = create_ticks(self, publish_period, self._on_tick)
        self._diag_timer = self.create_timer(DIAGNOSTICS_PERIOD_S, self._publish_diagnostics)

    @property
    def counts(self) -> dict[str, int]:
        """Commands received, executed, refused, limited, late and rejected; aims; violations."""
        return dict(self._counts)

    @property
    def watchdog(self) -> str:
        """'waiting' (no command yet), 'ok' or 'stale' (no fresh command for long: holding)."""
        if not self._commanded_once:
            return 'waiting'
        return 'stale' if self._without_command >= self._watchdog_intervals else 'ok'

    # -- messages in ------------------------------------------------------------------------

    def _on_command(self, msg: JointTrajectory) -> None:
        try:
            command = interval_command_from_msg(msg)
        except ValueError as exc:
            self._refuse('commands_rejected', f'command rejected: {exc}')
            return
        stamp_ns = stamp_to_nanoseconds(msg.header.stamp)
        duration_ns = stamp_to_nanoseconds(msg.points[-1].time_from_start)
        self._counts['commands_received'] += 1
        if stamp_ns % self._delta_ns or abs(duration_ns - self._delta_ns) > 1:
            self._refuse('commands_rejected', f'command at {stamp_ns / _NS_PER_S:g} s for '
                         f'{duration_ns / _NS_PER_S:g} s is not one interval of the grid')
            return
        if self._last_boundary_ns is not None and stamp_ns <= self._last_boundary_ns:
            self._refuse('commands_late', f'command for {stamp_ns / _NS_PER_S:g} s arrived '
                         'after its interval began: refused')
            return
        self._commands[stamp_ns] = command
        for extra in sorted(self._commands)[_COMMAND_QUEUE:]:
            del self._commands[extra]

    def _on_event(self, msg: String) -> None:
        try:
            event = event_from_msg(msg)
        except ValueError:
            return
        if event['event'] != 'entry_aim':
            return
        try:
            rotation = np.array(event['rotation'], dtype=float).reshape(3, 3)
            stamp_ns = round(float(event['stamp']) * _NS_PER_S)
        except (KeyError, TypeError, ValueError):
            self._refuse('aims_refused', f'malformed entry_aim event: {msg.data[:80]}')
            return
        self._aims[stamp_ns] = rotation

    def _refuse(self, counter: str, message: str) -> None:
        self._counts[counter] += 1
        self.get_logger().warning(message)
        # At once, not at the next periodic status: each refusal is a WARN naming it.
        self._publish_diagnostics(message)

    # -- the truth timeline -----------------------------------------------------------------

    def _on_tick(self) -> None:
        now_ns = self.get_clock().now().nanoseconds
        if now_ns - self._next_tick_ns > self._delta_ns:
            # More than an interval behind (the clock jumped): no point replaying it.
            self.get_logger().warning(f'clock jumped to {now_ns / _NS_PER_S:g} s: truth ticks '
                                      f'from {self._next_tick_ns / _NS_PER_S:g} s skipped')
            self._next_tick_ns = now_ns // self._period_ns * self._period_ns
        while self._next_tick_ns <= now_ns:
            tick_ns = self._next_tick_ns
            self._next_tick_ns += self._period_ns
            self._publish_truth(tick_ns)
            if tick_ns % self._delta_ns == 0:
                self._boundary(tick_ns)

    def _publish_truth(self, tick_ns: int) -> None:
        t = tick_ns / _NS_PER_S
        stamp = nanoseconds_to_stamp(tick_ns)
        pose = self._sim.pose_at(t)
        self._last_truth = pose_to_msg(pose, stamp)
        self._tip_pub.publish(self._last_truth)
        self._targets_pub.publish(positions_to_pose_array(self._sim.targets_at(t), stamp))
        obstacles = self._sim.obstacles_at(t)
        if not len(obstacles):
            return
        distances = obstacles.distances(pose[:3, 3])
        nearest = int(np.argmin(distances))
        clearance = float(distances[nearest])
        self._min_clearance = min(self._min_clearance, clearance)
        inside = clearance < self._scene.safety_margin
        if inside and not self._in_margin:
            self._counts['safety_violations'] += 1
            self._events_pub.publish(event_to_msg({
                'event': 'safety_margin_violation', 'stamp': t,
                'obstacle': obstacles.names[nearest], 'clearance_m': clearance,
                'safety_margin_m': self._scene.safety_margin}))
            self.get_logger().error(f'true tip {clearance * 1e3:.3f} mm from obstacle '
                                    f'{obstacles.names[nearest]} (safety margin '
                                    f'{self._scene.safety_margin * 1e3:.3f} mm)')
        self._in_margin = inside

    def _on_tip_matched(self, info) -> None:
        """Hand a subscriber that joined late the newest truth (a restarted tracker)."""
        if info.current_count_change <= 0 or self._last_truth is None:
            return
        self._tip_pub.publish(self._last_truth)
        self._republish_left = REPUBLISH_COUNT - 1
        if self._republish_timer is None:  # wall time: the lockstep clock holds meanwhile
            self._republish_timer = self.create_timer(
                REPUBLISH_PERIOD_S, self._republish,
                clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _republish(self) -> None:
        if self._republish_left > 0 and self._last_truth is not None:
            self._tip_pub.publish(self._last_truth)
            self._republish_left -= 1
        if self._republish_left <= 0:
            self.destroy_timer(self._republish_timer)
            self._republish_timer = None

    def _boundary(self, tick_ns: int) -> None:
        """Aim if due, then execute this boundary's command (a hold without one)."""
        previous = self._last_boundary_ns
        self._last_boundary_ns = tick_ns
        t = tick_ns / _NS_PER_S
        for stamp_ns in sorted(self._aims):
            if stamp_ns > tick_ns:
                break
            rotation = self._aims.pop(stamp_ns)
            if previous is not None and stamp_ns <= previous:
                self._refuse('aims_refused', f'entry_aim for {stamp_ns / _NS_PER_S:g} s came '
                             'late: ignored')
            elif self._sim.aim(rotation):
                self._counts['aims_applied'] += 1
            else:
                self._refuse('aims_refused', 'entry_aim refused: the needle is in the tissue '
                             'or the rotation is not one')
        for stale in [s for s in self._commands if s < tick_ns]:
            del self._commands[stale]
        command = self._commands.pop(tick_ns, None)
        if command is None:
            self._without_command += 1
            if self._commanded_once and self._without_command == self._watchdog_intervals:
                self.get_logger().warning(f'watchdog: no command for {self._without_command} '
                                          'intervals, holding')
            command = IntervalCommand(t, self._delta_ns / _NS_PER_S, 'hold',
                                      seq=tick_ns // self._delta_ns)
        else:
            if self.watchdog == 'stale':
                self.get_logger().info('watchdog: commands are back')
            self._commanded_once = True
            self._without_command = 0
            self._counts['commands_executed'] += 1
        depth_before = self._sim.depth
        applied = self._sim.execute(command)
        if applied.kind != command.kind:
            self._refuse('commands_refused', f'{command.kind} at {t:g} s refused: held')
        elif applied.length < command.length - _LENGTH_TOL:
            self._refuse('commands_limited', f'{command.kind} at {t:g} s limited to '
                         f'{applied.length * 1e3:.3f} of {command.length * 1e3:.3f} mm '
                         '(hard limits: speed, depth, workspace)')
        self._rotation += applied.phi
        joints = joint_state_to_msg(depth_before, self._rotation, nanoseconds_to_stamp(tick_ns))
        speed = (applied.depth - depth_before) / applied.duration
        joints.velocity = [speed, 0.0]
        self._joints_pub.publish(joints)

    def _publish_diagnostics(self, refusal: str = '') -> None:
        level, message = 'OK', 'executing commands'
        if not self._commanded_once:
            message = 'waiting for the first command'
        if self.watchdog == 'stale':
            level, message = 'WARN', (f'watchdog: no command for {self._without_command} '
                                      'intervals, holding')
        if refusal:
            level, message = 'WARN', refusal
        if self._in_margin:
            level, message = 'ERROR', ('true tip within the safety margin of an obstacle'
                                       + (f'; {refusal}' if refusal else ''))
        values = {'depth_m': self._sim.depth, 'insertion_length_m': self._sim.insertion_length,
                  'rotation_rad': self._rotation, 'watchdog': self.watchdog,
                  'intervals_without_command': self._without_command,
                  'min_clearance_m': self._min_clearance, **self._counts}
        self._diag_pub.publish(diagnostics_to_msg(self.get_clock().now(), NODE_NAME, level,
                                                  message, values, hardware_id='simulated'))


def main(args=None) -> int:
    """Run the node; exit code 2 (one error line, no traceback) on a bad parameter."""
    return run_node(InsertionDeviceNode, NODE_NAME, args)


if __name__ == '__main__':
    sys.exit(main())
