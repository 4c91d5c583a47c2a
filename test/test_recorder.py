"""BagRecorderNode records what nodes publish, in sim time, readable by read_bag."""

import pytest

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402, I100
from geometry_msgs.msg import PoseStamped  # noqa: E402
from nav_msgs.msg import Path  # noqa: E402
import numpy as np  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from std_msgs.msg import String  # noqa: E402
import yaml  # noqa: E402

from needle_steering.bagio import read_bag, recover_bag  # noqa: E402
from needle_steering.core import kinematics  # noqa: E402
from needle_steering.ros import conversions as conv  # noqa: E402
from needle_steering.ros.qos import (  # noqa: E402
    CLOCK_QOS, EVENT_QOS, SENSOR_QOS, TOPIC_QOS, TOPIC_TYPES)
from needle_steering.ros.recorder import BagRecorderNode  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.timeout(60)]

DISCOVERY_S = 10.0


def publish_until(wait_for, publish, predicate):
    """Publish (best effort may drop) until the predicate holds."""
    return wait_for(lambda: publish() or predicate(), timeout_s=DISCOVERY_S, period_s=0.05)


def test_records_several_types_in_sim_time(tmp_path, ros_context, spin, wait_for, msg_fields):
    pose_topic, event_topic = '/test_recorder/tip_pose', '/test_recorder/events'
    probe = Node('recorder_probe', context=ros_context)
    clock_pub = probe.create_publisher(Clock, '/clock', CLOCK_QOS)
    pose_pub = probe.create_publisher(PoseStamped, pose_topic, SENSOR_QOS)
    event_pub = probe.create_publisher(String, event_topic, EVENT_QOS)
    early = conv.event_to_msg({'event': 'target_reached', 'target': 'T1', 'stamp': 1.0})
    event_pub.publish(early)  # before the recorder exists: it must still get it (latched)

    recorder = BagRecorderNode(
        tmp_path / 'bag',
        [(pose_topic, 'geometry_msgs/msg/PoseStamped'), (event_topic, 'std_msgs/msg/String'),
         ('/clock', 'rosgraph_msgs/msg/Clock')],
        qos={pose_topic: SENSOR_QOS, event_topic: EVENT_QOS},
        context=ros_context, parameter_overrides=[Parameter('use_sim_time', value=True)])
    spin(probe, recorder)
    assert wait_for(lambda: recorder.message_counts[event_topic] == 1, timeout_s=DISCOVERY_S)

    def now_ns():
        return recorder.get_clock().now().nanoseconds

    assert publish_until(wait_for, lambda: clock_pub.publish(conv.clock_msg(100.0)),
                         lambda: now_ns() == 100 * 10**9)
    assert wait_for(lambda: pose_pub.get_subscription_count() == 1, timeout_s=DISCOVERY_S)
    rng = np.random.default_rng(3)
    poses = []
    for i in range(5):
        msg = conv.pose_to_msg(kinematics.arc_transform(0.01 * i, 20.0, rng.uniform(0, 1)),
                               conv.seconds_to_stamp(100.0))
        poses.append(msg)
        # One at a time: each best-effort sample is confirmed before the next one goes out.
        assert publish_until(wait_for, lambda: None if recorder.message_counts[pose_topic] > i
                             else pose_pub.publish(msg),
                             lambda: recorder.message_counts[pose_topic] == i + 1)
    assert publish_until(wait_for, lambda: clock_pub.publish(conv.clock_msg(101.5)),
                         lambda: now_ns() == 101_500_000_000)
    late = conv.event_to_msg({'event': 'procedure_done', 'stamp': 101.5})
    event_pub.publish(late)
    assert wait_for(lambda: recorder.message_counts[event_topic] == 2, timeout_s=DISCOVERY_S)
    type_hash = str(probe.get_publishers_info_by_topic(pose_topic)[0].topic_type_hash)
    recorder.close()

    contents = read_bag(tmp_path / 'bag')
    assert not contents.recovered
    assert contents.types == {pose_topic: 'geometry_msgs/msg/PoseStamped',
                              event_topic: 'std_msgs/msg/String',
                              '/clock': 'rosgraph_msgs/msg/Clock'}
    recorded = contents.topic(pose_topic)
    assert [msg_fields(m.message) for m in recorded] == [msg_fields(p) for p in poses]
    assert {m.log_time_ns for m in recorded} == {100 * 10**9}  # sim time, not wall time
    events = contents.topic(event_topic)
    assert [m.message.data for m in events] == [early.data, late.data]
    assert events[1].log_time_ns == 101_500_000_000
    clock_times = {conv.stamp_to_seconds(m.message.clock) for m in contents.topic('/clock')}
    assert clock_times == {100.0, 101.5}
    assert contents.counts[pose_topic] == 5
    times = [m.log_time_ns for m in contents.messages]
    assert times == sorted(times)

    info = yaml.safe_load((tmp_path / 'bag' / 'metadata.yaml').read_text())
    topics = {t['topic_metadata']['name']: t['topic_metadata']
              for t in info['rosbag2_bagfile_information']['topics_with_message_count']}
    assert topics[pose_topic]['offered_qos_profiles'][0]['reliability'] == 'best_effort'
    assert topics[event_topic]['offered_qos_profiles'][0]['durability'] == 'transient_local'
    assert topics[pose_topic]['type_description_hash'] == type_hash


def test_contract_topics_latched_and_flushed_before_close(tmp_path, ros_context, spin,
                                                          wait_for, msg_fields):
    probe = Node('contract_probe', context=ros_context)
    plan_pub = probe.create_publisher(Path, '/needle/plan', TOPIC_QOS['/needle/plan'])
    diag_pub = probe.create_publisher(DiagnosticArray, '/diagnostics',
                                      TOPIC_QOS['/diagnostics'])
    poses = kinematics.chain(np.eye(4), [(0.02, 20.0, 0.0), (0.01, 10.0, 2.0)])
    plan = conv.poses_to_path(poses, conv.seconds_to_stamp(3.0))
    plan_pub.publish(plan)  # latched: a recorder started later still records it

    path = tmp_path / 'contract'
    recorder = BagRecorderNode(path, context=ros_context, flush_period_s=0.05)
    assert set(recorder.message_counts) == set(TOPIC_TYPES)
    spin(probe, recorder)
    assert wait_for(lambda: recorder.message_counts['/needle/plan'] == 1, timeout_s=DISCOVERY_S)
    assert wait_for(lambda: diag_pub.get_subscription_count() == 1, timeout_s=DISCOVERY_S)
    diag = DiagnosticArray(status=[DiagnosticStatus(name='replanner', message='ok')])
    diag_pub.publish(diag)
    assert wait_for(lambda: recorder.message_counts['/diagnostics'] == 1, timeout_s=DISCOVERY_S)

    # Not closed (as after a crash): the steady-clock flush timer already put them on disk.
    assert wait_for(lambda: recover_bag(path).loss.messages_recovered == 2)
    recovered = recover_bag(path)
    assert recovered.loss.summary_missing
    np.testing.assert_allclose(conv.poses_from_path(recovered.topic('/needle/plan')[0].message),
                               poses, atol=1e-12)
    assert msg_fields(recovered.topic('/diagnostics')[0].message) == msg_fields(diag)
    recorder.destroy_node()  # closes the bag; the fixture's second destroy is harmless
    contents = read_bag(path)
    assert not contents.recovered
    assert contents.types == TOPIC_TYPES
    assert contents.counts == {topic: int(topic in ('/needle/plan', '/diagnostics'))
                               for topic in TOPIC_TYPES}
