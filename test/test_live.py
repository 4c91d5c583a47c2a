"""
Tests of the live view (live.py): `run --foxglove` over the Foxglove WebSocket protocol.

`needle-steering run --foxglove` serves the run with the subprotocol foxglove.sdk.v1.

The client here is a minimal hand-written WebSocket client over a socket (RFC 6455: the
upgrade, unmasked server frames, masked client frames): no WebSocket package is a dependency
of the project, and this much of the protocol is all a test needs. It reads serverInfo and
advertise, subscribes, and decodes binary MessageData frames (opcode 1, subscription id, log
time, CDR payload).

- LiveView alone: every topic advertised with its ros2msg schema (the bag's definition), a
  forwarded message arrives as sent, and the server listens on 127.0.0.1 only unless a host
  is given;
- a run of the stand-ins with `--foxglove 0`: a client connecting during the run receives
  messages on the advertised channels, and the run's process listens on no address but
  loopback.
"""

import base64
import hashlib
import json
import os
from pathlib import Path
import socket
import struct
import subprocess
import sys
import time

import pytest

pytest.importorskip('foxglove')

from needle_steering.bagio import jazzy_typestore  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
PROTOCOL = 'foxglove.sdk.v1'
_GUID = '258EAFA5-E914-47DA-95CA-C5AB0DC85B11'  # RFC 6455


class WebSocketClient:
    """Just enough of a WebSocket client for the Foxglove protocol."""

    def __init__(self, host: str, port: int, protocol: str = PROTOCOL,
                 timeout_s: float = 20.0) -> None:
        self.sock = socket.create_connection((host, port), timeout=timeout_s)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall((f'GET / HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\n'
                           f'Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n'
                           f'Sec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: {protocol}'
                           '\r\n\r\n').encode())
        head = b''
        while b'\r\n\r\n' not in head:
            chunk = self.sock.recv(1)
            if not chunk:
                raise ConnectionError(f'closed during the handshake: {head!r}')
            head += chunk
        lines = head.decode().split('\r\n')
        self.status = lines[0]
        self.headers = {k.strip().lower(): v.strip() for k, _, v in
                        (line.partition(':') for line in lines[1:] if line)}
        if ' 101 ' not in self.status:
            raise ConnectionError(self.status)
        accept = base64.b64encode(hashlib.sha1((key + _GUID).encode()).digest()).decode()
        assert self.headers['sec-websocket-accept'] == accept
        assert self.headers['sec-websocket-protocol'] == protocol

    def _read(self, n: int) -> bytes:
        data = b''
        while len(data) < n:
            chunk = self.sock.recv(n - len(data))
            if not chunk:
                raise ConnectionError('closed')
            data += chunk
        return data

    def receive(self) -> tuple[int, bytes]:
        """Return the next message (opcode 1 text or 2 binary, payload); answer pings."""
        message, first = b'', None
        while True:
            b0, b1 = self._read(2)
            opcode, length = b0 & 0x0F, b1 & 0x7F
            if length == 126:
                length = struct.unpack('>H', self._read(2))[0]
            elif length == 127:
                length = struct.unpack('>Q', self._read(8))[0]
            mask = self._read(4) if b1 & 0x80 else None
            payload = self._read(length)
            if mask:
                payload = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
            if opcode == 9:  # ping
                self._send(10, payload)
                continue
            if opcode == 8:
                raise ConnectionError('closed by the server')
            if opcode != 0:
                first = opcode
            message += payload
            if b0 & 0x80:
                return first, message

    def _send(self, opcode: int, payload: bytes) -> None:
        mask = os.urandom(4)
        n = len(payload)
        header = bytes([0x80 | opcode])
        if n < 126:
            header += bytes([0x80 | n])
        elif n < 65536:
            header += bytes([0x80 | 126]) + struct.pack('>H', n)
        else:
            header += bytes([0x80 | 127]) + struct.pack('>Q', n)
        self.sock.sendall(header + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload)))

    def send_json(self, obj: dict) -> None:
        self._send(1, json.dumps(obj).encode())

    def close(self) -> None:
        self.sock.close()


def read_until(client: WebSocketClient, predicate, timeout_s: float = 60.0):
    """Receive until predicate(opcode, payload) is true; return every message received."""
    seen = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        seen.append(client.receive())
        if predicate(*seen[-1]):
            return seen
    raise AssertionError(f'not received within {timeout_s} s')


def handshake(client: WebSocketClient) -> dict[str, dict]:
    """Read serverInfo and the advertisements; return topic -> channel."""
    opcode, payload = client.receive()
    assert opcode == 1 and json.loads(payload)['op'] == 'serverInfo'
    channels = {}
    for opcode, payload in read_until(client, lambda op, p: op == 1 and json.loads(p)['op']
                                      == 'advertise', timeout_s=20.0):
        if opcode == 1 and json.loads(payload)['op'] == 'advertise':
            channels.update({c['topic']: c for c in json.loads(payload)['channels']})
    return channels


def message_data(payload: bytes) -> tuple[int, int, bytes]:
    """Decode a MessageData frame: (subscription id, log time [ns], CDR message)."""
    assert payload[0] == 0x01
    subscription, log_time = struct.unpack_from('<IQ', payload, 1)
    return subscription, log_time, payload[13:]


def listening_addresses(pid: int, port: int | None = None) -> set[str]:
    """Return the local addresses of the process's listening TCP sockets (IPv4 and IPv6)."""
    inodes = set()
    for fd in Path(f'/proc/{pid}/fd').iterdir():
        try:
            target = os.readlink(fd)
        except (FileNotFoundError, OSError):
            continue  # closed since the listing (another thread's file)
        if target.startswith('socket:['):
            inodes.add(target[8:-1])
    addresses = set()
    for table, width in (('tcp', 8), ('tcp6', 32)):
        for line in Path(f'/proc/net/{table}').read_text().splitlines()[1:]:
            fields = line.split()
            local, state, inode = fields[1], fields[3], fields[9]
            if state != '0A' or inode not in inodes:  # 0A: LISTEN
                continue
            address, port_hex = local.split(':')
            if port is not None and int(port_hex, 16) != port:
                continue
            raw = bytes.fromhex(address)
            if width == 8:
                addresses.add(socket.inet_ntop(socket.AF_INET, raw[::-1]))
            else:
                words = b''.join(raw[i:i + 4][::-1] for i in range(0, 16, 4))
                addresses.add(socket.inet_ntop(socket.AF_INET6, words))
    return addresses


LOOPBACK = {'127.0.0.1', '::1'}


# --- LiveView alone ---------------------------------------------------------------------------

def test_live_view_advertises_the_bag_schemas_and_forwards_messages():
    from needle_steering.live import LiveView

    topics = {'/needle/events': 'std_msgs/msg/String',
              '/needle/tip_pose': 'geometry_msgs/msg/PoseStamped'}
    view = LiveView(topics, port=0)
    try:
        assert listening_addresses(os.getpid(), view.port) == {'127.0.0.1'}
        assert view.url == f'ws://127.0.0.1:{view.port}'
        with pytest.raises(ConnectionError, match='400'):  # the old subprotocol is refused
            WebSocketClient('127.0.0.1', view.port, protocol='foxglove.websocket.v1')
        client = WebSocketClient('127.0.0.1', view.port)
        channels = handshake(client)
        store = jazzy_typestore()
        for topic, msgtype in topics.items():
            channel = channels[topic]
            assert (channel['encoding'], channel['schemaName'], channel['schemaEncoding']) == (
                'cdr', msgtype, 'ros2msg')
            assert channel['schema'] == store.generate_msgdef(msgtype, ros_version=2)[0]
        client.send_json({'op': 'subscribe', 'subscriptions': [
            {'id': 7, 'channelId': channels['/needle/events']['id']}]})
        # The subscription takes effect a little later: send until one arrives.
        data = b'\x00\x01\x00\x00\x03\x00\x00\x00hi\x00'
        deadline = time.monotonic() + 20.0
        client.sock.settimeout(0.2)
        got = None
        while got is None and time.monotonic() < deadline:
            view.forward('/needle/events', 123_000_000, data)
            try:
                opcode, payload = client.receive()
            except socket.timeout:
                continue
            if opcode == 2:
                got = message_data(payload)
        assert got == (7, 123_000_000, data)
        client.close()
    finally:
        view.stop()


def test_live_view_listens_beyond_loopback_only_when_asked():
    from needle_steering.live import LiveView

    view = LiveView({'/a': 'std_msgs/msg/String'}, host='0.0.0.0', port=0)
    try:
        assert listening_addresses(os.getpid(), view.port) == {'0.0.0.0'}
    finally:
        view.stop()


# --- A run ------------------------------------------------------------------------------------

@pytest.mark.ros
@pytest.mark.timeout(300)
def test_a_client_receives_a_run_live(tmp_path):
    from test_orchestrator import SCENE, standin_args

    argv = [sys.executable, '-m', 'needle_steering.cli', 'run', str(SCENE), '--record',
            str(tmp_path / 'bag'), '--foxglove', '0', '--speed', '1']
    argv += standin_args(None, tmp_path)
    err_path = tmp_path / 'stderr.txt'
    with err_path.open('w') as err:
        proc = subprocess.Popen(argv, cwd=ROOT, stdin=subprocess.DEVNULL,
                                stdout=subprocess.DEVNULL, stderr=err)
    client = None
    try:
        deadline = time.monotonic() + 120.0
        port = None
        while port is None and time.monotonic() < deadline and proc.poll() is None:
            for line in err_path.read_text().splitlines():
                if line.startswith('Foxglove live view: ws://127.0.0.1:'):
                    port = int(line.split('ws://127.0.0.1:')[1].split()[0])
            time.sleep(0.05)
        assert port is not None, err_path.read_text()
        # Nothing of the run listens beyond loopback: not the live view, not anything else.
        assert listening_addresses(proc.pid) <= LOOPBACK
        assert port and listening_addresses(proc.pid, port) == {'127.0.0.1'}
        client = WebSocketClient('127.0.0.1', port)
        channels = handshake(client)
        wanted = ('/clock', '/needle/tip_pose', '/sim/tip_pose', '/needle/events')
        assert set(wanted) <= set(channels)
        by_id = {k: channels[topic] for k, topic in enumerate(wanted)}
        client.send_json({'op': 'subscribe', 'subscriptions': [
            {'id': k, 'channelId': c['id']} for k, c in by_id.items()]})
        received: dict[str, list] = {topic: [] for topic in wanted}

        def enough(opcode, payload) -> bool:
            if opcode == 2 and payload[0] == 0x01:
                sub, log_time, data = message_data(payload)
                received[by_id[sub]['topic']].append((log_time, data))
            return all(len(received[t]) >= 3 for t in ('/clock', '/needle/tip_pose',
                                                       '/sim/tip_pose'))

        read_until(client, enough, timeout_s=120.0)
        # The messages are the bag's: CDR of the advertised type, in simulated log time.
        from rclpy.serialization import deserialize_message
        from geometry_msgs.msg import PoseStamped
        log_time, data = received['/needle/tip_pose'][-1]
        pose = deserialize_message(data, PoseStamped)
        assert pose.header.frame_id == 'world'
        assert abs(pose.header.stamp.sec * 10**9 + pose.header.stamp.nanosec - log_time) < 10**9
    finally:
        if client is not None:
            client.close()
        code = proc.wait(timeout=240)
    assert code == 0, err_path.read_text()
