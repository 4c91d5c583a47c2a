"""Round trips of ros/conversions.py: messages <-> core types, exact where promised."""

import json
import math

import pytest

from builtin_interfaces.msg import Time  # noqa: E402, I100
from geometry_msgs.msg import PoseStamped  # noqa: E402
from hypothesis import given, settings, strategies as st  # noqa: E402
import numpy as np  # noqa: E402
from rclpy.serialization import serialize_message  # noqa: E402
from rclpy.time import Time as RclpyTime  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402
from visualization_msgs.msg import Marker  # noqa: E402

from needle_steering.bagio import decode_cdr, jazzy_typestore  # noqa: E402
from needle_steering.core import kinematics  # noqa: E402
from needle_steering.core.scene import Obstacle  # noqa: E402
from needle_steering.ros import conversions as conv  # noqa: E402

STORE = jazzy_typestore()


def random_poses(rng, n):
    rotations = Rotation.random(n, random_state=rng).as_matrix()
    return kinematics.make_pose(rotations, rng.uniform(-0.1, 0.1, size=(n, 3)))


def as_bag_object(msg):
    """Decode msg the way read_bag does (rosbags objects, not rclpy messages)."""
    return decode_cdr(STORE, serialize_message(msg), conv.type_name(type(msg)))[0]


# --- time ---------------------------------------------------------------------------------------

@pytest.mark.parametrize('seconds, sec, nanosec', [
    (41.0, 41, 0), (0.1, 0, 100_000_000), (12.345678901, 12, 345_678_901),
    (-0.5, -1, 500_000_000), (0.0, 0, 0)])
def test_seconds_to_stamp_known_values(seconds, sec, nanosec):
    stamp = conv.seconds_to_stamp(seconds)
    assert (stamp.sec, stamp.nanosec) == (sec, nanosec)
    assert conv.stamp_to_seconds(stamp) == seconds


@settings(derandomize=True, max_examples=300)
@given(st.integers(min_value=0, max_value=10**15))
def test_nanoseconds_survive_seconds_exactly(nanoseconds):
    stamp = conv.nanoseconds_to_stamp(nanoseconds)
    assert conv.stamp_to_nanoseconds(stamp) == nanoseconds
    # Through float seconds and back: no drift for any time under 11 days.
    assert conv.seconds_to_nanoseconds(conv.stamp_to_seconds(stamp)) == nanoseconds


def test_stamps_accept_rclpy_time_and_bag_time():
    rclpy_time = RclpyTime(seconds=7, nanoseconds=25)
    assert conv.stamp_to_nanoseconds(rclpy_time) == 7 * 10**9 + 25
    msg = conv.pose_to_msg(np.eye(4), rclpy_time)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (7, 25)
    assert conv.stamp_to_nanoseconds(as_bag_object(msg).header.stamp) == 7 * 10**9 + 25


def test_clock_msg():
    msg = conv.clock_msg(96.04)
    assert (msg.clock.sec, msg.clock.nanosec) == (96, 40_000_000)


# --- poses --------------------------------------------------------------------------------------

def test_pose_round_trip():
    rng = np.random.default_rng(1)
    for pose in random_poses(rng, 50):
        msg = conv.pose_to_msg(pose, Time(sec=3, nanosec=4))
        assert msg.header.frame_id == 'world'
        assert msg.pose.orientation.w >= 0.0
        np.testing.assert_allclose(conv.pose_from_msg(msg), pose, atol=1e-12)
        np.testing.assert_allclose(conv.pose_from_msg(msg.pose), pose, atol=1e-12)


def test_pose_from_msg_normalizes_and_rejects_zero_quaternion():
    msg = PoseStamped()
    msg.pose.orientation.x, msg.pose.orientation.w = 0.0, 3.0  # not unit length
    np.testing.assert_allclose(conv.pose_from_msg(msg), np.eye(4), atol=1e-15)
    angle = 0.3
    msg.pose.orientation.z, msg.pose.orientation.w = 2 * math.sin(angle / 2), 2 * math.cos(
        angle / 2)
    np.testing.assert_allclose(conv.pose_from_msg(msg)[:3, :3], kinematics.rot_z(angle),
                               atol=1e-15)
    msg.pose.orientation.z = msg.pose.orientation.w = 0.0
    with pytest.raises(ValueError, match='quaternion'):
        conv.pose_from_msg(msg)


def test_quaternions_are_vectorized_and_tolerate_noise():
    rng = np.random.default_rng(2)
    rotations = Rotation.random(20, random_state=rng).as_matrix().reshape(4, 5, 3, 3)
    quats = conv.quaternions_from_rotations(rotations + 1e-9 * rng.standard_normal((4, 5, 3, 3)))
    assert quats.shape == (4, 5, 4)
    np.testing.assert_allclose(np.linalg.norm(quats, axis=-1), 1.0, atol=1e-15)
    np.testing.assert_allclose(conv.rotations_from_quaternions(quats), rotations, atol=1e-8)


def test_orthonormal_rotations_skip_the_orthogonalization_and_agree():
    """The shortcut for valid matrices gives scipy's full conversion's quaternions."""
    rotations = Rotation.random(200, random_state=4).as_matrix()
    full = Rotation.from_matrix(rotations).as_quat(canonical=True)
    np.testing.assert_allclose(conv.quaternions_from_rotations(rotations), full, atol=1e-15)
    # A reflection is no rotation: scipy's checked conversion refuses it, not a garbage
    # quaternion from the shortcut.
    with pytest.raises(ValueError, match='determinant'):
        conv.quaternions_from_rotations(np.diag([1.0, 1.0, -1.0]))
    # Nearly orthonormal (a product of many rotations): orthogonalized, as before.
    drifted = rotations[:3] + 1e-9
    np.testing.assert_allclose(conv.quaternions_from_rotations(drifted),
                               Rotation.from_matrix(drifted).as_quat(canonical=True), atol=1e-15)


def test_one_pose_converts_to_scipys_bits():
    """The single-pose paths (floats, the 25 Hz messages) give scipy's batch results exactly."""
    rng = np.random.default_rng(11)
    rotations = Rotation.random(2000, random_state=11).as_matrix()
    rotations[:4] = [np.eye(3), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]),
                     np.diag([-1.0, -1.0, 1.0])]  # the half turns: w = 0, a sign to fix
    batch = Rotation.from_matrix(rotations, assume_valid=True).as_quat(canonical=True)
    single = np.array([conv.quaternions_from_rotations(r) for r in rotations])
    assert np.array_equal(single, batch)
    quats = rng.normal(size=(2000, 4)) * rng.uniform(0.1, 10.0, (2000, 1))
    batch = conv.rotations_from_quaternions(quats)
    assert np.array_equal(np.array([conv.rotations_from_quaternions(q) for q in quats]), batch)
    msgs = [conv.pose_to_msg(kinematics.make_pose(r, [0.1, -0.2, 0.3]), Time())
            for r in rotations[:50]]
    assert np.array_equal(np.array([conv.pose_from_msg(m) for m in msgs]),
                          conv._poses_from_msgs([m.pose for m in msgs]))
    for bad in ([0.0, 0.0, 0.0, 0.0], [math.nan, 0.0, 0.0, 1.0], [math.inf, 0.0, 0.0, 1.0]):
        with pytest.raises(ValueError, match='quaternion'):
            conv.rotations_from_quaternions(bad)


def test_pose_from_bag_object():
    pose = random_poses(np.random.default_rng(3), 1)[0]
    bag_msg = as_bag_object(conv.pose_to_msg(pose, Time(sec=1)))
    np.testing.assert_allclose(conv.pose_from_msg(bag_msg), pose, atol=1e-12)


def test_pose_array_round_trip():
    positions = np.random.default_rng(4).uniform(-0.05, 0.1, size=(7, 3))
    msg = conv.positions_to_pose_array(positions, Time(sec=2))
    assert len(msg.poses) == 7 and msg.header.frame_id == 'world'
    assert all(p.orientation.w == 1.0 for p in msg.poses)
    np.testing.assert_array_equal(conv.positions_from_pose_array(msg), positions)
    np.testing.assert_array_equal(conv.positions_from_pose_array(as_bag_object(msg)), positions)
    empty = conv.positions_to_pose_array(np.zeros((0, 3)), Time())
    assert conv.positions_from_pose_array(empty).shape == (0, 3)


def test_path_round_trip():
    start = np.eye(4)
    arcs = [(0.02, 20.0, 0.0), (0.01, 0.0, 1.0), (0.03, 10.0, math.pi)]
    poses = kinematics.chain(start, arcs)
    msg = conv.poses_to_path(poses, Time(sec=5, nanosec=6), frame_id='world')
    assert len(msg.poses) == 3
    assert all((p.header.stamp.sec, p.header.stamp.nanosec) == (5, 6) for p in msg.poses)
    assert all(p.header.frame_id == 'world' for p in msg.poses)
    np.testing.assert_allclose(conv.poses_from_path(msg), poses, atol=1e-12)
    np.testing.assert_allclose(conv.poses_from_path(as_bag_object(msg)), poses, atol=1e-12)


# --- events -------------------------------------------------------------------------------------

def test_event_round_trip_compact_json():
    event = {'event': 'target_reached', 'target': 'T3', 'stamp': np.float64(41.0)}
    msg = conv.event_to_msg(event)
    assert msg.data == '{"event":"target_reached","target":"T3","stamp":41.0}'
    assert conv.event_from_msg(msg) == {'event': 'target_reached', 'target': 'T3',
                                        'stamp': 41.0}
    assert conv.event_from_msg(as_bag_object(conv.event_to_msg(
        {'event': 'procedure_done', 'stamp': 96.0}))) == {'event': 'procedure_done',
                                                          'stamp': 96.0}


def test_event_errors():
    with pytest.raises(ValueError, match='event'):
        conv.event_to_msg({'stamp': 1.0})
    with pytest.raises(ValueError, match='stamp'):
        conv.event_to_msg({'event': 'x'})
    with pytest.raises(ValueError):
        conv.event_to_msg({'event': 'x', 'stamp': float('nan')})
    with pytest.raises(ValueError, match='not an event'):
        conv.event_from_msg(conv.String(data=json.dumps([1, 2])))


# --- obstacles and plan markers ----------------------------------------------------------------

def assert_same_obstacles(got, expected):
    assert [o.name for o in got] == [o.name for o in expected]
    assert [o.kind for o in got] == [o.kind for o in expected]
    for a, b in zip(got, expected):
        for name in ('box_min', 'box_max', 'center', 'vertices'):
            va, vb = getattr(a, name), getattr(b, name)
            assert (va is None) == (vb is None), name
            if va is not None:
                np.testing.assert_allclose(va, vb, atol=1e-15, err_msg=f'{a.name}.{name}')
        if b.radius is not None:
            assert a.radius == pytest.approx(b.radius, abs=1e-15)
        assert a.motion is None


def test_obstacles_round_trip_3d():
    obstacles = [
        Obstacle('O1', 'box', box_min=[-0.01, 0.015, 0.045], box_max=[0.02, 0.03, 0.065]),
        Obstacle('O2', 'sphere', center=[0.0, 0.0, 0.05], radius=0.004),
    ]
    msg = conv.obstacles_to_markers(obstacles, Time(sec=1))
    cube, sphere = msg.markers
    assert (cube.type, sphere.type) == (Marker.CUBE, Marker.SPHERE)
    assert [m.ns for m in msg.markers] == ['obstacles'] * 2
    assert [m.id for m in msg.markers] == [0, 1]
    assert [m.text for m in msg.markers] == ['O1', 'O2']
    assert (sphere.scale.x, sphere.scale.y, sphere.scale.z) == (0.008, 0.008, 0.008)
    assert cube.scale.x == pytest.approx(0.03) and cube.pose.position.z == pytest.approx(0.055)
    assert all(m.header.frame_id == 'world' for m in msg.markers)
    assert_same_obstacles(conv.markers_to_obstacles(msg), obstacles)
    assert_same_obstacles(conv.markers_to_obstacles(as_bag_object(msg)), obstacles)


def test_obstacles_round_trip_2d():
    obstacles = [
        Obstacle('O1', 'box', box_min=[-np.inf, 0.015, 0.045], box_max=[np.inf, 0.03, 0.065]),
        Obstacle('O2', 'sphere', center=[0.0, -0.01, 0.05], radius=0.004),
        Obstacle('O3', 'polygon', vertices=[[0.0, 0.05], [0.01, 0.06], [-0.01, 0.06]]),
    ]
    msg = conv.obstacles_to_markers(obstacles, Time(sec=1))
    cube, _, strip = msg.markers
    assert cube.scale.x == conv.PLANAR_THICKNESS and cube.pose.position.x == 0.0
    assert strip.type == Marker.LINE_STRIP and len(strip.points) == 4
    assert (strip.points[0].y, strip.points[0].z) == (strip.points[-1].y, strip.points[-1].z)
    assert all(p.x == 0.0 for p in strip.points)
    assert_same_obstacles(conv.markers_to_obstacles(msg, planar=True), obstacles)
    # Read as 3D, the 2D box keeps its drawn thickness instead of infinite x bounds.
    box_3d = conv.markers_to_obstacles(msg)[0]
    np.testing.assert_allclose(box_3d.box_min[0], -0.5 * conv.PLANAR_THICKNESS)


def test_markers_to_obstacles_ignores_other_markers():
    msg = conv.obstacles_to_markers(
        [Obstacle('O2', 'sphere', center=[0.0, 0.0, 0.05], radius=0.004)], Time())
    msg.markers.extend(conv.plan_tree_to_markers([np.zeros((2, 3))], Time()).markers)
    assert [o.name for o in conv.markers_to_obstacles(msg)] == ['O2']


def test_plan_tree_round_trip():
    rng = np.random.default_rng(5)
    start = np.eye(4)
    segments = [kinematics.arc_points(start, 0.03, 20.0, 0.0, 12),
                kinematics.arc_points(start, 0.02, 0.0, 0.0, 2),
                rng.uniform(-0.05, 0.05, size=(5, 3))]
    msg = conv.plan_tree_to_markers(segments, Time(sec=9))
    assert msg.markers[0].action == Marker.DELETEALL
    lines = msg.markers[1:]
    assert [m.type for m in lines] == [Marker.LINE_LIST] * 3
    assert [m.id for m in lines] == [0, 1, 2] and {m.ns for m in lines} == {'plan'}
    assert [len(m.points) for m in lines] == [22, 2, 8]
    for got, expected in zip(conv.markers_to_plan_tree(msg), segments):
        np.testing.assert_array_equal(got, expected)
    assert len(conv.markers_to_plan_tree(as_bag_object(msg))) == 3
    with pytest.raises(ValueError, match='2 points'):
        conv.plan_tree_to_markers([np.zeros((1, 3))], Time())


# --- interval commands --------------------------------------------------------------------------

PROFILES = {
    'duty cycle, impulse rotation': {'length': 0.01, 'alpha': 0.3, 'phi': 1.0, 'duration': 2.0},
    'duty cycle, timed rotation': {'length': 0.012, 'alpha': 0.55, 'phi': -2.5,
                                   'duration': 1.7, 'periods': 3, 'spin_turns': 2,
                                   'rotate_time': 0.2},
    'straight': {'length': 0.02, 'alpha': 0.0, 'phi': 0.0, 'duration': 1.0},
    'full spin': {'length': 0.02, 'alpha': 1.0, 'phi': math.pi, 'duration': 1.3},
    'no insertion': {'length': 0.0, 'alpha': 0.5, 'phi': 0.4, 'duration': 0.8},
}


@pytest.mark.parametrize('name', sorted(PROFILES))
def test_command_round_trip(name):
    phases = kinematics.interval_profile(**PROFILES[name])
    msg = conv.command_to_msg(phases, Time(sec=30), start_depth=0.04, start_rotation=0.5)
    assert list(msg.joint_names) == ['insertion', 'rotation']
    assert len(msg.points) == len(phases) + 1
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (30, 0)
    back = conv.command_from_msg(msg)
    assert len(back) == len(phases)
    for got, expected in zip(back, phases):
        assert (got.v, got.omega, got.spinning) == (expected.v, expected.omega,
                                                    expected.spinning)
        assert got.duration == pytest.approx(expected.duration, abs=1e-9)
        assert (got.duration == 0.0) == (expected.duration == 0.0)
    # Positions accumulate: the last point is the interval's end depth.
    assert msg.points[-1].positions[0] == pytest.approx(0.04 + PROFILES[name]['length'])
    assert list(msg.points[-1].velocities) == [0.0, 0.0]
    end_ns = conv.stamp_to_nanoseconds(msg.points[-1].time_from_start)
    assert end_ns == conv.seconds_to_nanoseconds(PROFILES[name]['duration'])
    start = kinematics.make_pose(np.eye(3), np.zeros(3))
    np.testing.assert_allclose(kinematics.execute_profile(start, back, 20.0),
                               kinematics.execute_profile(start, phases, 20.0), atol=1e-9)
    assert len(conv.command_from_msg(as_bag_object(msg))) == len(phases)


def test_command_impulse_is_two_points_at_one_time():
    phases = kinematics.interval_profile(0.01, 0.3, 1.0, 2.0)
    assert phases[0].duration == 0.0
    msg = conv.command_to_msg(phases, Time())
    first, second = msg.points[:2]
    assert first.time_from_start == second.time_from_start
    assert list(first.velocities) == [0.0, 1.0]
    assert second.positions[1] - first.positions[1] == pytest.approx(1.0)
    assert conv.command_from_msg(msg) == phases  # whole-ns durations come back exactly


def test_command_rejects_what_it_cannot_carry():
    with pytest.raises(ValueError, match='spinning'):
        conv.command_to_msg([kinematics.Phase(1.0, 0.01, 10.0, False)], Time())
    with pytest.raises(ValueError, match='1 ns'):
        conv.command_to_msg([kinematics.Phase(1e-10, 0.01, 0.0, False)], Time())
    msg = conv.command_to_msg([kinematics.Phase(1.0, 0.01, 0.0, False)], Time())
    msg.joint_names = ['rotation', 'insertion']
    with pytest.raises(ValueError, match='joints'):
        conv.command_from_msg(msg)
    assert conv.command_from_msg(conv.command_to_msg([], Time())) == []


def test_message_types_by_name():
    assert conv.message_type('geometry_msgs/msg/PoseStamped') is PoseStamped
    assert conv.message_type('visualization_msgs/Marker') is Marker
    assert conv.type_name(PoseStamped) == 'geometry_msgs/msg/PoseStamped'
    with pytest.raises(ValueError):
        conv.message_type('PoseStamped')


def test_poses_to_cdr_is_pose_to_cdr_of_each():
    """The device converts an interval's truth at once: the bytes of one at a time."""
    poses = random_poses(np.random.default_rng(8), 25)
    poses[3, :3, :3] += 1e-9  # not quite orthonormal: orthogonalized, alone as in the batch
    stamps = [k * 40_000_000 for k in range(25)]
    assert conv.poses_to_cdr(poses, stamps) == [conv.pose_to_cdr(p, s)
                                                for p, s in zip(poses, stamps)]


def test_one_matrix_is_checked_as_a_batch_is():
    """The single-pose shortcut of the orthonormality check decides as the batch does."""
    rng = np.random.default_rng(9)
    rotations = Rotation.random(300, random_state=9).as_matrix()
    rotations[::7] += rng.normal(0.0, 1e-11, (len(rotations[::7]), 3, 3))  # not quite
    rotations[::11] *= -1.0                                                 # reflections
    batch = conv._orthonormal(rotations)
    assert 0 < batch.sum() < len(rotations)
    assert [bool(conv._orthonormal(r[None])[0]) for r in rotations] == batch.tolist()
