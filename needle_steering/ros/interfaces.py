"""
Interface type names and their rclpy message classes.

Apart from conversions.py, which needs numpy, scipy and the core: a process that only moves
serialized messages (replay, the recorders) imports this in milliseconds.
"""

import importlib


def message_type(type_name: str) -> type:
    """
    Return the rclpy message class of an interface type name.

    :param type_name: 'geometry_msgs/msg/PoseStamped' (bag form) or 'geometry_msgs/PoseStamped'
    """
    parts = type_name.split('/')
    if len(parts) == 2:
        parts = [parts[0], 'msg', parts[1]]
    if len(parts) != 3 or not all(parts):
        raise ValueError(f'not an interface type name: {type_name!r}')
    module = importlib.import_module(f'{parts[0]}.{parts[1]}')
    return getattr(module, parts[2])


def type_name(msg_type: type) -> str:
    """Return the bag form 'pkg/msg/Name' of an rclpy message class."""
    package, kind = msg_type.__module__.split('.')[:2]
    return f'{package}/{kind}/{msg_type.__name__}'
