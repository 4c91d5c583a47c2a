"""
Live view of a run in the Foxglove app: `needle-steering run --foxglove [PORT]`.

ROS 2 users watch a run live with foxglove_bridge or RViz; neither comes with the PyPI wheels.
Here the orchestrator's node, which already receives every recorded message serialized
(ros/clock_driver.py), hands each one to a Foxglove WebSocket server (foxglove-sdk, the `live`
extra): one channel per recorded topic, the same topic names and types as the bag, CDR
messages with the `ros2msg` schemas the recorder writes into the bag (bagio's Jazzy type
store), log times in simulated time, and the server's time broadcast from /clock. Nothing is
decoded on the way.

The server listens on 127.0.0.1 unless `--foxglove-host` says otherwise (0.0.0.0 for every
interface). In the Foxglove app: Open connection, Foxglove WebSocket, ws://127.0.0.1:PORT;
config/foxglove/needle_steering.json is a layout for it (and for a recorded bag).
"""

from __future__ import annotations

from collections.abc import Mapping

from .cmdline import BadInput
from .rosenv import qualify

DEFAULT_PORT = 8765
DEFAULT_HOST = '127.0.0.1'
SERVER_NAME = 'needle_steering'
TIME_PERIOD_NS = 40_000_000  # simulated [ns] between time broadcasts (one tracker period)


def _foxglove():
    try:
        import foxglove
    except ImportError:
        raise BadInput('--foxglove needs the foxglove-sdk package (pip install '
                       '"needle_steering[live]", or make venv)') from None
    return foxglove


def check_available() -> None:
    """Raise BadInput before a run starts if foxglove-sdk is not installed."""
    _foxglove()


class LiveView:
    """
    A Foxglove WebSocket server with one channel per recorded topic.

    :param topics: topic -> interface type ('geometry_msgs/msg/PoseStamped')
    :param host: address to listen on
    :param port: TCP port (0: any free one; see `port`)
    :param namespace: the run's; each channel is named as the bag names its topic (/NS/...),
        while `forward` takes the names under the root (ClockDriverNode's listeners)
    """

    def __init__(self, topics: Mapping[str, str], host: str = DEFAULT_HOST,
                 port: int = DEFAULT_PORT, namespace: str = '/') -> None:
        """Start the server and advertise every topic."""
        foxglove = _foxglove()
        from .bagio import jazzy_typestore
        store = jazzy_typestore()
        self._context = foxglove.Context()  # channels of this run only, this server only
        try:
            self._server = foxglove.start_server(
                name=SERVER_NAME, host=host, port=port, context=self._context,
                capabilities=[foxglove.Capability.Time])
        except Exception as exc:  # noqa: BLE001 - the SDK raises its own error types
            raise BadInput(f'--foxglove {port}: cannot listen on {host}:{port} ({exc})') from None
        self.host = host
        self._channels = {}
        for topic, msgtype in topics.items():
            definition = store.generate_msgdef(msgtype, ros_version=2)[0]  # as the bag's
            schema = foxglove.Schema(name=msgtype, encoding='ros2msg',
                                     data=definition.encode())
            self._channels[topic] = foxglove.Channel(qualify(topic, namespace), schema=schema,
                                                     message_encoding='cdr',
                                                     context=self._context)
        self._last_time_ns = None

    @property
    def port(self) -> int:
        """The TCP port the server listens on."""
        return int(self._server.port)

    @property
    def url(self) -> str:
        """The address to open in the Foxglove app."""
        return f'ws://{self.host}:{self.port}'

    def forward(self, topic: str, log_ns: int, data: bytes) -> None:
        """Send one recorded message (CDR) to the clients subscribed to its channel."""
        channel = self._channels.get(topic)
        if channel is None:
            return
        channel.log(bytes(data), log_time=int(log_ns))
        if topic == '/clock' and (self._last_time_ns is None
                                  or log_ns - self._last_time_ns >= TIME_PERIOD_NS
                                  or log_ns < self._last_time_ns):
            self._last_time_ns = log_ns
            self._server.broadcast_time(int(log_ns))

    def stop(self) -> None:
        """Close the channels and stop the server."""
        for channel in self._channels.values():
            channel.close()
        self._server.stop()
