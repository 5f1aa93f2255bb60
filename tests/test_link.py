"""The live link: pyserial ports (loop://, pty, socket://), queue policy, reconnect, faults."""

from __future__ import annotations

import os
import threading
import time
import tty

import numpy as np
import pytest
import serial

from recorder_protocol.device_sim import DeviceSimulator, FaultInjector, Faults, FdSink, TcpServerSink
from recorder_protocol.framing import MsgType
from recorder_protocol.link import Link, LinkClosed, LinkConfig
from recorder_protocol.phonedeblur_pb2 import Hello
from recorder_protocol.protocol import MessageEncoder

FAST = LinkConfig(read_timeout_s=0.01, reconnect_interval_s=0.05, reconnect_timeout_s=2.0, idle_timeout_s=None)


def drain(link: Link, n: int | None = None, timeout_s: float = 10.0) -> list:
    """Messages until ``n`` arrived, the link closed, or ``timeout_s`` (bounded)."""
    out, deadline = [], time.monotonic() + timeout_s
    while time.monotonic() < deadline and (n is None or len(out) < n):
        try:
            m = link.get(timeout_s=0.05)
        except LinkClosed:
            break
        if m is not None and m.type != MsgType.HOST_READY:
            out.append(m)
    return out


class FakePort:
    """A pyserial-like port that returns prepared reads, then raises or idles."""

    def __init__(self, chunks, *, then_fail: bool = False):
        self.chunks = list(chunks)
        self.then_fail = then_fail
        self.written = []

    def read(self, n):
        if self.chunks:
            return self.chunks.pop(0)
        if self.then_fail:
            raise serial.SerialException("device disconnected")
        time.sleep(0.01)
        return b""

    def write(self, data):
        self.written.append(data)

    def close(self):
        pass


def test_loop_url_round_trip():
    port = serial.serial_for_url("loop://", timeout=0.01)
    enc = MessageEncoder()
    with Link("loop://", FAST, opener=lambda url, cfg: port) as link:
        assert link.wait_connected(2.0)
        for f in enc.hello(Hello(session_id=3)) + enc.encode(MsgType.GYRO, b"g" * 100, 5):
            port.write(f)
        got = drain(link, 2)
    assert [(m.type, m.time_ns) for m in got] == [(MsgType.HELLO, 0), (MsgType.GYRO, 5)]
    s = link.stats()
    assert s.messages["gyro"] == 1 and s.crc_errors == 0 and s.connects == 1


def test_full_queue_drops_oldest_frames_never_gyro():
    enc = MessageEncoder()
    wire = []
    for i in range(10):
        wire += enc.encode(MsgType.FRAME_INFO, b"info%d" % i, i)
        wire += enc.encode(MsgType.IMAGE, b"image%d" % i, i)
        wire += enc.encode(MsgType.GYRO, b"gyro%d" % i, i)
    port = FakePort([b"".join(wire)])
    tapped = []
    cfg = LinkConfig(read_timeout_s=0.01, max_queued_frames=3, idle_timeout_s=None)
    link = Link("fake", cfg, opener=lambda url, c: port, on_message=tapped.append).start()
    deadline = time.monotonic() + 5
    while link.stats().frames < len(wire) and time.monotonic() < deadline:
        time.sleep(0.01)
    got = drain(link, 30, timeout_s=1.0)
    link.stop()
    assert [m.payload for m in got if m.type == MsgType.GYRO] == [b"gyro%d" % i for i in range(10)]
    assert [m.payload for m in got if m.type == MsgType.IMAGE] == [b"image%d" % i for i in (7, 8, 9)]
    assert [m.payload for m in got if m.type == MsgType.FRAME_INFO] == [b"info%d" % i for i in (7, 8, 9)]
    assert link.stats().queue_dropped_frames == 7
    assert len(tapped) == 30  # the tap (the recorder) saw everything


def test_reconnects_after_the_port_goes_away():
    enc = MessageEncoder()
    first = FakePort([b"".join(enc.hello(Hello(session_id=1)) + enc.encode(MsgType.GYRO, b"a", 1))], then_fail=True)
    second = FakePort([b"".join(enc.hello(Hello(session_id=1)) + enc.encode(MsgType.GYRO, b"b", 2))])
    ports = iter([first, second])
    opens = []

    def opener(url, cfg):
        opens.append(time.monotonic())
        if len(opens) == 2:
            raise serial.SerialException("not there yet")
        return next(ports)

    with Link("fake", FAST, opener=opener) as link:
        got = drain(link, 4)
    assert [m.payload for m in got if m.type == MsgType.GYRO] == [b"a", b"b"]
    s = link.stats()
    assert s.connects == 2 and s.disconnects == 1
    assert sum(s.lost_frames.values()) == 0


def test_gives_up_after_reconnect_timeout():
    def opener(url, cfg):
        raise serial.SerialException("no such port")

    link = Link("/dev/nonexistent", LinkConfig(reconnect_interval_s=0.02, reconnect_timeout_s=0.2)).start()
    link._opener = opener
    with pytest.raises(LinkClosed):
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:
            link.get(timeout_s=0.05)
    assert "cannot open" in str(link.error)


def _pty_pair():
    master, slave = os.openpty()
    tty.setraw(slave)
    return master, slave, os.ttyname(slave)


def test_pty_with_bit_errors_counts_every_damaged_message():
    """BER 1e-4 through a pty: the undamaged messages arrive, the damaged ones are counted,
    the link keeps reading to the end."""
    rng = np.random.default_rng(5)
    enc = MessageEncoder(chunk_bytes=4096)
    inj = FaultInjector(Faults(bit_error_rate=1e-4), rng=6)
    wire = list(enc.hello(Hello(session_id=11)))
    sent = []  # (type, payload, damaged)
    for i in range(400):
        t, n = ((MsgType.IMAGE, 12000) if i % 10 == 0 else (MsgType.GYRO, 500))
        payload = rng.bytes(n)
        frames = enc.encode(t, payload, i)
        dmg_any = False
        for fr in frames:
            data, dmg = inj.apply(fr)
            wire.append(data)
            dmg_any |= dmg
        sent.append((t, payload, dmg_any))
    tail = [(MsgType.GYRO, b"tail"), (MsgType.IMAGE, b"tail" * 2000)]  # clean: trailing loss shows
    for t, p in tail:
        wire += enc.encode(t, p, 999)
        sent.append((t, p, False))
    blob = b"".join(wire)
    master, slave, path = _pty_pair()
    try:
        with Link(path, FAST) as link:
            assert link.wait_connected(5.0)
            sink = FdSink(master, stall_timeout_s=5.0)
            writer = threading.Thread(target=lambda: [sink.write(blob[k:k + 8192]) for k in range(0, len(blob), 8192)])
            writer.start()
            expected = [(t, p) for t, p, d in sent if not d]
            got = drain(link, len(expected) + 1, timeout_s=20)
            writer.join(10)
            assert link.running  # never stopped
        s = link.stats()
    finally:
        os.close(master)
        os.close(slave)
    assert [(m.type, m.payload) for m in got[1:]] == expected
    n_damaged = sum(d for *_, d in sent)
    assert n_damaged >= 10
    lost_gyro = s.lost_frames.get("gyro", 0)
    assert lost_gyro == sum(d for t, _, d in sent if t == MsgType.GYRO)
    # a damaged image is lost as chunk frames and counted as an incomplete message (or,
    # when all its damaged chunks come first, only as lost chunk frames)
    dmg_images = sum(d for t, _, d in sent if t == MsgType.IMAGE)
    assert s.incomplete_messages <= dmg_images and s.lost_frames.get("chunk", 0) >= dmg_images
    assert s.crc_errors > 0 and s.bytes == len(blob)


def test_device_simulator_over_socket_with_disconnects():
    """socket:// on 127.0.0.1: the device disconnects three times; the link reconnects, gets a
    new hello, counts the messages lost while offline and reaches the goodbye."""
    hello = Hello(session_id=77)
    msgs = [(MsgType.GYRO, int(i * 5e6), b"g%04d" % i) for i in range(400)]  # 2 s of stream
    sink = TcpServerSink("127.0.0.1", 0, accept_timeout_s=10)
    sim = DeviceSimulator(hello, rate=2.0, faults=Faults(disconnect_every_s=0.6, offline_s=0.1), record_frames=True)
    th = threading.Thread(target=lambda: (sim.run(sink, msgs), sink.close()))
    th.start()
    try:
        with Link(f"socket://127.0.0.1:{sink.address[1]}", FAST) as link:
            got = drain(link, None, timeout_s=20)
    finally:
        th.join(20)
    rep = sim.report
    assert rep.disconnects == 3 and got[-1].type == MsgType.GOODBYE  # at 0.6, 1.2, 1.8 s
    s = link.stats()
    assert s.connects >= 3 and s.messages["hello"] >= 3
    received = [m.payload for m in got if m.type == MsgType.GYRO]
    lost_gyro = [q for t, q in rep.lost if t == MsgType.GYRO]
    # every gyro message arrived or was counted lost by the host (sequence gaps); the
    # host's count also holds messages cut off in transit by the disconnects
    assert len(received) + s.lost_frames.get("gyro", 0) == 400
    assert 0 < len(lost_gyro) <= s.lost_frames["gyro"]
    assert received == sorted(received)


def test_pty_device_notices_the_host_hanging_up(small_recording):
    """Was: `stream --port pty` stalled 2 s per message after the host closed the pty
    (still running 240 s into a 5.6 s stream, POLLHUP set). Now a write to a hung-up pty
    fails at once and the device stops after ``hangup_timeout_s``."""
    import os
    import time

    from phonedeblur.source import McapSource
    from recorder_protocol.device_sim import DeviceSimulator, PtySink
    from recorder_protocol.phonedeblur_pb2 import Hello

    it = iter(McapSource(small_recording))
    hello = Hello.FromString(next(it).data)
    one = [(ev.msg_type, ev.log_time_ns, ev.data) for ev in it]
    span = one[-1][1] - one[0][1] + 33_000_000
    msgs = [(ty, t + k * span, d) for k in range(40) for ty, t, d in one]   # a 30 s stream, in time order
    sink = PtySink()
    host = os.open(sink.slave_path, os.O_RDWR | os.O_NOCTTY)
    os.write(host, b"ready")      # the host says it listens (HOST_READY), reads a little, hangs up
    sim = DeviceSimulator(hello, rate=1.0)
    th = threading.Thread(target=lambda: sim.run(sink, msgs, wait_host_s=5, hangup_timeout_s=0.3), daemon=True)
    t0 = time.monotonic()
    th.start()
    time.sleep(0.2)
    os.read(host, 4096)
    os.close(host)
    th.join(20)
    took = time.monotonic() - t0
    sink.close(linger_s=0)
    assert not th.is_alive() and took < 5, took
    assert "hung up" in sim.report.ended_early
    assert sim.report.messages_sent < len(msgs)


@pytest.mark.parametrize("n", [5, 400])
def test_a_device_that_sends_and_closes_at_once_loses_nothing(n):
    """Was: pyserial's ``read(size)`` gathers over several reads and, when one sees the end
    of the connection, raises and drops what it gathered: a device that sent its last
    messages and closed lost them (15 of 19 messages arrived). ``read_some`` waits for one
    byte and then takes what is waiting, so the end is seen with nothing in hand."""
    enc = MessageEncoder()
    sink = TcpServerSink("127.0.0.1", 0, stall_timeout_s=60)
    wire = b"".join(enc.hello(Hello(session_id=5)) + [f for i in range(n) for f in enc.encode(MsgType.GYRO, b"g%d" % i, i)])
    cfg = LinkConfig(read_timeout_s=0.01, reconnect=False, idle_timeout_s=None)

    def device():
        assert sink.wait_host(30)
        sink.write(wire)
        sink.disconnect()   # at once: no linger for the host to read first

    th = threading.Thread(target=device, daemon=True)
    with Link(f"socket://127.0.0.1:{sink.address[1]}", cfg) as link:
        th.start()
        got = drain(link, None, timeout_s=60)
    th.join(30)
    sink.server.close()
    assert [m.payload for m in got if m.type == MsgType.GYRO] == [b"g%d" % i for i in range(n)]
    assert "did not come back" in str(link.error)
