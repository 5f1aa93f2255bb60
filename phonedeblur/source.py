"""Message sources: the same time-ordered events from an MCAP file and from the live link.

A source yields :class:`SourceEvent` s in the order they were recorded or sent: first a
``"hello"`` (what the device says about itself: model, ``R_cam_imu``, metadata), then
``"message"`` events, each a recording topic, a log time in ns and the serialized
protobuf bytes exactly as a recording stores them, mixed with the link's control events
(``"shutter"``, ``"heartbeat"``, ``"goodbye"``). Replay (:class:`McapSource`) and live
ingest (:class:`LinkSource`) therefore drive the identical pipeline
(:mod:`phonedeblur.live`).

Taps (:meth:`MessageSource.subscribe`) see every event, in order, in the thread that
produces it (the link's reader thread for a link), before anything may be dropped for a
slow consumer: a recorder attached as a tap records everything that arrived.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

from recorder_protocol import CameraCalibration
from recorder_protocol.framing import MsgType
from recorder_protocol.link import Link, LinkClosed, LinkConfig
from recorder_protocol.phonedeblur_pb2 import DeviceInfo as DeviceInfoMsg
from recorder_protocol.phonedeblur_pb2 import Goodbye, Heartbeat, Hello, Shutter
from recorder_protocol.protocol import TOPIC_FOR_TYPE, TYPE_FOR_TOPIC, WireMessage

from .errors import LinkError
from .model import DeviceInfo
from .recording import META_DEVICE, META_RECORDING, TOPIC_CAMERA_CALIBRATION, TOPICS, ReadReport, iter_raw_messages

log = logging.getLogger(__name__)

#: Metadata keys the recording writer sets itself (not forwarded from a hello).
RESERVED_METADATA = ("format", "format_version", "writer")

_CONTROL = {MsgType.HELLO: ("hello", Hello), MsgType.SHUTTER: ("shutter", Shutter),
            MsgType.HEARTBEAT: ("heartbeat", Heartbeat), MsgType.GOODBYE: ("goodbye", Goodbye)}
_KIND_TYPE = {kind: t for t, (kind, _) in _CONTROL.items()}


@dataclass(frozen=True)
class SourceEvent:
    """One event of a source.

    Attributes
    ----------
    kind : str
        ``"hello"``, ``"message"``, ``"shutter"``, ``"heartbeat"`` or ``"goodbye"``.
    topic : str or None
        Recording topic (``/imu/gyro``...) for ``"message"`` events, else ``None``.
    log_time_ns : int
        The message's time: its MCAP log time (file) or frame header time (link).
    data : bytes
        The serialized protobuf message (``Hello``, ``Shutter``... for control events).
    """

    kind: str
    topic: str | None
    log_time_ns: int
    data: bytes

    def decode(self):
        """The protobuf message (class from the topic or the control kind)."""
        if self.kind == "message":
            return TOPICS[self.topic].FromString(self.data)
        return _CONTROL[_KIND_TYPE[self.kind]][1].FromString(self.data)

    @property
    def msg_type(self) -> int:
        """The link message type of this event."""
        return TYPE_FOR_TOPIC[self.topic] if self.kind == "message" else _KIND_TYPE[self.kind]


def hello_device_metadata(hello: Hello) -> dict[str, str]:
    """A hello's device fields as recording device metadata (``model``, ``clock_source``,
    ``r_cam_imu`` when it has 9 values)."""
    d = hello.device
    meta = {"model": d.model or "unknown", "clock_source": d.clock_source or "unknown"}
    if len(d.r_cam_imu) == 9:
        meta["r_cam_imu"] = json.dumps(list(d.r_cam_imu))
    return meta


def hello_device(hello: Hello, problems: list | None = None) -> DeviceInfo:
    """The model's :class:`DeviceInfo` from a hello (identity ``R_cam_imu`` if absent).

    A rotation off by rounding (``0.7071``) is re-orthonormalised; one that is no
    rotation at all is replaced by the identity. Either is described in ``problems``."""
    from .ingest import SessionAssembler

    asm = SessionAssembler("hello")
    asm.set_device(hello_device_metadata(hello), "hello")
    if problems is not None:
        problems.extend(asm.report.problems)
    return asm.device


def hello_metadata(hello: Hello) -> dict[str, str]:
    """Hello metadata to copy into a recording (the writer's own keys removed).

    The device's nominal intrinsics (``DeviceInfo.k``, ``width``, ``height``), when the
    hello has them, are kept as ``nominal_k`` (JSON, 9 values), ``nominal_width`` and
    ``nominal_height``, so that a recording whose camera calibration message was lost on
    the link stays readable.
    """
    meta = {k: v for k, v in hello.metadata.items() if k not in RESERVED_METADATA}
    d = hello.device
    if len(d.k) == 9 and d.width and d.height:
        meta.update(nominal_k=json.dumps(list(d.k)), nominal_width=str(d.width), nominal_height=str(d.height))
    return meta


def event_from_wire(msg: WireMessage) -> SourceEvent | None:
    """The event of a link message (``None`` for types a recording does not hold)."""
    topic = TOPIC_FOR_TYPE.get(msg.type)
    if topic is not None:
        return SourceEvent("message", topic, msg.time_ns, msg.payload)
    ctl = _CONTROL.get(msg.type)
    if ctl is not None:
        return SourceEvent(ctl[0], None, msg.time_ns, msg.payload)
    return None


class MessageSource:
    """Base class: an iterable of :class:`SourceEvent` with taps and statistics."""

    name = "source"

    def __init__(self):
        self._taps: list[Callable[[SourceEvent], None]] = []
        self.hello: Hello | None = None

    def subscribe(self, tap: Callable[[SourceEvent], None]) -> None:
        """Call ``tap(event)`` for every event, in order, before it is yielded or dropped."""
        self._taps.append(tap)

    def _publish(self, event: SourceEvent) -> None:
        if event.kind == "hello":
            self.hello = Hello.FromString(event.data)
        for tap in self._taps:
            tap(event)

    def __iter__(self) -> Iterator[SourceEvent]:
        raise NotImplementedError

    def stats(self) -> dict:
        return {}

    def close(self) -> None:
        pass


class McapSource(MessageSource):
    """Events of a recording, in file order (which is log-time order for our writer).

    Parameters
    ----------
    path : str or Path
    speed : float or None
        Replay speed: 1.0 paces events by their log times in real time; ``None`` replays
        as fast as the consumer takes them.
    stop : threading.Event, optional
        Ends the replay early when set.

    The first event is a ``"hello"`` made from the file's device and recording metadata.
    Only format topics are yielded; :attr:`report` (a ``ReadReport``) says what the
    reader found (truncation, damage) once iteration is over.
    """

    def __init__(self, path: str | Path, *, speed: float | None = None, stop: threading.Event | None = None):
        super().__init__()
        if speed is not None and not speed > 0:
            raise ValueError(f"speed must be > 0 or None (as fast as possible), got {speed}")
        self.path = str(path)
        self.name = self.path
        self.speed = speed
        self.stop = stop
        self.report = ReadReport(self.path)
        self.events = 0

    def _make_hello(self, first_message=None) -> Hello:
        """The hello: device metadata, and the nominal intrinsics when the file's first
        message is its camera calibration (as in files we write)."""
        dev = self.report.metadata.get(META_DEVICE, {})
        meta = {k: v for k, v in self.report.metadata.get(META_RECORDING, {}).items()
                if k not in RESERVED_METADATA}
        try:  # passed on as the file has it: the consumer's ingest checks it
            r = [float(x) for x in json.loads(dev.get("r_cam_imu", "[]"))]
        except (ValueError, TypeError):
            r = []
        msg = DeviceInfoMsg(model=dev.get("model", "unknown"), clock_source=dev.get("clock_source", "unknown"),
                            r_cam_imu=r if len(r) == 9 else [], software=self.report.library)
        if first_message is not None and first_message.topic == TOPIC_CAMERA_CALIBRATION:
            try:
                cam = CameraCalibration.FromString(first_message.data)
                if len(cam.K) == 9:
                    msg.k.extend(cam.K)
                    msg.width, msg.height = cam.width, cam.height
            except Exception:  # a damaged calibration: the hello goes without intrinsics
                pass
        return Hello(device=msg, metadata=meta)

    def __iter__(self) -> Iterator[SourceEvent]:
        wall0 = time.monotonic()
        t0 = None
        first = True
        for m in iter_raw_messages(self.path, self.report):
            if first:
                # metadata records precede the first message in our files
                first = False
                ev = SourceEvent("hello", None, m.log_time_ns, self._make_hello(m).SerializeToString())
                self._publish(ev)
                yield ev
            if m.topic not in TYPE_FOR_TOPIC:
                continue
            if self.stop is not None and self.stop.is_set():
                return
            if self.speed is not None:
                t0 = m.log_time_ns if t0 is None else t0
                delay = wall0 + (m.log_time_ns - t0) * 1e-9 / self.speed - time.monotonic()
                if delay > 0:
                    (self.stop.wait if self.stop is not None else time.sleep)(delay)
            ev = SourceEvent("message", m.topic, m.log_time_ns, m.data)
            self.events += 1
            self._publish(ev)
            yield ev

    def stats(self) -> dict:
        return {"events": self.events, "truncated": self.report.truncated, "problems": len(self.report.problems)}


class LinkSource(MessageSource):
    """Events from a live link (see :class:`recorder_protocol.link.Link`).

    Parameters
    ----------
    url : str
        pyserial URL or device path (``/dev/ttyACM0``, ``/dev/pts/7``,
        ``socket://127.0.0.1:5555``, ``loop://``).
    config : LinkConfig
    stop : threading.Event, optional
        Ends the iteration when set.
    max_duration_s : float, optional
        Ends the iteration after this much wall time.
    connect_timeout_s : float
        Raise :class:`LinkError` if the port does not open within this time.

    Iteration ends after a ``"goodbye"``, when ``stop`` is set, after
    ``max_duration_s``, or when the link gives up reconnecting.
    """

    def __init__(self, url: str, config: LinkConfig = LinkConfig(), *, stop: threading.Event | None = None,
                 max_duration_s: float | None = None, connect_timeout_s: float = 10.0, opener=None):
        super().__init__()
        self.url = url
        self.name = url
        self.stop = stop or threading.Event()
        self.max_duration_s = max_duration_s
        self.connect_timeout_s = connect_timeout_s
        kw = {} if opener is None else {"opener": opener}
        self.link = Link(url, config, on_message=self._on_wire, **kw)
        self.ended_by = ""

    def _on_wire(self, msg: WireMessage) -> None:
        ev = event_from_wire(msg)
        if ev is not None:
            self._publish(ev)

    def __iter__(self) -> Iterator[SourceEvent]:
        link = self.link.start()
        if not link.wait_connected(self.connect_timeout_s):
            link.stop()
            raise LinkError(f"{self.url}: could not open the port within {self.connect_timeout_s} s"
                            f"{': ' + str(link.error or link.stats().last_error) if (link.error or link.stats().last_error) else ''}")
        t_end = None if self.max_duration_s is None else time.monotonic() + self.max_duration_s
        try:
            while True:
                if self.stop.is_set():
                    self.ended_by = "stopped"
                    return
                if t_end is not None and time.monotonic() > t_end:
                    self.ended_by = "duration"
                    return
                try:
                    msg = link.get(timeout_s=0.1)
                except LinkClosed:
                    err = link.error
                    self.ended_by = f"link closed: {err}" if err else "link closed"
                    if err is not None and not isinstance(err, ConnectionError):
                        raise LinkError(f"{self.url}: {err}") from err
                    return
                if msg is None:
                    continue
                ev = event_from_wire(msg)
                if ev is None:
                    continue
                yield ev
                if ev.kind == "goodbye":
                    self.ended_by = "goodbye"
                    return
        finally:
            link.stop()

    def stats(self) -> dict:
        return self.link.stats().as_dict()

    def close(self) -> None:
        self.stop.set()
        self.link.stop()


__all__ = [
    "LinkSource", "McapSource", "MessageSource", "RESERVED_METADATA", "SourceEvent", "event_from_wire",
    "hello_device", "hello_metadata"
]
