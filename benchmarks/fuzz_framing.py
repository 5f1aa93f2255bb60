"""Longer fuzz run of the live-link decoder (the suite's hypothesis tests are the short one).

Each round builds a stream of valid frames (gyro-sized, chunked images, hellos,
heartbeats), damages it at random (bit flips, deleted and inserted bytes, random garbage
runs, forged headers with valid CRCs and huge lengths, truncation), feeds it in random
read sizes, and checks:

* nothing raises (other than ProtocolVersionError, which no round provokes);
* every frame left intact by the damage is decoded, in order, byte for byte;
* no message that was damaged is ever delivered;
* the decoder's retained buffer stays below ``MAX_FRAME_BYTES`` after every read.

Prints rounds, bytes, throughput and the counters, and a ratio of the fuzz decode rate
to a clean-stream decode rate measured in the same run.

``--semantic``: the message layer and above instead. Each round sends messages with valid
CRCs but hostile content (random bytes as every message type, gyro batches out of order
or non-finite, negative times, forged chunks of every type, heartbeats with random
counters, images whose header claims a huge size, hellos with bad rotations) through the
decoder, the one ingest (``LiveState``) and the recorder (``IncrementalRecorder``), then
reads the recording back; it checks that nothing raises, the decoder stays within
``MessageDecoder.bound`` and the listed problems within their bound, and that the
recording reads (or is refused with a ``RecordingError``).

Run: ``python benchmarks/fuzz_framing.py [--seconds 60] [--seed 0] [--semantic]``
"""

from __future__ import annotations

import argparse
import struct
import time
import zlib

import numpy as np

from recorder_protocol.framing import MAX_FRAME_BYTES, SYNC, MsgType
from recorder_protocol.phonedeblur_pb2 import Hello
from recorder_protocol.protocol import MessageDecoder, MessageEncoder


def forged_header(rng) -> bytes:
    head = struct.pack("<4sBBHIIq", SYNC, 1, int(rng.integers(0, 256)), 0, 0,
                       int(rng.choice([65536, 2**32 - 1, int(rng.integers(0, 2**32))])), 0)
    return head + struct.pack("<I", zlib.crc32(head))


def one_round(rng) -> tuple[int, dict]:
    enc = MessageEncoder(chunk_bytes=int(rng.integers(64, 20000)))
    msgs = [(MsgType.HELLO, Hello(protocol_major=1, session_id=int(rng.integers(0, 2**62))).SerializeToString())]
    for _ in range(int(rng.integers(5, 60))):
        kind = rng.random()
        if kind < 0.6:
            msgs.append((MsgType.GYRO, rng.bytes(int(rng.integers(0, 1200)))))
        elif kind < 0.9:
            msgs.append((MsgType.IMAGE, rng.bytes(int(rng.integers(1, 80000)))))
        else:
            msgs.append((MsgType.FRAME_INFO, rng.bytes(int(rng.integers(0, 64)))))
    pieces, intact_payloads = [], []
    for t, p in msgs:
        frames = enc.encode(t, p, 0)
        ok = True
        for fr in frames:
            r = rng.random()
            if r < 0.1:
                b = bytearray(fr)
                for _ in range(int(rng.integers(1, 4))):
                    op = rng.integers(0, 3)
                    k = int(rng.integers(0, len(b)))
                    if op == 0:
                        b[k] ^= 1 << int(rng.integers(0, 8))
                    elif op == 1 and len(b) > 1:
                        del b[k]
                    else:
                        b.insert(k, int(rng.integers(0, 256)))
                ok &= bytes(b).find(fr) >= 0
                fr = bytes(b)
            pieces.append(fr)
            if rng.random() < 0.05:
                pieces.append(rng.bytes(int(rng.integers(1, 3000))))
            if rng.random() < 0.02:
                pieces.append(forged_header(rng))
        if ok and t != MsgType.HELLO:
            intact_payloads.append(p)
    stream = b"".join(pieces)
    truncate = rng.random() < 0.2
    if truncate:
        stream = stream[:int(rng.integers(0, len(stream) + 1))]
    dec = MessageDecoder()
    got = []
    i = 0
    while i < len(stream):
        n = int(rng.integers(1, 70000))
        got += [m.payload for m in dec.feed(stream[i:i + n]) if m.type != MsgType.HELLO]
        assert dec.frames.buffered < MAX_FRAME_BYTES
        i += n
    got += [m.payload for m in dec.finish() if m.type != MsgType.HELLO]
    if truncate:
        assert got == intact_payloads[:len(got)] or set(got) <= set(intact_payloads)
    else:
        # a damaged message is never delivered; an intact one always is (rescans from the
        # byte after each rejected header make every intact frame findable)
        assert got == intact_payloads, (len(got), len(intact_payloads))
    s = dec.frame_stats
    return len(stream), {"header_crc_errors": s.header_crc_errors, "payload_crc_errors": s.payload_crc_errors,
                         "bad_length": s.bad_length, "resyncs": s.resyncs,
                         "incomplete": dec.stats.incomplete_messages, "lost_frames": dec.stats.total_lost_frames}


def clean_rate(rng) -> float:
    enc = MessageEncoder()
    wire = b"".join(f for _ in range(60) for f in enc.encode(MsgType.IMAGE, rng.bytes(80000)))
    dec = MessageDecoder()
    t = time.perf_counter()
    for i in range(0, len(wire), 65536):
        dec.feed(wire[i:i + 65536])
    return len(wire) / (time.perf_counter() - t) / 1e6


def semantic_round(rng, tmpdir) -> dict:
    """One round of hostile message content through decoder, ingest and recorder."""
    import os

    from phonedeblur.errors import RecordingError
    from phonedeblur.live import IncrementalRecorder, LiveState
    from phonedeblur.recording import read_session
    from phonedeblur.source import event_from_wire
    from recorder_protocol import CompressedImage, FrameInfo, GyroBatch
    from recorder_protocol.phonedeblur_pb2 import Chunk, Heartbeat

    enc = MessageEncoder(chunk_bytes=int(rng.integers(64, 20000)))
    hello = Hello(session_id=int(rng.integers(1, 2**62)))
    hello.device.r_cam_imu.extend((np.eye(3) + rng.normal(0, float(rng.choice([0, 1e-4, 0.1])), (3, 3))).ravel())
    wire = enc.hello(hello)
    t = 0
    for _ in range(int(rng.integers(20, 200))):
        t += int(rng.integers(-5_000_000, 20_000_000))
        kind = int(rng.integers(0, 7))
        if kind == 0:      # random bytes as any type
            wire += enc.encode(int(rng.integers(1, 256)), rng.bytes(int(rng.integers(0, 300))), t)
        elif kind == 1:    # gyro: disordered, repeated, non-finite
            n = int(rng.integers(0, 30))
            ts = t + np.sort(rng.integers(0, 10**8, n)) if rng.random() < 0.5 else t + rng.integers(-10**8, 10**8, n)
            w = rng.normal(0, 1, (n, 3))
            w[rng.random((n, 3)) < 0.05] = np.nan
            wire += enc.encode(MsgType.GYRO, GyroBatch(timestamp_ns=ts.tolist(), omega_x_rad_s=w[:, 0].tolist(),
                                                       omega_y_rad_s=w[:, 1].tolist(),
                                                       omega_z_rad_s=w[:, 2].tolist()).SerializeToString(), t)
        elif kind == 2:    # frame parts with forged sizes; PNG/JPEG-looking headers claiming anything
            wd, ht = int(rng.integers(0, 70000)), int(rng.integers(0, 70000))
            head = b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + b"IHDR" + struct.pack(">IIBBBBB", wd, ht, 8, 2, 0, 0, 0)
            img = CompressedImage(data=head + rng.bytes(int(rng.integers(0, 2000))), format="png")
            img.timestamp.FromNanoseconds(max(t, 0))
            wire += enc.encode(MsgType.FRAME_INFO, FrameInfo(timestamp_ns=t, width=wd, height=ht).SerializeToString(), t)
            wire += enc.encode(MsgType.IMAGE, img.SerializeToString(), t)
        elif kind == 3:    # forged chunks of any type and size
            wire += enc.encode(MsgType.CHUNK, Chunk(message_type=int(rng.integers(0, 300)), message_id=int(rng.integers(0, 3)),
                                                    total_size=int(rng.integers(0, 2**32)), offset=int(rng.integers(0, 2**20)),
                                                    data=rng.bytes(int(rng.integers(0, 5000)))).SerializeToString(), t)
        elif kind == 4:    # heartbeats with random counters
            hb = Heartbeat(next_sequence={int(k): int(v) for k, v in zip(rng.integers(0, 2**32, 50), rng.integers(0, 2**32, 50))})
            wire += enc.encode(MsgType.HEARTBEAT, hb.SerializeToString(), t)
        elif kind == 5:    # shutters, malformed or not
            wire += enc.encode(MsgType.SHUTTER, rng.bytes(int(rng.integers(0, 20))), t)
        else:              # a calibration with random content
            wire += enc.encode(int(rng.choice([MsgType.CAMERA_CALIBRATION, MsgType.SYNC_CALIBRATION])),
                               rng.bytes(int(rng.integers(0, 200))), t)
    dec = MessageDecoder()
    state = LiveState(keep_frames=8)
    path = os.path.join(tmpdir, "fuzz.mcap")
    rec = IncrementalRecorder(path)
    blob = b"".join(wire)
    pos = 0
    while pos < len(blob):
        n = int(rng.integers(1, 70000))
        for m in dec.feed(blob[pos:pos + n]):
            ev = event_from_wire(m)
            if ev is None:
                continue
            rec(ev)
            if ev.kind == "message":
                state.add_message(ev)
            elif ev.kind == "hello":
                state.add_hello(ev.decode())
        pos += n
        assert dec.buffered <= dec.bound, (dec.buffered, dec.bound)
    dec.finish()
    rec.close()
    assert rec.error is None, rec.error
    assert len(state.report.problems) <= state.limits.max_listed_problems + 1
    try:
        read_session(path)
        readable = 1
    except RecordingError:
        readable = 0
    return {"bytes": len(blob), "malformed": dec.stats.malformed, "problems": sum(state.problems.values()),
            "frames": state.n_frames, "readable_recordings": readable, "negative_times": rec.negative_times}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--semantic", action="store_true",
                    help="hostile message content through decoder, ingest and recorder (see the docstring)")
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    if args.semantic:
        import logging
        import tempfile

        logging.disable(logging.WARNING)
        t0 = time.perf_counter()
        rounds, totals = 0, {}
        with tempfile.TemporaryDirectory() as tmp:
            while time.perf_counter() - t0 < args.seconds:
                for k, v in semantic_round(rng, tmp).items():
                    totals[k] = totals.get(k, 0) + v
                rounds += 1
        print(f"{rounds} semantic rounds in {time.perf_counter() - t0:.1f} s, no failure; totals {totals}")
        return
    base = clean_rate(rng)
    t0 = time.perf_counter()
    rounds, nbytes, totals = 0, 0, {}
    while time.perf_counter() - t0 < args.seconds:
        n, c = one_round(rng)
        rounds += 1
        nbytes += n
        for k, v in c.items():
            totals[k] = totals.get(k, 0) + v
    dt = time.perf_counter() - t0
    print(f"{rounds} rounds, {nbytes / 1e6:.1f} MB of damaged streams in {dt:.1f} s, no failure; counters {totals}")
    print(f"fuzz decode incl. generation {nbytes / dt / 1e6:.1f} MB/s vs clean decode {base:.0f} MB/s "
          f"(ratio {nbytes / dt / 1e6 / base:.3f})")


if __name__ == "__main__":
    main()
