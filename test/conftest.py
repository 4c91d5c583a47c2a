"""
Shared fixtures: an isolated ROS 2 graph per pytest process, contexts, spinning, polling.

The ROS 2 tests are part of the suite: when rclpy cannot be imported the session stops at
once with an error naming it (exit code 4), instead of skipping them and passing. Only
`make test-core` (NEEDLE_STEERING_CORE_ONLY=1, with `-m 'not ros'`) runs without it; it then
leaves out the modules that import ROS 2 at their top.
"""

import os
from pathlib import Path
import re
import threading
import time

import pytest

from needle_steering.rosenv import discovery_profile, PROFILES_VARIABLE

_DOMAIN_MARKER = 'NEEDLE_STEERING_TEST_DOMAIN_ID'
CORE_ONLY = 'NEEDLE_STEERING_CORE_ONLY'
_ROS_IMPORT = re.compile(r'^(from|import) (rclpy|needle_steering\.ros|\w+_msgs)\b', re.M)


def _rclpy_error() -> str:
    """Return why rclpy cannot be imported ('' when it can)."""
    try:
        import rclpy  # noqa: F401
    except Exception as exc:  # noqa: BLE001 - ImportError, or the rmw's shared library
        return f'{type(exc).__name__}: {exc}'
    return ''


_RCLPY_ERROR = _rclpy_error()


def pytest_configure(config):
    """Stop the session, naming the package, when rclpy is missing (unless core only)."""
    if _RCLPY_ERROR and os.environ.get(CORE_ONLY) != '1':
        raise pytest.UsageError(
            f'rclpy cannot be imported ({_RCLPY_ERROR}): the ROS 2 tests are part of '
            'make test. Install the ROS 2 wheels (make venv installs the ros extra: '
            'ros-jazzy-rclpy, ros-jazzy-common-interfaces, ros-jazzy-rmw-fastrtps-cpp) or '
            f'source a ROS 2 Jazzy; `make test-core` ({CORE_ONLY}=1) runs the core tests '
            'alone.')


def pytest_ignore_collect(collection_path, config):
    """Without rclpy (core only), leave out test modules that import ROS 2 at their top."""
    if not _RCLPY_ERROR or collection_path.suffix != '.py':
        return None
    text = Path(collection_path).read_text(encoding='utf8', errors='replace')
    return True if _ROS_IMPORT.search(text) else None


def _isolate_ros_graph() -> None:
    """
    Keep every node of this test run on loopback, in a domain of its own.

    The domain (100-199) comes from the pytest process id, so parallel runs rarely share one;
    node processes a test starts inherit it, and a pytest started by a test keeps its
    parent's domain (the marker variable) instead of picking a new one.
    """
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    os.environ[PROFILES_VARIABLE] = discovery_profile()  # the runs' discovery timing
    domain = os.environ.get(_DOMAIN_MARKER) or str(100 + os.getpid() % 100)
    os.environ[_DOMAIN_MARKER] = domain
    os.environ['ROS_DOMAIN_ID'] = domain


_isolate_ros_graph()


@pytest.fixture
def ros_context():
    """
    Yield an initialised, isolated rclpy Context.

    Shuts down even if the test fails.
    """
    import rclpy
    from rclpy.context import Context

    context = Context()
    rclpy.init(context=context)
    try:
        yield context
    finally:
        rclpy.try_shutdown(context=context)


@pytest.fixture
def spin(ros_context):
    """
    Return a function that spins the given nodes in a background thread.

    All nodes are destroyed at teardown, after the executor stopped. Single-threaded, as the
    node processes spin: rclpy's MultiThreadedExecutor slows down with every /clock message
    (a test stepping the clock 200 times took 84 s with it, 0.4 s without).
    """
    from rclpy.executors import SingleThreadedExecutor

    executor = SingleThreadedExecutor(context=ros_context)
    thread = threading.Thread(target=executor.spin, daemon=True)
    nodes = []

    def _spin(*new_nodes):
        for node in new_nodes:
            executor.add_node(node)
            nodes.append(node)
        if not thread.is_alive():
            thread.start()
        return executor

    try:
        yield _spin
    finally:
        executor.shutdown()
        if thread.is_alive():
            thread.join(timeout=5.0)
        for node in nodes:
            node.destroy_node()


@pytest.fixture
def wait_for():
    """
    Return a poller that waits until a predicate holds, or a timeout.

    Call it as `wait_for(predicate, timeout_s=5.0)`; it returns as soon as the predicate
    holds (True) or after the timeout (the predicate's last value). It replaces sleeps.
    """
    def _wait_for(predicate, timeout_s=5.0, period_s=0.01):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if predicate():
                return True
            time.sleep(period_s)
        return bool(predicate())

    return _wait_for


def _plain_field(value, kind):
    import numpy as np

    if kind == 'float':  # rclpy keeps the Python float it was given; the wire has float32
        return float(np.float32(value))
    if kind == 'octet':  # rclpy holds a byte as bytes of length 1, rosbags as an int
        return value[0]
    return _plain(value)


def _plain(value):
    """Return a message's content as nested dicts and lists of Python scalars."""
    import array
    import dataclasses

    import numpy as np

    if hasattr(value, 'get_fields_and_field_types'):  # an rclpy message
        return {name: _plain_field(getattr(value, name), kind)
                for name, kind in value.get_fields_and_field_types().items()}
    if dataclasses.is_dataclass(value) and not isinstance(value, type):  # a rosbags message
        # Its dataclass also lists __msgtype__ and the constants (upper case, ROS 2 style).
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)
                if f.name != '__msgtype__' and not f.name.isupper()}
    if isinstance(value, (list, tuple, array.array, np.ndarray, bytes)):
        return [_plain(item) for item in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


@pytest.fixture
def msg_fields():
    """
    Return a function giving a message's fields as plain nested dicts and lists.

    It takes rclpy messages and rosbags message objects alike, so a message read back from a
    bag compares equal to the one published (compare decoded fields, never CDR bytes).
    """
    return _plain
