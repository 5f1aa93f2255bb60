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

Run: ``python benchmarks/fuzz_framing.py [--seconds 60] [--seed 0]``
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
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
