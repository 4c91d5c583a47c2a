"""
The CDR bytes of the lockstep loop's hot messages, written and read without rclpy's types.

Every tracker period the device, the tracker and their subscribers exchange a few poses, a
tracker status and joint states. rclpy builds a Python message field by field and converts it
to C to publish it, and converts each received one back (measured on this machine: 120 us to
receive a PoseStamped, 190 us a PoseArray of 7, where decoding the bytes takes a few us);
across the loop's 30 000 such messages that was the largest share of a run's CPU
(BENCHMARKS.md, issue 11). So the nodes publish these as serialized bytes (rclpy publishes
bytes as they are) and take them from raw subscriptions, through this module.

The layout is plain CDR, little endian (the encapsulation header 00 01 00 00, then each field
aligned to its size from the payload's start; a string is its uint32 length with the NUL,
its bytes and the NUL; a sequence its uint32 count and its elements). The encoders give
rclpy's serialize_message bytes for the same message but for the padding, which is zero here
(rclpy leaves it as it was in memory; test_cdr.py holds the rest to it), and the decoders
return light objects with the messages' field names, so conversions.py's `*_from_msg`
functions read them as they read rclpy's and rosbags' messages.
"""

from __future__ import annotations

from collections.abc import Sequence
import struct
from types import SimpleNamespace

_HEADER_LE = b'\x00\x01\x00\x00'
_NS_PER_S = 10**9
_U32 = struct.Struct('<I')
_STAMP = struct.Struct('<iI')
_POSE = struct.Struct('<7d')
_POSE_SCALE = struct.Struct('<10d')
_LAYOUTS: dict[str, struct.Struct] = {}
_COUNTS = {'<': struct.Struct('<I'), '>': struct.Struct('>I')}


# --- Writing -----------------------------------------------------------------------------------

def _string(text: str) -> bytes:
    data = text.encode() + b'\x00'
    return _U32.pack(len(data)) + data


class _Writer:
    """Append fields at their CDR alignment (offsets count from the payload's start)."""

    __slots__ = ('parts', 'size')

    def __init__(self) -> None:
        self.parts: list[bytes] = []
        self.size = 0

    def put(self, data: bytes, alignment: int = 1) -> int:
        """Append `data` at the next multiple of `alignment`; return where it starts."""
        pad = -self.size % alignment
        if pad:
            self.parts.append(b'\x00' * pad)
        self.parts.append(data)
        self.size += pad + len(data)
        return self.size - len(data)

    def header(self, stamp_ns: int, frame_id: str) -> None:
        sec, nanosec = divmod(int(stamp_ns), _NS_PER_S)
        self.put(_STAMP.pack(sec, nanosec), 4)
        self.put(_string(frame_id), 4)

    def string(self, text: str) -> None:
        self.put(_string(text), 4)

    def doubles(self, values: Sequence[float]) -> None:
        """Put a sequence<double>: its count, then the values aligned to 8."""
        self.put(_U32.pack(len(values)), 4)
        if len(values):
            self.put(struct.pack(f'<{len(values)}d', *values), 8)

    def message(self) -> bytes:
        return _HEADER_LE + b''.join(self.parts)


def pose_stamped(stamp_ns: int, frame_id: str, pose7: Sequence[float]) -> bytes:
    """
    Return a geometry_msgs/PoseStamped.

    :param pose7: position x, y, z [m] and quaternion x, y, z, w
    """
    writer = _Writer()
    writer.header(stamp_ns, frame_id)
    writer.put(_POSE.pack(*pose7), 8)
    return writer.message()


def pose_array(stamp_ns: int, frame_id: str, poses7: Sequence[Sequence[float]]) -> bytes:
    """Return a geometry_msgs/PoseArray of poses given as (x, y, z, qx, qy, qz, qw)."""
    writer = _Writer()
    writer.header(stamp_ns, frame_id)
    writer.put(_U32.pack(len(poses7)), 4)
    if len(poses7):
        writer.put(b''.join(_POSE.pack(*pose) for pose in poses7), 8)
    return writer.message()


def path(stamp_ns: int, frame_id: str, poses7: Sequence[Sequence[float]]) -> bytes:
    """Return a nav_msgs/Path whose every PoseStamped carries the path's stamp and frame."""
    writer = _Writer()
    writer.header(stamp_ns, frame_id)
    writer.put(_U32.pack(len(poses7)), 4)
    for pose in poses7:
        writer.header(stamp_ns, frame_id)
        writer.put(_POSE.pack(*pose), 8)
    return writer.message()


def vector3_stamped(stamp_ns: int, frame_id: str, xyz: Sequence[float]) -> bytes:
    """Return a geometry_msgs/Vector3Stamped."""
    writer = _Writer()
    writer.header(stamp_ns, frame_id)
    writer.put(struct.pack('<3d', *xyz), 8)
    return writer.message()


def time_reference(stamp_ns: int, frame_id: str, time_ref_ns: int, source: str) -> bytes:
    """Return a sensor_msgs/TimeReference."""
    writer = _Writer()
    writer.header(stamp_ns, frame_id)
    writer.put(_STAMP.pack(*divmod(int(time_ref_ns), _NS_PER_S)), 4)
    writer.string(source)
    return writer.message()


def joint_state(stamp_ns: int, frame_id: str, names: Sequence[str],
                position: Sequence[float], velocity: Sequence[float],
                effort: Sequence[float] = ()) -> bytes:
    """Return a sensor_msgs/JointState."""
    writer = _Writer()
    writer.header(stamp_ns, frame_id)
    writer.put(_U32.pack(len(names)), 4)
    for name in names:
        writer.string(name)
    for values in (position, velocity, effort):
        writer.doubles([float(v) for v in values])
    return writer.message()


def marker_array(markers: Sequence, fields: list | None = None) -> bytes:
    """
    Return a visualization_msgs/MarkerArray of plain markers.

    Each marker gives `stamp_ns`, `frame_id`, `ns`, `id`, `type`, `action`, `pose7`,
    `scale` (3), `color` (r, g, b, a), `points` ((x, y, z), ...) and `text`; the rest is
    empty (no lifetime, colors, texture, uv coordinates or mesh; not frame locked).

    :param fields: if given, gets per marker the payload offsets of its stamp, its pose and
        scale (10 doubles) and its points, for MarkerArrayTemplate
    """
    writer = _Writer()
    writer.put(_U32.pack(len(markers)), 4)
    for m in markers:
        sec, nanosec = divmod(int(m.stamp_ns), _NS_PER_S)
        stamp_at = writer.put(_STAMP.pack(sec, nanosec), 4)
        writer.string(m.frame_id)
        writer.string(m.ns)
        writer.put(struct.pack('<3i', m.id, m.type, m.action), 4)
        pose_at = writer.put(struct.pack('<10d', *m.pose7, *m.scale), 8)
        writer.put(struct.pack('<4f', *m.color), 4)
        writer.put(_STAMP.pack(0, 0) + b'\x00', 4)  # lifetime, frame_locked
        writer.put(_U32.pack(len(m.points)), 4)
        points_at = None
        if len(m.points):
            points_at = writer.put(b''.join(struct.pack('<3d', *p) for p in m.points), 8)
        if fields is not None:
            fields.append((stamp_at, pose_at, points_at, len(m.points)))
        writer.put(_U32.pack(0), 4)  # colors
        writer.string('')  # texture_resource
        writer.header(0, '')  # texture: CompressedImage header, format, data
        writer.string('')
        writer.put(_U32.pack(0), 4)
        writer.put(_U32.pack(0), 4)  # uv_coordinates
        writer.string(m.text)
        writer.string('')  # mesh_resource
        writer.string('')  # mesh_file: filename, data
        writer.put(_U32.pack(0), 4)
        writer.put(b'\x00')  # mesh_use_embedded_materials
    return writer.message()


class MarkerArrayTemplate:
    """
    A marker array's bytes with new stamps, poses, scales and points: marker_array's, faster.

    Where only those values change (the tracker's obstacles at every sample, 25 Hz), the
    rest of the message is the same bytes: they are written once, the values packed into a
    copy (8x faster than marker_array for three spheres).
    """

    __slots__ = ('_data', '_fields')

    def __init__(self, markers: Sequence) -> None:
        """Lay out the markers (as marker_array takes them); their values are replaced."""
        self._fields: list = []
        self._data = marker_array(markers, self._fields)

    def fill(self, stamp_ns: int, values: Sequence[tuple]) -> bytes:
        """
        Return the message with every marker stamped `stamp_ns` and the given values.

        :param values: per marker, (pose7 + scale: 10 floats, points ((x, y, z), ...)), the
            points as many as the template's
        """
        data = bytearray(self._data)
        sec, nanosec = divmod(int(stamp_ns), _NS_PER_S)
        for field, (pose10, points) in zip(self._fields, values, strict=True):
            stamp_at, pose_at, points_at, n = field
            _STAMP.pack_into(data, 4 + stamp_at, sec, nanosec)
            _POSE_SCALE.pack_into(data, 4 + pose_at, *pose10)
            if len(points) != n:
                raise ValueError(f'{len(points)} points for a template marker of {n}')
            if n:
                struct.pack_into(f'<{3 * n}d', data, 4 + points_at,
                                 *(v for point in points for v in point))
        return bytes(data)


# --- Reading -----------------------------------------------------------------------------------

class _Reader:
    """Read fields at their CDR alignment from a little- or big-endian message."""

    __slots__ = ('data', 'offset', 'order', 'u32')

    def __init__(self, data: bytes | memoryview) -> None:
        data = bytes(data)
        if len(data) < 4 or data[:2] not in (b'\x00\x00', b'\x00\x01'):
            raise ValueError('not a CDR message (bad encapsulation header)')
        self.data = data
        self.order = '<' if data[1] else '>'
        self.u32 = _COUNTS[self.order]
        self.offset = 0  # from the payload's start (after the 4 header bytes)

    def take(self, fmt: str, alignment: int) -> tuple:
        self.offset += -self.offset % alignment
        key = self.order + fmt
        layout = _LAYOUTS.get(key)
        if layout is None:
            layout = _LAYOUTS[key] = struct.Struct(key)
        values = layout.unpack_from(self.data, 4 + self.offset)
        self.offset += layout.size
        return values

    def count(self) -> int:
        # take('I', 4) without its lookups: a marker array has 40 counts and strings.
        offset = self.offset + (-self.offset % 4)
        self.offset = offset + 4
        return self.u32.unpack_from(self.data, 4 + offset)[0]

    def string(self) -> str:
        length = self.count()
        start = 4 + self.offset
        if length < 1 or start + length > len(self.data):
            raise ValueError('bad CDR string')
        self.offset += length
        return self.data[start:start + length - 1].decode()

    def header(self) -> SimpleNamespace:
        sec, nanosec = self.take('iI', 4)
        return SimpleNamespace(stamp=SimpleNamespace(sec=sec, nanosec=nanosec),
                               frame_id=self.string())

    def doubles(self) -> list[float]:
        n = self.count()
        return list(self.take(f'{n}d', 8)) if n else []


def _pose(values: Sequence[float]) -> SimpleNamespace:
    x, y, z, qx, qy, qz, qw = values
    return SimpleNamespace(position=SimpleNamespace(x=x, y=y, z=z),
                           orientation=SimpleNamespace(x=qx, y=qy, z=qz, w=qw))


def read_pose_stamped(data: bytes | memoryview) -> SimpleNamespace:
    """Return a PoseStamped's fields (header.stamp.sec, pose.position.x, ...)."""
    reader = _Reader(data)
    header = reader.header()
    return SimpleNamespace(header=header, pose=_pose(reader.take('7d', 8)))


class PoseArrayFields:
    """
    A PoseArray's fields (header, poses[i].position.x, ...), and `positions` at once.

    The poses are made when first asked for: a report and the nodes read the positions
    alone, (n, 3) as a list of rows, from the values as read (positions_from_pose_array).
    """

    __slots__ = ('header', 'positions', '_values', '_poses')

    def __init__(self, header: SimpleNamespace, values: tuple) -> None:
        """Keep the header and the 7 n values (x, y, z, qx, qy, qz, qw per pose)."""
        self.header = header
        self._values = values
        self._poses = None
        self.positions = [values[i:i + 3] for i in range(0, len(values), 7)]

    def __eq__(self, other) -> bool:
        """Equal to the fields of the same message (as SimpleNamespaces compare)."""
        if not isinstance(other, PoseArrayFields):
            return NotImplemented
        return (self.header, self._values) == (other.header, other._values)

    __hash__ = None

    def __repr__(self) -> str:
        """Show the header and the poses, as a SimpleNamespace would."""
        return f'PoseArrayFields(header={self.header!r}, poses={self.poses!r})'

    @property
    def poses(self) -> list[SimpleNamespace]:
        """The poses: position.x, ..., orientation.w."""
        if self._poses is None:
            values = self._values
            self._poses = [_pose(values[i:i + 7]) for i in range(0, len(values), 7)]
        return self._poses


def read_pose_array(data: bytes | memoryview) -> PoseArrayFields:
    """Return a PoseArray's fields (header, poses[i].position.x, ..., positions)."""
    reader = _Reader(data)
    header = reader.header()
    n = reader.count()
    return PoseArrayFields(header, reader.take(f'{7 * n}d', 8) if n else ())


def read_time_reference(data: bytes | memoryview) -> SimpleNamespace:
    """Return a TimeReference's fields (header, time_ref.sec, source)."""
    reader = _Reader(data)
    header = reader.header()
    sec, nanosec = reader.take('iI', 4)
    return SimpleNamespace(header=header, time_ref=SimpleNamespace(sec=sec, nanosec=nanosec),
                           source=reader.string())


def read_joint_state(data: bytes | memoryview) -> SimpleNamespace:
    """Return a JointState's fields (header, name, position, velocity, effort)."""
    reader = _Reader(data)
    header = reader.header()
    names = [reader.string() for _ in range(reader.count())]
    return SimpleNamespace(header=header, name=names, position=reader.doubles(),
                           velocity=reader.doubles(), effort=reader.doubles())


def read_diagnostic_array(data: bytes | memoryview) -> SimpleNamespace:
    """Return a DiagnosticArray's fields (header, status[i].level (int), .name, .values)."""
    reader = _Reader(data)
    header = reader.header()
    statuses = []
    for _ in range(reader.count()):
        level = reader.take('B', 1)[0]
        name, message, hardware_id = reader.string(), reader.string(), reader.string()
        values = [SimpleNamespace(key=reader.string(), value=reader.string())
                  for _ in range(reader.count())]
        statuses.append(SimpleNamespace(level=level, name=name, message=message,
                                        hardware_id=hardware_id, values=values))
    return SimpleNamespace(header=header, status=statuses)


def _bytes(reader: _Reader) -> bytes:
    n = reader.count()
    start = 4 + reader.offset
    if start + n > len(reader.data):
        raise ValueError('bad CDR byte sequence')
    reader.offset += n
    return reader.data[start:start + n]


def read_marker_array(data: bytes | memoryview) -> SimpleNamespace:
    """Return a MarkerArray's fields (markers[i].ns, .id, .type, .pose, .points, .text, ...)."""
    reader = _Reader(data)
    markers = []
    for _ in range(reader.count()):
        m = SimpleNamespace(header=reader.header(), ns=reader.string())
        m.id, m.type, m.action = reader.take('3i', 4)
        values = reader.take('10d', 8)  # pose and scale, adjacent
        m.pose = _pose(values[:7])
        m.scale = SimpleNamespace(x=values[7], y=values[8], z=values[9])
        r, g, b, a, sec, nanosec, locked = reader.take('4fiIB', 4)  # color, lifetime, locked
        m.color = SimpleNamespace(r=r, g=g, b=b, a=a)
        m.lifetime, m.frame_locked = SimpleNamespace(sec=sec, nanosec=nanosec), bool(locked)
        n = reader.count()
        flat = reader.take(f'{3 * n}d', 8) if n else ()
        m.points = [SimpleNamespace(x=flat[3 * i], y=flat[3 * i + 1], z=flat[3 * i + 2])
                    for i in range(n)]
        n = reader.count()
        flat = reader.take(f'{4 * n}f', 4) if n else ()
        m.colors = [SimpleNamespace(r=flat[4 * i], g=flat[4 * i + 1], b=flat[4 * i + 2],
                                    a=flat[4 * i + 3]) for i in range(n)]
        m.texture_resource = reader.string()
        m.texture = SimpleNamespace(header=reader.header(), format=reader.string(),
                                    data=_bytes(reader))
        n = reader.count()
        flat = reader.take(f'{2 * n}f', 4) if n else ()
        m.uv_coordinates = [SimpleNamespace(u=flat[2 * i], v=flat[2 * i + 1]) for i in range(n)]
        m.text, m.mesh_resource = reader.string(), reader.string()
        m.mesh_file = SimpleNamespace(filename=reader.string(), data=_bytes(reader))
        m.mesh_use_embedded_materials = bool(reader.take('B', 1)[0])
        markers.append(m)
    return SimpleNamespace(markers=markers)


# Interface type -> reader, for the raw subscriptions of node_main.Endpoints.
READERS = {
    'geometry_msgs/msg/PoseStamped': read_pose_stamped,
    'geometry_msgs/msg/PoseArray': read_pose_array,
    'sensor_msgs/msg/TimeReference': read_time_reference,
    'sensor_msgs/msg/JointState': read_joint_state,
    'visualization_msgs/msg/MarkerArray': read_marker_array,
    'diagnostic_msgs/msg/DiagnosticArray': read_diagnostic_array,
}
