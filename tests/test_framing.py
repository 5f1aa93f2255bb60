"""Framing and message layer of the live link: round trips, damage, fuzz, memory bound."""

from __future__ import annotations

import os
import struct
import tracemalloc
import zlib

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from recorder_protocol.device_sim import FaultInjector, Faults
from recorder_protocol.framing import (
    HEADER_BYTES,
    MAX_FRAME_BYTES,
    MAX_PAYLOAD,
    SYNC,
    FrameDecoder,
    MsgType,
    encode_frame,
)
from recorder_protocol.phonedeblur_pb2 import Chunk, Hello
from recorder_protocol.protocol import MessageDecoder, MessageEncoder, ProtocolVersionError

FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def test_layout_matches_the_document():
    f = encode_frame(MsgType.GYRO, b"abc", sequence=7, time_ns=-5)
    assert f[:4] == SYNC and f[4] == 1 and f[5] == MsgType.GYRO
    assert struct.unpack_from("<HIIq", f, 6) == (0, 7, 3, -5)
    assert struct.unpack_from("<I", f, 24)[0] == zlib.crc32(f[:24])
    assert f[28:31] == b"abc" and struct.unpack_from("<I", f, 31)[0] == zlib.crc32(b"abc")
    assert len(f) == 35
    assert f.hex() == ("a55a3cc3010200000700000003000000fbffffffffffffff" "75134433" "616263" "c2412435")


def test_round_trip_any_split():
    payloads = [os.urandom(n) for n in (0, 1, 100, MAX_PAYLOAD)]
    data = b"".join(encode_frame(2, p, sequence=i, time_ns=i * 10) for i, p in enumerate(payloads))
    for step in (1, 7, 4096, len(data)):
        dec = FrameDecoder()
        got = []
        for i in range(0, len(data), step):
            got += dec.feed(data[i:i + step])
            assert dec.buffered < dec.bound
        assert [p.payload for p in got] == payloads
        assert [p.time_ns for p in got] == [0, 10, 20, 30]
        assert dec.stats.header_crc_errors == dec.stats.payload_crc_errors == dec.stats.resyncs == 0


def test_too_long_payload_is_refused():
    with pytest.raises(ValueError, match="MAX_PAYLOAD"):
        encode_frame(2, bytes(MAX_PAYLOAD + 1), sequence=0)


def _forged_header(length: int) -> bytes:
    head = struct.pack("<4sBBHIIq", SYNC, 1, 2, 0, 0, length, 0)
    return head + struct.pack("<I", zlib.crc32(head))


def test_verified_huge_length_is_rejected_without_waiting():
    dec = FrameDecoder()
    good = encode_frame(3, b"ok", sequence=0)
    out = dec.feed(_forged_header(2**32 - 1) + good)
    assert [p.payload for p in out] == [b"ok"]
    assert dec.stats.bad_length == 1 and dec.buffered == 0


def test_verified_length_waits_at_most_one_frame():
    dec = FrameDecoder()
    dec.feed(_forged_header(MAX_PAYLOAD) + bytes(MAX_PAYLOAD))  # CRC missing: still waiting
    assert dec.buffered == HEADER_BYTES + MAX_PAYLOAD < dec.bound
    out = dec.feed(b"\0\0\0\0" + encode_frame(3, b"next", sequence=0))  # wrong CRC → rescan
    assert [p.payload for p in out] == [b"next"]
    assert dec.stats.payload_crc_errors == 1


def test_other_major_version_is_skipped_and_counted():
    head = struct.pack("<4sBBHIIq", SYNC, 2, 2, 0, 0, 0, 0)
    v2 = head + struct.pack("<I", zlib.crc32(head)) + struct.pack("<I", zlib.crc32(b""))
    dec = FrameDecoder()
    assert [p.payload for p in dec.feed(v2 + encode_frame(2, b"x", sequence=0))] == [b"x"]
    assert dec.stats.bad_version == 1


@FUZZ
@given(st.binary(max_size=5000), st.lists(st.integers(0, 5000), max_size=8))
def test_garbage_never_crashes_and_stays_bounded(data, cuts):
    dec = MessageDecoder()
    prev = 0
    for c in sorted(cuts) + [len(data)]:
        for m in dec.feed(data[prev:max(prev, c)]):
            assert len(m.payload) <= dec.max_message_bytes
        prev = max(prev, c)
        assert dec.frames.buffered < dec.frames.bound
    dec.finish()
    assert dec.buffered == 0


def test_finish_recovers_frames_behind_a_forged_header():
    dec = MessageDecoder()
    good = encode_frame(MsgType.GYRO, b"behind", sequence=0)
    assert dec.feed(_forged_header(60000) + good) == []  # waits for the forged payload
    assert [m.payload for m in dec.finish()] == [b"behind"]


@FUZZ
@given(st.lists(st.binary(max_size=300), min_size=1, max_size=12),
       st.lists(st.binary(max_size=40), min_size=13, max_size=13),
       st.lists(st.integers(0, 10_000), max_size=6))
def test_frames_survive_garbage_between_them(payloads, garbage, cuts):
    data = b"".join(garbage[i] + encode_frame(2, p, sequence=i) for i, p in enumerate(payloads)) + garbage[-1]
    dec = FrameDecoder()
    got, prev = [], 0
    for c in sorted(cuts) + [len(data)]:
        got += dec.feed(data[prev:max(prev, c)])
        prev = max(prev, c)
    assert [p.payload for p in got] == payloads


@FUZZ
@given(st.lists(st.binary(min_size=1, max_size=200), min_size=1, max_size=10), st.data())
def test_truncated_stream_yields_a_prefix(payloads, data):
    stream = b"".join(encode_frame(2, p, sequence=i) for i, p in enumerate(payloads))
    cut = data.draw(st.integers(0, len(stream)))
    got = [p.payload for p in FrameDecoder().feed(stream[:cut])]
    assert got == payloads[:len(got)]
    # every frame wholly inside the prefix was decoded
    ends = np.cumsum([len(p) + 32 for p in payloads])
    assert len(got) == int(np.sum(ends <= cut))


@FUZZ
@given(st.lists(st.binary(min_size=1, max_size=200), min_size=2, max_size=10), st.data())
def test_damage_costs_only_the_damaged_frames(payloads, data):
    frames = [encode_frame(2, p, sequence=i) for i, p in enumerate(payloads)]
    hit = set(data.draw(st.lists(st.integers(0, len(frames) - 1), max_size=3)))
    damaged = []
    for i, f in enumerate(frames):
        if i in hit:
            b = bytearray(f)
            kind = data.draw(st.sampled_from(["flip", "drop", "insert"]))
            k = data.draw(st.integers(0, len(b) - 1))
            if kind == "flip":
                b[k] ^= 1 << data.draw(st.integers(0, 7))
            elif kind == "drop":
                del b[k]
            else:
                b.insert(k, data.draw(st.integers(0, 255)))
            f = bytes(b)
        damaged.append(f)
    dec = MessageDecoder()
    got = dec.feed(b"".join(MessageEncoder().hello(Hello(session_id=1)) + damaged))[1:]
    # an inserted byte inside the sync word region may leave the frame intact in rare
    # cases (a byte inserted before the sync): then it arrives, which is right
    intact = [i for i, f in enumerate(damaged) if frames[i] in f]
    assert [m.payload for m in got] == [payloads[i] for i in intact]
    lost_before_last = sum(1 for i in range(len(frames)) if i not in intact and i < max(intact, default=-1))
    assert dec.stats.total_lost_frames == lost_before_last


def test_bit_error_rate_1e4_every_intact_frame_arrives():
    rng = np.random.default_rng(3)
    enc = MessageEncoder(chunk_bytes=2048)
    inj = FaultInjector(Faults(bit_error_rate=1e-4), rng=4)
    sent, wire = [], []
    for i in range(600):
        t = MsgType.GYRO if i % 3 else MsgType.FRAME_INFO
        payload = rng.bytes(int(rng.integers(50, 1500)))
        for fr in enc.encode(t, payload, i):
            data, dmg = inj.apply(fr)
            sent.append((t, payload, dmg))
            wire.append(data)
    dec = MessageDecoder()
    dec.feed(b"".join(enc.hello(Hello(session_id=9))))
    got = []
    blob = b"".join(wire)
    for k in range(0, len(blob), 1000):
        got += dec.feed(blob[k:k + 1000])
    intact = [(t, p) for t, p, dmg in sent if not dmg]
    assert [(m.type, m.payload) for m in got] == intact
    n_damaged = sum(d for *_, d in sent)
    assert n_damaged > 20  # the test exercises damage
    trailing = 0
    for t in (MsgType.GYRO, MsgType.FRAME_INFO):
        flags = [d for tt, _, d in sent if tt == t]
        while flags and flags[-1]:
            flags.pop()
            trailing += 1
    assert dec.stats.total_lost_frames == n_damaged - trailing
    assert dec.frame_stats.header_crc_errors + dec.frame_stats.payload_crc_errors > 0


def test_chunked_messages_reassemble_and_missing_pieces_are_counted():
    enc = MessageEncoder(chunk_bytes=1000)
    big = [os.urandom(3500), os.urandom(2500), os.urandom(4000)]
    frames = [enc.encode(MsgType.IMAGE, b, i) for i, b in enumerate(big)]
    assert [len(f) for f in frames] == [4, 3, 4]
    dec = MessageDecoder()
    data = b"".join(frames[0]) + b"".join(frames[1][:1] + frames[1][2:]) + b"".join(frames[2])
    got = dec.feed(data)
    assert [(m.type, m.payload, m.time_ns) for m in got] == [(MsgType.IMAGE, big[0], 0), (MsgType.IMAGE, big[2], 2)]
    assert dec.stats.incomplete_messages == 1
    assert dec.stats.lost_frames == {MsgType.CHUNK: 1}


def test_first_chunk_lost_counts_one_incomplete_message():
    enc = MessageEncoder(chunk_bytes=1000)
    f = enc.encode(MsgType.IMAGE, os.urandom(3500), 0)
    dec = MessageDecoder()
    assert dec.feed(b"".join(f[1:])) == []
    assert dec.stats.incomplete_messages == 1


@FUZZ
@given(st.integers(0, 2**32 - 1), st.integers(0, 2**32 - 1), st.binary(max_size=100), st.integers(0, 2**32 - 1))
def test_forged_chunks_never_allocate_what_they_announce(total, offset, data, mid):
    dec = MessageDecoder(max_message_bytes=1 << 20)
    c = Chunk(message_type=MsgType.IMAGE, message_id=mid, total_size=total, offset=offset, data=data)
    dec.feed(encode_frame(MsgType.CHUNK, c.SerializeToString(), sequence=0))
    assert dec.buffered <= dec.frames.bound + len(data)


def test_memory_stays_within_the_stated_bound():
    """tracemalloc: feeding 2 MB of adversarial bytes (fake headers claiming the largest
    payload, sync words, noise) in 64 KiB reads never holds more than the bound."""
    rng = np.random.default_rng(0)
    parts = []
    for _ in range(60):
        parts += [_forged_header(MAX_PAYLOAD), rng.bytes(int(rng.integers(0, 40000))), SYNC * 50]
    data = b"".join(parts)
    dec = MessageDecoder()
    read = 65536
    tracemalloc.start()
    try:
        peak = 0
        for i in range(0, len(data), read):
            piece = data[i:i + read]
            tracemalloc.reset_peak()
            base = tracemalloc.get_traced_memory()[0]
            dec.feed(piece)
            peak = max(peak, tracemalloc.get_traced_memory()[1] - base)
            assert dec.frames.buffered < MAX_FRAME_BYTES
    finally:
        tracemalloc.stop()
    # bound: the retained buffer + the new read, each copied at most once more
    assert peak <= 2 * (MAX_FRAME_BYTES + read) + 65536, peak


def test_hello_with_another_major_is_refused():
    dec = MessageDecoder()
    h = Hello(protocol_major=2, protocol_minor=1)
    with pytest.raises(ProtocolVersionError, match="protocol 2.1"):
        dec.feed(encode_frame(MsgType.HELLO, h.SerializeToString(), sequence=0))


def test_new_session_restarts_sequence_accounting():
    e1, e2 = MessageEncoder(), MessageEncoder()
    dec = MessageDecoder()
    dec.feed(b"".join(e1.hello(Hello(session_id=1)) + [f for _ in range(5) for f in e1.encode(2, b"g")]))
    dec.feed(b"".join(e2.hello(Hello(session_id=2)) + e2.encode(2, b"g")))
    assert dec.stats.total_lost_frames == 0 and dec.stats.hellos == 2


def test_loss_count_is_exact_when_the_hello_is_lost(small_recording):
    """Was: a lost hello hid every frame lost before the first one received of its type
    (59 counted of 1301 damaged in a long stream; 18 of 41 here). The device starts its
    counters at the host's HOST_READY, so every type is expected from 0."""
    from phonedeblur.source import McapSource
    from recorder_protocol.device_sim import DeviceSimulator, Faults
    from recorder_protocol.phonedeblur_pb2 import Hello

    it = iter(McapSource(small_recording))
    hello = Hello.FromString(next(it).data)
    msgs = [(ev.msg_type, ev.log_time_ns, ev.data) for ev in it]

    class Memory:
        name = "memory"

        def __init__(self):
            self.buf = bytearray()

        def write(self, data):
            self.buf += data

    checked = 0
    for seed in range(12):
        sim = DeviceSimulator(hello, rate=None, faults=Faults.parse("ber=2e-4"), rng=seed, record_frames=True)
        sink = Memory()
        rep = sim.run(sink, msgs, wait_host_s=None)
        dec = MessageDecoder()
        dec.feed(bytes(sink.buf))
        dec.finish()
        damaged = sum(d for _, _, d in rep.frames)
        assert dec.stats.total_lost_frames == damaged, (seed, rep.frames[0][2])
        checked += rep.frames[0][2]   # the hello itself was damaged
    assert checked >= 3
