"""
The targeting error over time, from the simulation truth: `/sim/targeting_error`.

The report states the targeting error at each `target_reached` (contracts/topics.md: true tip
to true target, nearest messages). To watch it during a run (the Foxglove layout plots it),
the orchestrator's node publishes, for every true tip pose, the distance from the true tip to
the nearest target not reached yet, as geometry_msgs/Vector3Stamped:

    header.stamp  the true tip pose's stamp
    vector.x      distance [m] from the true tip to the nearest target not yet reached (at
                  the stamp of a target_reached event: that target's targeting error)
    vector.y      that target's index in scene order
    vector.z      how many targets were reached before this stamp

It is world side (it reads `/sim/...`); no controller subscribes to it. It is recorded with
the other topics, so a bag plots the same.
"""

from __future__ import annotations

from collections.abc import Sequence
import json

import numpy as np

TOPIC = '/sim/targeting_error'
TYPE = 'geometry_msgs/msg/Vector3Stamped'
_NS_PER_S = 10**9


class TargetingMonitor:
    """Publish the true tip's distance to the nearest target not reached (a driver listener)."""

    def __init__(self, node, target_names: Sequence[str]) -> None:
        """Create the publisher on `node` (the orchestrator's); call `on_message` per message."""
        from geometry_msgs.msg import PoseArray, PoseStamped, Vector3Stamped
        from rclpy.serialization import deserialize_message
        from std_msgs.msg import String

        from .qos import TOPIC_QOS
        self._types = {'/sim/tip_pose': PoseStamped, '/sim/targets': PoseArray,
                       '/needle/events': String}
        self._deserialize = deserialize_message
        self._msg = Vector3Stamped
        self._names = list(target_names)
        self._reached: dict[int, int] = {}  # target index -> stamp reached [ns]
        self._targets: np.ndarray | None = None
        self._pub = node.create_publisher(Vector3Stamped, TOPIC, TOPIC_QOS[TOPIC])

    def on_message(self, topic: str, _log_ns: int, data: bytes) -> None:
        """Take a recorded message; publish after each true tip pose once targets are known."""
        kind = self._types.get(topic)
        if kind is None:
            return
        msg = self._deserialize(data, kind)
        if topic == '/needle/events':
            self._on_event(msg.data)
        elif topic == '/sim/targets':
            self._targets = np.array([[p.position.x, p.position.y, p.position.z]
                                      for p in msg.poses], dtype=float).reshape(-1, 3)
        elif self._targets is not None and len(self._targets):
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

    def _publish(self, tip) -> None:
        stamp_ns = tip.header.stamp.sec * _NS_PER_S + tip.header.stamp.nanosec
        position = np.array([tip.pose.position.x, tip.pose.position.y, tip.pose.position.z])
        distances = np.linalg.norm(self._targets - position, axis=1)
        before = {k for k, t in self._reached.items() if t < stamp_ns}
        open_ = [k for k in range(len(distances)) if k not in before]
        out = self._msg()
        out.header.stamp = tip.header.stamp
        out.header.frame_id = 'world'
        if open_:
            nearest = min(open_, key=lambda k: distances[k])
            out.vector.x, out.vector.y = float(distances[nearest]), float(nearest)
        else:
            out.vector.x, out.vector.y = float('nan'), -1.0
        out.vector.z = float(len(before))
        self._pub.publish(out)
