"""``phonedeblur live``: ingest a device's live stream, record it, sync, deblur on request."""

from __future__ import annotations

import signal
import sys
import threading
from pathlib import Path

from recorder_protocol.link import LinkConfig

from ..foxglove_server import DEFAULT_HOST, DEFAULT_PORT, FoxgloveServer, parse_address
from ..live import LiveConfig, LivePipeline, default_hooks, run_live
from ..source import LinkSource, MessageSource
from ..errors import LinkError
from ._common import (add_force_flag, add_json_flag, check_output, console, err_console, number, port_url,
                      positive, print_json)


def add_pipeline_args(p) -> None:
    """Options shared by ``live`` and ``replay`` (the same pipeline)."""
    p.add_argument("--record", help="write everything received to this .mcap, incrementally")
    p.add_argument("--flush-interval", type=number(0, 3600, open_lo=True), default=0.2,
                   help="seconds between recording flushes (what a crash may lose)")
    p.add_argument("--deblur-dir", help="write deblurred frames (on shutter, Enter, or at the end) here as PNG")
    p.add_argument("--deblur-at-end", action="store_true", help="deblur the newest frame when the stream ends")
    p.add_argument("--allow-unsynced", action="store_true",
                   help="deblur with the nominal calibration when no sync estimate is good yet "
                        "(default: refuse, and say so)")
    p.add_argument("--no-sync", action="store_true", help="do not run the gyro-camera sync EKF")
    p.add_argument("--quiet", action="store_true", help="no status line")
    p.add_argument("--foxglove", nargs="?", const=f"{DEFAULT_HOST}:{DEFAULT_PORT}", default=None, type=parse_address,
                   metavar="HOST:PORT", help="serve the session to Foxglove Studio over WebSocket as it arrives "
                   f"(alone: {DEFAULT_HOST}:{DEFAULT_PORT}, loopback; docs/foxglove.md)")
    add_force_flag(p)
    add_json_flag(p)


def add_parser(sub) -> None:
    p = sub.add_parser("live", help="ingest a live stream from a device (serial, pty, socket://), record, deblur",
                       description="Read the live-link protocol (docs/protocol.md) from PORT, record it to "
                                   "MCAP as it arrives, run the sync continuously, show a status line, and "
                                   "deblur a frame when the device sends a shutter message or you press Enter. "
                                   "Ends on the device's goodbye, --duration, or Ctrl-C.")
    p.add_argument("--port", required=True, type=port_url, help="/dev/ttyACM0, /dev/pts/N, socket://127.0.0.1:5555, loop://")
    p.add_argument("--duration", type=positive, default=None, help="stop after this many seconds")
    p.add_argument("--no-reconnect", action="store_true", help="stop when the port goes away")
    p.add_argument("--connect-timeout", type=positive, default=10.0, help="seconds to wait for the port")
    p.add_argument("--queue-frames", type=number(1, 100_000, integer=True), default=LinkConfig.max_queued_frames,
                   help="frames held for a host that falls behind before the oldest is dropped (and counted); "
                        "each holds one encoded image (default %(default)s)")
    add_pipeline_args(p)
    p.set_defaults(func=run)


def status_printer(args):
    if args.quiet or args.json:
        return None

    def show(s):
        link = s.link
        parts = [f"{s.elapsed_s:6.1f} s", f"frames {s.frames} ({s.frame_rate_hz:4.1f} Hz)",
                 f"gyro {s.gyro_rate_hz:5.0f} Hz"]
        if "bytes" in link:
            parts.append(f"{link['bytes'] / 1e6:.1f} MB  crc {link['crc_errors']}  lost "
                         f"{sum(link['lost_frames'].values())}  drops {link['queue_dropped_frames']}  "
                         f"reconnects {max(link['connects'] - 1, 0)}")
        parts += [f"{k} {v}" for k, v in s.hooks.items()]
        if s.deblurs:
            parts.append(f"deblurred {s.deblurs}")
        err_console.print("  ".join(parts), highlight=False)

    return show


def deblur_writer(args):
    if not args.deblur_dir:
        return None
    out = Path(args.deblur_dir)
    out.mkdir(exist_ok=True)

    def save(result, frame):
        from ..recording import encode_image

        path = out / f"deblurred_{frame.sequence:06d}.png"
        path.write_bytes(encode_image(result.image, "png"))
        if not args.json:
            err_console.print(f"deblurred frame {frame.sequence} → {path}")

    return save


def key_listener(pipe: LivePipeline) -> None:
    """Enter on a terminal asks for a deblur of the newest frame."""
    if not sys.stdin or not sys.stdin.isatty():
        return

    def loop():
        for _ in sys.stdin:
            pipe.request_deblur(None)

    threading.Thread(target=loop, name="keys", daemon=True).start()


def check_outputs(args, inputs=()) -> None:
    """``--record`` and ``--deblur-dir`` checked before the port is opened or a file read."""
    if args.record:
        check_output(args.record, option="--record", inputs=inputs, force=args.force, suffixes=(".mcap",))
    if args.deblur_dir:
        check_output(args.deblur_dir, option="--deblur-dir", inputs=inputs, outputs=(args.record,), force=args.force,
                     directory=True)


def run_pipeline(args, source: MessageSource) -> int:
    config = LiveConfig(deblur_at_end=args.deblur_at_end or False, allow_unsynced=args.allow_unsynced)
    hooks = default_hooks(sync=not args.no_sync)
    stop = getattr(source, "stop", None)
    if stop is not None:
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
    server = None
    if getattr(args, "foxglove", None):
        server = FoxgloveServer(*args.foxglove)
        source.subscribe(server)
        err_console.print(f"serving to Foxglove at {server.url}", highlight=False)
    try:
        summary = run_live(source, record=args.record, hooks=hooks, config=config,
                           flush_interval_s=args.flush_interval, on_status=status_printer(args),
                           on_deblur=deblur_writer(args), pipeline_cb=key_listener)
    except KeyboardInterrupt:
        err_console.print("interrupted; the recording was finished")
        return 130
    finally:
        if server is not None:
            server.close()
    error = None
    failed = [p for p in summary.problems if p.startswith("recording failed")]
    if summary.ended_by.startswith("link closed: "):
        # the device went away and did not come back: what was received is kept, but it is an error
        error = f"{summary.source}: {summary.ended_by[len('link closed: '):]}" + (
            f" (recorded {summary.recorded_messages} messages to {summary.recording})" if summary.recording else "")
    elif failed:
        error = f"{summary.recording}: {failed[0]}"
    d = vars(summary)
    if args.json:
        print_json({**d, "error": error} if error else d)
        return 2 if error else 0
    st = summary.source_stats
    console.print(f"{summary.source}: {summary.frames} frames, {summary.gyro_samples} gyro samples in "
                  f"{summary.wall_s:.2f} s (ended by {summary.ended_by}); CPU {summary.cpu_s:.2f} s")
    if "bytes" in st:
        console.print(f"link: {st['bytes']} bytes, {st['frames']} frames, CRC errors {st['crc_errors']}, "
                      f"lost {st['lost_frames']}, incomplete {st['incomplete_messages']}, malformed "
                      f"{st['malformed']}, reserved types {st['unknown_types']}, resyncs {st['resyncs']}, "
                      f"queue drops {st['queue_dropped_frames']}, connects {st['connects']}")
    for k, v in summary.hooks.items():
        console.print(f"{k}: {v}")
    if summary.recording:
        console.print(f"recorded {summary.recorded_messages} messages to {summary.recording}")
    for p, n in summary.problems.items():
        console.print(f"[yellow]problem:[/] {p} ×{n}")
    if error:
        raise LinkError(error)
    return 0


def run(args) -> int:
    check_outputs(args)
    cfg = LinkConfig(reconnect=not args.no_reconnect, max_queued_frames=args.queue_frames)
    source = LinkSource(args.port, cfg, max_duration_s=args.duration, connect_timeout_s=args.connect_timeout)
    return run_pipeline(args, source)
