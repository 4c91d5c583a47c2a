"""Bags written by bagio read back with rosbags and with mcap; truncated bags are recovered."""

import math
import os
from pathlib import Path
import shutil
import signal
import subprocess
import sys

import pytest

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue  # noqa: E402, I100
from mcap.reader import make_reader  # noqa: E402
import numpy as np  # noqa: E402
from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402
from rosbags.highlevel import AnyReader  # noqa: E402
from rosbags.interfaces import MessageDefinitionFormat  # noqa: E402
import yaml  # noqa: E402

from needle_steering import bagio  # noqa: E402
from needle_steering.core import kinematics  # noqa: E402
from needle_steering.core.scene import Obstacle  # noqa: E402
from needle_steering.ros import conversions as conv  # noqa: E402

TOPICS = {
    '/needle/tip_pose': 'geometry_msgs/msg/PoseStamped',
    '/needle/targets': 'geometry_msgs/msg/PoseArray',
    '/needle/obstacles': 'visualization_msgs/msg/MarkerArray',
    '/needle/plan': 'nav_msgs/msg/Path',
    '/needle/events': 'std_msgs/msg/String',
    '/needle/command': 'trajectory_msgs/msg/JointTrajectory',
    '/clock': 'rosgraph_msgs/msg/Clock',
    '/diagnostics': 'diagnostic_msgs/msg/DiagnosticArray',
}


def sample_messages(n_steps=40, seed=1):
    """Return (topic, t_ns, rclpy message) in time order: a small closed-loop run."""
    rng = np.random.default_rng(seed)
    out = []
    start = np.eye(4)
    for step in range(n_steps):
        t_ns = 1_000_000_000 + step * 40_000_000  # 25 Hz from t = 1 s
        stamp = conv.nanoseconds_to_stamp(t_ns)
        out.append(('/clock', t_ns, conv.clock_msg(t_ns / 1e9)))
        pose = kinematics.arc_transform(0.001 * step, 20.0, rng.uniform(-0.1, 0.1))
        out.append(('/needle/tip_pose', t_ns + 1, conv.pose_to_msg(pose, stamp)))
        if step % 10 == 0:
            positions = rng.uniform(-0.05, 0.1, size=(3, 3))
            targets = conv.positions_to_pose_array(positions, stamp)
            out.append(('/needle/targets', t_ns + 2, targets))
            obstacles = [Obstacle('O1', 'sphere', center=rng.uniform(-0.01, 0.01, 3),
                                  radius=0.004),
                         Obstacle('O2', 'box', box_min=[-0.01, 0.0, 0.04],
                                  box_max=[0.01, 0.02, 0.05])]
            markers = conv.obstacles_to_markers(obstacles, stamp)
            out.append(('/needle/obstacles', t_ns + 3, markers))
            poses = kinematics.chain(start, [(0.02, 20.0, 0.0), (0.01, 10.0, 1.0)])
            out.append(('/needle/plan', t_ns + 4, conv.poses_to_path(poses, stamp)))
            phases = kinematics.interval_profile(0.01, rng.uniform(0.1, 0.9), 0.5, 1.0)
            out.append(('/needle/command', t_ns + 5, conv.command_to_msg(phases, stamp)))
            out.append(('/needle/events', t_ns + 6, conv.event_to_msg(
                {'event': 'target_reached', 'target': f'T{step}', 'stamp': t_ns / 1e9})))
            status = DiagnosticStatus(name='replanner', message='ok', hardware_id='sim',
                                      values=[KeyValue(key='latency_s', value='0.02')])
            out.append(('/diagnostics', t_ns + 7, DiagnosticArray(status=[status])))
    return out


def write_bag(path, messages, **kwargs):
    with bagio.BagWriter(path, TOPICS, **kwargs) as writer:
        for topic, t_ns, msg in messages:
            writer.write(topic, t_ns, serialize_message(msg))
    return path


@pytest.fixture
def written(tmp_path):
    messages = sample_messages()
    return write_bag(tmp_path / 'run', messages), messages


def test_bag_layout_and_metadata(written):
    path, messages = written
    assert sorted(p.name for p in path.iterdir()) == ['metadata.yaml', 'run_0.mcap']
    info = yaml.safe_load((path / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert info['version'] == 9 and info['storage_identifier'] == 'mcap'
    assert info['relative_file_paths'] == ['run_0.mcap']
    assert info['message_count'] == len(messages)
    assert info['starting_time']['nanoseconds_since_epoch'] == messages[0][1]
    assert info['duration']['nanoseconds'] == messages[-1][1] - messages[0][1]
    counts = {t['topic_metadata']['name']: t['message_count']
              for t in info['topics_with_message_count']}
    assert counts == {topic: sum(m[0] == topic for m in messages) for topic in TOPICS}
    store = bagio.jazzy_typestore()
    for entry in info['topics_with_message_count']:
        meta = entry['topic_metadata']
        assert meta['type'] == TOPICS[meta['name']]
        assert meta['type_description_hash'] == store.hash_rihs01(meta['type'])
    # Written by libyaml's emitter where there is one: the text PyYAML's own would write.
    text = (path / 'metadata.yaml').read_text()
    assert text == yaml.safe_dump(yaml.safe_load(text), default_flow_style=False,
                                  sort_keys=False)


def test_read_bag_decodes_every_message(written, msg_fields):
    path, messages = written
    contents = bagio.read_bag(path)
    assert not contents.recovered and contents.loss is None
    assert contents.types == TOPICS
    assert [m.log_time_ns for m in contents.messages] == [t for _, t, _ in messages]
    for got, (topic, t_ns, msg) in zip(contents.messages, messages):
        assert (got.topic, got.msgtype) == (topic, TOPICS[topic])
        assert msg_fields(got.message) == msg_fields(msg)
    assert contents.counts['/needle/tip_pose'] == 40
    assert [m.log_time_ns for m in contents.topic('/clock')] == sorted(
        t for topic, t, _ in messages if topic == '/clock')
    # The bag's objects feed the conversions directly (what the report does).
    events = [conv.event_from_msg(m.message) for m in contents.topic('/needle/events')]
    assert [e['target'] for e in events] == ['T0', 'T10', 'T20', 'T30']


def test_kept_topics_are_what_reading_them_back_gives(tmp_path, msg_fields):
    """The report of a run reads its topics from memory (BagWriter.kept), not the file."""
    from needle_steering.ros.cdr import READERS
    kept = ('/needle/tip_pose', '/needle/targets', '/needle/events', '/diagnostics')
    messages = sample_messages()
    with bagio.BagWriter(tmp_path / 'run', TOPICS, keep=kept) as writer:
        for topic, t_ns, msg in messages:
            writer.write(topic, t_ns, serialize_message(msg))
    for readers in (None, READERS):
        memory = writer.kept(readers)
        read = bagio.read_bag(tmp_path / 'run', kept, readers)
        assert [(m.topic, m.log_time_ns) for m in memory.messages] == [
            (m.topic, m.log_time_ns) for m in read.messages]
        assert len(memory.messages) == sum(topic in kept for topic, _, _ in messages)
        for a, b in zip(memory.messages, read.messages):
            assert msg_fields(a.message) == msg_fields(b.message)
        assert memory.types == TOPICS and memory.path == tmp_path / 'run'


def test_rosbags_anyreader_reads_it(written, msg_fields):
    path, messages = written
    with AnyReader([path]) as reader:
        assert {c.topic: c.msgtype for c in reader.connections} == TOPICS
        assert all(c.msgdef.format == MessageDefinitionFormat.MSG for c in reader.connections)
        assert reader.message_count == len(messages)
        # Strict deserialize succeeds: the writer trimmed rclpy's stray JointTrajectory bytes.
        decoded = [(c.topic, t, reader.deserialize(raw, c.msgtype))
                   for c, t, raw in reader.messages()]
    assert [t for _, t, _ in decoded] == [t for _, t, _ in messages]
    assert [msg_fields(m) for _, _, m in decoded] == [msg_fields(m) for _, _, m in messages]


def test_mcap_reader_reads_it(written, msg_fields):
    path, messages = written
    with (path / 'run_0.mcap').open('rb') as stream:
        reader = make_reader(stream)
        assert reader.get_header().profile == 'ros2'
        summary = reader.get_summary()
        assert {s.encoding for s in summary.schemas.values()} == {'ros2msg'}
        assert {s.name for s in summary.schemas.values()} == set(TOPICS.values())
        assert {c.message_encoding for c in summary.channels.values()} == {'cdr'}
        assert {c.topic for c in summary.channels.values()} == set(TOPICS)
        assert summary.statistics.message_count == len(messages)
        assert summary.statistics.chunk_count >= 1
        by_id = {c.id: c.topic for c in summary.channels.values()}
        assert {by_id[i]: n for i, n in summary.statistics.channel_message_counts.items()} == {
            topic: sum(m[0] == topic for m in messages) for topic in TOPICS}
        read = [(channel.topic, message.log_time,
                 deserialize_message(message.data, conv.message_type(schema.name)))
                for schema, channel, message in reader.iter_messages(log_time_order=True)]
    times = [t for _, t, _ in read]
    assert times == sorted(times) and len(set(times)) == len(times)
    assert [(topic, t) for topic, t, _ in read] == [(topic, t) for topic, t, _ in messages]
    assert [msg_fields(m) for _, _, m in read] == [msg_fields(m) for _, _, m in messages]


def test_decode_cdr_ignores_stray_bytes_of_rclpy_serialization():
    phases = kinematics.interval_profile(0.01, 0.3, 1.0, 2.0)
    msg = conv.command_to_msg(phases, conv.seconds_to_stamp(1.0))
    data = serialize_message(msg)
    store = bagio.jazzy_typestore()
    with pytest.raises(Exception, match='size mismatch'):
        store.deserialize_cdr(data, 'trajectory_msgs/msg/JointTrajectory')
    decoded, length = bagio.decode_cdr(store, data, 'trajectory_msgs/msg/JointTrajectory')
    assert length == len(store.serialize_cdr(decoded, 'trajectory_msgs/msg/JointTrajectory'))
    assert length < len(data)
    assert conv.command_from_msg(decoded) == phases
    with pytest.raises(ValueError, match='CDR'):
        bagio.decode_cdr(store, b'\x01\x02', 'std_msgs/msg/String')


def test_writer_refuses_misuse(tmp_path):
    path = tmp_path / 'bag'
    writer = bagio.BagWriter(path, {'/a': 'std_msgs/msg/String'})
    with pytest.raises(KeyError):
        writer.write('/b', 0, serialize_message(conv.String(data='x')))
    with pytest.raises(Exception):
        writer.write('/a', 0, b'\x00\x01\x00\x00\xff')  # not a String
    writer.close()
    writer.close()  # idempotent
    with pytest.raises(ValueError, match='closed'):
        writer.write('/a', 0, serialize_message(conv.String(data='x')))
    with pytest.raises(FileExistsError):
        bagio.BagWriter(path, {'/a': 'std_msgs/msg/String'})
    with pytest.raises(FileExistsError, match='holds a bag'):
        bagio.BagWriter(path, {'/a': 'std_msgs/msg/String'}, exist_ok=True)
    # exist_ok: a directory with no bag in it yet (run's node logs come first).
    (tmp_path / 'logs_first' / 'logs').mkdir(parents=True)
    early = bagio.BagWriter(tmp_path / 'logs_first', {'/a': 'std_msgs/msg/String'},
                            exist_ok=True)
    early.close()
    assert bagio.read_bag(tmp_path / 'logs_first').messages == []
    with pytest.raises(Exception, match='no_pkg'):
        bagio.BagWriter(tmp_path / 'unknown', {'/a': 'no_pkg/msg/Nope'})
    assert not (tmp_path / 'unknown').exists()
    assert bagio.read_bag(path).messages == []


def test_chunks_reach_disk_before_close(tmp_path):
    now = [0.0]
    path = tmp_path / 'open'
    writer = bagio.BagWriter(path, {'/e': 'std_msgs/msg/String'}, chunk_size=1 << 20,
                             flush_period_s=1.0, clock=lambda: now[0])
    data = [serialize_message(conv.String(data=f'm{i}')) for i in range(10)]
    for i in range(3):
        writer.write('/e', i, data[i])
    assert bagio.recover_bag(path).loss.messages_recovered == 0  # still in the open chunk
    now[0] = 1.0  # the flush period has passed: the next write closes the chunk
    writer.write('/e', 3, data[3])
    assert [m.message.data for m in bagio.recover_bag(path).messages] == [
        'm0', 'm1', 'm2', 'm3']
    writer.write('/e', 4, data[4])
    now[0] = 2.5
    writer.flush_if_due()  # what the recorder's timer calls
    writer.write('/e', 5, data[5])
    writer.flush()
    contents = bagio.read_bag(path)  # no metadata.yaml yet: recovered automatically
    assert contents.recovered and contents.loss.summary_missing
    assert [m.message.data for m in contents.messages] == [f'm{i}' for i in range(6)]
    assert contents.loss.chunks_recovered == 3
    writer.close()
    assert not bagio.read_bag(path).recovered


def test_size_closes_chunks(tmp_path):
    path = tmp_path / 'small_chunks'
    messages = [m for m in sample_messages(60) if m[0] == '/needle/tip_pose']
    with bagio.BagWriter(path, TOPICS, chunk_size=1024, flush_period_s=math.inf) as writer:
        for topic, t_ns, msg in messages:
            writer.write(topic, t_ns, serialize_message(msg))
        # 1024-byte chunks hold 9 PoseStamped records: all but the open one are on disk.
        on_disk = bagio.recover_bag(path).loss.messages_recovered
        assert len(messages) - 9 <= on_disk < len(messages)


def chunk_ends(mcap_path):
    """(end offset, last log time) of every chunk, from the summary (mcap's own reader)."""
    with mcap_path.open('rb') as stream:
        indexes = make_reader(stream).get_summary().chunk_indexes
    return [(c.chunk_start_offset + c.chunk_length, c.message_end_time) for c in indexes]


def test_truncated_bag_recovers_every_complete_chunk(tmp_path, msg_fields):
    messages = sample_messages(60)
    complete = write_bag(tmp_path / 'complete', messages, chunk_size=2048)
    mcap_path = complete / 'complete_0.mcap'
    size = mcap_path.stat().st_size
    ends = chunk_ends(mcap_path)
    assert len(ends) > 10
    rng = np.random.default_rng(7)
    cuts = sorted({5, 40, size - 1, *rng.integers(0, size, 12).tolist(),
                   *(end + d for end, _ in ends[::3] for d in (-1, 0, 1))})
    data = mcap_path.read_bytes()
    for cut in cuts:
        crashed = tmp_path / f'crashed_{cut}'
        crashed.mkdir()
        (crashed / 'complete_0.mcap').write_bytes(data[:cut])
        if cut % 2:  # a stale metadata.yaml does not stop recovery either
            shutil.copy(complete / 'metadata.yaml', crashed / 'metadata.yaml')
        contents = bagio.read_bag(crashed)
        assert contents.recovered
        last_time = max((t for end, t in ends if end <= cut), default=-1)
        expected = [m for m in messages if m[1] <= last_time]
        assert len(contents.messages) == len(expected), cut
        assert [msg_fields(m.message) for m in contents.messages] == [
            msg_fields(m) for _, _, m in expected]
        loss = contents.loss
        assert loss.bytes_total == cut and loss.bytes_read <= cut
        assert loss.messages_recovered == len(expected)
        assert loss.summary_missing == (cut < size - 8)
        assert loss.error  # every cut stops somewhere
        # Reading got at least to the end of the last complete chunk.
        last_end = max((end for end, _ in ends if end <= cut), default=0)
        assert last_end <= loss.bytes_read <= cut


_CRASH_WRITER = """
import math, sys
from needle_steering.bagio import BagWriter, jazzy_typestore
store = jazzy_typestore()
String = store.types['std_msgs/msg/String']
writer = BagWriter(sys.argv[1], {'/count': 'std_msgs/msg/String'}, chunk_size=1 << 20,
                   flush_period_s=math.inf, trim=False)
i = 0
while True:
    writer.write('/count', i, store.serialize_cdr(String(data=str(i)), 'std_msgs/msg/String'))
    i += 1
    if i % 50 == 0:
        writer.flush()
        print(i, flush=True)
"""


@pytest.mark.timeout(60)
def test_killed_writer_loses_only_the_unflushed_messages(tmp_path):
    path = tmp_path / 'killed'
    child = subprocess.Popen([sys.executable, '-c', _CRASH_WRITER, str(path)],
                             stdout=subprocess.PIPE, text=True, env=dict(os.environ))
    try:
        flushed = 0
        while flushed < 500:
            line = child.stdout.readline()
            assert line, 'writer exited early'
            flushed = int(line)
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=10)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
        child.stdout.close()
    contents = bagio.read_bag(path)
    assert contents.recovered and contents.loss.summary_missing
    count = len(contents.messages)
    # Everything flushed before the kill is back, and only whole flushes of 50.
    assert count >= flushed and count % 50 == 0
    assert [m.message.data for m in contents.messages] == [str(i) for i in range(count)]
    assert [m.log_time_ns for m in contents.messages] == list(range(count))


def test_recover_bag_on_a_complete_file_reads_everything(written):
    path, messages = written
    contents = bagio.recover_bag(Path(path) / 'run_0.mcap')
    assert contents.recovered and not contents.loss.summary_missing
    assert contents.loss.error == '' and contents.loss.bytes_lost == 0
    assert len(contents.messages) == len(messages)
    assert contents.types == TOPICS
