"""The jazzy-style main() shared by the four nodes."""

import rclpy
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException

from ..core.scene import SceneError


def run_node(node_class, name: str, args=None) -> int:
    """
    Init, spin `node_class(**{})` until shutdown, then destroy it and shut down.

    :returns: 0, or 2 after one error line (no traceback) on a bad parameter or scene
    """
    rclpy.init(args=args)
    node = None
    try:
        node = node_class()
        rclpy.spin(node)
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
