"""
Insertion device node: the simulated needle in tissue, the only node that knows the truth.

A managed (lifecycle) node and a thin shell over core.needle_sim.NeedleInTissue, as a ROS 2
driver of real hardware is. `configure` loads the scene and the simulated tissue and starts
publishing the truth and the encoders; `activate` starts executing commands; `deactivate`
holds the needle where it is (commands are refused and counted); `cleanup` and `shutdown`
release everything. The orchestrator drives the transitions (lifecycle_msgs services
`~/change_state`, `~/get_state`) and starts the clock only once the device is active; every
transition goes out on `~/transition_event`, which the bag records.

It executes each interval's command (`needle/command`, a trajectory_msgs/JointTrajectory of
the duty-cycled v/omega profile, conversions.interval_command_from_msg) on the simulated
tissue, points the needle as `needle/entry_aim` says (geometry_msgs/PoseStamped: the entry
point and the needle frame to enter with, applied at the first boundary at or after its
stamp; the needle moves there only when fully retracted and only to an entry point of the
scene, an `entry_set` or `entry_refused` event on `needle/events` says which), and publishes
the truth: `sim/tip_pose` and
`sim/targets` at every multiple of `publish_period` on the node clock (the tracking period by
default), `sim/scene` (the scene YAML, latched), the encoders and `diagnostics`.

Encoders: `needle/joint_states` (sensor_msgs/JointState over 'insertion' [m] and
'rotation' [rad], the shaft angle with every duty-cycle spin) at every change of the joint
velocities: each interval boundary (the bevel turn of an insertion is instantaneous, so the
position there is after it), each start and end of a duty-cycle spin, and where a hard limit
stopped the motion. Position is the encoder reading at the stamp, velocity the joint
velocities from the stamp on (what ran, not what was asked). Each is published once the node
clock has reached its stamp.

Time. Intervals are [k delta, (k + 1) delta) on the node clock. At a boundary the device first
publishes the truth there (the pose at the end of the previous interval), then points the
needle if an aim is due, then executes the command stamped at that boundary. A command is
only ever executed at its own boundary: a late one (arriving after its interval began), one
off the interval grid or of another length is refused and counted, and an interval without a
command is a hold. Truth ticks are caught up in order (a clock step above the period; on
simulated time they run at every /clock step, clock_ticks), so every stamp of the grid is
published. A subscription of `sim/tip_pose` that matches after the first tick (a tracker
restarted by the orchestrator, respawn.py) is handed the newest truth again, same stamp, at
once and REPUBLISH_COUNT - 1 more times in wall time (best effort: the new reader may not know
the device yet when the first copy arrives): the topic is volatile, and without it the
restarted tracker could not take the sample the lockstep clock waits for. A repeat changes
nothing for a subscriber that has it. The tissue's randomness comes from
np.random.default_rng([seed, 0]), as in the in-process loop (core.closed_loop).

World (docs/world.md). The device is the needle in the tissue of the scene's world (parameter
`world` overrides its preset): torsion, the true kappa0 and duty-cycle relation, the anatomy's
breathing and push (core.anatomy.Anatomy(world, seed), as in process). `/sim/scene` carries the
scene file, with `world.preset` set to the override when there is one. Its joint `rotation` is
the encoder: the base's rotations, not the tip's.

Safety. The hard limits (workspace, max_depth, max_speed) are NeedleInTissue's: a command it
refuses or shortens is reported in diagnostics (WARN) with what was applied. Watchdog: after
`watchdog_intervals` intervals without a fresh command the device reports the stale state
(WARN) and holds until a command arrives. When the true tip comes within the scene's
safety_margin of an obstacle, a `safety_margin_violation` event goes out on `needle/events`
(once per approach; diagnostics ERROR while it lasts).

Parameters: those the simulated device is built from at configure are read-only (a change
could not take effect); `watchdog_intervals` takes effect at once (parameter callback).
"""

from __future__ import annotations

import math
import sys

import numpy as np
from rcl_interfaces.msg import IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.event_handler import PublisherEventCallbacks
from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn
from std_msgs.msg import Header, String
import yaml

from . import graph
from .clock_ticks import create_ticks
from .conversions import (command_from_msg, diagnostics_to_msg, event_to_msg,
                          interval_command_from_msg, joint_state_to_cdr, pose_from_msg,
                          poses_to_cdr, positions_to_cdr, stamp_to_nanoseconds)
from .node_main import (declare_delta, declare_reliable_sensors, declare_seed, declare_world,
                        Endpoints, float_range, load_scene_file, read_only, run_node)
from ..core.anatomy import Anatomy, TrueClearance
from ..core.datatypes import IntervalCommand
from ..core.encoders import encoder_readings
from ..core.needle_sim import NeedleInTissue
from ..core.world import TISSUE_STREAM

NODE_NAME = 'insertion_device'
DIAGNOSTICS_PERIOD_S = 1.0
RNG_STREAM = TISSUE_STREAM  # np.random.default_rng([seed, 0]), as core.closed_loop
_NS_PER_S = 10**9
_COMMAND_QUEUE = 8       # commands kept for future boundaries
_LENGTH_TOL = 1e-12      # [m] an applied length this much shorter was limited
REPUBLISH_COUNT = 4      # copies of the newest truth for a late subscriber
REPUBLISH_PERIOD_S = 0.25  # wall [s] between them


class InsertionDeviceNode(LifecycleNode):
    """Execute interval commands on the simulated needle and publish the truth (managed)."""

    def __init__(self, **kwargs) -> None:
        """
        Declare the parameters; the scene and the simulated needle come at configure.

        :param kwargs: passed to LifecycleNode (context=, parameter_overrides=, cli_args=, ...)
        :raises ParameterException: a parameter of the wrong type or out of range
        """
        super().__init__(NODE_NAME, **kwargs)
        self._scene_file = self.declare_parameter('scene_file', '', read_only(
            'scene YAML (docs/scene.md), including the tissue, the target and obstacle '
            'motions and the world (the truth); loaded at configure')).value
        self._world = declare_world(self)
        self._seed = declare_seed(
            self, 'random seed; the tissue perturbations come from default_rng([seed, 0])')
        self._delta = declare_delta(
            self, 'interval Delta [s]; commands run at k Delta on the node clock')
        self._publish_period = self.declare_parameter(
            'publish_period', 0.0, read_only(
                'period of sim/tip_pose and sim/targets [s]; 0: the scene\'s tracking period '
                '(the tracker samples each truth once); it should divide the tracking period '
                'and delta', floating_point_range=float_range(0.0, 1.0))).value
        self._max_depth = self.declare_parameter(
            'max_depth', 0.0, read_only(
                'largest insertion depth along the needle [m]; 0: no limit beyond the '
                'workspace', floating_point_range=float_range(0.0, 10.0))).value
        self._max_speed = self.declare_parameter(
            'max_speed', 0.02, read_only(
                'largest insertion or retraction speed [m/s]',
                floating_point_range=float_range(0.0001, 1.0))).value
        self._watchdog_intervals = self.declare_parameter(
            'watchdog_intervals', 2, ParameterDescriptor(
                description='intervals without a fresh command before the watchdog reports '
                            'the device stale (it holds meanwhile); takes effect at once',
                integer_range=[IntegerRange(from_value=1, to_value=100, step=1)])).value
        declare_reliable_sensors(self)  # (its endpoints come at configure)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._active = False
        self._sim: NeedleInTissue | None = None
        self._endpoints: list = []
        self._counts = self._zero_counts()

    @staticmethod
    def _zero_counts() -> dict[str, int]:
        return {'commands_received': 0, 'commands_executed': 0, 'commands_refused': 0,
                'commands_limited': 0, 'commands_late': 0, 'commands_rejected': 0,
                'commands_inactive': 0, 'aims_applied': 0, 'aims_refused': 0,
                'safety_violations': 0}

    def _on_set_parameters(self, parameters) -> SetParametersResult:
        # Read-only ones never reach here (rclpy refuses them); the rest take effect now.
        for parameter in parameters:
            if parameter.name == 'watchdog_intervals':
                self._watchdog_intervals = parameter.value
        return SetParametersResult(successful=True)

    # -- lifecycle ----------------------------------------------------------------------------

    def on_configure(self, state) -> TransitionCallbackReturn:
        """Load the scene and the simulated tissue; publish the truth and the encoders."""
        try:
            scene_file, self._scene = load_scene_file(self._scene_file, self._world)
            with open(scene_file, encoding='utf-8-sig') as stream:
                scene_text = _with_world(stream.read(), self._world)
        except Exception as exc:  # noqa: BLE001 - SceneError, OSError: configure fails
            self.get_logger().error(f'cannot configure: {exc}')
            return TransitionCallbackReturn.FAILURE
        max_depth = self._max_depth if self._max_depth > 0.0 else None
        self._sim = NeedleInTissue(self._scene, np.random.default_rng([self._seed, RNG_STREAM]),
                                   max_depth, self._max_speed,
                                   Anatomy(self._scene.world, self._seed))
        self._clearance = TrueClearance(self._scene.world, self._sim.anatomy)
        self._delta_ns = round(self._delta * _NS_PER_S)
        tracker_ns = round(_NS_PER_S / self._scene.tracking.rate_hz)
        publish_period = self._publish_period
        if publish_period <= 0.0:
            publish_period = tracker_ns / _NS_PER_S
        self._period_ns = round(publish_period * _NS_PER_S)
        if tracker_ns % self._period_ns or self._delta_ns % self._period_ns:
            self.get_logger().warning(
                f'publish_period {publish_period:g} s does not divide the tracker period '
                f'({tracker_ns / _NS_PER_S:g} s) and delta ({self._delta:g} s): the tracker '
                'will measure older truth')
        # The truth grid starts at the clock's time now (0 on simulated time before /clock).
        now_ns = self.get_clock().now().nanoseconds
        self._next_tick_ns = now_ns // self._period_ns * self._period_ns
        self._last_boundary_ns: int | None = None
        self._commands: dict[int, tuple[IntervalCommand, list]] = {}
        self._aims: dict[int, np.ndarray] = {}
        self._rotation = 0.0            # shaft angle, every bevel turn and spin [rad]
        self._encoder: list[tuple[int, float, float, float, float]] = []  # to publish
        self._commanded_once = False
        self._without_command = 0       # intervals in a row without a fresh command
        self._in_margin = False
        self._min_clearance = math.inf
        self._counts = self._zero_counts()

        self._last_truth = None         # the newest sim/tip_pose message
        self._republish_left = 0
        self._republish_timer = None
        self._endpoint_set = endpoints = Endpoints(self, NODE_NAME)
        self._tip_pub = endpoints.publisher(
            graph.SIM_TIP_POSE,
            event_callbacks=PublisherEventCallbacks(matched=self._on_tip_matched))
        self._targets_pub = endpoints.publisher(graph.SIM_TARGETS)
        self._scene_pub = endpoints.publisher(graph.SCENE)
        self._joints_pub = endpoints.publisher(graph.JOINT_STATES)
        self._events_pub = endpoints.publisher(graph.EVENTS)
        self._diag_pub = endpoints.publisher(graph.DIAGNOSTICS)
        self._command_sub = endpoints.subscription(graph.COMMAND, self._on_command)
        self._aim_sub = endpoints.subscription(graph.ENTRY_AIM, self._on_aim)
        self._received_pub = endpoints.publisher(graph.COMMAND_RECEIVED)
        self._endpoints = [self._tip_pub, self._targets_pub, self._scene_pub, self._joints_pub,
                           self._events_pub, self._diag_pub, self._command_sub, self._aim_sub,
                           self._received_pub]
        self._scene_pub.publish(String(data=scene_text))
        self._ticks = create_ticks(self, publish_period, self._on_tick)
        self._diag_timer = self.create_timer(DIAGNOSTICS_PERIOD_S, self._publish_diagnostics)
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state) -> TransitionCallbackReturn:
        """Execute commands from the next boundary on."""
        self._active = True
        return TransitionCallbackReturn.SUCCESS

    def on_deactivate(self, state) -> TransitionCallbackReturn:
        """Hold the needle: later boundaries are holds, commands are refused."""
        self._active = False
        self._commands.clear()
        return TransitionCallbackReturn.SUCCESS

    def on_cleanup(self, state) -> TransitionCallbackReturn:
        """Release the simulated tissue and every endpoint."""
        self._release()
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state) -> TransitionCallbackReturn:
        """Release everything (from any state)."""
        self._active = False
        self._release()
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state) -> TransitionCallbackReturn:
        """Hold and release: back to unconfigured."""
        self._active = False
        self._release()
        return TransitionCallbackReturn.SUCCESS

    def _release(self) -> None:
        if self._sim is None:
            return
        if hasattr(self._ticks, 'unregister'):  # a clock jump callback (simulated time)
            self._ticks.unregister()
        else:
            self.destroy_timer(self._ticks)
        self._ticks = None
        self.destroy_timer(self._diag_timer)
        if self._republish_timer is not None:
            self.destroy_timer(self._republish_timer)
            self._republish_timer = None
        self._endpoint_set.destroy()
        for endpoint in self._endpoints:
            if hasattr(endpoint, 'publish'):
                self.destroy_publisher(endpoint)
            else:
                self.destroy_subscription(endpoint)
        self._endpoints = []
        self._sim = None

    @property
    def active(self) -> bool:
        """Whether the device executes commands (lifecycle state active)."""
        return self._active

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

    def _on_command(self, msg) -> None:
        outcome = self._take_command(msg)
        receipt = Header(stamp=msg.header.stamp, frame_id=outcome)
        self._received_pub.publish(receipt)

    def _take_command(self, msg) -> str:
        """Queue a command for its boundary or refuse it; return what was done with it."""
        try:
            command = interval_command_from_msg(msg)
            phases = command_from_msg(msg)
        except ValueError as exc:
            self._refuse('commands_rejected', f'command rejected: {exc}')
            return 'rejected'
        stamp_ns = stamp_to_nanoseconds(msg.header.stamp)
        duration_ns = stamp_to_nanoseconds(msg.points[-1].time_from_start)
        self._counts['commands_received'] += 1
        if not self._active:
            self._refuse('commands_inactive', f'command for {stamp_ns / _NS_PER_S:g} s '
                         'refused: the device is not active (holding)')
            return 'inactive'
        if stamp_ns % self._delta_ns or abs(duration_ns - self._delta_ns) > 1:
            self._refuse('commands_rejected', f'command at {stamp_ns / _NS_PER_S:g} s for '
                         f'{duration_ns / _NS_PER_S:g} s is not one interval of the grid')
            return 'rejected'
        if self._last_boundary_ns is not None and stamp_ns <= self._last_boundary_ns:
            self._refuse('commands_late', f'command for {stamp_ns / _NS_PER_S:g} s arrived '
                         'after its interval began: refused')
            return 'late'
        # The phase schedule in whole ns from the start, as the message gives it.
        starts = [stamp_to_nanoseconds(p.time_from_start) for p in msg.points]
        self._commands[stamp_ns] = (command, list(zip(starts, phases)))
        for extra in sorted(self._commands)[_COMMAND_QUEUE:]:
            del self._commands[extra]
        return 'queued'

    def _on_aim(self, msg) -> None:
        try:
            pose = pose_from_msg(msg)
        except ValueError:  # zero or non-finite quaternion
            pose = None
        if pose is None or not np.all(np.isfinite(pose)):
            self._refuse('aims_refused', 'malformed entry aim: refused')
            return
        self._aims[stamp_to_nanoseconds(msg.header.stamp)] = pose

    def _refuse(self, counter: str, message: str) -> None:
        self._counts[counter] += 1
        self.get_logger().warning(message)
        # At once, not at the next periodic status: each refusal is a WARN naming it.
        self._publish_diagnostics(message)

    # -- the truth timeline -----------------------------------------------------------------

    def _on_tick(self) -> None:
        if self._sim is None:
            return
        now_ns = self.get_clock().now().nanoseconds
        if now_ns - self._next_tick_ns > self._delta_ns:
            # More than an interval behind (the clock jumped): no point replaying it.
            self.get_logger().warning(f'clock jumped to {now_ns / _NS_PER_S:g} s: truth ticks '
                                      f'from {self._next_tick_ns / _NS_PER_S:g} s skipped')
            self._next_tick_ns = now_ns // self._period_ns * self._period_ns
        while self._next_tick_ns <= now_ns:
            # The ticks up to the next boundary (its truth still the interval's) at once: the
            # truth is vectorized over them, as core.closed_loop samples an interval's stamps.
            ticks = [self._next_tick_ns]
            while ticks[-1] % self._delta_ns and ticks[-1] + self._period_ns <= now_ns:
                ticks.append(ticks[-1] + self._period_ns)
            self._next_tick_ns = ticks[-1] + self._period_ns
            truth = self._truth(ticks)
            for tick_ns, (tip, targets, clearance) in zip(ticks, truth):
                self._publish_encoder(tick_ns - 1)  # what happened before this tick
                self._publish_truth(tick_ns, tip, targets, clearance)
                if tick_ns % self._delta_ns == 0:
                    self._boundary(tick_ns)
                self._publish_encoder(tick_ns)

    def _truth(self, ticks: list[int]) -> list[tuple]:
        """
        Return the true (tip pose, targets, (clearance, obstacle index)) at each tick.

        The tip poses as their messages' CDR bytes, converted at once (ros/cdr.py).
        """
        t = np.array(ticks, dtype=float) / _NS_PER_S
        poses, targets = self._sim.pose_at(t), self._sim.targets_at(t)
        distances = self._clearance.distances(t, poses[:, :3, 3])
        if distances.shape[1]:
            nearest = np.argmin(distances, axis=1)
            clearances = [(float(distances[k, j]), int(j)) for k, j in enumerate(nearest)]
        else:
            clearances = [None] * len(ticks)
        return list(zip(poses_to_cdr(poses, ticks), targets, clearances))

    def _publish_truth(self, tick_ns: int, pose_cdr: bytes, targets: np.ndarray,
                       nearest: tuple[float, int] | None) -> None:
        self._last_truth = pose_cdr  # bytes: the hot path (ros/cdr.py)
        self._tip_pub.publish(self._last_truth)
        self._targets_pub.publish(positions_to_cdr(targets, tick_ns))
        if nearest is None:
            return
        clearance, index = nearest
        self._min_clearance = min(self._min_clearance, clearance)
        inside = clearance < self._scene.safety_margin
        if inside and not self._in_margin:
            name = self._clearance.names[index]
            self._counts['safety_violations'] += 1
            self._events_pub.publish(event_to_msg({
                'event': 'safety_margin_violation', 'stamp': tick_ns / _NS_PER_S,
                'obstacle': name, 'clearance_m': clearance,
                'safety_margin_m': self._scene.safety_margin}))
            self.get_logger().error(f'true tip {clearance * 1e3:.3f} mm from obstacle {name} '
                                    f'(safety margin {self._scene.safety_margin * 1e3:.3f} mm)')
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
            pose = self._aims.pop(stamp_ns)
            if previous is not None and stamp_ns <= previous:
                self._refuse('aims_refused', f'entry_aim for {stamp_ns / _NS_PER_S:g} s came '
                             'late: ignored')
                continue
            # Point the needle and move it to the entry point (core.needle_sim.move_entry);
            # the event says where the next insertion starts, or why it stays.
            event = self._sim.move_entry(t, pose[:3, :3], pose[:3, 3])
            self._events_pub.publish(event_to_msg(event.to_dict()))
            if event.event == 'entry_set':
                self._counts['aims_applied'] += 1
            else:
                self._refuse('aims_refused', f'entry_aim refused: {event.extra["reason"]}')
        for stale in [s for s in self._commands if s < tick_ns]:
            del self._commands[stale]
        command, schedule = self._commands.pop(tick_ns, (None, []))
        if command is None or not self._active:
            self._without_command += 1
            if self._commanded_once and self._without_command == self._watchdog_intervals:
                self.get_logger().warning(f'watchdog: no command for {self._without_command} '
                                          'intervals, holding')
            command, schedule = IntervalCommand(t, self._delta_ns / _NS_PER_S, 'hold',
                                                seq=tick_ns // self._delta_ns), []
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
        readings, self._rotation = encoder_readings(
            tick_ns, self._delta_ns, depth_before, self._rotation, applied.kind, applied.phi,
            self._sim.motion, schedule)
        self._encoder.extend(readings)

    def _publish_encoder(self, until_ns: int) -> None:
        """Publish the joint states stamped at or before `until_ns`, in stamp order."""
        while self._encoder and self._encoder[0][0] <= until_ns:
            stamp_ns, depth, rotation, speed, omega = self._encoder.pop(0)
            self._joints_pub.publish(joint_state_to_cdr(depth, rotation, (speed, omega),
                                                        stamp_ns))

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


def _with_world(text: str, preset: str) -> str:
    """Return the scene text, with `world.preset` set to `preset` when one is given."""
    if not preset:
        return text
    doc = yaml.safe_load(text)
    world = doc.get('world') if isinstance(doc.get('world'), dict) else {}
    doc['world'] = {**world, 'preset': preset}
    return yaml.safe_dump(doc, sort_keys=False)


def main(args=None) -> int:
    """Run the node; exit code 2 (one error line, no traceback) on a bad parameter."""
    return run_node(InsertionDeviceNode, NODE_NAME, args)


if __name__ == '__main__':
    sys.exit(main())
