"""``phonedeblur deblur``: deblur frames of a recording and write images."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import cv2
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from ..align import AlignConfig, available_detectors
from ..errors import Cancelled, GyroCoverageError, PhonedeblurError, SyncError
from ..job import Job
from ..lambda_select import LambdaSelectConfig, video_source
from ..pipeline import ALIGN_MODES, MULTI_MODES, RECTIFY_MODES, SYNC_MODES, PipelineConfig, choose_frame, deblur_frame
from ..prepare import prepare
from ..recording import TOPIC_GYRO, read_session
from ..refine import RefineConfig
from ._common import (IMAGE_SUFFIXES, add_force_flag, atomic_output, check_output, non_negative_int,
                      number, time_s, add_json_flag, console, err_console, print_json)
from .deblur_blind import add_arguments as add_blind_arguments, run_blind
from .deblur_dual import add_arguments as add_dual_arguments, check as check_dual, run_dual


def add_parser(sub) -> None:
    p = sub.add_parser(
        "deblur", help="deblur a frame (or all frames) of a recording",
        description="Deblur a frame of a recording with the gyro and its neighbouring frames. The gyro-camera "
                    "calibration is estimated first unless the recording already holds an estimate; a failed "
                    "sync refuses to deblur. Examples:\n"
                    "  phonedeblur deblur rec.mcap -o out.png              # the middle frame\n"
                    "  phonedeblur deblur rec.mcap --sharpest -o out.png   # the least blurred frame\n"
                    "  phonedeblur deblur rec.mcap --all -o outdir/        # every frame\n"
                    "  phonedeblur deblur rec.mcap --all -o outdir/ --video out.mp4   # ... and as a video",
        formatter_class=__import__("argparse").RawDescriptionHelpFormatter)
    p.add_argument("recording", help="a phonedeblur .mcap recording (see `phonedeblur import` for others)")
    p.add_argument("-o", "--output", required=True,
                   help="output image (.png/.jpg); with --all a directory (frame_<seq>.png)")
    which = p.add_mutually_exclusive_group()
    which.add_argument("--frame", type=non_negative_int, help="frame index (default: the middle frame)")
    which.add_argument("--time", type=time_s, help="camera-clock time in seconds: the nearest frame")
    which.add_argument("--sharpest", action="store_true", help="the frame with the least gyro-predicted blur")
    which.add_argument("--all", action="store_true", help="every frame the gyro covers")
    p.add_argument("--helpers", type=non_negative_int, default=4, help="neighbouring frames to use (0: single-frame; default 4)")
    p.add_argument("--sync", choices=SYNC_MODES, default="auto",
                   help="auto: estimate unless the recording holds an estimate; estimate: always; "
                        "recording: trust the recording's calibration")
    p.add_argument("--rectify", choices=RECTIFY_MODES, default="auto",
                   help="rectify rolling shutter first: auto (GL on EGL if available, else CPU), gl, cpu; "
                        "none: the kernels carry the row shifts and the deconvolution undoes them")
    p.add_argument("--alignment", choices=ALIGN_MODES, default="features",
                   help="how helper frames are registered to the main frame")
    p.add_argument("--detector", default="orb", help=f"feature detector ({', '.join(available_detectors())})")
    p.add_argument("--gamma", type=number(0, 10, open_lo=True), default=2.2, help="camera response gamma (1: linear)")
    p.add_argument("--lambda", dest="lam", choices=("auto", "rule", "cross"), default="auto",
                   help="the main frame's data weight λ: from the noise rule, or cross-validated on the helpers "
                        "(3–5 more main-frame solves; the noise rule misreads frames decoded from video); auto "
                        "(default): cross-validated when the importer recorded that the frames came from a video")
    p.add_argument("--refine-calibration", action="store_true",
                   help="refine focal, td and readout per main frame from the helpers' cross-frame consistency "
                        "before any kernel is made (phonedeblur.refine; needs helpers; kept only where the images "
                        "clearly prefer it; a few seconds per frame)")
    p.add_argument("--single-out", help="also write the single-frame result here")
    p.add_argument("--video", metavar="OUT.mp4",
                   help="with --all: also write the deblurred frames as an H.264 video (.mp4/.mkv/.mov), each frame "
                        "at its own time (phonedeblur.video)")
    p.add_argument("--multi-frame", choices=MULTI_MODES, default=PipelineConfig().multi_frame,
                   help="how helpers enter the multi-frame solve: penalty (a pull towards their deblurred "
                        "estimates), joint (their observations as data terms) or select (default: both, then per "
                        "region the joint solve where it still explains the main frame, else the penalty's)")
    p.add_argument("--annotations", metavar="OUT.mcap",
                   help="also write, for Foxglove, the input and deblurred frame(s) with the tile grid, the blur "
                        "kernels and their blurriness as foxglove.ImageAnnotations (docs/foxglove.md)")
    add_blind_arguments(p)
    add_dual_arguments(p)
    add_force_flag(p)
    add_json_flag(p)
    p.set_defaults(func=run)


def _write(path: str, img) -> None:
    with atomic_output(path) as tmp:  # checked by check_output before any work
        if not cv2.imwrite(str(tmp), img[..., ::-1] if img.ndim == 3 else img):
            raise PhonedeblurError(f"{path}: could not write the image")


def run(args) -> int:
    dual = args.all_cameras or args.depth
    if dual:
        check_dual(args)
    check_output(args.output, inputs=(args.recording,), force=args.force, directory=args.all,
                 suffixes=None if args.all else IMAGE_SUFFIXES)
    if args.single_out:
        check_output(args.single_out, option="--single-out", inputs=(args.recording,), outputs=(args.output,),
                     force=args.force, suffixes=IMAGE_SUFFIXES)
    if args.video:
        from ..video import VIDEO_SUFFIXES

        if not args.all:
            raise PhonedeblurError("--video needs --all (a video of every frame); for one frame use -o")
        if args.blind or dual:
            raise PhonedeblurError("--video is only available with the gyro pipeline (not with --blind, "
                                   "--all-cameras or --depth)")
        check_output(args.video, option="--video", inputs=(args.recording,), outputs=(args.output, args.annotations),
                     force=args.force, suffixes=VIDEO_SUFFIXES)
    if args.annotations and args.blind:
        raise PhonedeblurError("--annotations draws the gyro pipeline's tile kernels; the blind path (--blind) "
                               "has none: drop one of the two")
    if args.annotations:
        check_output(args.annotations, option="--annotations", inputs=(args.recording,),
                     outputs=(args.output, args.single_out), force=args.force, suffixes=(".mcap",))
    if args.all:
        Path(args.output).mkdir(exist_ok=True)
    # a frames-only recording (no gyro topic) is read only for the paths that need no gyro
    session, report = read_session(args.recording, require_gyro=not (args.blind or args.fallback == "blind"))
    if not session.frames:
        raise PhonedeblurError(f"{args.recording}: no frames")
    lam_select, lam_why = _lambda_select(args.lam, session)
    config = PipelineConfig(helpers=args.helpers, sync_mode=args.sync, rectify=args.rectify, align_mode=args.alignment,
                            gamma=args.gamma, align_config=replace(AlignConfig(), detector=args.detector),
                            multi_frame=args.multi_frame,
                            lambda_select=lam_select, refine=RefineConfig() if args.refine_calibration else None)
    if args.blind:
        return run_blind(args, session, "requested", _write)
    if dual:
        return run_dual(args, session, report, _write)
    if args.fallback == "blind" and len(session.gyro) < 2:
        why = (f"the recording has {len(session.gyro)} gyro samples" if report.counts.get(TOPIC_GYRO)
               else f"the recording has no {TOPIC_GYRO} topic (frames only)")
        return run_blind(args, session, f"fallback: {why}", _write)
    results = []
    with Progress(TextColumn("{task.description:<14}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                  TimeElapsedColumn(), console=err_console, transient=True, disable=args.json) as bar:
        task = bar.add_task("sync", total=1)
        prefix = ""

        def show(stage, done, total):
            bar.update(task, description=f"{prefix}{stage}"[:40], completed=done, total=total)

        job = Job(progress=show)
        try:
            prepared = prepare(session, config, job)
        except (SyncError, GyroCoverageError) as e:
            if args.fallback != "blind":
                raise
            bar.stop()
            return run_blind(args, session, f"fallback: {e}", _write)
        if args.all:
            indices = list(range(len(session.frames)))
        else:
            indices = [choose_frame(session, index=args.frame,
                                    time_ns=None if args.time is None else int(round(args.time * 1e9)),
                                    sharpest=args.sharpest, prepared=prepared)]
        for n, idx in enumerate(indices):
            prefix = f"frame {n + 1}/{len(indices)}: "
            try:
                r = deblur_frame(session, idx, config, prepared=prepared, job=job)
            except PhonedeblurError as e:
                if not args.all or isinstance(e, Cancelled):
                    raise
                err_console.print(f"[yellow]frame {idx}: skipped: {e}[/]")
                continue
            out = str(Path(args.output) / f"frame_{r.sequence:06d}.png") if args.all else args.output
            _write(out, r.image)
            if args.single_out and not args.all:
                _write(args.single_out, r.single_image)
            results.append((out, r))
    if not results:
        raise PhonedeblurError("no frame could be deblurred")
    video = None
    if args.video:
        from ..video import write_video

        with atomic_output(args.video) as tmp:
            video = write_video(tmp, [r.image for _, r in results], [session.frames[r.frame_index].timestamp_ns
                                                                      for _, r in results])
        video = replace(video, path=str(args.video))
    if args.annotations:
        from ..foxglove_annotations import write_annotations

        with atomic_output(args.annotations) as tmp:
            write_annotations(tmp, session, [r for _, r in results])
    summary = [_summary(out, r) for out, r in results]
    if args.json:
        print_json({"frames": summary, "video": vars(video)} if video else summary if args.all else summary[0])
        return 0
    _print_summary(results, prepared, report, lam_why)
    if video:
        console.print(f"video     {video.path}: {video.frames} frames, {video.width}x{video.height}, "
                      f"{video.rate_hz:.2f} Hz nominal, {video.duration_s:.2f} s, {video.codec} crf {video.crf}"
                      + (f" (padded by {video.padded[0]} column(s), {video.padded[1]} row(s) to an even size)"
                         if any(video.padded) else ""))
    return 0


def _lambda_select(mode: str, session) -> tuple:
    """``(LambdaSelectConfig, why)`` where ``--lambda`` cross-validates λ (``cross``; ``auto``
    with frames decoded from a video, keeping the rule's λ where the score does not bound it),
    ``(None, None)`` for the noise rule."""
    video = video_source(session.metadata)
    if mode == "cross":
        return LambdaSelectConfig(), "--lambda cross"
    if mode == "auto" and video:
        return LambdaSelectConfig(at_edge="rule"), f"--lambda auto: frames decoded from the video {video}"
    return None, None


def _summary(out: str, r) -> dict:
    c = r.calibration
    return {"output": out, "frame_index": r.frame_index, "sequence": r.sequence,
            "calibration": c.as_dict(), "calibration_decision": r.prepared.decision if r.prepared else None,
            "sync": r.sync, "tiles": list(r.kernels.grid.shape),
            "blurriness_mean_px": float(r.kernels.blurriness.mean()),
            "helpers": [vars(h) for h in r.helpers], "timings_s": r.timings_s,
            "lambda_choice": r.lambda_choice.summary() if r.lambda_choice is not None else None,
            "refinement": r.refinement.summary() if r.refinement is not None else None}


def _print_summary(results, prepared, report, lam_why: str | None = None) -> None:
    out, r = results[-1]
    c = r.calibration
    console.print(f"calib     {prepared.how}: td {c.td_ns / 1e6:.2f} ms, focal {c.focal_px:.1f} px, "
                  f"readout {c.readout_ns / 1e6:.2f} ms ({prepared.reason})")
    if report.truncated:
        console.print("[yellow]the recording is truncated; frames before the cut were used[/]")
    for out, r in results[-5:]:
        ny, nx = r.kernels.grid.shape
        console.print(f"frame {r.frame_index} (seq {r.sequence}) → {out}: {ny}x{nx} tiles, mean blur "
                      f"{r.kernels.blurriness.mean():.1f} px, {len(r.helpers)} helper(s), "
                      f"{r.timings_s.get('total', 0):.2f} s")
    if len(results) > 5:
        console.print(f"... {len(results)} frames in all")
    if r.lambda_choice is None and lam_why:
        console.print(f"[yellow]λ         {lam_why}, but no usable helper frame: the noise rule's λ was used[/]")
    elif r.lambda_choice is not None:
        ch = r.lambda_choice
        edge = (f"the held-out score was still falling at ×{ch.minimum:g}, the edge of the factors tried "
                f"(×{min(ch.factors):g} … ×{max(ch.factors):g}), so it does not bound λ (wrong kernels? check the sync)")
        if ch.fallback:
            console.print(f"[yellow]λ         cross-validated on {ch.helpers} helper(s) ({lam_why}): {edge}; the noise "
                          f"rule's λ {ch.lam_rule:.0f} was used[/]")
        else:
            console.print(f"λ         cross-validated on {ch.helpers} helper(s) ({lam_why}): {ch.lam:.0f} = ×{ch.factor:.3g} "
                          f"the rule's {ch.lam_rule:.0f} (the held-out score's minimum ×{ch.minimum:g}, stepped "
                          f"{math.log2(ch.factor / ch.minimum):+g} octave)")
            if ch.at_edge:
                console.print(f"[yellow]λ         {edge}[/]")
    if r.refinement is not None:
        f = r.refinement
        m = f.moved
        moved = f"focal {m['focal_pct']:+.2f} %, td {m['td_ms']:+.2f} ms, readout {m['readout_ms']:+.2f} ms"
        assumed = f" (prior σ assumed for {', '.join(f.sigmas['assumed'])})" if f.sigmas.get("assumed") else ""
        if f.accepted:
            console.print(f"refine    used: {moved}; {f.reason}{assumed}")
        else:
            console.print(f"refine    not used ({f.reason}); the search found {moved}{assumed}")
    if r.helpers:
        t = Table("helper", "seq", "alignment", "inliers", "Δgyro px", "weight", "blur px", "used")
        for h in r.helpers:
            t.add_row(str(h.index), str(h.sequence), h.method, str(h.n_inliers), f"{h.gyro_disagreement_px:.2f}",
                      f"{h.weight_mean:.3f}", f"{h.blurriness_mean:.1f}", f"{h.used_fraction:.0%}")
        console.print(t)
    console.print("time      " + ", ".join(f"{k} {v:.2f} s" for k, v in r.timings_s.items()))
