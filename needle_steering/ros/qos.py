"""
QoS profiles of the closed-loop topics, chosen once here (style guide E7).

Publishers and subscriptions of a topic both take `TOPIC_QOS[topic]`, so every pair matches.
The recorder subscribes with `recording_qos`: the same reliability and durability (a
transient-local subscription still gets the latched plan, obstacles and events when it starts
late) with a deeper queue.
"""

from rclpy.duration import Duration
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

# Tip poses at 25 Hz: best effort (a lost one is replaced 40 ms later), but with a queue of
# 2 s of samples: the estimator fits every sample of an interval, and at 10x simulated speed a
# replanner busy planning for 100 ms would otherwise drop the 25 samples that arrive meanwhile.
SENSOR_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=50,
    reliability=ReliabilityPolicy.BEST_EFFORT, durability=DurabilityPolicy.VOLATILE)

# Interval commands to the insertion device: never dropped (E7: never best effort).
COMMAND_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=10,
    reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)

# Events are few and each one counts; transient local hands them to a late recorder.
EVENT_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=100,
    reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)

# State whose latest value is all a late joiner needs (plan, markers, targets, obstacles).
LATCHED_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=1,
    reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)

# What rclpy's TimeSource subscribes /clock with (best effort, depth 1); rclcpp's ClockQoS too.
CLOCK_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=1,
    reliability=ReliabilityPolicy.BEST_EFFORT, durability=DurabilityPolicy.VOLATILE)

# diagnostic_updater publishes /diagnostics reliable and volatile.
DIAGNOSTICS_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=10,
    reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)

# A subscription that matches any publisher (best effort and volatile accept every offer).
ANY_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=100,
    reliability=ReliabilityPolicy.BEST_EFFORT, durability=DurabilityPolicy.VOLATILE)

# Curvature estimates: each one counts (E7: reliable, keep-last 10). Transient local: an
# estimator restarted by the orchestrator (respawn.py) may publish its first estimate before
# the replanner has matched it; the replanner still gets it (and waits for it at a boundary).
ESTIMATE_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=10,
    reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)

# Topics the project adds to the contract of topics.md.
COMMAND_TOPIC = '/needle/command'
PLAN_MARKERS_TOPIC = '/needle/plan_markers'
KAPPA_TOPIC = '/needle/kappa_max'
JOINT_STATES_TOPIC = '/needle/joint_states'
SCENE_TOPIC = '/sim/scene'
TARGETING_ERROR_TOPIC = '/sim/targeting_error'  # ros/targeting_monitor.py (the orchestrator)
NEEDLE_PATH_TOPIC = '/sim/needle_path'  # ros/targeting_monitor.py (the orchestrator)

# Every topic of topics.md (plus the project's own) and its interface type.
TOPIC_TYPES = {
    '/needle/tip_pose': 'geometry_msgs/msg/PoseStamped',
    '/needle/targets': 'geometry_msgs/msg/PoseArray',
    '/needle/obstacles': 'visualization_msgs/msg/MarkerArray',
    '/needle/plan': 'nav_msgs/msg/Path',
    '/needle/events': 'std_msgs/msg/String',
    '/sim/tip_pose': 'geometry_msgs/msg/PoseStamped',
    '/sim/targets': 'geometry_msgs/msg/PoseArray',
    '/clock': 'rosgraph_msgs/msg/Clock',
    '/diagnostics': 'diagnostic_msgs/msg/DiagnosticArray',
    COMMAND_TOPIC: 'trajectory_msgs/msg/JointTrajectory',
    PLAN_MARKERS_TOPIC: 'visualization_msgs/msg/MarkerArray',
    KAPPA_TOPIC: 'geometry_msgs/msg/Vector3Stamped',
    JOINT_STATES_TOPIC: 'sensor_msgs/msg/JointState',
    SCENE_TOPIC: 'std_msgs/msg/String',
    TARGETING_ERROR_TOPIC: 'geometry_msgs/msg/Vector3Stamped',
    NEEDLE_PATH_TOPIC: 'visualization_msgs/msg/MarkerArray',
}

TOPIC_QOS = {
    '/needle/tip_pose': SENSOR_QOS,
    '/needle/targets': LATCHED_QOS,
    '/needle/obstacles': LATCHED_QOS,
    '/needle/plan': LATCHED_QOS,
    '/needle/events': EVENT_QOS,
    '/sim/tip_pose': SENSOR_QOS,
    '/sim/targets': LATCHED_QOS,
    '/clock': CLOCK_QOS,
    '/diagnostics': DIAGNOSTICS_QOS,
    COMMAND_TOPIC: COMMAND_QOS,
    PLAN_MARKERS_TOPIC: LATCHED_QOS,
    KAPPA_TOPIC: ESTIMATE_QOS,
    JOINT_STATES_TOPIC: SENSOR_QOS,
    SCENE_TOPIC: LATCHED_QOS,
    TARGETING_ERROR_TOPIC: SENSOR_QOS,
    NEEDLE_PATH_TOPIC: ESTIMATE_QOS,  # reliable: a lost piece would leave a gap in the path
}

RECORDING_DEPTH = 100

# rosbag2 writes an unset (infinite) QoS duration as the largest rmw_time_t.
_INFINITE = {'sec': 9223372036, 'nsec': 854775807}


def recording_qos(profile: QoSProfile) -> QoSProfile:
    """
    Return the subscription profile a recorder uses against publishers of `profile`.

    Same reliability and durability, so it matches and still gets latched samples, with a
    queue of at least RECORDING_DEPTH so bursts wait instead of being dropped.
    """
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=max(profile.depth, RECORDING_DEPTH),
        reliability=profile.reliability, durability=profile.durability)


def _duration_dict(duration: Duration) -> dict:
    nanoseconds = duration.nanoseconds
    if nanoseconds <= 0:
        return dict(_INFINITE)
    sec, nsec = divmod(nanoseconds, 10**9)
    return {'sec': sec, 'nsec': nsec}


def qos_to_rosbag2(profile: QoSProfile) -> dict:
    """
    Return `profile` as one entry of rosbag2's `offered_qos_profiles` (metadata version 9).

    `ros2 bag play` and rosbags read this to choose the QoS they replay a topic with.
    """
    return {
        'history': profile.history.name.lower(),
        'depth': int(profile.depth),
        'reliability': profile.reliability.name.lower(),
        'durability': profile.durability.name.lower(),
        'deadline': _duration_dict(profile.deadline),
        'lifespan': _duration_dict(profile.lifespan),
        'liveliness': profile.liveliness.name.lower(),
        'liveliness_lease_duration': _duration_dict(profile.liveliness_lease_duration),
        'avoid_ros_namespace_conventions': bool(profile.avoid_ros_namespace_conventions),
    }
