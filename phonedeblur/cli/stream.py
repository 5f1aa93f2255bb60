"""``phonedeblur stream``: play a recording out of a port, like a phone app would."""

from __future__ import annotations

import os
import signal
import threading

from recorder_protocol.device_sim import DeviceSimulator, Faults, PtySink, open_sink
from recorder_protocol.phonedeblur_pb2 import Hello

from ..errors import LinkError
from ..source import McapSource
from recorder_protocol.framing import MAX_PAYLOAD

from ._common import (non_negative_int, number, port_url,
                      add_json_flag, console, err_console, print_json, speed_or_max)


def add_parser(sub) -> None:
    p = sub.add_parser("stream", help="act as a device: play a recording out of a serial port, pty or TCP socket",
                       description="Send a recording over the live-link protocol (docs/protocol.md) at its own "
                                   "pace, optionally with injected faults. PORT: a serial device or pyserial "
                                   "URL; `pty` (a new pseudo-terminal, its path is printed); "
                                   "`socket://HOST:PORT` listens there as a phone app behind `adb forward` "
                                   "does (connect with `phonedeblur live --port socket://HOST:PORT`).")
    p.add_argument("recording", help="a phonedeblur .mcap recording")
    p.add_argument("--port", required=True, type=port_url, help="pty | socket://HOST:PORT | /dev/ttyX | pyserial URL")
    p.add_argument("--rate", type=speed_or_max, default=1.0, help="playback speed (1.0 = real time) or `max`")
    p.add_argument("--faults", default="", help="e.g. ber=1e-4,drop=1e-5,disconnect=5,offline=0.5 "
                                                "(bit error rate, dropped-byte rate, disconnect every N s "
                                                "of stream time for `offline` s)")
    p.add_argument("--seed", type=non_negative_int, default=0, help="seed of the fault injector")
    p.add_argument("--chunk-bytes", type=number(1, MAX_PAYLOAD - 40, integer=True), default=16384, help="image chunk size (bytes)")
    p.add_argument("--wait-host", type=number(0, 86400), default=30.0,
                   help="seconds to wait for the host to open the port before sending")
    p.add_argument("--hangup-timeout", type=number(0, 86400), default=5.0,
                   help="stop when the host has hung up a pty for this many seconds")
    p.add_argument("--no-truth", action="store_true", help="do not send the simulator's ground-truth topics")
    add_json_flag(p)
    p.set_defaults(func=run)


def run(args) -> int:
    if args.port.startswith("loop://"):
        raise LinkError("--port loop://: a loop port echoes to itself and nobody else can read it; use "
                        "`pty` or socket://HOST:PORT")
    try:
        faults = Faults.parse(args.faults)
    except ValueError as e:
        raise LinkError(f"--faults: {e}") from None
    src = McapSource(args.recording)
    events = iter(src)
    first = next(events, None)
    if first is None or first.kind != "hello":
        raise LinkError(f"{args.recording}: no messages to stream")
    hello = Hello.FromString(first.data)
    hello.session_id = int.from_bytes(os.urandom(8), "little")
    hello.device.software = hello.device.software or "phonedeblur stream"
    try:
        sink = open_sink(args.port, accept_timeout_s=args.wait_host)
    except (OSError, ValueError) as e:
        raise LinkError(f"--port {args.port}: {e}") from e
    if isinstance(sink, PtySink):
        # the first line of output: where the host must connect
        print(f"pty {sink.slave_path}", flush=True)
    elif not args.json:
        err_console.print(f"streaming {args.recording} to {sink.name}")
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())

    def messages():
        for ev in events:
            if ev.kind == "message" and not (args.no_truth and ev.topic.startswith("/truth/")):
                yield ev.msg_type, ev.log_time_ns, ev.data

    sim = DeviceSimulator(hello, rate=args.rate, faults=faults, rng=args.seed, chunk_bytes=args.chunk_bytes)
    try:
        rep = sim.run(sink, messages(), stop=stop, wait_host_s=args.wait_host, hangup_timeout_s=args.hangup_timeout)
    except KeyboardInterrupt:
        rep = sim.report
    finally:
        sink.close()
    out = {k: v for k, v in vars(rep).items() if k not in ("frames", "lost")}
    if args.json:
        print_json(out)
    else:
        console.print(f"sent {rep.messages_sent} messages ({rep.images_sent} images, {rep.bytes_sent} bytes) in "
                      f"{rep.wall_s:.2f} s; damaged frames {rep.damaged_frames}, dropped messages "
                      f"{rep.dropped_messages + rep.offline_messages}, disconnects {rep.disconnects}")
    if rep.ended_early:
        if args.json:
            return 2
        raise LinkError(f"--port {args.port}: stopped: {rep.ended_early}")
    return 0
