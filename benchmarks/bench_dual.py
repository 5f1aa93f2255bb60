"""Dual-lens deblurring (issue #20): seed 000's ablation on the dual-lens simulator.

    python benchmarks/bench_dual.py [--sessions 20] [--first 0] [--csv out.csv]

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
* ``+help``: helped by those and by the other view (``DualConfig(helpers=True)``).

And the tele alone (``+own``) against the tele with the wide's help too (``+help``).
Targets (issue #20): image ≥ +6.5 dB and depth ≥ +2.2 dB over ``blurred`` (ours with the
gyro: the default pipeline, ``+own``), tele with help ≥ tele alone + 1 dB (``+help`` −
``+own`` on the tele). Timings are not measured here (quality only).
"""

from __future__ import annotations

import argparse
import csv
import time

import numpy as np

from phonedeblur.dual.deblur import DualConfig, blurred_pair, deblur_pair, depth_psnr
from phonedeblur.dual.simulate import simulate_dual_session, varied_config
from phonedeblur.metrics import psnr

BORDER = 16
FRAME = 1
COLUMNS = ("blurred", "noprior", "noprior+cor", "prior", "prior+cor", "+own", "+help")


def score(images: dict, inverse_depth: dict, session) -> tuple[float, float, float, float]:
    """(wide PSNR, tele PSNR, mean image PSNR, tele depth PSNR), dB."""
    tele = session.cameras[0]
    w = psnr(images["main"], session.truth.latent[FRAME], border_px=BORDER)
    t = psnr(images[tele.name], tele.truth_latent[FRAME], border_px=BORDER)
    d = depth_psnr(inverse_depth[tele.name], tele.truth_depth_m[FRAME], border_px=BORDER)
    return w, t, 0.5 * (w + t), d


def run_session(index: int) -> dict:
    scene, cfg = varied_config(index)
    session, _ = simulate_dual_session(scene, cfg, rng=index)
    row = {"session": index, "scene": scene, "pivot_m": [round(v, 3) for v in cfg.pivot_m],
           "baseline_m": round(cfg.tele.position_m[0], 4)}
    b = blurred_pair(session, FRAME)
    row["blurred"] = score(b.images, b.inverse_depth, session)
    t0 = time.perf_counter()
    nop = deblur_pair(session, FRAME, DualConfig(prior=False, helpers=False, neighbours=0))
    full = deblur_pair(session, FRAME, DualConfig(helpers=True))      # its "neighbours" stage is the default
    row["seconds"] = time.perf_counter() - t0
    for col, res, stage in (("noprior", nop, "rotation"), ("noprior+cor", nop, "cor"), ("prior", full, "rotation"),
                            ("prior+cor", full, "cor"), ("+own", full, "neighbours"), ("+help", full, "helpers")):
        images, rho = res.stages[stage]
        row[col] = score(images, rho, session)
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sessions", type=int, default=20)
    ap.add_argument("--first", type=int, default=0, help="index of the first session")
    ap.add_argument("--csv", help="also write one row per session here")
    args = ap.parse_args(argv)
    rows = []
    for i in range(args.first, args.first + args.sessions):
        row = run_session(i)
        rows.append(row)
        print(f"session {i:3d} {row['scene']:>20s} pivot {row['pivot_m']} b {row['baseline_m']} m  "
              + "  ".join(f"{c} {row[c][2]:.2f}/{row[c][3]:.2f}" for c in COLUMNS)
              + f"  tele {row['+own'][1]:.2f}->{row['+help'][1]:.2f}  ({row['seconds']:.0f} s)", flush=True)
    print(f"\n{len(rows)} sessions (image = mean PSNR of the two views; depth = tele inverse-depth PSNR), dB:")
    print(f"{'':8s}" + "".join(f"{c:>13s}" for c in COLUMNS))
    for k, name in ((2, "image"), (3, "depth"), (0, "wide"), (1, "tele")):
        print(f"{name:8s}" + "".join(f"{np.mean([r[c][k] for r in rows]):13.2f}" for c in COLUMNS))
    gain_img = np.array([r["+own"][2] - r["blurred"][2] for r in rows])
    gain_dep = np.array([r["+own"][3] - r["blurred"][3] for r in rows])
    gain_tele = np.array([r["+help"][1] - r["+own"][1] for r in rows])
    prior_dep = np.array([r["prior+cor"][3] - r["noprior+cor"][3] for r in rows])
    print(f"\nthe default pipeline (+own) over blurred: image {gain_img.mean():+.2f} dB (min {gain_img.min():+.2f}; target >= +6.5: "
          f"{'met' if gain_img.mean() >= 6.5 else 'NOT met'}), depth {gain_dep.mean():+.2f} dB (min {gain_dep.min():+.2f}; "
          f"target >= +2.2: {'met' if gain_dep.mean() >= 2.2 else 'NOT met'})")
    print(f"tele with the wide's help - tele alone (both with the tele's own neighbours): {gain_tele.mean():+.2f} dB (min {gain_tele.min():+.2f}, "
          f"max {gain_tele.max():+.2f}; target >= +1: {'met' if gain_tele.mean() >= 1.0 else 'NOT met'})")
    print(f"the prior's effect on depth (prior+cor - noprior+cor): {prior_dep.mean():+.2f} dB")
    if args.csv:
        with open(args.csv, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["session", "scene", "pivot_m", "baseline_m"]
                       + [f"{c}_{m}" for c in COLUMNS for m in ("wide", "tele", "image", "depth")])
            for r in rows:
                w.writerow([r["session"], r["scene"], r["pivot_m"], r["baseline_m"]]
                           + [f"{v:.3f}" for c in COLUMNS for v in r[c]])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
