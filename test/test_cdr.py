"""
ros/cdr.py against rclpy's serializer: the same message, the same length, read both ways.

Only the padding may differ: rclpy leaves its alignment bytes as they were in memory.
"""

from geometry_msgs.msg import Pose, PoseArray, PoseStamped
import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState, TimeReference

from needle_steering.ros import cdr
from needle_steering.ros.conversions import nanoseconds_to_stamp


def same_message(data, msg):
    """Whether our bytes are rclpy's message: its payload's length, rclpy reads them as msg."""
    from needle_steering.bagio import decode_cdr, jazzy_typestore
    from needle_steering.ros.interfaces import type_name
    # rclpy's bytes may end in stray ones (its size estimate): the payload's length counts.
    _, length = decode_cdr(jazzy_typestore(), serialize_message(msg), type_name(type(msg)))
    # As rclpy reads its own bytes (float32 fields come back rounded).
    expected = deserialize_message(serialize_message(msg), type(msg))
    return len(data) == length and deserialize_message(data, type(msg)) == expected


STAMPS = (0, 40_000_000, 177 * 10**9 + 123, 2**31 * 10**9 - 1)
FRAMES = ('world', '', 'a_longer_frame_id')


def _pose(values):
    pose = Pose()
    (pose.position.x, pose.position.y, pose.position.z, pose.orientation.x,
     pose.orientation.y, pose.orientation.z, pose.orientation.w) = [float(v) for v in values]
    return pose


@pytest.mark.parametrize('stamp_ns', STAMPS)
@pytest.mark.parametrize('frame', FRAMES)
def test_pose_stamped_bytes_are_rclpys(stamp_ns, frame):
    values = np.random.default_rng(stamp_ns % 97).normal(size=7)
    msg = PoseStamped()
    msg.header.stamp, msg.header.frame_id = nanoseconds_to_stamp(stamp_ns), frame
    msg.pose = _pose(values)
    data = cdr.pose_stamped(stamp_ns, frame, values.tolist())
    assert same_message(data, msg)
    back = cdr.read_pose_stamped(serialize_message(msg))
    assert (back.header.stamp.sec, back.header.stamp.nanosec) == divmod(stamp_ns, 10**9)
    assert back.header.frame_id == frame
    assert [back.pose.position.x, back.pose.orientation.w] == [values[0], values[6]]


@pytest.mark.parametrize('count', (0, 1, 7))
@pytest.mark.parametrize('frame', FRAMES)
def test_pose_array_bytes_are_rclpys(count, frame):
    poses = np.random.default_rng(count).normal(size=(count, 7))
    msg = PoseArray()
    msg.header.stamp, msg.header.frame_id = nanoseconds_to_stamp(STAMPS[2]), frame
    msg.poses = [_pose(p) for p in poses]
    data = cdr.pose_array(STAMPS[2], frame, poses.tolist())
    assert same_message(data, msg)
    back = cdr.read_pose_array(serialize_message(msg))
    assert [[p.position.x, p.position.y, p.position.z, p.orientation.x, p.orientation.y,
             p.orientation.z, p.orientation.w] for p in back.poses] == poses.tolist()


@pytest.mark.parametrize('frame', FRAMES)
@pytest.mark.parametrize('source', ('none', 'delivered', ''))
def test_time_reference_bytes_are_rclpys(frame, source):
    msg = TimeReference()
    msg.header.stamp, msg.header.frame_id = nanoseconds_to_stamp(STAMPS[1]), frame
    msg.time_ref, msg.source = nanoseconds_to_stamp(STAMPS[2]), source
    data = cdr.time_reference(STAMPS[1], frame, STAMPS[2], source)
    assert same_message(data, msg)
    back = cdr.read_time_reference(serialize_message(msg))
    assert (back.time_ref.sec, back.time_ref.nanosec, back.source) == (177, 123, source)


@pytest.mark.parametrize('names, velocity, effort', [
    (('insertion', 'rotation'), (0.002, -3.5), ()),
    (('insertion', 'rotation'), (), ()),
    (('a',), (1.0,), (2.0,)),
    ((), (), ())])
def test_joint_state_bytes_are_rclpys(names, velocity, effort):
    position = [0.1 * (i + 1) for i in range(len(names))]
    msg = JointState()
    msg.header.stamp = nanoseconds_to_stamp(STAMPS[2])
    msg.name, msg.position = list(names), position
    msg.velocity, msg.effort = [float(v) for v in velocity], [float(v) for v in effort]
    data = cdr.joint_state(STAMPS[2], '', names, position, velocity, effort)
    assert same_message(data, msg)
    back = cdr.read_joint_state(serialize_message(msg))
    assert (back.name, back.position, back.velocity, back.effort) == (
        list(names), position, list(velocity), list(effort))


def test_readers_take_rclpys_bytes_and_refuse_garbage():
    msg = deserialize_message(cdr.pose_array(5, 'world', [[1, 2, 3, 0, 0, 0, 1]]), PoseArray)
    assert msg.poses[0].position.z == 3.0  # rclpy reads ours
    for reader in cdr.READERS.values():
        with pytest.raises(ValueError):
            reader(b'\x07\x07\x00\x00')
    with pytest.raises(Exception):
        cdr.read_pose_stamped(cdr.pose_stamped(1, 'world', [0.0] * 7)[:40])  # truncated


def test_conversions_give_the_same_messages_as_bytes():
    from needle_steering.core.kinematics import make_pose
    from needle_steering.ros import conversions as conv
    from scipy.spatial.transform import Rotation

    ns = STAMPS[2]
    stamp = nanoseconds_to_stamp(ns)
    pose = make_pose(Rotation.from_rotvec([0.2, -0.4, 1.1]).as_matrix(), [0.01, -0.02, 0.05])
    assert deserialize_message(conv.pose_to_cdr(pose, ns), PoseStamped) == conv.pose_to_msg(
        pose, stamp)
    positions = np.random.default_rng(1).normal(size=(7, 3))
    assert deserialize_message(conv.positions_to_cdr(positions, ns), PoseArray) == (
        conv.positions_to_pose_array(positions, stamp))
    for delivered in (None, STAMPS[1]):
        assert deserialize_message(conv.tracker_status_to_cdr(ns, delivered), TimeReference) == (
            conv.tracker_status_to_msg(ns, delivered))
    joints = conv.joint_state_to_msg(0.03, 1.5, stamp)
    joints.velocity = [0.002, -3.0]
    assert deserialize_message(conv.joint_state_to_cdr(0.03, 1.5, (0.002, -3.0), ns),
                               JointState) == joints
    # And what the readers return, the *_from_msg functions read as rclpy's messages.
    assert conv.pose_from_msg(cdr.read_pose_stamped(conv.pose_to_cdr(pose, ns))) == (
        pytest.approx(pose, abs=1e-15))
    assert conv.positions_from_pose_array(cdr.read_pose_array(conv.positions_to_cdr(
        positions, ns))).tolist() == positions.tolist()
    assert conv.tracker_status_from_msg(cdr.read_time_reference(
        conv.tracker_status_to_cdr(ns, STAMPS[1]))) == (ns, STAMPS[1])
    assert conv.joint_reading(cdr.read_joint_state(conv.joint_state_to_cdr(
        0.03, 1.5, (0.002, -3.0), ns))) == conv.joint_reading(joints)


def test_obstacle_markers_as_bytes_are_rclpys_and_read_back():
    from visualization_msgs.msg import MarkerArray

    from needle_steering.core.scene import Obstacle
    from needle_steering.ros import conversions as conv

    obstacles = [
        Obstacle('vessel', 'sphere', center=np.array([0.01, -0.02, 0.05]), radius=0.004),
        Obstacle('bone', 'box', box_min=np.array([-0.01, 0.0, 0.03]),
                 box_max=np.array([0.02, 0.01, 0.04])),
        Obstacle('planar', 'box', box_min=np.array([-np.inf, 0.0, 0.03]),
                 box_max=np.array([np.inf, 0.01, 0.04])),
        Obstacle('gland', 'polygon', vertices=np.array([[0.0, 0.0], [0.01, 0.0],
                                                        [0.0, 0.02]]))]
    ns = STAMPS[2]
    msg = conv.obstacles_to_markers(obstacles, nanoseconds_to_stamp(ns))
    data = conv.obstacles_to_cdr(obstacles, ns)
    assert same_message(data, msg)
    assert same_message(conv.obstacles_to_cdr([], ns), MarkerArray())
    # The same obstacles moved (a tracker's samples) fill one template: rclpy's bytes again.
    rng = np.random.default_rng(3)
    for k in range(4):
        moved = [Obstacle(o.name, o.kind, radius=o.radius,
                          center=None if o.center is None else o.center + rng.normal(0, 1e-3, 3),
                          box_min=None if o.box_min is None else o.box_min + k * 1e-3,
                          box_max=None if o.box_max is None else o.box_max + k * 2e-3,
                          vertices=None if o.vertices is None else o.vertices + k * 1e-3)
                 for o in obstacles]
        stamp = ns + k * 40_000_000 + 7
        assert same_message(conv.obstacles_to_cdr(moved, stamp),
                            conv.obstacles_to_markers(moved, nanoseconds_to_stamp(stamp)))
    for raw in (data, serialize_message(msg)):
        back = conv.markers_to_obstacles(cdr.read_marker_array(raw))
        expected = conv.markers_to_obstacles(msg)
        assert [o.name for o in back] == [o.name for o in expected]
        assert [o.kind for o in back] == ['sphere', 'box', 'box', 'polygon']
        for got, want in zip(back, expected):
            for field in ('center', 'radius', 'box_min', 'box_max', 'vertices'):
                if getattr(want, field) is not None:
                    assert np.array_equal(getattr(got, field), getattr(want, field))


def test_plan_path_and_tree_as_bytes_are_rclpys():
    from needle_steering.ros import conversions as conv

    ns = STAMPS[2]
    positions = np.random.default_rng(2).normal(size=(40, 3))
    assert same_message(conv.positions_to_path_cdr(positions, ns),
                        conv.positions_to_path(positions, nanoseconds_to_stamp(ns)))
    segments = [np.random.default_rng(k).normal(size=(k + 2, 3)) for k in range(3)]
    for tree in (segments, []):
        assert same_message(conv.plan_tree_to_cdr(tree, ns),
                            conv.plan_tree_to_markers(tree, nanoseconds_to_stamp(ns)))
    back = conv.markers_to_plan_tree(cdr.read_marker_array(conv.plan_tree_to_cdr(segments, ns)))
    assert [b.tolist() for b in back] == [s.tolist() for s in segments]
    with pytest.raises(ValueError, match='at least 2 points'):
        conv.plan_tree_to_cdr([np.zeros((1, 3))], ns)


def test_light_decoding_of_the_sample_bag_gives_the_same_run():
    from pathlib import Path

    from needle_steering.bag_run import extract_run, open_bag, REPORT_TOPICS, report_from_bag
    from needle_steering.core.scene_yaml import load_scene

    bag = Path(__file__).resolve().parents[1] / 'bags' / 'short-3d-2'
    scene = load_scene(bag.parents[1] / 'config' / 'scenes' / 'short-3d-2.yaml')
    light = open_bag(bag, REPORT_TOPICS, light=True)
    assert type(light.topic('/sim/tip_pose')[0].message).__name__ == 'SimpleNamespace'
    assert report_from_bag(extract_run(light, scene)) == report_from_bag(
        extract_run(open_bag(bag, REPORT_TOPICS), scene))
