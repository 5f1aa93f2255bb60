"""Dual-lens deblurring (issue #20): seed 000's ablation on the dual-lens simulator.

    python benchmarks/bench_dual.py [--sessions 20] [--first 0] [--csv out.csv] [--single]
    python benchmarks/bench_dual.py --blind [--sessions 20] [--first 0]

Each session is :func:`phonedeblur.dual.simulate.varied_config` of its index (a scene with
2–3 layers at 1–8 m before a background at 8–15 m, the tele 1–2 cm from the wide, the
pivot 5–15 cm behind the wide lens and up to 3 cm off axis) rendered by
:func:`~phonedeblur.dual.simulate.simulate_dual_session` (26 mm-eq wide 384×288, 20 ms;
77 mm-eq tele 320×240, 50 ms; hard shake). The pair deblurred is frame 1 of each lens, with
the recording's (true) calibration and the measured, noisy gyro. The pipeline assumes
its default pivot (10 cm behind the wide lens), not the session's.

Columns, as in seed 000's table (image PSNR is the mean over the two views, interior:
16 px border; depth PSNR is the tele view's inverse depth scaled by the nearest true
depth, :func:`phonedeblur.dual.deblur.depth_psnr`):

* ``blurred``: the observed pair, depth from it by the same matcher;
* ``noprior``/``noprior+cor``: each lens referred to its own mid-exposure (no dual-lens
  prior), pure-rotation / depth-variant kernels;
* ``prior``/``prior+cor``: both at the main frame's pose;
* ``+own``: the default pipeline: prior + COR, then each view helped by two neighbouring
  frames of its own lens (seed 001's multi-frame penalty; depth is prior+cor's);
* ``+wide``: ``+own``, and the tele with the wide's *blurred observation* as a joint data
  term in the tele's frame too (``DualConfig(joint=True)``: the wide's own kernels in tele
  pixels, low-passed to the band its model holds; the wide view is ``+own``'s);
* ``+help``: helped by those and by the other view's deblurred estimate
  (``DualConfig(helpers=True)``, seed 001's penalty).

And the tele alone against the tele with the wide's help: ``+wide`` − ``+own`` (both with
the tele's own neighbours), ``+help`` − ``+own``, and with ``--single`` the single tele
frame (``prior+cor``) against the same with the wide's joint term (no neighbours).
Targets (issue #20): image ≥ +6.5 dB and depth ≥ +2.2 dB over ``blurred`` (ours with the
gyro: the default pipeline, ``+own``), tele with help ≥ tele alone + 1 dB (``+help`` −
``+own`` on the tele). Timings are not measured here (quality only).

``--blind``: the same sessions without the gyro (:func:`phonedeblur.dual.blind.blind_pair`:
each lens's MDF estimated blind, then the dual-lens prior on the latents' poses or not).
Columns ``blurred`` / ``blind`` (no prior) / ``blind+prior``; image PSNR after undoing a
global translation (:func:`phonedeblur.blind.compare.aligned_psnr`: a blind latent is at
its own pose; the blurred pair is scored the same way), depth PSNR as above (not aligned:
the prior's whole point is the relative pose).
"""

from __future__ import annotations

import argparse
import csv
import os
import time
from types import SimpleNamespace

import numpy as np

from phonedeblur.blind.compare import aligned_psnr
from phonedeblur.dual.blind import BlindDualConfig, blind_pair
from phonedeblur.dual.deblur import DualConfig, blurred_pair, deblur_pair, depth_psnr
from phonedeblur.dual.simulate import simulate_dual_session, varied_config
from phonedeblur.metrics import psnr

BORDER = 16
FRAME = 1
COLUMNS = ("blurred", "noprior", "noprior+cor", "prior", "prior+cor", "+own", "+wide", "+help")


def score(images: dict, inverse_depth: dict, session) -> tuple[float, float, float, float]:
    """(wide PSNR, tele PSNR, mean image PSNR, tele depth PSNR), dB."""
    tele = session.cameras[0]
    w = psnr(images["main"], session.truth.latent[FRAME], border_px=BORDER)
    t = psnr(images[tele.name], tele.truth_latent[FRAME], border_px=BORDER)
    d = depth_psnr(inverse_depth[tele.name], tele.truth_depth_m[FRAME], border_px=BORDER)
    return w, t, 0.5 * (w + t), d


def run_session(index: int, single: bool = False) -> dict:
    scene, cfg = varied_config(index)
    session, _ = simulate_dual_session(scene, cfg, rng=index)
    row = {"session": index, "scene": scene, "pivot_m": [round(v, 3) for v in cfg.pivot_m],
           "baseline_m": round(cfg.tele.position_m[0], 4)}
    b = blurred_pair(session, FRAME)
    row["blurred"] = score(b.images, b.inverse_depth, session)
    t0 = time.perf_counter()
    nop = deblur_pair(session, FRAME, DualConfig(prior=False, helpers=False, neighbours=0))
    full = deblur_pair(session, FRAME, DualConfig(helpers=True, joint=True))
    row["seconds"] = time.perf_counter() - t0
    for col, res, stage in (("noprior", nop, "rotation"), ("noprior+cor", nop, "cor"), ("prior", full, "rotation"),
                            ("prior+cor", full, "cor"), ("+own", full, "neighbours"), ("+wide", full, "joint"),
                            ("+help", full, "helpers")):
        images, rho = res.stages[stage]
        row[col] = score(images, rho, session)
    if single:
        one = deblur_pair(session, FRAME, DualConfig(neighbours=0, joint=True))
        row["single"] = score(*one.stages["cor"], session)
        row["single+wide"] = score(*one.stages["joint"], session)
    return row


def score_aligned(images: dict, inverse_depth: dict, session) -> tuple[float, float, float, float]:
    """As :func:`score`, image PSNRs after undoing a global translation."""
    tele = session.cameras[0]
    w = aligned_psnr(images["main"], session.truth.latent[FRAME], border_px=BORDER)[0]
    t = aligned_psnr(images[tele.name], tele.truth_latent[FRAME], border_px=BORDER)[0]
    d = depth_psnr(inverse_depth[tele.name], tele.truth_depth_m[FRAME], border_px=BORDER)
    return w, t, 0.5 * (w + t), d


BLIND_COLUMNS = ("blurred", "blind", "blind+prior")


def run_blind(index: int, cache: str | None = None) -> dict:
    scene, cfg = varied_config(index)
    session, _ = simulate_dual_session(scene, cfg, rng=index)
    row = {"session": index, "scene": scene}
    b = blurred_pair(session, FRAME)
    row["blurred"] = score_aligned(b.images, b.inverse_depth, session)
    estimates = {}
    path = None if cache is None else os.path.join(cache, f"blind_{index}.npz")
    if path is not None and os.path.exists(path):
        with np.load(path) as z:
            estimates = {n: SimpleNamespace(latent=z[n], timings_s={"total": float(z[n + "_seconds"])})
                         for n in ("main", session.cameras[0].name)}
    t0 = time.perf_counter()
    r = blind_pair(session, FRAME, BlindDualConfig(), estimates=estimates)
    row["seconds"] = time.perf_counter() - t0
    if path is not None and not os.path.exists(path):
        os.makedirs(cache, exist_ok=True)
        np.savez(path, **{n: e.latent for n, e in estimates.items()},
                 **{n + "_seconds": e.timings_s.get("total", float("nan")) for n, e in estimates.items()})
    row["blind"] = score_aligned(*r.stages["blind"], session)
    row["blind+prior"] = score_aligned(*r.stages["prior"], session)
    row["correction"] = r.info["pose_correction"]["shift_px"]
    return row


def main_blind(args) -> int:
    rows = []
    for i in range(args.first, args.first + args.sessions):
        row = run_blind(i, args.cache)
        rows.append(row)
        print(f"session {i:3d} {row['scene']:>20s}  " + "  ".join(f"{c} {row[c][2]:.2f}/{row[c][3]:.2f}"
                                                               for c in BLIND_COLUMNS)
              + f"  tele pose corrected by {np.round(row['correction'], 2).tolist()} px  ({row['seconds']:.0f} s)",
              flush=True)
    print(f"\n{len(rows)} sessions, blind (no gyro); image = mean aligned PSNR of the two views, depth = tele "
          f"inverse-depth PSNR, dB:")
    print(f"{'':8s}" + "".join(f"{c:>13s}" for c in BLIND_COLUMNS))
    for k, name in ((2, "image"), (3, "depth"), (0, "wide"), (1, "tele")):
        print(f"{name:8s}" + "".join(f"{np.mean([r[c][k] for r in rows]):13.2f}" for c in BLIND_COLUMNS))
    dp = np.array([r["blind+prior"][3] - r["blind"][3] for r in rows])
    dn = np.array([r["blind"][3] - r["blurred"][3] for r in rows])
    print(f"\nthe prior's effect on depth (blind+prior - blind): {dp.mean():+.2f} dB (min {dp.min():+.2f}, "
          f"max {dp.max():+.2f}; better on {int((dp > 0).sum())}/{len(rows)}); blind without the prior vs blurred: "
          f"{dn.mean():+.2f} dB")
    if args.csv:
        with open(args.csv, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["session", "scene"] + [f"{c}_{m}" for c in BLIND_COLUMNS for m in ("wide", "tele", "image", "depth")])
            for r in rows:
                w.writerow([r["session"], r["scene"]] + [f"{v:.3f}" for c in BLIND_COLUMNS for v in r[c]])
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sessions", type=int, default=20)
    ap.add_argument("--first", type=int, default=0, help="index of the first session")
    ap.add_argument("--csv", help="also write one row per session here")
    ap.add_argument("--single", action="store_true",
                    help="also the single tele frame with and without the wide's joint term (no neighbours)")
    ap.add_argument("--blind", action="store_true", help="the blind (no gyro) ablation instead")
    ap.add_argument("--cache", help="with --blind: keep each session's blind latents here (reused when present)")
    args = ap.parse_args(argv)
    if args.blind:
        return main_blind(args)
    rows = []
    for i in range(args.first, args.first + args.sessions):
        row = run_session(i, args.single)
        rows.append(row)
        print(f"session {i:3d} {row['scene']:>20s} pivot {row['pivot_m']} b {row['baseline_m']} m  "
              + "  ".join(f"{c} {row[c][2]:.2f}/{row[c][3]:.2f}" for c in COLUMNS)
              + f"  tele {row['+own'][1]:.2f}->+wide {row['+wide'][1]:.2f} / +help {row['+help'][1]:.2f}"
              + (f"  single tele {row['single'][1]:.2f}->{row['single+wide'][1]:.2f}" if args.single else "")
              + f"  ({row['seconds']:.0f} s)", flush=True)
    print(f"\n{len(rows)} sessions (image = mean PSNR of the two views; depth = tele inverse-depth PSNR), dB:")
    print(f"{'':8s}" + "".join(f"{c:>13s}" for c in COLUMNS))
    for k, name in ((2, "image"), (3, "depth"), (0, "wide"), (1, "tele")):
        print(f"{name:8s}" + "".join(f"{np.mean([r[c][k] for r in rows]):13.2f}" for c in COLUMNS))
    gain_img = np.array([r["+own"][2] - r["blurred"][2] for r in rows])
    gain_dep = np.array([r["+own"][3] - r["blurred"][3] for r in rows])
    gain_tele = np.array([r["+help"][1] - r["+own"][1] for r in rows])
    gain_wide = np.array([r["+wide"][1] - r["+own"][1] for r in rows])
    prior_dep = np.array([r["prior+cor"][3] - r["noprior+cor"][3] for r in rows])
    print(f"\nthe default pipeline (+own) over blurred: image {gain_img.mean():+.2f} dB (min {gain_img.min():+.2f}; target >= +6.5: "
          f"{'met' if gain_img.mean() >= 6.5 else 'NOT met'}), depth {gain_dep.mean():+.2f} dB (min {gain_dep.min():+.2f}; "
          f"target >= +2.2: {'met' if gain_dep.mean() >= 2.2 else 'NOT met'})")
    for label, g in (("the wide's joint data term (+wide - +own)", gain_wide),
                     ("the wide's deblurred estimate as helper (+help - +own)", gain_tele)):
        print(f"tele with {label}, both with the tele's own neighbours: {g.mean():+.2f} dB (min {g.min():+.2f}, "
              f"max {g.max():+.2f}; target >= +1: {'met' if g.mean() >= 1.0 else 'NOT met'})")
    if args.single:
        g = np.array([r["single+wide"][1] - r["single"][1] for r in rows])
        print(f"single tele frame with the wide's joint term - alone (no neighbours): {g.mean():+.2f} dB "
              f"(min {g.min():+.2f}, max {g.max():+.2f}; target >= +1: {'met' if g.mean() >= 1.0 else 'NOT met'})")
    print(f"the prior's effect on depth (prior+cor - noprior+cor): {prior_dep.mean():+.2f} dB")
    if args.csv:
        with open(args.csv, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["session", "scene", "pivot_m", "baseline_m"]
                       + [f"{c}_{m}" for c in COLUMNS + (("single", "single+wide") if args.single else ())
                          for m in ("wide", "tele", "image", "depth")])
            for r in rows:
                w.writerow([r["session"], r["scene"], r["pivot_m"], r["baseline_m"]]
                           + [f"{v:.3f}" for c in COLUMNS + (("single", "single+wide") if args.single else ())
                              for v in r[c]])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
