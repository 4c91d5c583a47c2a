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
recorded with the other topics, so a bag shows the same.
"""

from __future__ import annotations

from collections.abc import Sequence
import json

import numpy as np

from . import graph

TOPIC = graph.TARGETING_ERROR
TYPE = 'geometry_msgs/msg/Vector3Stamped'
PATH_TOPIC = graph.NEEDLE_PATH
PATH_TYPE = 'visualization_msgs/msg/MarkerArray'
PATH_SAMPLES = 25  # tip poses per path marker (1 s at 25 Hz)
PATH_WIDTH = 0.0005  # [m]
_NS_PER_S = 10**9


class TargetingMonitor:
    """Publish the true tip's distance to the nearest target not reached (a driver listener)."""

    def __init__(self, node, target_names: Sequence[str]) -> None:
        """Create the publisher on `node` (the orchestrator's); call `on_message` per message."""
        from geometry_msgs.msg import Vector3Stamped
        from rclpy.serialization import deserialize_message
        from std_msgs.msg import String
        from visualization_msgs.msg import MarkerArray

        from .graph import relative
        from .qos import TOPIC_QOS
        from builtin_interfaces.msg import Time

        from . import cdr
        # The truth at every tracker period: read by ros/cdr.py (rclpy's conversion costs
        # this process, the recorder's, ~100 us a message); the events by rclpy.
        self._types = {'/sim/tip_pose': cdr.read_pose_stamped,
                       '/sim/targets': cdr.read_pose_array,
                       '/needle/events': lambda data: deserialize_message(data, String)}
        self._time = Time
        self._msg = Vector3Stamped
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
            self._targets = np.array([[p.position.x, p.position.y, p.position.z]
                                      for p in msg.poses], dtype=float).reshape(-1, 3)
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
        from geometry_msgs.msg import Point
        from visualization_msgs.msg import Marker, MarkerArray
        p = tip.pose.position
        self._path.append(Point(x=p.x, y=p.y, z=p.z))
        if len(self._path) <= PATH_SAMPLES:
            return
        marker = Marker(ns='needle_path', id=self._path_id, type=Marker.LINE_STRIP,
                        action=Marker.ADD, points=self._path)
        marker.header.stamp = self._stamp(tip)
        marker.header.frame_id = 'world'
        marker.pose.orientation.w = 1.0
        marker.scale.x = PATH_WIDTH
        marker.color.r, marker.color.g, marker.color.b, marker.color.a = 1.0, 0.55, 0.0, 1.0
        self._path_pub.publish(MarkerArray(markers=[marker]))
        self._path_id += 1
        self._path = [self._path[-1]]

    def _stamp(self, tip):
        return self._time(sec=tip.header.stamp.sec, nanosec=tip.header.stamp.nanosec)

    def _publish(self, tip) -> None:
        stamp_ns = tip.header.stamp.sec * _NS_PER_S + tip.header.stamp.nanosec
        position = np.array([tip.pose.position.x, tip.pose.position.y, tip.pose.position.z])
        distances = np.linalg.norm(self._targets - position, axis=1)
        before = {k for k, t in self._reached.items() if t < stamp_ns}
        open_ = [k for k in range(len(distances)) if k not in before]
        out = self._msg()
        out.header.stamp = self._stamp(tip)
        out.header.frame_id = 'world'
        if open_:
            nearest = min(open_, key=lambda k: distances[k])
            out.vector.x, out.vector.y = float(distances[nearest]), float(nearest)
        else:
            out.vector.x, out.vector.y = float('nan'), -1.0
        out.vector.z = float(len(before))
        self._pub.publish(out)
