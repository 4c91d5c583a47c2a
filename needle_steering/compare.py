"""
`needle-steering compare EXPECTED_BAG ACTUAL_BAG`: whether two bags say the same thing.

For integration tests against a recorded run: the messages of each topic are paired, by
header stamp when the type has a `header` (the n-th message stamped t in one bag with the
n-th stamped t in the other), else by their order in log time. A pair agrees when every
field does: floating-point fields within `tolerance` (absolute) or `rel_tolerance`
(relative to the larger magnitude), NaN equal to NaN, everything else exactly; a string
holding JSON in both bags (the `/needle/events` objects) is compared as JSON, so its numbers
get the tolerance too. Fields can be left out by path (`ignore`).

Per topic the comparison counts the pairs that agree (matched) and that do not (differing),
the expected messages without a partner (missing) and the actual ones without (extra), and
keeps the first difference: its stamp, field and both values. Bags are read as `report` reads
them (bag_run.open_bag): a truncated bag is recovered chunk by chunk and the comparison
states what was lost. No ROS client library is needed.
"""

from __future__ import annotations

import argparse
from collections.abc import Iterable, Sequence
import dataclasses
from dataclasses import dataclass, field
import fnmatch
import json
import math
from pathlib import Path
import re
from typing import Any

import numpy as np
import yaml

from .bagio import BagContents, BagMessage
from .cmdline import BadInput, EXIT_FAILURE, EXIT_OK

DEFAULT_TOLERANCE = 1e-9      # absolute, on floating-point fields
DEFAULT_REL_TOLERANCE = 1e-9  # relative to the larger magnitude of the two
_NS_PER_S = 10**9
_INDEX = re.compile(r'\[\d+\]')


@dataclass(frozen=True)
class Difference:
    """The first field in which a pair of messages differs."""

    key: str        # which message: 'stamp 7.000000000 s' or 'message #12'
    stamp_ns: int | None  # header stamp [ns] (None for a topic paired by order)
    field: str      # field path, e.g. 'vector.x', 'poses[2].position.z', 'data{stamp}'
    expected: Any
    actual: Any

    def describe(self) -> str:
        """Return e.g. 'stamp 7.000000000 s, vector.x: expected 5.2, actual 5.3'."""
        return (f'{self.key}, {self.field}: expected {_show(self.expected)}, '
                f'actual {_show(self.actual)}')


@dataclass(frozen=True)
class TopicComparison:
    """How one topic's messages compare."""

    topic: str
    paired_by: str       # 'header stamp' or 'order'
    expected_count: int
    actual_count: int
    matched: int         # pairs that agree
    differing: int       # pairs that do not
    missing: int         # expected messages with no partner in the actual bag
    extra: int           # actual messages with no partner in the expected bag
    first_difference: Difference | None = None
    first_missing: str | None = None  # key of the first missing message
    first_extra: str | None = None
    lost: int = 0        # of `missing`: logged after the end of a recovered actual bag
    extra_lost: int = 0  # of `extra`: logged after the end of a recovered expected bag
    notes: tuple[str, ...] = ()

    @property
    def agree(self) -> bool:
        """True when every message has a partner and every pair agrees."""
        return self.differing == 0 and self.missing == 0 and self.extra == 0

    def describe(self) -> str:
        """Return the topic's lines of the printed comparison."""
        head = (f'{self.topic}: {self.matched} matched, {self.missing} missing, '
                f'{self.extra} extra, {self.differing} differing '
                f'({self.expected_count} expected, {self.actual_count} actual, paired by '
                f'{self.paired_by})')
        lines = [head + (' : agree' if self.agree else ' : DIFFER')]
        if self.first_difference is not None:
            lines.append(f'  first difference at {self.first_difference.describe()}')
        if self.first_missing is not None:
            lines.append(f'  first missing: {self.first_missing}'
                         + (f' ({self.lost} of them logged after the recovered end of the '
                            'actual bag: lost with its truncated end)' if self.lost else ''))
        if self.first_extra is not None:
            lines.append(f'  first extra: {self.first_extra}'
                         + (f' ({self.extra_lost} of them logged after the recovered end of '
                            'the expected bag: lost with its truncated end)'
                            if self.extra_lost else ''))
        lines.extend(f'  note: {note}' for note in self.notes)
        return '\n'.join(lines)


@dataclass(frozen=True)
class BagComparison:
    """The comparison of two bags, topic by topic."""

    expected: Path
    actual: Path
    topics: list[TopicComparison]
    notes: list[str] = field(default_factory=list)  # recovered bags: what was lost

    @property
    def agree(self) -> bool:
        """True when every compared topic agrees."""
        return all(topic.agree for topic in self.topics)

    @property
    def differing_topics(self) -> list[str]:
        """The topics that do not agree."""
        return [topic.topic for topic in self.topics if not topic.agree]

    def describe(self) -> str:
        """Return the whole printed comparison (one block per topic, then the verdict)."""
        lines = [f'note: {note}' for note in self.notes]
        lines += [topic.describe() for topic in self.topics]
        if self.agree:
            lines.append(f'the bags agree on {len(self.topics)} topics')
        else:
            lines.append(f'the bags differ on {len(self.differing_topics)} of '
                         f'{len(self.topics)} topics: {", ".join(self.differing_topics)}')
        return '\n'.join(lines)


# --- Fields -------------------------------------------------------------------------------------

def _show(value: Any) -> str:
    if isinstance(value, float):
        return repr(value)
    text = repr(value) if isinstance(value, str) else str(value)
    return text if len(text) <= 120 else text[:117] + '...'


def _fields(message: Any) -> list[str]:
    """Return the field names of a rosbags message (its dataclass, minus type and constants)."""
    return [f.name for f in dataclasses.fields(message)
            if f.name != '__msgtype__' and not f.name.isupper()]


def _is_message(value: Any) -> bool:
    return dataclasses.is_dataclass(value) and not isinstance(value, type)


class _Matcher:
    """Field-by-field comparison with the tolerances and ignored paths of one comparison."""

    def __init__(self, tolerance: float, rel_tolerance: float, ignore: Iterable[str]) -> None:
        self.tolerance = tolerance
        self.rel_tolerance = rel_tolerance
        self.ignore = tuple(ignore)

    def ignored(self, path: str) -> bool:
        if not self.ignore:
            return False
        plain = _INDEX.sub('', path)
        return any(plain == pattern or plain.startswith(pattern + '.')
                   or plain.startswith(pattern + '{')
                   or fnmatch.fnmatchcase(plain, pattern) or fnmatch.fnmatchcase(path, pattern)
                   for pattern in self.ignore)

    def close(self, a: float, b: float) -> bool:
        if math.isnan(a) or math.isnan(b):
            return math.isnan(a) and math.isnan(b)
        if a == b:  # equal infinities too
            return True
        return abs(a - b) <= max(self.tolerance, self.rel_tolerance * max(abs(a), abs(b)))

    def first_difference(self, a: Any, b: Any, path: str = '') -> tuple[str, Any, Any] | None:
        """Return (field path, expected, actual) of the first difference, or None."""
        if path and self.ignored(path):
            return None
        if _is_message(a) and _is_message(b):
            if type(a).__name__ != type(b).__name__:
                return path or '(type)', type(a).__name__, type(b).__name__
            for name in _fields(a):
                found = self.first_difference(getattr(a, name), getattr(b, name),
                                              f'{path}.{name}' if path else name)
                if found:
                    return found
            return None
        if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
            a, b = np.asarray(a).ravel(), np.asarray(b).ravel()  # rosbags' arrays are 1-D
            if a.shape != b.shape:
                return f'{path}[len]', len(a), len(b)
            if a.dtype.kind == 'f' or b.dtype.kind == 'f':
                equal = np.isclose(a, b, rtol=0.0, atol=self.tolerance, equal_nan=True)
                if self.rel_tolerance:
                    scale = np.maximum(np.abs(a), np.abs(b))
                    equal |= np.abs(a - b) <= self.rel_tolerance * scale
            else:
                equal = a == b
            if not np.all(equal):
                index = int(np.flatnonzero(~equal)[0])
                return f'{path}[{index}]', a[index].item(), b[index].item()
            return None
        if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
            if len(a) != len(b):
                return f'{path}[len]', len(a), len(b)
            for index, (x, y) in enumerate(zip(a, b)):
                found = self.first_difference(x, y, f'{path}[{index}]')
                if found:
                    return found
            return None
        if isinstance(a, dict) and isinstance(b, dict):  # JSON objects
            for key in sorted(set(a) | set(b), key=str):
                sub = f'{path}{{{key}}}'
                if key not in a or key not in b:
                    if not self.ignored(sub):
                        return sub, a.get(key, '(absent)'), b.get(key, '(absent)')
                    continue
                found = self.first_difference(a[key], b[key], sub)
                if found:
                    return found
            return None
        if isinstance(a, float) or isinstance(b, float):
            if (isinstance(a, (int, float)) and isinstance(b, (int, float))
                    and not isinstance(a, bool) and not isinstance(b, bool)
                    and self.close(float(a), float(b))):
                return None
            return path, a, b
        if isinstance(a, str) and isinstance(b, str) and a != b:
            parsed = _json_pair(a, b)
            if parsed is not None:
                return self.first_difference(parsed[0], parsed[1], path)
            return path, a, b
        if type(a) is not type(b) and not (isinstance(a, (int, np.integer))
                                           and isinstance(b, (int, np.integer))):
            return path, a, b
        return None if a == b else (path, a, b)


def _json_pair(a: str, b: str) -> tuple[Any, Any] | None:
    """Return both strings parsed as JSON containers, or None when either is not one."""
    if not (a.lstrip()[:1] in '{[' and b.lstrip()[:1] in '{[') or not a.strip() or not b.strip():
        return None
    try:
        x, y = json.loads(a), json.loads(b)
    except ValueError:
        return None
    return (x, y) if isinstance(x, (dict, list)) and isinstance(y, (dict, list)) else None


# --- Pairing ------------------------------------------------------------------------------------

def _stamp_ns(message: Any) -> int | None:
    header = getattr(message, 'header', None)
    stamp = getattr(header, 'stamp', None)
    if stamp is None or not hasattr(stamp, 'sec') or not hasattr(stamp, 'nanosec'):
        return None
    return int(stamp.sec) * _NS_PER_S + int(stamp.nanosec)


def _stamp_text(stamp_ns: int) -> str:
    sec, nsec = divmod(stamp_ns, _NS_PER_S)
    return f'stamp {sec}.{nsec:09d} s'


def _keys(messages: Sequence[BagMessage], by_stamp: bool) -> list[tuple]:
    """Return each message's pairing key: (stamp, occurrence) or (None, index)."""
    if not by_stamp:
        return [(None, index) for index in range(len(messages))]
    seen: dict[int, int] = {}
    keys = []
    for message in messages:
        stamp = _stamp_ns(message.message)
        seen[stamp] = seen.get(stamp, -1) + 1
        keys.append((stamp, seen[stamp]))
    return keys


def _key_text(key: tuple) -> str:
    stamp, index = key
    if stamp is None:
        return f'message #{index}'
    return _stamp_text(stamp) + (f' (#{index + 1} with that stamp)' if index else '')


def compare_topic(topic: str, expected: Sequence[BagMessage], actual: Sequence[BagMessage], *,
                  tolerance: float = DEFAULT_TOLERANCE,
                  rel_tolerance: float = DEFAULT_REL_TOLERANCE, ignore: Iterable[str] = (),
                  actual_end_ns: int | None = None,
                  expected_end_ns: int | None = None) -> TopicComparison:
    """
    Compare one topic's messages (each list in log-time order).

    :param actual_end_ns: log time of the last message recovered from a truncated actual bag;
        missing messages logged after it are counted as `lost`
    :param expected_end_ns: the same for a truncated expected bag and extra messages
    """
    matcher = _Matcher(tolerance, rel_tolerance, ignore)
    notes = []
    types = {m.msgtype for m in expected} | {m.msgtype for m in actual}
    by_stamp = bool(expected or actual) and all(
        _stamp_ns(m.message) is not None for m in (*expected, *actual))
    exp_keys, act_keys = _keys(expected, by_stamp), _keys(actual, by_stamp)
    act_index = {key: i for i, key in enumerate(act_keys)}
    exp_set = set(exp_keys)
    matched = differing = 0
    first_difference = None
    missing_keys = []
    lost = 0
    order = sorted(range(len(exp_keys)), key=exp_keys.__getitem__) if by_stamp else range(
        len(exp_keys))
    for i in order:
        key = exp_keys[i]
        j = act_index.get(key)
        if j is None:
            missing_keys.append(key)
            if actual_end_ns is not None and expected[i].log_time_ns > actual_end_ns:
                lost += 1
            continue
        if len(types) > 1:
            found = ('(type)', expected[i].msgtype, actual[j].msgtype)
        else:
            found = matcher.first_difference(expected[i].message, actual[j].message)
        if found is None:
            matched += 1
            continue
        differing += 1
        if first_difference is None:
            first_difference = Difference(_key_text(key), key[0], *found)
    extra = [j for j, key in enumerate(act_keys) if key not in exp_set]
    extra_keys = sorted(act_keys[j] for j in extra)
    extra_lost = (0 if expected_end_ns is None else
                  sum(actual[j].log_time_ns > expected_end_ns for j in extra))
    first_missing = _key_text(missing_keys[0]) if missing_keys else None
    if len(types) > 1:
        notes.append('the topic has another type in each bag: '
                     + ' vs '.join(sorted(types)))
    return TopicComparison(
        topic=topic, paired_by='header stamp' if by_stamp else 'order',
        expected_count=len(expected), actual_count=len(actual), matched=matched,
        differing=differing, missing=len(missing_keys), extra=len(extra_keys),
        first_difference=first_difference, first_missing=first_missing,
        first_extra=_key_text(extra_keys[0]) if extra_keys else None, lost=lost,
        extra_lost=extra_lost,
        notes=tuple(notes))


def _recorded_counts(path: Path) -> dict[str, int] | None:
    """Return the per-topic counts metadata.yaml promises, when the bag has one."""
    metadata = (path if path.is_dir() else path.parent) / 'metadata.yaml'
    try:
        info = yaml.safe_load(metadata.read_text(encoding='utf8'))['rosbag2_bagfile_information']
        return {entry['topic_metadata']['name']: int(entry['message_count'])
                for entry in info['topics_with_message_count']}
    except (OSError, KeyError, TypeError, ValueError, yaml.YAMLError):
        return None


def loss_notes(role: str, contents: BagContents,
               topics: Iterable[str] | None = None) -> list[str]:
    """
    Return what recovering a truncated bag lost, in words (nothing for a complete bag).

    :param topics: the topics whose loss to count from metadata.yaml (None: all)
    """
    if not contents.recovered or contents.loss is None:
        return []
    loss = contents.loss
    end = _recovered_end(contents)
    last = None if end is None else end / _NS_PER_S
    notes = [f'{role} bag {contents.path} was not closed by its recorder: recovered '
             f'{loss.messages_recovered} messages in {loss.chunks_recovered} chunks'
             + (f' (up to log time {last:.3f} s)' if last is not None else '')
             + f'; {loss.bytes_lost} of {loss.bytes_total} bytes unreadable'
             + (f' ({loss.error})' if loss.error else '')]
    promised = _recorded_counts(contents.path)
    if promised:
        counts = contents.counts
        short = [f'{topic} {promised[topic] - counts.get(topic, 0)} of {promised[topic]}'
                 for topic in sorted(promised) if counts.get(topic, 0) < promised[topic]
                 and (topics is None or topic in topics)]
        if short:
            notes.append(f'{role} bag: messages lost per its metadata.yaml: ' + ', '.join(short))
    return notes


def _recovered_end(contents: BagContents) -> int | None:
    """Return the log time of the last message of a recovered bag [ns] (None: complete)."""
    if not contents.recovered:
        return None
    if contents.loss is not None and contents.loss.last_log_time_ns is not None:
        return contents.loss.last_log_time_ns
    return contents.messages[-1].log_time_ns if contents.messages else None


def compare_contents(expected: BagContents, actual: BagContents,
                     topics: Sequence[str] | None = None, *,
                     tolerance: float = DEFAULT_TOLERANCE,
                     rel_tolerance: float = DEFAULT_REL_TOLERANCE,
                     ignore: Iterable[str] = ()) -> BagComparison:
    """
    Compare two read bags (bagio.BagContents) topic by topic.

    :param topics: the topics to compare; None: every topic of either bag
    :raises BadInput: a named topic is in neither bag
    """
    if topics is None:
        names = sorted(set(expected.types) | set(actual.types))
    else:
        names = list(dict.fromkeys(topics))
        unknown = [t for t in names if t not in expected.types and t not in actual.types]
        if unknown:
            raise BadInput(f'no topic {unknown[0]} in either bag (expected has '
                           f'{", ".join(sorted(expected.types)) or "none"})')
    notes = loss_notes('expected', expected, names) + loss_notes('actual', actual, names)
    ignore = tuple(ignore)
    compared = [compare_topic(name, expected.topic(name), actual.topic(name),
                              tolerance=tolerance, rel_tolerance=rel_tolerance, ignore=ignore,
                              actual_end_ns=_recovered_end(actual),
                              expected_end_ns=_recovered_end(expected))
                for name in names]
    return BagComparison(expected.path, actual.path, compared, notes)


def compare_bags(expected: Path | str, actual: Path | str,
                 topics: Sequence[str] | None = None, *,
                 tolerance: float = DEFAULT_TOLERANCE,
                 rel_tolerance: float = DEFAULT_REL_TOLERANCE,
                 ignore: Iterable[str] = ()) -> BagComparison:
    """
    Read two bags (recovering truncated ones) and compare them topic by topic.

    :param expected: the reference bag (directory or .mcap file)
    :param actual: the bag under test
    :param topics: the topics to compare; None: every topic of either bag
    :param tolerance: absolute tolerance on floating-point fields
    :param rel_tolerance: relative tolerance on floating-point fields
    :param ignore: field paths to leave out, indices dropped (e.g. 'header.frame_id',
        'status.values'); fnmatch patterns allowed
    :raises BadInput: a bag that does not exist or cannot be read, an unknown topic
    """
    from .bag_run import open_bag
    for value, name in ((tolerance, 'tolerance'), (rel_tolerance, 'rel_tolerance')):
        if not (value >= 0.0 and math.isfinite(value)):
            raise BadInput(f'{name} must be a finite number >= 0, got {value}')
    bags = []
    for path in (expected, actual):
        contents = open_bag(path, topics)
        if contents.recovered and contents.loss is not None and contents.loss.bytes_read == 0:
            raise BadInput(f'{path}: not a bag (no MCAP data: {contents.loss.error})')
        bags.append(contents)
    return compare_contents(*bags, topics, tolerance=tolerance, rel_tolerance=rel_tolerance,
                            ignore=ignore)


# --- Command line -------------------------------------------------------------------------------

def _tolerance_arg(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'not a number: {text!r}') from None
    if not (value >= 0.0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f'must be a finite number >= 0, got {text}')
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of `needle-steering compare` to `parser`."""
    parser.add_argument('expected', metavar='EXPECTED_BAG', help='the reference bag')
    parser.add_argument('actual', metavar='ACTUAL_BAG', help='the bag under test')
    parser.add_argument('--topics', nargs='+', metavar='TOPIC',
                        help='compare only these topics (default: every topic of either bag)')
    parser.add_argument('--tolerance', type=_tolerance_arg, default=DEFAULT_TOLERANCE,
                        metavar='X', help='absolute tolerance on floating-point fields '
                        f'(default {DEFAULT_TOLERANCE:g})')
    parser.add_argument('--rel-tolerance', type=_tolerance_arg, default=DEFAULT_REL_TOLERANCE,
                        metavar='X', help='relative tolerance on floating-point fields '
                        f'(default {DEFAULT_REL_TOLERANCE:g})')
    parser.add_argument('--ignore', action='append', default=[], metavar='FIELD',
                        help='leave out a field path, indices dropped (e.g. header.frame_id, '
                        'status.values; fnmatch patterns allowed; repeatable)')


def run(args: argparse.Namespace) -> int:
    """Run `needle-steering compare`; print the comparison; return 0 (agree) or 1."""
    comparison = compare_bags(args.expected, args.actual, args.topics,
                              tolerance=args.tolerance, rel_tolerance=args.rel_tolerance,
                              ignore=args.ignore)
    print(comparison.describe())
    return EXIT_OK if comparison.agree else EXIT_FAILURE
