"""The live link on the host: a port, a reader thread, a bounded queue, statistics.

A :class:`Link` opens a port with pyserial's ``serial_for_url`` — a real port
(``/dev/ttyACM0``), a pty (``/dev/pts/7``), ``loop://``, or ``socket://host:port`` (how a
phone reaches a PC through ``adb forward``) — and runs a reader thread that decodes
frames (:class:`~recorder_protocol.protocol.MessageDecoder`) and queues whole messages.
The consumer calls :meth:`Link.get`; the reader never waits for it, except as below.

Queue policy
    Frames (``IMAGE``/``FRAME_INFO``/``TRUTH_LATENT``) are bounded by
    ``LinkConfig.max_queued_frames`` images: when full, the oldest frame (its image and
    the metadata with the same time) is dropped and counted (``queue_dropped_frames``).
    Gyro and control messages are never dropped; if ``max_queued_messages`` of them
    wait, the reader stops reading until the consumer catches up (back-pressure onto
    the port: the OS buffer, then the device).

A tap (``on_message``) is called in the reader thread for every message before it is
queued, so a recorder attached there sees everything, whatever the consumer's speed.

Reconnect
    When the port goes away (a read error, the peer closing, or no bytes for
    ``idle_timeout_s``) the reader closes it and reopens it every
    ``reconnect_interval_s`` until it comes back, ``reconnect_timeout_s`` passes or the
    link is stopped. Counters and sequence state survive; the frame decoder restarts.
"""

from __future__ import annotations

import fcntl
import logging
import struct
import termios
import threading
import time
from collections import deque
from dataclasses import asdict, dataclass, field
from typing import Callable

import serial

from .framing import MsgType, encode_frame
from .protocol import FRAME_TYPES, MessageDecoder, ProtocolVersionError, WireMessage

log = logging.getLogger(__name__)


class LinkClosed(Exception):
    """Raised by :meth:`Link.get` once the link has stopped and its queue is empty."""


@dataclass(frozen=True)
class LinkConfig:
    """Link settings (times in seconds).

    Attributes
    ----------
    baudrate : int
        For real serial ports (USB CDC ignores it).
    read_size : int
        Most bytes read from the port at once.
    read_timeout_s : float
        Port read timeout: how often the reader checks for stop and idleness.
    max_queued_frames : int
        Images waiting for the consumer before the oldest is dropped.
    max_queued_messages : int
        Other messages waiting before the reader applies back-pressure.
    reconnect : bool
        Reopen the port after it goes away (else the link stops).
    reconnect_interval_s, reconnect_timeout_s : float
        Retry period and how long to keep trying (``None``: until stopped).
    idle_timeout_s : float or None
        Treat a port that delivered no byte for this long as gone (devices send a
        heartbeat every second). ``None`` disables it.
    """

    baudrate: int = 921600
    read_size: int = 65536
    read_timeout_s: float = 0.02
    max_queued_frames: int = 30
    max_queued_messages: int = 100_000
    reconnect: bool = True
    reconnect_interval_s: float = 0.25
    reconnect_timeout_s: float | None = 30.0
    idle_timeout_s: float | None = 5.0


@dataclass
class LinkStats:
    """A snapshot of a link's counters (see :meth:`Link.stats`).

    Bytes and frames: ``bytes``, ``frames``, ``header_crc_errors``,
    ``payload_crc_errors``, ``bad_length``, ``bad_version``, ``resyncs``,
    ``skipped_bytes``. Messages: ``messages`` (by type name), ``lost_frames`` (sequence
    gaps, by type name), ``gap_events``, ``incomplete_messages`` (chunked messages with a
    missing piece), ``malformed``, ``unknown_types`` (frames of a reserved type, skipped),
    ``hellos``, ``sequence_restarts``. Link: ``queue_dropped_frames``, ``connects``,
    ``disconnects``, ``queued``, ``connected``, ``last_error``.
    """

    bytes: int = 0
    frames: int = 0
    header_crc_errors: int = 0
    payload_crc_errors: int = 0
    bad_length: int = 0
    bad_version: int = 0
    resyncs: int = 0
    skipped_bytes: int = 0
    messages: dict = field(default_factory=dict)
    lost_frames: dict = field(default_factory=dict)
    gap_events: int = 0
    incomplete_messages: int = 0
    malformed: int = 0
    unknown_types: int = 0
    hellos: int = 0
    sequence_restarts: int = 0
    queue_dropped_frames: int = 0
    connects: int = 0
    disconnects: int = 0
    queued: int = 0
    connected: bool = False
    last_error: str = ""

    @property
    def crc_errors(self) -> int:
        return self.header_crc_errors + self.payload_crc_errors

    def as_dict(self) -> dict:
        d = asdict(self)
        d["crc_errors"] = self.crc_errors
        return d


def _type_name(t: int) -> str:
    try:
        return MsgType(t).name.lower()
    except ValueError:
        return str(t)


def open_port(url: str, config: LinkConfig = LinkConfig()):
    """Open ``url`` with pyserial's ``serial_for_url`` (raises ``serial.SerialException``)."""
    return serial.serial_for_url(url, baudrate=config.baudrate, timeout=config.read_timeout_s,
                                 write_timeout=5.0)


def _available(port) -> int:
    """Bytes waiting in the kernel for ``port`` (``FIONREAD`` on its descriptor; pyserial's
    ``in_waiting`` for ports without one; 0 if neither answers)."""
    try:
        buf = fcntl.ioctl(port.fileno(), termios.FIONREAD, b"\0\0\0\0")
        return struct.unpack("i", buf)[0]
    except (AttributeError, OSError, ValueError, TypeError, serial.SerialException):
        pass
    try:
        return int(port.in_waiting)
    except (AttributeError, OSError, ValueError, TypeError, serial.SerialException):
        return 0


def read_some(port, size: int) -> bytes:
    """Up to ``size`` bytes from ``port`` without losing any at the end of a connection.

    pyserial's ``read(size)`` gathers bytes over several system reads until ``size`` or
    its timeout, and when one of those reads sees the end of the connection it raises and
    drops what it gathered in that call: a device that sends its last messages and
    closes lost up to ``size`` bytes that had arrived. Here a read of one byte waits (an
    end of connection then raises with nothing gathered), and what is already waiting
    in the kernel follows; the end is seen by the next call."""
    first = port.read(1)
    if not first:
        return b""
    n = min(_available(port), size - len(first))
    return first + port.read(n) if n > 0 else first


class Link:
    """Reads framed messages from a port in a thread (see the module docstring).

    Parameters
    ----------
    url : str
        A pyserial URL or device path.
    config : LinkConfig
    on_message : callable, optional
        ``on_message(WireMessage)``, called in the reader thread for every message.
    opener : callable, optional
        ``opener(url, config)`` returning a pyserial-like port (for tests).

    Examples
    --------
    >>> link = Link("loop://").start()
    >>> link.stop()
    """

    def __init__(self, url: str, config: LinkConfig = LinkConfig(), *,
                 on_message: Callable[[WireMessage], None] | None = None, opener=open_port):
        self.url = url
        self.config = config
        self.decoder = MessageDecoder()
        self._on_message = on_message
        self._opener = opener
        self._port = None
        self._queue: deque[WireMessage] = deque()
        self._queued_images = 0
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._counters = LinkStats()
        self.error: BaseException | None = None
        self._done = False

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "Link":
        """Start the reader thread (the port is opened there; see :meth:`wait_connected`)."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name=f"link-reader {self.url}", daemon=True)
            self._thread.start()
        return self

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop reading and close the port; queued messages can still be taken."""
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout_s)

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def wait_connected(self, timeout_s: float) -> bool:
        """Wait until the port is open (bounded by ``timeout_s``)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self._counters.connected:
                return True
            if self._done:
                return False
            time.sleep(0.01)
        return self._counters.connected

    def send(self, data: bytes) -> None:
        """Write bytes to the device (the host → device direction is unused by protocol 1.0)."""
        port = self._port
        if port is not None:
            port.write(data)

    # ------------------------------------------------------------------ consumer side
    def get(self, timeout_s: float | None = None) -> WireMessage | None:
        """The next message, waiting up to ``timeout_s`` (``None``: forever).

        Returns ``None`` on timeout. Raises :class:`LinkClosed` once the reader has
        stopped and nothing is queued (``self.error`` says why, if it failed).
        """
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        with self._cond:
            while not self._queue:
                if self._done:
                    raise LinkClosed(self.url)
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    return None
                self._cond.wait(0.1 if remaining is None else min(remaining, 0.1))
            msg = self._queue.popleft()
            if msg.type == MsgType.IMAGE:
                self._queued_images -= 1
            self._cond.notify_all()
            return msg

    def stats(self) -> LinkStats:
        """A consistent copy of the counters."""
        with self._cond:
            m, f = self.decoder.stats, self.decoder.frame_stats
            s = LinkStats(**asdict(self._counters))
            for name, value in asdict(f).items():       # the decoder's counters, bytes_in as bytes
                setattr(s, "bytes" if name == "bytes_in" else name, value)
            s.messages = {_type_name(t): n for t, n in m.messages.items()}
            s.lost_frames = {_type_name(t): n for t, n in m.lost_frames.items()}
            for name in ("gap_events", "incomplete_messages", "malformed", "unknown_types", "hellos",
                         "sequence_restarts"):
                setattr(s, name, getattr(m, name))
            s.queued = len(self._queue)
            return s

    # ------------------------------------------------------------------ reader thread
    def _enqueue(self, msg: WireMessage) -> None:
        with self._cond:
            if msg.type in FRAME_TYPES:
                if msg.type == MsgType.IMAGE:
                    self._queued_images += 1
                    if self._queued_images > self.config.max_queued_frames:
                        self._drop_oldest_frame()
            else:
                while (len(self._queue) >= self.config.max_queued_messages and not self._stop.is_set()):
                    self._cond.wait(0.1)  # back-pressure: never drop gyro or control messages
            self._queue.append(msg)
            self._cond.notify_all()

    def _drop_oldest_frame(self) -> None:
        """Remove the oldest queued image and every frame message with its time."""
        t = next(m.time_ns for m in self._queue if m.type == MsgType.IMAGE)
        kept = deque(m for m in self._queue if not (m.type in FRAME_TYPES and m.time_ns == t))
        self._queue = kept
        self._queued_images -= 1
        self._counters.queue_dropped_frames += 1

    def _open(self) -> bool:
        try:
            self._port = self._opener(self.url, self.config)
        except (serial.SerialException, OSError, ValueError) as e:
            self._counters.last_error = f"{self.url}: {e}"
            return False
        with self._cond:
            self._counters.connected = True
            self._counters.connects += 1
        log.info("link: connected to %s", self.url)
        try:  # tell the device we listen (opening a tty discards what it sent before)
            self._port.write(encode_frame(MsgType.HOST_READY, b"", sequence=self._counters.connects - 1))
        except (serial.SerialException, OSError) as e:
            log.debug("link: %s: HOST_READY not sent: %s", self.url, e)
        return True

    def _close(self, why: str, *, final: bool = False) -> None:
        port, self._port = self._port, None
        if port is not None:
            try:
                port.close()
            except Exception:  # closing a port that is already gone
                pass
        with self._cond:
            if self._counters.connected and not final:
                self._counters.disconnects += 1
                self._counters.last_error = why
            self._counters.connected = False
        self.decoder.reset_link()

    def _connect_with_retry(self, first: bool) -> bool:
        cfg = self.config
        start = time.monotonic()
        while not self._stop.is_set():
            if self._open():
                return True
            if not cfg.reconnect and not first:
                return False
            if cfg.reconnect_timeout_s is not None and time.monotonic() - start > cfg.reconnect_timeout_s:
                return False
            self._stop.wait(cfg.reconnect_interval_s)
        return False

    def _run(self) -> None:
        cfg = self.config
        try:
            if not self._connect_with_retry(first=True):
                raise ConnectionError(f"cannot open {self.url}: {self._counters.last_error}")
            last_byte = time.monotonic()
            while not self._stop.is_set():
                try:
                    # read() returns after read_timeout_s with what came (pyserial's
                    # in_waiting is only 0/1 for socket://, so it cannot size the read)
                    data = read_some(self._port, cfg.read_size)
                except (serial.SerialException, OSError, AttributeError, TypeError) as e:
                    # pyserial raises SerialException when a socket peer closes or a pty/USB
                    # device disappears; a port closed under it can raise the others
                    if self._stop.is_set():
                        break
                    self._close(f"{self.url}: {e}")
                    log.warning("link: %s went away (%s)", self.url, e)
                    if not cfg.reconnect or not self._connect_with_retry(first=False):
                        raise ConnectionError(f"{self.url} went away and did not come back: {e}") from e
                    last_byte = time.monotonic()
                    continue
                now = time.monotonic()
                if not data:
                    if cfg.idle_timeout_s is not None and now - last_byte > cfg.idle_timeout_s and cfg.reconnect:
                        self._close(f"{self.url}: no data for {cfg.idle_timeout_s} s")
                        if not self._connect_with_retry(first=False):
                            raise ConnectionError(f"{self.url}: silent, and reopening failed")
                        last_byte = time.monotonic()
                    continue
                last_byte = now
                with self._cond:
                    msgs = self.decoder.feed(data)
                for msg in msgs:
                    if self._on_message is not None:
                        self._on_message(msg)
                    self._enqueue(msg)
                    if msg.type == MsgType.GOODBYE:
                        log.info("link: %s said goodbye", self.url)
        except ProtocolVersionError as e:
            self.error = e
            self._counters.last_error = str(e)
        except ConnectionError as e:
            self.error = e
        except BaseException as e:  # a bug in a tap must not hang the consumer
            log.exception("link reader failed")
            self.error = e
        finally:
            self._close("stopped", final=True)
            try:
                with self._cond:
                    tail = self.decoder.finish()
                for msg in tail:
                    if self._on_message is not None:
                        self._on_message(msg)
                    self._enqueue(msg)
            finally:
                with self._cond:
                    self._done = True
                    self._cond.notify_all()


__all__ = ["Link", "LinkClosed", "LinkConfig", "LinkStats", "open_port", "read_some"]
