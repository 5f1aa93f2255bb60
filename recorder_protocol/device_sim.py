"""A simulated recording device: plays messages out of a port in real time, with faults.

:class:`DeviceSimulator` sends what a phone app would: a ``Hello``, then the messages of
a recording at their own pace (``rate`` × real time, or as fast as the port takes them),
a ``Heartbeat`` every second of stream time, and a ``Goodbye``. :class:`Faults` injects
bit errors, dropped bytes and disconnects; every frame it damages is recorded, so a test
can check that the host counted what it lost.

Sinks (where the bytes go), chosen by :func:`open_sink`:

``pty``
    A new pseudo-terminal pair; the host opens :attr:`PtySink.slave_path`.
``socket://HOST:PORT`` (or ``tcp-listen://HOST:PORT``)
    Listen and serve one host at a time, as a phone app behind ``adb forward`` does; a
    host that reconnects gets a new ``Hello`` and the stream goes on.
anything else
    pyserial ``serial_for_url`` (a real port such as ``/dev/ttyGS0``, ``loop://``...).

A message the sink cannot take (no host connected, or a host that stopped reading for
``stall_timeout_s``) is dropped and counted in :attr:`SimReport.dropped_messages`; its
sequence number is spent, so the host sees the gap.
"""

from __future__ import annotations

import logging
import os
import select
import socket
import time
import tty
from dataclasses import dataclass, field
from typing import Callable, Iterable

import numpy as np

from .framing import MsgType, Packet
from .phonedeblur_pb2 import Goodbye, Heartbeat, Hello
from .protocol import DEFAULT_CHUNK_BYTES, MessageEncoder

log = logging.getLogger(__name__)


class SinkUnavailable(Exception):
    """The sink cannot take bytes now (no host connected, or the host is not reading)."""


# ----------------------------------------------------------------------------- faults
@dataclass(frozen=True)
class Faults:
    """Faults to inject (probabilities per bit / per byte; times in stream seconds).

    Attributes
    ----------
    bit_error_rate : float
        Probability that a bit on the wire is flipped.
    drop_byte_rate : float
        Probability that a byte is deleted.
    disconnect_every_s : float or None
        Disconnect after every this many seconds of stream time.
    offline_s : float
        How long each disconnect lasts (messages meanwhile are lost, and counted).
    """

    bit_error_rate: float = 0.0
    drop_byte_rate: float = 0.0
    disconnect_every_s: float | None = None
    offline_s: float = 0.5

    @classmethod
    def parse(cls, spec: str | None) -> "Faults":
        """From ``"ber=1e-4,drop=1e-5,disconnect=5,offline=0.5"`` (any subset, or empty)."""
        if not spec:
            return cls()
        names = {"ber": "bit_error_rate", "drop": "drop_byte_rate", "disconnect": "disconnect_every_s",
                 "offline": "offline_s"}
        kw = {}
        for part in spec.split(","):
            key, sep, value = part.strip().partition("=")
            if not sep or key not in names:
                raise ValueError(f"fault {part!r}: expected one of {', '.join(k + '=X' for k in names)}")
            try:
                kw[names[key]] = float(value)
            except ValueError:
                raise ValueError(f"fault {part!r}: {value!r} is not a number") from None
        f = cls(**kw)
        if not (0 <= f.bit_error_rate < 1 and 0 <= f.drop_byte_rate < 1 and f.offline_s >= 0
                and (f.disconnect_every_s is None or f.disconnect_every_s > 0)):
            raise ValueError(f"faults out of range: {f}")
        return f


class FaultInjector:
    """Applies :class:`Faults` to frames, one frame at a time (rng: seed or Generator)."""

    def __init__(self, faults: Faults, rng: int | np.random.Generator | None = None):
        self.faults = faults
        self.rng = np.random.default_rng(rng)
        self.bit_errors = 0
        self.dropped_bytes = 0

    def apply(self, frame: bytes) -> tuple[bytes, bool]:
        """``(bytes to send, damaged?)`` for one frame."""
        f = self.faults
        if f.bit_error_rate == 0 and f.drop_byte_rate == 0:
            return frame, False
        n = len(frame)
        flips = self.rng.binomial(8 * n, f.bit_error_rate) if f.bit_error_rate else 0
        drops = self.rng.binomial(n, f.drop_byte_rate) if f.drop_byte_rate else 0
        if not flips and not drops:
            return frame, False
        a = np.frombuffer(frame, np.uint8).copy()
        if flips:
            bits = self.rng.integers(0, 8 * n, flips)
            np.bitwise_xor.at(a, bits // 8, (1 << (bits % 8)).astype(np.uint8))
            self.bit_errors += int(flips)
        if drops:
            keep = np.ones(n, bool)
            keep[self.rng.integers(0, n, drops)] = False
            self.dropped_bytes += int(n - keep.sum())
            a = a[keep]
        out = a.tobytes()
        return out, out != frame


# ----------------------------------------------------------------------------- sinks
class FdSink:
    """Writes to a file descriptor (e.g. a pty master), giving up after ``stall_timeout_s``."""

    def __init__(self, fd: int, *, stall_timeout_s: float = 2.0, name: str = "fd"):
        self.fd = fd
        self.name = name
        self.stall_timeout_s = stall_timeout_s
        #: monotonic time since which the host has hung up (None while it is there)
        self.hung_up_since: float | None = None
        os.set_blocking(fd, False)

    def hung_up(self) -> bool:
        """True while the host side is closed (``POLLHUP`` on the descriptor): a write then
        fails at once instead of stalling ``stall_timeout_s`` per message."""
        p = select.poll()
        p.register(self.fd, select.POLLOUT | select.POLLHUP)
        gone = any(ev & (select.POLLHUP | select.POLLERR) for _, ev in p.poll(0))
        if gone and self.hung_up_since is None:
            self.hung_up_since = time.monotonic()
        elif not gone:
            self.hung_up_since = None
        return gone

    def write(self, data: bytes) -> None:
        if self.hung_up():
            raise SinkUnavailable(f"{self.name}: the host hung up")
        view = memoryview(data)
        deadline = time.monotonic() + self.stall_timeout_s
        while view:
            try:
                n = os.write(self.fd, view)
                view = view[n:]
                continue
            except BlockingIOError:
                pass
            if self.hung_up():
                raise SinkUnavailable(f"{self.name}: the host hung up")
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise SinkUnavailable(f"{self.name}: the host has not read for {self.stall_timeout_s} s")
            select.select([], [self.fd], [], min(remaining, 0.1))

    def wait_host(self, timeout_s: float) -> bool:
        """Wait until the host writes something (its HOST_READY frame) or ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return False
            r, _, _ = select.select([self.fd], [], [], min(remaining, 0.1))
            if r:
                try:
                    if os.read(self.fd, 4096):
                        return True
                except (BlockingIOError, OSError):
                    pass

    def disconnect(self) -> None:
        """A pty cannot vanish and come back under the same name: this is silence."""

    def reconnect(self) -> bool:
        return True

    def close(self, linger_s: float = 0.0) -> None:
        pass


class PtySink(FdSink):
    """A new pty pair in raw mode; the host opens :attr:`slave_path`."""

    def __init__(self, *, stall_timeout_s: float = 2.0):
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no newline translation, before any byte is written
        self._slave = slave
        self.slave_path = os.ttyname(slave)
        super().__init__(master, stall_timeout_s=stall_timeout_s, name=f"pty {self.slave_path}")

    def wait_host(self, timeout_s: float) -> bool:
        ok = super().wait_host(timeout_s)
        if ok and self._slave is not None:
            # the host has the slave open: drop our copy, so that the host closing it
            # shows as a hang-up on the master (see close)
            os.close(self._slave)
            self._slave = None
        return ok

    def close(self, linger_s: float = 3.0) -> None:
        """Close once the host has hung up (or after ``linger_s``): closing the master
        first would make the host's reads fail and discard what it has not read yet."""
        if self._slave is None:
            poller = select.poll()
            poller.register(self.fd, select.POLLHUP)
            deadline = time.monotonic() + linger_s
            while time.monotonic() < deadline:
                if any(ev & (select.POLLHUP | select.POLLERR) for _, ev in poller.poll(50)):
                    break
        for fd in (self.fd, self._slave):
            if fd is None:
                continue
            try:
                os.close(fd)
            except OSError:
                pass


class TcpServerSink:
    """Listens on ``host:port`` and serves one connected host at a time."""

    def __init__(self, host: str, port: int, *, accept_timeout_s: float = 10.0, stall_timeout_s: float = 2.0):
        self.server = socket.create_server((host, port), reuse_port=False)
        self.address = self.server.getsockname()[:2]
        self.name = f"tcp {self.address[0]}:{self.address[1]}"
        self.accept_timeout_s = accept_timeout_s
        self.stall_timeout_s = stall_timeout_s
        self.client: socket.socket | None = None
        self.accepted = 0
        self.on_connect: Callable[[], None] | None = None

    def _accept(self, timeout_s: float, ready_timeout_s: float = 2.0) -> bool:
        r, _, _ = select.select([self.server], [], [], max(timeout_s, 0))
        if not r:
            return False
        client, _ = self.server.accept()
        # wait for the host's HOST_READY: pyserial discards what arrived before it was open
        r, _, _ = select.select([client], [], [], ready_timeout_s)
        try:
            if not r or not client.recv(4096):
                client.close()
                return False
        except OSError:
            client.close()
            return False
        self.client = client
        self.client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.client.settimeout(self.stall_timeout_s)
        self.accepted += 1
        log.info("%s: host connected", self.name)
        if self.on_connect is not None:
            self.on_connect()
        return True

    def wait_host(self, timeout_s: float) -> bool:
        return self.client is not None or self._accept(timeout_s)

    def write(self, data: bytes) -> None:
        if self.client is None and not self._accept(self.accept_timeout_s if not self.accepted else 0):
            raise SinkUnavailable(f"{self.name}: no host connected")
        try:
            self.client.sendall(data)
        except (OSError, socket.timeout) as e:
            self._drop_client()
            raise SinkUnavailable(f"{self.name}: host went away ({e})") from e

    def _drop_client(self) -> None:
        if self.client is not None:
            try:
                self.client.close()
            except OSError:
                pass
            self.client = None

    def disconnect(self) -> None:
        self._drop_client()

    def reconnect(self) -> bool:
        return self.client is not None or self._accept(0)

    def close(self, linger_s: float = 2.0) -> None:
        """Wait (up to ``linger_s``) for the host to close first, then close: closing first
        could cut off the last bytes (pyserial drops what it read in the call that sees
        the end of the connection)."""
        c = self.client
        if c is not None:
            try:
                c.settimeout(0.05)
                deadline = time.monotonic() + linger_s
                while time.monotonic() < deadline:
                    try:
                        if not c.recv(4096):
                            break
                    except socket.timeout:
                        continue
            except OSError:
                pass
        self._drop_client()
        self.server.close()


class PortSink:
    """A pyserial port from ``serial_for_url``; a disconnect closes and reopens it."""

    def __init__(self, url: str, *, baudrate: int = 921600, stall_timeout_s: float = 2.0):
        import serial

        self.url, self.name = url, url
        self._kw = dict(baudrate=baudrate, write_timeout=stall_timeout_s)
        self._serial = serial
        self.port = serial.serial_for_url(url, **self._kw)

    def wait_host(self, timeout_s: float) -> bool:
        if self.port is None:
            return False
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.port.in_waiting:
                self.port.read(self.port.in_waiting)
                return True
            time.sleep(0.01)
        return False

    def write(self, data: bytes) -> None:
        if self.port is None:
            raise SinkUnavailable(f"{self.url}: closed")
        try:
            self.port.write(data)
        except (self._serial.SerialException, OSError) as e:
            raise SinkUnavailable(f"{self.url}: {e}") from e

    def disconnect(self) -> None:
        if self.port is not None:
            self.port.close()
            self.port = None

    def reconnect(self) -> bool:
        if self.port is None:
            try:
                self.port = self._serial.serial_for_url(self.url, **self._kw)
            except (self._serial.SerialException, OSError):
                return False
        return True

    def close(self, linger_s: float = 2.0) -> None:
        if self.port is not None:
            try:
                self.port.flush()
            except (self._serial.SerialException, OSError):
                pass
        self.disconnect()


def open_sink(url: str, *, stall_timeout_s: float = 2.0, accept_timeout_s: float = 10.0):
    """A sink for ``url`` (see the module docstring)."""
    for prefix in ("socket://", "tcp-listen://"):
        if url.startswith(prefix):
            host, sep, port = url[len(prefix):].rpartition(":")
            if not sep or not port.isdigit():
                raise ValueError(f"{url}: expected {prefix}HOST:PORT")
            return TcpServerSink(host or "127.0.0.1", int(port), accept_timeout_s=accept_timeout_s,
                                 stall_timeout_s=stall_timeout_s)
    if url == "pty":
        return PtySink(stall_timeout_s=stall_timeout_s)
    return PortSink(url, stall_timeout_s=stall_timeout_s)


# ----------------------------------------------------------------------------- device
@dataclass
class SimReport:
    """What the simulator sent. ``frames`` lists ``(type, sequence, damaged)`` per frame
    put on the wire when ``record_frames`` is on; ``lost`` lists frames never written."""

    messages_sent: int = 0
    frames_sent: int = 0
    bytes_sent: int = 0
    images_sent: int = 0
    damaged_frames: int = 0
    dropped_messages: int = 0
    offline_messages: int = 0
    disconnects: int = 0
    hellos: int = 0
    bit_errors: int = 0
    dropped_bytes: int = 0
    wall_s: float = 0.0
    stream_s: float = 0.0
    #: why the stream ended early ("" when everything was sent)
    ended_early: str = ""
    frames: list = field(default_factory=list)
    lost: list = field(default_factory=list)


class DeviceSimulator:
    """Plays ``(type, time_ns, payload)`` messages out of a sink like a recording app.

    Parameters
    ----------
    hello : Hello
        Sent first (protocol version and chunk size are filled in) and after reconnects.
    rate : float or None
        Playback speed (1.0: real time by the messages' ``time_ns``); ``None``: as fast
        as the sink takes them.
    faults : Faults
    rng : int or Generator
        Seed of the fault injector.
    chunk_bytes : int
        Chunk size for large messages (images).
    heartbeat_s : float
        Heartbeat period in stream seconds.
    record_frames : bool
        Keep the per-frame list in the report (tests).
    """

    def __init__(self, hello: Hello, *, rate: float | None = 1.0, faults: Faults = Faults(),
                 rng: int | np.random.Generator | None = 0, chunk_bytes: int = DEFAULT_CHUNK_BYTES,
                 heartbeat_s: float = 1.0, record_frames: bool = False):
        if rate is not None and not rate > 0:
            raise ValueError(f"rate must be > 0 or None, got {rate}")
        self.hello = hello
        self.rate = rate
        self.faults = faults
        self.injector = FaultInjector(faults, rng)
        self.encoder = MessageEncoder(chunk_bytes)
        self.heartbeat_s = heartbeat_s
        self.record_frames = record_frames
        self.report = SimReport()

    def _send(self, sink, frames: list[bytes], *, offline: bool = False) -> bool:
        rep = self.report
        out = []
        for fr in frames:
            pkt = _peek(fr)
            if offline:
                if self.record_frames:
                    rep.lost.append(pkt)
                continue
            data, damaged = self.injector.apply(fr)
            out.append(data)
            rep.damaged_frames += damaged
            if self.record_frames:
                rep.frames.append((pkt[0], pkt[1], damaged))
        if offline:
            rep.offline_messages += 1
            return False
        blob = b"".join(out)
        try:
            sink.write(blob)
        except SinkUnavailable as e:
            log.debug("device: message dropped: %s", e)
            rep.dropped_messages += 1
            if self.record_frames:
                rep.lost.extend((t, q) for t, q, _ in rep.frames[-len(frames):])
                del rep.frames[-len(frames):]
            return False
        rep.frames_sent += len(frames)
        rep.bytes_sent += len(blob)
        rep.messages_sent += 1
        return True

    def _hello(self, sink, time_ns: int) -> None:
        self.hello.device_time_ns = int(time_ns)
        if self._send(sink, self.encoder.hello(self.hello, time_ns)):
            self.report.hellos += 1
        self._greet = False

    def run(self, sink, messages: Iterable[tuple[int, int, bytes]], *, stop=None,
            max_duration_s: float | None = None, wait_host_s: float | None = 10.0,
            hangup_timeout_s: float | None = 5.0) -> SimReport:
        """Send everything (or until ``stop`` is set / ``max_duration_s`` of wall time / the
        host has hung up a pty for ``hangup_timeout_s``: :attr:`SimReport.ended_early`).

        With ``wait_host_s`` it first waits that long for the host's ``HOST_READY`` (or a
        TCP connection): a host opening a tty discards whatever was sent before.
        """
        rep = self.report
        if wait_host_s is not None and hasattr(sink, "wait_host") and not sink.wait_host(wait_host_s):
            log.warning("device: no host on %s after %.1f s; sending anyway", sink.name, wait_host_s)
        f = self.faults
        wall0 = time.monotonic()
        t0 = None
        next_hb = 0.0
        next_disc = f.disconnect_every_s
        offline_until = None
        last_t = 0
        hello_pending = True
        if isinstance(sink, TcpServerSink):
            # a host that (re)connects is greeted first
            sink.on_connect = lambda: setattr(self, "_greet", True)
        self._greet = False
        for mtype, t_ns, payload in messages:
            if stop is not None and stop.is_set():
                break
            since = getattr(sink, "hung_up_since", None)
            if (since is not None and hangup_timeout_s is not None
                    and time.monotonic() - since > hangup_timeout_s):
                rep.ended_early = f"the host hung up and did not come back within {hangup_timeout_s:g} s"
                log.warning("device: %s: %s", sink.name, rep.ended_early)
                break
            if max_duration_s is not None and time.monotonic() - wall0 > max_duration_s:
                break
            if t0 is None:
                t0 = t_ns
            stream_s = (t_ns - t0) * 1e-9
            last_t = t_ns
            if self.rate is not None:
                delay = wall0 + stream_s / self.rate - time.monotonic()
                if delay > 0:
                    if stop is not None:
                        stop.wait(delay)
                    else:
                        time.sleep(delay)
            if hello_pending:
                self._hello(sink, t_ns)
                hello_pending = False
            if self._greet:
                self._greet = False
                self._hello(sink, t_ns)
            while stream_s >= next_hb:
                hb = Heartbeat(device_time_ns=t_ns, frames_sent=rep.images_sent, bytes_sent=rep.bytes_sent,
                               frames_dropped=rep.dropped_messages + rep.offline_messages,
                               next_sequence=self.encoder.next_sequences())
                self._send(sink, self.encoder.encode(MsgType.HEARTBEAT, hb.SerializeToString(), t_ns),
                           offline=offline_until is not None)
                next_hb += self.heartbeat_s
            if next_disc is not None and stream_s >= next_disc and offline_until is None:
                log.info("device: disconnect at %.3f s for %.3f s", stream_s, f.offline_s)
                sink.disconnect()
                rep.disconnects += 1
                offline_until = stream_s + f.offline_s
                next_disc += f.disconnect_every_s
            if offline_until is not None and stream_s >= offline_until:
                offline_until = None
                if sink.reconnect():
                    self._greet = False
                    self._hello(sink, t_ns)
            frames = self.encoder.encode(mtype, payload, t_ns)
            if self._send(sink, frames, offline=offline_until is not None) and mtype == MsgType.IMAGE:
                rep.images_sent += 1
            if self._greet:  # accepted during this write: the host missed the hello
                self._greet = False
                self._hello(sink, t_ns)
        bye = Goodbye(reason="end of recording", frames_sent=rep.images_sent, messages_sent=rep.messages_sent,
                      next_sequence=self.encoder.next_sequences())
        if offline_until is not None:
            sink.reconnect()
        if isinstance(sink, TcpServerSink) and sink.client is None:
            sink.wait_host(2.0)  # a host reconnecting now should still get the goodbye
        if self._greet:
            self._hello(sink, last_t)
        self._send(sink, self.encoder.encode(MsgType.GOODBYE, bye.SerializeToString(), last_t))
        rep.bit_errors, rep.dropped_bytes = self.injector.bit_errors, self.injector.dropped_bytes
        rep.wall_s = time.monotonic() - wall0
        rep.stream_s = 0.0 if t0 is None else (last_t - t0) * 1e-9
        return rep


def _peek(frame: bytes) -> tuple[int, int]:
    """(type, sequence) of an encoded frame (before any fault)."""
    return frame[5], int.from_bytes(frame[8:12], "little")


__all__ = ["DeviceSimulator", "Faults", "FaultInjector", "SimReport", "open_sink", "FdSink", "PtySink",
           "TcpServerSink", "PortSink", "SinkUnavailable", "Packet"]
