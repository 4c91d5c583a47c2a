"""
The real insertion device, its configure NEEDLE_SLOW_CONFIGURE_S seconds slower.

Slow enough that the orchestrator's question of the state goes unanswered too: a node busy
configuring is waited for (not restarted, nor asked again).
"""

import os
import sys
import time

from needle_steering.ros.insertion_device_node import InsertionDeviceNode, NODE_NAME
from needle_steering.ros.node_main import run_node


class SlowDevice(InsertionDeviceNode):
    """The insertion device with a slow configure."""

    def on_configure(self, state):
        """Wait, then configure."""
        time.sleep(float(os.environ['NEEDLE_SLOW_CONFIGURE_S']))
        return super().on_configure(state)


if __name__ == '__main__':
    sys.exit(run_node(SlowDevice, NODE_NAME))
