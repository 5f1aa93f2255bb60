"""``phonedeblur replay``: run the live pipeline on a recording (the same code path as live)."""

from __future__ import annotations

import threading

from ..source import McapSource
from ._common import speed_or_max
from .live import add_pipeline_args, run_pipeline


def add_parser(sub) -> None:
    p = sub.add_parser("replay", help="replay a recording through the live pipeline (sync, status, deblur)",
                       description="Feed a recording to the streaming pipeline of `phonedeblur live`, at "
                                   "real-time speed or as fast as possible.")
    p.add_argument("recording", help="a phonedeblur .mcap recording")
    p.add_argument("--speed", type=speed_or_max, default=1.0, help="1.0 = real time, 2 = twice as fast, `max`")
    add_pipeline_args(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from .live import check_outputs

    check_outputs(args, inputs=(args.recording,))
    source = McapSource(args.recording, speed=args.speed, stop=threading.Event())
    return run_pipeline(args, source)
