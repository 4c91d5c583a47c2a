"""
Issue 12: the closed loop with a moving entry (entry candidates, scene.md).

Each new insertion from the entry starts at the entry point the replanner chooses; the device
is told through the typed `needle/entry_aim` (a PoseStamped: point and frame), the truth moves
there only when the needle is fully retracted (else it refuses, with an event), and the report
states the entry point of every insertion. The same run in one process and as ROS 2 nodes.
"""

import json
import subprocess
import sys

import numpy as np
import pytest

from needle_steering.core.closed_loop import run_closed_loop
from needle_steering.core.datatypes import IntervalCommand
from needle_steering.core.kinematics import frame_from_direction, make_pose
from needle_steering.core.needle_sim import NeedleInTissue
from needle_steering.core.report import compute_report, cut_length, report_from_record
from needle_steering.core.scene_yaml import load_scene

# Two targets 6 cm apart behind a wall: no branch of one reaches the other (a 5 cm radius
# turns 2 cm sideways in 4 cm), so each is a trunk of its own, from the hole below it.
SCENE_TEXT = '''
name: two-holes-2d
dimension: 2
workspace: {min: [-0.05, 0.0], max: [0.05, 0.06]}
entry:
  candidates:
  - [-0.03, 0.0]
  - [0.0, 0.0]
  - [0.03, 0.0]
needle: {kappa0: 20.0, max_turn_deg: 90}
target_radius: 0.001
safety_margin: 0.0005
targets:
- {name: T1, position: [-0.03, 0.035]}
- {name: T2, position: [0.031, 0.03]}
obstacles:
- {name: O1, box: {min: [-0.01, 0.01], max: [0.01, 0.05]}}
tissue: {kappa_noise: 0.05, phi_noise_deg: 3.0}
tracking: {rate_hz: 25, position_noise: 0.0002}
'''
SEED = 1
HOLES = np.array([[0.0, -0.03, 0.0], [0.0, 0.0, 0.0], [0.0, 0.03, 0.0]])


@pytest.fixture(scope='module')
def scene_file(tmp_path_factory):
    """Return the path of the two-hole scene."""
    path = tmp_path_factory.mktemp('moving-entry') / 'two-holes-2d.yaml'
    path.write_text(SCENE_TEXT, encoding='utf8')
    return path


@pytest.fixture(scope='module')
def record(scene_file):
    """Return the in-process closed-loop run of the scene (seed 1)."""
    return run_closed_loop(load_scene(scene_file), strategy='multi', seed=SEED, delta=1.0)


def _straight(depth: float, seq: int, stamp: float) -> IntervalCommand:
    return IntervalCommand(stamp, 1.0, 'insert', depth, 0.0, 1.0, seq)


def test_the_truth_moves_its_entry_only_fully_retracted(scene_file):
    scene = load_scene(scene_file)
    assert scene.preoperative().entry_candidates.shape == (3, 3)  # the controller's view
    sim = NeedleInTissue(scene, np.random.default_rng(0))
    np.testing.assert_array_equal(sim.entry, scene.entry_position)
    up = frame_from_direction(np.array([0.0, 0.0, 1.0]))
    moved = sim.move_entry(1.0, up, HOLES[2])
    assert moved.event == 'entry_set' and moved.extra['position_m'] == list(HOLES[2])
    sim.execute(_straight(0.004, 1, 1.0))
    np.testing.assert_allclose(sim.tip_pose[:3, 3], HOLES[2] + [0.0, 0.0, 0.004], atol=1e-12)
    # In the tissue the needle cannot move: refused, with the reason and the depth.
    refused = sim.move_entry(2.0, up, HOLES[0])
    assert refused.event == 'entry_refused' and 'in the tissue' in refused.extra['reason']
    assert refused.extra['depth_m'] == pytest.approx(0.004)
    np.testing.assert_array_equal(sim.entry, HOLES[2])
    sim.execute(IntervalCommand(2.0, 1.0, 'retract', 0.004, seq=2))
    # Out of the tissue: only to an entry point of the scene.
    off = sim.move_entry(3.0, up, np.array([0.0, 0.01, 0.0]))
    assert off.event == 'entry_refused' and 'not an entry point' in off.extra['reason']
    assert sim.move_entry(3.0, up, HOLES[0]).event == 'entry_set'
    sim.execute(_straight(0.003, 3, 3.0))
    np.testing.assert_allclose(sim.tip_pose[:3, 3], HOLES[0] + [0.0, 0.0, 0.003], atol=1e-12)
    assert sim.insertion_length == pytest.approx(0.007, abs=1e-12)


def test_a_move_of_the_entry_cuts_nothing():
    down = np.linspace(0.0, 0.01, 11)[:, None] * [0.0, 0.0, 1.0]
    path = np.concatenate([down, down[::-1], HOLES[2] + down[1:]])
    jump = np.hypot(0.03, 0.001) - 0.001   # counted as a cut from the tip path alone
    assert cut_length(path)[0] == pytest.approx(0.02 + jump, abs=1e-12)
    restart = {len(down) * 2: HOLES[2]}
    assert cut_length(path, restarts=restart)[0] == pytest.approx(0.02, abs=1e-12)


def test_the_closed_loop_moves_the_entry_between_insertions(record, scene_file):
    report = report_from_record(record)
    assert [t['reached'] for t in report['targets']] == [True, True]
    assert max(t['error_m'] for t in report['targets']) <= 5e-4
    # One trunk per target, each from the hole below it; the device set both.
    sets = [e for e in record.events if e.event == 'entry_set']
    assert [e.extra['position_m'] for e in sets] == [list(HOLES[0]), list(HOLES[2])]
    aims = [e for e in record.events if e.event == 'entry_aim']
    assert [e.extra['position'] for e in aims] == [list(HOLES[0]), list(HOLES[2])]
    assert [e.stamp for e in aims] == [e.stamp for e in sets]
    assert not [e for e in record.events if e.event == 'entry_refused']
    assert [t['entry_m'] for t in report['targets']] == [list(HOLES[0]), list(HOLES[2])]
    assert [e['position_m'] for e in report['entries']] == [list(HOLES[0]), list(HOLES[2])]
    # The true path starts each cut at its hole.
    starts = [record.path_points[0]] + list(record.path_points[
        1:][np.isnan(record.path_points[:-1, 0])])
    np.testing.assert_allclose(starts, HOLES[[0, 2]], atol=1e-12)
    # A bag's report (tip path and events only) cuts as much as the truth counted.
    events = [e.to_dict() for e in record.events]
    from_path = compute_report(record.scene, 'multi', SEED, record.stamps,
                               record.true_tip[:, :3, 3], record.stamps, record.true_targets,
                               record.target_names, events, None, None, record.duration_s)
    assert from_path['insertion_length_m'] == pytest.approx(record.insertion_length, abs=1e-6)


@pytest.mark.ros
@pytest.mark.timeout(120)
def test_the_device_node_moves_its_entry_as_the_truth_does(scene_file, ros_context, spin,
                                                           wait_for):
    from geometry_msgs.msg import PoseStamped
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rosgraph_msgs.msg import Clock
    from std_msgs.msg import String
    from trajectory_msgs.msg import JointTrajectory

    from needle_steering.ros import conversions as conv
    from needle_steering.ros.insertion_device_node import InsertionDeviceNode
    from needle_steering.ros.qos import CLOCK_QOS, COMMAND_TOPIC, recording_qos, TOPIC_QOS

    ns = 10**9
    tick_ns = 40_000_000
    scene = load_scene(scene_file)
    params = {'use_sim_time': True, 'scene_file': str(scene_file), 'seed': 5}
    device = InsertionDeviceNode(context=ros_context, parameter_overrides=[
        Parameter(key, value=value) for key, value in params.items()])
    probe = Node('entry_probe', context=ros_context)
    clock_pub = probe.create_publisher(Clock, '/clock', CLOCK_QOS)
    command_pub = probe.create_publisher(JointTrajectory, COMMAND_TOPIC,
                                         TOPIC_QOS[COMMAND_TOPIC])
    aim_pub = probe.create_publisher(PoseStamped, '/needle/entry_aim',
                                     TOPIC_QOS['/needle/entry_aim'])
    received = {'/sim/tip_pose': [], '/needle/events': []}
    for topic, msg_type in (('/sim/tip_pose', PoseStamped), ('/needle/events', String)):
        probe.create_subscription(msg_type, topic, received[topic].append,
                                  recording_qos(TOPIC_QOS[topic]))
    spin(device, probe)
    device.trigger_configure()
    device.trigger_activate()
    assert wait_for(lambda: command_pub.get_subscription_count() == 1
                    and aim_pub.get_subscription_count() == 1
                    and probe.count_publishers('/sim/tip_pose') == 1, timeout_s=10.0)
    truth = received['/sim/tip_pose']
    up = frame_from_direction(np.array([0.0, 0.0, 1.0]))
    # Aims: to hole 2 at 1 s; to hole 0 at 3 s (in the tissue: refused); at 5 s (out: set).
    aims = {1: HOLES[2], 3: HOLES[0], 5: HOLES[0]}
    commands = {1: _straight(0.004, 1, 1.0), 2: _straight(0.004, 2, 2.0),
                3: IntervalCommand(3.0, 1.0, 'retract', 0.008, seq=3),
                5: _straight(0.005, 5, 5.0)}
    core = NeedleInTissue(scene, np.random.default_rng([5, 0]))
    core.execute(IntervalCommand(0.0, 1.0, 'hold', seq=0))
    expected = []
    for k in range(1, 7):
        if k in aims:
            expected.append(core.move_entry(float(k), up, aims[k]).to_dict())
        core.execute(commands.get(k, IntervalCommand(float(k), 1.0, 'hold', seq=k)))
    for k, point in aims.items():
        aim_pub.publish(conv.pose_to_msg(make_pose(up, point), conv.seconds_to_stamp(k)))
    for cmd in commands.values():
        command_pub.publish(conv.interval_command_to_msg(cmd))
    assert wait_for(lambda: device.counts['commands_received'] == len(commands))
    for t_ns in range(tick_ns, 7 * ns + tick_ns, tick_ns):
        msg = Clock(clock=conv.nanoseconds_to_stamp(t_ns))
        assert wait_for(lambda: clock_pub.publish(msg) or (
            truth and conv.stamp_to_nanoseconds(truth[-1].header.stamp) >= t_ns),
            timeout_s=10.0, period_s=0.002), t_ns
    events = [json.loads(m.data) for m in received['/needle/events']]
    entry_events = [e for e in events if e['event'].startswith('entry_')]
    assert [e['event'] for e in entry_events] == ['entry_set', 'entry_refused', 'entry_set']
    for got, want in zip(entry_events, expected):
        # The frame went through a quaternion: its direction equal to rounding.
        np.testing.assert_allclose(got.pop('direction', [0.0] * 3),
                                   want.pop('direction', [0.0] * 3), atol=1e-12)
        assert got == want
    assert device.counts['aims_applied'] == 2 and device.counts['aims_refused'] == 1
    # The truth is the core needle's, entry moves and all.
    last = truth[-1]
    assert conv.stamp_to_nanoseconds(last.header.stamp) == 7 * ns
    np.testing.assert_allclose(conv.pose_from_msg(last), core.pose_at(7.0), atol=1e-12)
    np.testing.assert_allclose(conv.pose_from_msg(last)[:3, 3], HOLES[0] + [0, 0, 0.005],
                               atol=1e-9)


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(600)
def test_ros_run_moves_the_entry_as_in_process(scene_file, record, tmp_path):
    bag = tmp_path / 'bag'
    result = subprocess.run(
        [sys.executable, '-m', 'needle_steering.cli', 'run', str(scene_file), '--seed',
         str(SEED), '--record', str(bag)], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    out = tmp_path / 'report.json'
    subprocess.run([sys.executable, '-m', 'needle_steering.cli', 'report', str(bag), '--json',
                    str(out)], check=True, capture_output=True, timeout=120)
    ros = json.loads(out.read_text())
    sim = report_from_record(record)
    assert ros['entries'] == sim['entries']
    assert ros['entry_refusals'] == sim['entry_refusals'] == 0
    for got, want in zip(ros['targets'], sim['targets']):
        assert (got['reached'], got['reach_time_s'], got['entry_m']) == (
            want['reached'], want['reach_time_s'], want['entry_m'])
        assert got['error_m'] == pytest.approx(want['error_m'], abs=1e-9)
    assert ros['insertion_length_m'] == pytest.approx(sim['insertion_length_m'], abs=1e-9)
    assert ros['duration_s'] == sim['duration_s']
