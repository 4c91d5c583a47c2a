"""
The ROS 2 environment of the graphs `run` and `replay` start: domain, discovery, namespace.

Also rclpy's initialisation, with a failure reported as the run's own.

Every graph is on loopback discovery and a private domain id unless told otherwise; the
variables are set here for the orchestrator's own process and for the node processes it
starts, never left to the caller's shell. rclpy is imported only where a context is made.
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping
import contextlib
import os
import re
import sys

from .cmdline import config_file, int_arg, RunFailure

DISCOVERY_RANGES = ('LOCALHOST', 'SUBNET', 'SYSTEM_DEFAULT', 'OFF')
DOMAIN_ID_MAX = 232            # largest domain id Fast DDS accepts
CLOCK_TOPIC = '/clock'
# Fast DDS 2.x reads its default participant profile from here (config/fastdds.xml).
PROFILES_VARIABLE = 'FASTRTPS_DEFAULT_PROFILES_FILE'

# A ROS 2 namespace token: a letter or underscore, then letters, digits, underscores.
_TOKEN = re.compile(r'[A-Za-z_][A-Za-z0-9_]*')


def init_ros(context, domain_id: int) -> None:
    """
    Initialise an rclpy context; a failure (rmw, discovery or security settings) is RunFailure.

    With ROS_SECURITY_STRATEGY=Enforce, for one, a process without valid keys cannot start.
    """
    import rclpy
    try:
        rclpy.init(context=context, domain_id=domain_id)
    except Exception as exc:  # noqa: BLE001 - rclpy's RCLError lives in a private module
        raise RunFailure(f'cannot start ROS 2: {" ".join(str(exc).split())}') from None


def choose_domain_id(pid: int | None = None, caller: str | None = None) -> int:
    """
    Return a private ROS domain id for a run: from the process id, never the caller's own.

    1..99: apart from the tests' 100-199 (test/conftest.py) and below the ids that can clash
    with ephemeral ports on Linux.
    """
    pid = os.getpid() if pid is None else pid
    caller_id = os.environ.get('ROS_DOMAIN_ID', '0') if caller is None else caller
    domain = 1 + pid % 99
    if str(domain) == str(caller_id).strip():
        domain = 1 + domain % 99
    return domain


def network_environment(discovery_range: str = 'LOCALHOST',
                        static_peers: str = '') -> dict[str, str | None]:
    """
    Return the discovery variables of the graph (None: unset).

    The Fast DDS profile is the caller's own if they set one, else config/fastdds.xml.

    An inherited ROS_STATIC_PEERS is dropped unless given here: static peers are contacted
    whatever the discovery range, so they would take a LOCALHOST graph off the machine.
    """
    return {'ROS_AUTOMATIC_DISCOVERY_RANGE': discovery_range,
            'ROS_STATIC_PEERS': static_peers or None,
            PROFILES_VARIABLE: discovery_profile()}


def discovery_profile() -> str:
    """Return the Fast DDS profile of a graph: the caller's own if set, else config/fastdds.xml."""
    return os.environ.get(PROFILES_VARIABLE) or str(config_file('fastdds.xml'))


def child_environment(domain_id: int, discovery_range: str = 'LOCALHOST',
                      base: Mapping[str, str] | None = None,
                      static_peers: str = '') -> dict[str, str]:
    """
    Return the environment of a node process.

    Loopback discovery (unless told otherwise), no static peers (unless given), the run's
    domain id, AMENT_PREFIX_PATH (the venv prefix when unset: the PyPI wheels do not set it),
    unbuffered output for the logs.
    """
    env = dict(os.environ if base is None else base)
    for key, value in network_environment(discovery_range, static_peers).items():
        if value is None:
            env.pop(key, None)
        else:
            env[key] = value
    env['ROS_DOMAIN_ID'] = str(int(domain_id))
    env.setdefault('AMENT_PREFIX_PATH', sys.prefix)
    env['PYTHONUNBUFFERED'] = '1'
    return env


@contextlib.contextmanager
def environment(values: Mapping[str, str | None]):
    """Set (None: unset) variables for the block (rmw reads them at init), then restore them."""
    saved = {key: os.environ.get(key) for key in values}
    for key, value in values.items():
        if value is None:
            os.environ.pop(key, None)
        else:
            os.environ[key] = value
    try:
        yield
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


# --- Namespaces ---------------------------------------------------------------------------------

def namespace_arg(text: str) -> str:
    """
    Argparse type of --namespace: a ROS 2 namespace, returned absolute ('rig1' -> '/rig1').

    '' and '/' are the root namespace (returned as '/'). Tokens as ROS 2 names have them.
    """
    tokens = [t for t in text.strip().split('/') if t]
    if text.strip() not in ('', '/') and (not tokens or '//' in text.strip('/')):
        raise argparse.ArgumentTypeError(f'not a ROS 2 namespace: {text!r}')
    for token in tokens:
        if not _TOKEN.fullmatch(token):
            raise argparse.ArgumentTypeError(
                f'not a ROS 2 namespace: {text!r} ({token!r}: letters, digits and '
                'underscores, not starting with a digit)')
    return '/' + '/'.join(tokens)


def qualify(topic: str, namespace: str = '/') -> str:
    """
    Return the fully qualified name of a topic of the closed loop under `namespace`.

    The project's topics are relative ('needle/tip_pose'; the contract's '/needle/tip_pose'
    under the root namespace). An absolute name is taken as the contract's name and moved
    under the namespace as well; /clock is the graph's clock (clock_topic).
    """
    if topic == CLOCK_TOPIC:
        return clock_topic(namespace)
    relative = topic.lstrip('/')
    base = namespace.rstrip('/')
    return f'{base}/{relative}'


def clock_topic(namespace: str = '/') -> str:
    """
    Return the simulated clock of a graph: /clock, or /NS/clock for a namespaced one.

    Two lockstep runs on one domain cannot share /clock (each node would see the other run's
    time jump back and forth), so a namespaced run remaps its nodes' /clock to its own.
    """
    base = namespace.rstrip('/')
    return f'{base}{CLOCK_TOPIC}' if base else CLOCK_TOPIC


def strip_namespace(topic: str, namespace: str = '/') -> str:
    """Return a qualified topic as the contract names it ('/rig1/needle/x' -> '/needle/x')."""
    base = namespace.rstrip('/')
    if base and topic.startswith(base + '/'):
        return topic[len(base):]
    return topic


def add_network_arguments(parser: argparse.ArgumentParser) -> None:
    """Add --domain-id, --discovery-range, --static-peers and --namespace (run, replay)."""
    parser.add_argument('--domain-id', type=int_arg(0, DOMAIN_ID_MAX), metavar='N',
                        help='ROS_DOMAIN_ID of the graph (default: a private one from the '
                        "process id, never the caller's)")
    parser.add_argument('--discovery-range', choices=DISCOVERY_RANGES, default='LOCALHOST',
                        help='ROS_AUTOMATIC_DISCOVERY_RANGE (default: LOCALHOST, nothing '
                        'leaves the machine; SUBNET to reach other machines)')
    parser.add_argument('--static-peers', default='', metavar='HOSTS',
                        help='ROS_STATIC_PEERS: semicolon-separated addresses of other '
                        'machines to discover, whatever the range (default: none; an '
                        'inherited ROS_STATIC_PEERS is dropped)')
    parser.add_argument('--namespace', type=namespace_arg, default='/', metavar='NS',
                        help='put every node and topic under /NS (the simulated clock too: '
                        '/NS/clock), so several rigs share one domain (default: none, the '
                        'topic names of docs/topics.md)')
