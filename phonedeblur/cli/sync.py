"""``phonedeblur sync``: estimate td, focal, readout and gyro bias of a recording."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from ..errors import PhonedeblurError
from ..provenance import mark
from ..recording import read_session, write_session
from ..sync import SyncConfig, synchronise
from ._common import atomic_output, check_output, number, add_json_flag, console, print_json
from ._progress import job_progress


def add_parser(sub) -> None:
    p = sub.add_parser("sync", help="synchronise gyro and camera: td, focal, readout, gyro bias",
                       description="Estimate the gyro-camera clock offset td (t_gyro = t_cam + td), focal "
                                   "length, rolling-shutter readout and gyro bias (and detect a wrong "
                                   "R_cam_imu) from feature tracks and the gyro; print them with "
                                   "uncertainties and a verdict; optionally write a new recording with the "
                                   "estimate as its calibration (never in place) and a plot.")
    p.add_argument("recording", help="a phonedeblur .mcap recording")
    p.add_argument("-o", "--output", default=None, help="write a copy with the estimated calibration here")
    p.add_argument("--plot", default=None, help="save gyro-predicted vs measured image motion (PNG)")
    p.add_argument("--search-ms", type=number(0, 60000, open_lo=True), default=SyncConfig.search_ms,
                   help="td search range ± (ms, default %(default)s)")
    p.add_argument("--axes", choices=("auto", "always", "never"), default="auto",
                   help="detect the IMU-camera axis mapping (default auto)")
    p.add_argument("--min-pairs", type=number(2, integer=True), default=SyncConfig.min_pairs,
                   help="fewest usable frame pairs to attempt a sync (default %(default)s; a short burst has "
                        "fewer: the uncertainties then decide the verdict)")
    p.add_argument("--fixed-readout", action="store_true", help="keep the recording's readout time")
    p.add_argument("--profile", default=None, metavar="P.json|DIR",
                   help="a device profile (phonedeblur calibrate --save-profile), or a folder of them from which "
                        "the one of this recording's device model and image size is picked: the starting point, "
                        "and what -o writes when this recording cannot be synced on its own (a short burst). "
                        "Default: the folder $PHONEDEBLUR_PROFILES or ~/.config/phonedeblur/profiles, if any")
    p.add_argument("--no-profile", action="store_true", help="do not look for a device profile")
    p.add_argument("--force", action="store_true",
                   help="write -o even when the verdict is not good, and over an existing file")
    add_json_flag(p)
    p.set_defaults(func=run)


def run(args) -> int:
    src = Path(args.recording)
    if args.output is not None:
        check_output(args.output, inputs=(src,), force=args.force, suffixes=(".mcap",))
    if args.plot:
        check_output(args.plot, option="--plot", inputs=(src, args.output), force=args.force, suffixes=(".png",))
    session, report = read_session(src)
    profiled, profile_note = None, ""
    if args.profile and not Path(args.profile).is_dir():
        from ..sync.profile import apply_profile, load_profile

        profiled = apply_profile(session, load_profile(args.profile), source=args.profile)
    elif not args.no_profile:
        from ..sync.profile import apply_profile, default_profile_dir, find_profile

        folder = Path(args.profile) if args.profile else default_profile_dir()
        if folder is not None:
            path, prof, notes = find_profile(session, folder)
            if prof is not None:
                args.profile = str(path)
                profiled = apply_profile(session, prof, source=str(path))
                profile_note = (f"profile {path} picked by the device metadata (model {session.device.model!r}, "
                                f"{session.camera.width}x{session.camera.height})")
            elif args.profile:   # a folder was named: say why none fits
                raise PhonedeblurError(f"--profile {folder}: no profile fits this recording (device model "
                                       f"{session.device.model!r}, {session.camera.width}x{session.camera.height}): "
                                       + ("; ".join(notes) or "the folder holds no .json profile"))
    if profiled is not None:
        session = profiled
    cfg = SyncConfig(search_ms=args.search_ms, detect_axes=args.axes, estimate_readout=not args.fixed_readout,
                     min_pairs=args.min_pairs)
    with job_progress(args, "tracking") as job:   # stderr, a terminal only; not with --json
        result = synchronise(session, cfg, job=job)
    written = None
    if args.output is not None and (result.verdict == "good" or args.force):
        device = dataclasses.replace(session.device, R_cam_imu=result.R_cam_imu)
        meta = dict(session.metadata)
        c = result.calibration
        how = f"phonedeblur sync, verdict {result.verdict}"
        mark(meta, "td", "estimated", f"{c.td_ns / 1e6:.3f} ms ({how})")
        mark(meta, "focal_px", "estimated", f"{c.focal_px:.2f} px ({how})")
        if not args.fixed_readout:
            mark(meta, "readout", "estimated", f"{c.readout_ns / 1e6:.3f} ms ({how})")
        mark(meta, "bias", "estimated", f"{[round(b, 5) for b in c.bias_rad_s]} rad/s ({how}"
                                        + ("" if result.bias_observable else f"; {result.bias_note}") + ")")
        if result.axes_detected:
            mark(meta, "R_cam_imu", "estimated", f"detected from image motion vs gyro ({how})")
        new = dataclasses.replace(session, calibration=result.calibration, device=device, metadata=meta,
                                  camera=session.camera.with_focal(result.calibration.focal_px))
        with atomic_output(args.output) as tmp:
            write_session(tmp, new)
        written = args.output
    elif args.output is not None and profiled is not None:
        with atomic_output(args.output) as tmp:
            write_session(tmp, profiled)
        written = args.output
    if args.plot:
        from ..sync.plot import plot_sync

        plot_sync(session, result, args.plot)
    summary = result.summary()
    summary.update({"recording": str(src), "written": written, "plot": args.plot, "profile": args.profile,
                    "profile_note": profile_note,
                    "nominal": session.calibration.as_dict(),
                    "truth": None})
    if session.truth is not None:
        t = session.truth.calibration
        summary["truth"] = t.as_dict()
    if args.json:
        print_json(summary)
    else:
        s = summary
        colour = {"good": "green", "weak_motion": "yellow", "failed": "red"}[result.verdict]
        console.print(f"[bold]{src}[/]: [{colour}]{result.verdict}[/] — {result.reason}")
        if profile_note:
            console.print(profile_note)
        console.print(f"td       {s['td_ms']:9.3f} ± {s['td_std_ms']:.3f} ms   (t_gyro = t_cam + td)")
        console.print(f"focal    {s['focal_px']:9.2f} ± {s['focal_std_px']:.2f} px")
        console.print(f"readout  {s['readout_ms']:9.3f} ± {s['readout_std_ms']:.3f} ms")
        bs = s["bias_std_rad_s"] or [float("nan")] * 3
        console.print("bias     " + ", ".join(f"{b:+.5f} ± {e:.5f}" for b, e in zip(s["bias_rad_s"], bs)) + " rad/s")
        console.print(f"R_cam_imu {s['R_cam_imu']}" + ("  [yellow](detected: differs from the recording)[/]"
                                                       if s["axes_detected"] else ""))
        console.print(f"transfer RMS  nominal {s['residual_before_px']:.3f} px → estimated "
                      f"{s['residual_after_px']:.3f} px  ({s['n_pairs']} frame pairs)")
        console.print(f"exposure {s['exposure_ms']:.3g} ms ({s['exposure_note']})")
        cp = s.get("coplanar") or {}
        if s.get("method") == "coplanarity":
            console.print("method   coplanarity refinement (translation-tolerant; the rotation-only EKF had failed: "
                          f"{cp.get('ekf_verdict', '?')})")
        elif cp.get("verdict"):
            console.print(f"method   rotation-only EKF (the coplanarity refinement tried after it: {cp['verdict']})")
        cv = s["cross_validation"]
        if cv.get("td_ms"):
            tds, fs = cv["td_ms"], cv["focal_px"]
            what = "Sampson distance" if cv.get("method") == "coplanarity" else "transfer"
            console.print(f"cross-validation  {cv['blocks']} blocks: td {min(tds):.2f}…{max(tds):.2f} ms, focal "
                          f"{min(fs):.1f}…{max(fs):.1f} px; held-out {what} median {cv['heldout_median_px']:.3f} px "
                          f"(in-sample {cv['insample_median_px']:.3f}, nominal {cv['nominal_median_px']:.3f} px)")
            console.print(f"bias     {s['bias_note']}")
        elif cv.get("skipped"):
            console.print(f"cross-validation  skipped: {cv['skipped']}")
        console.print(f"coverage {s['coverage']}")
        for a in s["assumptions"]:
            console.print(f"[yellow]assumed:[/] {a}")
        if s["truth"]:
            t = s["truth"]
            console.print(f"truth    td {t['td_ms']:.3f} ms, focal {t['focal_px']:.2f} px, readout "
                          f"{t['readout_ms']:.3f} ms, bias {[round(b, 5) for b in t['bias_rad_s']]}")
        if written and profiled is not None and result.verdict != "good":
            console.print(f"wrote {written} with the calibration of the profile {args.profile} "
                          f"(this recording: {result.verdict})")
        elif written:
            console.print(f"wrote {written} with the estimated calibration")
        elif args.output:
            console.print(f"[yellow]not written: verdict {result.verdict} (use --force to write anyway)[/]")
        if args.plot:
            console.print(f"plot saved to {args.plot}")
    if profiled is not None and written:
        return 0
    return 0 if result.verdict != "failed" else 1
