"""
`needle-steering compare` and compare.compare_bags: two bags, topic by topic (no ROS needed).

Bags are written with bagio.BagWriter from rosbags-serialized messages, so each test knows
exactly which message differs where; the sample bag is compared with itself on real data.
"""

import math
import os
from pathlib import Path
import subprocess
import sys

import pytest

from needle_steering.bagio import BagWriter, jazzy_typestore
from needle_steering.cli import main
from needle_steering.compare import compare_bags

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / 'bags' / 'short-3d-2'
KAPPA = '/needle/kappa_max'
EVENTS = '/needle/events'
VECTOR = 'geometry_msgs/msg/Vector3Stamped'
STRING = 'std_msgs/msg/String'
S = 10**9


def _kappa(t_s: float, x: float, frame: str = 'world'):
    types = jazzy_typestore().types
    sec, nsec = divmod(round(t_s * S), S)
    return types[VECTOR](
        header=types['std_msgs/msg/Header'](
            stamp=types['builtin_interfaces/msg/Time'](sec=sec, nanosec=nsec), frame_id=frame),
        vector=types['geometry_msgs/msg/Vector3'](x=x, y=0.5, z=1.0))


def _string(text: str):
    return jazzy_typestore().types[STRING](data=text)


def _bag(path: Path, kappas=(), events=(), **writer_options) -> Path:
    """Write `kappas` ((t_s, x) or messages) and `events` (strings), log time = stamp/order."""
    store = jazzy_typestore()
    with BagWriter(path, {KAPPA: VECTOR, EVENTS: STRING}, **writer_options) as writer:
        for item in kappas:
            message = item if not isinstance(item, tuple) else _kappa(*item)
            t_ns = message.header.stamp.sec * S + message.header.stamp.nanosec
            writer.write(KAPPA, t_ns, bytes(store.serialize_cdr(message, VECTOR)))
        for k, text in enumerate(events):
            writer.write(EVENTS, k * S, bytes(store.serialize_cdr(_string(text), STRING)))
    return path


SERIES = [(float(t), 10.0 + 0.1 * t) for t in range(1, 9)]


def test_equal_bags_agree_and_exit_0(tmp_path, capsys):
    a = _bag(tmp_path / 'a', SERIES, ['{"event": "x", "stamp": 1.0}'])
    b = _bag(tmp_path / 'b', list(reversed(SERIES)), ['{"stamp": 1.0, "event": "x"}'])
    comparison = compare_bags(a, b)
    assert comparison.agree
    kappa = {t.topic: t for t in comparison.topics}[KAPPA]
    assert (kappa.matched, kappa.missing, kappa.extra, kappa.differing) == (8, 0, 0, 0)
    assert kappa.paired_by == 'header stamp'
    assert main(['compare', str(a), str(b)]) == 0
    assert 'the bags agree on 2 topics' in capsys.readouterr().out


def test_first_difference_names_the_stamp_field_and_both_values(tmp_path, capsys):
    changed = [(t, x + (1e-6 if t >= 3 else 0.0)) for t, x in SERIES]
    a, b = _bag(tmp_path / 'a', SERIES), _bag(tmp_path / 'b', changed)
    kappa = compare_bags(a, b, [KAPPA]).topics[0]
    assert (kappa.matched, kappa.differing) == (2, 6)
    first = kappa.first_difference
    assert first.stamp_ns == 3 * S and first.field == 'vector.x'
    assert first.expected == SERIES[2][1] and first.actual == SERIES[2][1] + 1e-6
    assert main(['compare', str(a), str(b), '--topics', KAPPA]) == 1
    out = capsys.readouterr().out
    assert (f'{KAPPA}: 2 matched, 0 missing, 0 extra, 6 differing' in out
            and 'first difference at stamp 3.000000000 s, vector.x: expected 10.3' in out)
    assert compare_bags(a, b, [KAPPA], tolerance=1e-5).agree
    assert compare_bags(a, b, [KAPPA], tolerance=0.0, rel_tolerance=1e-6).agree
    assert main(['compare', str(a), str(b), '--tolerance', '2e-6']) == 0


def test_missing_and_extra_messages_by_stamp(tmp_path):
    actual = [item for item in SERIES if item[0] != 4.0] + [(9.0, 1.0), (9.0, 1.0)]
    kappa = compare_bags(_bag(tmp_path / 'a', SERIES), _bag(tmp_path / 'b', actual),
                         [KAPPA]).topics[0]
    assert (kappa.matched, kappa.missing, kappa.extra, kappa.differing) == (7, 1, 2, 0)
    assert kappa.first_missing == 'stamp 4.000000000 s'
    assert kappa.first_extra == 'stamp 9.000000000 s'
    assert not kappa.agree


def test_nan_equals_nan_and_ignored_fields(tmp_path):
    a = _bag(tmp_path / 'a', [_kappa(1.0, math.nan, 'world'), _kappa(2.0, 1.0, 'world')])
    b = _bag(tmp_path / 'b', [_kappa(1.0, math.nan, 'tip'), _kappa(2.0, 1.0, 'tip')])
    kappa = compare_bags(a, b, [KAPPA]).topics[0]
    assert kappa.first_difference.field == 'header.frame_id'
    assert (kappa.first_difference.expected, kappa.first_difference.actual) == ('world', 'tip')
    assert compare_bags(a, b, [KAPPA], ignore=['header.frame_id']).agree
    assert compare_bags(a, b, [KAPPA], ignore=['header']).agree


def test_json_strings_compare_as_json_with_the_tolerance(tmp_path):
    a = _bag(tmp_path / 'a', events=['{"event": "target_reached", "target": "T1", '
                                     '"stamp": 4.0}', 'plain'])
    b = _bag(tmp_path / 'b', events=['{"event": "target_reached", "target": "T2", '
                                     '"stamp": 4.0000000001}', 'plain'])
    events = compare_bags(a, b, [EVENTS]).topics[0]
    assert events.paired_by == 'order'
    assert (events.matched, events.differing) == (1, 1)
    assert events.first_difference.key == 'message #0'
    assert events.first_difference.field == 'data{target}'
    assert compare_bags(a, b, [EVENTS], ignore=['data{target}']).agree  # stamp within 1e-9
    c = _bag(tmp_path / 'c', events=['{"event": "target_reached"}'])
    events = compare_bags(a, c, [EVENTS]).topics[0]
    assert (events.differing, events.missing, events.first_missing) == (1, 1, 'message #1')


def test_bad_input_exit_2(tmp_path, capsys):
    a = _bag(tmp_path / 'a', SERIES)
    assert main(['compare', str(a), str(tmp_path / 'none')]) == 2
    assert main(['compare', str(a), str(a), '--topics', '/nope']) == 2
    (tmp_path / 'junk').mkdir()
    (tmp_path / 'junk' / 'junk_0.mcap').write_bytes(b'not a bag')
    assert main(['compare', str(a), str(tmp_path / 'junk')]) == 2
    with pytest.raises(SystemExit) as exited:  # argparse: the option's own message
        main(['compare', str(a), str(a), '--tolerance', '-1'])
    assert exited.value.code == 2
    err = capsys.readouterr().err
    assert err.count('\n') == 4 and 'Traceback' not in err
    assert 'no such bag' in err and 'no topic /nope' in err and 'not a bag' in err
    assert 'must be a finite number >= 0' in err


def test_a_truncated_bag_is_recovered_and_its_loss_stated(tmp_path, capsys):
    series = [(0.1 * k, float(k)) for k in range(1, 301)]
    expected = _bag(tmp_path / 'expected', series)
    actual = _bag(tmp_path / 'actual', series, chunk_size=2048)  # many chunks
    mcap = actual / 'actual_0.mcap'
    os.truncate(mcap, mcap.stat().st_size // 2)  # the summary and later chunks gone
    (actual / 'metadata.yaml').unlink()  # as after a killed recorder
    comparison = compare_bags(expected, actual, [KAPPA])
    kappa = comparison.topics[0]
    assert 0 < kappa.matched < 300 and kappa.differing == 0 and kappa.extra == 0
    assert kappa.missing == 300 - kappa.matched == kappa.lost  # all after the recovered end
    assert comparison.notes and 'was not closed by its recorder' in comparison.notes[0]
    assert main(['compare', str(expected), str(actual), '--topics', KAPPA]) == 1
    out = capsys.readouterr().out
    assert 'actual bag' in out and 'recovered' in out and 'lost with its truncated end' in out


def test_the_sample_bag_agrees_with_itself():
    topics = ['/needle/obstacles', '/diagnostics', '/needle/events', '/needle/plan']
    comparison = compare_bags(SAMPLE, SAMPLE / 'short-3d-2_0.mcap', topics)
    assert comparison.agree, comparison.describe()
    counts = {t.topic: (t.matched, t.paired_by) for t in comparison.topics}
    assert counts['/needle/obstacles'][1] == 'order' and counts['/needle/obstacles'][0] > 100
    assert counts['/diagnostics'][1] == 'header stamp' and counts['/needle/events'][0] >= 3


def test_the_pytest_plugin_is_registered_and_imports_no_ros():
    from importlib.metadata import entry_points
    plugins = {ep.name: ep.value for ep in entry_points(group='pytest11')}
    assert plugins.get('needle_steering') == 'needle_steering.testing'
    code = ('import sys, needle_steering.testing; '
            'sys.exit(sorted(m for m in sys.modules if m.split(".")[0] in '
            '("rclpy", "rosbags", "mcap", "numpy")) or 0)')
    done = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
