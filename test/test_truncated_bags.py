"""
Crash-safe bags: a recording cut mid-chunk, without metadata.yaml, is still reported and replayed.

The bag holds a short closed-loop run of short-3d-2 with a message of every contract topic type
(qos.TOPIC_TYPES), serialized by rclpy and written with bagio.BagWriter in small chunks, in
the time order a recorder sees them. Cutting the .mcap inside a chunk and deleting
metadata.yaml is what a recorder killed mid-chunk leaves behind. `needle-steering report`
and `needle-steering replay` must then recover every complete chunk (the counts are checked
against the writer's own chunk index), exit 0 and say how much was lost.
"""

import json
import os
from pathlib import Path
import shutil
import signal
import subprocess
import sys
import threading

import numpy as np
import pytest

from lifecycle_msgs.msg import State, TransitionEvent  # noqa: E402, I100
from mcap.reader import make_reader  # noqa: E402
from rclpy.serialization import serialize_message  # noqa: E402
from std_msgs.msg import Header, String  # noqa: E402

from needle_steering import bagio  # noqa: E402
from needle_steering.cli import main  # noqa: E402
from needle_steering.core.curvature_estimator import CurvatureEstimate  # noqa: E402
from needle_steering.core.datatypes import IntervalCommand  # noqa: E402
from needle_steering.core.duty_cycle import DutyCycleModel  # noqa: E402
from needle_steering.core.kinematics import make_pose  # noqa: E402
from needle_steering.core.scene_yaml import load_scene  # noqa: E402
from needle_steering.ros import conversions as conv  # noqa: E402
from needle_steering.ros.qos import TOPIC_TYPES  # noqa: E402

pytestmark = pytest.mark.ros

ROOT = Path(__file__).resolve().parents[1]
SCENE_FILE = ROOT / 'config' / 'scenes' / 'short-3d-2.yaml'
DURATION_S = 8.0
STEP_NS = 20_000_000          # device and /clock at 50 Hz, the tracker every other step
REACH_S = 6.4                 # the tip is at T1 then
CHUNK_SIZE = 8 * 1024         # [bytes] small, so the run spans many chunks
REPLAY_TIMEOUT_S = 120        # wall [s] for one replay process
NS = 10**9


def tip_at(t: float, target: np.ndarray) -> np.ndarray:
    """Return the tip pose at t [s]: straight from the entry to T1 in REACH_S, then still."""
    return make_pose(np.eye(3), target * min(t / REACH_S, 1.0))


def recorded_run() -> list[tuple[str, int, object]]:
    """
    Return the messages of the run as a recorder logs them: (topic, log time [ns], message).

    Log times are distinct (a topic's offset in ns within each step), so the messages of a
    chunk are exactly those between its first and last log time.
    """
    scene = load_scene(SCENE_FILE)
    t1 = scene.targets[0].position
    out = [('/sim/scene', 1, String(data=SCENE_FILE.read_text()))]
    events = [{'event': 'procedure_started', 'stamp': 0.0, 'strategy': 'multi', 'seed': 4},
              {'event': 'target_reached', 'target': 'T1', 'stamp': REACH_S},
              {'event': 'target_unreachable', 'target': 'T2', 'stamp': REACH_S},
              {'event': 'procedure_done', 'stamp': DURATION_S - 0.02}]
    for event in events:
        out.append(('/needle/events', round(event['stamp'] * NS) + 9, conv.event_to_msg(event)))
    for k in range(round(DURATION_S * NS / STEP_NS)):
        t_ns = k * STEP_NS
        t = t_ns / NS
        stamp = conv.nanoseconds_to_stamp(t_ns)
        pose = tip_at(t, t1)
        out.append(('/clock', t_ns, conv.clock_msg(t)))
        out.append(('/sim/tip_pose', t_ns + 1, conv.pose_to_msg(pose, stamp)))
        out.append(('/sim/targets', t_ns + 2,
                    conv.positions_to_pose_array(scene.target_positions(t), stamp)))
        if k % 2 == 0:
            out.append(('/needle/tip_pose', t_ns + 3, conv.pose_to_msg(pose, stamp)))
            out.append(('/needle/tracker_status', t_ns + 16,
                        conv.tracker_status_to_msg(t_ns, t_ns)))
            # What the orchestrator's truth monitor publishes (ros/targeting_monitor.py).
            error = conv.kappa_to_msg(CurvatureEstimate(
                float(np.linalg.norm(pose[:3, 3] - t1)), 0.0, t, False, None), stamp)
            out.append(('/sim/targeting_error', t_ns + 17, error))
        if t_ns % NS == 0:
            out += interval_messages(scene, t, stamp, pose, t1)
    out.sort(key=lambda m: m[1])
    return out


def interval_messages(scene, t: float, stamp, pose: np.ndarray, t1: np.ndarray) -> list:
    """Return the once-per-interval messages at boundary t [s]."""
    t_ns = round(t * NS)
    positions = scene.target_positions(t)
    command = IntervalCommand(t + 1.0, 1.0, 'insert' if t < REACH_S else 'hold',
                              length=0.005 if t < REACH_S else 0.0, alpha=0.5)
    plan = np.stack([tip_at(s, t1) for s in np.linspace(t, REACH_S, 5)])
    latency = conv.diagnostics_to_msg(stamp, 'replanner', 'OK', 'replanning',
                                      {'replan_latency_s': 0.01 + 0.001 * t,
                                       'deadline_misses': 0})
    return [
        ('/needle/targets', t_ns + 4, conv.positions_to_pose_array(positions, stamp)),
        ('/needle/obstacles', t_ns + 5, conv.obstacles_to_markers(scene.obstacles, stamp)),
        ('/needle/plan', t_ns + 6, conv.poses_to_path(plan, stamp)),
        ('/needle/plan_markers', t_ns + 7, conv.plan_tree_to_markers([plan[:, :3, 3]], stamp)),
        ('/needle/command', t_ns + 8, conv.interval_command_to_msg(command)),
        ('/needle/duty_cycle', t_ns + 9, conv.duty_to_msg(DutyCycleModel(1.1), 0.1, 4, stamp)),
        ('/needle/kappa_max', t_ns + 10, conv.kappa_to_msg(
            CurvatureEstimate(18.0, 0.25, t, True, 18.0), stamp)),
        ('/needle/joint_states', t_ns + 11, conv.joint_state_to_msg(
            float(np.linalg.norm(pose[:3, 3])), 0.0, stamp)),
        ('/diagnostics', t_ns + 12, latency),
        ('/needle/entry_aim', t_ns + 13, conv.pose_to_msg(pose, stamp)),
        ('/insertion_device/transition_event', t_ns + 14,
         TransitionEvent(timestamp=t_ns, start_state=State(id=3, label='active'),
                         goal_state=State(id=3, label='active'))),
        ('/sim/needle_path', t_ns + 15, conv.plan_tree_to_markers([plan[:, :3, 3]], stamp)),
        ('/needle/command_received', t_ns + 18,
         Header(stamp=conv.seconds_to_stamp(t + 1.0), frame_id='queued')),
        ('/needle/update_started', t_ns + 19,
         Header(stamp=conv.seconds_to_stamp(t), frame_id='world')),
    ]


@pytest.fixture(scope='module')
def complete_bag(tmp_path_factory):
    """Write the run's bag; return (bag dir, messages, [(chunk end offset, last log time)])."""
    messages = recorded_run()
    assert {topic for topic, _, _ in messages} == set(TOPIC_TYPES)
    path = tmp_path_factory.mktemp('bags') / 'run'
    # A clock that never advances: chunks close by size only, so the layout is fixed.
    with bagio.BagWriter(path, TOPIC_TYPES, chunk_size=CHUNK_SIZE, clock=lambda: 0.0) as writer:
        for topic, t_ns, msg in messages:
            writer.write(topic, t_ns, serialize_message(msg))
    with (path / 'run_0.mcap').open('rb') as stream:
        indexes = make_reader(stream).get_summary().chunk_indexes
    chunks = [(c.chunk_start_offset, c.chunk_start_offset + c.chunk_length, c.message_end_time)
              for c in indexes]
    assert len(chunks) >= 10
    return path, messages, chunks


def crash(complete: Path, cut: int, where: Path) -> Path:
    """Return a copy of the bag as a killed recorder leaves it: the .mcap cut, no metadata."""
    bag = where / f'crashed_{cut}'
    bag.mkdir()
    data = (complete / 'run_0.mcap').read_bytes()
    (bag / 'run_0.mcap').write_bytes(data[:cut])
    assert not (bag / 'metadata.yaml').exists()
    return bag


def expected_after_cut(messages, chunks, cut):
    """Return the messages of every chunk complete before `cut`, and the chunk count."""
    complete = [end_time for _, end, end_time in chunks if end <= cut]
    last = max(complete, default=-1)
    return [m for m in messages if m[1] <= last], len(complete)


def cuts(chunks, size):
    """Cuts mid-chunk (first, a few inner ones, last), a byte short of a chunk, and the end."""
    mids = [(start + end) // 2 for start, end, _ in chunks]
    return sorted({mids[2], mids[len(mids) // 2], mids[-1], chunks[3][1] - 1,
                   chunks[-1][1] + 1, size - 5})


def counts(messages) -> dict[str, int]:
    out: dict[str, int] = {}
    for topic, _, _ in messages:
        out[topic] = out.get(topic, 0) + 1
    return out


def test_report_recovers_every_complete_chunk(complete_bag, tmp_path, capsys):
    path, messages, chunks = complete_bag
    size = (path / 'run_0.mcap').stat().st_size
    assert main(['report', str(path)]) == 0
    assert 'was not closed' not in capsys.readouterr().out
    for cut in cuts(chunks, size):
        bag = crash(path, cut, tmp_path)
        expected, complete = expected_after_cut(messages, chunks, cut)
        contents = bagio.read_bag(bag)
        assert contents.recovered
        assert contents.counts == {**dict.fromkeys(contents.types, 0), **counts(expected)}
        loss = contents.loss
        assert (loss.messages_recovered, loss.chunks_recovered) == (len(expected), complete)
        assert loss.bytes_total == cut and loss.summary_missing == (cut < size - 8)
        assert 0 < loss.bytes_lost <= cut - max(end for _, end, _ in chunks if end <= cut)
        out = tmp_path / f'report_{cut}.json'
        assert main(['report', str(bag), '--json', str(out)]) == 0
        text = capsys.readouterr().out
        assert text.splitlines()[0].startswith(
            f'bag {bag} was not closed by its recorder: recovered {len(expected)} messages in '
            f'{complete} chunks; {loss.bytes_lost} of {cut} bytes unreadable')
        report = json.loads(out.read_text())
        tips = [t for topic, t, _ in expected if topic == '/sim/tip_pose']
        done = any(topic == '/needle/events' and t > (DURATION_S - 0.1) * NS
                   for topic, t, _ in expected)
        # Up to the fault: the duration ends at procedure_done, else at the last tip sample.
        assert report['duration_s'] == pytest.approx(
            DURATION_S - 0.02 if done else (tips[-1] - 1) / NS, abs=1e-9)
        reached = report['targets'][0]
        assert reached['reached'] == (max(tips) > REACH_S * NS)
        if reached['reached']:
            assert reached['error_m'] == pytest.approx(0.0, abs=1e-9)


def test_report_of_a_bag_cut_inside_its_first_chunk(complete_bag, tmp_path, capsys):
    """Nothing complete to read: no truth, so exit 2 with one line, after the loss line."""
    path, _, chunks = complete_bag
    bag = crash(path, (chunks[0][0] + chunks[0][1]) // 2, tmp_path)
    assert main(['report', str(bag)]) == 2
    captured = capsys.readouterr()
    assert 'recovered 0 messages in 0 chunks' in captured.out
    assert captured.err.count('\n') == 1 and 'no /sim/tip_pose messages' in captured.err


def replay(bag: Path, *extra: str) -> subprocess.CompletedProcess:
    """Run `needle-steering replay` in a process of its own, on this test run's graph."""
    return subprocess.run(
        [sys.executable, '-m', 'needle_steering.cli', 'replay', str(bag),
         '--domain-id', os.environ['ROS_DOMAIN_ID'], *extra],
        capture_output=True, text=True, timeout=REPLAY_TIMEOUT_S, cwd=bag.parent)


@pytest.mark.slow
@pytest.mark.timeout(2 * REPLAY_TIMEOUT_S)
def test_replay_recovers_every_complete_chunk(complete_bag, tmp_path):
    path, messages, chunks = complete_bag
    size = (path / 'run_0.mcap').stat().st_size
    for cut in cuts(chunks, size)[:2]:
        bag = crash(path, cut, tmp_path)
        expected, complete = expected_after_cut(messages, chunks, cut)
        loss = bagio.read_bag(bag).loss
        result = replay(bag, '--speed', 'max')
        assert result.returncode == 0, result.stderr
        assert 'Traceback' not in result.stderr
        assert (f'bag {bag} was not closed by its recorder: replaying the {len(expected)} '
                f'messages of {complete} complete chunks') in result.stderr
        assert f'{loss.bytes_lost} of {cut} bytes' in result.stderr
        # The recorded /clock is replayed as it is: one item per recovered message.
        assert f'published {len(expected)} messages' in result.stderr
        shutil.rmtree(bag)


@pytest.mark.slow
@pytest.mark.timeout(2 * REPLAY_TIMEOUT_S)
def test_replayed_recovery_reaches_a_subscriber(complete_bag, tmp_path, ros_context, spin,
                                                wait_for):
    """A node on the graph gets every recovered message of the reliable interval topics."""
    from rclpy.node import Node

    from needle_steering.ros.qos import TOPIC_QOS

    path, messages, chunks = complete_bag
    cut = (chunks[len(chunks) // 2][0] + chunks[len(chunks) // 2][1]) // 2
    bag = crash(path, cut, tmp_path)
    expected, _ = expected_after_cut(messages, chunks, cut)
    topics = ('/needle/events', '/needle/command', '/needle/kappa_max')
    node = Node('replay_probe', context=ros_context)
    received = {topic: [] for topic in topics}
    lock = threading.Lock()

    def keep(topic, msg):
        with lock:
            received[topic].append(msg)

    for topic in topics:
        node.create_subscription(conv.message_type(TOPIC_TYPES[topic]), topic,
                                 lambda msg, topic=topic: keep(topic, msg), TOPIC_QOS[topic])
    spin(node)
    result = replay(bag, '--speed', '20', '--topics', *topics, '--wait-for', 'replay_probe')
    assert result.returncode == 0, result.stderr
    want = counts(m for m in expected if m[0] in topics)
    assert wait_for(lambda: {t: len(v) for t, v in received.items()} == want, timeout_s=10.0), (
        {t: len(v) for t, v in received.items()}, want)
    with lock:
        events = [json.loads(m.data)['event'] for m in received['/needle/events']]
    assert events == [json.loads(m.data)['event'] for t, _, m in expected
                      if t == '/needle/events']


# --- A real recorder killed mid-run ----------------------------------------------------------

RUN_TIMEOUT_S = 240  # wall [s]


def _reference_count(mcap_path: Path) -> int:
    """Messages mcap's own non-seeking reader gets out of a crashed file before it fails."""
    from mcap.reader import NonSeekingReader

    count = 0
    with mcap_path.open('rb') as stream:
        try:
            for _ in NonSeekingReader(stream).iter_messages(log_time_order=False):
                count += 1
        except Exception:  # noqa: BLE001 - a truncated file ends in some parse error
            pass
    return count


@pytest.mark.slow
@pytest.mark.timeout(2 * RUN_TIMEOUT_S)
def test_orchestrator_killed_mid_run(tmp_path, ros_context, spin, wait_for, capsys):
    """
    Kill -9 `needle-steering run` itself (the recorder): its nodes exit, the bag is read.

    The bag then has no metadata.yaml and an .mcap without summary or footer, cut wherever the
    writer was; report and replay recover every complete chunk of it.
    """
    from rclpy.node import Node
    from sensor_msgs.msg import JointState

    from needle_steering.ros.qos import JOINT_STATES_TOPIC, TOPIC_QOS

    depth = [0.0]
    probe = Node('recorder_kill_probe', context=ros_context)
    probe.create_subscription(JointState, JOINT_STATES_TOPIC,
                              lambda msg: depth.__setitem__(0, max(depth[0], msg.position[0])),
                              TOPIC_QOS[JOINT_STATES_TOPIC])
    spin(probe)
    bag = tmp_path / 'bag'
    with (tmp_path / 'run.log').open('w') as log:
        proc = subprocess.Popen(
            # At most 4x (lockstep, exact): at full speed the needle is 8 mm deep within a
            # wall second, maybe before this probe has discovered the device.
            [sys.executable, '-m', 'needle_steering.cli', 'run', str(SCENE_FILE), '--record',
             str(bag), '--domain-id', os.environ['ROS_DOMAIN_ID'], '--speed', '4'],
            cwd=ROOT, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT)
        try:
            assert wait_for(lambda: depth[0] >= 0.008 or proc.poll() is not None,
                            timeout_s=RUN_TIMEOUT_S)
            # Then one more chunk on disk (the writer flushes each wall second), so the part
            # of the bag that survives holds some insertion, however fast the run goes.
            size = (bag / 'bag_0.mcap').stat().st_size
            assert wait_for(lambda: (bag / 'bag_0.mcap').stat().st_size > size
                            or proc.poll() is not None, timeout_s=RUN_TIMEOUT_S)
            assert proc.poll() is None, (tmp_path / 'run.log').read_text()
            proc.send_signal(signal.SIGKILL)
            assert proc.wait(timeout=30) == -signal.SIGKILL
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    nodes = json.loads((bag / 'logs' / 'processes.json').read_text())

    def all_gone():
        for node in nodes:
            try:
                os.kill(node['pid'], 0)
            except ProcessLookupError:
                continue
            return False
        return True

    assert wait_for(all_gone, timeout_s=30.0), 'node processes outlived the orchestrator'
    assert not (bag / 'metadata.yaml').exists()
    contents = bagio.read_bag(bag)
    assert contents.recovered and contents.loss.summary_missing
    loss = contents.loss
    assert loss.messages_recovered == _reference_count(bag / 'bag_0.mcap') > 0
    assert contents.topic('/sim/tip_pose') and contents.topic('/needle/events')
    capsys.readouterr()
    out = tmp_path / 'report.json'
    assert main(['report', str(bag), '--json', str(out)]) == 0
    text = capsys.readouterr().out
    assert text.startswith(f'bag {bag} was not closed by its recorder: recovered '
                           f'{loss.messages_recovered} messages in {loss.chunks_recovered} '
                           f'chunks; {loss.bytes_lost} of {loss.bytes_total} bytes unreadable')
    report = json.loads(out.read_text())
    assert report['insertion_length_m'] > 0.0
    result = replay(bag, '--speed', 'max')
    assert result.returncode == 0, result.stderr
    assert (f'replaying the {loss.messages_recovered} messages of {loss.chunks_recovered} '
            'complete chunks') in result.stderr
