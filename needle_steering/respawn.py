"""
Respawn of the sensor-side node processes of `needle-steering run` (a launch file's respawn).

On a rig, the ultrasound tracker's process or the curvature estimator's can crash and be
restarted while the needle waits; the device and the replanner cannot (a dead device is a
stopped needle, a dead replanner a lost plan): their death still ends the run (exit 1).
`Respawner` restarts a dead tracker or estimator, at most `max_restarts` times per node, and
hands the new process what it needs to go on:

- the tracker: `resume` (it draws the noise of the samples it missed, so every later sample is
  the one the first process would have published) and the number of subscriptions of its tip
  pose to wait for before its first sample (ultrasound_tracker_node); the insertion device
  hands its new truth subscription the newest truth;
- the estimator: the newest estimate of the run (`/needle/kappa_max`, as the orchestrator
  recorded it) and its boundary, from which it closes intervals and publishes again.

While a node is down, the lockstep clock holds: `restart` returns only when the graph shows
the new process's endpoints (new endpoint gids: the dead process's stay in the graph until
their lease runs out) and they have matched their peers on both sides, as the nodes report it
(ros/matches.py: the new process's own counts, and each peer's count of the pairs it shares
with it seen above the table's, dead and new process together, or back at it after the dead
one's went; PEER_GRACE_S at most for a change between two reports), so simulated time does not
pass without the sensor, no message of the new process is lost to a peer still matching it,
and nothing moves, as in a tracker gap. With `--free-run` the clock goes on meanwhile; the
tracker's absence is then a tracker gap (the replanner holds the needle on stale data).

Every death and restart goes out on `/needle/events` (so the bag has it) and in a
`/diagnostics` status named `orchestrator`:

    {"event": "node_died", "node": "ultrasound_tracker", "stamp": 57.04,
     "exit": "killed by SIGKILL", "restart": 1, "max_restarts": 3}
    {"event": "node_restarted", "node": "ultrasound_tracker", "stamp": 57.04, "restart": 1,
     "pid": 12345, "down_wall_s": 1.31}

`stamp` is the simulated time the death was seen, and the time the new process was seen in the
graph (the same in a lockstep run: the clock held). A death that is not restarted has
`"restart": null` and ends the run. A new process that has not rejoined within `retry_s`
(`--rejoin-retry`) is killed and started again while restarts remain, a restart of its own:

    {"event": "node_died", "node": "ultrasound_tracker", "stamp": 57.04,
     "exit": "did not rejoin within 20 s: killed", "restart": 2, "max_restarts": 3}

after a WARN status that names what it still lacked (its endpoints in the graph, its matches).
Before the SIGKILL it gets SIGUSR1, on which a node writes every thread's Python stack to its
log (faulthandler: processes.py, node_main.run_node): where it was stuck.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
import signal
import time

RESPAWNABLE = ('ultrasound_tracker', 'curvature_estimator')
DEFAULT_MAX_RESTARTS = 3
STATUS_NAME = 'orchestrator'
EVENTS_TOPIC = '/needle/events'
DIAGNOSTICS_TOPIC = '/diagnostics'
KAPPA_TOPIC = '/needle/kappa_max'
TIP_TOPIC = '/needle/tip_pose'
CLOCK_TOPIC = '/clock'
POLL_S = 0.05  # wall [s] between looks at the graph while a node rejoins
PEER_GRACE_S = 10.0  # wall [s] the other nodes' side of a rejoin may take to be seen
RECORD_WAIT_S = 2.0  # wall [s] the last node_died event may take to reach the recorder
# Wall [s] a restarted node has to rejoin before it is killed and started again (while restarts
# remain): a healthy one took 0.4-4.5 s on a loaded 2-core machine.
REJOIN_RETRY_S = 20.0
DUMP_WAIT_S = 1.0  # wall [s] a stuck node has to write its stacks before it is killed


@dataclass
class Restart:
    """One death of a node process and, if it was restarted, the new process."""

    node: str
    stamp_s: float               # simulated time when the death was seen [s]
    exit: str                    # orchestrator.describe_exit of the dead process
    restart: int | None          # 1, 2, ...; None when the death ended the run
    pid: int | None = None       # the new process
    died_wall: float = 0.0       # time.monotonic() when the death was seen
    rejoined_wall: float | None = None

    @property
    def down_wall_s(self) -> float | None:
        """Wall seconds from the death seen to the new process in the graph."""
        if self.rejoined_wall is None:
            return None
        return self.rejoined_wall - self.died_wall


class RestartFailed(Exception):
    """A restarted node did not rejoin the graph in time."""


def subscribers_expected(specs: Sequence, topic: str, recorded: bool = True) -> int:
    """Return the subscriptions a topic has in a run: the nodes' own, plus the recorder's."""
    return sum(topic in spec.subscribes for spec in specs) + int(recorded)


def resume_parameters(name: str, specs: Sequence, latest: Callable[[str], bytes | None],
                      ) -> dict[str, object]:
    """
    Return the -p parameters that let a restarted node go on from where the run is.

    :param name: the node
    :param specs: the run's NodeSpecs
    :param latest: topic -> newest recorded message (CDR bytes) or None
    """
    if name == 'ultrasound_tracker':
        return {'resume': True, 'resume_subscribers': subscribers_expected(specs, TIP_TOPIC)}
    if name == 'curvature_estimator':
        data = latest(KAPPA_TOPIC)
        if data is None:  # died before its first boundary: a fresh start is the same
            return {}
        from geometry_msgs.msg import Vector3Stamped
        from rclpy.serialization import deserialize_message

        from .ros.conversions import stamp_to_nanoseconds
        msg = deserialize_message(data, Vector3Stamped)
        return {'resume_kappa': float(msg.vector.x), 'resume_kappa_std': float(msg.vector.y),
                'resume_stamp': stamp_to_nanoseconds(msg.header.stamp) / 1e9}
    return {}


class Respawner:
    """
    Restart dead tracker and estimator processes, at most `max_restarts` times each.

    :param specs: the run's NodeSpecs
    :param max_restarts: restarts allowed per node (0: none, any death ends the run)
    :param start: (spec, extra -p parameters, log file name) -> a started NodeProcess
    :param gated: lockstep run: `restart` waits until the new process is in the graph
    :param rejoin_timeout_s: wall seconds a restarted node has to join the graph
    :param retry_s: wall seconds after which a restarted node that has not rejoined is killed
        and restarted again, while restarts remain (lockstep)
    :param namespace: the run's namespace (its nodes', topics' and clock's: rosenv.qualify)
    """

    def __init__(self, specs: Sequence, max_restarts: int, start: Callable,
                 gated: bool = True, rejoin_timeout_s: float = 60.0,
                 respawnable: Sequence[str] = RESPAWNABLE, namespace: str = '/',
                 retry_s: float = REJOIN_RETRY_S) -> None:
        """Keep the run's specs and limits; nothing is published before `attach`."""
        self.specs = {spec.name: spec for spec in specs}
        self._all_specs = list(specs)
        self.max_restarts = int(max_restarts)
        self._start = start
        self._gated = gated
        self._rejoin_timeout_s = rejoin_timeout_s
        self._retry_s = retry_s
        self._respawnable = set(respawnable)
        self._namespace = namespace
        from .ros.graph import SPECS  # the nodes that report their matches (ros/matches.py)
        self._reporting = {spec.name for spec in specs
                           if spec.name in SPECS and spec.module == SPECS[spec.name].module}
        self._matches = None
        self._own_matched: dict[str, float] = {}  # node -> when its own endpoints matched
        self.history: list[Restart] = []
        self._pending: list[tuple[Restart, object, dict]] = []
        self._driver = None
        self._events_pub = None
        self._diag_pub = None

    def attach(self, driver, matches=None) -> None:
        """
        Publish events and diagnostics from the orchestrator's node `driver`.

        :param matches: ros/matches.MatchWatcher: a restarted node has rejoined once it
            reports every endpoint matched (None: once the graph shows its endpoints)
        """
        from diagnostic_msgs.msg import DiagnosticArray
        from std_msgs.msg import String

        from .ros.graph import relative
        from .ros.qos import TOPIC_QOS
        self._driver = driver
        self._matches = matches
        # Relative: under the run's namespace, as the driver node is.
        self._events_pub = driver.create_publisher(String, relative(EVENTS_TOPIC),
                                                   TOPIC_QOS[EVENTS_TOPIC])
        self._diag_pub = driver.create_publisher(DiagnosticArray, relative(DIAGNOSTICS_TOPIC),
                                                 TOPIC_QOS[DIAGNOSTICS_TOPIC])

    def restarts(self, name: str) -> int:
        """Return how many times node `name` has been restarted."""
        return sum(1 for r in self.history if r.node == name and r.restart is not None)

    def may_restart(self, name: str) -> bool:
        """Whether a death of node `name` now would be restarted."""
        return name in self._respawnable and self.restarts(name) < self.max_restarts

    # --- Deaths ---------------------------------------------------------------------------

    def died(self, process, code: int, stamp_s: float) -> None:
        """Record (event, diagnostics) a death that ends the run."""
        from .processes import describe_exit
        record = Restart(process.name, stamp_s, describe_exit(code), None,
                         died_wall=time.monotonic())
        self.history.append(record)
        self._publish_died(record)
        if self._driver is not None:  # into the bag before it is closed
            self._driver.wait(lambda: any(e.get('event') == 'node_died' and e.get('node') ==
                                          record.node and e.get('restart') is None
                                          for e in self._driver.events), RECORD_WAIT_S)

    def restart(self, process, code: int, stamp_s: float):
        """
        Start a new process for dead `process`; in a lockstep run, wait until it has rejoined.

        A new process that has not rejoined within `retry_s` while restarts remain is killed
        and started again (a restart of its own: node_died, exit `did not rejoin ...`); the
        last one allowed has the whole `rejoin_timeout_s`.

        :returns: the new NodeProcess
        :raises RestartFailed: it did not rejoin within the timeout (lockstep)
        """
        from .processes import describe_exit
        name = process.name
        exit = describe_exit(code)
        ghosts: dict[tuple[str, str], set[bytes]] = {}
        while True:
            record = Restart(name, stamp_s, exit, self.restarts(name) + 1,
                             died_wall=time.monotonic())
            self.history.append(record)
            self._publish_died(record)
            # The dead process's endpoints, until their lease ends (and a stuck one's).
            for key, gids in self._endpoint_gids(name).items():
                ghosts[key] = ghosts.get(key, set()) | gids
            if self._matches is not None:
                self._matches.forget(name)  # its last report was the dead process's
            self._own_matched.pop(name, None)
            extra = resume_parameters(name, self._all_specs, self._driver.latest)
            new = self._start(self.specs[name], extra, f'{name}.restart{record.restart}.log')
            record.pid = new.pid
            self._pending.append((record, new, ghosts))
            if not self._gated or self._rejoin(record, new, ghosts):
                return new
            # Stuck (a new process that never joins, seen once in ~15 runs of the suite on a
            # loaded machine): another one starts where this one would have.
            from .processes import DUMP_SIGNAL
            new.signal(DUMP_SIGNAL)  # its threads' stacks into its log: where it is stuck
            new.wait(DUMP_WAIT_S)
            new.signal(signal.SIGKILL)
            new.wait(RECORD_WAIT_S)
            self._pending = [entry for entry in self._pending if entry[1] is not new]
            limit_s = min(self._retry_s, self._rejoin_timeout_s)
            exit = f'did not rejoin within {limit_s:g} s: killed'

    def _rejoin(self, record: Restart, new, ghosts) -> bool:
        """
        Wait until `new` has rejoined (or died: the caller's next death); False if stuck.

        :raises RestartFailed: the last restart allowed did not rejoin within the timeout
        """
        last = record.restart >= self.max_restarts
        limit_s = self._rejoin_timeout_s if last else min(self._retry_s, self._rejoin_timeout_s)
        deadline = time.monotonic() + limit_s
        while not self.poll() and new.poll() is None:
            if time.monotonic() > deadline:
                missing = '; '.join(self._missing(record.node, ghosts)[:3])
                if not last:
                    self._status('WARN', f'node {record.node} restarted ({record.restart} of '
                                         f'{self.max_restarts}) but did not rejoin within '
                                         f'{limit_s:g} s ({missing}): restarting it again')
                    return False
                raise RestartFailed(f'node {record.node} restarted ({record.restart} of '
                                    f'{self.max_restarts}) but did not rejoin within '
                                    f'{limit_s:g} s: {missing}')
            # The new node's time source needs /clock (best effort): repeat it.
            self._driver.wait(lambda: False, POLL_S)
            self._driver.repeat_clock()
        return True

    def wait_limit(self, timeout_s: float, sim_time_s: float, delta_s: float) -> float:
        """
        Return how long a gate may wait [s wall] at `sim_time_s`: longer just after a restart.

        The orchestrator sees the new process's endpoints before every other node has matched
        them (each participant discovers it on its own, slowly on a loaded machine): for two
        intervals after a restart a gate waits as long as a restart may take, so the first
        messages between the new node and the others do not trip the stall timeout.
        """
        restarts = [r for r in self.history if r.restart is not None]
        if restarts and sim_time_s <= restarts[-1].stamp_s + 2.0 * delta_s:
            return max(timeout_s, self._rejoin_timeout_s)
        return timeout_s

    def poll(self) -> bool:
        """Publish node_restarted for each restarted node now in the graph; True if none wait."""
        still = []
        for record, process, ghosts in self._pending:
            if process.poll() is not None:
                continue  # died again before it rejoined: a death of its own
            if self._rejoined(record.node, ghosts):
                record.rejoined_wall = time.monotonic()
                self._publish_restarted(record)
            else:
                still.append((record, process, ghosts))
        self._pending = still
        return not still

    # --- The graph ------------------------------------------------------------------------

    def _endpoints(self, name: str) -> list[tuple[str, str]]:
        """Return (kind, topic) of every endpoint the node's spec promises, /clock included."""
        spec = self.specs[name]
        return ([('pub', t) for t in spec.publishes]
                + [('sub', t) for t in (CLOCK_TOPIC,) + tuple(spec.subscribes)])

    def _gids(self, name: str, kind: str, topic: str) -> set[bytes]:
        from .rosenv import qualify
        driver = self._driver
        topic = qualify(topic, self._namespace)
        try:
            infos = (driver.get_publishers_info_by_topic(topic) if kind == 'pub'
                     else driver.get_subscriptions_info_by_topic(topic))
        except Exception:  # noqa: BLE001 - the graph changed under the query
            return set()
        return {bytes(info.endpoint_gid) for info in infos
                if info.node_name == name and info.node_namespace == self._namespace}

    def _endpoint_gids(self, name: str) -> dict[tuple[str, str], set[bytes]]:
        return {key: self._gids(name, *key) for key in self._endpoints(name)}

    def _missing(self, name: str, ghosts: Mapping[tuple[str, str], set[bytes]]) -> list[str]:
        """Return what a restarted node's rejoining still waits for (the graph, its matches)."""
        missing = [f'no new {kind} {topic} in the graph' for kind, topic in self._endpoints(name)
                   if not self._gids(name, kind, topic) - ghosts.get((kind, topic), set())]
        if not missing and self._matches is not None and name in self._reporting:
            from .ros.qos import TOPIC_TYPES
            missing = (self._matches.unmatched(self._all_specs, TOPIC_TYPES, [name])
                       or self._matches.peers_rejoined(name, self._all_specs, TOPIC_TYPES,
                                                       self._reporting))
        return missing or ['nothing seen missing']

    def _rejoined(self, name: str, ghosts: Mapping[tuple[str, str], set[bytes]]) -> bool:
        if not all(self._gids(name, *key) - ghosts.get(key, set())
                   for key in self._endpoints(name)):
            return False
        if self._matches is None or name not in self._reporting:
            return True
        # Its own endpoints matched with its peers, and theirs with it (each side matches on
        # its own; theirs still count the dead process's until its lease ends: MatchWatcher).
        from .ros.qos import TOPIC_TYPES
        if self._matches.unmatched(self._all_specs, TOPIC_TYPES, [name]):
            return False
        own = self._own_matched.setdefault(name, time.monotonic())
        if (self._matches.peers_rejoined(name, self._all_specs, TOPIC_TYPES, self._reporting)
                and time.monotonic() - own < PEER_GRACE_S):
            return False  # (a drop and a match between two reports would go unseen: grace)
        self._matches.settle(name)
        del self._own_matched[name]
        return True

    # --- Events and diagnostics -----------------------------------------------------------

    def _publish_died(self, record: Restart) -> None:
        self._event({'event': 'node_died', 'node': record.node, 'stamp': record.stamp_s,
                     'exit': record.exit, 'restart': record.restart,
                     'max_restarts': self.max_restarts})
        what = (f'restarting ({record.restart} of {self.max_restarts})'
                if record.restart is not None else 'not restarted: the run stops')
        self._status('ERROR', f'node {record.node} died ({record.exit}); {what}')

    def _publish_restarted(self, record: Restart) -> None:
        self._event({'event': 'node_restarted', 'node': record.node,
                     'stamp': self._driver.clock_ns / 1e9,
                     'restart': record.restart, 'pid': record.pid,
                     'down_wall_s': round(record.down_wall_s, 3)})
        self._status('WARN', f'node {record.node} restarted ({record.restart} of '
                             f'{self.max_restarts}) after {record.down_wall_s:.2f} s wall')

    def _event(self, event: dict) -> None:
        if self._events_pub is None:
            return
        from .ros.conversions import event_to_msg
        self._events_pub.publish(event_to_msg(event))

    def _status(self, level: str, message: str) -> None:
        if self._diag_pub is None:
            return
        from .ros.conversions import diagnostics_to_msg, nanoseconds_to_stamp
        values = {f'restarts_{name}': self.restarts(name) for name in sorted(self._respawnable)
                  if name in self.specs}
        values['max_restarts'] = self.max_restarts
        stamp = nanoseconds_to_stamp(self._driver.clock_ns)
        self._diag_pub.publish(diagnostics_to_msg(stamp, STATUS_NAME, level, message, values))
