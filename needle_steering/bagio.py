"""
rosbag2 bags with MCAP storage: an incremental writer, a reader, and crash recovery.

Plain `mcap` and `rosbags`, no ROS client library, so reports and tests read bags anywhere.

Why not rosbags' own Writer: its MCAP storage keeps the open chunk in memory until 1 MiB
(fixed) and cannot be flushed, so a killed recorder would lose up to 1 MiB, all of a short
run. Here the `mcap` writer closes a chunk at `chunk_size` bytes or `flush_period_s` after the
previous flush, whichever comes first, and each closed chunk goes straight to the OS. A killed
process therefore loses only the open chunk: the messages written since the last flush (at
most `flush_period_s` of recording, and at most `chunk_size` bytes). The bag follows rosbag2
(metadata version 9, storage `mcap`, profile `ros2`, `ros2msg` schemas, one
`<name>_0.mcap`); `metadata.yaml` is written on close, so a bag without it is a crashed one
and `read_bag` recovers it.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
import contextlib
from dataclasses import dataclass, field
import functools
import gc
import io
from pathlib import Path
import threading
import time
from typing import Any

from mcap.records import Channel, Chunk, Footer, Message, Schema
from mcap.stream_reader import breakup_chunk, StreamReader
from mcap.writer import CompressionType, Writer
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.typesys import get_types_from_idl, get_types_from_msg, get_typestore, Stores
from rosbags.typesys.store import Typestore
import yaml

# 64 KiB holds about 500 PoseStamped; the period flush normally closes chunks well before.
DEFAULT_CHUNK_SIZE = 64 * 1024
DEFAULT_FLUSH_PERIOD_S = 1.0
ROSBAG2_VERSION = 9
_IDL_SEPARATOR = '=' * 80 + '\n'


@functools.cache
def jazzy_typestore() -> Typestore:
    """
    Return the rosbags type store of ROS 2 Jazzy (definitions and RIHS01 hashes).

    One shared store, so its compiled decoders are reused; never register types into it.
    """
    return get_typestore(Stores.ROS2_JAZZY)


def decode_cdr(store: Typestore, data: bytes | memoryview, msgtype: str) -> tuple[Any, int]:
    """
    Decode one CDR message, ignoring bytes after its payload.

    rclpy's serialize_message returns as many bytes as the rmw's size estimate, not the
    payload: a JointTrajectory comes with 16-80 stray bytes at the end, which rosbags'
    deserialize_cdr rejects ('CDR message size mismatch'). Bytes from a raw subscription
    are exact.

    :returns: the rosbags message object and the payload length with its 4-byte CDR header
    """
    if len(data) < 4 or bytes(data[:2]) not in (b'\x00\x00', b'\x00\x01'):
        raise ValueError(f'{msgtype}: not a CDR message (bad encapsulation header)')
    msgdef = store.get_msgdef(msgtype)
    decode = msgdef.deserialize_cdr_le if data[1] else msgdef.deserialize_cdr_be
    message, end = decode(memoryview(data)[4:], 0, msgdef.cls, store)
    return message, end + 4


class BagWriter:
    """
    Write a rosbag2 bag (MCAP storage) incrementally from serialized CDR messages.

    Thread safe: a recorder's callbacks and its flush timer may call it concurrently.
    """

    def __init__(self, path: Path | str, topics: Mapping[str, str], *,
                 chunk_size: int = DEFAULT_CHUNK_SIZE,
                 flush_period_s: float = DEFAULT_FLUSH_PERIOD_S,
                 offered_qos: Mapping[str, list[dict]] | None = None,
                 trim: bool = True,
                 clock: Callable[[], float] = time.monotonic, exist_ok: bool = False,
                 keep: Iterable[str] = ()) -> None:
        """
        Create the bag directory and start its MCAP file.

        :param path: bag directory; must not exist yet (as with rosbag2), unless `exist_ok`
            (a directory without a bag in it: `run` writes its node logs there first)
        :param topics: topic -> interface type, e.g. 'geometry_msgs/msg/PoseStamped'
        :param chunk_size: a chunk is closed once it holds this many bytes [bytes]
        :param flush_period_s: a write closes the open chunk when this long has passed since
            the previous flush [s] (on `clock`); `flush_if_due` does the same from a timer
        :param offered_qos: topic -> rosbag2 QoS dicts stored with the topic (for replay)
        :param trim: decode each message as its declared type (a wrong type raises) and drop
            bytes after the payload, so rosbags' strict reader accepts data from rclpy's
            serialize_message (see `decode_cdr`); raw-subscription bytes need neither
        :param clock: monotonic time source [s] for the flush period
        :param keep: topics whose messages are also kept in memory as written (`kept`)
        """
        self.path = Path(path)
        self.topics = dict(topics)
        self.mcap_path = self.path / f'{self.path.name}_0.mcap'
        self._flush_period_s = float(flush_period_s)
        self._trim = trim
        self._clock = clock
        self._lock = threading.Lock()
        self._typestore = jazzy_typestore()
        self._qos = {topic: list((offered_qos or {}).get(topic, [])) for topic in self.topics}
        # Unknown types fail here, before anything is created on disk.
        self._definitions = {msgtype: self._typestore.generate_msgdef(msgtype, ros_version=2)[0]
                             for msgtype in self.topics.values()}
        self._hashes = {msgtype: self._typestore.hash_rihs01(msgtype)
                        for msgtype in self._definitions}
        self._counts = dict.fromkeys(self.topics, 0)
        self._keep = frozenset(keep)
        self._kept: list[tuple[str, int, bytes]] = []
        self._start_ns: int | None = None
        self._end_ns = 0
        if exist_ok and ((self.path / 'metadata.yaml').exists() or self.mcap_path.exists()):
            raise FileExistsError(f'{self.path}: holds a bag already')
        self.path.mkdir(parents=True, exist_ok=exist_ok)
        # A 1-byte buffer passes every record batch (a whole chunk) straight to the OS.
        self._file = io.BufferedWriter(io.FileIO(self.mcap_path, 'xb'), buffer_size=1)
        self._writer = Writer(self._file, chunk_size=chunk_size,
                              compression=CompressionType.NONE)
        self._writer.start(profile='ros2', library='needle_steering')
        self._channels = self._register()
        self._last_flush = self._clock()
        self._closed = False

    def _register(self) -> dict[str, int]:
        self._schemas = {
            msgtype: self._writer.register_schema(name=msgtype, encoding='ros2msg',
                                                  data=text.encode())
            for msgtype, text in self._definitions.items()
        }
        return {topic: self._register_channel(topic, msgtype)
                for topic, msgtype in self.topics.items()}

    def _register_channel(self, topic: str, msgtype: str) -> int:
        metadata = {
            'offered_qos_profiles': _dump_yaml(self._qos[topic]) if self._qos[topic] else '',
            'topic_type_hash': self._hashes[msgtype],
        }
        return self._writer.register_channel(
            topic=topic, message_encoding='cdr', schema_id=self._schemas[msgtype],
            metadata=metadata)

    def add_topic(self, topic: str, msgtype: str,
                  offered_qos: list[dict] | None = None) -> None:
        """
        Declare one more topic while the bag is open (a recorder that discovers topics).

        :raises KeyError: an unknown interface type (nothing is changed)
        :raises ValueError: the topic is declared already with another type, or the bag is closed
        """
        with self._lock:
            if self._closed:
                raise ValueError(f'bag {self.path} is closed')
            known = self.topics.get(topic)
            if known is not None:
                if known != msgtype:
                    raise ValueError(f'topic {topic!r} is {known} in bag {self.path}, '
                                     f'not {msgtype}')
                return
            if msgtype not in self._definitions:
                text = self._typestore.generate_msgdef(msgtype, ros_version=2)[0]
                self._definitions[msgtype] = text
                self._hashes[msgtype] = self._typestore.hash_rihs01(msgtype)
                self._schemas[msgtype] = self._writer.register_schema(
                    name=msgtype, encoding='ros2msg', data=text.encode())
            self.topics[topic] = msgtype
            self._qos[topic] = list(offered_qos or [])
            self._counts[topic] = 0
            self._channels[topic] = self._register_channel(topic, msgtype)

    def write(self, topic: str, t_ns: int, data: bytes) -> None:
        """
        Append one serialized message.

        :param topic: one of the topics given at construction
        :param t_ns: log (receive) time [ns]
        :param data: CDR bytes, e.g. from rclpy's serialize_message or a raw subscription
        """
        with self._lock:
            if self._closed:
                raise ValueError(f'bag {self.path} is closed')
            channel = self._channels.get(topic)
            if channel is None:
                raise KeyError(f'topic {topic!r} was not declared for bag {self.path}')
            t_ns = int(t_ns)
            if self._trim:
                _, length = decode_cdr(self._typestore, data, self.topics[topic])
                data = data[:length]
            data = bytes(data)
            self._writer.add_message(channel_id=channel, log_time=t_ns, data=data,
                                     publish_time=t_ns, sequence=self._counts[topic])
            if topic in self._keep:
                self._kept.append((topic, t_ns, data))
            self._counts[topic] += 1
            self._start_ns = t_ns if self._start_ns is None else min(self._start_ns, t_ns)
            self._end_ns = max(self._end_ns, t_ns)
            self._flush_if_due_locked()

    def kept(self, readers: Mapping[str, Callable[[bytes], Any]] | None = None) -> BagContents:
        """
        Return the kept topics' messages as written, decoded as `read_bag` decodes the file.

        What reading the kept topics back from the closed bag gives, without reading it: the
        same bytes and log times, the same decoders, the same order.
        """
        with self._lock:
            records = list(self._kept)
        types = dict(self.topics)
        with _gc_paused():
            messages = [BagMessage(topic, types[topic], t_ns,
                                   _decode(self._typestore, readers or {}, types[topic], data))
                        for topic, t_ns, data in records]
        messages.sort(key=lambda m: m.log_time_ns)
        return BagContents(path=self.path, messages=messages, types=types)

    def flush(self) -> None:
        """Close the open chunk (if it has messages) and hand everything to the OS."""
        with self._lock:
            if not self._closed:
                self._flush_locked()

    def flush_if_due(self) -> None:
        """Flush when `flush_period_s` has passed since the previous flush."""
        with self._lock:
            if not self._closed:
                self._flush_if_due_locked()

    def _flush_if_due_locked(self) -> None:
        if self._clock() - self._last_flush >= self._flush_period_s:
            self._flush_locked()

    def _flush_locked(self) -> None:
        self._writer.flush()
        self._last_flush = self._clock()

    @property
    def closed(self) -> bool:
        """True once `close` has run."""
        return self._closed

    @property
    def message_counts(self) -> dict[str, int]:
        """Messages written per topic so far."""
        with self._lock:
            return dict(self._counts)

    def close(self) -> None:
        """Write the summary and footer, then metadata.yaml (so a bag with it is complete)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            info = self._bagfile_information()
            self._writer.add_metadata('rosbag2', {'serialized_metadata': _dump_yaml(info)})
            self._writer.finish()
            self._file.close()
        metadata = self.path / 'metadata.yaml'
        tmp = metadata.with_suffix('.yaml.tmp')
        tmp.write_text(_dump_yaml({'rosbag2_bagfile_information': info}), encoding='utf8')
        tmp.replace(metadata)

    def _bagfile_information(self) -> dict:
        count = sum(self._counts.values())
        start = self._start_ns if self._start_ns is not None else 0
        duration = self._end_ns - start if count else 0
        return {
            'version': ROSBAG2_VERSION,
            'storage_identifier': 'mcap',
            'relative_file_paths': [self.mcap_path.name],
            'duration': {'nanoseconds': duration},
            'starting_time': {'nanoseconds_since_epoch': start},
            'message_count': count,
            'topics_with_message_count': [
                {
                    'topic_metadata': {
                        'name': topic,
                        'type': msgtype,
                        'serialization_format': 'cdr',
                        'offered_qos_profiles': self._qos[topic],
                        'type_description_hash': self._hashes[msgtype],
                    },
                    'message_count': self._counts[topic],
                }
                for topic, msgtype in self.topics.items()
            ],
            'compression_format': '',
            'compression_mode': '',
            'files': [{
                'path': self.mcap_path.name,
                'starting_time': {'nanoseconds_since_epoch': start},
                'duration': {'nanoseconds': duration},
                'message_count': count,
            }],
            'custom_data': {},
            'ros_distro': 'jazzy',
        }

    def __enter__(self) -> BagWriter:
        """Return the open writer."""
        return self

    def __exit__(self, *exc_info: object) -> None:
        """Close the bag, also after an error: what was recorded stays readable."""
        self.close()


# libyaml's emitter where PyYAML has it: the same text, 5x faster (metadata.yaml at close).
_DUMPER = getattr(yaml, 'CSafeDumper', yaml.SafeDumper)


def _dump_yaml(data: Any) -> str:
    return yaml.dump(data, Dumper=_DUMPER, default_flow_style=False, sort_keys=False)


@dataclass(frozen=True)
class BagMessage:
    """One decoded message of a bag."""

    topic: str
    msgtype: str
    log_time_ns: int  # receive time [ns] (simulated time when /clock drove the recorder)
    message: Any      # rosbags message object (same field names as the rclpy message)


@dataclass(frozen=True)
class LossReport:
    """What crash recovery got back from a truncated MCAP file."""

    bytes_total: int         # file size [bytes]
    bytes_read: int          # end of the last complete record [bytes]
    messages_recovered: int
    chunks_recovered: int
    summary_missing: bool    # no footer: the writer never closed the file
    error: str               # why reading stopped early ('' when it reached the footer)
    last_log_time_ns: int | None = None  # latest log time of a recovered message [ns]

    @property
    def bytes_lost(self) -> int:
        """Bytes after the last complete record (the open chunk, partly written) [bytes]."""
        return self.bytes_total - self.bytes_read


@dataclass(frozen=True)
class BagContents:
    """Every message of a bag, decoded and sorted by log time."""

    path: Path
    messages: list[BagMessage]
    types: dict[str, str]                # topic -> interface type
    recovered: bool = False              # True when read by crash recovery, see `loss`
    loss: LossReport | None = None
    namespace: str = '/'                 # recorded under (without_namespace): '/', '/rig1'
    by_topic: dict[str, list[BagMessage]] = field(init=False)

    def __post_init__(self) -> None:
        """Group the messages per topic (in log time order)."""
        groups: dict[str, list[BagMessage]] = {topic: [] for topic in self.types}
        for message in self.messages:
            groups.setdefault(message.topic, []).append(message)
        object.__setattr__(self, 'by_topic', groups)

    def topic(self, name: str) -> list[BagMessage]:
        """Return the messages of one topic; an empty list when it has none."""
        return self.by_topic.get(name, [])

    @property
    def counts(self) -> dict[str, int]:
        """Messages per topic."""
        return {topic: len(messages) for topic, messages in self.by_topic.items()}


# Topics every closed-loop bag has; their prefix is the namespace the run was recorded under.
_NAMESPACE_MARKERS = ('/needle/events', '/sim/tip_pose', '/needle/tip_pose')


def bag_namespace(topics) -> str:
    """
    Return the namespace a closed-loop bag was recorded under ('/' for none).

    A run under `--namespace rig1` records /rig1/needle/events etc.: the prefix before the
    first marker topic found (events, true or tracked tip pose) is the namespace.
    """
    topics = set(topics)
    for marker in _NAMESPACE_MARKERS:
        if marker in topics:
            return '/'
        for topic in sorted(topics):
            if topic.endswith(marker) and len(topic) > len(marker):
                return topic[:-len(marker)]
    return '/'


def without_namespace(contents: BagContents) -> BagContents:
    """
    Return the bag's contents under the contract's topic names, its namespace noted.

    /NS/needle/tip_pose becomes /needle/tip_pose, /NS/clock becomes /clock; a topic outside
    the namespace keeps its name. A bag without a namespace is returned as it is.
    """
    namespace = bag_namespace(contents.types)
    if namespace == '/':
        return contents
    prefix = namespace + '/'

    def strip(topic: str) -> str:
        return topic[len(namespace):] if topic.startswith(prefix) else topic

    messages = [BagMessage(strip(m.topic), m.msgtype, m.log_time_ns, m.message)
                for m in contents.messages]
    return BagContents(contents.path, messages, {strip(t): v for t, v in contents.types.items()},
                       contents.recovered, contents.loss, namespace)


def _mcap_file(path: Path) -> Path:
    if path.is_file():
        return path
    files = sorted(path.glob('*.mcap'))
    if len(files) != 1:
        raise FileNotFoundError(f'{path}: expected one .mcap file, found {len(files)}')
    return files[0]


def read_bag(path: Path | str, topics: Iterable[str] | None = None,
             readers: Mapping[str, Callable[[bytes], Any]] | None = None) -> BagContents:
    """
    Read a bag (directory or .mcap file) and decode every message.

    A bag that rosbags cannot open (no metadata.yaml, or a truncated .mcap without its
    summary) is read by `recover_bag` instead; the result then has `recovered=True`.

    :param topics: decode only these topics' messages (None: all); `types` lists every topic
    :param readers: interface type -> a decoder of its CDR bytes to use instead of rosbags'
        (e.g. ros/cdr.READERS: light objects with the same field names, 5-10x faster)
    """
    readers = dict(readers or {})
    path = Path(path)
    wanted = None if topics is None else set(topics)
    if not path.exists():
        raise FileNotFoundError(f'{path}: no such bag')
    if path.is_dir() and not (path / 'metadata.yaml').exists():
        return recover_bag(path, topics)  # the recorder never closed it
    try:
        with AnyReader([path]) as reader, _gc_paused():
            types = {conn.topic: conn.msgtype for conn in reader.connections}
            connections = [conn for conn in reader.connections
                           if wanted is None or conn.topic in wanted]
            messages = [
                BagMessage(conn.topic, conn.msgtype, timestamp,
                           _decode(reader.typestore, readers, conn.msgtype, raw))
                for conn, timestamp, raw in (reader.messages(connections=connections)
                                             if connections else ())
            ]
    except AnyReaderError:
        return recover_bag(path, topics)
    messages.sort(key=lambda m: m.log_time_ns)
    return BagContents(path=path, messages=messages, types=types)


@contextlib.contextmanager
def _gc_paused():
    """
    Pause the cyclic garbage collector for a block that only creates long-lived objects.

    Decoding a run's 10,000 messages creates 200,000 small objects, none of them garbage;
    the collections they triggered were a third of the time.
    """
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


def _decode(store: Typestore, readers: Mapping[str, Callable[[bytes], Any]], msgtype: str,
            data: bytes) -> Any:
    """Decode one message: by its type's reader if there is one, else by rosbags."""
    reader = readers.get(msgtype)
    return reader(data) if reader is not None else decode_cdr(store, data, msgtype)[0]


@dataclass
class _Scan:
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    raw: list[tuple[Channel, Message]] = field(default_factory=list)
    chunks: int = 0
    bytes_read: int = 0
    footer: bool = False
    error: str = ''


def _scan(stream: io.BufferedReader) -> _Scan:
    """Read records in file order until the footer or the first incomplete record."""
    scan = _Scan()
    # Chunk CRCs catch a chunk cut short (the reader would otherwise parse its remains).
    reader = StreamReader(stream, emit_chunks=True, validate_crcs=True)
    try:
        for record in reader.records:
            if isinstance(record, Chunk):
                # Split only complete, CRC-checked chunks; a broken one ends the scan.
                for inner in breakup_chunk(record, validate_crc=True):
                    _take(scan, inner)
                scan.chunks += 1
            else:
                _take(scan, record)
                scan.footer = isinstance(record, Footer)
            scan.bytes_read = stream.tell()
        scan.bytes_read = stream.tell()  # the closing magic after the footer
    except Exception as err:  # noqa: BLE001 - any parse failure marks the end of the data
        scan.error = f'{type(err).__name__}: {err}' if str(err) else type(err).__name__
    return scan


def _take(scan: _Scan, record: object) -> None:
    if isinstance(record, Schema):
        scan.schemas[record.id] = record
    elif isinstance(record, Channel):
        scan.channels[record.id] = record
    elif isinstance(record, Message):
        scan.raw.append((scan.channels[record.channel_id], record))


def _recovery_typestore(scan: _Scan) -> Typestore:
    """
    Return a type store for the file's own schemas.

    The shared Jazzy store when every schema is its definition text (what BagWriter writes);
    else a store built from the schemas.
    """
    jazzy = jazzy_typestore()
    if all(schema.encoding == 'ros2msg' and schema.name in jazzy.fielddefs
           and schema.data.decode() == jazzy.generate_msgdef(schema.name, ros_version=2)[0]
           for schema in scan.schemas.values()):
        return jazzy
    types = dict(jazzy.fielddefs)
    for schema in scan.schemas.values():
        text = schema.data.decode()
        if schema.encoding == 'ros2msg':
            types.update(get_types_from_msg(text, schema.name))
        elif schema.encoding == 'ros2idl' and text.startswith(_IDL_SEPARATOR):
            # Concatenated IDLs, each after a separator and an 'IDL: name' line.
            for part in text.split(_IDL_SEPARATOR)[1:]:
                types.update(get_types_from_idl(part.split('\n', 1)[1]))
        elif schema.encoding == 'ros2idl':
            types.update(get_types_from_idl(text))
    store = get_typestore(Stores.EMPTY)
    store.register(types)
    return store


def recover_bag(path: Path | str, topics: Iterable[str] | None = None) -> BagContents:
    """
    Recover every complete chunk of a bag whose writer did not close it.

    :param path: bag directory (with or without metadata.yaml) or its .mcap file
    :param topics: decode only these topics' messages (None: all); the loss report still
        counts every recovered message
    :returns: the decoded messages in log time order, `recovered=True` and a `LossReport`
    """
    path = Path(path)
    mcap_path = _mcap_file(path)
    with mcap_path.open('rb') as stream:
        scan = _scan(stream)
    store = _recovery_typestore(scan)
    schema_names = {sid: schema.name for sid, schema in scan.schemas.items()}
    types = {ch.topic: schema_names.get(ch.schema_id, '') for ch in scan.channels.values()}
    wanted = None if topics is None else set(topics)
    messages = [
        BagMessage(channel.topic, types[channel.topic], record.log_time,
                   decode_cdr(store, record.data, types[channel.topic])[0])
        for channel, record in scan.raw if wanted is None or channel.topic in wanted
    ]
    messages.sort(key=lambda m: m.log_time_ns)
    loss = LossReport(
        bytes_total=mcap_path.stat().st_size, bytes_read=scan.bytes_read,
        messages_recovered=len(scan.raw), chunks_recovered=scan.chunks,
        summary_missing=not scan.footer, error=scan.error,
        last_log_time_ns=max((record.log_time for _, record in scan.raw), default=None))
    return BagContents(path=path, messages=messages, types=types, recovered=True, loss=loss)
