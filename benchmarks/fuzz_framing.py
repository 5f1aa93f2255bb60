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

``--pipeline``: hostile but decodable sessions (a small valid session with wild field
values, disordered or non-finite gyro, swapped, cut or foreign images, dropped, repeated
or moved messages, a bad rotation) through the recorder, the live pipeline on replay
(its deblur: the offline sync on the window, then ``deblur_frame``) and ``read_session``
+ ``deblur_frame``; a failure is any exception other than ``PhonedeblurError`` or a peak
allocation above ``PIPELINE_PEAK_BYTES``; rounds, failures and the peak are printed.

Run: ``python benchmarks/fuzz_framing.py [--seconds 60] [--seed 0] [--semantic | --pipeline]``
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


# --------------------------------------------------------------------------- pipeline fuzz
#: Peak Python-traced allocation allowed in one pipeline round (64×48 images, 6 frames:
#: a round that needs more than this let a forged size through).
PIPELINE_PEAK_BYTES = 256 * 2**20


def _base_stream(tmpdir):
    """(hello, [(type, time, payload)]) of a small valid simulated session (6 frames of 64×48)."""
    import os
    from dataclasses import replace

    from phonedeblur.recording import write_session
    from phonedeblur.simulate import SimConfig, simulate_session
    from phonedeblur.source import McapSource

    cfg = replace(SimConfig(), width=64, height=48, n_frames=6, focal_px=64.0, exposure_ns=15_000_000,
                  readout_ns=10_000_000)
    session, encoded = simulate_session("checker", cfg, rng=0)
    path = os.path.join(tmpdir, "base.mcap")
    write_session(path, session, encoded_frames=encoded)
    it = iter(McapSource(path))
    hello = Hello.FromString(next(it).data)
    return hello, [(ev.msg_type, ev.log_time_ns, ev.data) for ev in it]


_WILD_INTS = (0, 1, -1, -5, 2**31, 2**62, -(2**62), 10**12, -(10**12))
_WILD_FLOATS = (0.0, -1.0, 1e-300, 1e300, float("nan"), float("inf"), -float("inf"), 1e9, 1e-9)


def _mutate(rng, mtype, payload, others):
    """One decodable but hostile version of a message (same type, fields made wild)."""
    from recorder_protocol import CameraCalibration, CompressedImage, FrameInfo, GyroBatch
    from recorder_protocol.phonedeblur_pb2 import SyncCalibration

    def wi():
        return _WILD_INTS[int(rng.integers(0, len(_WILD_INTS)))] + (int(rng.integers(-3, 4)) if rng.random() < 0.5 else 0)

    def wf():
        return float(rng.choice(_WILD_FLOATS))

    if mtype == MsgType.GYRO:
        b = GyroBatch.FromString(payload)
        n = len(b.timestamp_ns)
        op = int(rng.integers(0, 6))
        if n and op == 0:
            for ax in (b.omega_x_rad_s, b.omega_y_rad_s, b.omega_z_rad_s):
                ax[int(rng.integers(0, n))] = wf()
        elif n and op == 1:
            ts = list(b.timestamp_ns)
            rng.shuffle(ts)
            del b.timestamp_ns[:]
            b.timestamp_ns.extend(ts)
        elif n and op == 2:
            b.timestamp_ns[int(rng.integers(0, n))] = wi()
        elif op == 3:
            del b.omega_y_rad_s[:max(n - 2, 0)]          # axes of different lengths
        elif op == 4:
            b = GyroBatch()                               # empty
        else:
            k = int(rng.integers(1, 4))
            b.timestamp_ns.extend([b.timestamp_ns[-1] if n else 0] * k)    # repeated times
            for ax in (b.omega_x_rad_s, b.omega_y_rad_s, b.omega_z_rad_s):
                ax.extend([0.0] * k)
        return b.SerializeToString()
    if mtype == MsgType.FRAME_INFO:
        f = FrameInfo.FromString(payload)
        field = str(rng.choice(["sequence", "timestamp_ns", "exposure_ns", "readout_ns", "width", "height", "iso"]))
        if field in ("width", "height"):
            setattr(f, field, [0, 1, 2, 47, 65, 4096, 65535, 2**32 - 1][int(rng.integers(0, 8))])
        elif field == "sequence":
            f.sequence = [0, 1, 2**64 - 1][int(rng.integers(0, 3))]
        elif field == "iso":
            f.iso = wf()
        else:
            setattr(f, field, wi())
        return f.SerializeToString()
    if mtype == MsgType.CAMERA_CALIBRATION:
        c = CameraCalibration.FromString(payload)
        op = int(rng.integers(0, 4))
        if op == 0 and len(c.K):
            c.K[int(rng.integers(0, len(c.K)))] = wf()
        elif op == 1:
            c.width, c.height = int(rng.choice([0, 1, 64, 65535])), int(rng.choice([0, 1, 48, 65535]))
        elif op == 2:
            del c.D[:]
            c.D.extend(rng.choice(_WILD_FLOATS, int(rng.integers(0, 15))).tolist())
            c.distortion_model = str(rng.choice(["plumb_bob", "rational_polynomial", "fisheye", "", "x" * 50]))
        else:
            del c.K[int(rng.integers(0, 9)):]
        return c.SerializeToString()
    if mtype == MsgType.SYNC_CALIBRATION:
        c = SyncCalibration.FromString(payload)
        field = str(rng.choice(["td_ns", "focal_px", "readout_ns", "bias_x_rad_s"]))
        setattr(c, field, wi() if field.endswith("_ns") else wf())
        return c.SerializeToString()
    if mtype == MsgType.IMAGE:
        img = CompressedImage.FromString(payload)
        op = int(rng.integers(0, 4))
        if op == 0:
            img.data = img.data[:int(rng.integers(0, len(img.data) + 1))]
        elif op == 1 and others:
            img.data = others[int(rng.integers(0, len(others)))]
        elif op == 2:
            img.format = str(rng.choice(["png", "jpeg", "webp", "", "x"]))
        else:
            img.data = rng.bytes(int(rng.integers(0, 3000)))
        return img.SerializeToString()
    return payload


def pipeline_round(rng, tmpdir, base) -> dict:
    """One round: a valid small session with hostile but decodable changes (wild field
    values, gyro out of order or non-finite, images swapped, cut or foreign, messages
    dropped, repeated or moved, a bad rotation in the hello) goes over the link decoder
    into the recorder, then through the live pipeline on replay (``LivePipeline`` with
    ``deblur_at_end``, ``allow_unsynced``: the offline sync on the window, then
    ``deblur_frame``) and through ``read_session`` + ``deblur_frame`` (the ``deblur``
    path). Only :class:`~phonedeblur.errors.PhonedeblurError` may come out; anything
    else, or a peak allocation above ``PIPELINE_PEAK_BYTES``, is a failure."""
    import os
    import tracemalloc

    from phonedeblur.errors import PhonedeblurError
    from phonedeblur.live import IncrementalRecorder, LiveConfig, LivePipeline
    from phonedeblur.pipeline import PipelineConfig, deblur_frame
    from phonedeblur.recording import read_session
    from phonedeblur.source import McapSource, event_from_wire

    hello0, msgs0 = base
    hello = Hello()
    hello.CopyFrom(hello0)
    if rng.random() < 0.2:
        del hello.device.r_cam_imu[:]
        hello.device.r_cam_imu.extend((np.eye(3) + rng.normal(0, float(rng.choice([1e-3, 0.1, 1.0])), (3, 3))).ravel())
    images = [p for t, _, p in msgs0 if t == MsgType.IMAGE]
    msgs = list(msgs0)
    for _ in range(int(rng.integers(1, 6))):
        k = int(rng.integers(0, len(msgs)))
        op = rng.random()
        t, tm, p = msgs[k]
        if op < 0.6:
            msgs[k] = (t, tm, _mutate(rng, t, p, images))
        elif op < 0.7:
            del msgs[k]
        elif op < 0.8:
            msgs.insert(k, msgs[k])
        elif op < 0.9:
            msgs.insert(int(rng.integers(0, len(msgs))), msgs.pop(k))
        else:
            msgs[k] = (t, tm + int(rng.choice([-1, 1])) * int(rng.integers(1, 10**10)), p)
    enc = MessageEncoder(chunk_bytes=int(rng.integers(256, 20000)))
    blob = b"".join(enc.hello(hello) + [f for t, tm, p in msgs for f in enc.encode(t, p, tm)])
    path = os.path.join(tmpdir, "round.mcap")
    if os.path.exists(path):
        os.remove(path)
    out = {"rounds_live_deblurred": 0, "rounds_file_deblurred": 0, "clear_errors": 0, "failures": 0}
    failures = []
    tracemalloc.start()
    try:
        dec = MessageDecoder()
        rec = IncrementalRecorder(path)
        for m in dec.feed(blob) + dec.finish():
            ev = event_from_wire(m)
            if ev is not None:
                rec(ev)
        rec.close()
        if rec.error:
            failures.append(f"recorder: {rec.error}")
        try:
            summary = LivePipeline(hooks=[], config=LiveConfig(deblur_at_end=True, allow_unsynced=True)).run(
                McapSource(path))
            done = [d for d in summary.deblurred if "error" not in d]
            out["rounds_live_deblurred"] += bool(done)
            out["clear_errors"] += len(summary.deblurred) - len(done)
        except PhonedeblurError:
            out["clear_errors"] += 1
        try:
            session, _ = read_session(path)
            if session.frames:
                deblur_frame(session, None, PipelineConfig(sync_mode="recording", helpers=1))
                out["rounds_file_deblurred"] += 1
        except PhonedeblurError:
            out["clear_errors"] += 1
    except Exception as e:  # noqa: BLE001  (the failure being looked for)
        import traceback

        tb = traceback.extract_tb(e.__traceback__)[-1]
        failures.append(f"{type(e).__name__}: {e} (at {os.path.basename(tb.filename)}:{tb.lineno})")
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    if peak > PIPELINE_PEAK_BYTES:
        failures.append(f"peak allocation {peak / 2**20:.0f} MiB > {PIPELINE_PEAK_BYTES / 2**20:.0f} MiB")
    out["failures"] = len(failures)
    out["peak_bytes"] = peak
    out["failure_list"] = failures
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--semantic", action="store_true",
                    help="hostile message content through decoder, ingest and recorder (see the docstring)")
    ap.add_argument("--pipeline", action="store_true",
                    help="hostile but decodable sessions through the recorder, the live pipeline and deblur_frame "
                         "(see pipeline_round); failures are counted and listed, not raised")
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    if args.pipeline:
        import logging
        import tempfile

        logging.disable(logging.WARNING)
        with tempfile.TemporaryDirectory() as tmp:
            base = _base_stream(tmp)
            t0 = time.perf_counter()
            rounds, totals, listed, peak = 0, {}, [], 0
            while time.perf_counter() - t0 < args.seconds:
                r = pipeline_round(rng, tmp, base)
                listed += [f"round {rounds}: {f}" for f in r.pop("failure_list")]
                peak = max(peak, r.pop("peak_bytes"))
                for k, v in r.items():
                    totals[k] = totals.get(k, 0) + v
                rounds += 1
        print(f"{rounds} pipeline rounds in {time.perf_counter() - t0:.1f} s (seed {args.seed}): "
              f"{totals.get('failures', 0)} failures; totals {totals}; peak allocation of a round "
              f"{peak / 2**20:.1f} MiB (bound {PIPELINE_PEAK_BYTES / 2**20:.0f} MiB)")
        for f in listed[:30]:
            print("  " + f)
        return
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
