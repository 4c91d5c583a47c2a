"""
Hard limits of the insertion device, whatever it is told to do.

The workspace box, the maximum insertion depth and the maximum speed are the device's
(core.needle_sim.NeedleInTissue, enforced again by nothing else). Hypothesis fuzzes command
sequences into NeedleInTissue (any kind, length, duty cycle, bevel rotation, duration and
sequence number, NaN and inf included, and entry orientations) and checks the true tip at
every instant of every interval. The insertion device node then gets over-limit and malformed
commands on /needle/command: the truth it publishes stays inside the limits, every such
command is refused or shortened with a WARN status on /diagnostics, and the true tip coming
within the safety margin of an obstacle is an event on /needle/events (and an ERROR status).
"""

import math
from pathlib import Path

from hypothesis import given, HealthCheck, settings, strategies as st
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from needle_steering.core.datatypes import IntervalCommand
from needle_steering.core.kinematics import make_pose
from needle_steering.core.needle_sim import NeedleInTissue
from needle_steering.core.scene_yaml import load_scene

ROOT = Path(__file__).resolve().parents[1]
SCENES = ROOT / 'config' / 'scenes'
TOL = 1e-9  # [m] the workspace test's tolerance, and rounding of lengths and positions
SAMPLES = 21  # instants checked per interval

FLOATS = st.floats(allow_nan=True, allow_infinity=True, width=64)
LENGTHS = st.one_of(st.floats(0.0, 0.05), st.sampled_from([0.0, -0.01, 1.0, 1e9]), FLOATS)
DURATIONS = st.one_of(st.sampled_from([1.0, 1.0, 1.0, 0.5, 2.0]),
                      st.sampled_from([0.0, -1.0, math.nan, math.inf, 1e-9]))


@st.composite
def command_sequences(draw):
    """Draw (aim rotations or None, commands) for about a dozen intervals."""
    steps = []
    seq = 0
    for k in range(draw(st.integers(4, 14))):
        aim = None
        if draw(st.integers(0, 5)) == 0:  # point the needle anywhere, or give junk
            seed = draw(st.integers(0, 2**16))
            aim = draw(st.sampled_from([
                Rotation.random(random_state=seed).as_matrix(),
                np.random.default_rng(seed).normal(size=(3, 3)), np.full((3, 3), np.nan),
                np.eye(3)]))
        seq += draw(st.sampled_from([1, 1, 1, 0, -1]))  # repeats and old numbers too
        steps.append((aim, IntervalCommand(
            stamp=2.0 * k, duration=draw(DURATIONS),
            kind=draw(st.sampled_from(['insert', 'insert', 'insert', 'retract', 'hold', 'spin'])),
            length=draw(LENGTHS), phi=draw(st.one_of(st.floats(-7, 7), FLOATS)),
            alpha=draw(st.one_of(st.floats(0, 1), st.sampled_from([-1.0, 2.0]), FLOATS)),
            seq=seq)))
    return steps


@settings(max_examples=120, derandomize=True, deadline=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(scene_name=st.sampled_from(['short-3d-2', 'prostate-10', 'workspace-small']),
       max_depth=st.sampled_from([None, 0.004, 0.03]),
       max_speed=st.sampled_from([0.001, 0.005, 0.02]),
       steps=command_sequences(), seed=st.integers(0, 2**16))
def test_needle_never_leaves_its_limits(scene_name, max_depth, max_speed, steps, seed):
    scene = load_scene(SCENES / f'{scene_name}.yaml')
    sim = NeedleInTissue(scene, np.random.default_rng(seed), max_depth, max_speed)
    depth_limit = math.inf if max_depth is None else max_depth
    for aim, command in steps:
        if aim is not None:
            depth = sim.depth
            aimed = sim.aim(aim)
            assert not aimed or depth == 0.0  # never turned inside the tissue
        before = sim.depth
        applied = sim.execute(command)
        assert applied.kind in ('insert', 'retract', 'hold')
        assert applied.length >= 0.0 and math.isfinite(applied.length)
        valid = (command.kind in ('insert', 'retract', 'hold') and command.duration > 0.0
                 and math.isfinite(command.duration) and command.length >= 0.0
                 and math.isfinite(command.length) and math.isfinite(command.phi)
                 and math.isfinite(command.alpha))
        if not valid:
            assert applied.kind == 'hold' and applied.length == 0.0, command
            assert sim.depth == before
            continue
        # Max speed: no interval covers more than max_speed * duration.
        assert applied.length <= max_speed * command.duration + TOL, command
        assert abs(sim.depth - before) <= applied.length + TOL
        # Max depth, and never out of the tissue's entry.
        assert -TOL <= sim.depth <= depth_limit + TOL, (sim.depth, command)
        # The true tip at every instant: inside the box, no faster than max_speed.
        t = np.linspace(command.stamp, command.stamp + command.duration, SAMPLES)
        poses = sim.pose_at(t)
        assert np.isfinite(poses).all()
        points = poses[:, :3, 3]
        assert scene.workspace.contains(points, tol=TOL).all(), command
        moved = np.linalg.norm(np.diff(points, axis=0), axis=1)
        assert np.all(moved <= max_speed * np.diff(t) + TOL), command


def test_every_limit_is_reached_and_held():
    """Straight insertions well past every limit stop exactly at the limit."""
    scene = load_scene(SCENES / 'short-3d-2.yaml')
    # Depth: 4 mm allowed, 10 mm per interval asked, 2 mm/s x 1 s allowed per interval.
    sim = NeedleInTissue(scene, np.random.default_rng(0), max_depth=0.004, max_speed=0.002)
    lengths = [sim.execute(IntervalCommand(float(k), 1.0, 'insert', 0.01, 0.0, 1.0, k)).length
               for k in range(1, 5)]
    assert lengths == pytest.approx([0.002, 0.002, 0.0, 0.0], abs=1e-15)
    assert sim.depth == pytest.approx(0.004, abs=1e-15)
    # Workspace: aimed 45 degrees sideways, the tip stops on the box's x face (25 mm).
    sim = NeedleInTissue(scene, np.random.default_rng(0), max_speed=0.02)
    direction = np.array([1.0, 0.0, 1.0]) / math.sqrt(2.0)
    rotation = Rotation.align_vectors([direction], [[0.0, 0.0, 1.0]])[0].as_matrix()
    assert sim.aim(rotation)
    for k in range(1, 5):
        sim.execute(IntervalCommand(float(k), 1.0, 'insert', 0.02, 0.0, 1.0, k))
    assert sim.tip_pose[0, 3] == pytest.approx(0.025, abs=1e-9)
    assert sim.depth == pytest.approx(0.025 * math.sqrt(2.0), abs=1e-8)
    assert not sim.aim(np.eye(3))  # and it cannot be turned while inside


# --- The insertion device node ------------------------------------------------------------------

NS = 10**9
TICK_NS = 20_000_000  # the device's truth period (publish_period)
DISCOVERY_S = 10.0
WORKSPACE_AIM = np.array([1.0, 0.0, 1.0]) / math.sqrt(2.0)  # toward the box's x face


def _trajectory(command, **change):
    """Return the JointTrajectory of an interval command, with some fields spoilt."""
    from needle_steering.ros import conversions as conv

    msg = conv.interval_command_to_msg(command)
    if 'joint_names' in change:
        msg.joint_names = change['joint_names']
    if 'velocity' in change:
        for point in msg.points[:-1]:
            point.velocities = [change['velocity'], 0.0]
    return msg


def _scenario(name):
    """
    Return (device parameters, aim direction or None, {boundary k: [messages]}).

    Every valid command asks for more than the limits allow; the malformed ones are sent
    after the valid command of their boundary (off the grid, another length, wrong joints)
    or instead of it (NaN speed), or after the interval began (late).
    """
    good = {k: IntervalCommand(float(k), 1.0, 'insert', 0.03, 0.4 * k, 1.0, k)
            for k in range(1, 9)}
    sends = {k: [_trajectory(cmd)] for k, cmd in good.items()}
    sends[2].append(_trajectory(IntervalCommand(2.5, 1.0, 'insert', 0.001, 0.0, 1.0, 2)))
    sends[3].append(_trajectory(IntervalCommand(3.0, 2.0, 'insert', 0.001, 0.0, 1.0, 3)))
    sends[4].append(_trajectory(good[4], joint_names=['x', 'y']))
    sends[5] = [_trajectory(good[5], velocity=math.nan)]
    sends[9] = [_trajectory(IntervalCommand(9.0, 1.0, 'retract', 1.0, seq=9))]
    sends[10] = [_trajectory(IntervalCommand(9.0, 1.0, 'insert', 0.001, 0.0, 1.0, 9))]  # late
    if name == 'workspace':
        return {'max_speed': 0.01}, WORKSPACE_AIM, sends
    # Along the entry axis z, down to 12 mm: the surface of the sphere O1 (z = 12-18 mm).
    return {'max_speed': 0.004, 'max_depth': 0.012}, None, sends


@pytest.mark.ros
@pytest.mark.timeout(120)
@pytest.mark.parametrize('name', ['workspace', 'depth'])
def test_device_node_keeps_its_limits_and_reports_refusals(name, ros_context, spin, wait_for):
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseStamped
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String
    from trajectory_msgs.msg import JointTrajectory

    from needle_steering.ros import conversions as conv
    from needle_steering.ros.insertion_device_node import InsertionDeviceNode
    from needle_steering.ros.qos import (CLOCK_QOS, COMMAND_TOPIC, JOINT_STATES_TOPIC,
                                         recording_qos, TOPIC_QOS)

    scene_file = SCENES / 'short-3d-2.yaml'
    scene = load_scene(scene_file)
    limits, aim, sends = _scenario(name)
    params = {'use_sim_time': True, 'scene_file': str(scene_file), 'seed': 3,
              'publish_period': 0.02, **limits}
    device = InsertionDeviceNode(context=ros_context, parameter_overrides=[
        Parameter(key, value=value) for key, value in params.items()])
    probe = Node('safety_probe', context=ros_context)
    clock_pub = probe.create_publisher(Clock, '/clock', CLOCK_QOS)
    command_pub = probe.create_publisher(JointTrajectory, COMMAND_TOPIC,
                                         TOPIC_QOS[COMMAND_TOPIC])
    aim_pub = probe.create_publisher(PoseStamped, '/needle/entry_aim',
                                     TOPIC_QOS['/needle/entry_aim'])
    received = {}
    for topic, msg_type in (('/sim/tip_pose', PoseStamped), (JOINT_STATES_TOPIC, JointState),
                            ('/diagnostics', DiagnosticArray), ('/needle/events', String)):
        received[topic] = []
        probe.create_subscription(msg_type, topic, received[topic].append,
                                  recording_qos(TOPIC_QOS[topic]))
    spin(device, probe)
    device.trigger_configure()
    device.trigger_activate()
    assert wait_for(lambda: command_pub.get_subscription_count() == 1
                    and aim_pub.get_subscription_count() == 1
                    and probe.count_publishers('/sim/tip_pose') == 1, timeout_s=DISCOVERY_S)
    truth = received['/sim/tip_pose']

    def step_to(t_ns):
        msg = Clock(clock=conv.nanoseconds_to_stamp(t_ns))
        assert wait_for(lambda: clock_pub.publish(msg) or (
            device.get_clock().now().nanoseconds == t_ns and truth
            and conv.stamp_to_nanoseconds(truth[-1].header.stamp) >= t_ns),
            timeout_s=DISCOVERY_S, period_s=0.002), t_ns

    if aim is not None:
        rotation = Rotation.align_vectors([aim], [[0.0, 0.0, 1.0]])[0].as_matrix()
        aim_pub.publish(conv.pose_to_msg(make_pose(rotation, scene.entry_position),
                                         conv.seconds_to_stamp(1.0)))
    received_before = 0
    for t_ns in range(TICK_NS, 11 * NS + TICK_NS, TICK_NS):
        step_to(t_ns)
        if t_ns % NS == NS // 2:  # half way through interval k - 1, the messages for k
            batch = sends.get(t_ns // NS + 1, [])
            for msg in batch:
                command_pub.publish(msg)
            received_before += len(batch)
            assert wait_for(lambda: sum(device.counts[key] for key in (
                'commands_received', 'commands_rejected')) >= received_before)
    counts = device.counts

    # The truth never left the limits.
    positions = np.array([[m.pose.position.x, m.pose.position.y, m.pose.position.z]
                          for m in truth])
    assert len(truth) == 11 * NS // TICK_NS + 1
    assert scene.workspace.contains(positions, tol=TOL).all()
    moved = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    assert moved.max() <= limits['max_speed'] * TICK_NS / NS + TOL
    joints = received[JOINT_STATES_TOPIC]
    depths = np.array([m.position[0] for m in joints])
    speeds = np.array([m.velocity[0] for m in joints])
    assert depths.max() <= limits.get('max_depth', math.inf) + TOL
    assert np.abs(speeds).max() <= limits['max_speed'] + TOL
    if name == 'workspace':  # stopped on the x face of the box
        assert positions[:, 0].max() == pytest.approx(scene.workspace.max[0], abs=1e-8)
    else:
        assert depths.max() == pytest.approx(limits['max_depth'], abs=1e-12)

    # Every over-limit or malformed command was refused or shortened, each with a WARN.
    # Off the grid, 2 s long, wrong joints, NaN speed (its interval is then a hold).
    assert counts['commands_rejected'] == 4
    assert counts['commands_late'] == 1
    assert counts['commands_limited'] == 8  # every insertion (past a limit), the retraction
    refusals = sum(counts[key] for key in ('commands_rejected', 'commands_late',
                                           'commands_refused', 'commands_limited'))

    def warnings():
        statuses = [conv.diagnostic_status(msg, 'insertion_device')
                    for msg in list(received['/diagnostics'])]
        return [message for level, message, _ in filter(None, statuses)
                if level in ('WARN', 'ERROR') and any(word in message for word in (
                    'limited', 'refused', 'rejected', 'not one interval'))]

    assert wait_for(lambda: len(warnings()) == refusals), (refusals, warnings())

    # The safety margin: an event when (and only when) the true tip came within it.
    clearance = scene.obstacles_at(0.0).distance(positions)
    events = [conv.event_from_msg(m) for m in received['/needle/events']
              if conv.event_from_msg(m)['event'] == 'safety_margin_violation']
    assert bool(events) == bool((clearance < scene.safety_margin).any())
    if name == 'depth':
        assert [e['obstacle'] for e in events] == ['O1']
        assert events[0]['clearance_m'] < scene.safety_margin
