"""
The closed loop's node graph (thesis Fig. 5.1), declared once: every node's endpoints.

Each node creates its publishers and subscriptions from its NodeSpec here
(node_main.create_endpoints, types and QoS from qos.py); the orchestrator starts the nodes,
waits for these endpoints and gates its clock on them, reading the same table. Topics are
named as docs/topics.md names them under the root namespace ('/needle/tip_pose'); nodes
create them relative ('needle/tip_pose'), so `run --namespace NS` puts all of them under /NS.
No rclpy here: the orchestrator reads this table before any ROS import.
"""

from __future__ import annotations

from dataclasses import dataclass

# Topics of docs/topics.md and the project's own.
TIP_POSE = '/needle/tip_pose'
TARGETS = '/needle/targets'
OBSTACLES = '/needle/obstacles'
PLAN = '/needle/plan'
EVENTS = '/needle/events'
SIM_TIP_POSE = '/sim/tip_pose'
SIM_TARGETS = '/sim/targets'
CLOCK = '/clock'
DIAGNOSTICS = '/diagnostics'
COMMAND = '/needle/command'
ENTRY_AIM = '/needle/entry_aim'
PLAN_MARKERS = '/needle/plan_markers'
KAPPA = '/needle/kappa_max'
# The duty-cycle relation the estimator has learnt (geometry_msgs/Vector3Stamped: x = the
# power p of kappa_max (1 - alpha)^p, y = its std, z = the fits it rests on), published at
# every boundary just before kappa_max, with the same stamp.
DUTY = '/needle/duty_cycle'
JOINT_STATES = '/needle/joint_states'
SCENE = '/sim/scene'
# The tracker's progress (sensor_msgs/TimeReference): header.stamp the sample time it has
# processed, time_ref the stamp of the newest sample it has delivered by then (latency and
# dropouts: conversions.tracker_status_to_msg).
TRACKER_STATUS = '/needle/tracker_status'
# The managed device's lifecycle transitions (rclpy publishes them as ~/transition_event).
DEVICE_TRANSITIONS = '/insertion_device/transition_event'
# The device's receipt of each command (std_msgs/Header: stamp the command's interval start,
# frame_id what it did with it: queued, late, rejected, inactive). The clock waits for it
# before it enters the interval: the recorder's copy of a command says nothing of when the
# device got its own (a command a soak run's device got after its interval began was refused
# as late and the run went another way, with no stall).
COMMAND_RECEIVED = '/needle/command_received'
# The replanner's start of each update (std_msgs/Header: stamp the boundary, frame_id
# 'world'), published once it has every measurement of that boundary and before it plans. In
# lockstep the world may then go on through the interval while it plans: its command is due
# only at the next boundary (orchestrator.py, the early step).
UPDATE_STARTED = '/needle/update_started'
# The truth's targeting error and needle path for the live view, published by the
# orchestrator's own node (ros/targeting_monitor.py; world side, no controller reads them).
TARGETING_ERROR = '/sim/targeting_error'
NEEDLE_PATH = '/sim/needle_path'
# What each node's own endpoints have matched (diagnostic_msgs/DiagnosticArray, one status
# named after the node; ros/matches.py): the orchestrator starts the clock only once every
# pair of this table has matched on both sides. Not recorded.
ENDPOINT_MATCHES = '/needle/endpoint_matches'


@dataclass(frozen=True)
class Gate:
    """
    A topic a node publishes at every tick of its timer, which the clock waits for.

    The message of tick t is stamped t (or t + delta with `ahead`): once its stamp has been
    seen, the node has handled time t, and the clock may go on.

    :ivar topic: the topic
    :ivar period: where the tick period comes from: 'tracking' (1 / the scene's tracking
        rate), 'delta' (the replanning interval) or the name of one of the node's parameters
    :ivar default_s: that parameter's default [s], when the parameters file does not set it
        (0: the tracking period)
    :ivar catches_up: the node publishes every tick up to the clock's time, also when the
        clock stepped over some (the insertion device does), so its period need not divide
        the clock step
    :ivar at_zero: the node has a tick at t = 0 (else its first is at one period)
    :ivar ahead: the message of tick t is stamped t + delta (the replanner's command for the
        interval after next)
    """

    topic: str
    period: str
    default_s: float = 0.0
    catches_up: bool = False
    at_zero: bool = True
    ahead: bool = False


@dataclass(frozen=True)
class NodeSpec:
    """
    One node process of the closed loop and its endpoints.

    :ivar name: ROS node name, also the console script (`ros2 run needle_steering NAME`)
    :ivar module: what `python -m` runs (or a script path ending in .py)
    :ivar publishes: topics it publishes (all present before the clock starts)
    :ivar subscribes: topics it subscribes to (besides /clock)
    :ivar gate: its timer's topic, which the clock waits for at every tick; None for a node
        that only reacts to messages
    :ivar managed: a lifecycle node: the orchestrator configures and activates it before
        the clock starts (its transition events are recorded)
    """

    name: str
    module: str
    publishes: tuple[str, ...]
    subscribes: tuple[str, ...]
    gate: Gate | None = None
    managed: bool = False


NODE_SPECS = (
    NodeSpec('insertion_device', 'needle_steering.ros.insertion_device_node',
             publishes=(SIM_TIP_POSE, SIM_TARGETS, SCENE, JOINT_STATES, EVENTS, DIAGNOSTICS,
                        COMMAND_RECEIVED),
             subscribes=(COMMAND, ENTRY_AIM),
             gate=Gate(SIM_TIP_POSE, 'publish_period', 0.0, catches_up=True), managed=True),
    # Its gate is its status, not its samples: with latency or dropouts (docs/world.md) a
    # tick need not publish the sample of that tick.
    NodeSpec('ultrasound_tracker', 'needle_steering.ros.ultrasound_tracker_node',
             publishes=(TIP_POSE, TARGETS, OBSTACLES, TRACKER_STATUS, DIAGNOSTICS),
             subscribes=(SIM_TIP_POSE, SIM_TARGETS),
             gate=Gate(TRACKER_STATUS, 'tracking', catches_up=True)),
    NodeSpec('curvature_estimator', 'needle_steering.ros.curvature_estimator_node',
             publishes=(KAPPA, DUTY, DIAGNOSTICS),
             subscribes=(TIP_POSE, JOINT_STATES, TRACKER_STATUS),
             gate=Gate(KAPPA, 'delta', at_zero=False)),
    NodeSpec('replanner', 'needle_steering.ros.replanner_node',
             publishes=(COMMAND, ENTRY_AIM, PLAN, PLAN_MARKERS, EVENTS, DIAGNOSTICS,
                        UPDATE_STARTED),
             subscribes=(TIP_POSE, TARGETS, OBSTACLES, KAPPA, DUTY, JOINT_STATES,
                         TRACKER_STATUS),
             gate=Gate(COMMAND, 'delta', ahead=True)),
)

NODE_NAMES = tuple(spec.name for spec in NODE_SPECS)
# The simulated hardware, the world side: only these get the `world` parameter.
TRUTH_NODES = ('insertion_device', 'ultrasound_tracker')
SPECS = {spec.name: spec for spec in NODE_SPECS}


def relative(topic: str) -> str:
    """Return the name a node creates a topic under: relative, except the global /clock."""
    return topic if topic == CLOCK else topic.lstrip('/')


def expected_matches(spec: NodeSpec, specs: tuple[NodeSpec, ...] | list[NodeSpec],
                     recorded: set[str] | frozenset[str]) -> dict[tuple[str, str], int]:
    """
    Return what each endpoint of `spec` matches once the run's graph is complete.

    ('pub', topic): the subscriptions of the topic among `specs`, plus the recorder's when the
    topic is recorded; ('sub', topic): its publishers among `specs`.
    """
    out = {}
    for topic in spec.publishes:
        out[('pub', topic)] = (sum(topic in other.subscribes for other in specs)
                               + int(topic in recorded))
    for topic in spec.subscribes:
        out[('sub', topic)] = sum(topic in other.publishes for other in specs)
    return out
