"""
A managed insertion device stuck in its first configure; from its second start, the real one.

The first process (the marker file NEEDLE_HANG_ONCE names does not exist yet) creates the
marker and blocks in on_configure: a node in the graph, its lifecycle services offered, that
never answers them. A later process runs the real insertion device.
"""

import faulthandler
import os
import signal
import sys
import time


def main() -> int:
    """Hang in the first configure, or run the insertion device."""
    marker = os.environ['NEEDLE_HANG_ONCE']
    if os.path.exists(marker):
        from needle_steering.ros.insertion_device_node import main as device
        return device()
    open(marker, 'w').close()
    faulthandler.register(signal.SIGUSR1, all_threads=True)  # as the nodes (node_main)
    import rclpy
    from rclpy.lifecycle import LifecycleNode

    class StuckDevice(LifecycleNode):
        def on_configure(self, state):
            while True:
                time.sleep(1.0)

    rclpy.init(args=sys.argv)
    rclpy.spin(StuckDevice('insertion_device'))
    return 0


if __name__ == '__main__':
    sys.exit(main())
