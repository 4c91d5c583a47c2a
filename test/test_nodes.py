"""The four closed-loop nodes in process: parameters, timing on /clock, core equivalence."""

import math
from pathlib import Path
import subprocess
import sys

import pytest

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402, I100
from geometry_msgs.msg import PoseArray, PoseStamped, Vector3Stamped  # noqa: E402
from nav_msgs.msg import Path as PathMsg  # noqa: E402
import numpy as np  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import String  # noqa: E402
from trajectory_msgs.msg import JointTrajectory  # noqa: E402
from visualization_msgs.msg import MarkerArray  # noqa: E402
import yaml  # noqa: E402

from needle_steering.core import kinematics as kin  # noqa: E402
from needle_steering.core.closed_loop import DEFAULT_ORIENTATION_NOISE  # noqa: E402
from needle_steering.core.curvature_estimator import (  # noqa: E402
    CurvatureEstimate, CurvatureEstimator)
from needle_steering.core.datatypes import (  # noqa: E402
    AnatomyMeasurement, IntervalCommand, TipMeasurement)
from needle_steering.core.encoders import encoder_readings  # noqa: E402
from needle_steering.core.multi_target import entry_pose  # noqa: E402
from needle_steering.core.needle_sim import NeedleInTissue  # noqa: E402
from needle_steering.core.procedure import ProcedureConfig, ReplanningProcedure  # noqa: E402
from needle_steering.core.scene import SceneError  # noqa: E402
from needle_steering.core.scene_yaml import load_scene  # noqa: E402
from needle_steering.core.tracker import TrackerConfig, UltrasoundTracker  # noqa: E402
from needle_steering.ros import conversions as conv  # noqa: E402
from needle_steering.ros.curvature_estimator_node import CurvatureEstimatorNode  # noqa: E402
from needle_steering.ros.insertion_device_node import InsertionDeviceNode  # noqa: E402
from needle_steering.ros.qos import (  # noqa: E402
    CLOCK_QOS, COMMAND_TOPIC, JOINT_STATES_TOPIC, KAPPA_TOPIC, PLAN_MARKERS_TOPIC, SCENE_TOPIC,
    TOPIC_QOS)
from needle_steering.ros.replanner_node import ReplannerNode  # noqa: E402
from needle_steering.ros.ultrasound_tracker_node import UltrasoundTrackerNode  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.timeout(60)]

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / 'config' / 'needle_steering.yaml'
# The tests' own scene: two targets, and an obstacle on the entry axis (z = 12-18 mm).
SCENE_TEXT = '''
name: nodes-test
dimension: 3
workspace: {min: [-0.025, -0.025, 0.0], max: [0.025, 0.025, 0.1]}
entry: {position: [0.0, 0.0, 0.0]}
needle: {kappa0: 20.0, max_turn_deg: 90}
target_radius: 0.001
safety_margin: 0.0005
targets:
- {name: T1, position: [0.004, -0.003, 0.032]}
- {name: T2, position: [-0.003, 0.004, 0.026]}
obstacles:
- {name: O1, sphere: {center: [0.0, 0.0, 0.015], radius: 0.003}}
tissue: {kappa_noise: 0.05, phi_noise_deg: 3.0}
tracking: {rate_hz: 25, position_noise: 0.0002}
'''
NODE_CLASSES = {'insertion_device': InsertionDeviceNode,
                'ultrasound_tracker': UltrasoundTrackerNode,
                'curvature_estimator': CurvatureEstimatorNode, 'replanner': ReplannerNode}
CONTROLLER_NODES = ('curvature_estimator', 'replanner')
DISCOVERY_S = 10.0
NS = 10**9
STEP_NS = 10_000_000  # the test clock's step, 0.01 s
# Parameters every rclpy node declares itself.
ROS_PARAMETERS = {'use_sim_time', 'start_type_description_service'}


@pytest.fixture(scope='module')
def scene_file(tmp_path_factory):
    """Return the path of the tests' scene file."""
    path = tmp_path_factory.mktemp('scene') / 'nodes-test.yaml'
    path.write_text(SCENE_TEXT, encoding='utf8')
    return path


@pytest.fixture
def sim_params(scene_file):
    """Return a function giving the overrides of a node on simulated time, test scene."""
    def _params(**extra):
        values = {'use_sim_time': True, 'scene_file': str(scene_file), **extra}
        return [Parameter(name, value=value) for name, value in values.items()]

    return _params


def controller_subscriptions(node, names=CONTROLLER_NODES, namespace='/'):
    """
    Return the topics the controller nodes subscribe to, as the live graph shows them.

    Asserts that none of them is simulation truth (`/sim/...`, docs/topics.md).

    :param node: any node of the graph (its graph view is used)
    :returns: node name -> sorted topic names
    """
    out = {}
    for name in names:
        topics = sorted(topic for topic, _ in
                        node.get_subscriber_names_and_types_by_node(name, namespace))
        truth = [t for t in topics if t.startswith('/sim/')]
        assert not truth, f'{name} subscribes to simulation truth: {truth}'
        out[name] = topics
    return out


class Probe:
    """A test node: publishes /clock and records what it subscribes to."""

    def __init__(self, context, subscriptions=()):
        """Create the node; `subscriptions` are (topic, type, QoS) to record."""
        self.node = Node('test_probe', context=context)
        self.clock = self.node.create_publisher(Clock, '/clock', CLOCK_QOS)
        self.received = {}
        for topic, msg_type, qos in subscriptions:
            self.received[topic] = []
            self.node.create_subscription(msg_type, topic, self.received[topic].append, qos)

    def publisher(self, msg_type, topic, qos=None):
        """Return a publisher with the topic's contract QoS."""
        return self.node.create_publisher(msg_type, topic, qos or TOPIC_QOS[topic])

    def set_clock(self, wait_for, nodes, t_ns):
        """Publish /clock until every node's clock reads t_ns (best effort may drop)."""
        msg = Clock(clock=conv.nanoseconds_to_stamp(t_ns))
        assert wait_for(lambda: self.clock.publish(msg) or all(
            n.get_clock().now().nanoseconds == t_ns for n in nodes), timeout_s=DISCOVERY_S,
            period_s=0.002), f'clock {t_ns} not received'


def status_of(msgs, name):
    """Return the (level, message, values) of each DiagnosticArray status named `name`."""
    return [s for s in (conv.diagnostic_status(m, name) for m in msgs) if s is not None]


# --- conversions added for the nodes ------------------------------------------------------------

@pytest.mark.parametrize('cmd', [
    IntervalCommand(3.0, 1.0, 'insert', 0.005, 0.7, 0.3),
    IntervalCommand(12.5, 0.5, 'insert', 0.0025, -2.5, 1.0),
    IntervalCommand(4.0, 1.0, 'insert', 0.005, 0.0, 0.0),
    IntervalCommand(7.0, 1.0, 'insert', 0.0, 0.5, 0.5),
    IntervalCommand(5.0, 1.0, 'retract', 0.004),
    IntervalCommand(6.0, 1.0, 'hold')])
def test_interval_command_round_trip(cmd):
    msg = conv.interval_command_to_msg(cmd, start_depth=0.01, start_rotation=1.0)
    assert list(msg.joint_names) == ['insertion', 'rotation']
    assert conv.stamp_to_seconds(msg.header.stamp) == cmd.stamp
    back = conv.interval_command_from_msg(msg)
    assert (back.kind, back.stamp, back.duration) == (cmd.kind, cmd.stamp, cmd.duration)
    assert back.seq == round(cmd.stamp / cmd.duration)  # the interval index
    assert back.length == pytest.approx(cmd.length, abs=1e-15)
    assert back.phi == pytest.approx(cmd.phi, abs=1e-15)
    assert back.alpha == pytest.approx(cmd.alpha, abs=1e-8)
    # The trajectory's positions are joint positions from the start values.
    end = msg.points[-1].positions
    sign = -1.0 if cmd.kind == 'retract' else 1.0
    assert end[0] == pytest.approx(0.01 + sign * cmd.length, abs=1e-15)


def test_quaternions_are_scipys_exactly():
    rng = np.random.default_rng(9)
    rotations = np.concatenate([
        Rotation.random(500, random_state=rng).as_matrix(),
        np.array([np.eye(3), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]),
                  np.diag([-1.0, -1.0, 1.0])]),
        Rotation.from_rotvec([[math.pi, 0.0, 0.0], [0.0, 0.0, -math.pi]]).as_matrix()])
    expected = Rotation.from_matrix(rotations).as_quat(canonical=True)
    np.testing.assert_array_equal(conv.quaternions_from_rotations(rotations), expected)
    np.testing.assert_array_equal([conv.quaternions_from_rotations(r) for r in rotations],
                                  expected)


def test_interval_command_alpha_is_the_profile_duty_cycle():
    rng = np.random.default_rng(5)
    for _ in range(200):
        cmd = IntervalCommand(float(rng.integers(0, 500)), 1.0, 'insert',
                              float(rng.uniform(0.0, 0.01)), float(rng.uniform(-3.0, 3.0)),
                              float(rng.uniform(0.002, 0.998)))
        back = conv.interval_command_from_msg(conv.interval_command_to_msg(cmd))
        assert abs(back.alpha - cmd.alpha) < 1e-8


def test_interval_command_from_msg_refuses_mixed_speeds():
    phases = [kin.Phase(0.5, 0.01, 0.0, False), kin.Phase(0.5, -0.01, 0.0, False)]
    msg = conv.command_to_msg(phases, conv.seconds_to_stamp(1.0))
    with pytest.raises(ValueError, match='one insertion speed'):
        conv.interval_command_from_msg(msg)


def test_kappa_round_trip_and_layout():
    estimate = CurvatureEstimate(17.5, 0.81, 3.0, True, 17.9)
    msg = conv.kappa_to_msg(estimate, conv.seconds_to_stamp(3.0))
    assert (msg.vector.x, msg.vector.y, msg.vector.z) == (17.5, 0.9, 1.0)
    back = conv.kappa_from_msg(msg)
    assert (back.kappa, back.stamp, back.accepted) == (17.5, 3.0, True)
    assert back.variance == pytest.approx(0.81)


def test_joint_state_diagnostics_and_path():
    joints = conv.joint_state_to_msg(0.02, -1.5, conv.seconds_to_stamp(2.0))
    assert list(joints.name) == ['insertion', 'rotation']
    assert list(joints.position) == [0.02, -1.5]
    diag = conv.diagnostics_to_msg(conv.seconds_to_stamp(1.0), 'replanner', 'WARN', 'late',
                                   {'replan_latency_s': 0.125, 'deadline_misses': 2,
                                    'done': False})
    level, message, values = conv.diagnostic_status(diag, 'replanner')
    assert (level, message) == ('WARN', 'late')
    assert values == {'replan_latency_s': '0.125', 'deadline_misses': '2', 'done': 'false'}
    assert conv.diagnostic_status(diag, 'other') is None
    points = np.array([[0.0, 0.0, 0.0], [0.0, 0.001, 0.01]])
    path = conv.positions_to_path(points, conv.seconds_to_stamp(1.0))
    np.testing.assert_array_equal(conv.poses_from_path(path)[:, :3, 3], points)


# --- parameters and start-up --------------------------------------------------------------------

@pytest.mark.parametrize('name', sorted(NODE_CLASSES))
def test_parameters_file_values_reach_every_node(name, ros_context, monkeypatch):
    monkeypatch.chdir(REPO)  # the file's scene_file is relative to the working directory
    block = yaml.safe_load(CONFIG.read_text())[f'/**/{name}']['ros__parameters']
    node = NODE_CLASSES[name](context=ros_context,
                              cli_args=['--ros-args', '--params-file', str(CONFIG)])
    try:
        assert node.get_name() == name
        for key, value in block.items():
            assert node.has_parameter(key), f'{name}: {key} in the file is not a parameter'
            assert node.get_parameter(key).value == value, key
        declared = set(node.list_parameters([], 0).names) - ROS_PARAMETERS
        assert declared == set(block), f'{name}: parameters missing from the file'
        for key in declared:
            descriptor = node.describe_parameter(key)
            assert descriptor.description, f'{name}: {key} has no description'
    finally:
        node.destroy_node()


@pytest.mark.parametrize('name', sorted(set(NODE_CLASSES) - {'insertion_device'}))
def test_bad_scene_raises_scene_error(name, ros_context):
    with pytest.raises(SceneError, match='scene_file'):
        NODE_CLASSES[name](context=ros_context)
    bad = REPO / 'test' / 'scenes_bad' / 'empty.yaml'
    with pytest.raises(SceneError):
        NODE_CLASSES[name](context=ros_context, parameter_overrides=[
            Parameter('scene_file', value=str(bad))])


def test_a_bad_scene_fails_the_devices_configure(ros_context):
    from lifecycle_msgs.msg import State
    from rclpy.lifecycle import TransitionCallbackReturn

    bad = REPO / 'test' / 'scenes_bad' / 'empty.yaml'
    for overrides in ([], [Parameter('scene_file', value=str(bad))]):
        device = InsertionDeviceNode(context=ros_context, parameter_overrides=overrides)
        try:
            assert device.trigger_configure() == TransitionCallbackReturn.FAILURE
            assert device._state_machine.current_state[0] == State.PRIMARY_STATE_UNCONFIGURED
        finally:
            device.destroy_node()


@pytest.mark.parametrize('module, args', [
    ('insertion_device_node', ['-p', 'max_speed:=5.0']),  # out of its range
    ('replanner_node', ['-p', 'scene_file:=config/scenes/prostate-10.yaml', '-p',
                        'strategy:=greedy']),
])
def test_main_exits_2_with_one_error_line(module, args):
    result = subprocess.run(
        [sys.executable, '-m', f'needle_steering.ros.{module}', '--ros-args', *args],
        cwd=REPO, capture_output=True, text=True, timeout=30)
    assert result.returncode == 2
    output = (result.stdout + result.stderr).strip().splitlines()
    assert len(output) == 1 and 'cannot start' in output[0], output
    assert 'Traceback' not in result.stderr


# --- ultrasound tracker -------------------------------------------------------------------------

def test_tracker_samples_the_truth_at_25_hz(ros_context, spin, wait_for, scene_file,
                                            sim_params):
    scene = load_scene(scene_file)
    tracker = UltrasoundTrackerNode(context=ros_context, parameter_overrides=sim_params(seed=3))
    probe = Probe(ros_context, [
        ('/needle/tip_pose', PoseStamped, TOPIC_QOS['/needle/tip_pose']),
        ('/needle/targets', PoseArray, TOPIC_QOS['/needle/targets']),
        ('/needle/obstacles', MarkerArray, TOPIC_QOS['/needle/obstacles'])])
    truth_pub = probe.publisher(PoseStamped, '/sim/tip_pose')
    targets_pub = probe.publisher(PoseArray, '/sim/targets')
    spin(tracker, probe.node)
    assert wait_for(lambda: truth_pub.get_subscription_count() == 1
                    and len(probe.node.get_publishers_info_by_topic('/needle/tip_pose')) == 1,
                    timeout_s=DISCOVERY_S)
    tips = probe.received['/needle/tip_pose']

    # The truth: a straight insertion at 5 mm/s along z, the truth at 50 Hz on the clock.
    def truth_at(t_ns):
        return kin.make_pose(np.eye(3), np.array([0.0, 0.0, 0.005 * t_ns / NS]))

    truth_stamps = []
    for t_ns in range(0, 2 * NS + 1, STEP_NS):
        probe.set_clock(wait_for, [tracker], t_ns)
        if t_ns % (2 * STEP_NS):
            continue
        stamp = conv.nanoseconds_to_stamp(t_ns)
        expected = len(range(0, t_ns + 1, 4 * STEP_NS))
        # Best effort: republish this instant's truth until the tracker has taken its sample.
        ok = wait_for(lambda: truth_pub.publish(conv.pose_to_msg(truth_at(t_ns), stamp))
                      or targets_pub.publish(conv.positions_to_pose_array(
                          scene.target_positions(t_ns / NS), stamp))
                      or tracker.counts['samples'] >= expected
                      and (t_ns % (4 * STEP_NS) or len(tips) >= expected),
                      timeout_s=DISCOVERY_S, period_s=0.002)
        assert ok, f'no sample for {t_ns} ns'
        truth_stamps.append(t_ns)
    assert wait_for(lambda: len(probe.received['/needle/obstacles']) == len(tips) == 51)

    stamps = np.array([conv.stamp_to_nanoseconds(m.header.stamp) for m in tips])
    np.testing.assert_array_equal(stamps, np.arange(51) * 40_000_000)  # 25 Hz, exactly
    assert {m.header.frame_id for m in tips} == {'world'}
    for topic in ('/needle/targets', '/needle/obstacles'):
        msgs = probe.received[topic]
        got = [conv.stamp_to_nanoseconds(m.header.stamp) if topic == '/needle/targets'
               else conv.stamp_to_nanoseconds(m.markers[0].header.stamp) for m in msgs]
        np.testing.assert_array_equal(got, stamps)
    # Noise present, and drawn as the in-process loop draws it (seeded [seed, 1]).
    core = UltrasoundTracker(TrackerConfig(25.0, scene.tracking.position_noise,
                                           DEFAULT_ORIENTATION_NOISE),
                             np.random.default_rng([3, 1]))
    errors = []
    for tip, targets, markers, t_ns in zip(tips, probe.received['/needle/targets'],
                                           probe.received['/needle/obstacles'], stamps):
        t = t_ns / NS
        measured = core.measure_tip(truth_at(t_ns))
        np.testing.assert_allclose(conv.pose_from_msg(tip), measured, atol=1e-12)
        obstacles = core.measure_obstacles(tuple(o.at(t) for o in scene.obstacles))
        np.testing.assert_array_equal(conv.markers_to_obstacles(markers)[0].center,
                                      obstacles[0].center)
        np.testing.assert_array_equal(conv.positions_from_pose_array(targets),
                                      core.measure_points(scene.target_positions(t)))
        errors.append(measured[:3, 3] - truth_at(t_ns)[:3, 3])
    std = float(np.std(errors))
    assert 0.5 * scene.tracking.position_noise < std < 1.5 * scene.tracking.position_noise


def test_tracker_publishes_nothing_without_fresh_truth(ros_context, spin, wait_for, scene_file,
                                                       sim_params):
    tracker = UltrasoundTrackerNode(context=ros_context, parameter_overrides=sim_params())
    probe = Probe(ros_context, [('/needle/tip_pose', PoseStamped,
                                 TOPIC_QOS['/needle/tip_pose'])])
    truth_pub = probe.publisher(PoseStamped, '/sim/tip_pose')
    targets_pub = probe.publisher(PoseArray, '/sim/targets')
    spin(tracker, probe.node)
    assert wait_for(lambda: truth_pub.get_subscription_count() == 1, timeout_s=DISCOVERY_S)
    scene = load_scene(scene_file)

    def publish_truth(t_ns):
        stamp = conv.nanoseconds_to_stamp(t_ns)
        truth_pub.publish(conv.pose_to_msg(np.eye(4), stamp))
        targets_pub.publish(conv.positions_to_pose_array(scene.target_positions(0.0), stamp))

    probe.set_clock(wait_for, [tracker], 0)
    assert wait_for(lambda: publish_truth(0) or tracker.counts['samples'] == 1,
                    timeout_s=DISCOVERY_S)
    # A 1 s gap in the truth: its sample times are skipped, never filled with old truth.
    assert wait_for(lambda: publish_truth(NS) or tracker.counts['samples'] == 2,
                    timeout_s=DISCOVERY_S)
    assert tracker.counts['samples_skipped'] == 24
    stamps = [conv.stamp_to_nanoseconds(m.header.stamp)
              for m in probe.received['/needle/tip_pose']]
    assert set(stamps) <= {0, NS}


# --- curvature estimator ------------------------------------------------------------------------

def _insertion(rng, kappa, intervals, noise):
    """Return commands and noisy tracked positions (stamps (k, k + 1] s) of an insertion."""
    pose = np.eye(4)
    commands, samples = [], []
    for k in range(intervals):
        cmd = IntervalCommand(float(k), 1.0, 'insert', 0.005, float(rng.uniform(-0.4, 0.4)),
                              float(rng.uniform(0.0, 0.5)), k)
        # What the estimator hears: the command as the device gets it.
        cmd = conv.interval_command_from_msg(conv.interval_command_to_msg(cmd))
        commands.append(cmd)
        curvature = kappa * (1.0 - cmd.alpha)
        s = np.arange(1, 26) / 25.0
        points = kin.arc_points(pose, np.float64(cmd.length), np.float64(curvature),
                                np.float64(cmd.phi), 26)[1:]
        assert len(points) == len(s)
        for t, p in zip(k + s, points):
            samples.append((round(t * NS), p + rng.normal(0.0, noise, 3)))
        pose = pose @ kin.arc_transform(cmd.length, curvature, cmd.phi)
    return commands, samples


def _joint_states(commands):
    """Return the device's joint states of full insertions (core.encoders), stamp order."""
    msgs, depth, angle = [], 0.0, 0.0
    for cmd in commands:
        msg = conv.interval_command_to_msg(cmd)
        schedule = list(zip([conv.stamp_to_nanoseconds(p.time_from_start) for p in msg.points],
                            conv.command_from_msg(msg)))
        t0 = round(cmd.stamp * NS)
        readings, angle = encoder_readings(t0, NS, depth, angle, 'insert', cmd.phi,
                                           (cmd.stamp, cmd.stamp + 1.0, cmd.length), schedule)
        depth += cmd.length
        for stamp_ns, d, a, v, omega in readings:
            state = conv.joint_state_to_msg(d, a, conv.nanoseconds_to_stamp(stamp_ns))
            state.velocity = [v, omega]
            msgs.append(state)
    end = round((commands[-1].stamp + 1.0) * NS)
    last = conv.joint_state_to_msg(depth, angle, conv.nanoseconds_to_stamp(end))
    last.velocity = [0.0, 0.0]
    return msgs + [last]


def test_estimator_node_reproduces_the_core_estimator(ros_context, spin, wait_for, scene_file,
                                                      sim_params):
    scene = load_scene(scene_file)
    noise = scene.tracking.position_noise
    commands, samples = _insertion(np.random.default_rng(11), 17.0, 10, noise)
    estimator = CurvatureEstimatorNode(context=ros_context, parameter_overrides=sim_params())
    probe = Probe(ros_context, [(KAPPA_TOPIC, Vector3Stamped, TOPIC_QOS[KAPPA_TOPIC])])
    tip_pub = probe.publisher(PoseStamped, '/needle/tip_pose')
    joints_pub = probe.publisher(JointState, JOINT_STATES_TOPIC)
    spin(estimator, probe.node)
    assert wait_for(lambda: tip_pub.get_subscription_count() == 1
                    and joints_pub.get_subscription_count() == 1
                    and len(probe.node.get_subscriptions_info_by_topic(KAPPA_TOPIC)) == 1,
                    timeout_s=DISCOVERY_S)
    probe.set_clock(wait_for, [estimator], 0)
    states = _joint_states(commands)
    for msg in states:
        joints_pub.publish(msg)
    assert wait_for(lambda: estimator.counts['joint_states_received'] == len(states))
    # A NaN pose is rejected and changes nothing.
    bad = conv.pose_to_msg(np.eye(4), conv.nanoseconds_to_stamp(10_000_000))
    bad.pose.position.x = math.nan
    tip_pub.publish(bad)
    assert wait_for(lambda: estimator.counts['poses_rejected'] == 1)
    for i, (t_ns, position) in enumerate(samples):
        probe.set_clock(wait_for, [estimator], t_ns)
        msg = conv.pose_to_msg(kin.make_pose(np.eye(3), position),
                               conv.nanoseconds_to_stamp(t_ns))
        assert wait_for(lambda: estimator.counts['poses_received'] > i
                        or tip_pub.publish(msg), timeout_s=DISCOVERY_S, period_s=0.005)
    kappas = probe.received[KAPPA_TOPIC]
    assert wait_for(lambda: len(kappas) == len(commands))

    core = CurvatureEstimator(scene.kappa0, prior_std=0.25 * scene.kappa0,
                              process_std=0.05 * scene.kappa0, position_noise=noise)
    expected = []
    for k, cmd in enumerate(commands):
        for t_ns, position in samples[25 * k:25 * (k + 1)]:
            core.add_position(t_ns / NS, position)
        expected.append(core.close_interval(float(k + 1), cmd.alpha, cmd.phi))
    assert [conv.stamp_to_nanoseconds(m.header.stamp) for m in kappas] == [
        (k + 1) * NS for k in range(len(commands))]
    # The bevel turns come from differences of the shaft angle: exact to its rounding.
    for msg, estimate in zip(kappas, expected):
        assert msg.vector.x == pytest.approx(estimate.kappa, rel=1e-12)
        assert msg.vector.y == pytest.approx(math.sqrt(estimate.variance), rel=1e-12)
        assert msg.vector.z == (1.0 if estimate.accepted else 0.0)
    assert sum(e.accepted for e in expected) >= 4  # the filter did update
    assert abs(expected[-1].kappa - 17.0) < 0.15 * 17.0


# --- insertion device ---------------------------------------------------------------------------

def test_device_executes_commands_and_its_watchdog_holds(ros_context, spin, wait_for, scene_file,
                                                         sim_params):
    scene = load_scene(scene_file)
    device = InsertionDeviceNode(context=ros_context,
                                 parameter_overrides=sim_params(seed=4, publish_period=0.02))
    probe = Probe(ros_context, [
        ('/sim/tip_pose', PoseStamped, TOPIC_QOS['/sim/tip_pose']),
        (JOINT_STATES_TOPIC, JointState, TOPIC_QOS[JOINT_STATES_TOPIC]),
        (SCENE_TOPIC, String, TOPIC_QOS[SCENE_TOPIC]),
        ('/needle/events', String, TOPIC_QOS['/needle/events']),
        ('/diagnostics', DiagnosticArray, TOPIC_QOS['/diagnostics'])])
    command_pub = probe.publisher(JointTrajectory, COMMAND_TOPIC)
    spin(device, probe.node)
    device.trigger_configure()
    device.trigger_activate()
    assert wait_for(lambda: command_pub.get_subscription_count() == 1
                    and len(probe.node.get_subscriptions_info_by_topic('/sim/tip_pose')) == 1,
                    timeout_s=DISCOVERY_S)
    assert wait_for(lambda: probe.received[SCENE_TOPIC], timeout_s=DISCOVERY_S)
    assert yaml.safe_load(probe.received[SCENE_TOPIC][0].data)['name'] == 'nodes-test'
    truth = probe.received['/sim/tip_pose']
    core = NeedleInTissue(scene, np.random.default_rng([4, 0]))
    core.execute(IntervalCommand(0.0, 1.0, 'hold', seq=0))

    def send(cmd):
        count = device.counts['commands_received']
        command_pub.publish(conv.interval_command_to_msg(cmd))
        assert wait_for(lambda: device.counts['commands_received'] == count + 1)

    def run_to(t_end_ns):
        """Step the clock; at every truth tick wait for the device's message."""
        t_ns = probe_time[0]
        while t_ns < t_end_ns:
            t_ns += STEP_NS
            probe.set_clock(wait_for, [device], t_ns)
            if t_ns % (2 * STEP_NS) == 0:
                assert wait_for(lambda: truth and conv.stamp_to_nanoseconds(
                    truth[-1].header.stamp) >= t_ns), t_ns
        probe_time[0] = t_ns

    probe_time = [0]
    # Straight (full duty cycle) along the entry axis z: into obstacle O1 at z = 12-18 mm.
    commands = [IntervalCommand(float(k), 1.0, 'insert', 0.005, 0.3 * k, 1.0, k)
                for k in (1, 2, 3)]
    for cmd in commands:
        send(cmd)
    run_to(4 * NS)
    stamps = np.array([conv.stamp_to_nanoseconds(m.header.stamp) for m in truth])
    np.testing.assert_array_equal(stamps, np.arange(201) * 20_000_000)  # t = 0 included
    # The truth is the core simulation's, command by command (same seed stream).
    for cmd in commands:
        core.execute(conv.interval_command_from_msg(conv.interval_command_to_msg(cmd)))
        for msg in truth:
            t_ns = conv.stamp_to_nanoseconds(msg.header.stamp)
            if cmd.stamp * NS < t_ns <= (cmd.stamp + 1) * NS:
                np.testing.assert_allclose(conv.pose_from_msg(msg), core.pose_at(t_ns / NS),
                                           atol=1e-12)
    depth = [m.pose.position.z for m in truth]
    assert depth[50] == depth[0] and depth[100] > depth[50] + 0.004  # held, then inserted
    joints = probe.received[JOINT_STATES_TOPIC]
    assert [conv.stamp_to_seconds(m.header.stamp) for m in joints] == [0.0, 1.0, 2.0, 3.0, 4.0]
    assert joints[-1].position[0] == pytest.approx(0.015, abs=1e-12)

    # No commands for 2 intervals: the needle stops, the watchdog says so.
    run_to(6 * NS + 2 * STEP_NS)
    assert device.watchdog == 'stale'
    still = truth[-1].pose.position.z
    assert still == pytest.approx(depth[-1], abs=1e-15)
    # (ERROR, not WARN: the tip is inside O1's safety margin.)
    assert wait_for(lambda: any(level == 'ERROR' and values['watchdog'] == 'stale'
                                for level, _, values in status_of(
                                    probe.received['/diagnostics'], 'insertion_device')))
    events = [conv.event_from_msg(m) for m in probe.received['/needle/events']]
    assert [(e['event'], e['obstacle']) for e in events] == [('safety_margin_violation', 'O1')]
    assert events[0]['clearance_m'] < scene.safety_margin
    # A command for an interval that has begun is refused; a fresh one resumes.
    send(IntervalCommand(6.0, 1.0, 'insert', 0.005, 0.0, 0.0, 6))
    assert device.counts['commands_late'] == 1
    send(IntervalCommand(7.0, 1.0, 'insert', 0.005, 0.0, 0.0, 7))
    run_to(8 * NS)
    assert device.watchdog == 'ok'
    assert truth[-1].pose.position.z > still + 0.004
    assert device.counts['commands_executed'] == 4


# --- replanner ----------------------------------------------------------------------------------

def test_replanner_node_reproduces_the_core_procedure(ros_context, spin, wait_for, scene_file,
                                                      sim_params):
    scene = load_scene(scene_file)
    params = sim_params(seed=2, budget_fraction=1.0)  # a budget no update reaches
    replanner = ReplannerNode(context=ros_context, parameter_overrides=params)
    probe = Probe(ros_context, [
        (COMMAND_TOPIC, JointTrajectory, TOPIC_QOS[COMMAND_TOPIC]),
        ('/needle/events', String, TOPIC_QOS['/needle/events']),
        ('/needle/plan', PathMsg, TOPIC_QOS['/needle/plan']),
        (PLAN_MARKERS_TOPIC, MarkerArray, TOPIC_QOS[PLAN_MARKERS_TOPIC]),
        ('/diagnostics', DiagnosticArray, TOPIC_QOS['/diagnostics'])])
    tip_pub = probe.publisher(PoseStamped, '/needle/tip_pose')
    targets_pub = probe.publisher(PoseArray, '/needle/targets')
    obstacles_pub = probe.publisher(MarkerArray, '/needle/obstacles')
    kappa_pub = probe.publisher(Vector3Stamped, KAPPA_TOPIC)
    spin(replanner, probe.node)
    assert wait_for(lambda: all(p.get_subscription_count() == 1 for p in (
        tip_pub, targets_pub, obstacles_pub, kappa_pub)) and len(
            probe.node.get_subscriptions_info_by_topic(COMMAND_TOPIC)) == 1,
        timeout_s=DISCOVERY_S)
    core = ReplanningProcedure(scene, 'multi', np.random.default_rng([2, 2]), 1.0, 1.0,
                               ProcedureConfig(position_noise=scene.tracking.position_noise))
    rng = np.random.default_rng(8)
    entry = entry_pose(scene)
    commands = probe.received[COMMAND_TOPIC]
    expected, in_flight, tip, anatomy = [], None, None, None
    # The procedure watches the anatomy for ProcedureConfig.warmup_s (10 s) before its first
    # insertion, so the run goes on until past it.
    n = int(ProcedureConfig().warmup_s) + 3
    for k in range(n):
        for t_ns in range(max(k - 1, 0) * NS + 40_000_000 * (k > 0), k * NS + 1, 40_000_000):
            probe.set_clock(wait_for, [replanner], t_ns)
            stamp = conv.nanoseconds_to_stamp(t_ns)
            # Measurements as the tracker sends them: a noisy tip at the entry, the anatomy.
            tip_msg = conv.pose_to_msg(kin.make_pose(
                np.eye(3), entry[:3, 3] + rng.normal(0.0, 2e-4, 3)), stamp)
            targets_msg = conv.positions_to_pose_array(
                scene.target_positions(0.0) + rng.normal(0.0, 2e-4, (2, 3)), stamp)
            obstacles_msg = conv.obstacles_to_markers(scene.obstacles, stamp)
            counts = replanner.counts
            targets_pub.publish(targets_msg)
            obstacles_pub.publish(obstacles_msg)
            assert wait_for(lambda: replanner.counts['anatomy_received'] > counts[
                'anatomy_received'] and (replanner.counts['poses_received'] > counts[
                    'poses_received'] or tip_pub.publish(tip_msg)), period_s=0.005)
            tip = TipMeasurement(t_ns / NS, conv.pose_from_msg(tip_msg))
            anatomy = AnatomyMeasurement(t_ns / NS, conv.positions_from_pose_array(targets_msg),
                                         tuple(conv.markers_to_obstacles(obstacles_msg)))
            core.observe_tip(tip)
            core.observe_anatomy(anatomy)
        kappa = scene.kappa0 if k == 0 else 19.0
        if k > 0:
            kappa_pub.publish(conv.kappa_to_msg(CurvatureEstimate(19.0, 1.0, k, True, 19.0),
                                                conv.nanoseconds_to_stamp(k * NS)))
        assert wait_for(lambda: len(commands) == k + 1, timeout_s=DISCOVERY_S)
        command, _ = core.update(float(k), tip, anatomy, kappa, in_flight)
        in_flight = command
        expected.append(command)
    for msg, cmd in zip(commands, expected):
        got = conv.interval_command_from_msg(msg)
        assert (got.kind, got.stamp) == (cmd.kind, cmd.stamp)
        assert got.length == pytest.approx(cmd.length, abs=1e-15)
        assert got.phi == pytest.approx(cmd.phi, abs=1e-15)
        assert got.alpha == pytest.approx(cmd.alpha, abs=1e-8)
    assert any(cmd.kind == 'insert' for cmd in expected)
    events = [conv.event_from_msg(m) for m in probe.received['/needle/events']]
    assert events[0] == {'event': 'procedure_started', 'strategy': 'multi', 'seed': 2,
                         'scene': 'nodes-test', 'delta': 1.0, 'stamp': 0.0}
    assert wait_for(lambda: len(probe.received['/needle/plan']) == n
                    and len(probe.received[PLAN_MARKERS_TOPIC]) == n)
    assert probe.received['/needle/plan'][-1].poses  # a plan toward a target

    # No measurements for boundary n until the clock is 0.6 s past it: the fallback update
    # holds, and the deadline (delta / 2) is missed, which diagnostics say.
    probe.set_clock(wait_for, [replanner], n * NS + 600_000_000)
    assert wait_for(lambda: len(commands) == n + 1, timeout_s=DISCOVERY_S)
    assert conv.interval_command_from_msg(commands[-1]).kind == 'hold'
    assert replanner.counts['deadline_misses'] == 1 and replanner.counts['late_updates'] == 1

    def replannings():
        return [s for s in status_of(probe.received['/diagnostics'], 'replanner')
                if 'replan_latency_s' in s[2]]

    assert wait_for(lambda: len(replannings()) == n + 1)  # one status per replanning
    statuses = replannings()
    assert [level for level, _, _ in statuses] == ['OK'] * n + ['WARN']
    assert statuses[-1][2]['deadline_misses'] == '1'
    assert float(statuses[-1][2]['command_delay_s']) == pytest.approx(0.6)


# --- the live graph -----------------------------------------------------------------------------

def test_controller_nodes_never_subscribe_to_the_truth(ros_context, spin, wait_for, sim_params):
    estimator = CurvatureEstimatorNode(context=ros_context, parameter_overrides=sim_params())
    replanner = ReplannerNode(context=ros_context, parameter_overrides=sim_params())
    probe = Probe(ros_context)
    spin(estimator, replanner, probe.node)
    expected = {'curvature_estimator': ['/clock', '/needle/joint_states', '/needle/tip_pose',
                                        '/needle/tracker_status'],
                'replanner': ['/clock', '/needle/duty_cycle', '/needle/joint_states', KAPPA_TOPIC,
                              '/needle/obstacles', '/needle/targets', '/needle/tip_pose',
                              '/needle/tracker_status']}
    assert wait_for(lambda: controller_subscriptions(probe.node) == expected,
                    timeout_s=DISCOVERY_S)


# --- spinning -----------------------------------------------------------------------------------

class _Context:
    def __init__(self) -> None:
        self.up = True

    def ok(self) -> bool:
        return self.up


class _FailingExecutor:
    """An events executor whose spin_once fails as rclpy's now and then does at SIGINT."""

    message = 'Unable to convert call argument'
    shuts_down = True

    def __init__(self, context) -> None:
        self.context = context

    def add_node(self, node) -> None:
        pass

    def spin_once(self, timeout_sec) -> None:
        if self.shuts_down:
            self.context.up = False
        raise RuntimeError(self.message)

    def shutdown(self) -> None:
        pass


def test_spin_ends_quietly_when_the_executor_fails_at_shutdown(monkeypatch):
    from types import SimpleNamespace

    from needle_steering.ros import node_main

    monkeypatch.setattr(node_main, 'EventsExecutor', _FailingExecutor)
    node_main.spin(SimpleNamespace(context=_Context()))  # the end of the spin, no error

    class StillUp(_FailingExecutor):
        message, shuts_down = 'a real error', False

    monkeypatch.setattr(node_main, 'EventsExecutor', StillUp)
    with pytest.raises(RuntimeError, match='a real error'):  # the context stayed up: raised
        node_main.spin(SimpleNamespace(context=_Context()))
