"""
The graph of a lockstep run, as the orchestrator brings it up (orchestrator.ClosedLoopRun).

Before the clock starts, every node of ros/graph.py must be present with its endpoints, every
topic a node subscribes to published, /clock matched by every node, every recorded topic
matched by its publishers (`missing`), and every pair of endpoints matched on both sides as
the nodes report it themselves (`unmatched`, ros/matches.py). A managed node (the device) is
configured and activated through its lifecycle services, each state checked (`bring_up`).
`snapshot_graph` keeps the live endpoints in the run's graph.json.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
import contextlib
from pathlib import Path
import time

from .cmdline import write_log_json
from .ros.graph import NodeSpec
from .rosenv import qualify

TRANSITION_TIMEOUT_S = 30.0    # wall [s] for a managed node to answer a lifecycle transition
RESEND_S = 5.0                 # wall [s] before an unanswered transition is asked again


class RunGraph:
    """What a run's graph still lacks, and the bring-up of its managed nodes."""

    def __init__(self, specs: Sequence[NodeSpec], namespace: str, log_dir: Path,
                 wait: Callable[[object, Callable[[], bool], float], bool]) -> None:
        """
        Check the graph of these nodes, under `namespace`; graph.json goes to `log_dir`.

        :param wait: wait(driver, predicate, timeout [s]) -> whether it came true, spinning
            the driver and watching the processes (ClosedLoopRun._wait)
        """
        self.specs = tuple(specs)
        self.namespace = namespace
        self.log_dir = log_dir
        self._wait = wait
        self._graph: dict[str, dict] = {}
        self.matches = None  # ros/matches.MatchWatcher, once the driver exists

    def qualified(self, topic: str) -> str:
        """Return a topic of ros/graph.py as it is named in this run's graph."""
        return qualify(topic, self.namespace)

    def present(self, driver) -> set[str]:
        """Return the names of the nodes of this run's namespace in the graph."""
        namespace = self.namespace
        return {name for name, ns in driver.get_node_names_and_namespaces() if ns == namespace}

    def missing(self, driver) -> list[str]:
        """
        Return what the graph still lacks, from the orchestrator's view; [] when connected.

        Every node present with the endpoints of its spec, every topic a node subscribes to
        published by someone, /clock matched by every node, and every recorded topic matched
        by as many publishers as the specs promise.
        """
        from .ros.qos import TOPIC_TYPES
        recorded = {self.qualified(t) for t in TOPIC_TYPES}
        missing = []
        present = self.present(driver)
        publishers_of: dict[str, int] = {}
        for spec in self.specs:
            for topic in spec.publishes:
                publishers_of[self.qualified(topic)] = (
                    publishers_of.get(self.qualified(topic), 0) + 1)
            if spec.name not in present:
                missing.append(f'node {spec.name} is not in the graph')
                continue
            subs, pubs = self.endpoints(driver, spec.name)
            clock = self.qualified('/clock')
            missing += [f'{spec.name} does not subscribe to {t}'
                        for t in [clock] + [self.qualified(t) for t in spec.subscribes]
                        if t not in subs]
            missing += [f'{spec.name} does not publish {t}'
                        for t in map(self.qualified, spec.publishes) if t not in pubs]
            missing += [f'nobody publishes {t} ({spec.name} subscribes to it)'
                        for t in sorted(subs) if t in recorded and t != clock
                        and driver.count_publishers(t) == 0]
        if driver.clock_subscribers < len(self.specs):
            missing.append(f'/clock matched {driver.clock_subscribers} of '
                           f'{len(self.specs)} subscriptions')
        for topic, matched in driver.matched_publishers().items():
            expected = publishers_of.get(topic, 0)
            if matched < expected:
                missing.append(f'recording {topic}: matched {matched} of {expected} publishers')
        return missing

    def reporting(self) -> list[str]:
        """Return the nodes that report their endpoint matches: the project's own modules."""
        from .ros.graph import SPECS
        return [spec.name for spec in self.specs
                if spec.name in SPECS and spec.module == SPECS[spec.name].module]

    def unmatched(self) -> list[str]:
        """
        Return the endpoints that have not matched their peers yet, as the nodes report them.

        A node started from another module (`--node`) does not report; its peers' reports
        still cover the pairs it is in.
        """
        from .ros.qos import TOPIC_TYPES
        if self.matches is None:
            return []
        return self.matches.unmatched(self.specs, TOPIC_TYPES, self.reporting())

    def endpoints(self, driver, name: str) -> tuple[set[str], set[str]]:
        namespace = self.namespace
        try:
            subs = driver.get_subscriber_names_and_types_by_node(name, namespace)
            pubs = driver.get_publisher_names_and_types_by_node(name, namespace)
        except Exception:  # noqa: BLE001 - the node left the graph between the two queries
            return set(), set()
        return {t for t, _ in subs}, {t for t, _ in pubs}

    def snapshot_graph(self, driver, when: str) -> None:
        """Add the live endpoints of every node to graph.json in the log directory."""
        graph = {}
        for spec in self.specs:
            subs, pubs = self.endpoints(driver, spec.name)
            if subs or pubs:
                graph[spec.name] = {'subscribes': sorted(subs), 'publishes': sorted(pubs)}
        self._graph[when] = graph
        write_log_json(self.log_dir / 'graph.json', self._graph)

    # --- Managed nodes ------------------------------------------------------------------------

    def _service(self, name: str, service: str) -> str:
        return qualify(f'/{name}/{service}', self.namespace)

    def is_managed(self, driver, spec: NodeSpec) -> bool | None:
        """
        Return whether a node of the run is a lifecycle node (None: not known yet).

        A managed spec's node (the device) offers ~/change_state; a stand-in started in its
        place (`--node`) is a plain node, whose endpoints are there from the start.
        """
        if not spec.managed:
            return False
        if spec.name not in self.present(driver):
            return None
        with contextlib.suppress(Exception):  # left the graph meanwhile
            services = {n for n, _ in driver.get_service_names_and_types_by_node(
                spec.name, self.namespace)}
            if self._service(spec.name, 'change_state') in services:
                return True
            _, pubs = self.endpoints(driver, spec.name)
            if all(self.qualified(t) in pubs for t in spec.publishes):
                return False
        return None

    def _transition(self, driver, change, get, transition, goal: int, timeout: float) -> bool:
        """
        Ask for a lifecycle transition until the node is in state `goal`; False if it is not.

        A request can be lost while discovery is still matching the service's endpoints
        (`service_is_ready` also counts a killed process's server until its lease ends). So
        an unanswered one is followed every `RESEND_S` by a question of the state, and asked
        again only when the node answers that and is not there yet: a node busy with the
        first request answers neither, and is left to finish it rather than queue copies.
        """
        from lifecycle_msgs.srv import ChangeState

        deadline = time.monotonic() + timeout
        future = change.call_async(ChangeState.Request(transition=transition))
        while True:
            left = deadline - time.monotonic()
            if left <= 0.0:
                return False
            if self._wait(driver, future.done, min(RESEND_S, left)):
                return future.result().success or \
                    self._state(driver, get, RESEND_S) == goal
            state = self._state(driver, get, max(min(RESEND_S, deadline - time.monotonic()),
                                                 0.0))
            if state == goal:
                return True
            if state is not None:       # the request was lost: ask again
                change.remove_pending_request(future)
                future = change.call_async(ChangeState.Request(transition=transition))

    def _state(self, driver, get, timeout: float) -> int | None:
        """Return the node's lifecycle state id, None when it does not answer in `timeout`."""
        from lifecycle_msgs.srv import GetState

        future = get.call_async(GetState.Request())
        if self._wait(driver, future.done, timeout):
            return future.result().current_state.id
        get.remove_pending_request(future)
        return None

    def bring_up(self, driver, spec: NodeSpec, timeout: float = TRANSITION_TIMEOUT_S) -> None:
        """
        Configure and activate a managed node (lifecycle_msgs services), checking its state.

        Its ~/transition_event is recorded: the bag's recorder is matched with it first.

        :param timeout: wall [s] for each step to be answered
        :raises NodeDied: a node process exited meanwhile
        :raises RuntimeError: a transition failed or was not answered
        """
        from lifecycle_msgs.msg import State, Transition
        from lifecycle_msgs.srv import ChangeState, GetState

        events = self.qualified(f'/{spec.name}/transition_event')
        if not self._wait(driver, lambda: driver.matched_publishers().get(events, 0) >= 1,
                          timeout):
            raise RuntimeError(f'{spec.name}: its transition_event did not match the recorder')
        change = driver.create_client(ChangeState, self._service(spec.name, 'change_state'))
        get = driver.create_client(GetState, self._service(spec.name, 'get_state'))
        try:
            if not self._wait(driver, lambda: change.service_is_ready() and
                              get.service_is_ready(), timeout):
                raise RuntimeError(f'{spec.name}: lifecycle services not available')
            steps = ((Transition.TRANSITION_CONFIGURE, State.PRIMARY_STATE_INACTIVE),
                     (Transition.TRANSITION_ACTIVATE, State.PRIMARY_STATE_ACTIVE))
            for transition, goal in steps:
                if not self._transition(driver, change, get, Transition(id=transition), goal,
                                        timeout):
                    raise RuntimeError(f'{spec.name}: lifecycle transition {transition} failed')
                future = get.call_async(GetState.Request())
                if not self._wait(driver, future.done, timeout):
                    raise RuntimeError(f'{spec.name}: get_state not answered')
                state = future.result().current_state
                if state.id != goal:
                    raise RuntimeError(f'{spec.name}: in state {state.label}, not {goal}')
        finally:
            driver.destroy_client(change)
            driver.destroy_client(get)
