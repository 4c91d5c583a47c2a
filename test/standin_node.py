"""
A stand-in for any node of the closed loop, for orchestrator tests.

Started by the orchestrator as `--node NAME=test/standin_node.py`: it learns which node it is
from the node name remap (`-r __node:=NAME`) and offers exactly the endpoints of that node's
orchestrator.NodeSpec. Its timer publishes the node's gate topic every period stamped with the
tick (every tick up to the clock, from 0 when its gate has a tick there); latched topics go out
once. The replanner stand-in publishes procedure_started at t = 0, then reaches the scene's
targets one per interval, then procedure_done.
Parameters: `die_at` [s] (SIGKILL itself at that simulated time; not when restarted with
`resume`), `deadline_misses` (what the replanner stand-in reports in /diagnostics),
`silent_from`/`silent_to` [s] (no gate messages in between), `skip_endpoint` (a topic of the
spec it does not offer), `hang_once` (a file: a stand-in restarted with `resume` that finds none
creates it, then hangs before it offers any endpoint, as a restarted process that never
rejoins). It prints its environment on its first line (the tests read the node log).
"""

import faulthandler
import os
import signal
import sys
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped
import numpy as np
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from std_msgs.msg import String

from needle_steering.core.kinematics import make_pose
from needle_steering.core.scene_yaml import load_scene
from needle_steering.ros.graph import NODE_SPECS
from needle_steering.run_plan import timer_plan
from needle_steering.ros import conversions as conv
from needle_steering.ros.qos import TOPIC_QOS, TOPIC_TYPES


class StandInNode(Node):
    """Offer one spec's endpoints and publish plausible messages on simulated time."""

    def __init__(self) -> None:
        """Create the endpoints of the spec named by the node name remap."""
        super().__init__('standin')
        self.spec = next(s for s in NODE_SPECS if s.name == self.get_name())
        scene_file = self.declare_parameter('scene_file', '').value
        self.declare_parameter('seed', 0)
        self.declare_parameter('strategy', 'multi')
        self._delta = self.declare_parameter('delta', 1.0).value
        self._die_at = self.declare_parameter('die_at', -1.0).value
        # A stand-in tracker restarted by the orchestrator (respawn.py) does not die again.
        if self.declare_parameter('resume', False).value:
            self._die_at = -1.0
            hang_once = self.declare_parameter('hang_once', '').value
            if hang_once and not os.path.exists(hang_once):
                open(hang_once, 'w').close()
                while True:  # until the orchestrator kills it
                    time.sleep(1.0)
        self._misses = self.declare_parameter('deadline_misses', 0).value
        self._silent = (self.declare_parameter('silent_from', -1.0).value,
                        self.declare_parameter('silent_to', -1.0).value)
        self._scene_text = open(scene_file, encoding='utf8').read()
        self.scene = load_scene(scene_file)
        skip = self.declare_parameter('skip_endpoint', '').value
        self.pubs = {topic: self.create_publisher(conv.message_type(TOPIC_TYPES[topic]), topic,
                                                  TOPIC_QOS[topic])
                     for topic in self.spec.publishes if topic != skip}
        self.subs = [self.create_subscription(conv.message_type(TOPIC_TYPES[topic]), topic,
                                              lambda msg: None, TOPIC_QOS[topic])
                     for topic in self.spec.subscribes if topic != skip]
        params = {'/**': {'ros__parameters': {
            'publish_period': self.declare_parameter('publish_period', 0.0).value}}}
        plan = timer_plan(self.scene, params, self._delta, NODE_SPECS)
        self._latched_sent = False
        self._ticks = 0
        self._period_ns = plan.gate_periods_ns[self.spec.gate.topic]
        self._next_tick_ns = 0 if self.spec.gate.at_zero else self._period_ns
        self._ahead_ns = plan.gate_ahead_ns.get(self.spec.gate.topic, 0)
        self.create_timer(plan.first_step_ns / 1e9, self._on_gate_tick)  # the finest step
        self.create_timer(1.0, self._on_diagnostics)

    def _now(self) -> float:
        return self.get_clock().now().nanoseconds / 1e9

    def _check_death(self) -> None:
        if self._die_at >= 0.0 and self._now() >= self._die_at:
            os.kill(os.getpid(), signal.SIGKILL)
        if not self._latched_sent:
            self._latched_sent = True
            stamp = self.get_clock().now()
            targets = conv.positions_to_pose_array(self.scene.target_positions(0.0), stamp)
            for topic in ('/sim/targets', '/needle/targets'):
                if topic in self.pubs:
                    self.pubs[topic].publish(targets)
            if '/sim/scene' in self.pubs:
                self.pubs['/sim/scene'].publish(String(data=self._scene_text))
            if '/needle/obstacles' in self.pubs:
                self.pubs['/needle/obstacles'].publish(
                    conv.obstacles_to_markers(self.scene.obstacles, stamp))

    def _on_gate_tick(self) -> None:
        self._check_death()
        now_ns = self.get_clock().now().nanoseconds
        while self._next_tick_ns <= now_ns:  # every tick up to now, as the real nodes
            self._tick(self._next_tick_ns)
            self._next_tick_ns += self._period_ns

    def _tick(self, tick_ns: int) -> None:
        t = tick_ns / 1e9
        if self._silent[0] <= t < self._silent[1]:
            return
        if self.spec.name == 'replanner':
            self._on_interval(t)  # its events before its command, as the real replanner
        stamp = conv.nanoseconds_to_stamp(tick_ns + self._ahead_ns)
        topic = self.spec.gate.topic
        if topic != '/needle/tip_pose' and '/needle/tip_pose' in self.pubs:
            # The tracker's gate is its status (docs/world.md); its samples go out before it.
            position = self.scene.entry_position + np.array([0.0, 0.0, 1e-3 * t])
            self.pubs['/needle/tip_pose'].publish(
                conv.pose_to_msg(make_pose(np.eye(3), position), stamp))
        if '/needle/joint_states' in self.pubs:
            joints = conv.joint_state_to_msg(1e-3 * t, 0.0, stamp)
            self.pubs['/needle/joint_states'].publish(joints)
        msg = conv.message_type(TOPIC_TYPES[topic])()
        if isinstance(msg, PoseStamped):
            position = self.scene.entry_position + np.array([0.0, 0.0, 1e-3 * t])
            msg = conv.pose_to_msg(make_pose(np.eye(3), position), stamp)
        msg.header.stamp = stamp
        self.pubs[topic].publish(msg)  # the gate last: once it is seen, the tick is out

    def _on_interval(self, t: float) -> None:
        self._ticks += 1
        names = self.scene.target_names()
        if self._ticks == 1:
            event = {'event': 'procedure_started', 'stamp': t, 'scene': self.scene.name}
        elif self._ticks - 2 < len(names):
            event = {'event': 'target_reached', 'target': names[self._ticks - 2], 'stamp': t}
        elif self._ticks - 2 == len(names):
            event = {'event': 'procedure_done', 'stamp': t}
        else:
            return
        self.pubs['/needle/events'].publish(conv.event_to_msg(event))

    def _on_diagnostics(self) -> None:
        status = DiagnosticStatus(name=self.get_name(), message='stand-in')
        status.values = [KeyValue(key='deadline_misses', value=str(self._misses))]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self.pubs['/diagnostics'].publish(msg)


def main() -> None:
    """Print the environment, then spin until SIGINT."""
    print('env ' + ' '.join(f'{key}={os.environ.get(key, "")}' for key in (
        'ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE', 'AMENT_PREFIX_PATH')), flush=True)
    faulthandler.register(signal.SIGUSR1, all_threads=True)  # as the nodes (node_main.run_node)
    rclpy.init(args=sys.argv)
    node = StandInNode()
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    main()
