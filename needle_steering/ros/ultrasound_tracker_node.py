"""
Ultrasound tracker node: the simulated 25 Hz needle-tip tracker (thesis 5.1.1).

A thin shell over core.tracker.UltrasoundTracker. It is the simulated sensor, so it reads the
simulation truth (`/sim/tip_pose`, `/sim/targets`) and the scene's obstacles and their motion,
and publishes what an ultrasound tracker would see: `/needle/tip_pose` (noisy tip pose),
`/needle/targets` (noisy target positions, scene order) and `/needle/obstacles` (the obstacles
at their positions at that time, each moved by one noise draw).

World (docs/world.md; parameter `world` overrides the scene's preset). The noise is the
world's actual one, a 5-DOF tracker reports the axis only, and the truth of core.tracker and
core.anatomy is the in-process loop's: breathing obstacles from Anatomy(world, seed), the same
draws (core.tracker.UltrasoundTracker.sample), dropouts from default_rng([seed, 5]). A sample
stamped g is published, with its stamp, when the tracker processes the first stamp at or after
g + latency; a dropped one never. After each processed stamp g, `/needle/tracker_status`
(sensor_msgs/TimeReference) says so: header.stamp g, time_ref the stamp of the newest sample
published by then, so the controllers know when everything due by g is in whatever the
latency, without being told it.

Sampling. The tracker samples at the stamps k / rate_hz of the node clock (the scene's
tracking rate). The sample at stamp g measures the newest truth stamped at or before g, and is
taken as soon as truth stamped at or after g has arrived (on the device's grid, the
truth stamped exactly g): every sample therefore measures the same truth whatever the
message timing, and a recorded run replays exactly. Truth older than one tracker period at g
is not measured (no stale truth is ever published as new); a silent truth source yields no
samples, and the tracker publishes nothing until it has truth. The noise draws per sample are
those of the in-process loop (core.closed_loop): tip, one vector per obstacle, then targets,
from np.random.default_rng([seed, 1]).

Restart (`resume`, set by the orchestrator when it respawns the tracker, respawn.py). The draws
of sample k are the k-th of the stream: a restarted tracker first draws and discards those of
the samples k / rate_hz before its first one (UltrasoundTracker.skip_samples, the dropout
draws too; also the fault draws), so every later sample is the one the first tracker would
have published. It takes its first sample only once `resume_subscribers` subscriptions have
matched its tip pose publisher (volatile: a sample sent before would be lost to them), and the
insertion device hands a new subscriber its newest truth, so the sample the run was waiting
for is taken. Its first sample goes out again after 0.25, 0.5, 1, 2 and 4 s wall
(RESUME_REPEATS_S): each subscriber's side of the match may come later than the tracker's,
and a repeat (same stamp) is dropped by every subscriber that has the sample already. With a
latency (docs/world.md) the samples in flight when the old process died are lost with it.

Fault injection (all off by default; for the fault tests; each takes effect at once when
set, `ros2 param set` style): `fault_gap_start` and
`fault_gap_duration` silence the tracker for the samples stamped in that window (no tip pose,
targets or obstacles); `fault_nan_rate` and `fault_outlier_rate` are the fractions of the
published tip poses whose position is NaN or moved by `fault_outlier_distance` in a random
direction. Fault draws come from default_rng([seed, 3]), and every sample is measured as
without faults, so the noise of the other samples does not change.
"""

from __future__ import annotations

from collections import deque
import math
import sys

from geometry_msgs.msg import PoseArray, PoseStamped
import numpy as np
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                SetParametersResult)
from rclpy.clock import Clock, ClockType
from rclpy.event_handler import PublisherEventCallbacks
from rclpy.node import Node

from . import graph
from .conversions import (diagnostics_to_msg, nanoseconds_to_stamp, obstacles_to_cdr,
                          pose_from_msg, pose_to_cdr, positions_from_pose_array,
                          positions_to_cdr, stamp_to_nanoseconds, tracker_status_to_cdr)
from .node_main import declare_seed, declare_world_scene, Endpoints, run_node
from .qos import recording_qos, TOPIC_QOS
from ..core.anatomy import Anatomy
from ..core.tracker import (DEFAULT_ORIENTATION_NOISE, TrackerConfig, TrackerSample,
                            UltrasoundTracker)
from ..core.world import DROPOUT_STREAM, FAULT_STREAM, TRACKER_STREAM

NODE_NAME = 'ultrasound_tracker'
DIAGNOSTICS_PERIOD_S = 1.0
RNG_STREAM = TRACKER_STREAM  # np.random.default_rng([seed, 1]), as core.closed_loop
FAULT_RNG_STREAM = FAULT_STREAM  # np.random.default_rng([seed, 3]): injected faults only
_NS_PER_S = 10**9
_TRUTH_HISTORY = 8  # truth samples kept to pick the one at a sample stamp
RESUME_REPEATS_S = (0.25, 0.5, 1.0, 2.0, 4.0)  # wall [s] after its first sample, resumed


class UltrasoundTrackerNode(Node):
    """Measure the simulation truth at the tracker's rate, with the scene's noise."""

    def __init__(self, **kwargs) -> None:
        """
        Declare the parameters, load the scene and subscribe to the truth.

        :param kwargs: passed to Node (context=, parameter_overrides=, cli_args=, ...)
        :raises SceneError: scene_file missing or malformed
        :raises ParameterException: a parameter of the wrong type or out of range
        """
        super().__init__(NODE_NAME, **kwargs)
        _, self._scene = declare_world_scene(
            self, 'scene YAML (docs/scene.md): tracking rate, obstacles and their '
                  'motion, the world (the truth)')
        seed = declare_seed(
            self, 'random seed; the noise comes from default_rng([seed, 1])')
        self._declare_faults()
        self._resume = self.declare_parameter(
            'resume', False, ParameterDescriptor(
                description='a restarted tracker: draw the noise of the samples before its '
                            'first one, so later samples are those of the first run',
                read_only=True)).value
        self._resume_subscribers = self.declare_parameter(
            'resume_subscribers', 0, ParameterDescriptor(
                description='with resume: subscriptions of /needle/tip_pose to wait for '
                            'before the first sample', read_only=True,
                integer_range=[IntegerRange(from_value=0, to_value=100, step=1)])).value
        self._first_sample = None  # a resumed tracker's, repeated
        self._repeats = 0
        self._repeat_timer = None
        self._fault_rng = np.random.default_rng([seed, FAULT_RNG_STREAM])
        truth = self._scene.world.tracker
        self._anatomy = Anatomy(self._scene.world, seed)
        self._tracker = UltrasoundTracker(
            TrackerConfig(truth.rate_hz, truth.position_noise,
                          truth.orientation_noise or DEFAULT_ORIENTATION_NOISE, dof=truth.dof,
                          latency_s=truth.latency_s, dropout_rate=truth.dropout_rate),
            np.random.default_rng([seed, RNG_STREAM]),
            np.random.default_rng([seed, DROPOUT_STREAM]))
        self._latency_ns = round(truth.latency_s * _NS_PER_S)
        self._outbox: deque[tuple[int, TrackerSample]] = deque()  # measured, not delivered
        self._delivered_ns: int | None = None  # stamp of the newest sample published
        self._period_ns = round(_NS_PER_S / truth.rate_hz)
        self._tips: deque[tuple[int, np.ndarray]] = deque(maxlen=_TRUTH_HISTORY)
        self._targets: deque[tuple[int, np.ndarray]] = deque(maxlen=_TRUTH_HISTORY)
        self._next_ns: int | None = None  # stamp of the next sample to take
        self._counts = {'samples': 0, 'samples_skipped': 0, 'truth_rejected': 0,
                        'samples_dropped': 0, 'fault_gap_samples': 0, 'fault_nan_poses': 0,
                        'fault_outlier_poses': 0}

        endpoints = Endpoints(self, NODE_NAME)
        # A resumed tracker samples again as soon as its last awaited subscriber matches.
        events = PublisherEventCallbacks(matched=lambda _info: self._sample())
        self._tip_pub = endpoints.publisher(graph.TIP_POSE, event_callbacks=events)
        self._targets_pub = endpoints.publisher(graph.TARGETS)
        self._obstacles_pub = endpoints.publisher(graph.OBSTACLES)
        self._diag_pub = endpoints.publisher(graph.DIAGNOSTICS)
        self._status_pub = endpoints.publisher(graph.TRACKER_STATUS)
        self._tip_sub = endpoints.subscription(graph.SIM_TIP_POSE, self._on_truth_tip)
        # /sim/targets is latched (depth 1): a deeper queue keeps every sample of a burst.
        self._targets_sub = endpoints.subscription(
            graph.SIM_TARGETS, self._on_truth_targets,
            recording_qos(TOPIC_QOS[graph.SIM_TARGETS]))
        self._diag_timer = self.create_timer(DIAGNOSTICS_PERIOD_S, self._publish_diagnostics)

    def _declare_faults(self) -> None:
        """Declare the fault-injection parameters (all off by default)."""
        unit = [FloatingPointRange(from_value=0.0, to_value=1.0)]
        self._gap_start_ns = round(_NS_PER_S * self.declare_parameter(
            'fault_gap_start', 0.0, ParameterDescriptor(
                description='fault injection: first sample stamp of a silent gap [s]')).value)
        self._gap_end_ns = self._gap_start_ns + round(_NS_PER_S * self.declare_parameter(
            'fault_gap_duration', 0.0, ParameterDescriptor(
                description='fault injection: length of the silent gap [s]; 0: no gap',
                floating_point_range=[FloatingPointRange(from_value=0.0, to_value=1e6)])
        ).value)
        self._nan_rate = self.declare_parameter(
            'fault_nan_rate', 0.0, ParameterDescriptor(
                description='fault injection: fraction of tip poses published with a NaN '
                            'position', floating_point_range=unit)).value
        self._outlier_rate = self.declare_parameter(
            'fault_outlier_rate', 0.0, ParameterDescriptor(
                description='fault injection: fraction of tip poses published as outliers',
                floating_point_range=unit)).value
        self._outlier_distance = self.declare_parameter(
            'fault_outlier_distance', 0.01, ParameterDescriptor(
                description='fault injection: how far an outlier is from the measurement [m]',
                floating_point_range=[FloatingPointRange(from_value=0.0, to_value=1.0)])
        ).value
        self.add_on_set_parameters_callback(self._on_set_parameters)

    def _on_set_parameters(self, parameters) -> SetParametersResult:
        # Read-only ones never reach here (rclpy refuses them); the faults start at once.
        values = {p.name: p.value for p in parameters}
        start = values.get('fault_gap_start', self._gap_start_ns / _NS_PER_S)
        duration = values.get('fault_gap_duration',
                              (self._gap_end_ns - self._gap_start_ns) / _NS_PER_S)
        self._gap_start_ns = round(_NS_PER_S * start)
        self._gap_end_ns = self._gap_start_ns + round(_NS_PER_S * duration)
        self._nan_rate = values.get('fault_nan_rate', self._nan_rate)
        self._outlier_rate = values.get('fault_outlier_rate', self._outlier_rate)
        self._outlier_distance = values.get('fault_outlier_distance', self._outlier_distance)
        return SetParametersResult(successful=True)

    @property
    def counts(self) -> dict[str, int]:
        """Samples published and skipped, truth messages rejected, faults injected."""
        return dict(self._counts)

    def _on_truth_tip(self, msg: PoseStamped) -> None:
        try:
            pose = pose_from_msg(msg)
        except ValueError:
            pose = None
        if pose is None or not np.all(np.isfinite(pose)):
            self._counts['truth_rejected'] += 1
            return
        self._add(self._tips, stamp_to_nanoseconds(msg.header.stamp), pose)

    def _on_truth_targets(self, msg: PoseArray) -> None:
        positions = positions_from_pose_array(msg)
        if positions.shape[0] != len(self._scene.targets) or not np.all(np.isfinite(positions)):
            self._counts['truth_rejected'] += 1
            return
        self._add(self._targets, stamp_to_nanoseconds(msg.header.stamp), positions)

    def _add(self, history: deque, stamp_ns: int, value: np.ndarray) -> None:
        if history and stamp_ns <= history[-1][0]:
            if stamp_ns < history[-1][0]:  # the clock went back (a replay restarted)
                self._tips.clear()
                self._targets.clear()
                self._outbox.clear()
                self._next_ns = None
            else:
                return
        history.append((stamp_ns, value))
        self._sample()

    def _sample(self) -> None:
        """Take every sample whose truth is complete (both tip and targets caught up)."""
        if not (self._tips and self._targets):
            return
        if self._next_ns is None:
            if self._resume and (self._tip_pub.get_subscription_count()
                                 < self._resume_subscribers):
                return  # the truth waits in its history (the lockstep clock holds)
            first = max(self._tips[0][0], self._targets[0][0])
            self._next_ns = -(-first // self._period_ns) * self._period_ns
            if self._resume:
                self._skip_to(self._next_ns)
        while self._next_ns <= min(self._tips[-1][0], self._targets[-1][0]):
            g = self._next_ns
            self._next_ns += self._period_ns
            tip, targets = _at(self._tips, g), _at(self._targets, g)
            if (tip is None or targets is None or g - tip[0] >= self._period_ns
                    or g - targets[0] >= self._period_ns):
                self._counts['samples_skipped'] += 1
            else:
                self._measure(g, tip[1], targets[1])
            self._deliver(g)

    def _skip_to(self, stamp_ns: int) -> None:
        """Draw the noise of the samples 0, 1 / rate_hz, ... before `stamp_ns`, as if taken."""
        count = max(stamp_ns // self._period_ns, 0)
        dropped = self._tracker.skip_samples(count, len(self._scene.obstacles),
                                             len(self._scene.targets))
        if self._nan_rate > 0.0 or self._outlier_rate > 0.0:
            for k in range(count):  # a fault draw per delivered pose (_inject_pose_fault)
                if not (dropped[k] or self._gap_start_ns <= k * self._period_ns
                        < self._gap_end_ns):
                    self._fault_rng.random()
                    self._fault_rng.normal(size=3)
        self._counts['samples_resumed_at'] = count
        self.get_logger().info(f'resumed at sample {count} ({stamp_ns / _NS_PER_S:g} s): '
                               'the noise of the samples before it drawn')

    def _measure(self, stamp_ns: int, true_pose: np.ndarray, true_targets: np.ndarray) -> None:
        t = stamp_ns / _NS_PER_S
        # The draw order of core.closed_loop (core.tracker.UltrasoundTracker.sample).
        sample = self._tracker.sample(t, true_pose, self._anatomy.obstacles_at(t), true_targets)
        if self._gap_start_ns <= stamp_ns < self._gap_end_ns:
            self._counts['fault_gap_samples'] += 1
            return
        if sample.dropped:
            self._counts['samples_dropped'] += 1
            return
        self._outbox.append((stamp_ns + self._latency_ns, sample))

    def _deliver(self, now_ns: int) -> None:
        """Publish every sample due by `now_ns`, then the status of `now_ns`."""
        if self._gap_start_ns <= now_ns < self._gap_end_ns:
            return  # an injected gap: the tracker is silent, status and all
        while self._outbox and self._outbox[0][0] <= now_ns:
            _, sample = self._outbox.popleft()
            stamp_ns = round(sample.stamp * _NS_PER_S)
            stamp = nanoseconds_to_stamp(stamp_ns)
            measured = self._inject_pose_fault(sample.tip)
            self._publish_sample(measured, sample.targets, sample.obstacles, stamp)
            self._counts['samples'] += 1
            self._delivered_ns = stamp_ns
            if self._resume and self._first_sample is None:
                self._first_sample = (measured, sample.targets, sample.obstacles, stamp)
                self._repeat_timer = self.create_timer(
                    RESUME_REPEATS_S[0], self._repeat_first,
                    clock=Clock(clock_type=ClockType.STEADY_TIME))
        # The status last: once the orchestrator's gate sees it, the tick's samples are out.
        self._status_pub.publish(tracker_status_to_cdr(now_ns, self._delivered_ns))

    def _publish_sample(self, measured: np.ndarray, targets: np.ndarray, obstacles,
                        stamp) -> None:
        stamp_ns = stamp_to_nanoseconds(stamp)
        self._tip_pub.publish(pose_to_cdr(measured, stamp_ns))  # bytes: ros/cdr.py
        self._targets_pub.publish(positions_to_cdr(targets, stamp_ns))
        self._obstacles_pub.publish(obstacles_to_cdr(obstacles, stamp_ns))

    def _repeat_first(self) -> None:
        """Send a resumed tracker's first sample again (RESUME_REPEATS_S)."""
        self._publish_sample(*self._first_sample)
        self._repeats += 1
        self.destroy_timer(self._repeat_timer)
        if self._repeats < len(RESUME_REPEATS_S):
            wait = RESUME_REPEATS_S[self._repeats] - RESUME_REPEATS_S[self._repeats - 1]
            self._repeat_timer = self.create_timer(
                wait, self._repeat_first, clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _inject_pose_fault(self, pose: np.ndarray) -> np.ndarray:
        """Return the pose to publish: as measured, or with a NaN or outlier position."""
        if self._nan_rate <= 0.0 and self._outlier_rate <= 0.0:
            return pose
        draw = self._fault_rng.random()
        direction = self._fault_rng.normal(size=3)
        pose = pose.copy()
        if draw < self._nan_rate:
            pose[:3, 3] = np.nan
            self._counts['fault_nan_poses'] += 1
        elif draw < self._nan_rate + self._outlier_rate:
            pose[:3, 3] += self._outlier_distance * direction / np.linalg.norm(direction)
            self._counts['fault_outlier_poses'] += 1
        return pose

    def _publish_diagnostics(self) -> None:
        now = self.get_clock().now()
        latest = self._tips[-1][0] if self._tips else None
        level, message = 'OK', 'tracking'
        if latest is None:
            level, message = 'WARN', 'no truth received yet'
        elif now.nanoseconds - latest > 3 * self._period_ns:
            level, message = 'WARN', 'truth is silent: no samples'
        age = math.nan if latest is None else (now.nanoseconds - latest) / _NS_PER_S
        values = {'rate_hz': self._scene.tracking.rate_hz, 'truth_age_s': age, **self._counts}
        self._diag_pub.publish(diagnostics_to_msg(now, NODE_NAME, level, message, values))


def _at(history: deque, stamp_ns: int) -> tuple[int, np.ndarray] | None:
    """Return the newest (stamp, value) at or before `stamp_ns`, None if there is none."""
    for entry in reversed(history):
        if entry[0] <= stamp_ns:
            return entry
    return None


def main(args=None) -> int:
    """Run the node; exit code 2 (one error line, no traceback) on a bad parameter."""
    return run_node(UltrasoundTrackerNode, NODE_NAME, args)


if __name__ == '__main__':
    sys.exit(main())
