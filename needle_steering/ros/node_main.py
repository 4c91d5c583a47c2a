"""The jazzy-style main() shared by the four nodes, and their parameter helpers."""

import faulthandler
import signal
import sys
import time

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
import rclpy
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException

try:
    from rclpy.experimental import EventsExecutor
except ImportError:  # an older Jazzy rclpy than the wheels' 7.1.6
    EventsExecutor = None

from . import cdr, graph
from .conversions import message_type
from .matches import MatchReporter
from .qos import subscription_qos, TOPIC_QOS, TOPIC_TYPES
from ..core.scene import Scene, SceneError
from ..core.scene_yaml import load_scene

RELIABLE_SENSORS = 'reliable_sensors'  # parameter of every node (Endpoints)
SPIN_TIMEOUT_S = 0.1  # how soon a spin notices shutdown (SIGINT, SIGTERM)


class Endpoints:
    """
    Create a node's publishers and subscriptions as ros/graph.py declares them.

    Types and QoS come from qos.py; names are relative, so the node's namespace (`-r __ns:=`)
    moves every topic. A topic the node's NodeSpec does not list is refused: the table the
    orchestrator waits on is the node's own. What each endpoint has matched is reported on
    `needle/endpoint_matches` (ros/matches.py), for the orchestrator to wait on.
    """

    def __init__(self, node, name: str) -> None:
        """:param name: the node's name in ros/graph.py."""
        self._node = node
        self._spec = graph.SPECS[name]
        self._matches = MatchReporter(node, name)
        self._reliable_sensors = declare_reliable_sensors(node)

    def publisher(self, topic: str, **kwargs):
        """Return a publisher of `topic` (a name of ros/graph.py); kwargs go to rclpy."""
        if topic not in self._spec.publishes:
            raise ValueError(f'{self._spec.name} does not publish {topic} (ros/graph.py)')
        endpoint = self._node.create_publisher(message_type(TOPIC_TYPES[topic]),
                                               graph.relative(topic), TOPIC_QOS[topic],
                                               **kwargs)
        self._matches.add('pub', topic, endpoint)
        return endpoint

    def subscription(self, topic: str, callback, qos=None, **kwargs):
        """Return a subscription to `topic` with its QoS of qos.py (or `qos`)."""
        if topic not in self._spec.subscribes:
            raise ValueError(f'{self._spec.name} does not subscribe to {topic} (ros/graph.py)')
        if qos is None:
            qos = subscription_qos(topic, self._reliable_sensors)
        reader = cdr.READERS.get(TOPIC_TYPES[topic])
        if reader is not None and 'raw' not in kwargs:
            # The hot messages come as bytes and are read by ros/cdr.py (4-20x cheaper than
            # rclpy's conversion); the callback gets an object with the message's fields.
            callback = _reading(reader, callback)
            kwargs['raw'] = True
        endpoint = self._node.create_subscription(
            message_type(TOPIC_TYPES[topic]), graph.relative(topic), callback, qos, **kwargs)
        self._matches.add('sub', topic, endpoint)
        return endpoint

    def destroy(self) -> None:
        """Stop reporting matches (before the endpoints are destroyed)."""
        self._matches.destroy()


def _reading(reader, callback):
    """Return a raw subscription's callback: `callback(reader(data))`."""
    def on_data(data: bytes) -> None:
        callback(reader(data))
    return on_data


def declare_reliable_sensors(node) -> bool:
    """Declare `reliable_sensors` (read-only) if it is not yet; return its value."""
    if not node.has_parameter(RELIABLE_SENSORS):
        node.declare_parameter(RELIABLE_SENSORS, False, read_only(
            'subscribe to the tip poses reliable, as the orchestrator does in lockstep (a '
            'lost sample would hold the clock); false: best effort, which matches any '
            "tracker's publisher (qos.subscription_qos)"))
    return bool(node.get_parameter(RELIABLE_SENSORS).value)


def float_range(low: float, high: float) -> list[FloatingPointRange]:
    """Return a ParameterDescriptor's floating_point_range: [low, high], any step."""
    return [FloatingPointRange(from_value=low, to_value=high)]


def read_only(description: str, **kwargs) -> ParameterDescriptor:
    """
    Return the descriptor of a parameter read once, when the node starts or is configured.

    Read-only: `ros2 param set` (a SetParameters request) is refused rather than accepted
    without effect; the value comes from the command line or a parameters file.
    """
    return ParameterDescriptor(description=description, read_only=True, **kwargs)


def load_scene_file(path: str, world: str = '') -> tuple[str, Scene]:
    """
    Load the scene a node's `scene_file` names.

    :param world: a world preset overriding the scene's ('' for the scene's)
    :raises SceneError: the parameter is not set, the scene is malformed or the preset unknown
    """
    if not path:
        raise SceneError('scene_file', 'parameter not set: give the path of a scene YAML')
    return path, load_scene(path, world or None)


def declare_scene(node, description: str) -> tuple[str, Scene]:
    """
    Declare `scene_file` (read-only) and load the scene it names.

    :param description: what this node reads of the scene
    :returns: the path and the scene
    :raises SceneError: the parameter is not set, or the scene is malformed
    """
    path = node.declare_parameter('scene_file', '', read_only(description)).value
    return load_scene_file(path)


def declare_world(node) -> str:
    """Declare `world` (read-only): a world preset overriding the scene's ('' for none)."""
    return node.declare_parameter('world', '', read_only(
        'world preset overriding the scene\'s (ideal, clinical, hard; docs/world.md); '
        'empty: the scene\'s')).value


def declare_world_scene(node, description: str) -> tuple[str, Scene]:
    """
    Declare `scene_file` and `world` and load the whole scene (the truth nodes only).

    :returns: the path and the scene, its world preset overridden by `world` when set
    :raises SceneError: as declare_scene, or for an unknown preset (key path `world`)
    """
    path = node.declare_parameter('scene_file', '', read_only(description)).value
    return load_scene_file(path, declare_world(node))


def declare_preoperative_scene(node, description: str) -> Scene:
    """
    Declare `scene_file` and return the preoperative part of its scene (the controllers).

    No world, no motion, no tissue, the tracker's datasheet only (Scene.preoperative).
    """
    return declare_scene(node, description)[1].preoperative()


def declare_seed(node, description: str) -> int:
    """Declare `seed` (read-only, 0 .. 2^31 - 1; `description` says which stream it draws)."""
    return node.declare_parameter('seed', 0, read_only(
        description, integer_range=[IntegerRange(from_value=0, to_value=2**31 - 1, step=1)])
    ).value


def declare_delta(node, description: str) -> float:
    """Declare the interval `delta` [s] (read-only, 0.01 .. 60 s, default 1 s)."""
    return node.declare_parameter('delta', 1.0, read_only(
        description, floating_point_range=float_range(0.01, 60.0))).value


def spin(node) -> None:
    """
    Spin `node` until its context shuts down, on rclpy's events executor.

    It costs a node 30-40 % less CPU per message than rclpy.spin()'s wait-set executor (the
    whole closed loop of biopsy-3d-7-moving: 7.1x -> 10.1x real time, BENCHMARKS.md). Its bare
    spin() never returns on a signal, so it spins with a timeout (ros-from-pypi.md). Without
    it (an older rclpy) the default executor spins.
    """
    if EventsExecutor is None:
        rclpy.spin(node)
        return
    executor = EventsExecutor(context=node.context)
    executor.add_node(node)
    try:
        while node.context.ok():
            try:
                executor.spin_once(timeout_sec=SPIN_TIMEOUT_S)
            except RuntimeError:
                # Now and then, as SIGINT shuts the context down, the events executor fails
                # to hand a last event to Python ("Unable to convert call argument"): that is
                # the end of the spin, not an error of the node.
                if _shutting_down(node.context):
                    break
                raise
    finally:
        executor.shutdown()


def _shutting_down(context, grace_s: float = 0.5) -> bool:
    """Return whether `context` is shut down, or is within `grace_s` [s] (signal handler)."""
    deadline = time.monotonic() + grace_s
    while context.ok():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def run_node(node_class, name: str, args=None) -> int:
    """
    Init, spin `node_class(**{})` until shutdown, then destroy it and shut down.

    :returns: 0, or 2 after one error line (no traceback) on a bad parameter or scene
    """
    # SIGUSR1: every thread's Python stack into the log (a restart that never rejoins: respawn.py).
    faulthandler.register(signal.SIGUSR1, file=sys.stderr, all_threads=True)
    rclpy.init(args=args)
    node = None
    try:
        node = node_class()
        spin(node)
    except (SceneError, ParameterException) as exc:
        rclpy.logging.get_logger(name).error(f'cannot start: {exc}')
        return 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0
