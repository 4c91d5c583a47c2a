"""Run reports (docs/topics.md): nearest-sample errors, cut length, clearance, latencies."""

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from needle_steering.core import kinematics
from needle_steering.core.datatypes import Event
from needle_steering.core.report import (
    compute_report, cut_length, format_report, latency_summary, min_obstacle_clearance,
    nearest_indices, report_from_record)
from needle_steering.core.scene import Motion, Obstacle
from needle_steering.core.scene_yaml import load_scene

REPORT_KEYS = ['scene', 'strategy', 'seed', 'targets', 'insertion_length_m',
               'min_obstacle_clearance_m', 'replan_latency_s', 'duration_s', 'deadline_misses',
               'retries', 'world', 'entries', 'entry_refusals']


def series(duration=4.0, rate=25.0):
    """Tip along +z at 5 mm/s, two targets with distinct positions at each sample."""
    stamps = np.arange(0.0, duration + 1e-9, 1.0 / rate)
    tip = np.column_stack([np.zeros_like(stamps), np.zeros_like(stamps), 0.005 * stamps])
    targets = np.stack([tip + [0.001, 0.0, 0.0],
                        tip + [0.0, 0.002, 0.0] + 0.003 * stamps[:, None]], axis=1)
    return stamps, tip, targets


def test_nearest_indices_prefers_the_earlier_sample_on_a_tie():
    stamps = np.array([0.0, 1.0, 2.0, 4.0])
    assert nearest_indices(stamps, [-1.0, 0.4, 0.5, 0.6, 3.0, 3.1, 9.0]).tolist() == [
        0, 0, 0, 1, 2, 3, 3]
    assert nearest_indices(np.array([2.0]), 7.0) == 0


def test_error_comes_from_the_samples_nearest_the_event():
    stamps, tip, targets = series()
    # 1.01 s is nearest the 1.00 s sample (0.04 s apart); the target moves, the tip moves.
    events = [{'event': 'target_reached', 'target': 'B', 'stamp': 1.01},
              {'event': 'target_reached', 'target': 'A', 'stamp': 2.03},
              {'event': 'target_reached', 'target': 'A', 'stamp': 3.0},  # a repeat: ignored
              {'event': 'procedure_done', 'stamp': 4.0}]
    report = compute_report('s', 'multi', 3, stamps, tip, stamps, targets, ['A', 'B'], events,
                            0.002, [0.01, 0.02], 4.0, insertion_length_m=0.02)
    assert list(report) == REPORT_KEYS
    assert report['retries'] == 0 and report['world'] is None
    a, b = report['targets']
    assert a == {'name': 'A', 'reached': True, 'error_m': pytest.approx(0.001),
                 'reach_time_s': 2.03}
    k = 25  # the 1.00 s sample
    expected = np.linalg.norm(tip[k] - targets[k, 1])
    assert b['error_m'] == pytest.approx(expected, abs=1e-12)
    # Not the sample after it.
    assert abs(np.linalg.norm(tip[k + 1] - targets[k + 1, 1]) - expected) > 1e-5
    assert report['insertion_length_m'] == 0.02
    assert report['min_obstacle_clearance_m'] == 0.002


def test_tip_and_targets_are_sampled_separately_and_sorted():
    stamps, tip, targets = series()
    # Targets at 1 Hz only, and the tip samples shuffled (bag receive order).
    coarse = np.arange(0, len(stamps), 25)
    order = np.random.default_rng(3).permutation(len(stamps))
    events = [{'event': 'target_reached', 'target': 'B', 'stamp': 1.45}]
    report = compute_report('s', None, None, stamps[order], tip[order], stamps[coarse],
                            targets[coarse], ['A', 'B'], events, None, None, 4.0,
                            insertion_length_m=0.0)
    tip_k = int(np.argmin(abs(stamps - 1.45)))  # 1.44 s
    expected = np.linalg.norm(tip[tip_k] - targets[25, 1])  # target sample at 1 s
    assert report['targets'][1]['error_m'] == pytest.approx(expected, abs=1e-12)


def test_unreached_and_unknown_targets():
    stamps, tip, targets = series()
    events = [{'event': 'target_unreachable', 'target': 'A', 'stamp': 1.0},
              {'event': 'target_reached', 'target': 'Z', 'stamp': 1.0}]
    report = compute_report('s', 'sequential', 0, stamps, tip, stamps, targets, ['A', 'B'],
                            events, None, [], 4.0, insertion_length_m=0.0)
    assert report['targets'] == [
        {'name': 'A', 'reached': False, 'error_m': None, 'reach_time_s': None},
        {'name': 'B', 'reached': False, 'error_m': None, 'reach_time_s': None}]
    assert report['min_obstacle_clearance_m'] is None
    assert report['replan_latency_s'] == {'p50': None, 'p95': None, 'max': None}
    json.dumps(report, allow_nan=False)


def test_latency_percentiles():
    rng = np.random.default_rng(0)
    values = rng.exponential(0.02, 101)
    summary = latency_summary(values)
    assert summary['p50'] == pytest.approx(np.median(values))
    assert summary['p95'] == pytest.approx(np.percentile(values, 95))
    assert summary['max'] == values.max()
    assert latency_summary([0.1, np.nan]) == {'p50': 0.1, 'p95': 0.1, 'max': 0.1}
    assert latency_summary(None)['p95'] is None


def test_clearance_to_a_moving_sphere_and_a_box():
    stamps = np.linspace(0.0, 10.0, 101)
    tip = np.column_stack([np.zeros(101), np.zeros(101), 0.001 * stamps])
    # The sphere comes towards the needle's axis at 1 mm/s: at t the gap is 6 - t - 2 mm.
    sphere = Obstacle('S', 'sphere', center=[0.006, 0.0, 0.005], radius=0.002,
                      motion=Motion('linear', velocity=[-0.001, 0.0, 0.0]))
    box = Obstacle('B', 'box', box_min=[-0.01, 0.004, 0.0], box_max=[0.01, 0.006, 0.01])
    assert min_obstacle_clearance([box], stamps, tip) == pytest.approx(0.004)
    # At t = 10 s the centre is 4 mm past the axis at z = 5 mm, the tip at z = 10 mm.
    d = np.hypot(0.006 - 0.001 * stamps, 0.001 * stamps - 0.005) - 0.002
    assert min_obstacle_clearance([sphere, box], stamps, tip) == pytest.approx(d.min())
    assert d.min() < 0.0  # it went through the needle
    assert min_obstacle_clearance([], stamps, tip) is None


def test_cut_length_counts_forward_motion_only():
    z = np.array([0.0, 0.0, 1.0])
    down = np.linspace(0.0, 0.010, 51)[:, None] * z                 # insert 10 mm
    back = np.linspace(0.010, 0.005, 38)[1:, None] * z              # retract 5 mm, other steps
    turn = np.array([0.0, 1.0, 1.0]) / np.sqrt(2.0)
    branch = 0.005 * z + np.linspace(0.0, 0.007, 36)[1:, None] * turn  # a 7 mm branch
    home = np.vstack([branch[::-1][1:], down[:26][::-1]])           # full retraction
    again = down[1:]                                                # re-insertion: cuts again
    path = np.vstack([down, back, branch, home, again])
    length, states = cut_length(path)
    assert length == pytest.approx(0.010 + 0.007 + 0.010, abs=1e-9)
    np.testing.assert_allclose(states, [0.005 * z], atol=1e-12)
    assert cut_length(path[:1]) == (0.0, pytest.approx(np.zeros((0, 3))))


def test_cut_length_on_arcs_retraced_at_other_samples():
    start = np.eye(4)
    trunk = kinematics.arc_points(start, np.array(0.04), np.array(20.0), np.array(0.0), 201)
    pose = kinematics.arc_transform(0.025, 20.0, 0.0)
    # Retract 15 mm along the arc sampled at 0.13 mm, then a 20 mm branch bent the other way.
    s = np.linspace(0.04, 0.025, 116)
    back = np.array([kinematics.arc_transform(v, 20.0, 0.0)[:3, 3] for v in s])[1:]
    branch = kinematics.arc_points(pose, np.array(0.02), np.array(20.0), np.array(np.pi), 101)
    length, states = cut_length(np.vstack([trunk, back, branch[1:]]))
    chord_loss = 0.06 - length  # chords are shorter than arcs
    assert 0.0 <= chord_loss < 1e-6
    np.testing.assert_allclose(states, [pose[:3, 3]], atol=1e-9)


def test_report_from_record_and_summary():
    stamps, tip, targets = series(2.0)
    poses = np.broadcast_to(np.eye(4), (len(stamps), 4, 4)).copy()
    poses[:, :3, 3] = tip
    record = SimpleNamespace(
        scene='demo', strategy='multi', seed=7, delta=1.0, stamps=stamps, true_tip=poses,
        measured_tip=poses, true_targets=targets, target_names=['A', 'B'],
        events=[Event('procedure_started', 0.0, extra={'strategy': 'multi', 'seed': 7}),
                Event('target_reached', 1.2, 'A'), Event('procedure_done', 2.0)],
        commands=[], applied=[], kappa_estimate=np.zeros((0, 2)), kappa_true=np.zeros((0, 2)),
        replan_latency_s=np.array([0.01, 0.03]), min_obstacle_clearance=0.0042,
        insertion_length=0.01, duration_s=2.0, path_points=tip,
        retraction_states=np.zeros((0, 3)))
    report = report_from_record(record)
    assert list(report) == REPORT_KEYS
    assert report['seed'] == 7 and report['strategy'] == 'multi'
    assert report['targets'][0]['error_m'] == pytest.approx(0.001)
    assert not report['targets'][1]['reached']
    assert report['replan_latency_s']['max'] == 0.03
    text = format_report(report)
    assert 'targets reached 1/2' in text
    assert 'A  reached at    1.20 s, error 1.000 mm' in text
    assert 'B  not reached' in text
    assert 'insertion length 1.00 cm' in text
    assert 'min obstacle clearance 4.20 mm' in text
    assert 'p95 29.0 ms' in text
    json.dumps(report, allow_nan=False)


# --- `needle-steering report BAG_DIR` (bags written with bagio and rclpy) ----------------------

BAG_TOPICS = {
    '/sim/tip_pose': 'geometry_msgs/msg/PoseStamped',
    '/sim/targets': 'geometry_msgs/msg/PoseArray',
    '/needle/events': 'std_msgs/msg/String',
    '/sim/scene': 'std_msgs/msg/String',
    '/diagnostics': 'diagnostic_msgs/msg/DiagnosticArray',
}
SCENE_FILE = Path(__file__).resolve().parents[1] / 'config' / 'scenes' / 'biopsy-3d-7-moving.yaml'
BRANCH = np.array([0.0, 0.5, np.sqrt(0.75)])  # 30 deg off the z axis


def bag_tip(t):
    """Insert 40 mm along z in 8 s, retract 10 mm in 2 s, insert 15 mm along BRANCH in 3 s."""
    z = np.array([0.0, 0.0, 1.0])
    if t <= 8.0:
        return 0.005 * t * z
    if t <= 10.0:
        return (0.040 - 0.005 * (t - 8.0)) * z
    return 0.030 * z + 0.005 * (t - 10.0) * BRANCH


def record_bag(path, scene_topic=True, diagnostics=True, chunk_size=64 * 1024):
    """Write a 13 s run at 25 Hz; return (stamps, tip positions, target positions)."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from rclpy.serialization import serialize_message
    from std_msgs.msg import String

    from needle_steering import bagio
    from needle_steering.ros import conversions as conv

    scene = load_scene(SCENE_FILE)
    stamps = np.arange(326) * 0.04
    tips = np.array([bag_tip(t) for t in stamps])
    targets = np.stack([scene.target_positions(t) for t in stamps])
    messages = []
    if scene_topic:
        messages.append(('/sim/scene', 0, String(data=SCENE_FILE.read_text())))
    events = [{'event': 'procedure_started', 'stamp': 0.0, 'strategy': 'sequential',
               'seed': 3},
              {'event': 'target_reached', 'target': 'T3', 'stamp': 6.013},
              {'event': 'target_unreachable', 'target': 'T5', 'stamp': 9.0},
              {'event': 'procedure_done', 'stamp': 13.0}]
    for event in events:
        messages.append(('/needle/events', int(event['stamp'] * 1e9) + 3,
                         conv.event_to_msg(event)))
    for k, t in enumerate(stamps):
        t_ns = int(round(t * 1e9))
        stamp = conv.nanoseconds_to_stamp(t_ns)
        pose = np.eye(4)
        pose[:3, 3] = tips[k]
        messages.append(('/sim/tip_pose', t_ns + 1, conv.pose_to_msg(pose, stamp)))
        messages.append(('/sim/targets', t_ns + 2,
                         conv.positions_to_pose_array(targets[k], stamp)))
        if diagnostics and k % 25 == 0:
            # The replanner's deadline count grows to 2 (the tracker's key is not its own).
            status = []
            for name in ('replanner', 'ultrasound_tracker'):
                misses = k // 25 // 5 + 5 * (name != 'replanner')
                status.append(DiagnosticStatus(name=name, values=[
                    KeyValue(key='replan_latency_s', value=repr(0.01 * (k // 25 + 1))),
                    KeyValue(key='deadline_misses', value=str(misses))]))
            messages.append(('/diagnostics', t_ns + 4, DiagnosticArray(status=status)))
    messages.sort(key=lambda m: m[1])
    with bagio.BagWriter(path, BAG_TOPICS, chunk_size=chunk_size) as writer:
        for topic, t_ns, msg in messages:
            writer.write(topic, t_ns, serialize_message(msg))
    return stamps, tips, targets


def parse_report(argv):
    import argparse

    from needle_steering import report_cli
    parser = argparse.ArgumentParser(prog='needle-steering report')
    report_cli.add_arguments(parser)
    return parser.parse_args(argv)


def run_report(argv):
    from needle_steering import report_cli
    return report_cli.run(parse_report(argv))


@pytest.mark.ros
def test_report_of_a_bag(tmp_path, capsys):
    bag = tmp_path / 'run'
    stamps, tips, targets = record_bag(bag)
    out, png = tmp_path / 'report.json', tmp_path / 'run.png'
    assert run_report([str(bag), '--json', str(out), '--plot', str(png)]) == 0
    text = capsys.readouterr().out
    report = json.loads(out.read_text())
    assert list(report) == REPORT_KEYS + ['node_events']  # a bag's: deaths and restarts
    assert report['node_events'] == []
    assert (report['scene'], report['strategy'], report['seed']) == (
        'biopsy-3d-7-moving', 'sequential', 3)
    by_name = {t['name']: t for t in report['targets']}
    assert list(by_name) == [f'T{k}' for k in range(1, 8)]
    # The 6.013 s event takes the 6.00 s samples of both topics.
    assert by_name['T3']['reach_time_s'] == 6.013
    assert by_name['T3']['error_m'] == pytest.approx(np.linalg.norm(tips[150] - targets[150, 2]),
                                                     abs=1e-12)
    assert [t['name'] for t in report['targets'] if t['reached']] == ['T3']
    assert report['insertion_length_m'] == pytest.approx(0.055, abs=1e-9)
    scene = load_scene(SCENE_FILE)
    clearance = min(scene.obstacles_at(t).distance(p) for t, p in zip(stamps, tips))
    assert report['min_obstacle_clearance_m'] == pytest.approx(clearance, abs=1e-12)
    assert clearance == pytest.approx(-0.005)  # straight through O1
    latencies = 0.01 * np.arange(1, 15)  # one per second, 0 s to 13 s
    assert report['replan_latency_s'] == {'p50': pytest.approx(0.075), 'p95': pytest.approx(
        np.percentile(latencies, 95)), 'max': pytest.approx(0.14)}
    assert report['duration_s'] == 13.0
    assert report['deadline_misses'] == 2
    assert 'replanning deadlines missed: 2 (commands later than delta / 2)' in text
    assert 'recovered' not in text and 'note:' not in text
    assert 'T3  reached at    6.01 s' in text and 'targets reached 1/7' in text
    assert png.read_bytes()[:4] == b'\x89PNG'


@pytest.mark.ros
def test_report_of_a_bag_without_scene_or_diagnostics(tmp_path, capsys):
    bag = tmp_path / 'bare'
    record_bag(bag, scene_topic=False, diagnostics=False)
    out = tmp_path / 'report.json'
    assert run_report([str(bag), '--json', str(out)]) == 0
    text = capsys.readouterr().out
    report = json.loads(out.read_text())
    assert report['scene'] is None
    assert [t['name'] for t in report['targets']] == [str(k) for k in range(7)]
    assert not any(t['reached'] for t in report['targets'])  # events name T3, not 2
    assert report['min_obstacle_clearance_m'] is None
    assert report['replan_latency_s'] == {'p50': None, 'p95': None, 'max': None}
    assert report['deadline_misses'] is None and 'deadlines missed' not in text
    assert 'note: no /sim/scene and no --scene' in text
    assert 'note: no replanner replan_latency_s' in text
    # The scene file fills in what the bag lacks.
    assert run_report([str(bag), '--json', str(out), '--scene', str(SCENE_FILE)]) == 0
    report = json.loads(out.read_text())
    assert report['scene'] == 'biopsy-3d-7-moving'
    assert [t['name'] for t in report['targets'] if t['reached']] == ['T3']
    assert report['min_obstacle_clearance_m'] == pytest.approx(-0.005)


@pytest.mark.ros
def test_report_of_a_truncated_bag(tmp_path, capsys):
    from needle_steering import bagio

    bag = tmp_path / 'complete'
    stamps, tips, _ = record_bag(bag, chunk_size=4096)
    data = (bag / 'complete_0.mcap').read_bytes()
    crashed = tmp_path / 'crashed'
    crashed.mkdir()
    (crashed / 'crashed_0.mcap').write_bytes(data[:int(0.6 * len(data))])
    recovered = bagio.read_bag(crashed)
    kept = len(recovered.topic('/sim/tip_pose'))
    assert 0 < kept < len(stamps)
    out = tmp_path / 'report.json'
    assert run_report([str(crashed), '--json', str(out)]) == 0
    text = capsys.readouterr().out
    assert text.startswith(f'bag {crashed} was not closed by its recorder: recovered '
                           f'{len(recovered.messages)} messages in '
                           f'{recovered.loss.chunks_recovered} chunks; ')
    report = json.loads(out.read_text())
    # procedure_done was lost: the run lasts to the last recovered tip sample.
    assert report['duration_s'] == pytest.approx(stamps[kept - 1])
    assert report['targets'][2]['reached'] == (stamps[kept - 1] >= 6.013)


def test_report_refuses_a_missing_or_empty_bag(tmp_path):
    from needle_steering.cli import BadInput

    with pytest.raises(BadInput, match='no such bag'):
        run_report([str(tmp_path / 'nope')])
    (tmp_path / 'empty').mkdir()
    with pytest.raises(BadInput, match='cannot read the bag'):
        run_report([str(tmp_path / 'empty')])
    junk = tmp_path / 'junk'
    junk.mkdir()
    (junk / 'junk_0.mcap').write_bytes(b'not an mcap file at all')
    with pytest.raises(BadInput, match='no /sim/tip_pose messages'):
        run_report([str(junk)])
    with pytest.raises(BadInput, match='is a directory'):
        run_report([str(junk), '--json', str(tmp_path)])


def test_report_command_exits_two_on_bad_input(tmp_path, capsys):
    from needle_steering import cli

    assert cli.main(['report', str(tmp_path / 'nope')]) == 2
    err = capsys.readouterr().err
    assert err == f'needle-steering report: error: {tmp_path / "nope"}: no such bag\n'


@pytest.mark.ros
@pytest.mark.timeout(120)
def test_bag_of_a_closed_loop_run_reports_what_simulate_reports(tmp_path):
    """A run recorded as the truth topics gives the in-process report, cut length aside."""
    from rclpy.serialization import serialize_message
    from std_msgs.msg import String

    from needle_steering import bagio
    from needle_steering.core.closed_loop import run_closed_loop
    from needle_steering.ros import conversions as conv

    scene_file = SCENE_FILE.with_name('homogeneous-3d-5-moving.yaml')
    record = run_closed_loop(load_scene(scene_file), 'multi', seed=2)
    expected = report_from_record(record)
    bag = tmp_path / 'run'
    with bagio.BagWriter(bag, BAG_TOPICS) as writer:
        writer.write('/sim/scene', 0, serialize_message(String(data=scene_file.read_text())))
        started = {'event': 'procedure_started', 'stamp': 0.0, 'strategy': 'multi', 'seed': 2}
        for event in [started] + [e.to_dict() for e in record.events]:
            writer.write('/needle/events', int(event['stamp'] * 1e9),
                         serialize_message(conv.event_to_msg(event)))
        for t, pose, targets in zip(record.stamps, record.true_tip, record.true_targets):
            t_ns = int(round(t * 1e9))
            stamp = conv.nanoseconds_to_stamp(t_ns)
            writer.write('/sim/tip_pose', t_ns, serialize_message(conv.pose_to_msg(pose, stamp)))
            writer.write('/sim/targets', t_ns, serialize_message(
                conv.positions_to_pose_array(targets, stamp)))
    out = tmp_path / 'report.json'
    assert run_report([str(bag), '--json', str(out)]) == 0
    report = json.loads(out.read_text())
    assert report['targets'] == expected['targets']
    assert report['duration_s'] == pytest.approx(expected['duration_s'])
    # The tip path's chords against the simulation's own forward length.
    assert report['insertion_length_m'] == pytest.approx(expected['insertion_length_m'],
                                                         rel=5e-3)


def test_retries_count_the_target_missed_events():
    stamps, tip, targets = series()
    events = [{'event': 'target_missed', 'target': 'A', 'stamp': 1.0},
              {'event': 'target_missed', 'target': 'A', 'stamp': 2.0},
              {'event': 'target_reached', 'target': 'A', 'stamp': 3.0},
              {'event': 'target_missed', 'target': 'B', 'stamp': 3.5}]
    report = compute_report('s', 'multi', 3, stamps, tip, stamps, targets, ['A', 'B'], events,
                            0.002, [0.01], 4.0, world='clinical')
    assert report['retries'] == 3 and report['world'] == 'clinical'
    assert 'retries 3' in format_report(report) and 'world clinical' in format_report(report)
