"""``phonedeblur calibrate``: sync recordings of one phone and save its calibration profile."""

from __future__ import annotations

from ..recording import read_session
from ..sync.config import SyncConfig
from ._common import add_force_flag, add_json_flag, atomic_output, check_output, console, number, print_json


def add_parser(sub) -> None:
    p = sub.add_parser("calibrate", help="sync recordings of one phone and save a device calibration profile",
                       description="Synchronise each recording (td, focal, readout, bias, axes), combine the "
                                   "ones with a good verdict into a device profile (JSON, docs/sync.md) for "
                                   "bursts too short to calibrate themselves: `phonedeblur sync BURST --profile "
                                   "P.json`.")
    p.add_argument("recordings", nargs="+", help="phonedeblur .mcap recordings of the same phone and video mode")
    p.add_argument("--save-profile", default=None, metavar="P.json", help="write the profile here")
    p.add_argument("--min-pairs", type=number(2, integer=True), default=SyncConfig.min_pairs,
                   help="fewest usable frame pairs per recording (default %(default)s)")
    add_force_flag(p)
    add_json_flag(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from ..sync import synchronise
    from ..sync.profile import profile_from_results, save_profile

    if args.save_profile:   # before any work: never over an input, nor over a profile without --force
        check_output(args.save_profile, option="--save-profile", inputs=args.recordings, force=args.force,
                     suffixes=(".json",))
    cfg = SyncConfig(min_pairs=args.min_pairs)
    sessions, results = [], []
    for path in args.recordings:
        s, _ = read_session(path)
        r = synchronise(s, cfg)
        sessions.append(s)
        results.append(r)
        if not args.json:
            c = r.calibration
            colour = {"good": "green", "weak_motion": "yellow", "failed": "red"}[r.verdict]
            console.print(f"{path}: [{colour}]{r.verdict}[/] td {c.td_ns / 1e6:.3f} ms, focal {c.focal_px:.2f} px, "
                          f"readout {c.readout_ns / 1e6:.3f} ms — {r.reason}", highlight=False)
    n_good = sum(r.verdict == "good" for r in results)
    out = {"recordings": [{"path": p, **r.summary()} for p, r in zip(args.recordings, results)],
           "good": n_good, "profile": None}
    if args.save_profile:
        prof = profile_from_results(sessions, results, args.recordings)
        with atomic_output(args.save_profile) as tmp:
            save_profile(tmp, prof)
        out["profile"] = prof.to_json()
        if not args.json:
            console.print(f"wrote {args.save_profile}: {prof.device_model} {prof.width}x{prof.height}, td "
                          f"{prof.td_ms:.3f} ± {prof.td_std_ms:.3f} ms, focal {prof.focal_px:.2f} ± "
                          f"{prof.focal_std_px:.2f} px, readout {prof.readout_ms:.3f} ± {prof.readout_std_ms:.3f} ms "
                          f"from {n_good} of {len(results)} recordings", highlight=False)
    if args.json:
        print_json(out)
    return 0 if n_good else 1
