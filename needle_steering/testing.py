"""
A pytest plugin for integration tests against bags: `pip install needle_steering` and use them.

Registered as the `pytest11` entry point `needle_steering`, so its fixtures are there in any
pytest run of the environment (`-p no:needle_steering` turns it off):

- `ros_graph`: a private ROS 2 graph for the test, loopback discovery and a domain id of its
  own, set in the environment for the test's duration (node processes inherit it);
- `ros_node_process(module, parameters, ...)`: a node process started with `python -m
  module --ros-args ...`, stopped (SIGINT, then SIGTERM, SIGKILL) at the end of the test;
- `bag_replay(bag, topics, ...)`: `needle-steering replay` of a bag into the graph (can record
  what the graph answers with `record=`);
- `bag_recorder(topics, ...)`: an in-process recorder of topics on the graph's /clock, started
  before the replay and stopped once the graph has gone quiet;
- `assert_bags_agree(expected, actual, topics, ...)`: compare.compare_bags, failing the test
  with the comparison when the bags do not agree.

rclpy is imported only by the fixtures that need it (ros_graph's context, bag_recorder), so
the plugin costs nothing in a core-only environment and a test without these fixtures never
imports ROS. A test that uses them and finds no rclpy is skipped.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
import os
from pathlib import Path
import signal
import subprocess
import sys
import threading
import time

import pytest

from .rosenv import discovery_profile, PROFILES_VARIABLE

DOMAIN_VARIABLE = 'NEEDLE_STEERING_TEST_DOMAIN_ID'  # a fixed domain for the whole pytest run
STARTUP_TIMEOUT_S = 60.0   # wall [s]: a node process on a loaded 2-core machine
REPLAY_TIMEOUT_S = 600.0   # wall [s] for one replay subprocess
STOP_GRACE_S = 10.0        # wall [s] between SIGINT, SIGTERM and SIGKILL
DEFAULT_QUIET_S = 1.0      # wall [s] without a message that ends a recording


def _domain_id() -> int:
    """Return this pytest process's domain: the marker variable, else 100 + pid % 100."""
    text = os.environ.get(DOMAIN_VARIABLE, '').strip()
    return int(text) if text.isdigit() else 100 + os.getpid() % 100


def wait_until(predicate: Callable[[], object], timeout_s: float = 5.0,
               period_s: float = 0.01) -> bool:
    """Poll `predicate` until it holds (True) or `timeout_s` passes (its last value, bool)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(period_s)
    return bool(predicate())


class RosGraph:
    """A private graph: its domain id, the environment of its processes, an rclpy context."""

    def __init__(self, domain_id: int) -> None:
        """Hold the domain; the context is made on first use."""
        self.domain_id = domain_id
        self._context = None
        self._executor = None
        self._thread = None
        self._nodes = []
        self._probe_node = None

    @property
    def env(self) -> dict[str, str]:
        """Return the environment for a process of this graph (a copy of os.environ)."""
        env = dict(os.environ)
        env['ROS_DOMAIN_ID'] = str(self.domain_id)
        env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
        env.pop('ROS_STATIC_PEERS', None)
        env[PROFILES_VARIABLE] = discovery_profile()  # the runs' discovery timing
        env.setdefault('AMENT_PREFIX_PATH', sys.prefix)  # the PyPI wheels do not set it
        env['PYTHONUNBUFFERED'] = '1'
        return env

    @property
    def context(self):
        """An initialised rclpy Context on this graph (skips the test without rclpy)."""
        if self._context is None:
            rclpy = pytest.importorskip('rclpy')
            from rclpy.context import Context
            context = Context()
            rclpy.init(context=context, domain_id=self.domain_id)
            self._context = context
        return self._context

    def spin(self, *nodes):
        """Spin `nodes` (made with `context=graph.context`) in a background thread."""
        from rclpy.executors import SingleThreadedExecutor
        if self._executor is None:
            self._executor = SingleThreadedExecutor(context=self.context)
            self._thread = threading.Thread(target=self._executor.spin, daemon=True)
        for node in nodes:
            self._executor.add_node(node)
            self._nodes.append(node)
        if not self._thread.is_alive():
            self._thread.start()

    def node_names(self) -> set[str]:
        """Return the names of the nodes in the graph now (needs a spun probe: made here)."""
        return {name for name, _ in self._probe().get_node_names_and_namespaces()}

    def _probe(self):
        if self._probe_node is None:
            from rclpy.node import Node
            self._probe_node = Node('needle_steering_test_probe', context=self.context,
                                    start_parameter_services=False)
            self.spin(self._probe_node)
        return self._probe_node

    def close(self) -> None:
        """Stop spinning, destroy the nodes, shut the context down."""
        if self._executor is not None:
            self._executor.shutdown()
            if self._thread.is_alive():
                self._thread.join(timeout=5.0)
        for node in self._nodes:
            node.destroy_node()
        if self._context is not None:
            import rclpy
            rclpy.try_shutdown(context=self._context)


def _param_text(value: object) -> str:
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, (list, tuple)):
        return '[' + ', '.join(_param_text(v) for v in value) + ']'
    return str(value)


@dataclass
class NodeProcess:
    """A node process of the test; its output goes to `log_path`."""

    popen: subprocess.Popen
    command: list[str]
    log_path: Path

    @property
    def alive(self) -> bool:
        """True while the process runs."""
        return self.popen.poll() is None

    def log(self, tail: int = 40) -> str:
        """Return the last `tail` lines of the process's output."""
        try:
            lines = self.log_path.read_text(encoding='utf8', errors='replace').splitlines()
        except OSError:
            return ''
        return '\n'.join(lines[-tail:])

    def stop(self, grace_s: float = STOP_GRACE_S) -> int:
        """Stop the process (SIGINT, then SIGTERM, then SIGKILL); return its exit code."""
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
            if self.popen.poll() is not None:
                break
            self.popen.send_signal(sig)
            try:
                self.popen.wait(timeout=grace_s)
            except subprocess.TimeoutExpired:
                continue
        return self.popen.wait()


@dataclass
class ReplayResult:
    """What one `needle-steering replay` did."""

    returncode: int
    stderr: str
    record: Path | None = None  # the recorded bag, when `record=` was given


@dataclass
class Recording:
    """An in-process recording of topics (from `bag_recorder`)."""

    node: object                   # ros/graph_recorder.py GraphRecorderNode
    path: Path
    stopped: bool = field(default=False)

    @property
    def message_counts(self) -> dict[str, int]:
        """Messages recorded per topic so far."""
        return self.node.message_counts

    def stop(self, quiet_s: float = DEFAULT_QUIET_S, timeout_s: float = 60.0) -> Path:
        """
        Wait until nothing has arrived for `quiet_s` [s], then finish the bag; return its path.

        After `timeout_s` [s] of a graph that keeps talking the bag is finished anyway.
        """
        if not self.stopped:
            wait_until(lambda: self.node.quiet_for() >= quiet_s, timeout_s, 0.02)
            self.node.close()
            self.stopped = True
        return self.path


def assert_bags_agree(expected: Path | str, actual: Path | str,
                      topics: Sequence[str] | None = None, **options):
    """
    Assert that two bags agree (compare.compare_bags); return the comparison.

    :param options: tolerance=, rel_tolerance=, ignore= of compare_bags
    :raises AssertionError: with the printed comparison (topics, counts, first difference)
    """
    from .compare import compare_bags
    __tracebackhide__ = True
    comparison = compare_bags(expected, actual, topics, **options)
    if not comparison.agree:
        raise AssertionError('the bags do not agree\n' + comparison.describe())
    return comparison


# --- Fixtures -----------------------------------------------------------------------------------

@pytest.fixture
def ros_graph(monkeypatch):
    """
    Yield a private ROS 2 graph (RosGraph): domain id, process environment, rclpy context.

    For the test's duration os.environ has its ROS_DOMAIN_ID and
    ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and no ROS_STATIC_PEERS, so nothing leaves the
    machine and processes the test starts join it. The domain is 100 + the pytest process id
    mod 100, or NEEDLE_STEERING_TEST_DOMAIN_ID when set.
    """
    graph = RosGraph(_domain_id())
    monkeypatch.setenv('ROS_DOMAIN_ID', str(graph.domain_id))
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    monkeypatch.delenv('ROS_STATIC_PEERS', raising=False)
    monkeypatch.setenv(PROFILES_VARIABLE, discovery_profile())
    try:
        yield graph
    finally:
        graph.close()


@pytest.fixture
def ros_node_process(ros_graph, tmp_path_factory):
    """
    Return a starter of node processes on the test's graph, stopped at its end.

    Call it as `ros_node_process(module, parameters=None, *, params_file=None,
    use_sim_time=True, args=(), node_name=None)`: it runs
    `python -m module --ros-args [--params-file F] -p use_sim_time:=... -p key:=value ...`
    and returns a NodeProcess. With `node_name` it waits until that node is in the graph
    (the test fails with the node's output if it does not come up or dies).
    """
    processes: list[NodeProcess] = []
    logs = tmp_path_factory.mktemp('node_logs')

    def start(module: str, parameters: Mapping[str, object] | None = None, *,
              params_file: Path | str | None = None, use_sim_time: bool = True,
              args: Iterable[str] = (), node_name: str | None = None) -> NodeProcess:
        command = [sys.executable, '-m', module, *args, '--ros-args']
        if params_file is not None:
            command += ['--params-file', str(params_file)]
        command += ['-p', f'use_sim_time:={_param_text(use_sim_time)}']
        for key, value in (parameters or {}).items():
            command += ['-p', f'{key}:={_param_text(value)}']
        log_path = logs / f'{module.rsplit(".", 1)[-1]}-{len(processes)}.log'
        with log_path.open('wb') as log:
            popen = subprocess.Popen(command, env=ros_graph.env, stdout=log,
                                     stderr=subprocess.STDOUT)
        process = NodeProcess(popen, command, log_path)
        processes.append(process)
        if node_name is not None:
            up = wait_until(lambda: node_name in ros_graph.node_names() or not process.alive,
                            STARTUP_TIMEOUT_S, 0.05)
            if not up or not process.alive:
                pytest.fail(f'node {node_name} of {module} did not come up '
                            f'(exit {process.popen.poll()}):\n{process.log()}')
        return process

    try:
        yield start
    finally:
        for process in processes:
            process.stop()


@pytest.fixture
def bag_replay(ros_graph):
    """
    Return a function that replays a bag into the test's graph (`needle-steering replay`).

    Call it as `bag_replay(bag, topics=None, *, speed=1.0, wait_for=(), record=None,
    record_topics=None, include_replayed=False, clock=True, check=True)`; it returns a
    ReplayResult once the replay has ended (and, with `record`, the graph has gone quiet).
    `wait_for` names nodes to wait for before publishing; `speed` is simulated seconds per
    wall second (None: as fast as possible; best-effort topics then drop messages). With
    `check`, a failed replay fails the test.
    """
    def replay(bag: Path | str, topics: Sequence[str] | None = None, *,
               speed: float | None = 1.0, wait_for: Iterable[str] = (),
               record: Path | str | None = None, record_topics: Sequence[str] | None = None,
               include_replayed: bool = False, clock: bool = True,
               check: bool = True) -> ReplayResult:
        command = [sys.executable, '-m', 'needle_steering.cli', 'replay', str(bag),
                   '--speed', 'max' if speed is None else repr(float(speed)),
                   '--domain-id', str(ros_graph.domain_id), '--discovery-range', 'LOCALHOST']
        if topics:
            command += ['--topics', *topics]
        if not clock:
            command.append('--no-clock')
        for name in wait_for:
            command += ['--wait-for', name]
        if record is not None:
            command += ['--record', str(record)]
            if record_topics:
                command += ['--record-topics', *record_topics]
            if include_replayed:
                command.append('--include-replayed')
        done = subprocess.run(command, env=ros_graph.env, capture_output=True, text=True,
                              timeout=REPLAY_TIMEOUT_S)
        if check and done.returncode != 0:
            pytest.fail(f'needle-steering replay exited {done.returncode}:\n{done.stderr}')
        return ReplayResult(done.returncode, done.stderr,
                            Path(record) if record is not None else None)

    return replay


@pytest.fixture
def bag_recorder(ros_graph, tmp_path_factory):
    """
    Return a starter of in-process recordings of topics on the test's graph.

    Call it as `bag_recorder(topics, path=None, *, use_sim_time=True, timeout_s=60)`: it
    subscribes to each topic (its type from the graph, or the project's topics) and returns a
    Recording once every topic has a matched publisher (start the node first). Log times are
    the node clock: with `use_sim_time`, the replay's /clock. `Recording.stop()` waits until
    the graph has gone quiet, finishes the bag and returns its path; recordings not stopped
    are finished at the end of the test.
    """
    pytest.importorskip('rclpy')
    recordings: list[Recording] = []

    def start(topics: Sequence[str], path: Path | str | None = None, *,
              use_sim_time: bool = True, timeout_s: float = STARTUP_TIMEOUT_S) -> Recording:
        from rclpy.parameter import Parameter
        from .ros.graph_recorder import GraphRecorderNode
        from .ros.qos import TOPIC_TYPES
        if path is None:
            path = tmp_path_factory.mktemp('recording') / 'bag'
        node = GraphRecorderNode(
            path, list(topics), known_types=TOPIC_TYPES,
            node_name=f'needle_steering_test_recorder_{len(recordings)}',
            context=ros_graph.context, start_parameter_services=False,
            parameter_overrides=[Parameter('use_sim_time', value=use_sim_time)])
        recording = Recording(node, Path(path))
        recordings.append(recording)
        ros_graph.spin(node)
        missing: list[str] = []

        def ready() -> bool:
            missing[:] = node.not_ready()
            return not missing

        if not wait_until(ready, timeout_s, 0.02):
            pytest.fail(f'bag_recorder not ready after {timeout_s:g} s: ' + '; '.join(missing))
        return recording

    try:
        yield start
    finally:
        for recording in recordings:
            if not recording.stopped:
                recording.node.close()
                recording.stopped = True
