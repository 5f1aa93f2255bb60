"""``phonedeblur rectify``: undo the rolling shutter of every frame of a recording."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

from ..errors import PhonedeblurError
from ..job import Job
from ..recording import read_session, write_session
from ..rolling_shutter import BACKENDS, rectify_session
from ._common import (add_force_flag, atomic_output, check_output, non_negative_int, number,
                      add_json_flag, console, err_console, print_json)


def add_parser(sub) -> None:
    p = sub.add_parser("rectify", help="undo the rolling shutter of a recording's frames",
                       description="Warp every frame from its per-row gyro poses to the pose of its "
                                   "centre row at mid-exposure (a global-shutter view), on the GPU "
                                   "(moderngl/EGL) or the CPU. Output: a recording (.mcap, frames with "
                                   "readout 0) or a directory of PNGs with their valid masks.")
    p.add_argument("recording", help="a phonedeblur .mcap recording")
    p.add_argument("-o", "--output", required=True,
                   help="out.mcap (a rectified recording) or a directory (frame_<seq>.png, "
                        "frame_<seq>_mask.png, index.json)")
    p.add_argument("--backend", choices=BACKENDS, default="auto", help="GL, CPU, or GL if available (default)")
    p.add_argument("--truth", action="store_true",
                   help="use the recording's ground-truth calibration and gyro (simulator recordings)")
    p.add_argument("--readout-ms", type=number(0, 10000), default=None, help="override the readout time to undo")
    p.add_argument("--frame", type=non_negative_int, action="append", default=None,
                   help="frame index to rectify (repeatable; default: all)")
    p.add_argument("--encoding", choices=("png", "jpeg"), default="png", help="image encoding in the .mcap")
    add_json_flag(p)
    add_force_flag(p)
    p.set_defaults(func=run)


def run(args) -> int:
    to_mcap = Path(args.output).suffix.lower() == ".mcap"
    out_path = check_output(args.output, inputs=(args.recording,), force=args.force, directory=not to_mcap)
    session, _report = read_session(args.recording)
    if not session.frames:
        raise PhonedeblurError(f"{args.recording}: no frames to rectify")
    calibration, gyro = session.calibration, session.gyro
    if args.truth:
        if session.truth is None or session.truth.gyro is None:
            raise PhonedeblurError(f"{args.recording}: --truth given but the recording has no ground truth")
        calibration, gyro = session.truth.calibration, session.truth.gyro
    if args.readout_ms is not None:
        from dataclasses import replace

        calibration = replace(calibration, readout_ns=int(round(args.readout_ms * 1e6)))
    if args.frame:
        bad = [i for i in args.frame if not 0 <= i < len(session.frames)]
        if bad:
            raise PhonedeblurError(f"{args.recording}: frame index {bad[0]} out of range "
                                   f"(0..{len(session.frames) - 1})")

    if not to_mcap:
        out_path.mkdir(exist_ok=True)

    total = len(args.frame) if args.frame else len(session.frames)
    with Progress(TextColumn("rectifying"), BarColumn(), MofNCompleteColumn(), console=err_console,
                  transient=True, disable=args.json) as bar:
        task = bar.add_task("rectify", total=total)
        rectified, report = rectify_session(
            session, calibration=calibration, gyro=gyro, backend=args.backend, frames=args.frame,
            job=Job(progress=lambda _stage, done, _total: bar.update(task, completed=done)))
    if not rectified.frames:
        raise PhonedeblurError(f"{args.recording}: no frame could be rectified: "
                               + "; ".join(f"{k}: {v}" for k, v in report.skipped.items()))
    index = []
    if to_mcap:
        with atomic_output(out_path) as tmp:
            write_session(tmp, rectified, encoding=args.encoding)
    for f in rectified.frames:
        mask = report.masks[f.sequence]
        entry = {"sequence": f.sequence, "timestamp_ns": f.timestamp_ns,
                 "reference_ns": f.mid_exposure_ns(), "valid_fraction": round(float(mask.mean()), 5)}
        if not to_mcap:
            name = f"frame_{f.sequence:06d}"
            img = f.image[..., ::-1] if f.image.ndim == 3 else f.image
            for fname, data in ((f"{name}.png", img), (f"{name}_mask.png", mask.astype("uint8") * 255)):
                if not cv2.imwrite(str(out_path / fname), data):
                    raise PhonedeblurError(f"{out_path / fname}: could not write the image")
            entry["image"], entry["mask"] = f"{name}.png", f"{name}_mask.png"
        index.append(entry)
    if not to_mcap:
        (out_path / "index.json").write_text(json.dumps(
            {"source": str(args.recording), "backend": report.backend, "readout_ns": report.readout_ns,
             "calibration": calibration.source, "frames": index}, indent=2) + "\n")
    summary = {"output": str(out_path), "backend": report.backend, "readout_ns": report.readout_ns,
               "calibration": calibration.source, "frames": len(rectified.frames),
               "skipped": report.skipped}
    if args.json:
        print_json(summary)
    else:
        console.print(f"wrote {out_path}: {len(rectified.frames)} frame(s) rectified on {report.backend} "
                      f"(readout {report.readout_ns / 1e6:.3f} ms, {calibration.source} calibration)"
                      + (f", {len(report.skipped)} skipped" if report.skipped else ""))
    return 0
