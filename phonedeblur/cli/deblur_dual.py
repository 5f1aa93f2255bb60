"""The dual-lens branch of ``phonedeblur deblur`` (``--all-cameras``, ``--depth``): issue #20."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from ..errors import PhonedeblurError
from ._common import IMAGE_SUFFIXES, check_output, console, err_console, print_json


def add_arguments(p) -> None:
    from ..dual import DEFAULT_PIVOT_M

    p.add_argument("--all-cameras", action="store_true",
                   help="a multi-camera recording (wide + tele): deblur the chosen frame of the main camera and the "
                        "paired frame of the next camera together, with scene-consistent depth (seed 000's "
                        "dual-lens system with the gyro); -o OUT.png gets the main view, OUT_<camera>.png the other")
    p.add_argument("--depth", metavar="OUT.png",
                   help="with a multi-camera recording: also write the estimated depth of the second camera's view "
                        "as a 16-bit PNG of millimetres (0: unknown); implies --all-cameras")
    p.add_argument("--camera", help="the second camera's name (default: the first further camera)")
    p.add_argument("--pivot", type=float, nargs=3, metavar=("X", "Y", "Z"), default=list(DEFAULT_PIVOT_M),
                   help="centre of rotation of the hand in the main camera's frame, metres (assumed: "
                        f"{' '.join(f'{v:g}' for v in DEFAULT_PIVOT_M)}, 10 cm behind the main lens)")


def check(args) -> None:
    """Refuse what the dual branch cannot do, before any work (a usage problem: exit 2 with what)."""
    for flag, on in (("--all", args.all), ("--blind", args.blind), ("--annotations", args.annotations),
                     ("--single-out", args.single_out), ("--sharpest", args.sharpest)):
        if on:
            raise PhonedeblurError(f"{flag} is not available with --all-cameras/--depth (one frame pair is "
                                   f"deblurred)")
    if args.depth:
        check_output(args.depth, option="--depth", inputs=(args.recording,), outputs=(args.output,),
                     force=args.force, suffixes=(".png",))
    if args.fallback != "none":
        raise PhonedeblurError("--fallback is not available with --all-cameras/--depth (the dual path needs the gyro)")


def run_dual(args, session, report, write) -> int:
    """Deblur the frame pair and report it."""
    from ..dual.deblur import DualConfig, deblur_pair
    from ..pipeline import PipelineConfig, choose_frame
    from ..prepare import prepare

    if not session.cameras:
        raise PhonedeblurError(f"{args.recording}: one camera only; --all-cameras/--depth need a multi-camera "
                               f"recording (format 1.1, /cameras/<name>/ topics)")
    stream = session.stream(args.camera) if args.camera else session.cameras[0]
    out = Path(args.output)
    named = [str(out.with_name(f"{out.stem}_{stream.name}{out.suffix}"))]
    check_output(named[0], inputs=(args.recording,), outputs=(args.output, args.depth), force=args.force,
                 suffixes=IMAGE_SUFFIXES)
    # the main camera's calibration as the one-camera pipeline decides it (sync unless the recording has one)
    prepared = prepare(session, PipelineConfig(sync_mode=args.sync, gamma=args.gamma))
    notes = [f"main camera calibration: {prepared.how} ({prepared.reason})"]
    cal2 = stream.calibration
    if cal2.source == "nominal" and prepared.calibration.source != "nominal":
        cal2 = replace(cal2, td_ns=prepared.calibration.td_ns, bias_rad_s=prepared.calibration.bias_rad_s,
                       source="assumed")
        notes.append(f"assumed: camera {stream.name} shares the main camera's clock offset td and gyro bias "
                     f"(its recorded calibration is nominal)")
    cams = tuple(replace(c, calibration=cal2) if c.name == stream.name else c for c in session.cameras)
    session = replace(session, calibration=prepared.calibration, cameras=cams)
    idx = choose_frame(session, index=args.frame, time_ns=None if args.time is None else int(round(args.time * 1e9)),
                       prepared=prepared)
    seq = session.frames[idx].sequence
    config = DualConfig(pivot_m=tuple(args.pivot), gamma=args.gamma)
    notes.append(f"assumed: centre of rotation {list(config.pivot_m)} m (main camera frame), depths searched "
                 f"{config.depth_range_m[0]:g}–{config.depth_range_m[1]:g} m")
    r = deblur_pair(session, seq, config, tele=stream.name)
    write(args.output, r.images["main"])
    write(named[0], r.images[stream.name])
    if args.depth:
        depth = r.depth_m(stream.name)
        mm = np.where(np.isfinite(depth) & (depth > 0), np.clip(np.round(depth * 1000.0), 1, 65535), 0)
        write(args.depth, mm.astype(np.uint16))
    rho = r.inverse_depth[stream.name]
    summary = {"outputs": {"main": args.output, stream.name: named[0], "depth": args.depth}, "sequence": seq,
               "frame_index": idx, "t_ref_ns": r.t_ref_ns, "notes": notes,
               "depth_m_percentiles": {p: float(1 / v) if v > 0 else None for p, v in
                                       zip((5, 50, 95), np.nanpercentile(rho, [95, 50, 5]))},
               "info": {k: v for k, v in r.info.items() if k != "depth_bins_used_m"}}
    if args.json:
        print_json(summary)
        return 0
    for n in notes:
        (err_console if n.startswith("assumed") else console).print(f"[yellow]{n}[/]" if n.startswith("assumed")
                                                                     else n)
    d = summary["depth_m_percentiles"]
    console.print(f"frame {idx} (seq {seq}) → {args.output} (main), {named[0]} ({stream.name}); depth of the "
                  f"{stream.name} view: 5/50/95 % at {d[5]:.2f}/{d[50]:.2f}/{d[95]:.2f} m"
                  + (f" → {args.depth}" if args.depth else ""))
    if report.truncated:
        console.print("[yellow]the recording is truncated; frames before the cut were used[/]")
    return 0


__all__ = ["add_arguments", "check", "run_dual"]
