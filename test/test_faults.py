"""
Faults in a ROS run: dead nodes, a silent or lying tracker, a replanner late for its deadline.

Each test runs `needle-steering run short-3d-2 --record` as a process of its own (as users do)
with a fault injected, then reads the bag back:

- kill -9 of each node in turn while the needle is inserting (`--respawn 0`; test_respawn.py
  has the restarts): the needle stops within two intervals (nothing moves at all once the
  device is dead), the orchestrator stops the other nodes, closes the bag and exits 1 naming
  the node, and `report` reads the bag up to the fault;
- the tracker's fault parameters (a 2 s gap, NaN and outlier tip poses): the estimator and the
  replanner reject the bad poses, no insertion is commanded on stale or outlying data (the
  intervals planned in the gap are holds, and the device holds in them), and the procedure
  resumes and completes when data returns;
- the replanner's artificial planning delay in a free-running clock: its commands come after
  their interval began, and the device holds instead of inserting on the old plan;
- discovery: every node process gets loopback discovery and the run's private domain id,
  unless the explicit options say otherwise.

A probe node on the run's graph (this test process's domain) watches /clock and the device's
joint states, so that the kill comes mid-insertion, whatever the machine's speed.
"""

import json
import math
import os
from pathlib import Path
import signal
import subprocess
import sys
import threading

import numpy as np
import pytest
import yaml

from needle_steering import orchestrator as orch  # noqa: E402, I100
from needle_steering.bagio import read_bag  # noqa: E402
from needle_steering.cli import main  # noqa: E402
from needle_steering.core.scene_yaml import load_scene  # noqa: E402
from needle_steering.report_cli import extract_run, report_from_bag  # noqa: E402
from needle_steering.ros import conversions as conv  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[1]
SCENE = ROOT / 'config' / 'scenes' / 'short-3d-2.yaml'
CONFIG = ROOT / 'config' / 'needle_steering.yaml'
DELTA = 1.0                  # [s] the parameters file's interval
TRACKER_PERIOD = 0.04        # [s] 25 Hz
MAX_AGE = 3 * TRACKER_PERIOD  # [s] the procedure's newest-pose age limit (3 samples)
KILL_DEPTH = 0.006           # [m] kill once the needle is this deep: mid-insertion
KILL_SPEED = 4.0             # simulated s per wall s of the runs whose nodes are killed
RUN_TIMEOUT_S = 240          # wall [s] for one run
NS = 10**9


def seconds(stamp) -> float:
    return stamp.sec + stamp.nanosec * 1e-9


def write_params(path: Path, overrides: dict) -> Path:
    """Write the parameters file with some node blocks' values replaced."""
    doc = yaml.safe_load(CONFIG.read_text())
    for node, values in overrides.items():
        doc[f'/**/{node}']['ros__parameters'].update(values)
    path.write_text(yaml.safe_dump(doc))
    return path


def run_command(bag: Path, params: Path, *extra: str) -> list[str]:
    return [sys.executable, '-m', 'needle_steering.cli', 'run', str(SCENE), '--record',
            str(bag), '--params', str(params), '--domain-id', os.environ['ROS_DOMAIN_ID'],
            *extra]


def finish(proc: subprocess.Popen, out: Path) -> tuple[int, str, str]:
    """Wait for a run; return its exit code, stdout and stderr."""
    try:
        code = proc.wait(timeout=RUN_TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return code, (out / 'stdout.txt').read_text(), (out / 'stderr.txt').read_text()


def start(argv: list[str], out: Path) -> subprocess.Popen:
    out.mkdir(parents=True, exist_ok=True)
    return subprocess.Popen(argv, cwd=ROOT, stdin=subprocess.DEVNULL,
                            stdout=(out / 'stdout.txt').open('w'),
                            stderr=(out / 'stderr.txt').open('w'))


def pids(bag: Path) -> dict[str, int]:
    return {p['name']: p['pid'] for p in json.loads((bag / 'logs' / 'processes.json').read_text())}


def assert_all_exited(bag: Path) -> None:
    for name, pid in pids(bag).items():
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)


class Probe:
    """A node on the run's graph: the newest /clock and the device's newest joint state."""

    def __init__(self, context) -> None:
        from rclpy.node import Node
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import JointState

        from needle_steering.ros.qos import JOINT_STATES_TOPIC, TOPIC_QOS

        self.node = Node('fault_probe', context=context)
        self._lock = threading.Lock()
        self.clock_s = -1.0
        self.depth = 0.0
        self.node.create_subscription(Clock, '/clock', self._on_clock, TOPIC_QOS['/clock'])
        self.node.create_subscription(JointState, JOINT_STATES_TOPIC, self._on_joints,
                                      TOPIC_QOS[JOINT_STATES_TOPIC])

    def _on_clock(self, msg) -> None:
        with self._lock:
            self.clock_s = max(self.clock_s, seconds(msg.clock))

    def _on_joints(self, msg) -> None:
        with self._lock:
            self.depth = max(self.depth, msg.position[0])

    def state(self) -> tuple[float, float]:
        with self._lock:
            return self.clock_s, self.depth


def tip_series(contents) -> tuple[np.ndarray, np.ndarray]:
    """Return the true tip's stamps [s] and positions [m] from /sim/tip_pose."""
    msgs = [m.message for m in contents.topic('/sim/tip_pose')]
    stamps = np.array([seconds(m.header.stamp) for m in msgs])
    positions = np.array([[m.pose.position.x, m.pose.position.y, m.pose.position.z]
                          for m in msgs]).reshape(-1, 3)
    order = np.argsort(stamps, kind='stable')
    return stamps[order], positions[order]


def last_motion(stamps: np.ndarray, positions: np.ndarray) -> float:
    """Return the stamp of the last true tip sample that differs from the one before [s]."""
    moved = np.flatnonzero(np.linalg.norm(np.diff(positions, axis=0), axis=1) > 1e-9)
    return float(stamps[moved[-1] + 1]) if moved.size else -math.inf


def diagnostics_values(contents, name: str) -> dict[str, str]:
    """Return the key values of the newest /diagnostics status of one node."""
    return newest_status(contents, name)[1]


def newest_status(contents, name: str) -> tuple[float, dict[str, str]]:
    """Return the stamp [s] and key values of the newest /diagnostics status of one node."""
    stamp, values = -math.inf, {}
    for message in contents.topic('/diagnostics'):
        for status in message.message.status:
            if status.name == name and seconds(message.message.header.stamp) >= stamp:
                stamp = seconds(message.message.header.stamp)
                values = {kv.key: kv.value for kv in status.values}
    return stamp, values


def assert_count_by_status(contents, node: str, key: str, stamps: np.ndarray) -> None:
    """
    Check a node's counter against the events at `stamps` [s] (one per counted message).

    The newest status of the node, at time T, counts every message stamped up to the clock
    step before T (a full-speed run steps one interval: the samples of the step that ends
    at T may come after the status), and at most those stamped up to T.
    """
    at, values = newest_status(contents, node)
    count = int(values[key])
    assert np.sum(stamps <= at - DELTA + 1e-9) <= count <= np.sum(stamps <= at + 1e-9), (
        node, key, count, at)


def commands(contents) -> list:
    """Return the interval commands sent, with their arrival (log) time [s]."""
    out = []
    for message in contents.topic('/needle/command'):
        out.append((message.log_time_ns / NS, conv.interval_command_from_msg(message.message)))
    return out


# --- kill -9 of each node ----------------------------------------------------------------------

@pytest.mark.timeout(2 * RUN_TIMEOUT_S)
@pytest.mark.parametrize('victim', orch.NODE_NAMES)
def test_kill_9_mid_run(victim, tmp_path, ros_context, spin, wait_for, capsys):
    probe = Probe(ros_context)
    spin(probe.node)
    bag = tmp_path / 'bag'
    params = write_params(tmp_path / 'params.yaml', {})
    # At most 4x real time (still lockstep, exact): at full speed the needle reaches the kill
    # depth within a wall second of the start, before the probe may have discovered the device.
    # --respawn 0: every death stops the run (test_respawn.py restarts the tracker and the
    # estimator).
    proc = start(run_command(bag, params, '--speed', str(KILL_SPEED), '--respawn', '0'),
                 tmp_path / 'out')
    try:
        assert wait_for(lambda: probe.state()[1] >= KILL_DEPTH or proc.poll() is not None,
                        timeout_s=RUN_TIMEOUT_S), 'the needle never got inserted'
        assert proc.poll() is None, (tmp_path / 'out' / 'stderr.txt').read_text()
        kill_s, depth = probe.state()
        os.kill(pids(bag)[victim], signal.SIGKILL)
    finally:
        code, stdout, stderr = finish(proc, tmp_path / 'out')
    assert code == 1, stderr
    assert f'node {victim} died (killed by SIGKILL)' in stderr
    assert 'Traceback' not in stderr + stdout
    assert_all_exited(bag)  # the orchestrator stopped the others
    contents = read_bag(bag)
    assert not contents.recovered  # finalized: metadata.yaml and the summary
    clock = [seconds(m.message.clock) for m in contents.topic('/clock')]
    stamps, positions = tip_series(contents)
    moved = last_motion(stamps, positions)
    # The needle stops inserting within two intervals of the kill (the clock stopped soon
    # after it); with the device dead nothing moves after the kill at all.
    assert moved <= kill_s + 2 * DELTA, (kill_s, moved, clock[-1])
    assert clock[-1] <= kill_s + 2 * DELTA
    if victim == 'insertion_device':
        assert stamps[-1] <= clock[-1]
    with capsys.disabled():
        print(f'\n{victim}: killed at {kill_s:.2f} s (depth {depth * 1e3:.1f} mm); the tip last '
              f'moved at {moved:.2f} s ({(moved - kill_s) / DELTA:+.2f} intervals); the clock '
              f'stopped at {clock[-1]:.2f} s')
    # `report` reads the bag up to the fault.
    out = tmp_path / 'report.json'
    assert main(['report', str(bag), '--json', str(out)]) == 0
    report = json.loads(out.read_text())
    assert report['duration_s'] == pytest.approx(stamps[-1], abs=DELTA)
    assert report['insertion_length_m'] >= KILL_DEPTH - 1e-4
    events = [json.loads(m.message.data)['event'] for m in contents.topic('/needle/events')]
    assert events[0] == 'procedure_started' and 'procedure_done' not in events


# --- tracker gap, NaN and outlier poses --------------------------------------------------------

GAP_START, GAP_DURATION = 5.0, 2.0   # [s] during the first insertion
NAN_RATE, OUTLIER_RATE = 0.05, 0.05
OUTLIER_DISTANCE = 0.01              # [m]


@pytest.fixture(scope='module')
def faulty_tracker_run(tmp_path_factory):
    """Run short-3d-2 to the end with the tracker's faults on; return (code, stderr, bag)."""
    tmp = tmp_path_factory.mktemp('tracker_faults')
    bag = tmp / 'bag'
    params = write_params(tmp / 'params.yaml', {'ultrasound_tracker': {
        'fault_gap_start': GAP_START, 'fault_gap_duration': GAP_DURATION,
        'fault_nan_rate': NAN_RATE, 'fault_outlier_rate': OUTLIER_RATE,
        'fault_outlier_distance': OUTLIER_DISTANCE}})
    proc = start(run_command(bag, params, '--stall-timeout', '0.3'), tmp / 'out')
    code, _, stderr = finish(proc, tmp / 'out')
    return code, stderr, bag, read_bag(bag)


def tracked(contents) -> tuple[np.ndarray, np.ndarray]:
    """Return the tracked tip's stamps [s] and positions [m] (NaN kept), in stamp order."""
    msgs = [m.message for m in contents.topic('/needle/tip_pose')]
    stamps = np.array([seconds(m.header.stamp) for m in msgs])
    positions = np.array([[m.pose.position.x, m.pose.position.y, m.pose.position.z]
                          for m in msgs]).reshape(-1, 3)
    order = np.argsort(stamps, kind='stable')
    return stamps[order], positions[order]


@pytest.mark.timeout(2 * RUN_TIMEOUT_S)
def test_tracker_faults_are_injected(faulty_tracker_run):
    code, stderr, _, contents = faulty_tracker_run
    assert code == 0, stderr
    stamps, positions = tracked(contents)
    in_gap = (stamps >= GAP_START - 1e-9) & (stamps < GAP_START + GAP_DURATION - 1e-9)
    assert not in_gap.any()
    assert np.diff(stamps).max() == pytest.approx(GAP_DURATION + TRACKER_PERIOD, abs=1e-6)
    truth_stamps, truth = tip_series(contents)
    true_at = truth[np.searchsorted(truth_stamps, stamps - 1e-9)]
    nan = ~np.isfinite(positions).all(axis=1)
    outlier = ~nan & (np.linalg.norm(np.nan_to_num(positions) - true_at, axis=1)
                      > 0.5 * OUTLIER_DISTANCE)
    assert nan.mean() == pytest.approx(NAN_RATE, abs=0.025)
    assert outlier.mean() == pytest.approx(OUTLIER_RATE, abs=0.025)
    assert_count_by_status(contents, 'ultrasound_tracker', 'fault_nan_poses', stamps[nan])
    assert_count_by_status(contents, 'ultrasound_tracker', 'fault_outlier_poses',
                           stamps[outlier])
    tracker = diagnostics_values(contents, 'ultrasound_tracker')
    assert int(tracker['fault_gap_samples']) == round(GAP_DURATION / TRACKER_PERIOD)


@pytest.mark.timeout(2 * RUN_TIMEOUT_S)
def test_bad_poses_are_rejected_and_no_command_uses_stale_data(faulty_tracker_run):
    code, stderr, _, contents = faulty_tracker_run
    assert code == 0, stderr
    stamps, positions = tracked(contents)
    nan = ~np.isfinite(positions).all(axis=1)
    # Both controller nodes reject every NaN pose (counted in their diagnostics).
    for node in ('curvature_estimator', 'replanner'):
        assert_count_by_status(contents, node, 'poses_rejected', stamps[nan])
    kappa = np.array([m.message.vector.x for m in contents.topic('/needle/kappa_max')])
    kappa0 = load_scene(SCENE).kappa0
    assert np.all(np.isfinite(kappa)) and np.all((kappa > 0.5 * kappa0) & (kappa < 1.5 * kappa0))
    truth_stamps, truth = tip_series(contents)
    true_at = truth[np.searchsorted(truth_stamps, stamps - 1e-9)]
    valid = ~nan
    outlier = valid & (np.linalg.norm(np.nan_to_num(positions) - true_at, axis=1)
                       > 0.5 * OUTLIER_DISTANCE)
    sent = commands(contents)
    stale_holds = outlier_holds = 0
    for _, command in sent:
        issued = command.stamp - DELTA  # planned at the boundary before its interval
        seen = np.flatnonzero(valid & (stamps <= issued + 1e-9))
        newest = seen[-1] if seen.size else None
        if newest is None or issued - stamps[newest] > MAX_AGE + 1e-9:
            assert command.kind == 'hold', f'{command} planned on data from ' \
                f'{stamps[newest] if newest is not None else None}'
            stale_holds += 1
        elif outlier[newest] and command.kind == 'insert':
            pytest.fail(f'{command} planned on an outlier pose at {stamps[newest]:.2f} s')
        elif outlier[newest]:
            outlier_holds += 1
    # Even with the replanner waiting out the gap, no command came after its interval began.
    device = diagnostics_values(contents, 'insertion_device')
    assert int(device['commands_late']) == 0
    gap_planned = [c for _, c in sent if GAP_START + MAX_AGE < c.stamp - DELTA
                   < GAP_START + GAP_DURATION]
    assert gap_planned and all(c.kind == 'hold' for c in gap_planned)
    assert stale_holds >= len(gap_planned)
    # The device held in those intervals: the true tip did not move.
    for command in gap_planned:
        inside = (truth_stamps >= command.stamp) & (truth_stamps <= command.stamp + DELTA)
        assert np.ptp(truth[inside], axis=0).max() < 1e-9, command
    print(f'{len(gap_planned)} intervals planned in the gap, {stale_holds} holds on stale data, '
          f'{outlier_holds} on an outlier; {nan.sum()} NaN and {outlier.sum()} outlier poses')


@pytest.mark.timeout(2 * RUN_TIMEOUT_S)
def test_procedure_resumes_after_the_tracker_faults(faulty_tracker_run, tmp_path, capsys):
    code, stderr, bag, contents = faulty_tracker_run
    assert code == 0, stderr
    assert 'procedure done' in stderr
    assert 'warning: /needle/tracker_status fell silent' in stderr  # its gate
    after_gap = [c for _, c in commands(contents)
                 if c.stamp - DELTA > GAP_START + GAP_DURATION and c.kind == 'insert']
    assert after_gap, 'no insertion after the gap'
    capsys.readouterr()
    out = tmp_path / 'report.json'
    assert main(['report', str(bag), '--json', str(out)]) == 0
    report = json.loads(out.read_text())
    for target in report['targets']:
        assert target['reached'] and target['error_m'] <= 1e-3, target
    assert report['min_obstacle_clearance_m'] > 0.0


# --- a replanner late for its deadline ---------------------------------------------------------

DELAY_FROM, DELAY_FOR = 12.0, 3.0  # [s] boundaries whose planning overruns (after warm-up)
FREE_SPEED = 2.0                  # simulated s per wall s of the free-running clock
DELAY_S = 1.0                     # wall [s] more per update: 2 s simulated, past the interval


@pytest.mark.timeout(2 * RUN_TIMEOUT_S)
def test_late_commands_are_never_executed(tmp_path, capsys):
    bag = tmp_path / 'bag'
    params = write_params(tmp_path / 'params.yaml', {'replanner': {
        'fault_delay_s': DELAY_S, 'fault_delay_start': DELAY_FROM,
        'fault_delay_duration': DELAY_FOR}})
    proc = start(run_command(bag, params, '--free-run', '--speed', str(FREE_SPEED),
                             '--timeout', '90'), tmp_path / 'out')
    code, stdout, stderr = finish(proc, tmp_path / 'out')
    assert code == 0 and 'procedure done' in stderr, stderr
    assert 'the replanner missed' in stderr and 'Traceback' not in stderr + stdout
    contents = read_bag(bag)
    assert not contents.recovered
    assert int(diagnostics_values(contents, 'replanner')['deadline_misses']) >= DELAY_FOR
    step = 0.04  # the clock step: a log time is the orchestrator's clock at arrival
    sent = commands(contents)
    # Late as the device got them (its receipts, needle/command_received): the recorder's copy
    # of a command may come in time while the device's comes after its interval began.
    receipts = {round(seconds(m.message.stamp), 6): m.message.frame_id
                for m in contents.topic('/needle/command_received')}
    end = tip_series(contents)[0][-1]  # the run's last truth stamp [s]
    # Each command whose interval came before the end has its receipt (the last one, sent
    # as the run stops, may not).
    assert all(round(c.stamp, 6) in receipts for _, c in sent if c.stamp <= end), end
    late = [c for _, c in sent if receipts.get(round(c.stamp, 6)) == 'late']
    assert len(late) >= DELAY_FOR
    # Every command the recorder had late, the device had late too.
    assert all(receipts[round(c.stamp, 6)] == 'late' for arrival, c in sent
               if arrival > c.stamp + step and c.stamp <= end)
    # The device's joint state at each interval boundary (it also reports each change of the
    # joint velocities inside an interval: the duty-cycle spins).
    joints = {round(seconds(m.message.header.stamp), 6): m.message.velocity[0]
              for m in contents.topic('/needle/joint_states')
              if abs(seconds(m.message.header.stamp) / DELTA
                     - round(seconds(m.message.header.stamp) / DELTA)) < 1e-9}
    truth_stamps, truth = tip_series(contents)
    # The device held in every interval whose command came late ...
    for command in late:
        assert joints.get(round(command.stamp, 6), 0.0) == 0.0, command
        inside = (truth_stamps >= command.stamp) & (truth_stamps <= command.stamp + DELTA)
        assert np.ptp(truth[inside], axis=0).max() < 1e-9, command
    # ... and every insertion it made was commanded before its interval began.
    arrivals = {round(c.stamp, 6): arrival for arrival, c in sent}
    inserted = [t for t, v in joints.items() if v > 0.0]
    assert inserted, 'nothing was inserted at all'
    for t in inserted:
        assert arrivals[t] <= t + step and receipts[t] == 'queued', (t, arrivals[t])
    refused = int(diagnostics_values(contents, 'insertion_device')['commands_late'])
    assert refused == len(late)
    # The replanner saw from the joint state which motions were not executed, took them back
    # and went on from where the needle was: every target reached, within 1 mm.
    # Which commands the delays make late depends on the wall clock of this free run: when
    # only holds came late there is nothing to take back.
    taken_back = int(diagnostics_values(contents, 'replanner')['commands_not_executed'])
    late_motions = [c for c in late if c.kind != 'hold']
    assert min(1, len(late_motions)) <= taken_back <= len(late_motions), \
        [(c.kind, c.stamp) for c in late]
    report = report_from_bag(extract_run(contents))
    assert all(t['reached'] and t['error_m'] <= 1e-3 for t in report['targets']), report
    with capsys.disabled():
        print(f'\n{len(late)} commands late (up to '
              f'{max(a - c.stamp for a, c in sent):.2f} s after their interval began), '
              f'{refused} refused as late by the device, which held in each; '
              f'{taken_back} motions taken back by the replanner; errors '
              f'{[round(t["error_m"] * 1e3, 3) for t in report["targets"]]} mm')


# --- discovery ---------------------------------------------------------------------------------

class _RecordedProcess:
    """Stands in for a node process: records its environment, then 'exits' at once."""

    started: list = []

    def __init__(self, spec, argv, env, log_path, spawn=False, batch=False) -> None:
        self.spec, self.argv, self.env, self.log_path = spec, list(argv), dict(env), log_path
        self.pid = 0
        # The orchestrator's own process, whose node is up by now (rmw read it at init).
        self.parent_env = {key: os.environ.get(key) for key in (
            'ROS_AUTOMATIC_DISCOVERY_RANGE', 'ROS_STATIC_PEERS')}
        _RecordedProcess.started.append(self)

    name = property(lambda self: self.spec.name)

    def poll(self):
        return 0

    def wait(self, timeout_s):
        return 0

    def signal(self, sig):
        pass

    def log_tail(self, lines=5):
        return ''


@pytest.mark.parametrize('options, expected_range, expected_domain, expected_peers', [
    ([], 'LOCALHOST', None, None),
    (['--discovery-range', 'SUBNET', '--domain-id', '42'], 'SUBNET', '42', None),
    (['--static-peers', '192.0.2.7;192.0.2.8'], 'LOCALHOST', None, '192.0.2.7;192.0.2.8'),
])
def test_every_node_process_gets_private_discovery(options, expected_range, expected_domain,
                                                   expected_peers, tmp_path, monkeypatch,
                                                   capfd):
    """Whatever the caller's environment says, unless the explicit options say otherwise."""
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'SUBNET')
    monkeypatch.setenv('ROS_DOMAIN_ID', '0')
    monkeypatch.setenv('ROS_STATIC_PEERS', '192.0.2.1')
    monkeypatch.setattr(orch, 'NodeProcess', _RecordedProcess)
    _RecordedProcess.started = []
    code = main(['run', str(SCENE), '--record', str(tmp_path / 'bag'), *options])
    assert code == 1  # the stand-in processes 'exit' at once: the run stops, naming one
    assert 'died (exit code 0)' in capfd.readouterr().err
    started = _RecordedProcess.started
    assert [p.name for p in started] == list(orch.NODE_NAMES)
    for process in started:
        assert process.env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == expected_range
        domain = process.env['ROS_DOMAIN_ID']
        if expected_domain is None:
            assert domain != '0' and 1 <= int(domain) <= 99
        else:
            assert domain == expected_domain
        assert process.env.get('ROS_STATIC_PEERS') == expected_peers  # never inherited
        assert Path(process.env['FASTRTPS_DEFAULT_PROFILES_FILE']).is_file()  # discovery
        assert process.parent_env == {'ROS_AUTOMATIC_DISCOVERY_RANGE': expected_range,
                                      'ROS_STATIC_PEERS': expected_peers}
    assert len({p.env['ROS_DOMAIN_ID'] for p in started}) == 1


@pytest.mark.timeout(RUN_TIMEOUT_S)
def test_enforced_security_without_keys_refuses_to_start(tmp_path):
    """SROS2 with ROS_SECURITY_STRATEGY=Enforce and no keystore: nothing starts, one line."""
    env = dict(os.environ, ROS_SECURITY_ENABLE='true', ROS_SECURITY_STRATEGY='Enforce',
               ROS_SECURITY_KEYSTORE=str(tmp_path / 'no-keystore'))
    bag = tmp_path / 'bag'
    result = subprocess.run(run_command(bag, CONFIG), capture_output=True, text=True,
                            timeout=RUN_TIMEOUT_S, cwd=ROOT, env=env)
    assert result.returncode == 1
    assert 'Traceback' not in result.stderr
    assert result.stderr.splitlines()[-1].startswith(
        'needle-steering run: cannot start ROS 2: failed to initialize rcl: SECURITY ERROR')
    assert not bag.exists()
