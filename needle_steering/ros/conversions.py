"""
Conversions between ROS messages and the core's numpy types: the only place that does them.

Pure functions, no node. The `*_from_msg` direction reads fields by name only, so it accepts
rclpy messages and the message objects `rosbags` decodes from a bag alike.
Frames are `world`, lengths metres, angles radians (REP 103, docs/topics.md).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from fractions import Fraction
import json
import math
from types import SimpleNamespace
from typing import Any

from builtin_interfaces.msg import Duration, Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point, Pose, PoseArray, PoseStamped, Vector3Stamped
from nav_msgs.msg import Path
import numpy as np
from rosgraph_msgs.msg import Clock
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import JointState, TimeReference
from std_msgs.msg import ColorRGBA, String
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint
from visualization_msgs.msg import Marker, MarkerArray

from ..core.curvature_estimator import CurvatureEstimate
from ..core.datatypes import IntervalCommand
from ..core.duty_cycle import DutyCycleModel
from ..core.encoders import SPIN_MIN_TURN
from ..core.kinematics import interval_profile, make_pose, Phase
from ..core.scene import Obstacle
from . import cdr
from .interfaces import message_type, type_name  # noqa: F401 (re-exported)

WORLD_FRAME = 'world'
COMMAND_JOINTS = ('insertion', 'rotation')  # insertion depth [m], shaft rotation [rad]
OBSTACLES_NS = 'obstacles'
PLAN_NS = 'plan'
# Drawn x thickness of a 2D (x-unbounded) box, and the width of polygon and plan lines [m].
PLANAR_THICKNESS = 1e-3
LINE_WIDTH = 5e-4
ORTHONORMAL_TOL = 1e-12  # |R R^T - I| below which a rotation matrix is taken as it is
_OBSTACLE_COLOR = ColorRGBA(r=0.85, g=0.2, b=0.2, a=0.5)
_PLAN_COLOR = ColorRGBA(r=0.1, g=0.6, b=0.9, a=1.0)
_NS_PER_S = 10**9


# --- Interface types ---------------------------------------------------------------------------

# message_type and type_name live in interfaces.py (no numpy, scipy or core imports), so
# replay and the recorders start fast; they stay importable from here.


# --- Time ---------------------------------------------------------------------------------------

def stamp_to_nanoseconds(stamp: Any) -> int:
    """Return a builtin_interfaces Time (or rclpy Time, or a bag's Time) in integer [ns]."""
    if hasattr(stamp, 'nanoseconds'):
        return int(stamp.nanoseconds)
    return int(stamp.sec) * _NS_PER_S + int(stamp.nanosec)


def nanoseconds_to_stamp(nanoseconds: int) -> Time:
    """Return builtin_interfaces Time for integer [ns] (negative times keep nanosec >= 0)."""
    sec, nanosec = divmod(int(nanoseconds), _NS_PER_S)
    return Time(sec=sec, nanosec=nanosec)


def seconds_to_nanoseconds(t_seconds: float) -> int:
    """Return the integer [ns] nearest to `t_seconds` [s], exactly (no float product)."""
    return round(Fraction(float(t_seconds)) * _NS_PER_S)


def stamp_to_seconds(stamp: Any) -> float:
    """Return a stamp in [s] as the float nearest to its exact value."""
    return stamp_to_nanoseconds(stamp) / _NS_PER_S


def seconds_to_stamp(t_seconds: float) -> Time:
    """Return the builtin_interfaces Time nearest to `t_seconds` [s] (to 1 ns, no drift)."""
    return nanoseconds_to_stamp(seconds_to_nanoseconds(t_seconds))


def tracker_status_to_msg(stamp_ns: int, delivered_ns: int | None) -> TimeReference:
    """
    Return the tracker's progress: it has processed `stamp_ns` and delivered up to a stamp.

    :param stamp_ns: the sample time processed [ns] (header.stamp)
    :param delivered_ns: acquisition stamp of the newest sample delivered by then [ns]
        (time_ref); None when none was (source 'none')
    """
    msg = TimeReference()
    msg.header.stamp = nanoseconds_to_stamp(stamp_ns)
    msg.header.frame_id = WORLD_FRAME
    msg.time_ref = nanoseconds_to_stamp(0 if delivered_ns is None else delivered_ns)
    msg.source = 'none' if delivered_ns is None else 'delivered'
    return msg


def tracker_status_to_cdr(stamp_ns: int, delivered_ns: int | None) -> bytes:
    """Return tracker_status_to_msg's message as CDR bytes (ros/cdr.py: the hot path)."""
    return cdr.time_reference(stamp_ns, WORLD_FRAME, 0 if delivered_ns is None else delivered_ns,
                              'none' if delivered_ns is None else 'delivered')


def tracker_status_from_msg(msg: Any) -> tuple[int, int | None]:
    """Return (processed stamp [ns], newest delivered stamp [ns] or None) of a status."""
    delivered = None if msg.source == 'none' else stamp_to_nanoseconds(msg.time_ref)
    return stamp_to_nanoseconds(msg.header.stamp), delivered


def _time_msg(stamp: Any) -> Time:
    """Accept rclpy Time or any Time message; return a fresh builtin_interfaces Time."""
    return nanoseconds_to_stamp(stamp_to_nanoseconds(stamp))


def clock_msg(t_seconds: float) -> Clock:
    """Return the /clock message for simulated time `t_seconds` [s]."""
    return Clock(clock=seconds_to_stamp(t_seconds))


# --- Poses --------------------------------------------------------------------------------------

def quaternions_from_rotations(rotations: np.ndarray) -> np.ndarray:
    """
    Return unit quaternions (x, y, z, w), canonical (w >= 0), for rotation matrices.

    scipy's Rotation (Shepperd's method). A matrix that is not quite orthonormal is
    orthogonalized first; one that is (to 1e-12, as the simulation's are) skips it, which is
    4/5 of the conversion's time (an SVD per matrix) and changes nothing that matters.

    :param rotations: shape (..., 3, 3)
    :returns: shape (..., 4)
    """
    rotations = np.asarray(rotations, dtype=float)
    flat = rotations.reshape(-1, 3, 3)
    valid = _orthonormal(flat)
    if len(flat) == 1 and valid[0]:  # a message's pose: scipy's arithmetic in floats
        return np.array(_quaternion(flat[0].tolist())).reshape(rotations.shape[:-2] + (4,))
    if valid.all():  # the usual case (a message's pose): no copies by the masks below
        quats = Rotation.from_matrix(flat, assume_valid=True).as_quat(canonical=True)
    else:
        quats = np.empty((len(flat), 4))
        for assume_valid, rows in ((True, valid), (False, ~valid)):
            if rows.any():
                quats[rows] = Rotation.from_matrix(
                    flat[rows], assume_valid=assume_valid).as_quat(canonical=True)
    return quats.reshape(rotations.shape[:-2] + (4,))


def _quaternion(m: list[list[float]]) -> list[float]:
    """
    Return the canonical unit quaternion (x, y, z, w) of one rotation matrix (rows).

    Shepperd's method as scipy's Rotation.from_matrix(assume_valid=True).as_quat(canonical=
    True) computes it, the same operations in the same order (the same bits: test_ros_
    conversions), in floats: 2 us against scipy's 25 us for one matrix.
    """
    trace = m[0][0] + m[1][1] + m[2][2]
    decision = (m[0][0], m[1][1], m[2][2], trace)
    choice = max(range(4), key=decision.__getitem__)  # the first of equal ones, as argmax
    if choice != 3:
        i = choice
        j, k = (i + 1) % 3, (i + 2) % 3
        q = [0.0, 0.0, 0.0, m[k][j] - m[j][k]]
        q[i] = 1.0 - trace + 2.0 * m[i][i]
        q[j] = m[j][i] + m[i][j]
        q[k] = m[k][i] + m[i][k]
    else:
        q = [m[2][1] - m[1][2], m[0][2] - m[2][0], m[1][0] - m[0][1], 1.0 + trace]
    norm = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    q = [v / norm for v in q]
    if q[3] < 0.0 or (q[3] == 0.0 and next((v for v in q[:3] if v != 0.0), 0.0) < 0.0):
        q = [-v for v in q]
    return q


def _rotation(q: Sequence[float]) -> list[list[float]]:
    """
    Return the rotation matrix (rows) of one quaternion (x, y, z, w), normalized first.

    As rotations_from_quaternions computes it (numpy's norm, then scipy's from_quat, which
    normalizes again, and as_matrix): the same bits, in floats (test_ros_conversions).

    :raises ValueError: a zero or non-finite quaternion
    """
    x, y, z, w = q
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    if not (norm >= 1e-12 and norm < math.inf):
        raise ValueError('quaternion with zero or non-finite norm')
    x, y, z, w = x / norm, y / norm, z / norm, w / norm
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / norm, y / norm, z / norm, w / norm
    x2, y2, z2, w2 = x * x, y * y, z * z, w * w
    xy, zw, xz, yw, yz, xw = x * y, z * w, x * z, y * w, y * z, x * w
    return [[x2 - y2 - z2 + w2, 2.0 * (xy - zw), 2.0 * (xz + yw)],
            [2.0 * (xy + zw), -x2 + y2 - z2 + w2, 2.0 * (yz - xw)],
            [2.0 * (xz - yw), 2.0 * (yz + xw), -x2 - y2 + z2 + w2]]


def _is_rotation(m: list[list[float]]) -> bool:
    """Return _orthonormal's decision for one matrix (rows), in floats."""
    (a0, a1, a2), (b0, b1, b2), (c0, c1, c2) = m
    gram = (a0 * a0 + a1 * a1 + a2 * a2 - 1.0, b0 * b0 + b1 * b1 + b2 * b2 - 1.0,
            c0 * c0 + c1 * c1 + c2 * c2 - 1.0, a0 * b0 + a1 * b1 + a2 * b2,
            a0 * c0 + a1 * c1 + a2 * c2, b0 * c0 + b1 * c1 + b2 * c2)
    det = (a1 * b2 - a2 * b1) * c0 + (a2 * b0 - a0 * b2) * c1 + (a0 * b1 - a1 * b0) * c2
    return max(map(abs, gram)) < ORTHONORMAL_TOL and det > 0.0


def _orthonormal(flat: np.ndarray) -> np.ndarray:
    """
    Return per matrix (n, 3, 3) whether it is a rotation to ORTHONORMAL_TOL.

    Per matrix, so that a pose converts alike alone or with others (poses_to_cdr). One matrix
    (a message's pose, 25 Hz in three nodes) is checked in floats: a dozen numpy calls on a
    3x3 array cost twice scipy's conversion itself.
    """
    if len(flat) == 1:
        return np.array([_is_rotation(flat[0].tolist())])
    gram = flat @ np.swapaxes(flat, -1, -2)
    return ((np.abs(gram - np.eye(3)).max(axis=(1, 2), initial=0.0) < ORTHONORMAL_TOL)
            & (np.linalg.det(flat) > 0.0))


def rotations_from_quaternions(quaternions: np.ndarray) -> np.ndarray:
    """
    Return rotation matrices for quaternions (x, y, z, w), normalized first.

    :param quaternions: shape (..., 4); a zero quaternion raises ValueError
    :returns: shape (..., 3, 3)
    """
    quaternions = np.asarray(quaternions, dtype=float)
    flat = quaternions.reshape(-1, 4)
    if len(flat) == 1:  # a message's pose
        return np.array(_rotation(flat[0].tolist())).reshape(quaternions.shape[:-1] + (3, 3))
    norms = np.linalg.norm(flat, axis=1)
    # One comparison each way (NaN fails both): the per-message hot path, as _orthonormal.
    if len(norms) and not (norms.min() >= 1e-12 and norms.max() < math.inf):
        raise ValueError('quaternion with zero or non-finite norm')
    matrices = Rotation.from_quat(flat / norms[:, None]).as_matrix()
    return matrices.reshape(quaternions.shape[:-1] + (3, 3))


def _pose_msgs(poses: np.ndarray) -> list[Pose]:
    poses = np.asarray(poses, dtype=float).reshape(-1, 4, 4)
    quats = quaternions_from_rotations(poses[:, :3, :3])
    out = []
    for (x, y, z), (qx, qy, qz, qw) in zip(poses[:, :3, 3].tolist(), quats.tolist()):
        pose = Pose()
        pose.position.x, pose.position.y, pose.position.z = x, y, z
        pose.orientation.x, pose.orientation.y = qx, qy
        pose.orientation.z, pose.orientation.w = qz, qw
        out.append(pose)
    return out


def _poses_from_msgs(msgs: Sequence[Any]) -> np.ndarray:
    positions = np.array([[p.position.x, p.position.y, p.position.z] for p in msgs],
                         dtype=float).reshape(-1, 3)
    quats = np.array([[p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w]
                      for p in msgs], dtype=float).reshape(-1, 4)
    return make_pose(rotations_from_quaternions(quats), positions)


def pose_to_msg(pose: np.ndarray, stamp: Any, frame_id: str = WORLD_FRAME) -> PoseStamped:
    """
    Return a PoseStamped for a 4x4 tip pose.

    :param pose: homogeneous matrix (4, 4), position in [m]
    :param stamp: builtin_interfaces Time or rclpy Time
    """
    msg = PoseStamped()
    msg.header.stamp = _time_msg(stamp)
    msg.header.frame_id = frame_id
    msg.pose = _pose_msgs(pose)[0]
    return msg


def _pose7(poses: np.ndarray) -> list[list[float]]:
    """Return 4x4 poses as (x, y, z, qx, qy, qz, qw) rows."""
    poses = np.asarray(poses, dtype=float).reshape(-1, 4, 4)
    if len(poses) == 1:  # a message's pose, in floats (quaternions_from_rotations' shortcut)
        rows = poses[0].tolist()
        rotation = [row[:3] for row in rows[:3]]
        if _is_rotation(rotation):
            return [[rows[0][3], rows[1][3], rows[2][3], *_quaternion(rotation)]]
    quats = quaternions_from_rotations(poses[:, :3, :3])
    return np.concatenate([poses[:, :3, 3], quats], axis=1).tolist()


def pose_to_cdr(pose: np.ndarray, stamp_ns: int, frame_id: str = WORLD_FRAME) -> bytes:
    """Return pose_to_msg's PoseStamped as CDR bytes (ros/cdr.py: the hot path)."""
    return cdr.pose_stamped(stamp_ns, frame_id, _pose7(pose)[0])


def poses_to_cdr(poses: np.ndarray, stamps_ns: Sequence[int],
                 frame_id: str = WORLD_FRAME) -> list[bytes]:
    """Return pose_to_cdr of each pose (n, 4, 4) at its stamp, converted in one call."""
    return [cdr.pose_stamped(stamp_ns, frame_id, row)
            for stamp_ns, row in zip(stamps_ns, _pose7(poses), strict=True)]


def pose_from_msg(msg: Any) -> np.ndarray:
    """Return the 4x4 pose of a PoseStamped (or a Pose); the quaternion is normalized."""
    pose = msg.pose if hasattr(msg, 'pose') else msg
    p, o = pose.position, pose.orientation
    (r0, r1, r2) = _rotation((o.x, o.y, o.z, o.w))
    # What make_pose assembles, from floats: the hot path (25 Hz in three nodes).
    return np.array([r0 + [p.x], r1 + [p.y], r2 + [p.z], [0.0, 0.0, 0.0, 1.0]], dtype=float)


def positions_to_pose_array(positions: np.ndarray, stamp: Any,
                            frame_id: str = WORLD_FRAME) -> PoseArray:
    """
    Return a PoseArray of points (identity orientations), e.g. the targets in scene order.

    :param positions: shape (n, 3) [m]
    """
    positions = np.asarray(positions, dtype=float).reshape(-1, 3)
    poses = make_pose(np.broadcast_to(np.eye(3), (len(positions), 3, 3)), positions)
    msg = PoseArray()
    msg.header.stamp = _time_msg(stamp)
    msg.header.frame_id = frame_id
    msg.poses = _pose_msgs(poses)
    return msg


def positions_to_cdr(positions: np.ndarray, stamp_ns: int,
                     frame_id: str = WORLD_FRAME) -> bytes:
    """Return positions_to_pose_array's PoseArray as CDR bytes (ros/cdr.py: the hot path)."""
    positions = np.asarray(positions, dtype=float).reshape(-1, 3)
    return cdr.pose_array(stamp_ns, frame_id, [p + [0.0, 0.0, 0.0, 1.0]
                                               for p in positions.tolist()])


def positions_from_pose_array(msg: Any) -> np.ndarray:
    """Return the positions of a PoseArray (or cdr.PoseArrayFields), shape (n, 3) [m]."""
    positions = getattr(msg, 'positions', None)  # read as such by ros/cdr.py
    if positions is None:
        positions = [[p.position.x, p.position.y, p.position.z] for p in msg.poses]
    return np.array(positions, dtype=float).reshape(-1, 3)


def poses_to_path(poses: np.ndarray, stamp: Any, frame_id: str = WORLD_FRAME) -> Path:
    """
    Return a nav_msgs Path through tip poses; every PoseStamped carries the path's stamp.

    :param poses: shape (n, 4, 4)
    """
    stamp_msg = _time_msg(stamp)
    msg = Path()
    msg.header.stamp = stamp_msg
    msg.header.frame_id = frame_id
    for pose in _pose_msgs(poses):
        stamped = PoseStamped(pose=pose)
        stamped.header.stamp = stamp_msg
        stamped.header.frame_id = frame_id
        msg.poses.append(stamped)
    return msg


def positions_to_path(positions: np.ndarray, stamp: Any, frame_id: str = WORLD_FRAME) -> Path:
    """
    Return a nav_msgs Path through points (identity orientations), e.g. a planned tip path.

    :param positions: shape (n, 3) [m]
    """
    positions = np.asarray(positions, dtype=float).reshape(-1, 3)
    return poses_to_path(make_pose(np.broadcast_to(np.eye(3), (len(positions), 3, 3)),
                                   positions), stamp, frame_id)


def positions_to_path_cdr(positions: np.ndarray, stamp_ns: int,
                          frame_id: str = WORLD_FRAME) -> bytes:
    """Return positions_to_path's Path as CDR bytes (ros/cdr.py: hundreds of poses)."""
    positions = np.asarray(positions, dtype=float).reshape(-1, 3)
    return cdr.path(stamp_ns, frame_id, [p + [0.0, 0.0, 0.0, 1.0] for p in positions.tolist()])


def poses_from_path(msg: Any) -> np.ndarray:
    """Return the poses of a Path, shape (n, 4, 4)."""
    return _poses_from_msgs([stamped.pose for stamped in msg.poses])


# --- Events -------------------------------------------------------------------------------------

def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f'not JSON serializable: {type(value).__name__}')


def event_to_msg(event: Mapping[str, Any]) -> String:
    """
    Return the /needle/events message of one event, compact JSON (docs/topics.md).

    :param event: at least 'event' (str) and 'stamp' (node clock time [s]); e.g.
        {'event': 'target_reached', 'target': 'T3', 'stamp': 41.0}
    """
    if not isinstance(event.get('event'), str):
        raise ValueError(f'an event needs an "event" name: {event!r}')
    if 'stamp' not in event:
        raise ValueError(f'an event needs a "stamp": {event!r}')
    text = json.dumps(dict(event), separators=(',', ':'), allow_nan=False,
                      default=_json_default)
    return String(data=text)


def event_from_msg(msg: Any) -> dict:
    """Return the event object of a /needle/events message; ValueError if it is not one."""
    event = json.loads(msg.data)
    if not isinstance(event, dict) or not isinstance(event.get('event'), str):
        raise ValueError(f'not an event object: {msg.data!r}')
    return event


# --- Markers ------------------------------------------------------------------------------------

def _point(xyz: Sequence[float]) -> Point:
    return Point(x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2]))


def _marker(stamp: Time, frame_id: str, ns: str, marker_id: int, kind: int,
            color: ColorRGBA) -> Marker:
    marker = Marker()
    marker.header.stamp = stamp
    marker.header.frame_id = frame_id
    marker.ns = ns
    marker.id = marker_id
    marker.type = kind
    marker.action = Marker.ADD
    marker.color = ColorRGBA(r=color.r, g=color.g, b=color.b, a=color.a)
    return marker


def _obstacle_shapes(obstacles: Sequence[Obstacle]) -> list[tuple]:
    """Return each obstacle's (marker type, position, scale, points) (obstacles_to_markers)."""
    shapes = []
    for obstacle in obstacles:
        if obstacle.kind == 'sphere':
            diameter = 2.0 * float(obstacle.radius)
            shapes.append((Marker.SPHERE, [float(v) for v in obstacle.center],
                           [diameter] * 3, []))
        elif obstacle.kind == 'box':
            low = np.asarray(obstacle.box_min, dtype=float)
            high = np.asarray(obstacle.box_max, dtype=float)
            bounded = np.isfinite(low) & np.isfinite(high)
            low, high = np.where(bounded, low, 0.0), np.where(bounded, high, 0.0)
            center = 0.5 * (low + high)
            size = np.where(bounded, high - low, PLANAR_THICKNESS)
            shapes.append((Marker.CUBE, center.tolist(), size.tolist(), []))
        elif obstacle.kind == 'polygon':
            vertices = np.asarray(obstacle.vertices, dtype=float)
            closed = np.vstack([vertices, vertices[:1]])
            shapes.append((Marker.LINE_STRIP, [0.0, 0.0, 0.0], [LINE_WIDTH, 0.0, 0.0],
                           [(0.0, y, z) for y, z in closed.tolist()]))
        else:
            raise ValueError(f'obstacle {obstacle.name!r}: unknown kind {obstacle.kind!r}')
    return shapes


def obstacles_to_markers(obstacles: Sequence[Obstacle], stamp: Any,
                         frame_id: str = WORLD_FRAME) -> MarkerArray:
    """
    Return obstacles as markers: sphere -> SPHERE, box -> CUBE, 2D polygon -> LINE_STRIP.

    Marker `ns` is 'obstacles', `id` the obstacle's index, `text` its name. A SPHERE's scale
    is the diameter, a CUBE's the box size about its centre; an axis without bounds (x of a 2D
    box) is drawn PLANAR_THICKNESS thick at 0. A polygon's points are its [y, z] vertices at
    x = 0, closed (the first point repeated). Motion is not carried: these are snapshots.
    """
    stamp_msg = _time_msg(stamp)
    msg = MarkerArray()
    for index, (obstacle, (kind, position, scale, points)) in enumerate(
            zip(obstacles, _obstacle_shapes(obstacles))):
        marker = _marker(stamp_msg, frame_id, OBSTACLES_NS, index, kind, _OBSTACLE_COLOR)
        marker.pose.position = _point(position)
        marker.scale.x, marker.scale.y, marker.scale.z = scale
        marker.points = [_point(p) for p in points]
        marker.text = obstacle.name
        msg.markers.append(marker)
    return msg


def obstacles_to_cdr(obstacles: Sequence[Obstacle], stamp_ns: int,
                     frame_id: str = WORLD_FRAME) -> bytes:
    """
    Return obstacles_to_markers' MarkerArray as CDR bytes (ros/cdr.py: the hot path).

    The same obstacles moved (a tracker's samples) fill one cdr.MarkerArrayTemplate.
    """
    shapes = _obstacle_shapes(obstacles)
    key = (frame_id, tuple((o.name, kind, len(points))
                           for o, (kind, _, _, points) in zip(obstacles, shapes)))
    template = _OBSTACLE_TEMPLATES.get(key)
    if template is None:
        color = (_OBSTACLE_COLOR.r, _OBSTACLE_COLOR.g, _OBSTACLE_COLOR.b, _OBSTACLE_COLOR.a)
        template = cdr.MarkerArrayTemplate([
            SimpleNamespace(stamp_ns=0, frame_id=frame_id, ns=OBSTACLES_NS, id=index,
                            type=kind, action=Marker.ADD, pose7=[0.0] * 7, scale=[0.0] * 3,
                            color=color, points=points, text=obstacle.name)
            for index, (obstacle, (kind, _, _, points)) in enumerate(zip(obstacles, shapes))])
        if len(_OBSTACLE_TEMPLATES) >= 16:  # scenes change seldom; bound it all the same
            _OBSTACLE_TEMPLATES.clear()
        _OBSTACLE_TEMPLATES[key] = template
    return template.fill(stamp_ns, [(position + [0.0, 0.0, 0.0, 1.0] + scale, points)
                                    for _, position, scale, points in shapes])


_OBSTACLE_TEMPLATES: dict[tuple, cdr.MarkerArrayTemplate] = {}


def markers_to_obstacles(msg: Any, planar: bool = False) -> list[Obstacle]:
    """
    Return the obstacles of a MarkerArray made by `obstacles_to_markers`, in id order.

    :param planar: the scene is 2D: box x bounds become -inf/+inf again
    """
    markers = sorted((m for m in msg.markers
                      if m.ns == OBSTACLES_NS and m.action == Marker.ADD), key=lambda m: m.id)
    obstacles = []
    for marker in markers:
        position = marker.pose.position
        center = np.array([position.x, position.y, position.z], dtype=float)
        if marker.type == Marker.SPHERE:
            obstacles.append(Obstacle(marker.text, 'sphere', center=center,
                                      radius=0.5 * float(marker.scale.x)))
        elif marker.type == Marker.CUBE:
            half = 0.5 * np.array([marker.scale.x, marker.scale.y, marker.scale.z], dtype=float)
            low, high = center - half, center + half
            if planar:
                low[0], high[0] = -np.inf, np.inf
            obstacles.append(Obstacle(marker.text, 'box', box_min=low, box_max=high))
        elif marker.type == Marker.LINE_STRIP:
            points = np.array([[p.y, p.z] for p in marker.points], dtype=float).reshape(-1, 2)
            if len(points) > 1 and np.array_equal(points[0], points[-1]):
                points = points[:-1]
            obstacles.append(Obstacle(marker.text, 'polygon', vertices=points))
        else:
            raise ValueError(f'marker {marker.id} ({marker.text!r}): type {marker.type} is '
                             'not an obstacle shape')
    return obstacles


def plan_tree_to_markers(segments: Sequence[np.ndarray], stamp: Any,
                         frame_id: str = WORLD_FRAME) -> MarkerArray:
    """
    Return a plan tree as LINE_LIST markers, one per segment (ns 'plan', id = index).

    A DELETEALL marker comes first, so a viewer drops the segments of an older, larger tree.

    :param segments: arc points of each segment, shape (n_i >= 2, 3) [m]
    """
    stamp_msg = _time_msg(stamp)
    clear = _marker(stamp_msg, frame_id, PLAN_NS, 0, Marker.LINE_LIST, _PLAN_COLOR)
    clear.action = Marker.DELETEALL
    msg = MarkerArray(markers=[clear])
    for index, points in enumerate(segments):
        points = np.asarray(points, dtype=float).reshape(-1, 3)
        if len(points) < 2:
            raise ValueError(f'segment {index}: a line needs at least 2 points')
        marker = _marker(stamp_msg, frame_id, PLAN_NS, index, Marker.LINE_LIST, _PLAN_COLOR)
        # LINE_LIST draws pairs: (p0, p1), (p1, p2), ...
        pairs = np.stack([points[:-1], points[1:]], axis=1).reshape(-1, 3)
        marker.points = [_point(p) for p in pairs.tolist()]
        marker.scale.x = LINE_WIDTH
        msg.markers.append(marker)
    return msg


def plan_tree_to_cdr(segments: Sequence[np.ndarray], stamp_ns: int,
                     frame_id: str = WORLD_FRAME) -> bytes:
    """Return plan_tree_to_markers' MarkerArray as CDR bytes (ros/cdr.py)."""
    color = (_PLAN_COLOR.r, _PLAN_COLOR.g, _PLAN_COLOR.b, _PLAN_COLOR.a)
    identity = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
    markers = [SimpleNamespace(stamp_ns=stamp_ns, frame_id=frame_id, ns=PLAN_NS, id=0,
                               type=Marker.LINE_LIST, action=Marker.DELETEALL, pose7=identity,
                               scale=[0.0, 0.0, 0.0], color=color, points=[], text='')]
    for index, points in enumerate(segments):
        points = np.asarray(points, dtype=float).reshape(-1, 3)
        if len(points) < 2:
            raise ValueError(f'segment {index}: a line needs at least 2 points')
        pairs = np.stack([points[:-1], points[1:]], axis=1).reshape(-1, 3)
        markers.append(SimpleNamespace(
            stamp_ns=stamp_ns, frame_id=frame_id, ns=PLAN_NS, id=index, type=Marker.LINE_LIST,
            action=Marker.ADD, pose7=identity, scale=[LINE_WIDTH, 0.0, 0.0], color=color,
            points=pairs.tolist(), text=''))
    return cdr.marker_array(markers)


def markers_to_plan_tree(msg: Any) -> list[np.ndarray]:
    """Return the segments' points of a MarkerArray made by `plan_tree_to_markers`."""
    markers = sorted((m for m in msg.markers
                      if m.ns == PLAN_NS and m.action == Marker.ADD), key=lambda m: m.id)
    segments = []
    for marker in markers:
        pairs = np.array([[p.x, p.y, p.z] for p in marker.points], dtype=float).reshape(-1, 2, 3)
        segments.append(np.vstack([pairs[:, 0], pairs[-1:, 1]]))
    return segments


# --- Interval commands --------------------------------------------------------------------------

def _is_spin(duration: float, omega: float) -> bool:
    return duration > 0.0 and abs(omega) * duration > SPIN_MIN_TURN


def command_to_msg(phases: Sequence[Phase], stamp: Any, start_depth: float = 0.0,
                   start_rotation: float = 0.0) -> JointTrajectory:
    """
    Return an interval's v/omega profile as a JointTrajectory over ('insertion', 'rotation').

    One point per phase boundary: positions (insertion depth [m], shaft rotation [rad]) there,
    velocities (v [m/s], omega [rad/s]) of the phase that starts there (zero at the last
    point), time_from_start the sum of the earlier phases' durations, each rounded to 1 ns.
    A zero-duration bevel rotation (kinematics.Phase convention: omega holds the angle [rad])
    is two points with the same time_from_start. `spinning` is not sent: it is exactly the
    phases that turn the shaft more than SPIN_MIN_TURN (full duty-cycle turns), which is
    checked here so that `command_from_msg` gives the phases back.

    :param phases: from kinematics.interval_profile
    :param stamp: when the trajectory starts (header stamp), Time or rclpy Time
    :param start_depth: insertion depth at the start [m]
    :param start_rotation: shaft rotation at the start [rad]
    """
    msg = JointTrajectory()
    msg.header.stamp = _time_msg(stamp)
    msg.joint_names = list(COMMAND_JOINTS)
    depth, rotation, elapsed_ns = float(start_depth), float(start_rotation), 0
    for index, phase in enumerate(phases):
        duration = float(phase.duration)
        duration_ns = seconds_to_nanoseconds(duration)
        if duration < 0.0 or (duration > 0.0 and duration_ns == 0):
            raise ValueError(f'phase {index}: duration {duration!r} s is negative or below 1 ns')
        if bool(phase.spinning) != _is_spin(duration, float(phase.omega)):
            raise ValueError(f'phase {index}: spinning={phase.spinning} but it turns the shaft '
                             f'{abs(phase.omega) * duration:.3f} rad')
        msg.points.append(_trajectory_point(depth, rotation, phase.v, phase.omega, elapsed_ns))
        depth += float(phase.v) * duration
        rotation += float(phase.omega) * duration if duration > 0.0 else float(phase.omega)
        elapsed_ns += duration_ns
    msg.points.append(_trajectory_point(depth, rotation, 0.0, 0.0, elapsed_ns))
    return msg


def _trajectory_point(depth: float, rotation: float, v: float, omega: float,
                      elapsed_ns: int) -> JointTrajectoryPoint:
    sec, nanosec = divmod(elapsed_ns, _NS_PER_S)
    return JointTrajectoryPoint(positions=[depth, rotation], velocities=[float(v), float(omega)],
                                time_from_start=Duration(sec=sec, nanosec=nanosec))


def command_from_msg(msg: Any) -> list[Phase]:
    """
    Return the phases of a JointTrajectory made by `command_to_msg`.

    v and omega come back exactly, durations to 1 ns (exactly when they are whole ns).
    """
    names = list(msg.joint_names)
    if names != list(COMMAND_JOINTS):
        raise ValueError(f'expected joints {list(COMMAND_JOINTS)}, got {names}')
    times = [stamp_to_nanoseconds(p.time_from_start) for p in msg.points]
    phases = []
    for point, start, end in zip(msg.points[:-1], times[:-1], times[1:]):
        if end < start:
            raise ValueError('time_from_start decreases')
        duration = (end - start) / _NS_PER_S
        v, omega = (float(x) for x in point.velocities)
        phases.append(Phase(duration, v, omega, _is_spin(duration, omega)))
    return phases


# --- Interval commands as IntervalCommand records ---------------------------------------------

def _interval_phases(cmd: IntervalCommand, periods: int, spin_turns: int) -> list[Phase]:
    duration = float(cmd.duration)
    if cmd.kind == 'insert':
        return interval_profile(float(cmd.length), float(cmd.alpha), float(cmd.phi), duration,
                                periods=periods, spin_turns=spin_turns)
    if cmd.kind == 'retract':
        return [Phase(duration, -float(cmd.length) / duration, 0.0, False)]
    if cmd.kind == 'hold':
        return [Phase(duration, 0.0, 0.0, False)]
    raise ValueError(f'unknown command kind {cmd.kind!r}')


def interval_command_to_msg(cmd: IntervalCommand, start_depth: float = 0.0,
                            start_rotation: float = 0.0, periods: int = 4,
                            spin_turns: int = 1) -> JointTrajectory:
    """
    Return an interval command as the JointTrajectory of its duty-cycled v/omega profile.

    The profile is kinematics.interval_profile (insert), one constant negative v (retract)
    or zero velocities (hold), sent as `command_to_msg` does. A command is identified by the
    interval it is for: the header stamp is that interval's start `cmd.stamp` = k Delta on
    the node clock, and `interval_command_from_msg` gives seq = k back (ROS 2 headers carry
    no sequence number; the stamp is the identity). `cmd.seq` itself is not sent.

    :param cmd: the command; its length [m], phi [rad] and alpha in [0, 1]
    :param start_depth: commanded insertion depth at the start [m]
    :param start_rotation: commanded shaft rotation at the start [rad]
    :param periods: duty-cycle periods per interval
    :param spin_turns: full shaft turns per spin
    """
    return command_to_msg(_interval_phases(cmd, periods, spin_turns),
                          seconds_to_stamp(cmd.stamp), start_depth, start_rotation)


def interval_command_from_msg(msg: Any) -> IntervalCommand:
    """
    Return the IntervalCommand of a JointTrajectory made by `interval_command_to_msg`.

    The kind follows the insertion velocity: `retract` if v < 0, `hold` if every v and omega
    is zero, else `insert`. length = |v| (duration - rotation time) [m] (v is constant over
    an interval); phi [rad] is the turn of the phases that rotate the shaft without spinning
    it (the zero-duration bevel rotation); alpha = spin time / (duration - rotation time);
    seq = the interval index round(stamp / duration). phi and the stamp come back exactly,
    length, alpha and the duration to the rounding of the phase durations to 1 ns.

    :raises ValueError: on other joints, decreasing times, no points or mixed signs of v
    """
    phases = command_from_msg(msg)
    if not phases:
        raise ValueError('a command needs at least two points')
    stamp_ns = stamp_to_nanoseconds(msg.header.stamp)
    duration_ns = stamp_to_nanoseconds(msg.points[-1].time_from_start)
    if duration_ns <= 0:
        raise ValueError('a command must last longer than 0 s')
    stamp, duration = stamp_ns / _NS_PER_S, duration_ns / _NS_PER_S
    seq = round(Fraction(stamp_ns, duration_ns))
    speeds = {p.v for p in phases if p.v != 0.0}
    if len(speeds) > 1:
        raise ValueError(f'an interval has one insertion speed, got {sorted(speeds)}')
    turns = [p for p in phases if not p.spinning and p.v == 0.0 and p.omega != 0.0]
    rotate_time = math.fsum(p.duration for p in turns)
    insert_time = duration - rotate_time
    v = speeds.pop() if speeds else 0.0
    if v < 0.0:
        return IntervalCommand(stamp, duration, 'retract', -v * insert_time, seq=seq)
    if v == 0.0 and not any(p.omega != 0.0 for p in phases):
        return IntervalCommand(stamp, duration, 'hold', seq=seq)
    phi = math.fsum(p.omega if p.duration == 0.0 else p.omega * p.duration for p in turns)
    spin_time = math.fsum(p.duration for p in phases if p.spinning)
    alpha = min(spin_time / insert_time, 1.0) if insert_time > 0.0 else 0.0
    return IntervalCommand(stamp, duration, 'insert', v * insert_time, phi, alpha, seq)


# --- Curvature estimates, joint states, diagnostics ------------------------------------------

def kappa_to_msg(estimate: CurvatureEstimate, stamp: Any) -> Vector3Stamped:
    """
    Return a curvature estimate as the /needle/kappa_max message.

    geometry_msgs/Vector3Stamped: x = kappa_max [1/m], y = its standard deviation [1/m],
    z = 1.0 if this interval's measurement updated the filter else 0.0. The stamp is the end
    of the interval the estimate includes; frame_id is empty (a scalar, not a vector in
    `world`).
    """
    msg = Vector3Stamped()
    msg.header.stamp = _time_msg(stamp)
    msg.vector.x = float(estimate.kappa)
    msg.vector.y = math.sqrt(max(float(estimate.variance), 0.0))
    msg.vector.z = 1.0 if estimate.accepted else 0.0
    return msg


def kappa_from_msg(msg: Any) -> CurvatureEstimate:
    """Return the estimate of a /needle/kappa_max message (variance = std^2, no measurement)."""
    return CurvatureEstimate(float(msg.vector.x), float(msg.vector.y) ** 2,
                             stamp_to_seconds(msg.header.stamp), msg.vector.z > 0.5, None)


def duty_to_msg(model: DutyCycleModel, power_std: float, fits: int,
                stamp: Any) -> Vector3Stamped:
    """Return the learnt duty-cycle relation as a /needle/duty_cycle message (x p, y std, z n)."""
    msg = Vector3Stamped()
    msg.header.stamp = _time_msg(stamp)
    msg.vector.x = float(model.power)
    msg.vector.y = float(power_std)
    msg.vector.z = float(fits)
    return msg


def duty_from_msg(msg: Any) -> DutyCycleModel | None:
    """Return the duty-cycle relation of a /needle/duty_cycle message (None if malformed)."""
    power = float(msg.vector.x)
    return DutyCycleModel(power) if math.isfinite(power) and power > 0.0 else None


def joint_state_to_msg(depth: float, rotation: float, stamp: Any) -> JointState:
    """
    Return the insertion device's joint state over ('insertion', 'rotation').

    :param depth: inserted depth along the needle path [m]
    :param rotation: shaft angle [rad]
    """
    msg = JointState()
    msg.header.stamp = _time_msg(stamp)
    msg.name = list(COMMAND_JOINTS)
    msg.position = [float(depth), float(rotation)]
    return msg


def joint_state_to_cdr(depth: float, rotation: float, velocity: Sequence[float],
                       stamp_ns: int) -> bytes:
    """
    Return joint_state_to_msg's JointState, with the joints' velocities, as CDR bytes.

    :param velocity: insertion [m/s] and shaft [rad/s] velocities
    """
    return cdr.joint_state(stamp_ns, '', COMMAND_JOINTS, (float(depth), float(rotation)),
                           [float(v) for v in velocity])


def joint_reading(msg: Any) -> tuple[int, float, float, float, float] | None:
    """
    Return a joint state as an encoder reading (core.encoders.Reading), None if malformed.

    (stamp [ns], depth [m], shaft angle [rad], insertion velocity [m/s], shaft velocity
    [rad/s]); the joints are found by name ('insertion', 'rotation').
    """
    try:
        index = [list(msg.name).index(joint) for joint in COMMAND_JOINTS]
        values = ([float(msg.position[i]) for i in index]
                  + [float(msg.velocity[i]) for i in index])
    except (ValueError, IndexError):
        return None
    if not all(math.isfinite(v) for v in values):
        return None
    return (stamp_to_nanoseconds(msg.header.stamp), *values)


DIAGNOSTIC_LEVELS = {'OK': DiagnosticStatus.OK, 'WARN': DiagnosticStatus.WARN,
                     'ERROR': DiagnosticStatus.ERROR, 'STALE': DiagnosticStatus.STALE}


def _diagnostic_value(value: Any) -> str:
    if isinstance(value, (bool, np.bool_)):
        return 'true' if value else 'false'
    if isinstance(value, (float, np.floating)):
        return repr(float(value))
    return str(value)


def diagnostics_to_msg(stamp: Any, name: str, level: str, message: str,
                       values: Mapping[str, Any], hardware_id: str = '') -> DiagnosticArray:
    """
    Return a /diagnostics message with one status.

    :param name: the node name
    :param level: 'OK', 'WARN', 'ERROR' or 'STALE'
    :param values: key values; floats as repr (exact), bools as true/false
    """
    status = DiagnosticStatus(level=DIAGNOSTIC_LEVELS[level], name=name, message=message,
                              hardware_id=hardware_id)
    status.values = [KeyValue(key=str(key), value=_diagnostic_value(value))
                     for key, value in values.items()]
    msg = DiagnosticArray(status=[status])
    msg.header.stamp = _time_msg(stamp)
    return msg


def diagnostic_status(msg: Any, name: str) -> tuple[str, str, dict[str, str]] | None:
    """
    Return (level name, message, key values) of the status `name` in a DiagnosticArray.

    :returns: None if the array has no such status
    """
    levels = {bytes(code): level for level, code in DIAGNOSTIC_LEVELS.items()}
    for status in msg.status:
        if status.name == name:
            raw = status.level
            code = bytes([raw]) if isinstance(raw, int) else bytes(raw)
            return levels.get(code, 'UNKNOWN'), status.message, {
                kv.key: kv.value for kv in status.values}
    return None
