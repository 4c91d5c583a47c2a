"""
QoS profiles of the closed-loop topics, chosen once here (style guide E7).

Publishers and subscriptions of a topic both take `TOPIC_QOS[topic]`, so every pair matches.
The recorder subscribes with `recording_qos`: the same reliability and durability (a
transient-local subscription still gets the latched plan, obstacles and events when it starts
late) with a deeper queue.
"""

from rclpy.duration import Duration
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from . import graph

# Sensor data at 25 Hz, as a sensor publishes it: best effort (a lost one is replaced 40 ms
# later), but with a queue of 2 s of samples: the estimator fits every sample of an interval,
# and at 10x simulated speed a replanner busy planning for 100 ms would otherwise drop the 25
# samples that arrive meanwhile.
SENSOR_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=50,
    reliability=ReliabilityPolicy.BEST_EFFORT, durability=DurabilityPolicy.VOLATILE)

# The tip poses of the closed loop (tracked and true): published reliable, same queue. In
# lockstep the clock waits for every sample: one lost to best effort (Fast DDS drops under
# load) held it until the stall timeout, then the run went another way (the soak's stalls,
# BENCHMARKS.md). A reliable publisher still matches a best-effort subscriber; the nodes
# subscribe best effort too (any tracker matches them) unless `reliable_sensors` is set, as
# the orchestrator sets it (node_main.Endpoints).
TIP_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=50,
    reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)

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

# The tracker's status: every one counts, and one published before a controller matched (the
# first ticks) must still reach it.
STATUS_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=25,
    reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)

# Joint states: reliable, since the replanner and the estimator take from them whether and how
# far a motion ran (a lost one would read as a motion that did not happen); the device
# publishes one at each change of the joint velocities (about 10 per interval). Transient
# local: a subscriber that matches late (discovery takes up to seconds) still gets the last
# 100 readings instead of fitting its first intervals without them.
JOINT_STATE_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=100,
    reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)

# rcl_lifecycle's transition_event publisher: reliable, volatile, keep last 10.
TRANSITION_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=10,
    reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)

# Topics the project adds to the contract of docs/topics.md (names: ros/graph.py).
COMMAND_TOPIC = graph.COMMAND
PLAN_MARKERS_TOPIC = graph.PLAN_MARKERS
KAPPA_TOPIC = graph.KAPPA
DUTY_TOPIC = graph.DUTY
JOINT_STATES_TOPIC = graph.JOINT_STATES
SCENE_TOPIC = graph.SCENE
ENTRY_AIM_TOPIC = graph.ENTRY_AIM
TRACKER_STATUS_TOPIC = graph.TRACKER_STATUS
TARGETING_ERROR_TOPIC = graph.TARGETING_ERROR  # ros/targeting_monitor.py (the orchestrator)
NEEDLE_PATH_TOPIC = graph.NEEDLE_PATH  # ros/targeting_monitor.py (the orchestrator)

# Every topic of docs/topics.md (plus the project's own) and its interface type, by the name it
# has under the root namespace (under --namespace NS each is /NS/...).
TOPIC_TYPES = {
    graph.TIP_POSE: 'geometry_msgs/msg/PoseStamped',
    graph.TARGETS: 'geometry_msgs/msg/PoseArray',
    graph.OBSTACLES: 'visualization_msgs/msg/MarkerArray',
    graph.PLAN: 'nav_msgs/msg/Path',
    graph.EVENTS: 'std_msgs/msg/String',
    graph.SIM_TIP_POSE: 'geometry_msgs/msg/PoseStamped',
    graph.SIM_TARGETS: 'geometry_msgs/msg/PoseArray',
    graph.CLOCK: 'rosgraph_msgs/msg/Clock',
    graph.DIAGNOSTICS: 'diagnostic_msgs/msg/DiagnosticArray',
    graph.COMMAND: 'trajectory_msgs/msg/JointTrajectory',
    graph.ENTRY_AIM: 'geometry_msgs/msg/PoseStamped',
    graph.PLAN_MARKERS: 'visualization_msgs/msg/MarkerArray',
    graph.KAPPA: 'geometry_msgs/msg/Vector3Stamped',
    graph.DUTY: 'geometry_msgs/msg/Vector3Stamped',
    graph.JOINT_STATES: 'sensor_msgs/msg/JointState',
    graph.SCENE: 'std_msgs/msg/String',
    graph.TRACKER_STATUS: 'sensor_msgs/msg/TimeReference',
    graph.DEVICE_TRANSITIONS: 'lifecycle_msgs/msg/TransitionEvent',
    graph.COMMAND_RECEIVED: 'std_msgs/msg/Header',
    graph.UPDATE_STARTED: 'std_msgs/msg/Header',
    graph.TARGETING_ERROR: 'geometry_msgs/msg/Vector3Stamped',
    graph.NEEDLE_PATH: 'visualization_msgs/msg/MarkerArray',
}

TOPIC_QOS = {
    graph.TIP_POSE: TIP_QOS,
    graph.TARGETS: LATCHED_QOS,
    graph.OBSTACLES: LATCHED_QOS,
    graph.PLAN: LATCHED_QOS,
    graph.EVENTS: EVENT_QOS,
    graph.SIM_TIP_POSE: TIP_QOS,
    graph.SIM_TARGETS: LATCHED_QOS,
    graph.CLOCK: CLOCK_QOS,
    graph.DIAGNOSTICS: DIAGNOSTICS_QOS,
    graph.COMMAND: COMMAND_QOS,
    # The entry aim is a command as well: reliable, never dropped.
    graph.ENTRY_AIM: COMMAND_QOS,
    graph.PLAN_MARKERS: LATCHED_QOS,
    graph.KAPPA: ESTIMATE_QOS,
    graph.DUTY: ESTIMATE_QOS,
    graph.JOINT_STATES: JOINT_STATE_QOS,
    graph.SCENE: LATCHED_QOS,
    graph.TRACKER_STATUS: STATUS_QOS,
    graph.DEVICE_TRANSITIONS: TRANSITION_QOS,
    graph.COMMAND_RECEIVED: COMMAND_QOS,
    graph.UPDATE_STARTED: COMMAND_QOS,
    graph.TARGETING_ERROR: SENSOR_QOS,
    graph.NEEDLE_PATH: ESTIMATE_QOS,  # reliable: a lost piece would leave a gap in the path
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


def subscription_qos(topic: str, reliable_sensors: bool) -> QoSProfile:
    """
    Return the profile a node subscribes to `topic` with.

    TOPIC_QOS's, except for the tip poses without `reliable_sensors`: best effort, which
    matches a sensor's best-effort publisher as well as the suite's reliable one.
    """
    profile = TOPIC_QOS[topic]
    if profile is TIP_QOS and not reliable_sensors:
        return SENSOR_QOS
    return profile
