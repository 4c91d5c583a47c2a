"""
`needle-steering replay`: a recorded bag published again on its own clock.

The main test replays the sample bag's tracked tip poses and the device's joint states (bags/,
made by `make bags` from a real run) into a fresh curvature_estimator process started with
use_sim_time, and expects the very kappa_max estimates recorded in the bag. It replays them
under a namespace (`--namespace rig1`, into an estimator started under /rig1 with its clock
on /rig1/clock), as a second rig on the same domain would.
"""

import os
from pathlib import Path
import signal
import subprocess
import sys

import pytest

from geometry_msgs.msg import Vector3Stamped  # noqa: E402, I100
from rclpy.node import Node  # noqa: E402
from rclpy.serialization import serialize_message  # noqa: E402

from needle_steering.bagio import BagWriter, read_bag  # noqa: E402
from needle_steering.cli import BadInput, main  # noqa: E402
from needle_steering.replay import replay_items  # noqa: E402
from needle_steering.ros import conversions as conv  # noqa: E402
from needle_steering.ros.qos import KAPPA_TOPIC, TOPIC_QOS  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
BAG = ROOT / 'bags' / 'short-3d-2'
SCENE = ROOT / 'config' / 'scenes' / 'short-3d-2.yaml'
PARAMS = ROOT / 'config' / 'needle_steering.yaml'
REPLAYED = ['/needle/tip_pose', '/needle/joint_states']
NAMESPACE = '/rig1'
STARTUP_S = 60.0  # wall, a node process on a loaded 2-core machine

pytestmark = [pytest.mark.ros, pytest.mark.timeout(240)]


def _ns(stamp) -> int:
    return stamp.sec * 10**9 + stamp.nanosec


def test_replay_items_follow_the_recorded_clock():
    contents = read_bag(BAG)
    items, types = replay_items(contents, REPLAYED)
    assert types == {'/needle/tip_pose': 'geometry_msgs/msg/PoseStamped',
                     '/needle/joint_states': 'sensor_msgs/msg/JointState',
                     '/clock': 'rosgraph_msgs/msg/Clock'}
    times = [item.t_ns for item in items]
    assert times == sorted(times)
    counts = {topic: sum(item.topic == topic for item in items) for topic in types}
    assert counts == {topic: len(contents.topic(topic)) for topic in types}  # the bag's /clock
    with pytest.raises(BadInput, match='no topic /nope'):
        replay_items(contents, ['/nope'])
    items, types = replay_items(contents, REPLAYED, clock=False)
    assert '/clock' not in types and all(item.topic != '/clock' for item in items)


def test_clock_from_log_times_without_a_recorded_clock(tmp_path):
    with BagWriter(tmp_path / 'bag', {'/needle/events': 'std_msgs/msg/String'}) as writer:
        for t_ns in (10**9, 10**9, 25 * 10**8):  # two messages at 1 s, one at 2.5 s
            event = conv.event_to_msg({'event': 'x', 'stamp': t_ns / 1e9})
            writer.write('/needle/events', t_ns, serialize_message(event))
    items, types = replay_items(read_bag(tmp_path / 'bag'))
    assert [(item.topic, item.t_ns) for item in items] == [
        ('/clock', 10**9), ('/needle/events', 10**9), ('/needle/events', 10**9),
        ('/clock', 25 * 10**8), ('/needle/events', 25 * 10**8)]
    assert types['/clock'] == 'rosgraph_msgs/msg/Clock'


def test_bad_input_exit_2(tmp_path, capsys):
    assert main(['replay', str(tmp_path / 'none')]) == 2
    assert main(['replay', str(BAG), '--topics', '/nope']) == 2
    err = capsys.readouterr().err
    assert err.count('\n') == 2 and 'Traceback' not in err


def test_replay_into_a_fresh_estimator_reproduces_its_estimates(ros_context, spin, wait_for):
    recorded = read_bag(BAG).topic(KAPPA_TOPIC)
    assert len(recorded) >= 10
    probe = Node('replay_probe', context=ros_context)
    received = []
    sub = probe.create_subscription(Vector3Stamped, NAMESPACE + KAPPA_TOPIC, received.append,
                                    TOPIC_QOS[KAPPA_TOPIC])
    spin(probe)
    env = dict(os.environ)  # conftest: this test run's domain, loopback discovery
    env.setdefault('AMENT_PREFIX_PATH', sys.prefix)
    estimator = subprocess.Popen(
        [sys.executable, '-m', 'needle_steering.ros.curvature_estimator_node', '--ros-args',
         '--params-file', str(PARAMS), '-p', 'use_sim_time:=true', '-p', f'scene_file:={SCENE}',
         '-p', 'delta:=1.0', '-r', f'__ns:={NAMESPACE}', '-r', f'/clock:={NAMESPACE}/clock'],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
        text=True)
    try:
        assert wait_for(lambda: sub.get_publisher_count() == 1, timeout_s=STARTUP_S)
        replay = subprocess.run(
            [sys.executable, '-m', 'needle_steering.cli', 'replay', str(BAG), '--topics',
             *REPLAYED, '--speed', '4', '--wait-for', 'curvature_estimator',
             '--domain-id', os.environ['ROS_DOMAIN_ID'], '--namespace', NAMESPACE],
            capture_output=True, text=True, timeout=180, cwd=ROOT)
        assert replay.returncode == 0, replay.stderr
        assert wait_for(lambda: len(received) >= len(recorded), timeout_s=30.0)
    finally:
        estimator.send_signal(signal.SIGINT)
        estimator.wait(timeout=30)
    got = [(_ns(m.header.stamp), m.vector.x, m.vector.y, m.vector.z)
           for m in received[:len(recorded)]]
    want = [(_ns(m.message.header.stamp), m.message.vector.x, m.message.vector.y,
             m.message.vector.z) for m in recorded]
    assert [g[0] for g in got] == [w[0] for w in want]  # the same boundaries
    flat = [value for g in got for value in g[1:]]
    assert flat == pytest.approx([value for w in want for value in w[1:]], rel=1e-9, abs=1e-12)
    assert len({round(w[1], 6) for w in want}) > 3  # the estimates really moved
