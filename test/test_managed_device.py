"""
The ROS 2 interface of issue 10, node by node in process.

The insertion device's lifecycle, read-only and changeable parameters through a parameter
client, and the curvature estimator fitting what the device executed (its joint states), not
what it was asked.
"""

import math

import numpy as np
import pytest

from geometry_msgs.msg import PoseStamped  # noqa: I100
from lifecycle_msgs.msg import State, Transition
from lifecycle_msgs.srv import ChangeState, GetState
from rcl_interfaces.srv import SetParameters
from rclpy.node import Node
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from trajectory_msgs.msg import JointTrajectory

from needle_steering.core.curvature_estimator import CurvatureEstimator
from needle_steering.core.datatypes import IntervalCommand
from needle_steering.core.needle_sim import NeedleInTissue
from needle_steering.core.scene_yaml import load_scene
from needle_steering.ros import conversions as conv
from needle_steering.ros.curvature_estimator_node import CurvatureEstimatorNode
from needle_steering.ros.insertion_device_node import InsertionDeviceNode
from needle_steering.ros.qos import CLOCK_QOS, COMMAND_TOPIC, recording_qos, TOPIC_QOS

pytestmark = [pytest.mark.ros, pytest.mark.timeout(120)]

SCENE_FILE = 'config/scenes/short-3d-2.yaml'
DISCOVERY_S = 20.0
NS = 10**9
TICK_NS = 40_000_000  # the scene's tracking period: the device's truth grid


class Probe:
    """Drives /clock, sends commands, records the device's truth and relays it as tracked."""

    def __init__(self, context, relay: bool = False):
        """Create the node; with `relay`, /sim/tip_pose is republished as /needle/tip_pose."""
        self.node = Node('managed_probe', context=context)
        self.clock = self.node.create_publisher(Clock, '/clock', CLOCK_QOS)
        self.commands = self.node.create_publisher(JointTrajectory, COMMAND_TOPIC,
                                                   TOPIC_QOS[COMMAND_TOPIC])
        self.truth = []
        tracked = (self.node.create_publisher(PoseStamped, '/needle/tip_pose',
                                              TOPIC_QOS['/needle/tip_pose']) if relay else None)

        def on_truth(msg):
            self.truth.append(msg)
            if tracked is not None:
                tracked.publish(msg)

        self.node.create_subscription(PoseStamped, '/sim/tip_pose', on_truth,
                                      recording_qos(TOPIC_QOS['/sim/tip_pose']))
        self.t_ns = 0

    def call(self, wait_for, client, request):
        """Call a service; return its response."""
        assert wait_for(client.service_is_ready, timeout_s=DISCOVERY_S)
        future = client.call_async(request)
        assert wait_for(future.done, timeout_s=DISCOVERY_S)
        return future.result()

    def run_to(self, wait_for, nodes, t_end_ns, device=None):
        """Step the clock a tick at a time; wait for every node's clock (and the truth)."""
        while self.t_ns < t_end_ns:
            self.t_ns += TICK_NS
            msg = Clock(clock=conv.nanoseconds_to_stamp(self.t_ns))
            t = self.t_ns

            def there():
                if not all(n.get_clock().now().nanoseconds == t for n in nodes):
                    return False
                return device is None or (self.truth and conv.stamp_to_nanoseconds(
                    self.truth[-1].header.stamp) >= t)

            assert wait_for(lambda: self.clock.publish(msg) or there(), timeout_s=DISCOVERY_S,
                            period_s=0.002), t


def _device(ros_context, **params):
    values = {'use_sim_time': True, 'scene_file': SCENE_FILE, 'seed': 2, **params}
    return InsertionDeviceNode(context=ros_context, parameter_overrides=[
        Parameter(k, value=v) for k, v in values.items()])


def _insert(k, length=0.004, alpha=0.3, phi=0.2):
    return conv.interval_command_to_msg(IntervalCommand(float(k), 1.0, 'insert', length, phi,
                                                        alpha, k))


def _depth(msg) -> float:
    return msg.pose.position.z  # short-3d-2 enters along z from z = 0


def test_lifecycle_only_an_active_device_moves_the_needle(ros_context, spin, wait_for):
    device = _device(ros_context)
    probe = Probe(ros_context)
    spin(device, probe.node)
    change = probe.node.create_client(ChangeState, '/insertion_device/change_state')
    get = probe.node.create_client(GetState, '/insertion_device/get_state')

    def state():
        return probe.call(wait_for, get, GetState.Request()).current_state.id

    def transition(transition_id):
        request = ChangeState.Request(transition=Transition(id=transition_id))
        assert probe.call(wait_for, change, request).success, transition_id

    # Unconfigured: no scene, no truth, nothing to command.
    assert state() == State.PRIMARY_STATE_UNCONFIGURED
    assert probe.node.count_publishers('/sim/tip_pose') == 0
    transition(Transition.TRANSITION_CONFIGURE)
    assert state() == State.PRIMARY_STATE_INACTIVE
    assert wait_for(lambda: probe.commands.get_subscription_count() == 1
                    and probe.node.count_publishers('/sim/tip_pose') == 1, timeout_s=DISCOVERY_S)

    # Inactive: the truth goes out, a command is refused and the needle held.
    probe.commands.publish(_insert(1))
    assert wait_for(lambda: device.counts['commands_inactive'] == 1)
    probe.run_to(wait_for, [device], 2 * NS, device)
    assert _depth(probe.truth[-1]) == 0.0 and device.counts['commands_executed'] == 0

    # Active: it executes.
    transition(Transition.TRANSITION_ACTIVATE)
    assert state() == State.PRIMARY_STATE_ACTIVE
    probe.commands.publish(_insert(3))
    assert wait_for(lambda: device.counts['commands_received'] == 2)
    probe.run_to(wait_for, [device], 4 * NS, device)
    moved = _depth(probe.truth[-1])
    assert moved > 0.003 and device.counts['commands_executed'] == 1

    # Deactivated: holds where it is, whatever it is sent.
    transition(Transition.TRANSITION_DEACTIVATE)
    assert state() == State.PRIMARY_STATE_INACTIVE
    probe.commands.publish(_insert(5))
    assert wait_for(lambda: device.counts['commands_inactive'] == 2)
    probe.run_to(wait_for, [device], 6 * NS, device)
    assert _depth(probe.truth[-1]) == moved and device.counts['commands_executed'] == 1

    # Cleaned up: released, its endpoints gone.
    transition(Transition.TRANSITION_CLEANUP)
    assert state() == State.PRIMARY_STATE_UNCONFIGURED
    assert wait_for(lambda: probe.node.count_publishers('/sim/tip_pose') == 0
                    and probe.commands.get_subscription_count() == 0, timeout_s=DISCOVERY_S)


def test_read_only_parameters_are_refused_and_the_others_take_effect(
        ros_context, spin, wait_for):
    device = _device(ros_context)
    probe = Probe(ros_context)
    spin(device, probe.node)
    device.trigger_configure()
    device.trigger_activate()
    client = probe.node.create_client(SetParameters, '/insertion_device/set_parameters')

    def set_parameter(name, value):
        parameter = Parameter(name, value=value).to_parameter_msg()
        request = SetParameters.Request(parameters=[parameter])
        return probe.call(wait_for, client, request).results[0]

    # Read once into the simulated device: refused, the value stays.
    for name, value in (('max_speed', 0.001), ('seed', 9), ('publish_period', 0.02),
                        ('scene_file', 'config/scenes/prostate-10.yaml')):
        result = set_parameter(name, value)
        assert not result.successful and 'read-only' in result.reason, name
    assert device.get_parameter('max_speed').value == 0.02
    assert wait_for(lambda: probe.commands.get_subscription_count() == 1, timeout_s=DISCOVERY_S)

    # The watchdog's patience takes effect at once: stale after one interval, not two.
    probe.commands.publish(_insert(1))
    assert wait_for(lambda: device.counts['commands_received'] == 1)
    probe.run_to(wait_for, [device], 2 * NS, device)  # executed at 1 s, nothing for 2 s
    assert device.watchdog == 'ok'
    assert set_parameter('watchdog_intervals', 1).successful
    assert device.get_parameter('watchdog_intervals').value == 1
    assert device.watchdog == 'stale'
    assert not set_parameter('watchdog_intervals', 0).successful  # out of its range


def test_estimator_fits_what_the_device_executed(ros_context, spin, wait_for):
    """A shortened and a refused insertion: the estimate is the executed motion's fit."""
    scene = load_scene(SCENE_FILE)
    device = _device(ros_context, max_speed=0.004)
    estimator = CurvatureEstimatorNode(context=ros_context, parameter_overrides=[
        Parameter('use_sim_time', value=True), Parameter('scene_file', value=SCENE_FILE)])
    probe = Probe(ros_context, relay=True)
    kappas = []
    probe.node.create_subscription(conv.message_type('geometry_msgs/msg/Vector3Stamped'),
                                   '/needle/kappa_max', kappas.append,
                                   TOPIC_QOS['/needle/kappa_max'])
    spin(device, estimator, probe.node)
    device.trigger_configure()
    device.trigger_activate()
    assert wait_for(lambda: probe.commands.get_subscription_count() == 1
                    and probe.node.count_subscribers('/needle/joint_states') >= 1
                    and probe.node.count_publishers('/needle/kappa_max') == 1,
                    timeout_s=DISCOVERY_S)
    sent = {1: _insert(1, 0.006, 0.3, 0.2),   # over max_speed: shortened to 4 mm
            2: _insert(2, 0.003, 0.2, -0.1),
            3: _insert(3, 0.003, 0.5, 0.3),   # sent after its interval began: refused
            4: _insert(4, 0.003, 0.4, 0.1),
            5: _insert(5, 0.003, 0.1, 0.0)}
    for k in (1, 2):
        probe.commands.publish(sent[k])
    assert wait_for(lambda: device.counts['commands_received'] == 2)
    probe.run_to(wait_for, [device, estimator], 3 * NS + TICK_NS, device)
    for k in (3, 4, 5):
        probe.commands.publish(sent[k])
    assert wait_for(lambda: device.counts['commands_received'] == 5)
    probe.run_to(wait_for, [device, estimator], 7 * NS, device)
    assert wait_for(lambda: len(kappas) >= 6)
    assert device.counts['commands_limited'] == 1 and device.counts['commands_late'] == 1

    # The executed motion: a twin of the device (same seed, limits, commands as received).
    twin = NeedleInTissue(scene, np.random.default_rng([2, 0]), None, 0.004)
    executed = []
    for k in range(6):
        msg = sent.get(k) if k != 3 else None
        command = (conv.interval_command_from_msg(msg) if msg is not None
                   else IntervalCommand(float(k), 1.0, 'hold', seq=k))
        executed.append(twin.execute(command))
    assert executed[1].length == pytest.approx(0.004) and executed[3].kind == 'hold'
    positions = [(conv.stamp_to_nanoseconds(m.header.stamp), conv.pose_from_msg(m)[:3, 3])
                 for m in probe.truth]

    def fit(intervals):
        """Return the node's estimates at boundaries 1..6 for executed intervals (closed_loop)."""
        core = CurvatureEstimator(scene.kappa0, prior_std=0.25 * scene.kappa0,
                                  process_std=0.05 * scene.kappa0,
                                  position_noise=scene.tracking.position_noise or None)
        out, broken = [], False
        for k, applied in enumerate(intervals):
            if applied.kind == 'insert':
                if broken:
                    core.reset(core.estimate.kappa, math.sqrt(core.estimate.variance))
                    broken = False
                for t_ns, p in positions:
                    if k * NS < t_ns <= (k + 1) * NS:
                        core.add_position(t_ns / NS, p)
                core.close_interval(float(k + 1), applied.alpha, applied.phi)
            else:
                broken = True
            out.append(core.estimate.kappa)
        return out

    got = [m.vector.x for m in kappas[:6]]
    assert [conv.stamp_to_nanoseconds(m.header.stamp) for m in kappas[:6]] == [
        (k + 1) * NS for k in range(6)]
    assert got == pytest.approx(fit(executed), rel=1e-9)
    # Fitting what was asked (the refused insertion as an arc) gives another estimate.
    asked = list(executed)
    asked[3] = conv.interval_command_from_msg(sent[3])
    assert fit(asked)[3:] != pytest.approx(got[3:], rel=1e-6)
