"""The blind branch of ``phonedeblur deblur`` (``--blind``, ``--fallback blind``): no gyro."""

from __future__ import annotations

from pathlib import Path

from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from ..blind import BlindConfig, deblur_frame_blind
from ..errors import PhonedeblurError
from ..job import Job
from ._common import console, err_console, print_json

FALLBACKS = ("none", "blind")


def add_arguments(p) -> None:
    p.add_argument("--blind", action="store_true",
                   help="deblur without the gyro: per-block camera-motion densities estimated from the image "
                        "alone (seed 000's rolling-shutter method; slower, less reliable than the gyro)")
    p.add_argument("--fallback", choices=FALLBACKS, default="none",
                   help="when the recording has no gyro, the sync refuses or the gyro misses the frame: "
                        "blind (deblur blind instead) or none (refuse, the default)")
    p.add_argument("--max-blur", type=float, default=BlindConfig().max_blur_px,
                   help="blind: largest motion (pixels, blur plus rolling-shutter drift) the pose grid holds")


def run_blind(args, session, reason: str, write) -> int:
    """Deblur the chosen frame (or every frame with ``--all``) blind and report it."""
    if args.sharpest:
        raise PhonedeblurError("--sharpest needs the gyro; with --blind choose a frame with --frame or --time")
    config = BlindConfig(max_blur_px=args.max_blur, gamma=args.gamma)
    if getattr(args, "annotations", None):
        err_console.print(f"[yellow]--annotations {args.annotations}: not written: the blind path ({reason}) has no "
                          f"tile kernels to draw[/]")
    n = len(session.frames)
    if args.all:
        indices = list(range(n))
    elif args.time is not None:
        import numpy as np
        mids = np.array([f.mid_exposure_ns() for f in session.frames])
        indices = [int(np.argmin(np.abs(mids - int(round(args.time * 1e9)))))]
    else:
        indices = [n // 2 if args.frame is None else args.frame]
    out_rows = []
    with Progress(TextColumn("{task.description:<24}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                  TimeElapsedColumn(), console=err_console, transient=True, disable=args.json) as bar:
        task = bar.add_task("blind", total=None)
        prefix = ""

        def show(stage, done, total):
            bar.update(task, description=f"{prefix}{stage}"[:40], completed=done, total=total or None)

        job = Job(progress=show)
        for k, idx in enumerate(indices):
            if not args.json:
                err_console.print(f"blind deblurring frame {idx} ({reason})")
            prefix = f"frame {k + 1}/{len(indices)}: " if len(indices) > 1 else ""
            r = deblur_frame_blind(session, idx, config, job=job)
            f = session.frames[idx % n]
            out = str(Path(args.output) / f"frame_{f.sequence:06d}.png") if args.all else args.output
            write(out, r.image)
            out_rows.append({"output": out, "frame_index": idx % n, "sequence": f.sequence, "method": "blind",
                             "reason": reason, "blocks": int(r.mdf.n_blocks), "tiles": list(r.grid.shape),
                             "assumed": r.assumed, "timings_s": r.timings_s})
    if args.json:
        print_json(out_rows if args.all else out_rows[0])
        return 0
    for row in out_rows[-5:]:
        console.print(f"frame {row['frame_index']} (seq {row['sequence']}) → {row['output']}: blind, "
                      f"{row['blocks']} block(s), {row['timings_s']['total']:.2f} s ({reason})")
    console.print("assumed   " + "; ".join(f"{k} {v}" for k, v in out_rows[-1]["assumed"].items()))
    return 0
