"""
Curvature estimator node: kappa_max online from the tracked tip (thesis appendix B, Fig. 5.1).

A thin shell over core.curvature_estimator.CurvatureEstimator. Controller side: it sees the
needle only through the tracker (`/needle/tip_pose`) and the commands the replanner sent
(`/needle/command`: each interval's kind, duty cycle alpha and bevel rotation phi); it never
subscribes to a simulation-truth topic.

Intervals are [k delta, (k + 1) delta) on the node clock, each run by the command stamped at
its start (a hold when there was none: the device does nothing without a command). Interval k
owns the tracked positions stamped in (k delta, (k + 1) delta]. It is closed when a position
stamped at or after its end arrives (so every position of it is in, whatever the message
timing), or, if the tracker is silent, by a timer `fallback_s` after its end. Closing it does
what core.closed_loop does: an insertion adds its positions and ends an estimation interval
every round(estimation_interval / delta) insertions (length-weighted mean alpha, summed phi);
a retraction or hold ends the chain of arcs, and the next insertion restarts the window from
the current estimate. At every boundary the estimate goes out on `/needle/kappa_max` as
geometry_msgs/Vector3Stamped:

    header.stamp  the boundary (k + 1) delta: the estimate includes the intervals before it
    vector.x      kappa_max [1/m]
    vector.y      its standard deviation [1/m]
    vector.z      1.0 if a measurement updated the filter at this boundary, else 0.0

Poses with a non-finite position or orientation are rejected and counted (diagnostics).

Restart. An estimator respawned by the orchestrator (respawn.py) is given the newest estimate
the run saw (`resume_kappa`, `resume_kappa_std`, of boundary `resume_stamp`): it starts from
it, closes the intervals from that boundary on and publishes at every boundary as before. The
window of positions died with the old process, so the chain restarts there (as after a
retraction): the estimate holds until the restarted chain measures again. Until its first
tip pose arrives (its subscription may match the tracker late) it closes each interval at its
end on the clock: the commands of those intervals were lost with the old process anyway.
"""

from __future__ import annotations

import math
import sys

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped, Vector3Stamped
import numpy as np
from rcl_interfaces.msg import IntegerRange, ParameterDescriptor
from rclpy.node import Node
from trajectory_msgs.msg import JointTrajectory

from .clock_ticks import create_ticks
from .conversions import (diagnostics_to_msg, interval_command_from_msg, kappa_to_msg,
                          nanoseconds_to_stamp, pose_from_msg, stamp_to_nanoseconds)
from .node_main import declare_delta, declare_scene, float_range, run_node
from .qos import COMMAND_TOPIC, KAPPA_TOPIC, TOPIC_QOS
from ..core.curvature_estimator import CurvatureEstimate, CurvatureEstimator
from ..core.datatypes import IntervalCommand

NODE_NAME = 'curvature_estimator'
DIAGNOSTICS_PERIOD_S = 1.0
_NS_PER_S = 10**9
# Commands kept for intervals not yet closed (the replanner sends one interval ahead).
_COMMAND_HISTORY = 16
# Intervals closed one by one at most; a longer jump (clock or stamps from another time base)
# restarts the chain at the new time instead of closing thousands of empty intervals.
MAX_CATCH_UP = 10


class CurvatureEstimatorNode(Node):
    """Estimate kappa_max per interval from tracked tip positions and the commanded alpha/phi."""

    def __init__(self, **kwargs) -> None:
        """
        Declare the parameters, load the scene's prior and subscribe.

        :param kwargs: passed to Node (context=, parameter_overrides=, cli_args=, ...)
        :raises SceneError: scene_file missing or malformed
        :raises ParameterException: a parameter of the wrong type or out of range
        """
        super().__init__(NODE_NAME, **kwargs)
        _, scene = declare_scene(
            self, 'scene YAML (contracts/scene.md): needle.kappa0 is the prior '
                  'kappa_max, tracking the tracker rate and noise')
        delta = declare_delta(
            self, 'interval Delta [s]; boundaries at k Delta on the node clock')
        estimation_interval = self.declare_parameter(
            'estimation_interval', 1.0, ParameterDescriptor(
                description='length of one estimation interval [s] (appendix B: about 1 s, '
                            '25 positions); round(estimation_interval / delta) insertion '
                            'intervals each', floating_point_range=float_range(0.01, 60.0))
        ).value
        window = self.declare_parameter(
            'window_intervals', 6, ParameterDescriptor(
                description='estimation intervals per chain-of-arcs fit (1: the single '
                            'sub-trajectory circle fit of appendix B)',
                integer_range=[IntegerRange(from_value=1, to_value=50, step=1)])).value
        prior_rel_std = self.declare_parameter(
            'prior_rel_std', 0.25, ParameterDescriptor(
                description='prior standard deviation of kappa_max, relative to kappa0',
                floating_point_range=float_range(0.001, 10.0))).value
        process_rel_std = self.declare_parameter(
            'process_rel_std', 0.05, ParameterDescriptor(
                description='random-walk standard deviation of kappa_max per estimation '
                            'interval, relative to kappa0',
                floating_point_range=float_range(0.0, 1.0))).value
        gate_sigma = self.declare_parameter(
            'gate_sigma', 3.0, ParameterDescriptor(
                description='Mahalanobis gate on the innovation [sigma]',
                floating_point_range=float_range(0.5, 100.0))).value
        tissue_rel_std = self.declare_parameter(
            'tissue_rel_std', 0.05, ParameterDescriptor(
                description='relative per-interval variability of the tissue curvature',
                floating_point_range=float_range(0.0, 1.0))).value
        position_noise = self.declare_parameter(
            'position_noise', 0.0, ParameterDescriptor(
                description='tracker position noise per axis [m]; 0: the scene\'s '
                            'tracking.position_noise (learnt from the fits if that is 0)',
                floating_point_range=float_range(0.0, 0.01))).value
        fallback_s = self.declare_parameter(
            'fallback_s', 0.08, ParameterDescriptor(
                description='a silent tracker: close an interval this long after its end '
                            '[s] with the positions received',
                floating_point_range=float_range(0.0, 10.0))).value
        resume_kappa = self.declare_parameter(
            'resume_kappa', 0.0, ParameterDescriptor(
                description='a restarted estimator: the estimate to start from [1/m]; 0: '
                            'the prior (a fresh start)', read_only=True,
                floating_point_range=float_range(0.0, 1e4))).value
        resume_std = self.declare_parameter(
            'resume_kappa_std', 0.0, ParameterDescriptor(
                description='with resume_kappa: its standard deviation [1/m]', read_only=True,
                floating_point_range=float_range(0.0, 1e4))).value
        resume_stamp = self.declare_parameter(
            'resume_stamp', 0.0, ParameterDescriptor(
                description='with resume_kappa: the boundary of that estimate [s]; the first '
                            'interval closed starts there', read_only=True,
                floating_point_range=float_range(0.0, 1e9))).value
        noise = position_noise or scene.tracking.position_noise or None
        self._estimator = CurvatureEstimator(
            scene.kappa0, prior_std=prior_rel_std * scene.kappa0,
            process_std=process_rel_std * scene.kappa0, gate_sigma=gate_sigma,
            window_intervals=window, tissue_rel_std=tissue_rel_std, position_noise=noise,
            interval=estimation_interval)
        self._delta_ns = round(delta * _NS_PER_S)
        self._fallback_ns = round(fallback_s * _NS_PER_S)
        self._group = max(1, round(estimation_interval / delta))
        self._commands: dict[int, IntervalCommand] = {}
        self._positions: list[tuple[int, np.ndarray]] = []  # received, not yet used
        self._next_k: int | None = None     # the interval to close next
        self._last_stamp_ns = -1            # newest position stamp taken
        self._pending: list[IntervalCommand] = []   # insertions of the open estimation group
        self._chain_broken = False
        self._poses_in_interval = 0
        self._last = {'poses_last_interval': 0, 'late_closes': 0}
        self._counts = {'poses_received': 0, 'poses_rejected': 0, 'poses_late': 0,
                        'commands_received': 0, 'commands_rejected': 0, 'intervals_closed': 0,
                        'estimates_accepted': 0}

        self._resuming = resume_kappa > 0.0
        if resume_kappa > 0.0:
            self._estimator.reset(resume_kappa, resume_std or None)
            self._next_k = round(resume_stamp / delta)
            self._chain_broken = True
            self.get_logger().info(f'resumed at {resume_stamp:g} s from kappa_max '
                                   f'{resume_kappa:.4g} +- {resume_std:.3g} 1/m')
        self._kappa_pub = self.create_publisher(Vector3Stamped, KAPPA_TOPIC,
                                                TOPIC_QOS[KAPPA_TOPIC])
        self._diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics',
                                               TOPIC_QOS['/diagnostics'])
        self._tip_sub = self.create_subscription(
            PoseStamped, '/needle/tip_pose', self._on_tip, TOPIC_QOS['/needle/tip_pose'])
        self._command_sub = self.create_subscription(
            JointTrajectory, COMMAND_TOPIC, self._on_command, TOPIC_QOS[COMMAND_TOPIC])
        self._fallback_ticks = create_ticks(self, 1.0 / scene.tracking.rate_hz,
                                            self._on_fallback)
        self._diag_timer = self.create_timer(DIAGNOSTICS_PERIOD_S, self._publish_diagnostics)

    @property
    def counts(self) -> dict[str, int]:
        """Messages received, rejected and late; intervals closed; estimates accepted."""
        return dict(self._counts)

    @property
    def estimate(self) -> CurvatureEstimate:
        """The latest estimate."""
        return self._estimator.estimate

    # -- messages in ------------------------------------------------------------------------

    def _on_tip(self, msg: PoseStamped) -> None:
        try:
            pose = pose_from_msg(msg)
        except ValueError:  # zero or non-finite quaternion
            pose = None
        if pose is None or not np.all(np.isfinite(pose)):
            self._counts['poses_rejected'] += 1
            return
        stamp_ns = stamp_to_nanoseconds(msg.header.stamp)
        self._resuming = False
        if self._next_k is None:
            # Start with the interval this position belongs to: (k delta, (k + 1) delta].
            self._next_k = max(-(-stamp_ns // self._delta_ns) - 1, 0)
        elif stamp_ns <= max(self._next_k * self._delta_ns, self._last_stamp_ns):
            self._counts['poses_late'] += 1  # a repeat, or its interval is closed already
            return
        self._last_stamp_ns = stamp_ns
        self._counts['poses_received'] += 1
        self._positions.append((stamp_ns, pose[:3, 3]))
        self._catch_up(stamp_ns)
        # Every interval that ended at or before this stamp has all its positions now.
        while stamp_ns >= (self._next_k + 1) * self._delta_ns:
            self._close_next()

    def _on_command(self, msg: JointTrajectory) -> None:
        try:
            command = interval_command_from_msg(msg)
        except ValueError as exc:
            self._counts['commands_rejected'] += 1
            self.get_logger().warning(f'command rejected: {exc}')
            return
        self._counts['commands_received'] += 1
        self._commands[stamp_to_nanoseconds(msg.header.stamp)] = command
        for old in sorted(self._commands)[:-_COMMAND_HISTORY]:
            del self._commands[old]

    def _on_fallback(self) -> None:
        if self._next_k is None:
            return
        now_ns = self.get_clock().now().nanoseconds
        if now_ns < (self._next_k - 1) * self._delta_ns:
            # The clock went back by more than an interval (a replay restarted): start over.
            self.get_logger().warning('clock jumped back: estimator reset')
            self._estimator.reset()
            self._commands.clear()
            self._positions.clear()
            self._pending.clear()
            self._chain_broken, self._next_k, self._last_stamp_ns = False, None, -1
            return
        self._catch_up(now_ns - self._fallback_ns)
        if self._resuming and now_ns >= (self._next_k + 1) * self._delta_ns:
            self._close_next()  # no positions will come for it (see Restart)
        elif now_ns >= (self._next_k + 1) * self._delta_ns + self._fallback_ns:
            self._last['late_closes'] += 1
            self._close_next()

    def _catch_up(self, t_ns: int) -> None:
        """Skip to the interval of t_ns if it is more than MAX_CATCH_UP intervals ahead."""
        k = -(-t_ns // self._delta_ns) - 1
        if k - self._next_k <= MAX_CATCH_UP:
            return
        self.get_logger().warning(f'time jumped from {self._next_k * self._delta_ns / _NS_PER_S:g}'
                                  f' s to {t_ns / _NS_PER_S:g} s: estimation chain restarted')
        self._pending.clear()
        self._chain_broken = True
        self._next_k = k

    # -- intervals --------------------------------------------------------------------------

    def _close_next(self) -> None:
        """Close interval next_k as core.closed_loop does and publish the boundary estimate."""
        k = self._next_k
        start_ns, end_ns = k * self._delta_ns, (k + 1) * self._delta_ns
        self._next_k = k + 1
        inside = [(s, p) for s, p in self._positions if start_ns < s <= end_ns]
        self._positions = [(s, p) for s, p in self._positions if s > end_ns]
        self._last['poses_last_interval'] = len(inside)
        command = self._commands.pop(start_ns, None)
        closed = None
        if command is not None and command.kind == 'insert':
            if self._chain_broken:
                estimate = self._estimator.estimate
                self._estimator.reset(estimate.kappa, math.sqrt(estimate.variance))
                self._chain_broken = False
            for stamp_ns, position in inside:
                self._estimator.add_position(stamp_ns / _NS_PER_S, position)
            self._pending.append(command)
            if len(self._pending) >= self._group:
                closed = self._close_group(end_ns)
        else:
            closed = self._close_group(start_ns)
            self._chain_broken = True
        self._counts['intervals_closed'] += 1
        accepted = closed is not None and closed.accepted
        self._counts['estimates_accepted'] += int(accepted)
        estimate = self._estimator.estimate
        self._kappa_pub.publish(kappa_to_msg(
            CurvatureEstimate(estimate.kappa, estimate.variance, end_ns / _NS_PER_S, accepted,
                              estimate.measurement, estimate.reason),
            nanoseconds_to_stamp(end_ns)))

    def _close_group(self, end_ns: int) -> CurvatureEstimate | None:
        """End the open estimation interval: length-weighted alpha, summed phi."""
        if not self._pending:
            return None
        lengths = np.array([c.length for c in self._pending])
        alphas = np.array([c.alpha for c in self._pending])
        alpha = float(np.average(alphas, weights=lengths)) if lengths.sum() > 0.0 else 1.0
        phi = float(sum(c.phi for c in self._pending))
        self._pending.clear()
        return self._estimator.close_interval(end_ns / _NS_PER_S, alpha, phi)

    def _publish_diagnostics(self) -> None:
        estimate = self._estimator.estimate
        level, message = 'OK', 'estimating'
        if self._next_k is None:
            level, message = 'WARN', 'no tip poses received yet'
        elif self._last['poses_last_interval'] == 0:
            level, message = 'WARN', 'no tip poses in the last interval'
        values = {'kappa_max': estimate.kappa, 'kappa_std': math.sqrt(estimate.variance),
                  'accepted': estimate.accepted, 'reason': estimate.reason,
                  **self._last, **self._counts}
        self._diag_pub.publish(diagnostics_to_msg(self.get_clock().now(), NODE_NAME, level,
                                                  message, values))


def main(args=None) -> int:
    """Run the node; exit code 2 (one error line, no traceback) on a bad parameter."""
    return run_node(CurvatureEstimatorNode, NODE_NAME, args)


if __name__ == '__main__':
    sys.exit(main())
