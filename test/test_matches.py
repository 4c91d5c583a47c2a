"""
Endpoint matches (ros/matches.py): the table's expectations and the orchestrator's watcher.

The clock starts only once every node reports each of its endpoints matched as ros/graph.py
promises; a restarted node is back once its peers' counts show they matched it (above the
table's while the dead process still counts, or back at it after it went).
"""

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

from needle_steering.ros import graph
from needle_steering.ros.matches import MatchWatcher
from needle_steering.ros.qos import TOPIC_TYPES

SPECS = graph.NODE_SPECS


class FakeNode:
    """Just enough of a node for the watcher: it subscribes, nothing arrives by itself."""

    def create_subscription(self, *args, **kwargs):
        """Return no subscription: reports are handed in by the test."""
        return None


def report(name: str, counts: dict) -> DiagnosticArray:
    """Return a node's report of its matched counts, as MatchReporter publishes it."""
    values = [KeyValue(key=f'{kind} {topic}', value=str(n)) for (kind, topic), n in counts.items()]
    return DiagnosticArray(status=[DiagnosticStatus(name=name, values=values)])


def complete(name: str, extra: int = 0) -> dict:
    """Return a node's counts with every endpoint matched as the table promises (+ extra)."""
    return {key: n + extra for key, n in
            graph.expected_matches(graph.SPECS[name], SPECS, set(TOPIC_TYPES)).items()}


def test_expected_matches_follow_the_table():
    recorded = set(TOPIC_TYPES)
    tracker = graph.expected_matches(graph.SPECS['ultrasound_tracker'], SPECS, recorded)
    # The tracked tip: the estimator, the replanner and the recorder.
    assert tracker[('pub', graph.TIP_POSE)] == 3
    assert tracker[('sub', graph.SIM_TIP_POSE)] == 1  # the device's
    replanner = graph.expected_matches(graph.SPECS['replanner'], SPECS, recorded)
    assert replanner[('pub', graph.COMMAND)] == 2  # the device and the recorder
    assert replanner[('sub', graph.JOINT_STATES)] == 1
    # Every endpoint of the table is expected to match someone.
    assert all(n >= 1 for spec in SPECS
               for n in graph.expected_matches(spec, SPECS, recorded).values())


def test_the_clock_waits_for_every_node_and_pair():
    watcher = MatchWatcher(FakeNode())
    missing = watcher.unmatched(SPECS, TOPIC_TYPES)
    assert len(missing) == 4 and all('has not reported' in m for m in missing)
    for spec in SPECS:
        watcher._on_report(report(spec.name, complete(spec.name)))
    assert watcher.unmatched(SPECS, TOPIC_TYPES) == []
    short = complete('curvature_estimator')
    short[('sub', graph.TIP_POSE)] = 0  # its tip subscription has not matched the tracker yet
    watcher._on_report(report('curvature_estimator', short))
    assert watcher.unmatched(SPECS, TOPIC_TYPES) == [
        f'curvature_estimator: sub {graph.TIP_POSE} matched 0 of 1']
    # A node left out (a stand-in from another module) is not waited for.
    assert watcher.unmatched(SPECS, TOPIC_TYPES, ['replanner']) == []


def test_a_restarted_node_is_back_once_its_peers_matched_it():
    watcher = MatchWatcher(FakeNode())
    for spec in SPECS:
        watcher._on_report(report(spec.name, complete(spec.name)))
    names = [spec.name for spec in SPECS]
    watcher.forget('ultrasound_tracker')  # died: its peers still count the dead process
    assert watcher.unmatched(SPECS, TOPIC_TYPES, ['ultrasound_tracker'])
    watcher._on_report(report('ultrasound_tracker', complete('ultrasound_tracker')))
    assert watcher.unmatched(SPECS, TOPIC_TYPES, ['ultrasound_tracker']) == []
    # The estimator's and the replanner's subscriptions of its topics, the device's publisher
    # of the truth: none has changed yet (each may still be matched with the dead process).
    waiting = watcher.peers_rejoined('ultrasound_tracker', SPECS, TOPIC_TYPES, names)
    assert any(w.startswith('curvature_estimator: sub /needle/tip_pose') for w in waiting)
    assert any(w.startswith('insertion_device: pub /sim/tip_pose') for w in waiting)
    # Dead and new process together, then the dead one gone: both read as matched.
    for name in ('curvature_estimator', 'replanner'):
        watcher._on_report(report(name, complete(name, extra=1)))
    device = complete('insertion_device')
    for topic in (graph.SIM_TIP_POSE, graph.SIM_TARGETS):
        device[('pub', topic)] -= 1  # the dead one's subscriptions went first
    watcher._on_report(report('insertion_device', device))
    assert watcher.peers_rejoined('ultrasound_tracker', SPECS, TOPIC_TYPES, names)
    watcher._on_report(report('insertion_device', complete('insertion_device')))
    assert watcher.peers_rejoined('ultrasound_tracker', SPECS, TOPIC_TYPES, names) == []
