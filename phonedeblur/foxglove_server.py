"""Serve a live (or replayed) session to Foxglove Studio as it happens.

The foxglove SDK's WebSocket server (pip package ``foxglove-sdk``, protocol
``foxglove.sdk.v1``) advertises one channel per recording topic
(:data:`phonedeblur.recording.TOPICS` and ``VIEW_TOPICS``, protobuf with self-describing schemas, the same
bytes as in a recording) and forwards each message as the source delivers it, with its
log time. Two views are derived on the fly, as the recording writer does:
``/imu/gyro_sample`` (one ``foxglove.Vector3`` per gyro sample, rad/s, IMU frame: plot
``/imu/gyro_sample.x`` in the Plot panel) and ``/tf`` (the hello's ``R_cam_imu`` as a
``foxglove.FrameTransform``, parent ``imu``, sent after the first camera calibration).

In Foxglove Studio: *Open connection* → *Foxglove WebSocket* → ``ws://127.0.0.1:8765``.
The server binds to the loopback interface unless a host is given; anyone who can reach
the port sees the camera images, so bind to another interface only on a trusted network.

Use it as a source tap: ``source.subscribe(FoxgloveServer(...))`` (``phonedeblur live
--foxglove HOST:PORT``). A tap never raises into the source's thread: a message that
cannot be forwarded is counted in :attr:`FoxgloveServer.errors`.
"""

from __future__ import annotations

import logging
import threading

from .errors import PhonedeblurError
from .recording import (
    TOPIC_CAMERA_CALIBRATION,
    TOPIC_GYRO,
    TOPIC_GYRO_SAMPLE,
    TOPIC_TF,
    TOPICS,
    VIEW_TOPICS,
    batch_to_arrays,
    frame_transform,
)

log = logging.getLogger(__name__)

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765

__all__ = ["DEFAULT_HOST", "DEFAULT_PORT", "FoxgloveServer", "FoxgloveServerError", "parse_address"]


class FoxgloveServerError(PhonedeblurError):
    """The Foxglove server cannot start (SDK missing, address in use or not bindable)."""


def parse_address(text: str) -> tuple[str, int]:
    """``HOST:PORT``, ``:PORT``, ``PORT`` or ``HOST`` (IPv6 as ``[::1]:PORT``) → (host, port).

    A missing host is the loopback :data:`DEFAULT_HOST`, a missing port :data:`DEFAULT_PORT`;
    port 0 lets the OS choose. Raises ``ValueError`` (an argparse type) for anything else.
    """
    s = str(text).strip()
    if not s:
        raise ValueError("empty address")
    if s.startswith("["):
        host, _, rest = s[1:].partition("]")
        port_s = rest[1:] if rest.startswith(":") else ("" if not rest else None)
        if port_s is None:
            raise ValueError(f"{text!r}: expected [IPv6]:PORT")
    elif s.count(":") == 1:
        host, port_s = s.split(":")
    elif s.isdigit():
        host, port_s = "", s
    elif ":" in s:
        raise ValueError(f"{text!r}: write an IPv6 host as [HOST]:PORT")
    else:
        host, port_s = s, ""
    try:
        port = int(port_s) if port_s else DEFAULT_PORT
    except ValueError:
        raise ValueError(f"{text!r}: port {port_s!r} is not a number") from None
    if not 0 <= port <= 65535:
        raise ValueError(f"{text!r}: port {port} is not in 0..65535")
    return host or DEFAULT_HOST, port


class FoxgloveServer:
    """A Foxglove WebSocket server fed with a session's messages.

    Parameters
    ----------
    host, port : str, int
        Where to listen (port 0: any free port; :attr:`port` says which).
    name : str
        The server name Foxglove shows.

    Call it with :class:`~phonedeblur.source.SourceEvent` objects (a source tap), or
    :meth:`publish` serialized messages directly. Thread-safe; :meth:`close` stops it.
    """

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, *, name: str = "phonedeblur"):
        try:
            import foxglove
        except ImportError as e:  # pragma: no cover - foxglove-sdk is a dependency
            raise FoxgloveServerError(f"the foxglove SDK is not installed (pip install foxglove-sdk): {e}") from None
        from recorder_protocol import file_descriptor_set

        self._ctx = foxglove.Context()
        try:
            self._server = foxglove.start_server(name=name, host=host, port=int(port), context=self._ctx)
        except Exception as e:  # the SDK raises RuntimeError for bind failures
            raise FoxgloveServerError(f"cannot serve Foxglove on {host}:{port}: {e}") from None
        self.host = host
        self._lock = threading.Lock()
        self._channels = {
            topic: foxglove.Channel(topic, schema=foxglove.Schema(name=cls.DESCRIPTOR.full_name, encoding="protobuf",
                                                                 data=file_descriptor_set(cls.DESCRIPTOR)),
                                    message_encoding="protobuf", context=self._ctx)
            for topic, cls in {**TOPICS, **VIEW_TOPICS}.items()}
        self._R_cam_imu = None
        self._tf_sent = False
        self.frame_id = "camera"
        self.messages = 0
        self.errors = 0
        self._closed = False
        if host not in ("127.0.0.1", "localhost", "::1"):
            log.warning("Foxglove server on %s:%d is reachable from other machines; it shows the camera images",
                        host, self.port)

    @property
    def port(self) -> int:
        return int(self._server.port)

    @property
    def url(self) -> str:
        h = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{h}:{self.port}"

    def __call__(self, event) -> None:
        """Source tap: remember the hello's ``R_cam_imu``; forward every message."""
        try:
            if event.kind == "hello":
                from .source import hello_device

                self._R_cam_imu = hello_device(event.decode()).R_cam_imu
            elif event.kind == "message" and event.topic in self._channels:
                self.publish(event.topic, event.data, event.log_time_ns)
        except Exception as e:  # noqa: BLE001 - never into the source's thread
            self.errors += 1
            log.debug("foxglove: %s event not forwarded: %s", event.kind, e)

    def publish(self, topic: str, data: bytes, log_time_ns: int) -> None:
        """Send one serialized message of a recording topic (and its derived views)."""
        if self._closed or int(log_time_ns) < 0:  # WebSocket log times are unsigned
            return
        with self._lock:
            self._channels[topic].log(bytes(data), log_time=int(log_time_ns))
            self.messages += 1
            if topic == TOPIC_GYRO:
                from foxglove_schemas_protobuf.Vector3_pb2 import Vector3

                t, w = batch_to_arrays(TOPICS[TOPIC_GYRO].FromString(data), topic)
                ch = self._channels[TOPIC_GYRO_SAMPLE]
                for ti, (x, y, z) in zip(t.tolist(), w.tolist()):
                    if ti >= 0:
                        ch.log(Vector3(x=x, y=y, z=z).SerializeToString(), log_time=ti)
            elif topic == TOPIC_CAMERA_CALIBRATION and not self._tf_sent and self._R_cam_imu is not None:
                frame = TOPICS[topic].FromString(data).frame_id or self.frame_id
                self._channels[TOPIC_TF].log(frame_transform(self._R_cam_imu, log_time_ns, frame).SerializeToString(),
                                             log_time=int(log_time_ns))
                self._tf_sent = True

    def close(self) -> None:
        """Stop the server (clients are disconnected)."""
        if not self._closed:
            self._closed = True
            self._server.stop()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
