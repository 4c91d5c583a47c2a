"""
The targeting error and the needle's path over time, from the simulation truth.

The report states the targeting error at each `target_reached` (contracts/topics.md: true tip
to true target, nearest messages). To watch it during a run (the Foxglove layout plots it),
the orchestrator's node publishes, for every true tip pose, the distance from the true tip to
the nearest target not reached yet, as geometry_msgs/Vector3Stamped:

    header.stamp  the true tip pose's stamp
    vector.x      distance [m] from the true tip to the nearest target not yet reached (at
                  the stamp of a target_reached event: that target's targeting error)
    vector.y      that target's index in scene order
    vector.z      how many targets were reached before this stamp

and `/sim/needle_path` (visualization_msgs/MarkerArray): the true tip's path, one LINE_STRIP
marker per PATH_SAMPLES tip poses (ns 'needle_path', ids 0, 1, ...; each joined to the one
before), so a viewer that keeps markers by id draws the whole path from small messages.

Both are world side (they read `/sim/...`); no controller subscribes to them. They are
recorded with the other topics, so a bag shows the same: the orchestrator's node writes them
into its bag itself (ClockDriverNode.publish_own) as it publishes them, as CDR bytes
(ros/cdr.py), instead of receiving its own 4 500 messages back through DDS.
"""

from __future__ import annotations

from collections.abc import Sequence
import json

from types import SimpleNamespace

import numpy as np

from . import cdr, graph

TOPIC = graph.TARGETING_ERROR
TYPE = 'geometry_msgs/msg/Vector3Stamped'
PATH_TOPIC = graph.NEEDLE_PATH
PATH_TYPE = 'visualization_msgs/msg/MarkerArray'
PATH_SAMPLES = 25  # tip poses per path marker (1 s at 25 Hz)
PATH_WIDTH = 0.0005  # [m]
_NS_PER_S = 10**9
_LINE_STRIP, _ADD = 4, 0  # visualization_msgs/Marker type and action


class TargetingMonitor:
    """Publish the true tip's distance to the nearest target not reached (a driver listener)."""

    TOPICS = (TOPIC, PATH_TOPIC)  # what it publishes (the driver records them itself)

    def __init__(self, node, target_names: Sequence[str]) -> None:
        """
        Create the publishers on `node` (the orchestrator's); call `on_message` per message.

        A node with `publish_own` (ClockDriverNode, with TOPIC and PATH_TOPIC self-written)
        records what it publishes itself; another node just publishes.
        """
        from geometry_msgs.msg import Vector3Stamped
        from rclpy.serialization import deserialize_message
        from std_msgs.msg import String
        from visualization_msgs.msg import MarkerArray

        from .graph import relative
        from .qos import TOPIC_QOS
        # The truth at every tracker period: read by ros/cdr.py (rclpy's conversion costs
        # this process, the recorder's, ~100 us a message); the events by rclpy.
        self._types = {'/sim/tip_pose': cdr.read_pose_stamped,
                       '/sim/targets': cdr.read_pose_array,
                       '/needle/events': lambda data: deserialize_message(data, String)}
        self._send = getattr(node, 'publish_own', None) or (
            lambda pub, _topic, data: pub.publish(data))
        self._names = list(target_names)
        self._reached: dict[int, int] = {}  # target index -> stamp reached [ns]
        self._targets: np.ndarray | None = None
        # Relative names: under the run's namespace, as the orchestrator's node is.
        self._pub = node.create_publisher(Vector3Stamped, relative(TOPIC), TOPIC_QOS[TOPIC])
        self._path_pub = node.create_publisher(MarkerArray, relative(PATH_TOPIC),
                                               TOPIC_QOS[PATH_TOPIC])
        self._path: list = []  # points of the open marker (the first: the last one's end)
        self._path_id = 0

    def on_message(self, topic: str, _log_ns: int, data: bytes) -> None:
        """Take a recorded message; publish after each true tip pose once targets are known."""
        read = self._types.get(topic)
        if read is None:
            return
        msg = read(data)
        if topic == '/needle/events':
            self._on_event(msg.data)
        elif topic == '/sim/targets':
            self._targets = np.array(msg.positions, dtype=float).reshape(-1, 3)
        else:
            self._extend_path(msg)
            if self._targets is not None and len(self._targets):
                self._publish(msg)

    def _on_event(self, text: str) -> None:
        try:
            event = json.loads(text)
        except ValueError:
            return
        if isinstance(event, dict) and event.get('event') == 'target_reached' and (
                event.get('target') in self._names):
            index = self._names.index(event['target'])
            self._reached.setdefault(index, round(float(event['stamp']) * _NS_PER_S))

    def _extend_path(self, tip) -> None:
        p = tip.pose.position
        self._path.append((p.x, p.y, p.z))
        if len(self._path) <= PATH_SAMPLES:
            return
        marker = SimpleNamespace(
            stamp_ns=_stamp_ns(tip), frame_id='world', ns='needle_path', id=self._path_id,
            type=_LINE_STRIP, action=_ADD, pose7=(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0),
            scale=(PATH_WIDTH, 0.0, 0.0), color=(1.0, 0.55, 0.0, 1.0), points=self._path,
            text='')
        self._send(self._path_pub, PATH_TOPIC, cdr.marker_array([marker]))
        self._path_id += 1
        self._path = [self._path[-1]]

    def _publish(self, tip) -> None:
        stamp_ns = _stamp_ns(tip)
        position = np.array([tip.pose.position.x, tip.pose.position.y, tip.pose.position.z])
        distances = np.linalg.norm(self._targets - position, axis=1)
        before = {k for k, t in self._reached.items() if t < stamp_ns}
        open_ = [k for k in range(len(distances)) if k not in before]
        if open_:
            nearest = min(open_, key=lambda k: distances[k])
            x, y = float(distances[nearest]), float(nearest)
        else:
            x, y = float('nan'), -1.0
        self._send(self._pub, TOPIC, cdr.vector3_stamped(stamp_ns, 'world',
                                                         (x, y, float(len(before)))))


def _stamp_ns(tip) -> int:
    return tip.header.stamp.sec * _NS_PER_S + tip.header.stamp.nanosec
