"""``phonedeblur kernels``: the blur kernels of a frame, as a figure and/or a NumPy dump."""

from __future__ import annotations

from pathlib import Path

from ._common import add_json_flag, console, print_json


def add_parser(sub) -> None:
    p = sub.add_parser(
        "kernels", help="plot or dump the per-tile blur kernels of a frame (from the gyro)",
        description="Compute the per-tile blur kernels of one frame from the gyro and the recording's "
                    "calibration (run `phonedeblur sync REC -o REC2` first to use an estimated one), and write "
                    "them as a figure over the frame (--plot) and/or as arrays (--dump .npz). Kernels follow "
                    "docs/kernels.md: float32, odd size, sum 1, offsets observed minus latent in pixels.")
    p.add_argument("recording", help="a phonedeblur .mcap recording")
    p.add_argument("--frame", type=int, default=None, help="frame index (default: the middle frame)")
    p.add_argument("--calibration", choices=["recording", "truth"], default="recording",
                   help="recording: the file's calibration (nominal or a stored sync estimate); truth: the "
                        "simulator's true calibration and noise-free gyro")
    p.add_argument("--plot", default=None, help="write the kernel-grid figure here (.png, .pdf, .svg)")
    p.add_argument("--true-scale", action="store_true",
                   help="draw kernels at their real size in image pixels instead of magnified")
    p.add_argument("--dump", default=None,
                   help="write the kernels to this .npz: kernel_I_J arrays, blurriness, spread_px, centres_uv, "
                        "row_edges, col_edges, t_ref_ns, frame_index, sequence")
    add_json_flag(p)
    p.set_defaults(func=run)


def _check_output(path: str | None, suffixes: tuple[str, ...], what: str) -> None:
    from ..errors import ValidationError

    if path is None:
        return
    p = Path(path)
    if p.suffix.lower() not in suffixes:
        raise ValidationError(f"{what} {path}: extension must be one of {', '.join(suffixes)}")
    if not p.parent.is_dir():
        raise ValidationError(f"{what} {path}: folder {p.parent} does not exist")


def run(args) -> int:
    import numpy as np

    from ..errors import ValidationError
    from ..kernels import frame_kernels
    from ..motion import orientation_track
    from ..plots import plot_kernel_grid
    from ..recording import read_session

    _check_output(args.plot, (".png", ".pdf", ".svg"), "--plot")
    _check_output(args.dump, (".npz",), "--dump")
    session, _ = read_session(args.recording)
    n = len(session.frames)
    idx = n // 2 if args.frame is None else args.frame
    if not 0 <= idx < n:
        raise ValidationError(f"--frame {idx}: out of range (0..{n - 1})")
    frame = session.frames[idx]
    if args.calibration == "truth":
        truth = session.truth
        if truth is None or truth.gyro is None:
            raise ValidationError(f"{args.recording}: no ground truth (only simulated recordings have it)")
        cal = truth.calibration
        track = orientation_track(truth.gyro, cal, session.device.R_cam_imu)
        tk = frame_kernels(track, frame, cal, session.camera_for(cal).K)
    else:
        cal = session.calibration
        tk = frame_kernels(session, idx, cal)
    ny, nx = tk.grid.shape
    t0 = session.frames[0].timestamp_ns
    summary = {"recording": args.recording, "frame_index": idx, "sequence": frame.sequence,
               "calibration": cal.source, "tiles": [ny, nx],
               "t_ref_s_after_first_frame": (tk.t_ref_ns - t0) * 1e-9,
               "blurriness_px": {"min": float(tk.blurriness.min()), "max": float(tk.blurriness.max()),
                                 "mean": float(tk.blurriness.mean())},
               "spread_px": {"min": float(tk.spread_px.min()), "max": float(tk.spread_px.max())},
               "kernel_sizes": sorted({tuple(int(s) for s in k.shape) for row in tk.kernels for k in row})}
    if args.plot:
        title = (f"blur kernels of frame {idx} (sequence {frame.sequence}), {cal.source} calibration: {ny}×{nx} "
                 f"tiles, t_ref {summary['t_ref_s_after_first_frame']:.4f} s after the first frame")
        fig = plot_kernel_grid(frame.image, tk, true_scale=args.true_scale, title=title)
        fig.savefig(args.plot, dpi=120)
        summary["plot"] = args.plot
    if args.dump:
        arrays = {f"kernel_{i}_{j}": np.asarray(tk.kernels[i][j]) for i in range(ny) for j in range(nx)}
        np.savez_compressed(args.dump, blurriness=tk.blurriness, spread_px=tk.spread_px,
                            centres_uv=tk.centres_uv, row_edges=np.asarray(tk.grid.row_edges),
                            col_edges=np.asarray(tk.grid.col_edges), t_ref_ns=np.int64(tk.t_ref_ns),
                            frame_index=np.int64(idx), sequence=np.int64(frame.sequence), **arrays)
        summary["dump"] = args.dump
    if args.json:
        print_json(summary)
    else:
        b = summary["blurriness_px"]
        console.print(f"frame {idx} (sequence {frame.sequence}): {ny}×{nx} tiles, kernels "
                      f"{', '.join('x'.join(map(str, s)) for s in summary['kernel_sizes'])} px, blurriness "
                      f"{b['min']:.1f}–{b['max']:.1f} px (1/Σk²), {cal.source} calibration")
        for key in ("plot", "dump"):
            if key in summary:
                console.print(f"wrote {summary[key]}")
    return 0
