"""Live-link benchmark: decoder throughput and the CPU cost of live ingest.

1. Decoder throughput (MB/s) on a stream like the seed's phone (30 fps 720×480 JPEG,
   200 Hz gyro in batches of 20), fed in 64 KiB reads, as a ratio to the rate that
   stream needs (target ≥ 20×). The baseline rate is measured from the same stream.
2. CPU use of `phonedeblur live` (a subprocess, recording to MCAP, status on) while
   `stream` plays that recording through a pty in real time: live's CPU seconds per
   wall second, i.e. the fraction of one core (target ≤ 20 %, sync included — with
   ``--sync`` the EKF hook runs too).

Run: ``python benchmarks/bench_link.py [--seconds 10] [--sync]``
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

from phonedeblur.model import Calibration, CameraModel, DeviceInfo, Frame, GyroSeries, Session
from phonedeblur.recording import decode_image, encode_image, write_session
from phonedeblur.source import McapSource
from recorder_protocol.device_sim import DeviceSimulator, PtySink
from recorder_protocol.phonedeblur_pb2 import Hello
from recorder_protocol.protocol import MessageDecoder, MessageEncoder


def phone_like_recording(path: str, seconds: float, rng: np.random.Generator) -> dict:
    """30 fps 720×480 JPEG (q 92, a natural image shifted per frame) + 200 Hz gyro."""
    from skimage import data, transform

    base = transform.resize(data.astronaut(), (560, 800), anti_aliasing=True)
    base = (base * 255).astype(np.uint8)
    n = int(seconds * 30)
    frames, encoded = [], []
    t0 = 1_000_000_000
    for i in range(n):
        dx, dy = int(rng.integers(0, 80)), int(rng.integers(0, 80))
        img = np.ascontiguousarray(base[dy:dy + 480, dx:dx + 720])
        jpg = encode_image(img, "jpeg", 92)
        encoded.append(jpg)
        frames.append(Frame(decode_image(jpg, "bench") if i < 2 else img, i, t0 + int(i * 1e9 / 30),
                            20_000_000, 25_000_000))
    tg = np.arange(t0 - 100_000_000, t0 + int(seconds * 1e9) + 100_000_000, 5_000_000, dtype=np.int64)
    gyro = GyroSeries(tg, 0.1 * rng.standard_normal((tg.size, 3)))
    s = Session(camera=CameraModel.from_focal(700.0, 720, 480), device=DeviceInfo("bench-phone"),
                calibration=Calibration(focal_px=700.0, readout_ns=25_000_000), frames=tuple(frames), gyro=gyro)
    write_session(path, s, encoded_frames=encoded)
    return {"frames": n, "mean_jpeg_bytes": float(np.mean([len(e) for e in encoded]))}


def simulated_recording(path: str, seconds: float, seed: int = 0) -> dict:
    """A simulator session: hand-shake gyro that matches the frames, so the live sync converges."""
    from dataclasses import replace

    from phonedeblur.simulate import SimConfig, simulate_session

    s, encoded = simulate_session("astronaut", replace(SimConfig(), n_frames=int(seconds * 30), exposure_ns=10_000_000,
                                                       latent_frames=1), rng=seed)
    write_session(path, replace(s, truth=None), encoded_frames=encoded)
    return {"frames": len(s.frames), "mean_jpeg_bytes": float(np.mean([len(e) for e in encoded]))}


def decoder_throughput(path: str, repeats: int = 5) -> dict:
    src = McapSource(path)
    it = iter(src)
    next(it)
    msgs = [(ev.msg_type, ev.log_time_ns, ev.data) for ev in it]
    enc = MessageEncoder()
    wire = b"".join(f for t, ts, p in msgs for f in enc.encode(t, p, ts))
    duration_s = (msgs[-1][1] - msgs[0][1]) * 1e-9
    need_mb_s = len(wire) / duration_s / 1e6
    read = 65536
    best = 0.0
    for _ in range(repeats):
        dec = MessageDecoder()
        t = time.perf_counter()
        n = 0
        for i in range(0, len(wire), read):
            n += len(dec.feed(wire[i:i + read]))
        dt = time.perf_counter() - t
        best = max(best, len(wire) / dt / 1e6)
        assert n == len(msgs), (n, len(msgs))
    return {"wire_bytes": len(wire), "stream_s": duration_s, "needed_MB_s": need_mb_s, "decoder_MB_s": best,
            "ratio": best / need_mb_s}


def live_cpu(path: str, sync: bool) -> dict:
    it = iter(McapSource(path))
    hello = Hello.FromString(next(it).data)
    hello.session_id = 1
    msgs = [(ev.msg_type, ev.log_time_ns, ev.data) for ev in it]
    sink = PtySink()
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "live.mcap")
        cmd = [sys.executable, "-m", "phonedeblur", "live", "--port", sink.slave_path, "--record", out, "--json"]
        if not sync:
            cmd.append("--no-sync")
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        sim = DeviceSimulator(hello, rate=1.0)
        th = threading.Thread(target=lambda: (sim.run(sink, msgs, wait_host_s=60), sink.close()))
        th.start()
        stdout, _ = proc.communicate(timeout=600)
        th.join(30)
        summary = json.loads(stdout)
        size = os.path.getsize(out)
    return {"wall_s": summary["wall_s"], "cpu_s": summary["cpu_s"], "core_fraction": summary["cpu_s"] / summary["wall_s"],
            "frames": summary["frames"], "recorded_messages": summary["recorded_messages"], "recording_bytes": size,
            "hooks": {k: v for k, v in summary["hooks"].items() if k != "sync"}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--sync", action="store_true", help="run the sync EKF hook in the live process")
    ap.add_argument("--simulated", action="store_true",
                    help="stream a simulator session (gyro matching the frames: the sync converges and then "
                         "tracks one frame in three) instead of shifted crops with random gyro (the worst case: "
                         "the sync never converges)")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "phone.mcap")
        info = (simulated_recording(path, args.seconds) if args.simulated
                else phone_like_recording(path, args.seconds, rng))
        print(f"stream: {info['frames']} frames 720x480 JPEG (mean {info['mean_jpeg_bytes'] / 1e3:.1f} kB) "
              f"+ 200 Hz gyro over {args.seconds:.1f} s")
        d = decoder_throughput(path)
        print(f"decoder: {d['decoder_MB_s']:.0f} MB/s vs {d['needed_MB_s']:.2f} MB/s needed "
              f"→ {d['ratio']:.0f}× the stream's rate (target ≥ 20×)")
        c = live_cpu(path, args.sync)
        print(f"live ingest ({'with' if args.sync else 'without'} sync, recording): {c['cpu_s']:.2f} CPU s over "
              f"{c['wall_s']:.2f} s wall = {100 * c['core_fraction']:.1f} % of one core (target ≤ 20 %); "
              f"{c['frames']} frames, {c['recorded_messages']} messages recorded; hooks {c['hooks']}")


if __name__ == "__main__":
    main()
