"""
The real closed loop: `needle-steering run` of the four node processes, recorded and read back.

One run of short-3d-2 (two targets, an obstacle, tissue and tracker noise) with --record, read
with rosbags' AnyReader (independently of the project's bag code) and held to issue 5: every
contract topic with its type, the tracker at 25 Hz in stamp time with no sample lost, the
events, targeting errors, no controller node subscribed to the simulation truth (the live
graph, as the orchestrator logged it), and the same scene and seed in one process
(core.closed_loop, what `needle-steering simulate` runs) reaching the same targets with the
same errors.
"""

import json
from pathlib import Path
import subprocess
import sys

import numpy as np
import pytest

from rosbags.highlevel import AnyReader  # noqa: E402

from needle_steering.core.closed_loop import run_closed_loop  # noqa: E402
from needle_steering.core.report import report_from_record  # noqa: E402
from needle_steering.core.scene_yaml import load_scene  # noqa: E402
from needle_steering.ros.conversions import interval_command_from_msg as conv_command  # noqa
from needle_steering.ros.qos import TOPIC_TYPES  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SCENE = ROOT / 'config' / 'scenes' / 'short-3d-2.yaml'
SEED = 1
RUN_TIMEOUT_S = 300  # wall: startup, about 33 s simulated at 3-10x, shutdown, report
CONTRACT = {
    '/needle/tip_pose': 'geometry_msgs/msg/PoseStamped',
    '/needle/targets': 'geometry_msgs/msg/PoseArray',
    '/needle/obstacles': 'visualization_msgs/msg/MarkerArray',
    '/needle/plan': 'nav_msgs/msg/Path',
    '/needle/events': 'std_msgs/msg/String',
    '/sim/tip_pose': 'geometry_msgs/msg/PoseStamped',
    '/sim/targets': 'geometry_msgs/msg/PoseArray',
    '/clock': 'rosgraph_msgs/msg/Clock',
    '/diagnostics': 'diagnostic_msgs/msg/DiagnosticArray',
}
CONTROLLERS = ('curvature_estimator', 'replanner')

pytestmark = [pytest.mark.ros, pytest.mark.slow, pytest.mark.timeout(2 * RUN_TIMEOUT_S)]


def _seconds(stamp) -> float:
    return stamp.sec + stamp.nanosec * 1e-9


@pytest.fixture(scope='module')
def ros_run(tmp_path_factory):
    """Run the closed loop once; return (the completed process, the bag directory)."""
    bag = tmp_path_factory.mktemp('integration') / 'bag'
    result = subprocess.run(
        [sys.executable, '-m', 'needle_steering.cli', 'run', str(SCENE), '--seed', str(SEED),
         '--record', str(bag)],
        capture_output=True, text=True, timeout=RUN_TIMEOUT_S, cwd=ROOT)
    assert result.returncode == 0, result.stdout + result.stderr
    return result, bag


@pytest.fixture(scope='module')
def recorded(ros_run):
    """Return the bag read with rosbags: {topic: type} and {topic: [(log time, msg)]}."""
    _, bag = ros_run
    with AnyReader([bag]) as reader:
        types = {conn.topic: conn.msgtype for conn in reader.connections}
        messages: dict[str, list] = {topic: [] for topic in types}
        for conn, t_ns, raw in reader.messages():
            messages[conn.topic].append((t_ns, reader.deserialize(raw, conn.msgtype)))
    return types, messages


@pytest.fixture(scope='module')
def bag_report(ros_run):
    """Return the report of the bag (needle-steering report --json)."""
    _, bag = ros_run
    out = bag.parent / 'report.json'
    subprocess.run([sys.executable, '-m', 'needle_steering.cli', 'report', str(bag), '--json',
                    str(out)], check=True, capture_output=True, timeout=120, cwd=ROOT)
    return json.loads(out.read_text())


def test_the_runs_report_is_the_bags(ros_run):
    """`run` reports from what it recorded, without reading the bag: `report BAG` agrees."""
    result, bag = ros_run
    again = subprocess.run([sys.executable, '-m', 'needle_steering.cli', 'report', str(bag)],
                           check=True, capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert 'targets reached' in result.stdout
    assert result.stdout == again.stdout


def test_every_contract_topic_with_its_type(recorded):
    types, messages = recorded
    for topic, msgtype in CONTRACT.items():
        assert types.get(topic) == msgtype, topic
        assert messages[topic], f'no {topic} messages'
    for topic, msgtype in TOPIC_TYPES.items():  # the project's own topics as well
        assert types.get(topic) == msgtype, topic


def test_tracker_at_25_hz_without_loss(recorded):
    _, messages = recorded
    stamps = np.array([_seconds(m.header.stamp) for _, m in messages['/needle/tip_pose']])
    assert np.all(np.diff(stamps) > 0.0)
    period = np.diff(stamps).mean()
    assert period == pytest.approx(0.04, rel=0.02)
    duration = stamps[-1] - stamps[0]
    assert len(stamps) == pytest.approx(25 * duration + 1, rel=0.01)
    assert np.diff(stamps).max() < 0.041  # not one sample missing


def test_events_and_targeting_errors(recorded, bag_report):
    _, messages = recorded
    events = [json.loads(m.data) for _, m in messages['/needle/events']]
    names = [e['event'] for e in events]
    assert names[0] == 'procedure_started' and names[-1] == 'procedure_done'
    reached = [e['target'] for e in events if e['event'] == 'target_reached']
    assert sorted(reached) == ['T1', 'T2']
    for target in bag_report['targets']:
        assert target['reached'] and target['error_m'] <= 1e-3, target


def test_no_controller_subscribes_to_the_truth(ros_run):
    result, bag = ros_run
    graph = json.loads((bag / 'logs' / 'graph.json').read_text())
    assert set(graph) == {'connected', 'end'}  # while running: when connected and at the end
    for snapshot in graph.values():
        for node in CONTROLLERS:
            topics = set(snapshot[node]['subscribes'])
            assert '/needle/tip_pose' in topics  # the graph was really seen
            assert not [t for t in topics if t.startswith('/sim/')], (node, topics)
        assert '/sim/tip_pose' in snapshot['ultrasound_tracker']['subscribes']


def test_clock_never_stalled_and_nodes_stopped_cleanly(ros_run):
    result, _ = ros_run
    # Every gate answered in time (an exact lockstep run) and SIGINT stopped every node (0).
    assert 'fell silent' not in result.stderr, result.stderr
    assert 'did not stop cleanly' not in result.stderr, result.stderr


def test_the_world_goes_on_while_the_replanner_plans(recorded):
    """The early step: after an update has begun at t, the clock goes to t + 0.96 s."""
    _, messages = recorded
    clock = [_seconds(m.clock) for _, m in messages['/clock']]
    started = [_seconds(m.stamp) for _, m in messages['/needle/update_started']]
    assert started and started == sorted(started) and started[0] == 0.0
    early = [t for t in clock if round(t % 1.0, 9) == 0.96]
    # Some updates are done before the orchestrator looks (then there is no early step).
    assert len(early) >= len(started) // 2, (clock, started)
    for t in early:  # only ever after the replanner began that interval's update
        assert round(t - 0.96, 9) in started, t
    # And the clock never entered a boundary before its command was at the device.
    commands = {_seconds(m.stamp): t_ns for t_ns, m in messages['/needle/command_received']}
    for t_ns, m in messages['/clock']:
        t = _seconds(m.clock)
        if t in commands:
            assert commands[t] < t_ns, t  # logged at an earlier clock


def test_in_process_and_ros_runs_agree(bag_report):
    record = run_closed_loop(load_scene(SCENE), strategy='multi', seed=SEED, delta=1.0)
    simulated = report_from_record(record)
    ros = {t['name']: t for t in bag_report['targets']}
    sim = {t['name']: t for t in simulated['targets']}
    assert ({n for n, t in ros.items() if t['reached']}
            == {n for n, t in sim.items() if t['reached']})
    for name, target in sim.items():
        if target['reached']:
            assert abs(ros[name]['error_m'] - target['error_m']) <= 3e-4, name  # issue 5
            # In fact the same run: the same noise draws and commands, the truth apart only
            # by the rounding of duty cycles through the command messages.
            assert ros[name]['reach_time_s'] == target['reach_time_s'], name
            assert ros[name]['error_m'] == pytest.approx(target['error_m'], abs=1e-9), name
    assert bag_report['insertion_length_m'] == pytest.approx(simulated['insertion_length_m'],
                                                             abs=1e-9)
    assert bag_report['duration_s'] == simulated['duration_s']
    assert bag_report['scene'] == simulated['scene'] == 'short-3d-2'
    assert (bag_report['strategy'], bag_report['seed']) == ('multi', SEED)


def _lockstep_run(tmp_path_factory, scene: Path, seed: int, world: str):
    """Run the closed loop once in a world; return (its bag report, the bag)."""
    bag = tmp_path_factory.mktemp(f'integration-{world}') / 'bag'
    result = subprocess.run(
        [sys.executable, '-m', 'needle_steering.cli', 'run', str(scene), '--seed', str(seed),
         '--world', world, '--record', str(bag), '--stall-timeout', '120'],
        capture_output=True, text=True, timeout=3 * RUN_TIMEOUT_S, cwd=ROOT)
    assert result.returncode == 0, result.stdout + result.stderr
    # An exact lockstep run (a gate that times out lets the clock go on without a node).
    assert 'fell silent' not in result.stderr, result.stderr
    assert 'were not recorded' not in result.stderr, result.stderr
    out = bag.parent / 'report.json'
    subprocess.run([sys.executable, '-m', 'needle_steering.cli', 'report', str(bag), '--json',
                    str(out)], check=True, capture_output=True, timeout=120, cwd=ROOT)
    return json.loads(out.read_text()), bag


@pytest.fixture(scope='module')
def clinical_run(tmp_path_factory):
    """Run short-3d-2 once in the clinical world; return (its bag report, the bag)."""
    return _lockstep_run(tmp_path_factory, SCENE, SEED, 'clinical')


def _events(bag: Path) -> list[dict]:
    with AnyReader([bag]) as reader:
        conns = [c for c in reader.connections if c.topic == '/needle/events']
        return [json.loads(reader.deserialize(raw, c.msgtype).data)
                for c, _, raw in reader.messages(connections=conns)]


def test_a_hard_ros_run_that_waits_for_breathing_targets_is_the_in_process_run(
        tmp_path_factory):
    """biopsy-3d-7-hard seed 2: parked approaches, passes missed, nudges; the same run."""
    scene = ROOT / 'config' / 'scenes' / 'biopsy-3d-7-hard.yaml'
    bag_report, bag = _lockstep_run(tmp_path_factory, scene, 2, 'hard')
    simulated = report_from_record(run_closed_loop(load_scene(scene), 'multi', 2, delta=1.0))
    assert bag_report['world'] == simulated['world'] == 'hard'
    assert (bag_report['duration_s'], bag_report['retries']) == (simulated['duration_s'],
                                                                 simulated['retries'])
    assert bag_report['insertion_length_m'] == pytest.approx(simulated['insertion_length_m'],
                                                             abs=1e-9)
    for ros, sim in zip(bag_report['targets'], simulated['targets']):
        assert (ros['reached'], ros['reach_time_s']) == (sim['reached'], sim['reach_time_s'])
        assert ros['error_m'] == pytest.approx(sim['error_m'], abs=1e-9)
    assert all(t['reached'] for t in bag_report['targets'])
    events = _events(bag)
    assert any(e['event'] == 'pass_missed' for e in events)
    # Reached at passes inside intervals, not at interval ends.
    assert any(e['event'] == 'target_reached' and e['stamp'] != round(e['stamp'])
               for e in events)


def test_a_clinical_ros_run_is_the_in_process_run(clinical_run):
    """Torsion, 5 DOF, latency, dropouts, push, breathing: the nodes run the same truth."""
    bag_report, bag = clinical_run
    record = run_closed_loop(load_scene(SCENE, world='clinical'), strategy='multi', seed=SEED,
                             delta=1.0)
    simulated = report_from_record(record)
    assert bag_report['world'] == simulated['world'] == 'clinical'
    assert bag_report['duration_s'] == simulated['duration_s']
    assert bag_report['insertion_length_m'] == pytest.approx(simulated['insertion_length_m'],
                                                             abs=1e-9)
    assert bag_report['retries'] == simulated['retries']
    for ros, sim in zip(bag_report['targets'], simulated['targets']):
        assert (ros['reached'], ros['reach_time_s']) == (sim['reached'], sim['reach_time_s'])
    with AnyReader([bag]) as reader:
        def stamps_and(topic):
            conns = [c for c in reader.connections if c.topic == topic]
            return [reader.deserialize(raw, c.msgtype)
                    for c, _, raw in reader.messages(connections=conns)]
        tips = stamps_and('/needle/tip_pose')
        commands = stamps_and('/needle/command')
    # The tracker delivered exactly the samples the in-process tracker did not drop.
    ros_stamps = np.array([_seconds(m.header.stamp) for m in tips])
    kept = record.stamps[~record.dropped]
    assert record.dropped.any()
    end = kept[-1] - 0.08
    np.testing.assert_allclose(ros_stamps[ros_stamps <= end + 1e-9], kept[kept <= end + 1e-9],
                               atol=1e-9)
    # And the replanner issued the same commands, apart from the rounding of duty cycles
    # through the command messages (1e-9 here), which the controller's learnt duty-cycle
    # relation and torsion observer carry into the bevel rotations (1e-8 rad seen).
    got = [conv_command(m) for m in commands]
    assert len(got) >= len(record.commands) - 1
    for ros, sim in zip(got, record.commands):
        assert (ros.kind, ros.stamp) == (sim.kind, sim.stamp)
        assert ros.length == pytest.approx(sim.length, abs=1e-8)
        assert ros.phi == pytest.approx(sim.phi, abs=1e-7)
