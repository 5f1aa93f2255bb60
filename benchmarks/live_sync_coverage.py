"""Does the live sync's stated uncertainty cover its error? (issue 23)

For each seed a 150-frame (5 s at 30 fps) simulated session (160×120, the scenes below in
turn, true td drawn per seed) is replayed through the live pipeline with the sync hook
(:class:`phonedeblur.live.SyncHook`, the EKF of ``phonedeblur.sync``), exactly as
``phonedeblur replay`` / ``live`` run it. At the end, for td, focal and readout, the
error against the simulator's truth is divided by the stated one-sigma (``z``); printed:
per seed the estimate, σ, error and z; then over all initialised seeds the fraction with
``|z| ≤ 1`` and ``|z| ≤ 2`` (a calibrated Gaussian σ gives 68 % and 95 %) and the RMS of z
(1 when calibrated), for the one-sigmas as the sync states them (its covariance times the
residual variance factor, which shrinks them when the residuals are small) and as the
live hook states them (the factor applied only when it widens; ``SyncHook._honest_std``),
both from the same run. Seeds 0–11 were used to choose the rule; report on others.

Run: ``python benchmarks/live_sync_coverage.py [--seeds 12] [--first 0]``
(a few seconds per seed; noisy timings do not matter here).
"""

from __future__ import annotations

import argparse
import logging
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

from phonedeblur.live import LiveConfig, LivePipeline, SyncHook
from phonedeblur.recording import write_session
from phonedeblur.simulate import SimConfig, simulate_session
from phonedeblur.source import McapSource

SCENES = ("astronaut", "coffee", "checker", "chelsea")
PARAMS = (("td", "td_ms", "td_std_ms", lambda t: t.td_ns / 1e6),
          ("focal", "focal_px", "focal_std_px", lambda t: t.focal_px),
          ("readout", "readout_ms", "readout_std_ms", lambda t: t.readout_ns / 1e6))


def one(seed: int, tmp: Path) -> dict:
    rng = np.random.default_rng(1000 + seed)
    td_ns = int(rng.uniform(-40e6, 40e6))
    cfg = replace(SimConfig(), width=160, height=120, n_frames=150, focal_px=160.0, exposure_ns=10_000_000,
                  readout_ns=15_000_000, latent_frames=1, td_ns=td_ns)
    session, encoded = simulate_session(SCENES[seed % len(SCENES)], cfg, rng=seed)
    path = tmp / f"s{seed}.mcap"
    write_session(path, session, encoded_frames=encoded)
    hook = SyncHook()
    summary = LivePipeline(hooks=[hook], config=LiveConfig()).run(McapSource(path))
    out = hook.close(None)
    s = out.get("sync")
    row = {"seed": seed, "scene": SCENES[seed % len(SCENES)], "initialised": isinstance(s, dict)
           and s.get("n_updates", 0) > 0, "verdict": s.get("verdict") if isinstance(s, dict) else str(s),
           "frames": summary.frames}
    truth = session.truth.calibration
    if isinstance(s, dict):
        row["raw"] = {k: s.get(k) for k in ("residual_after_px", "median_after_px", "n_pairs", "n_updates",
                                            "variance_factor")}
        row["truth"] = {n: tv(truth) for n, _, _, tv in PARAMS}
    if row["initialised"]:
        # as the sync states it (P scaled by the variance factor, also when it shrinks) and
        # as the live hook states it now (the factor only when it widens)
        shrink = np.sqrt(min(1.0, s.get("variance_factor", 1.0)))
        for name, key, skey, tv in PARAMS:
            est, sd = s[key], s[skey]
            err = est - tv(truth)
            row[name] = (est, sd, err, err / sd if sd and np.isfinite(sd) and sd > 0 else float("nan"))
            row[name + "_before"] = err / (sd * shrink) if sd and np.isfinite(sd) and sd > 0 else float("nan")
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=12)
    ap.add_argument("--first", type=int, default=0)
    ap.add_argument("--json", help="also write the per-seed rows here")
    args = ap.parse_args()
    logging.disable(logging.WARNING)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in range(args.first, args.first + args.seeds):
            r = one(seed, Path(tmp))
            rows.append(r)
            line = f"seed {seed:3d} {r['scene']:9s} {r['verdict']:12s}"
            if r["initialised"]:
                line += "  " + "  ".join(f"{n} {e:8.3f}±{sd:.3f} err {err:+.3f} z {z:+5.1f}"
                                         for n, (e, sd, err, z) in ((n, r[n]) for n, *_ in PARAMS))
            print(line, flush=True)
    if args.json:
        import json

        Path(args.json).write_text(json.dumps(rows, indent=1, default=float))
    ok = [r for r in rows if r["initialised"]]
    print(f"\n{len(ok)} of {len(rows)} seeds initialised")
    for label, pick in (("stated by the sync (P·factor)", lambda r, n: r[n + "_before"]),
                        ("stated by live (P·max(1, factor))", lambda r, n: r[n][3])):
        print(label)
        for name, *_ in PARAMS:
            z = np.array([pick(r, name) for r in ok], float)
            z = z[np.isfinite(z)]
            if z.size:
                print(f"  {name:8s}: |z|<=1 {np.mean(np.abs(z) <= 1):5.0%}  |z|<=2 {np.mean(np.abs(z) <= 2):5.0%}  "
                      f"RMS z {np.sqrt(np.mean(z ** 2)):.2f}  (n={z.size}; calibrated: 68 %, 95 %, 1.0)")


if __name__ == "__main__":
    main()
