"""
What the insertion device executed in one interval, from its encoder readings.

The device reports its two joints, insertion depth [m] and shaft angle [rad], at every
change of their velocities (docs/topics.md, `needle/joint_states`): each interval boundary,
each start and end of a duty-cycle spin (section 3.4), and where a hard limit stopped the
motion. Between two readings the velocities are constant, so the readings are the executed
motion exactly: the interval's kind, its length, its duty cycle alpha = spin time / insertion
time (eq. 4.3) and its bevel rotation phi (the shaft's turn at the start; duty-cycle spins
are whole turns). The curvature estimator fits these, as the in-process loop fits the
device's AppliedInterval: a refused command is a hold, a shortened one the length it had.
Their forward travel is the run's tissue cut (`forward_travel`), as a report states it.
"""

from __future__ import annotations

from collections.abc import Sequence
import math

from .datatypes import AppliedInterval

# A spin turns the shaft full turns (2 pi k); a bevel reorientation at most half a turn (phi
# is wrapped to [-pi, pi]), so a turn above 1.5 pi in one phase tells the two apart [rad].
SPIN_MIN_TURN = 1.5 * math.pi
_NS_PER_S = 10**9

# (stamp [ns], depth [m], shaft angle [rad], insertion velocity [m/s], shaft velocity [rad/s])
Reading = tuple[int, float, float, float, float]


def _wrap(angle: float) -> float:
    return math.atan2(math.sin(angle), math.cos(angle))


def encoder_readings(t0_ns: int, duration_ns: int, depth_before: float, angle_before: float,
                     kind: str, phi: float, motion: tuple[float, float, float],
                     schedule: Sequence[tuple[int, object]]) -> tuple[list[Reading], float]:
    """
    Return the readings of an interval the device executes, and the shaft angle at its end.

    :param t0_ns: the interval's start [ns]; `duration_ns` its length
    :param depth_before: insertion depth at the start [m]; `angle_before` the shaft angle
    :param kind: what the device executed ('insert', 'retract', 'hold'); `phi` the bevel
        turn of an insertion at the start [rad]
    :param motion: NeedleInTissue.motion after executing it: (start [s], stop [s], speed)
    :param schedule: an insertion's phases (kinematics.Phase) with their start [ns from t0],
        as the command gave them ([] for any other kind)
    """
    _, stop, speed = motion
    end_ns = t0_ns + duration_ns
    stop_ns = min(round(stop * _NS_PER_S), end_ns)
    angle = angle_before + (phi if kind == 'insert' else 0.0)

    def depth_at(t_ns: int) -> float:
        return depth_before + speed * max(min(t_ns, stop_ns) - t0_ns, 0) / _NS_PER_S

    readings: list[Reading] = []
    phases = [(start, p) for start, p in schedule if p.duration > 0.0] if kind == 'insert' \
        else []
    if not phases:  # a hold, a retraction or a refused command: one constant velocity
        readings.append((t0_ns, depth_before, angle, speed if stop_ns > t0_ns else 0.0, 0.0))
    for index, (start, phase) in enumerate(phases):
        at_ns = t0_ns + start
        if at_ns >= stop_ns:
            break
        upto = t0_ns + phases[index + 1][0] if index + 1 < len(phases) else end_ns
        omega = phase.omega if phase.spinning else 0.0
        readings.append((at_ns, depth_at(at_ns), angle, speed, omega))
        angle += omega * (min(upto, stop_ns) - at_ns) / _NS_PER_S
    if t0_ns < stop_ns < end_ns:  # a hard limit stopped the motion
        readings.append((stop_ns, depth_at(stop_ns), angle, 0.0, 0.0))
    return readings, angle


def executed_interval(readings: Sequence[Reading], start_ns: int,
                      end_ns: int) -> AppliedInterval | None:
    """
    Return the motion the device executed in [start_ns, end_ns), from its readings.

    :param readings: encoder readings in stamp order, the interval's and those before it
    :returns: None without a reading at the interval's start (no device, or it was not
        running then)
    """
    inside = [r for r in readings if start_ns <= r[0] < end_ns]
    if not inside or inside[0][0] != start_ns:
        return None
    before = [r for r in readings if r[0] < start_ns]
    stamp, duration = start_ns / _NS_PER_S, (end_ns - start_ns) / _NS_PER_S
    first = inside[0]
    # The shaft's angle just before the start: the last reading's, carried on at its velocity.
    if before:
        last = before[-1]
        angle_before = last[2] + last[4] * (start_ns - last[0]) / _NS_PER_S
    else:
        angle_before = 0.0
    stops = [r[0] for r in inside if r[3] == 0.0 and r[4] == 0.0]
    stop_ns = stops[0] if stops and stops[0] > start_ns else end_ns
    spinning, spin_parts = False, []
    for index, reading in enumerate(inside):
        upto = inside[index + 1][0] if index + 1 < len(inside) else end_ns
        part = (min(upto, stop_ns) - reading[0]) / _NS_PER_S
        if part > 0.0 and abs(reading[4]) * part > SPIN_MIN_TURN:
            spin_parts.append(part)
            spinning = True
    spin_time = math.fsum(spin_parts)
    last = inside[-1]
    depth_end = last[1] + last[3] * (end_ns - last[0]) / _NS_PER_S
    velocity = first[3]
    if velocity < 0.0:
        return AppliedInterval(stamp, duration, 'retract', first[1] - depth_end, 0.0, 0.0,
                               depth_end)
    if velocity == 0.0 and not spinning:
        return AppliedInterval(stamp, duration, 'hold', 0.0, 0.0, 0.0, first[1])
    insert_time = (stop_ns - start_ns) / _NS_PER_S
    alpha = min(spin_time / insert_time, 1.0) if insert_time > 0.0 else 0.0
    phi = _wrap(first[2] - angle_before)
    return AppliedInterval(stamp, duration, 'insert', depth_end - first[1], phi, alpha,
                           depth_end)


def forward_travel(readings: Sequence[Reading], end_ns: int | None = None) -> float:
    """
    Return the insertion joint's forward travel [m]: the tissue cut of the executed motion.

    Between two readings the insertion velocity is constant, so the depth moves one way and
    the positive steps add up to every forward increment of the inserted depth, turns between
    tracker samples included (core.report.cut_length of a sampled path misses those). A
    re-insertion along a channel cut before counts again, as in the simulation's truth.

    :param readings: encoder readings in stamp order
    :param end_ns: the end of the run [ns]: the last reading's velocity runs until then (None:
        the motion ends at the last reading)
    """
    if not readings:
        return 0.0
    depths = [r[1] for r in readings]
    last = readings[-1]
    if end_ns is not None and end_ns > last[0]:
        depths.append(last[1] + last[3] * (end_ns - last[0]) / _NS_PER_S)
    return math.fsum(max(b - a, 0.0) for a, b in zip(depths, depths[1:]))
