"""
The node processes of a run: started, watched and stopped (the orchestrator's respawn side).

Each node is a process of its own, in its own process group, its output in a log file. By
default it is forked from a preloaded server (multiprocessing's forkserver; Android calls it a
zygote): one process imports rclpy, numpy, scipy and the node modules once, and each node
starts as a fork of it with its own argv and environment, running its module as `python -m`
would (a preloaded node module: its `main()`, which is all its `__main__` guard does). Five
interpreters importing the same 1.1 s of modules on two cores were most of a run's start-up
(BENCHMARKS.md, issue 11). The fork happens before rclpy.init, so no DDS participant, thread
or socket is shared. `spawn=True` (and any script path) starts a fresh interpreter instead,
the way a launch file does.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
import contextlib
import faulthandler
import multiprocessing
import os
from pathlib import Path
import runpy
import select
import signal
import subprocess
import sys
import threading
import time

from .ros.graph import NodeSpec

STOP_GRACE_S = 10.0            # wall [s] between SIGINT and SIGTERM (and SIGTERM and SIGKILL)
# What the server imports once: the node modules import the rest (rclpy, numpy, scipy.spatial,
# filterpy, the core); the CLI because a child re-imports the parent's main module.
PRELOAD = ('needle_steering.ros.insertion_device_node',
           'needle_steering.ros.ultrasound_tracker_node',
           'needle_steering.ros.curvature_estimator_node',
           'needle_steering.ros.replanner_node',
           'needle_steering.cli')

_PR_SET_PDEATHSIG = 1  # linux/prctl.h
DUMP_SIGNAL = signal.SIGUSR1  # a node process writes every thread's Python stack to its log


def describe_exit(code: int) -> str:
    """Return 'exit code 3' or 'killed by SIGKILL' for a Popen return code."""
    if code < 0:
        with contextlib.suppress(ValueError):
            return f'killed by {signal.Signals(-code).name}'
        return f'killed by signal {-code}'
    return f'exit code {code}'


def _parent_death_signal() -> Callable[[], None] | None:
    """
    Return a function that makes this process get SIGINT when its parent dies.

    A node in its own session outlives a killed orchestrator (kill -9: no cleanup runs); on
    Linux the kernel can signal it instead. The libc call is looked up here, in the parent,
    so a child only makes one C call between fork and exec. None where there is no prctl.
    """
    if not sys.platform.startswith('linux'):
        return None
    try:
        import ctypes
        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None
    return lambda: prctl(_PR_SET_PDEATHSIG, int(signal.SIGINT))  # as stop_processes begins


def start_server() -> None:
    """
    Start the preloaded server now, so that it imports while the caller does other work.

    Idempotent. The server exits once this process and every node forked from it are gone;
    the nodes themselves stop when this process does (`_watch`).
    """
    from multiprocessing import forkserver
    _context()
    forkserver.ensure_running()


def stop_server() -> None:
    """
    Stop the preloaded server, once every node forked from it has exited (idempotent).

    Left to itself it exits after this process does, tearing down its imports (0.3-0.45 s,
    during which it still holds the command's stdout and stderr: a pipe from `run` stays
    open that long). SIGTERM ends it at once: it has no Python handler for it, and it holds
    nothing to clean up but its socket, which multiprocessing's own stop removes. A later
    node starts a new server.
    """
    from multiprocessing import forkserver
    server = getattr(forkserver, '_forkserver', None)
    pid = getattr(server, '_forkserver_pid', None)
    if pid is None or not hasattr(server, '_stop'):
        return
    with contextlib.suppress(ProcessLookupError):
        os.kill(pid, signal.SIGTERM)
    server._stop()  # closes its pipe, reaps it, removes its socket


def _context():
    context = multiprocessing.get_context('forkserver')
    context.set_forkserver_preload(list(PRELOAD))
    return context


@contextlib.contextmanager
def batch_scheduling():
    """
    Put the calling thread (and the threads and processes it starts) under SCHED_BATCH.

    Linux's policy for throughput work: a thread that wakes up does not preempt the running
    one. In a lockstep run each tracker sample wakes three subscribers, which on two cores
    preempted the tracker in the middle of its burst; wall-clock latency does not matter
    there, the simulated clock waits (BENCHMARKS.md, issue 11). The thread's policy is
    restored at the end of the block (threads started in it keep theirs); nothing happens
    where there is no such policy.
    """
    try:
        previous = os.sched_getscheduler(0), os.sched_getparam(0)
    except (AttributeError, OSError):
        previous = None
    _set_batch()
    try:
        yield
    finally:
        if previous is not None:
            with contextlib.suppress(OSError):
                os.sched_setscheduler(0, *previous)


def _set_batch() -> None:
    with contextlib.suppress(AttributeError, OSError):
        os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))


def _watch(pid: int) -> None:
    """
    Get SIGINT (the clean shutdown of stop_processes) when process `pid` exits.

    A forked node's parent is the server, and the server lives while any node does (each
    holds its "alive" pipe), so the parent-death signal alone would keep the nodes of a
    killed orchestrator running (test_truncated_bags). A thread waits on the orchestrator's
    pidfd instead (Linux 5.3); nothing where there is none.
    """
    try:
        fd = os.pidfd_open(pid)
    except ProcessLookupError:
        raise SystemExit(1) from None  # the orchestrator is gone already
    except (AttributeError, OSError):
        return

    def wait() -> None:
        select.select([fd], [], [])
        os.kill(os.getpid(), signal.SIGINT)

    threading.Thread(target=wait, name='orchestrator_watch', daemon=True).start()


def _run_node(module: str, args: list[str], env: dict[str, str], log_path: str,
              batch: bool, orchestrator: int) -> None:
    """Become a node process: own session, output to the log, the node's env, its module."""
    os.setsid()
    _watch(orchestrator)
    if batch:
        _set_batch()  # before rclpy.init: every thread of the node has it
    log = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    null = os.open(os.devnull, os.O_RDONLY)
    for fd, target in ((null, 0), (log, 1), (log, 2)):
        os.dup2(fd, target)
    os.close(log)
    os.close(null)
    for stream in (sys.stdout, sys.stderr):
        stream.reconfigure(write_through=True)  # PYTHONUNBUFFERED is read at start only
    # Where a node that never joins is stuck, into its log (respawn.py sends it before SIGKILL).
    faulthandler.register(DUMP_SIGNAL, file=sys.stderr, all_threads=True)
    os.environ.clear()
    os.environ.update(env)
    sys.argv = [module, *args]
    preloaded = sys.modules.get(module)
    if preloaded is not None and callable(getattr(preloaded, 'main', None)):
        sys.exit(preloaded.main())  # what its `if __name__ == '__main__'` does, not run twice
    runpy.run_module(module, run_name='__main__', alter_sys=True)


class _Forked:
    """A forked node process with the part of Popen's interface NodeProcess uses."""

    def __init__(self, module: str, args: list[str], env: Mapping[str, str],
                 log_path: Path, batch: bool) -> None:
        self._process = _context().Process(
            target=_run_node,
            args=(module, list(args), dict(env), str(log_path), batch, os.getpid()),
            name=module, daemon=True)
        self._process.start()

    @property
    def pid(self) -> int:
        return self._process.pid

    def poll(self) -> int | None:
        return self._process.exitcode

    def wait(self, timeout: float) -> int:
        self._process.join(timeout)
        if self._process.exitcode is None:
            raise subprocess.TimeoutExpired(self._process.name, timeout)
        return self._process.exitcode


class NodeProcess:
    """
    A node process in its own process group, its output captured to a log file.

    It gets SIGINT when the orchestrator's process dies, however (Linux).
    """

    def __init__(self, spec: NodeSpec, argv: Sequence[str], env: Mapping[str, str],
                 log_path: Path, spawn: bool = False, batch: bool = False) -> None:
        """
        Start the process.

        :param argv: `python -m module args...` or `python script args...`; a module is forked
            from the preloaded server unless `spawn`, a script always gets its interpreter
        :param batch: run it under SCHED_BATCH (`batch_scheduling`)
        """
        self.spec = spec
        self.argv = list(argv)
        self.log_path = log_path
        if not spawn and len(argv) > 2 and argv[1] == '-m':
            self._popen = _Forked(argv[2], argv[3:], env, log_path, batch)
            return
        death_signal = _parent_death_signal()

        def preexec() -> None:
            if death_signal is not None:
                death_signal()
            if batch:
                _set_batch()

        with log_path.open('wb') as log:
            self._popen = subprocess.Popen(
                self.argv, env=dict(env), stdin=subprocess.DEVNULL, stdout=log,
                stderr=subprocess.STDOUT, start_new_session=True, preexec_fn=preexec)

    @property
    def name(self) -> str:
        """The node name."""
        return self.spec.name

    @property
    def pid(self) -> int:
        """The process id (also its process group id)."""
        return self._popen.pid

    def poll(self) -> int | None:
        """Return the exit code, or None while it runs."""
        return self._popen.poll()

    def signal(self, sig: int) -> None:
        """Send a signal to the process group (nothing if it is gone)."""
        with contextlib.suppress(ProcessLookupError, PermissionError):
            try:
                os.killpg(self._popen.pid, sig)
            except ProcessLookupError:
                os.kill(self._popen.pid, sig)  # a fork not yet in its own session

    def wait(self, timeout_s: float) -> int | None:
        """Wait for the exit; return the exit code, or None after `timeout_s` [s]."""
        try:
            return self._popen.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            return None

    def log_tail(self, lines: int = 5) -> str:
        """Return the last lines of the node's output."""
        with contextlib.suppress(OSError):
            text = self.log_path.read_text(encoding='utf8', errors='replace')
            return '\n'.join(text.strip().splitlines()[-lines:])
        return ''


def _stat_ticks(pid: int | str, *fields: int) -> list[int] | None:
    """Return fields of /proc/PID/stat, numbered as in proc(5) (14: utime, 22: starttime)."""
    try:
        with open(f'/proc/{pid}/stat', encoding='ascii') as stat:
            after = stat.read().rsplit(')', 1)[1].split()  # after the command: field 3 on
        return [int(after[n - 3]) for n in fields]
    except (OSError, IndexError, ValueError):
        return None


def cpu_seconds(pid: int) -> float | None:
    """Return the CPU time [s] (user + system) a running process has used; None if unknown."""
    ticks = _stat_ticks(pid, 14, 15)  # utime, stime
    return None if ticks is None else sum(ticks) / os.sysconf('SC_CLK_TCK')


def process_age_s() -> float | None:
    """
    Return how long this process has run [s], from the kernel's start time (Linux).

    To 10 ms (a clock tick): what a start-up counted from the command's start adds to one
    counted from a point inside it. None where /proc does not say.
    """
    start = _stat_ticks('self', 22)  # starttime, in ticks after boot
    try:
        with open('/proc/uptime', encoding='ascii') as uptime:
            up_s = float(uptime.read().split()[0])
    except (OSError, IndexError, ValueError):
        return None
    if start is None:
        return None
    start_ticks = start[0]
    return max(up_s - start_ticks / os.sysconf('SC_CLK_TCK'), 0.0)


def stop_processes(processes: Sequence[NodeProcess], grace_s: float = STOP_GRACE_S,
                   exited: Callable[[str], None] | None = None) -> dict:
    """
    Stop node processes: SIGINT (a clean rclpy shutdown), then SIGTERM, then SIGKILL.

    :param exited: called with each node's name as its exit is seen (within 10 ms)
    :returns: node name -> exit code
    """
    seen = {p.name for p in processes if p.poll() is not None}
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
        running = [p for p in processes if p.poll() is None]
        if not running:
            break
        for process in running:
            process.signal(sig)
        deadline = time.monotonic() + grace_s
        while running and time.monotonic() < deadline:
            time.sleep(0.01)
            for process in running:
                if process.name not in seen and process.poll() is not None:
                    seen.add(process.name)
                    if exited is not None:
                        exited(process.name)
            running = [p for p in running if p.poll() is None]
    return {p.name: p.poll() for p in processes}
