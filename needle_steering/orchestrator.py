"""
The closed loop (thesis Fig. 5.1) as four ROS 2 node processes: `needle-steering run`.

The command line is run_cli.py; the clock's step plan run_plan.py; starting, watching and
stopping the node processes processes.py.

No launch files: this module starts the insertion device, the ultrasound tracker, the
curvature estimator and the replanner as separate processes of the venv's python, each in its
own process group, on loopback discovery and a private domain id. The orchestrator process
itself holds one node, `orchestrator` (ros/clock_driver.py): it publishes /clock, records every
topic of qos.TOPIC_TYPES to a rosbag2 MCAP bag and watches the run.

Time: every node runs on simulated time (`use_sim_time`) and /clock advances in lockstep.
Each timer-driven node has a gate (NodeSpec.gate): a topic it publishes at each tick of its
timer, stamped with the tick (the tracker's status, the device's truth, the estimator's
kappa_max, the replanner's command, stamped one interval ahead). After each clock step the
orchestrator waits until every gate due by then has shown its stamp, so no node falls behind
and none misses a tick, whatever the speed: the run is exact (no tracker sample lost, the
messages of the in-process loop). The step is the largest that divides the replanning
interval and every gate period, except those of the nodes that handle each tick they
stepped over (the device's truth, the tracker's samples, which follow the truth): one
replanning interval with the shipped nodes, each interval's samples out before its boundary
is handled, after a first step of one tracker period (time 0 is no jump of a node's clock).
The early step: once the replanner has begun its update at a boundary (/needle/update_started:
it has every measurement of it), the clock goes on to the interval's last tick while it plans,
for the command it computes is due only at the next boundary; the world's ticks and the
replanner's planning then share the two cores instead of taking turns. The clock enters the
next boundary only with that command at the device, as before: the same run.
`--speed` caps the pace in simulated seconds per wall second, and then the clock steps at
every gate's period (40 ms, one tracker period), so a run watched live moves smoothly; by
default the clock goes as fast as the nodes keep up. A node that stays silent (a tracker gap,
a fault) does not hold the clock: after `--stall-timeout` its gate opens until it publishes
again, and the run says so (the replanner's, whose command is for the next interval, holds
the clock once more, for as long, at the start of that interval: a command arriving after it
would be refused). `--free-run` drops the gates: the clock then runs at `--speed`
regardless, the nodes may fall behind (the run counts the tracker samples that went
unrecorded) and the replanner may miss deadlines, which it reports in /diagnostics and this
command repeats.

The node graph is ros/graph.py's table. Managed nodes (the insertion device) are configured
and activated first, through their lifecycle services; the clock starts only once they are
active. `--namespace NS` starts every node under /NS with its clock remapped to /NS/clock, and
the orchestrator's own node, recording and clock there too (rosenv.qualify).

Waiting for the graph is by counts (nodes, endpoints, matched publishers and subscriptions),
never by sleeping. A dead tracker or estimator is restarted (`--respawn`, respawn.py) while the
clock holds; any other node that exits during the run, or one past its restarts, stops the
others; the bag is closed (so it reads up to the fault) and the command exits 1 naming the node
and its exit code.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
import contextlib
import dataclasses
from dataclasses import dataclass, field
from functools import partial
import math
import os
from pathlib import Path
import signal
import sys
import threading
import time
from typing import IO


from .cmdline import BadInput, write_log_json
from .ros.graph import (COMMAND, COMMAND_RECEIVED, Gate, NODE_NAMES,  # noqa: F401 (Gate)
                        NODE_SPECS, NodeSpec, TRACKER_STATUS, TRUTH_NODES, UPDATE_STARTED)
from .rosenv import (add_network_arguments, child_environment, choose_domain_id,  # noqa: F401
                     clock_topic, environment, init_ros, network_environment, qualify)
from .processes import (batch_scheduling, cpu_seconds, describe_exit, NodeProcess,
                        process_age_s, stop_processes, stop_server, STOP_GRACE_S)
from .respawn import DEFAULT_MAX_RESTARTS, REJOIN_RETRY_S, Respawner, RestartFailed
from .run_graph import RunGraph
from .run_plan import default_params_file, load_params_file, seconds_to_ns, timer_plan

DEFAULT_TIMEOUT_S = 600.0      # simulated [s]; biopsy-3d-7-moving takes about 190 s
STARTUP_TIMEOUT_S = 60.0       # wall [s] for the graph to connect (5 processes on 2 cores)
GATE_TIMEOUT_S = 5.0           # wall [s] a silent node may hold the clock
FIRST_BRING_UP_S = 15.0        # wall [s] for a managed node's first bring-up to be answered
# The early step's most ticks: within the replanner's queue of tip poses (qos.TIP_QOS, 50).
EARLY_TICKS_MAX = 40
END_GRACE_S = 0.5              # wall [s] for the last step's messages after procedure_done
SCHEDULING = ('auto', 'batch', 'normal')
PROGRESS_PERIOD_S = 0.2        # wall [s] between progress line updates
NS_PER_S = 10**9


# --- The node graph (ros/graph.py) -----------------------------------------------------------

def node_specs(overrides: Mapping[str, str] | None = None) -> list[NodeSpec]:
    """
    Return the node processes of a run, with some replaced by another module or script.

    :param overrides: node name -> python module ('pkg.mod') or script path ('x.py'); the
        replacement is started under the node's name and must offer its endpoints
    """
    overrides = dict(overrides or {})
    unknown = sorted(set(overrides) - set(NODE_NAMES))
    if unknown:
        raise BadInput(f'--node {unknown[0]}: not a node of the run ({", ".join(NODE_NAMES)})')
    specs = []
    for spec in NODE_SPECS:
        module = overrides.get(spec.name, spec.module)
        specs.append(dataclasses.replace(spec, module=module))
    return specs


# --- Environment and processes ----------------------------------------------------------------

def node_command(spec: NodeSpec, parameters: Mapping[str, object],
                 params_file: Path | str, namespace: str = '/') -> list[str]:
    """
    Return the argv of one node process.

    The parameters file comes first so that the run's own values (-p) win over it; the node
    name is remapped to the spec's, so a stand-in module knows which node it is. Under a
    namespace the node (with its relative topics) goes there, and so does its clock.
    """
    argv = [sys.executable]
    argv += [spec.module] if spec.module.endswith('.py') else ['-m', spec.module]
    argv += ['--ros-args', '-r', f'__node:={spec.name}']
    if namespace != '/':
        argv += ['-r', f'__ns:={namespace}', '-r', f'/clock:={clock_topic(namespace)}']
    argv += ['--params-file', str(params_file)]
    for name, value in parameters.items():
        argv += ['-p', f'{name}:={_param_text(value)}']
    return argv


def _param_text(value: object) -> str:
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, float):
        return repr(value)  # always with a '.', so the node sees a double
    return str(value)


# --- The run ------------------------------------------------------------------------------------

@dataclass
class RunOutcome:
    """How a ROS run ended."""

    status: str                     # 'done' | 'timeout' | 'node_died' | 'not_connected'
    #                                 | 'interrupted'
    message: str
    sim_time_s: float = 0.0
    wall_time_s: float = 0.0
    events: list[dict] = field(default_factory=list)
    dead_node: str | None = None
    exit_code: int | None = None
    deadline_misses: dict[str, int] = field(default_factory=dict)
    gate_stalls: dict[str, int] = field(default_factory=dict)
    message_counts: dict[str, int] = field(default_factory=dict)
    # The report's topics as recorded (bagio.BagWriter.kept), for a report without reading
    # the bag back; None: read it.
    recorded: Callable[[], object] | None = None
    exit_codes: dict[str, int | None] = field(default_factory=dict)
    restarts: list = field(default_factory=list)  # respawn.Restart, in order
    startup_s: float | None = None  # wall [s] from the start to the first clock step
    command_s: float | None = None  # wall [s] the command had run before that start

    @property
    def speed(self) -> float:
        """Achieved speed: simulated seconds per wall second of clock driving."""
        return self.sim_time_s / self.wall_time_s if self.wall_time_s > 0.0 else 0.0


@dataclass(frozen=True)
class RunConfig:
    """Everything one ROS run needs."""

    scene_file: Path
    bag_path: Path
    log_dir: Path
    strategy: str = 'multi'
    seed: int = 0
    speed: float | None = None      # simulated s per wall s; None: as fast as the nodes go
    delta_s: float | None = None    # None: the parameters file's (or the nodes') default
    timeout_s: float = DEFAULT_TIMEOUT_S
    params_file: Path = field(default_factory=default_params_file)
    domain_id: int = 0
    discovery_range: str = 'LOCALHOST'
    static_peers: str = ''          # ROS_STATIC_PEERS of the graph ('': none)
    namespace: str = '/'            # every node and topic under it ('/': none)
    specs: tuple[NodeSpec, ...] = NODE_SPECS
    gated: bool = True
    startup_timeout_s: float = STARTUP_TIMEOUT_S
    stall_timeout_s: float = GATE_TIMEOUT_S
    world: str | None = None        # a world preset overriding the scene's (truth nodes only)
    max_restarts: int = DEFAULT_MAX_RESTARTS  # per respawnable node (respawn.py); 0: none
    rejoin_retry_s: float = REJOIN_RETRY_S  # a restarted node not back by then: again
    foxglove_port: int | None = None  # serve the run live to Foxglove (live.py); None: no
    foxglove_host: str = '127.0.0.1'
    spawn: bool = False             # each node a fresh interpreter, not a preloaded fork
    scheduling: str = 'auto'        # the nodes' policy: batch, normal, auto (ClosedLoopRun.batch)


class NodeDied(Exception):
    """A node process exited while the run needed it."""

    def __init__(self, process: NodeProcess, code: int) -> None:
        """Name the node and how it ended."""
        super().__init__(f'node {process.name} died ({describe_exit(code)})')
        self.process = process
        self.code = code


class Progress:
    """The one-line progress display on stderr (rewritten in place on a terminal)."""

    def __init__(self, stream: IO[str] | None, target_names: Sequence[str]) -> None:
        """:param stream: where to write; None for silence."""
        self._stream = stream
        self._tty = bool(stream is not None and stream.isatty())
        self._names = list(target_names)
        self._last_wall = -math.inf
        self._last_line_sim = -math.inf
        self._shown = ''

    def line(self, t_s: float, events: Sequence[Mapping], speed: float) -> str:
        """Return the progress text at simulated time `t_s` [s]."""
        reached = [e.get('target') for e in events if e.get('event') == 'target_reached']
        unreachable = [e.get('target') for e in events
                       if e.get('event') == 'target_unreachable']
        text = (f't = {t_s:7.2f} s  targets reached {len(set(reached))}/{len(self._names)}'
                + (f' ({" ".join(str(r) for r in reached)})' if reached else ''))
        if unreachable:
            text += f', unreachable {" ".join(str(u) for u in unreachable)}'
        return text + f'  {speed:5.1f}x'

    def update(self, t_s: float, events: Sequence[Mapping], speed: float,
               force: bool = False) -> None:
        """Show progress, at most every PROGRESS_PERIOD_S (a new line per 10 s off a tty)."""
        if self._stream is None:
            return
        now = time.monotonic()
        if not force and now - self._last_wall < PROGRESS_PERIOD_S:
            return
        self._last_wall = now
        text = self.line(t_s, events, speed)
        if self._tty:
            self._stream.write('\r' + text + '\x1b[K')
            self._shown = text
        elif force or t_s - self._last_line_sim >= 10.0:
            self._stream.write(text + '\n')
            self._last_line_sim = t_s
        self._stream.flush()

    def finish(self) -> None:
        """End the in-place line."""
        if self._stream is not None and self._tty and self._shown:
            self._stream.write('\n')
            self._stream.flush()


class ClosedLoopRun:
    """
    One run: the node processes, the in-process clock driver and recorder, the stepping loop.

    Use `execute()`; it always stops the processes and closes the bag, however the run ends.
    """

    def __init__(self, config: RunConfig, progress: IO[str] | None = None) -> None:
        """Load the scene and parameters (errors here are bad input: nothing started yet)."""
        from .core.scene_yaml import load_scene
        self.config = config
        self.scene = load_scene(config.scene_file, config.world)
        self.params = load_params_file(config.params_file)
        # A paced run steps at every gate's period: what is watched live moves smoothly.
        self.plan = timer_plan(self.scene, self.params, config.delta_s, config.specs,
                               coarse=config.speed is None)
        self.processes: list[NodeProcess] = []
        self._bring_up_restarted = False
        self.graph = RunGraph(config.specs, config.namespace, config.log_dir, self._wait)
        self._progress = Progress(progress, self.scene.target_names())
        self._progress_stream = progress
        self._sim_time_s = 0.0
        self._env: Mapping[str, str] = {}
        self.respawn: Respawner | None = None
        self.live = None  # live.LiveView with --foxglove
        self.startup_s: float | None = None  # wall [s] from execute() to the first clock step
        self.phases: dict[str, float] = {}  # start-up phase -> wall [s] since execute()
        self._wall0 = time.monotonic()

    # --- Graph ------------------------------------------------------------------------------

    def node_parameters(self) -> dict[str, object]:
        """Return the -p overrides every node gets."""
        values: dict[str, object] = {
            'use_sim_time': True,
            'scene_file': str(Path(self.config.scene_file).resolve()),
            'seed': int(self.config.seed),
            'strategy': self.config.strategy,
            'delta': self.plan.delta_s,  # one interval for all, whatever the file says
            # Every tip pose reaches every node: the lockstep clock waits for them (qos.py).
            'reliable_sensors': True,
        }
        if self.config.gated:
            # The clock waits for every command, so no wall budget: each update plans as in
            # process (same seed, same run on any machine); deadlines are still checked.
            values['budget_fraction'] = 0.0
        return values

    def batch(self) -> bool:
        """Whether the nodes run under SCHED_BATCH (processes.batch_scheduling)."""
        if self.config.scheduling == 'auto':  # lockstep at full speed: throughput only
            return self.config.gated and self.config.speed is None
        return self.config.scheduling == 'batch'

    def receipts(self) -> bool:
        """Whether the device acknowledges each command (the project's own device does)."""
        return 'insertion_device' in self.graph.reporting()

    def early_steps(self) -> bool:
        """
        Whether the clock takes the early step (module docstring) in each interval.

        In lockstep at full speed, with the project's own replanner (it says when an update
        begins) and a plan whose step is more than one tick.
        """
        return (self.config.gated and self.config.speed is None
                and self.plan.step_ns > self.plan.first_step_ns > 0
                and 'replanner' in self.graph.reporting())

    # --- Processes ----------------------------------------------------------------------------

    def start_processes(self, env: Mapping[str, str]) -> None:
        """Start every node process and write processes.json (name, pid, argv)."""
        self._env = env
        for spec in self.config.specs:
            self.processes.append(self._start_node(spec, {}, f'{spec.name}.log'))
        self._write_processes()
        self._phase('processes_started')

    def _start_node(self, spec: NodeSpec, extra: Mapping[str, object],
                    log_name: str) -> NodeProcess:
        """Start one node process: the run's parameters, namespace and remaps, plus `extra`."""
        own = {**self.node_parameters(), **extra}
        if self.config.world and spec.name in TRUTH_NODES:
            own['world'] = self.config.world   # the controllers never get the world
        argv = node_command(spec, own, self.config.params_file, self.config.namespace)
        return NodeProcess(spec, argv, self._env, self.config.log_dir / log_name,
                           spawn=self.config.spawn, batch=self.batch())

    def _restart_unanswered(self, spec: NodeSpec, why: str) -> bool:
        """
        Restart a managed node whose bring-up went unanswered; False if it cannot be.

        A node process that is in the graph but never answers its lifecycle services (seen
        once in some 40 runs of the suite, as the restarted node that never rejoins of
        respawn.py) is stuck before the run has begun: a new process is the same node. The
        stuck one writes its threads' stacks to its log first (SIGUSR1). Once per run.
        """
        index = next((i for i, p in enumerate(self.processes) if p.name == spec.name), None)
        if index is None or self._bring_up_restarted or self.processes[index].poll() is not None:
            return False
        from .processes import DUMP_SIGNAL
        from .respawn import DUMP_WAIT_S, RECORD_WAIT_S
        stuck = self.processes[index]
        stuck.signal(DUMP_SIGNAL)
        stuck.wait(DUMP_WAIT_S)
        stuck.signal(signal.SIGKILL)
        stuck.wait(RECORD_WAIT_S)
        self._bring_up_restarted = True
        self.processes[index] = self._start_node(spec, {}, f'{spec.name}.restart1.log')
        self._write_processes()
        print(f'WARN {spec.name}: {why}; restarted (its stacks: logs/{spec.name}.log)',
              file=sys.stderr, flush=True)
        return True

    def _write_processes(self) -> None:
        write_log_json(self.config.log_dir / 'processes.json',
                       [{'name': p.name, 'pid': p.pid, 'argv': p.argv} for p in self.processes])

    def check_processes(self) -> bool:
        """
        Restart a dead tracker or estimator (respawn.py); raise NodeDied for another death.

        :returns: whether a node was restarted (the clock held meanwhile)
        """
        restarted = False
        for index, process in enumerate(self.processes):
            code = process.poll()
            if code is None:
                continue
            if self.respawn is None or not self.respawn.may_restart(process.name):
                if self.respawn is not None:
                    self.respawn.died(process, code, self._sim_time_s)
                raise NodeDied(process, code)
            self.processes[index] = self.respawn.restart(process, code, self._sim_time_s)
            self._write_processes()
            restarted = True
        if self.respawn is not None:
            self.respawn.poll()
        return restarted

    def _wait(self, driver, predicate: Callable[[], bool], timeout_s: float) -> bool:
        """
        Wait for a predicate in short slices, watching the processes in between.

        Each slice that ends unsatisfied repeats the clock (ClockDriverNode.repeat_clock).
        """
        gate = timeout_s == self.config.stall_timeout_s  # a gate's wait, not the end grace
        if gate and self.respawn is not None:  # longer just after a restart (respawn.py)
            timeout_s = self.respawn.wait_limit(timeout_s, self._sim_time_s, self.plan.delta_s)
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if driver.wait(predicate, min(0.05, max(remaining, 0.0))):
                return True
            if self.check_processes():  # the clock held for the restart
                if gate:
                    timeout_s = self.respawn.wait_limit(timeout_s, self._sim_time_s,
                                                        self.plan.delta_s)
                deadline = time.monotonic() + timeout_s
            driver.repeat_clock()
            if remaining <= 0.0:
                return False

    # --- Execution ----------------------------------------------------------------------------

    def execute(self) -> RunOutcome:
        """Start, connect, drive the clock to the end, stop; the bag is closed on return."""
        if not self.batch():
            return self._execute()
        with batch_scheduling():  # the recorder's threads as well as the nodes'
            return self._execute()

    def _execute(self) -> RunOutcome:
        import rclpy
        from rclpy.context import Context
        from rclpy.experimental import EventsExecutor

        from .bag_run import REPORT_TOPICS
        from .ros.cdr import READERS
        from .ros.clock_driver import ClockDriverNode
        from .ros.targeting_monitor import TargetingMonitor
        from .ros.matches import MatchWatcher
        from .ros.qos import TOPIC_TYPES

        config = self.config
        env = child_environment(config.domain_id, config.discovery_range,
                                static_peers=config.static_peers)
        context = Context()
        wall0 = self._wall0 = time.monotonic()
        command_s = process_age_s()  # its imports and input checks: start-up as well
        if command_s is not None:
            self.phases['command_start'] = -round(command_s, 3)
        outcome = RunOutcome('interrupted', 'interrupted')
        gates = [spec.gate.topic for spec in config.specs if spec.gate is not None]
        self._start_live_view()
        with environment(network_environment(config.discovery_range, config.static_peers)):
            init_ros(context, config.domain_id)
            # The events executor costs this process 2.5x less CPU per message than the
            # default one (measured in a run of the real nodes); spun with a timeout (_spin).
            executor = EventsExecutor(context=context)
            driver = None
            stop_spinning = threading.Event()
            spinner = threading.Thread(target=_spin, args=(executor, stop_spinning), daemon=True)
            try:
                # The recorder while the preloaded server imports the nodes' modules
                # (processes.py); with --spawn the processes would rather come first (their
                # imports are then the long pole): nothing they publish before the clock
                # starts is lost to a later recorder (events, matches and transitions are
                # latched, timers on simulated time wait for the clock).
                config.log_dir.mkdir(parents=True, exist_ok=True)
                if config.spawn:
                    self.start_processes(env)
                watched = (gates + ([COMMAND_RECEIVED] if self.receipts() else [])
                           + ([UPDATE_STARTED] if self.early_steps() else []))
                driver = ClockDriverNode(config.bag_path, TOPIC_TYPES, watched, context=context,
                                         namespace=config.namespace, exist_ok=True,
                                         self_written=TargetingMonitor.TOPICS,
                                         keep=REPORT_TOPICS)
                self.respawn = Respawner(config.specs, config.max_restarts, self._start_node,
                                         gated=config.gated,
                                         rejoin_timeout_s=config.startup_timeout_s,
                                         namespace=config.namespace,
                                         retry_s=config.rejoin_retry_s)
                self.graph.matches = MatchWatcher(driver)
                self.respawn.attach(driver, self.graph.matches)
                self._attach_monitors(driver)
                self._phase('recorder_created')
                if not config.spawn:
                    self.start_processes(env)
                executor.add_node(driver)
                spinner.start()
                outcome = self._drive(driver, gates)
            except NodeDied as exc:
                self._drain(driver, exc.process.name)
                outcome = RunOutcome('node_died', str(exc), dead_node=exc.process.name,
                                     exit_code=exc.code, sim_time_s=self._sim_time_s)
            except RestartFailed as exc:
                outcome = RunOutcome('node_died', str(exc), sim_time_s=self._sim_time_s)
            except KeyboardInterrupt:
                outcome = RunOutcome('interrupted', 'interrupted', sim_time_s=self._sim_time_s)
            finally:
                self._phase('run_ended')
                self._write_cpu()
                outcome.exit_codes = stop_processes(
                    self.processes, exited=lambda name: self._phase(f'{name}_stopped'))
                if not config.spawn:
                    stop_server()  # the nodes are gone; its exit would outlast this one's
                self._phase('nodes_stopped')
                if self.respawn is not None:
                    outcome.restarts = list(self.respawn.history)
                stop_spinning.set()  # the spinner's loop ends within one spin timeout
                if spinner.is_alive():  # not if the processes failed to start
                    spinner.join(timeout=STOP_GRACE_S)
                executor.shutdown()
                if driver is not None:
                    outcome.events = driver.events
                    outcome.deadline_misses = driver.deadline_misses
                    outcome.message_counts = driver.message_counts
                    driver.destroy_node()  # closes the bag: metadata.yaml, readable
                    outcome.recorded = partial(driver.kept, READERS)
                    self._phase('bag_closed')
                rclpy.try_shutdown(context=context)
                if self.live is not None:
                    self.live.stop()
        if outcome.wall_time_s == 0.0:
            outcome.wall_time_s = time.monotonic() - wall0
        return outcome

    def _write_cpu(self) -> None:
        """Write logs/cpu.json: CPU seconds of each node process and of this one, so far."""
        times = os.times()
        cpu = {p.name: cpu_seconds(p.pid) for p in self.processes}
        cpu['orchestrator'] = round(times.user + times.system, 2)
        write_log_json(self.config.log_dir / 'cpu.json', cpu)

    def _drain(self, driver, dead: str) -> None:
        """
        Let the living nodes' messages of the last clock step reach the bag (END_GRACE_S).

        A step is an interval at full speed: when a death is seen right after it, the other
        nodes are still sending that interval's ticks, which the bag should keep.
        """
        if driver is None:
            return
        t = round(self._sim_time_s * NS_PER_S)
        due = {spec.gate.topic: t // period * period
               for spec in self.config.specs if spec.gate is not None and spec.name != dead
               for period in [self.plan.gate_periods_ns.get(spec.gate.topic)] if period
               and not spec.gate.ahead}
        # driver.wait, not self._wait: that one looks at the processes, and one is dead.
        driver.wait(lambda: all(driver.progress_ns(topic) >= stamp
                                for topic, stamp in due.items()), END_GRACE_S)

    def _attach_monitors(self, driver) -> None:
        """Add the truth monitor and, with --foxglove, the live view (before spinning)."""
        from .ros.targeting_monitor import TargetingMonitor
        driver.add_listener(TargetingMonitor(driver, self.scene.target_names()).on_message)
        if self.live is not None:
            driver.add_listener(self.live.forward)

    def _start_live_view(self) -> None:
        """With --foxglove, listen before anything is written (BadInput: the port is taken)."""
        if self.config.foxglove_port is None:
            return
        from .live import LiveView
        from .ros.qos import TOPIC_TYPES
        self.live = LiveView(TOPIC_TYPES, self.config.foxglove_host, self.config.foxglove_port,
                             namespace=self.config.namespace)
        if self._progress_stream is not None:
            print(f'Foxglove live view: {self.live.url} (Open connection, Foxglove WebSocket; '
                  'layout config/foxglove/needle_steering.json)', file=self._progress_stream,
                  flush=True)

    def _note_nodes(self, driver, missing: list[str], what: str = 'connected') -> list[str]:
        """Note when each node first lacks nothing in `missing` (startup.json); return it."""
        for spec in self.config.specs:
            phase = f'{spec.name}_{what}'
            if phase not in self.phases and not any(
                    m.startswith((spec.name + ' ', spec.name + ':')) or f'({spec.name} ' in m
                    for m in missing):
                if what == 'matched' or spec.name in self.graph.present(driver):
                    self._phase(phase)
        return missing

    def _phase(self, name: str) -> None:
        """Note a phase's wall time since execute() (logs/startup.json; the end's too)."""
        self.phases[name] = round(time.monotonic() - self._wall0, 3)
        if self.config.log_dir.is_dir():  # not before the bag's directory exists
            write_log_json(self.config.log_dir / 'startup.json', self.phases)

    def _drive(self, driver, gates: Sequence[str]) -> RunOutcome:
        config, plan = self.config, self.plan
        # Managed nodes first: their endpoints come at configure, and the clock may only
        # start once they are active.
        # (A node that does not come up is reported with the rest of the graph below.)
        deadline = time.monotonic() + config.startup_timeout_s
        for spec in config.specs:
            managed = self.graph.is_managed(driver, spec)
            while managed is None and time.monotonic() < deadline:
                self._wait(driver, lambda: False, 0.05)
                managed = self.graph.is_managed(driver, spec)
            if managed:
                self._phase(f'{spec.name}_in_graph')
                try:
                    self.graph.bring_up(driver, spec, FIRST_BRING_UP_S)
                except RuntimeError as exc:
                    if not self._restart_unanswered(spec, str(exc)):
                        return RunOutcome('not_connected', str(exc))
                    deadline = time.monotonic() + config.startup_timeout_s  # a new start
                    try:
                        self.graph.bring_up(driver, spec)
                    except RuntimeError as again:
                        return RunOutcome('not_connected',
                                          f'{again} (restarted after: {exc})')
                self._phase(f'{spec.name}_active')
        # Connected: the orchestrator's view of the graph is complete, and so is every node's
        # own (each endpoint matched with its peers, as the nodes report: ros/matches.py). A
        # message sent before its subscriber matched would be lost to it and hold the clock.
        if not self._wait(driver, lambda: not self._note_nodes(driver, self.graph.missing(driver)),
                          max(deadline - time.monotonic(), 0.0)):
            return RunOutcome('not_connected', 'the graph did not connect within '
                              f'{config.startup_timeout_s:g} s: '
                              + '; '.join(self.graph.missing(driver)))
        self._phase('graph_connected')
        if not self._wait(driver, lambda: not self.graph.missing(driver) and not self._note_nodes(
                driver, self.graph.unmatched(), 'matched'), max(deadline - time.monotonic(), 0.0)):
            missing = self.graph.missing(driver) + self.graph.unmatched()
            return RunOutcome('not_connected', 'the graph did not connect within '
                              f'{config.startup_timeout_s:g} s: ' + '; '.join(missing))
        self._phase('endpoints_matched')
        self.graph.snapshot_graph(driver, 'connected')
        self.startup_s = time.monotonic() - self._wall0
        timeout_ns = seconds_to_ns(config.timeout_s)
        gates = [topic for topic in gates if config.gated and topic in plan.gate_periods_ns]
        receipts = self.receipts()
        early = self.early_steps() and COMMAND in gates
        waited = plan.gate_ticks(config.specs)  # the newest tick waited for, per gate [ns]
        stalls = dict.fromkeys(gates, 0)
        open_gate: dict[str, int] = {}  # topic -> arrivals when its gate opened
        owed: dict[str, int] = {}  # stalled ahead gate -> the stamp it has not delivered [ns]
        # After a stall the clock steps finely until the next interval but one: a node waiting
        # for data falls back `fallback_s` after a boundary, in simulated time (a whole
        # interval's step would pass its deadline: the device would refuse the command late).
        fine_until = 0
        t = 0
        driver.publish_clock(t)
        start = time.monotonic()
        status = ''
        while not status:
            if driver.done:
                status = 'done'
                break
            if t >= timeout_ns:
                status = 'timeout'
                break
            t = plan.next_ns(t, fine=t < fine_until or bool(owed))
            # A stalled ahead gate (the replanner waiting for data falls back only as
            # simulated time passes) still holds the clock at the interval its message is for:
            # entering it without the command would make the device refuse it as late.
            for topic, stamp in list(owed.items()):
                if t < stamp:
                    continue
                del owed[topic]
                if not self._wait(driver, lambda topic=topic, stamp=stamp: driver.done
                                  or (driver.progress_ns(topic) >= stamp and (
                                      topic != COMMAND or not receipts
                                      or driver.progress_ns(COMMAND_RECEIVED) >= stamp)),
                                  config.stall_timeout_s):
                    stalls[topic] += 1
                    fine_until = max(fine_until, (t // plan.step_ns + 2) * plan.step_ns)
            if config.speed is not None:
                pause = start + t / NS_PER_S / config.speed - time.monotonic()
                if pause > 0.0:
                    self._wait(driver, lambda: driver.done, pause)
            driver.publish_clock(t)
            self._sim_time_s = t / NS_PER_S
            # Every step, not only when a wait times out: a gate whose node died unseen
            # (the estimator's, once per interval) would let the device go on a whole interval.
            self.check_processes()
            for topic in gates:
                period = plan.gate_periods_ns[topic]
                tick = t // period * period  # the node's newest tick by now
                if tick <= waited[topic]:
                    continue
                waited[topic] = tick
                if topic in open_gate:
                    if driver.arrivals(topic) == open_gate[topic]:
                        continue  # still silent: the gate stays open
                    del open_gate[topic]
                stamp = tick + plan.gate_ahead_ns.get(topic, 0)
                # A command counts once the device has it, not the recorder (graph.py).
                receipt = topic == COMMAND and receipts

                def arrived(topic=topic, stamp=stamp, receipt=receipt) -> bool:
                    return driver.progress_ns(topic) >= stamp and (
                        not receipt or driver.progress_ns(COMMAND_RECEIVED) >= stamp)

                timeout_s = config.stall_timeout_s
                if early and topic == COMMAND and not owed and t >= fine_until:
                    timeout_s -= self._early_step(driver, tick, t, arrived)
                if self._wait(driver, lambda: arrived() or driver.done, max(timeout_s, 0.0)):
                    if not arrived():
                        # After procedure_done a node may fall silent (the replanner sends no
                        # more commands): the last step's messages get a short grace only.
                        self._wait(driver, arrived, END_GRACE_S)
                else:
                    stalls[topic] += 1
                    open_gate[topic] = driver.arrivals(topic)
                    if plan.gate_ahead_ns.get(topic):
                        owed[topic] = stamp
                    fine_until = max(fine_until, (t // plan.step_ns + 2) * plan.step_ns)
            self._progress.update(t / NS_PER_S, driver.events, self._speed(t, start))
        if early and driver.clock_ns > t:
            t = driver.clock_ns
            self._drain_early(driver, gates, t, receipts)
        wall = time.monotonic() - start
        self._progress.update(t / NS_PER_S, driver.events, self._speed(t, start), force=True)
        self._progress.finish()
        self.graph.snapshot_graph(driver, 'end')
        message = ('procedure done' if status == 'done'
                   else f'timed out at {config.timeout_s:g} s simulated before procedure_done')
        return RunOutcome(status, message, sim_time_s=t / NS_PER_S, wall_time_s=wall,
                          gate_stalls={k: v for k, v in stalls.items() if v},
                          startup_s=self.startup_s,
                          command_s=-self.phases.get('command_start', math.nan))

    def _early_step(self, driver, boundary_ns: int, t_ns: int,
                    arrived: Callable[[], bool]) -> float:
        """
        Step the clock on to the last tick before the next boundary while the replanner plans.

        Only once its update at `boundary_ns` has begun: it then has every measurement of
        that boundary, and no later one reaches it before it is done (one executor thread),
        so what the world does meanwhile cannot change its command. Without that signal
        the clock stays (and the command's gate goes on as before, for what is left of its
        stall timeout). The step stops short of the queues of the replanner's subscriptions.

        :param arrived: whether the command (and its receipt) is in already
        :returns: the wall time waited [s]
        """
        plan = self.plan
        early_ns = boundary_ns + min(plan.step_ns - plan.first_step_ns,
                                     EARLY_TICKS_MAX * plan.first_step_ns)
        if early_ns <= t_ns:
            return 0.0
        wall0 = time.monotonic()
        started = self._wait(driver, lambda: driver.progress_ns(UPDATE_STARTED) >= boundary_ns
                             or arrived() or driver.done, self.config.stall_timeout_s)
        if started and not arrived() and not driver.done:
            driver.publish_clock(early_ns)
            self._sim_time_s = early_ns / NS_PER_S
        return time.monotonic() - wall0

    def _drain_early(self, driver, gates: Sequence[str], t_ns: int, receipts: bool) -> None:
        """
        After the last update, let the world's ticks of an early step reach the bag.

        The procedure ended while the clock was past its last boundary (the early step of
        that update): the device and the tracker are still sending the ticks up to `t_ns`,
        and the device may not have acknowledged the last command yet. Waited for, so the
        bag holds every tick up to the clock's last time (the run's end) and every receipt.
        """
        periods = self.plan.gate_periods_ns
        catching_up = [spec.gate.topic for spec in self.config.specs
                       if spec.gate is not None and spec.gate.catches_up
                       and spec.gate.topic in gates]
        self._wait(driver, lambda: all(driver.progress_ns(topic) >= t_ns // periods[topic]
                                       * periods[topic] for topic in catching_up)
                   and (not receipts or driver.progress_ns(COMMAND_RECEIVED)
                        >= driver.progress_ns(COMMAND)), self.config.stall_timeout_s)

    @staticmethod
    def _speed(t_ns: int, start: float) -> float:
        wall = time.monotonic() - start
        return t_ns / NS_PER_S / wall if wall > 0.0 else 0.0


def _spin(executor, stop: threading.Event) -> None:
    """Spin until `stop` is set; with a timeout (an events executor's bare spin() never yields)."""
    from rclpy.executors import ExternalShutdownException
    with contextlib.suppress(ExternalShutdownException):
        while executor.context.ok() and not stop.is_set():
            try:
                executor.spin_once(timeout_sec=0.1)
            except RuntimeError:
                if stop.is_set() or not executor.context.ok():
                    break  # a last event lost as the run stops (see ros/node_main.spin)
                raise
