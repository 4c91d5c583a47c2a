"""
Curvature estimator node: kappa_max online from the tracked tip (thesis appendix B, Fig. 5.1).

A thin shell over core.curvature_estimator.CurvatureEstimator. Controller side: it sees the
needle only through the tracker (`needle/tip_pose`) and the device's encoders
(`needle/joint_states`: what the device executed in each interval, not what was asked); it
never subscribes to a simulation-truth topic.

Intervals are [k delta, (k + 1) delta) on the node clock. The executed motion of interval k
comes from the joint states stamped in it (the device publishes one at every change of the
joint velocities, core.encoders.executed_interval): an insertion (the insertion joint moving
forward, or the shaft spinning), its length (the encoder's travel), its duty cycle alpha (the
time the shaft spun over the time it inserted) and its bevel rotation phi (the shaft's turn
at the start, whole spins aside); a refused command is a hold, a shortened one the length it
had. Interval k owns the tracked positions stamped in (k delta, (k + 1) delta]. It is closed
when a position and a joint state stamped at or after its end have arrived (so every
position and encoder reading of it is in, whatever the message timing), or, if they do not
come, by a timer `fallback_s` after its end. Closing it does what core.closed_loop does: an
insertion adds its positions and ends an estimation interval every
round(estimation_interval / delta) insertions (length-weighted mean alpha, summed phi); a
retraction or hold ends the chain of arcs, and the next insertion restarts the window from
the current estimate. At every boundary the estimate goes out on `needle/kappa_max` as
geometry_msgs/Vector3Stamped:

    header.stamp  the boundary (k + 1) delta: the estimate includes the intervals before it
    vector.x      kappa_max [1/m]
    vector.y      its standard deviation [1/m]
    vector.z      1.0 if a measurement updated the filter at this boundary, else 0.0

Just before each kappa_max, with the same stamp, the duty-cycle relation the estimator has
learnt goes out on `needle/duty_cycle` (conversions.duty_to_msg).

Poses with a non-finite position or orientation are rejected and counted (diagnostics).

With a tracker that publishes `needle/tracker_status` (latency, dropouts), interval k is
closed instead when the tracker says it has processed (k + 1) delta, the pose it had
delivered by then has arrived and so has a joint state stamped at or after the end: the
positions of the interval delivered by its end, as the in-process loop gives them; one of it
that arrives later is late. The node is built from the scene's preoperative part only
(Scene.preoperative: the nominal kappa0, the datasheet noise).
Parameters the estimator is built from are read-only; `fallback_s` takes effect at once.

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

# The estimator's Kalman filter, imported with the module (about 1 s: filterpy.kalman imports
# scipy.stats), not when the node builds its estimator: the node is in the graph by then, and
# a replay that starts once it is would send its first samples before the subscriptions exist.
import filterpy.kalman  # noqa: F401, I100
from geometry_msgs.msg import PoseStamped
import numpy as np
from rcl_interfaces.msg import IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.node import Node

from . import graph
from .clock_ticks import create_ticks
from .conversions import (diagnostics_to_msg, duty_to_msg, joint_reading, kappa_to_msg,
                          nanoseconds_to_stamp, pose_from_msg, stamp_to_nanoseconds,
                          tracker_status_from_msg)
from .node_main import (declare_delta, declare_preoperative_scene, Endpoints, float_range,
                        read_only, run_node)
from ..core.curvature_estimator import CurvatureEstimate, CurvatureEstimator
from ..core.datatypes import AppliedInterval
from ..core.encoders import executed_interval

NODE_NAME = 'curvature_estimator'
DIAGNOSTICS_PERIOD_S = 1.0
_NS_PER_S = 10**9
# Joint states kept (about 10 per interval): the intervals not yet closed and the one before.
_JOINT_HISTORY = 200
# Tracker statuses kept (one per tracker tick): more than the ticks of an open interval.
_STATUS_HISTORY = 16
# Intervals closed one by one at most; a longer jump (clock or stamps from another time base)
# restarts the chain at the new time instead of closing thousands of empty intervals.
MAX_CATCH_UP = 10


class CurvatureEstimatorNode(Node):
    """Estimate kappa_max per interval from tracked tip positions and the executed motion."""

    def __init__(self, **kwargs) -> None:
        """
        Declare the parameters, load the scene's prior and subscribe.

        :param kwargs: passed to Node (context=, parameter_overrides=, cli_args=, ...)
        :raises SceneError: scene_file missing or malformed
        :raises ParameterException: a parameter of the wrong type or out of range
        """
        super().__init__(NODE_NAME, **kwargs)
        scene = declare_preoperative_scene(
            self, 'scene YAML (docs/scene.md): needle.kappa0 is the prior '
                  'kappa_max, tracking the tracker rate and datasheet noise')
        delta = declare_delta(
            self, 'interval Delta [s]; boundaries at k Delta on the node clock')
        # Read once into the estimator: read-only.
        estimation_interval = self.declare_parameter('estimation_interval', 1.0, read_only(
            'length of one estimation interval [s] (appendix B: about 1 s, 25 positions); '
            'round(estimation_interval / delta) insertion intervals each',
            floating_point_range=float_range(0.01, 60.0))).value
        window = self.declare_parameter('window_intervals', 6, read_only(
            'estimation intervals per chain-of-arcs fit (1: the single sub-trajectory circle '
            'fit of appendix B)', integer_range=[IntegerRange(from_value=1, to_value=50, step=1)])
        ).value
        prior_rel_std = self.declare_parameter('prior_rel_std', 0.25, read_only(
            'prior standard deviation of kappa_max, relative to kappa0',
            floating_point_range=float_range(0.001, 10.0))).value
        process_rel_std = self.declare_parameter('process_rel_std', 0.05, read_only(
            'random-walk standard deviation of kappa_max per estimation interval, relative to '
            'kappa0', floating_point_range=float_range(0.0, 1.0))).value
        gate_sigma = self.declare_parameter('gate_sigma', 3.0, read_only(
            'Mahalanobis gate on the innovation [sigma]',
            floating_point_range=float_range(0.5, 100.0))).value
        tissue_rel_std = self.declare_parameter('tissue_rel_std', 0.05, read_only(
            'relative per-interval variability of the tissue curvature',
            floating_point_range=float_range(0.0, 1.0))).value
        position_noise = self.declare_parameter('position_noise', 0.0, read_only(
            "tracker position noise per axis [m]; 0: the scene's tracking.position_noise "
            '(learnt from the fits if that is 0)',
            floating_point_range=float_range(0.0, 0.01))).value
        fallback_s = self.declare_parameter(
            'fallback_s', 0.08, ParameterDescriptor(
                description='a silent tracker or device: close an interval this long after '
                            'its end [s] with what was received; takes effect at once',
                floating_point_range=float_range(0.0, 10.0))).value
        resume_kappa = self.declare_parameter('resume_kappa', 0.0, read_only(
            'a restarted estimator: the estimate to start from [1/m]; 0: the prior (a fresh '
            'start)', floating_point_range=float_range(0.0, 1e4))).value
        resume_std = self.declare_parameter('resume_kappa_std', 0.0, read_only(
            'with resume_kappa: its standard deviation [1/m]',
            floating_point_range=float_range(0.0, 1e4))).value
        resume_stamp = self.declare_parameter('resume_stamp', 0.0, read_only(
            'with resume_kappa: the boundary of that estimate [s]; the first interval closed '
            'starts there', floating_point_range=float_range(0.0, 1e9))).value
        noise = position_noise or scene.tracking.position_noise or None
        self._estimator = CurvatureEstimator(
            scene.kappa0, prior_std=prior_rel_std * scene.kappa0,
            process_std=process_rel_std * scene.kappa0, gate_sigma=gate_sigma,
            window_intervals=window, tissue_rel_std=tissue_rel_std, position_noise=noise,
            interval=estimation_interval)
        self._delta_ns = round(delta * _NS_PER_S)
        self._fallback_ns = round(fallback_s * _NS_PER_S)
        self._group = max(1, round(estimation_interval / delta))
        # Encoder readings, stamp order: (stamp [ns], depth [m], rotation [rad], v, omega).
        self._joints: list[tuple[int, float, float, float, float]] = []
        self._positions: list[tuple[int, np.ndarray]] = []  # received, not yet used
        self._next_k: int | None = None     # the interval to close next
        self._last_stamp_ns = -1            # newest position stamp taken
        self._seen_tip_ns = -1              # newest pose stamp received (taken or not)
        self._statuses: dict[int, int | None] = {}  # tracker status: stamp -> delivered
        self._pending: list[AppliedInterval] = []   # insertions of the open estimation group
        self._chain_broken = False
        self._poses_in_interval = 0
        self._last = {'poses_last_interval': 0, 'late_closes': 0}
        self._counts = {'poses_received': 0, 'poses_rejected': 0, 'poses_late': 0,
                        'joint_states_received': 0, 'joint_states_rejected': 0,
                        'intervals_closed': 0, 'intervals_without_joints': 0,
                        'estimates_accepted': 0}

        self._resuming = resume_kappa > 0.0
        if resume_kappa > 0.0:
            self._estimator.reset(resume_kappa, resume_std or None)
            self._next_k = round(resume_stamp / delta)
            self._chain_broken = True
            self.get_logger().info(f'resumed at {resume_stamp:g} s from kappa_max '
                                   f'{resume_kappa:.4g} +- {resume_std:.3g} 1/m')
        endpoints = Endpoints(self, NODE_NAME)
        self._duty_pub = endpoints.publisher(graph.DUTY)
        self._kappa_pub = endpoints.publisher(graph.KAPPA)
        self._diag_pub = endpoints.publisher(graph.DIAGNOSTICS)
        self._tip_sub = endpoints.subscription(graph.TIP_POSE, self._on_tip)
        self._joints_sub = endpoints.subscription(graph.JOINT_STATES, self._on_joints)
        self._status_sub = endpoints.subscription(graph.TRACKER_STATUS, self._on_status)
        self.add_on_set_parameters_callback(self._on_set_parameters)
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
        self._seen_tip_ns = max(self._seen_tip_ns, stamp_to_nanoseconds(msg.header.stamp))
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
        self._close_ready()

    def _on_joints(self, msg) -> None:
        reading = joint_reading(msg)
        if reading is None or (self._joints and reading[0] <= self._joints[-1][0]):
            self._counts['joint_states_rejected'] += 1  # malformed, or out of stamp order
            return
        self._counts['joint_states_received'] += 1
        self._joints.append(reading)
        del self._joints[:-_JOINT_HISTORY]
        self._close_ready()

    def _on_status(self, msg) -> None:
        stamp_ns, delivered_ns = tracker_status_from_msg(msg)
        self._statuses[stamp_ns] = delivered_ns
        for old in sorted(self._statuses)[:-_STATUS_HISTORY]:
            del self._statuses[old]
        if self._next_k is None:
            self._next_k = max(-(-stamp_ns // self._delta_ns) - 1, 0)
        self._close_ready()

    def _close_ready(self) -> None:
        """Close every interval whose positions and encoder readings are all in."""
        if self._next_k is None:
            return
        # Without a device publishing joint states, the positions alone decide.
        newest_joint = (self._joints[-1][0] if self._joints
                        else -1 if self._joints_sub.get_publisher_count() else None)
        if self._statuses or self._status_sub.get_publisher_count() > 0:
            self._close_delivered(newest_joint)
            return
        newest_tip = self._last_stamp_ns
        newest_joint = newest_tip if newest_joint is None else newest_joint
        while min(newest_tip, newest_joint) >= (self._next_k + 1) * self._delta_ns:
            self._close_next()

    def _close_delivered(self, newest_joint: int | None) -> None:
        """Close every interval whose end the tracker has processed and whose data are in."""
        while self._next_k is not None:
            end_ns = (self._next_k + 1) * self._delta_ns
            due = [s for s in self._statuses if s >= end_ns]
            if not due:
                return
            delivered = self._statuses[min(due)]
            if delivered is not None and self._seen_tip_ns < delivered:
                return  # the pose it had delivered by then is still on its way
            if newest_joint is not None and newest_joint < end_ns:
                return  # the device's readings of the interval are still on their way
            self._close_next()

    def _on_set_parameters(self, parameters) -> SetParametersResult:
        # Read-only ones never reach here (rclpy refuses them); fallback_s takes effect now.
        for parameter in parameters:
            if parameter.name == 'fallback_s':
                self._fallback_ns = round(parameter.value * _NS_PER_S)
        return SetParametersResult(successful=True)

    def _on_fallback(self) -> None:
        now_ns = self.get_clock().now().nanoseconds
        if self._next_k is None:
            # The first interval is the one the clock starts in, also when the first tracked
            # positions are lost (a subscription still matching as the clock starts): its
            # boundary estimate goes out on time, as the in-process loop's does.
            self._next_k = now_ns // self._delta_ns
            return
        if now_ns < (self._next_k - 1) * self._delta_ns:
            # The clock went back by more than an interval (a replay restarted): start over.
            self.get_logger().warning('clock jumped back: estimator reset')
            self._estimator.reset()
            self._joints.clear()
            self._statuses.clear()
            self._positions.clear()
            self._pending.clear()
            self._chain_broken, self._next_k, self._last_stamp_ns = False, None, -1
            self._seen_tip_ns = -1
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
        applied = executed_interval(self._joints, start_ns, end_ns)
        if applied is None:
            self._counts['intervals_without_joints'] += 1
        closed = None
        if applied is not None and applied.kind == 'insert':
            if self._chain_broken:
                estimate = self._estimator.estimate
                self._estimator.reset(estimate.kappa, math.sqrt(estimate.variance))
                self._chain_broken = False
            for stamp_ns, position in inside:
                self._estimator.add_position(stamp_ns / _NS_PER_S, position)
            self._pending.append(applied)
            if len(self._pending) >= self._group:
                closed = self._close_group(end_ns)
        else:
            closed = self._close_group(start_ns)
            self._chain_broken = True
        self._counts['intervals_closed'] += 1
        accepted = closed is not None and closed.accepted
        self._counts['estimates_accepted'] += int(accepted)
        estimate = self._estimator.estimate
        # The duty-cycle relation first: the replanner takes both of a boundary together.
        self._duty_pub.publish(duty_to_msg(self._estimator.duty_model,
                                           self._estimator.duty_power_std,
                                           self._estimator.duty_fits,
                                           nanoseconds_to_stamp(end_ns)))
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
