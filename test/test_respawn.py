"""
Respawn (respawn.py): a dead tracker or estimator process is restarted and the run goes on.

- stand-ins (quick): a tracker that kills itself mid-run is restarted while the clock holds,
  the run completes (exit 0), and the bag has the node_died and node_restarted events, the
  orchestrator's /diagnostics status and the report's lines; an estimator that keeps dying is
  restarted `--respawn` times, then the run stops (exit 1) with a last node_died;
- the real nodes on short-3d-2 (`--speed 5`), kill -9 after the first target is reached: of
  the tracker, the run is still exactly the in-process run (the restarted tracker draws the
  noise of the samples it missed; the device hands it the truth the clock waits for); of the
  estimator, every target is still reached within 1 mm (its window of positions is lost, so
  the run differs from there), and it restarted from the run's newest estimate.
"""

import json
import os
from pathlib import Path
import signal
import subprocess
import sys
import threading

import pytest

from needle_steering.bagio import read_bag  # noqa: E402, I100
from needle_steering.core.closed_loop import run_closed_loop  # noqa: E402
from needle_steering.core.report import report_from_record  # noqa: E402
from needle_steering.core.scene_yaml import load_scene  # noqa: E402

from test_orchestrator import run_cli, SCENE, standin_args  # noqa: E402, I100

pytestmark = [pytest.mark.ros]

ROOT = Path(__file__).resolve().parents[1]
SEED = 0
RUN_TIMEOUT_S = 300  # wall, one real run at --speed 5 with a restart, on a loaded machine
NODE_EVENTS = ('node_died', 'node_restarted')


def node_events(bag: Path) -> list[dict]:
    events = [json.loads(m.message.data) for m in read_bag(bag).topic('/needle/events')]
    return [e for e in events if e['event'] in NODE_EVENTS]


def orchestrator_statuses(bag: Path) -> list[tuple[int, str]]:
    return [(status.level, status.message) for m in read_bag(bag).topic('/diagnostics')
            for status in m.message.status if status.name == 'orchestrator']


# --- Stand-ins ---------------------------------------------------------------------------------

@pytest.mark.timeout(2 * RUN_TIMEOUT_S)
def test_dead_tracker_is_restarted_while_the_clock_holds(tmp_path):
    bag = tmp_path / 'bag'
    params = {'ultrasound_tracker': {'die_at': 1.5}}  # SIGKILL itself; not once restarted
    result = run_cli([str(SCENE), '--record', str(bag)] + standin_args(params, tmp_path))
    assert result.returncode == 0, result.stderr
    # Seen at the first clock step past 1.5 s: one interval (1 s) on at full speed.
    assert 'node ultrasound_tracker died at 2.00 s' in result.stderr
    assert 'restarted (1 of 3)' in result.stderr
    died, restarted = node_events(bag)
    assert died['event'] == 'node_died' and died['node'] == 'ultrasound_tracker'
    assert died['exit'] == 'killed by SIGKILL' and died['restart'] == 1
    assert restarted['event'] == 'node_restarted' and restarted['restart'] == 1
    assert restarted['pid'] == json.loads(
        (bag / 'logs' / 'processes.json').read_text())[1]['pid']
    # Lockstep: no simulated time passed while the tracker was down.
    assert died['stamp'] == restarted['stamp'] == 2.0
    levels = [level for level, message in orchestrator_statuses(bag)]
    assert levels == [2, 1]  # ERROR at the death, WARN once restarted
    assert (bag / 'logs' / 'ultrasound_tracker.restart1.log').exists()
    assert 'node ultrasound_tracker died at 2.0' in result.stdout  # the report's line
    assert 'targets reached 2/2' in result.stdout


@pytest.mark.timeout(2 * RUN_TIMEOUT_S)
def test_a_restarted_tracker_that_never_rejoins_is_restarted_again(tmp_path):
    bag = tmp_path / 'bag'
    hung = tmp_path / 'hung'
    # The first restarted stand-in hangs before it offers an endpoint; the next one does not.
    params = {'ultrasound_tracker': {'die_at': 1.5, 'hang_once': str(hung)}}
    result = run_cli([str(SCENE), '--record', str(bag), '--rejoin-retry', '5']
                     + standin_args(params, tmp_path))
    assert result.returncode == 0, result.stderr
    assert hung.exists()
    events = node_events(bag)
    first, *stuck, restarted = events
    assert first['exit'] == 'killed by SIGKILL' and first['restart'] == 1
    # The hung one, and any other not back within 5 s on a loaded machine: killed, again.
    assert stuck and all(e['event'] == 'node_died' for e in stuck)
    assert {e['exit'] for e in stuck} == {'did not rejoin within 5 s: killed'}
    assert [e['restart'] for e in stuck] == list(range(2, len(stuck) + 2))
    assert restarted['event'] == 'node_restarted' and restarted['restart'] == len(stuck) + 1
    assert {e['stamp'] for e in events} == {2.0}  # lockstep: the clock held throughout
    assert 'restarting it again' in orchestrator_statuses(bag)[1][1]
    # Before it was killed, the stuck process wrote where it was (SIGUSR1: faulthandler).
    stuck_log = (bag / 'logs' / 'ultrasound_tracker.restart1.log').read_text()
    assert 'standin_node.py' in stuck_log and 'in __init__' in stuck_log, stuck_log
    assert 'targets reached 2/2' in result.stdout


@pytest.mark.timeout(2 * RUN_TIMEOUT_S)
def test_restarts_are_limited_then_the_run_stops(tmp_path):
    bag = tmp_path / 'bag'
    # The stand-in estimator dies again as soon as it sees the clock past die_at.
    params = {'curvature_estimator': {'die_at': 1.5}}
    result = run_cli([str(SCENE), '--record', str(bag), '--respawn', '2']
                     + standin_args(params, tmp_path))
    assert result.returncode == 1, result.stderr
    assert 'node curvature_estimator died (killed by SIGKILL)' in result.stderr
    died = [e for e in node_events(bag) if e['event'] == 'node_died']
    assert [e['restart'] for e in died] == [1, 2, None]
    assert 'not restarted: the run stops' in orchestrator_statuses(bag)[-1][1]
    assert not read_bag(bag).recovered  # closed properly


# --- The real nodes ---------------------------------------------------------------------------

class EventProbe:
    """A node on the run's graph that counts target_reached events."""

    def __init__(self, context) -> None:
        from rclpy.node import Node
        from std_msgs.msg import String

        from needle_steering.ros.qos import TOPIC_QOS
        self.node = Node('respawn_probe', context=context)
        self._lock = threading.Lock()
        self.reached = 0
        self.node.create_subscription(String, '/needle/events', self._on_event,
                                      TOPIC_QOS['/needle/events'])

    def _on_event(self, msg) -> None:
        if json.loads(msg.data).get('event') == 'target_reached':
            with self._lock:
                self.reached += 1

    def count(self) -> int:
        with self._lock:
            return self.reached


def run_and_kill(victim: str, tmp_path: Path, context, spin, wait_for) -> tuple[Path, str]:
    """Run short-3d-2 at --speed 5, kill -9 `victim` once a target is reached; return the bag."""
    probe = EventProbe(context)
    spin(probe.node)
    bag = tmp_path / 'bag'
    out = tmp_path / 'stderr.txt'
    argv = [sys.executable, '-m', 'needle_steering.cli', 'run', str(SCENE), '--seed', str(SEED),
            '--record', str(bag), '--speed', '5', '--domain-id', os.environ['ROS_DOMAIN_ID'],
            # A loaded machine may hold a replanning update longer than the default 5 s a
            # silent node may hold the clock; the restart resets the wait anyway.
            '--stall-timeout', '120']
    with out.open('w') as err:
        proc = subprocess.Popen(argv, cwd=ROOT, stdin=subprocess.DEVNULL,
                                stdout=subprocess.DEVNULL, stderr=err)
        try:
            assert wait_for(lambda: probe.count() >= 1 or proc.poll() is not None,
                            timeout_s=RUN_TIMEOUT_S), 'no target reached'
            assert proc.poll() is None, out.read_text()
            pids = {p['name']: p['pid'] for p in
                    json.loads((bag / 'logs' / 'processes.json').read_text())}
            os.kill(pids[victim], signal.SIGKILL)
            code = proc.wait(timeout=RUN_TIMEOUT_S)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    stderr = out.read_text()
    assert code == 0, stderr
    return bag, stderr


def bag_report(bag: Path) -> dict:
    out = bag.parent / 'report.json'
    subprocess.run([sys.executable, '-m', 'needle_steering.cli', 'report', str(bag), '--json',
                    str(out)], check=True, capture_output=True, timeout=120, cwd=ROOT)
    return json.loads(out.read_text())


@pytest.mark.slow
@pytest.mark.timeout(2 * RUN_TIMEOUT_S)
def test_killed_tracker_restarts_and_the_run_is_the_in_process_run(
        tmp_path, ros_context, spin, wait_for):
    bag, stderr = run_and_kill('ultrasound_tracker', tmp_path, ros_context, spin, wait_for)
    assert 'fell silent' not in stderr, stderr  # the clock waited for the restart, not longer
    report = bag_report(bag)
    events = report['node_events']
    # A restarted process that did not rejoin in time is killed and restarted (respawn.py).
    assert ([e['event'] for e in events]
            == ['node_died'] * (len(events) - 1) + ['node_restarted']), events
    contents = read_bag(bag)  # complete: closed by its recorder
    assert not contents.recovered
    stamps = sorted({m.message.header.stamp.sec * 10**9 + m.message.header.stamp.nanosec
                     for m in contents.topic('/needle/tip_pose')})
    assert stamps == [k * 40_000_000 for k in range(len(stamps))]  # no sample lost
    log = (bag / 'logs' / f'ultrasound_tracker.restart{events[-1]["restart"]}.log').read_text()
    assert 'resumed at sample' in log
    simulated = report_from_record(run_closed_loop(load_scene(SCENE), strategy='multi',
                                                   seed=SEED, delta=1.0))
    for ros, sim in zip(report['targets'], simulated['targets'], strict=True):
        assert ros['reached'] and sim['reached']
        assert ros['reach_time_s'] == sim['reach_time_s']
        assert ros['error_m'] == pytest.approx(sim['error_m'], abs=1e-9)


@pytest.mark.slow
@pytest.mark.timeout(2 * RUN_TIMEOUT_S)
def test_killed_estimator_restarts_from_the_newest_estimate(tmp_path, ros_context, spin,
                                                            wait_for):
    bag, stderr = run_and_kill('curvature_estimator', tmp_path, ros_context, spin, wait_for)
    report = bag_report(bag)
    assert [e['event'] for e in report['node_events']] == ['node_died', 'node_restarted']
    assert all(t['reached'] and t['error_m'] <= 1e-3 for t in report['targets']), report
    assert not read_bag(bag).recovered
    log = (bag / 'logs' / 'curvature_estimator.restart1.log').read_text()
    assert 'resumed at' in log and 'from kappa_max' in log
