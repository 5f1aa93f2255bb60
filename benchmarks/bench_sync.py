"""Sync benchmarks: accuracy over seeded synthetic sessions, throughput, real recordings.

    python benchmarks/bench_sync.py table [--seeds 10] [--seconds 10]
    python benchmarks/bench_sync.py throughput [--seconds 10]
    python benchmarks/bench_sync.py live [--seconds 10]
    python benchmarks/bench_sync.py real
    python benchmarks/bench_sync.py realistic [--seeds 50] [--seconds 2.5] [--coplanar auto|off]
    python benchmarks/bench_sync.py segments [--data DIR] [--coplanar auto|off]
    python benchmarks/bench_sync.py burst [--seeds 6]
    python benchmarks/bench_sync.py centroid [--seeds 8] [--size 480x320] [--levels 0,1]
    python benchmarks/bench_sync.py levels [--seeds 8] [--size 480x320] [--levels 1,0]
    python benchmarks/bench_sync.py coplanar [--seeds 14] [--first 1000] [--kinds walking,close] [--ppd 1,1000]

``table``: sessions from the simulator (480x320, 30 fps, exposure 5–10 ms) with true td
uniform in [-80, 80] ms, focal 400 px with the nominal off by up to ±20 %, readout
uniform in [10, 33] ms, bias components uniform in ±0.01 rad/s; the initial td guess is
off by 100 ms (sign random), the readout guess is 16.7 ms. Prints a markdown table of
the errors and whether each meets the issue's bounds (|td| ≤ 0.5 ms, focal ≤ 1 %,
readout ≤ 1 ms, bias ≤ 2e-3 rad/s).

``throughput``: a 720x480 30 fps session; the sync time (best of 3) is printed as a ratio
to the session's real duration (the baseline: the duration itself), then split into
tracking / gyro / coarse / EKF, with the former full-resolution tracker (21 px window,
3 levels, 30 iterations) timed on the same frames as a baseline for the tracking stage.

``live``: :class:`~phonedeblur.sync.SyncFilter` fed a 720x480 30 fps JPEG stream and its
gyro in batches, JPEG decoding included (as the live hook does); the process CPU time
over the stream's duration is the fraction of one core. Baseline in the same run: the
JPEG decoding alone. Rows: every frame tracked (stride 1), the converged policy with
every frame decoded, and with the skipped frames not decoded (:meth:`wants_frame`).

``realistic``: what real phones do (#15): sessions (320x240, 30 fps) cycling through
rotation only, walking (0.2–0.5 m/s, background 20 m, 2–3 planes at 2–15 m),
close-range hand-held (background 0.3–1 m, 1–3 cm/s sway, a nearer plane), moving
objects (10–30 % of the frame at 2–5 m, 0.2–1 m/s), walking with a moving object, an
assumed (mis-stated) exposure, and stated lens distortion. True td uniform in ±60 ms
(guess 50 ms off), focal 300 px (nominal ±15 %), readout 10–30 ms (guess 16.7 ms),
exposure 4–12 ms, bias ±0.006 rad/s. Per session: verdict and errors; then the issue's
two numbers: the errors where the verdict is ``good`` against |td| ≤ 0.5 ms, focal ≤ 1 %,
readout ≤ 1 ms, bias ≤ 2e-3 rad/s, and how often the verdict is ``good`` with
|td error| > 2 ms or focal error > 2 % (must be never).

``segments``: the issue-15 real cases, each synced once with the default config (``--coplanar
off``: without the coplanarity stage): CC9 (103 frames, 800x600, synced at full size), MARS
Honor V10 (25 frames) and the VideoIMUCapture segments where the phone itself moves (records
0–59, 110–199, 520–632); frames more than 960 px wide are halved (until session 17: more than
700 px, so CC9 was synced at 400x300). Where the coplanarity stage ran, its estimate, its
held-out Sampson median against the nominal calibration's and the blocks' td / readout.

``burst``: 5-frame bursts calibrated by a device profile (#15): per simulated phone (320x240,
true td uniform in ±60 ms, focal 250–350 px with the nominal ±15 % off, readout 10–30 ms,
its nominal td 0), two 2.5 s recordings of textured scenes make a profile
(``profile_from_results`` of their sync results); then a 5-frame white-dots burst of the
same phone (exposure 30 ms, blur about 10–15 px) is deblurred's input: its kernels, rendered
from the *measured* gyro with the profile's calibration, are compared with the observed
dots (``white_dots.match_dots``, seed 001's check; NCC ≥ 0.9 is the accuracy of #3). Same
run, same dots: the true calibration (the ceiling) and the burst's nominal calibration (the
floor). Also the burst synced alone (must refuse, saying what is missing).

``centroid``: the blurred-centroid bias (#15) on the default ``bench_pipeline.py quality``
sessions (seeds 100…, 30 ms exposures): per tracking level, the least-squares scale of the
tracked displacements against the displacements the sync's centroid model predicts with
the *true* calibration and noise-free gyro (``+x %``: tracks move x % more than the model
says; the focal follows it), plain tracks and like-with-like re-tracked ones
(:mod:`phonedeblur.sync.reblur`, kernels from the truth), with the median transfer
residual; then the sync's errors with plain tracks (``reblur.iterations=0``) and as
shipped (kernels from its own first estimate), with the stated one-sigma and verdict.

``levels``: the sync's CPU time (process time of ``synchronise``) and errors per tracking
level (``TrackConfig.track_level``) on the default ``bench_pipeline.py quality`` sessions,
as a ratio to the first level given (the baseline, same run, same sessions); says which
level ``"auto"`` picks at that size.

``coplanar``: on ``realistic`` sessions (same seeds and kinds), the EKF's errors (as shipped)
against those of the translation-tolerant coplanarity refinement started from the EKF's
estimate (:mod:`phonedeblur.sync.coplanar`, one translation direction per ``--ppd`` frame
pairs), with its stated one-sigma; per kind the median errors. ``segments`` prints the same
refinement for each real recording.

``real``: the VideoIMUCapture and CC9 recordings of ``shared/data/real`` through
:mod:`phonedeblur.importers` (frames halved in size for speed, intrinsics scaled, focal
reported at full size), with the residual under the recorder's nominal calibration and
under the estimate.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

from phonedeblur.simulate import SimConfig, simulate_session
from phonedeblur.sync import SyncConfig, synchronise
from phonedeblur.sync.tracks import track_frames
from phonedeblur.sync.transfer import RawGyroTrack

SCENES = ("astronaut", "coffee", "chelsea", "rocket", "brick", "camera", "cat", "text", "gravel", "moon")
REAL = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "real"


def table(seeds: int, seconds: float) -> int:
    rows = []
    print("| seed | scene | td true (ms) | focal true/nominal | readout (ms) | exp (ms) | td err (ms) | "
          "focal err (%) | readout err (ms) | max bias err (rad/s) | verdict | RMS before→after (px) | sync (s) | ok |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for seed in range(seeds):
        g = np.random.default_rng(1000 + seed)
        td = int(g.uniform(-80e6, 80e6))
        readout = int(g.uniform(10e6, 33e6))
        bias = tuple(g.uniform(-0.01, 0.01, 3))
        exp = int(g.uniform(5e6, 10e6))
        nominal_f = 400.0 * (1 + g.choice([-1, 1]) * g.uniform(0.1, 0.2))
        cfg = SimConfig(width=480, height=320, n_frames=int(round(30 * seconds)), exposure_ns=exp, readout_ns=readout,
                        focal_px=400.0, td_ns=td, bias_rad_s=bias, nominal_focal_px=nominal_f,
                        nominal_readout_ns=16_700_000, nominal_td_ns=td + int(g.choice([-1, 1]) * 100e6))
        scene = SCENES[seed % len(SCENES)]
        s, _ = simulate_session(scene, cfg, rng=seed)
        t = time.perf_counter()
        r = synchronise(s)
        el = time.perf_counter() - t
        c, tr = r.calibration, s.truth.calibration
        e_td = (c.td_ns - tr.td_ns) / 1e6
        e_f = 100 * (c.focal_px / tr.focal_px - 1)
        e_r = (c.readout_ns - tr.readout_ns) / 1e6
        e_b = float(np.abs(c.bias_rad_s - tr.bias_rad_s).max())
        ok = abs(e_td) <= 0.5 and abs(e_f) <= 1 and abs(e_r) <= 1 and e_b <= 2e-3
        rows.append((e_td, e_f, e_r, e_b, ok, el))
        print(f"| {seed} | {scene} | {td / 1e6:.1f} | 400/{nominal_f:.0f} | {readout / 1e6:.1f} | {exp / 1e6:.1f} | "
              f"{e_td:+.3f} | {e_f:+.3f} | {e_r:+.3f} | {e_b:.1e} | {r.verdict} | "
              f"{r.residual_before_px:.2f}→{r.residual_after_px:.3f} | {el:.1f} | {'yes' if ok else 'NO'} |",
              flush=True)
    a = np.array([x[:4] for x in rows])
    print(f"\nmax |err|: td {np.abs(a[:, 0]).max():.3f} ms, focal {np.abs(a[:, 1]).max():.3f} %, readout "
          f"{np.abs(a[:, 2]).max():.3f} ms, bias {a[:, 3].max():.1e} rad/s; {sum(x[4] for x in rows)}/{len(rows)} "
          f"within bounds; {seconds:.0f} s sessions")
    return 0


def _best(fn, repeats):
    best, out = float("inf"), None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def throughput(seconds: float, repeats: int = 3) -> int:
    from phonedeblur.sync.offline import _coarse, _run_pass, _x0_std0
    from phonedeblur.sync.ekf import CalibrationEKF
    from phonedeblur.sync.tracks import TrackConfig

    cfg = SimConfig(width=720, height=480, n_frames=int(round(30 * seconds)), exposure_ns=8_000_000,
                    readout_ns=25_000_000, focal_px=700.0, nominal_focal_px=780.0, nominal_td_ns=100_000_000)
    s, _ = simulate_session("astronaut", cfg, rng=0)
    real_s = (s.frames[-1].timestamp_ns - s.frames[0].timestamp_ns) * 1e-9 + 1 / 30
    print(f"720x480 @30 fps, {real_s:.2f} s of frames; best of {repeats} runs each (shared machine)")
    for passes in (1, 2):
        el, r = _best(lambda: synchronise(s, SyncConfig(passes=passes)), repeats)
        e_td = (r.calibration.td_ns - s.truth.calibration.td_ns) / 1e6
        e_f = 100 * (r.calibration.focal_px / s.truth.calibration.focal_px - 1)
        print(f"  synchronise, passes={passes}: {el:.3f} s = {real_s / el:.2f}x real time (target >= 10x); "
              f"td err {e_td:+.3f} ms, focal err {e_f:+.3f} %, {r.verdict}")
    # stage split (default config), and the former full-resolution tracker as a baseline
    sc = SyncConfig()
    former = TrackConfig(track_level=0, win_px=21, levels=3, lk_iterations=30, lk_epsilon=0.01)
    t_full, _ = _best(lambda: track_frames(s.frames, former), repeats)
    t_trk, pairs = _best(lambda: track_frames(s.frames, sc.tracking), repeats)
    pairs = [p for p in pairs if len(p) >= sc.ekf.min_features]
    t_gyro, track = _best(lambda: RawGyroTrack.from_gyro(s.gyro), repeats)
    t_co, co = _best(lambda: _coarse(sc, pairs, track, s.camera, s.calibration, s.device.R_cam_imu), repeats)
    x0, std0 = _x0_std0(co, s.calibration, sc)
    K = s.camera.K

    def one_pass(use):
        e = CalibrationEKF(x0, std0, co.R_cam_imu, K[0, 2], K[1, 2], sc.ekf)
        _run_pass(e, use, track)
        return e

    t_ekf, _ = _best(lambda: one_pass(pairs), repeats)
    t_ekf3, _ = _best(lambda: one_pass(pairs[::sc.early_pass_stride]), repeats)
    print(f"  stages: tracking {t_trk:.3f} s ({1e3 * t_trk / len(s.frames):.2f} ms/frame; former full-resolution "
          f"tracker {t_full:.3f} s = {t_full / t_trk:.1f}x slower), gyro track {t_gyro:.3f} s, coarse {t_co:.3f} s, "
          f"EKF pass over all {len(pairs)} pairs {t_ekf:.3f} s ({1e3 * t_ekf / len(pairs):.2f} ms/update), "
          f"early pass over every {sc.early_pass_stride}rd pair {t_ekf3:.3f} s")
    return 0


def live(seconds: float) -> int:
    """CPU of :class:`SyncFilter` on a 720x480 30 fps stream, as the live hook runs it."""
    import dataclasses as dc

    from phonedeblur.model import Frame
    from phonedeblur.recording import decode_image
    from phonedeblur.sync import SyncFilter

    cfg = SimConfig(width=720, height=480, n_frames=int(round(30 * seconds)), exposure_ns=8_000_000,
                    readout_ns=25_000_000, focal_px=700.0, nominal_focal_px=780.0, nominal_td_ns=100_000_000)
    s, jpegs = simulate_session("astronaut", cfg, rng=0)
    real_s = len(s.frames) / 30.0
    g = s.gyro
    print(f"SyncFilter on {len(s.frames)} frames 720x480 JPEG at 30 fps ({real_s:.1f} s) + "
          f"{g.rate_hz:.0f} Hz gyro in batches of 20; CPU s of this process (all threads) / stream seconds")

    def stream(sync_cfg, decode_all=True):
        """CPU seconds to feed the stream; ``decode_all=False`` asks ``wants_frame()`` first."""
        f = SyncFilter.for_session(s, sync_cfg) if sync_cfg is not None else None
        gi, est = 0, None
        t = time.process_time()
        for fr, jpg in zip(s.frames, jpegs):
            # gyro arrives in batches of 20 samples, up to 0.4 s ahead of the frames
            while gi < len(g) and g.timestamps_ns[gi] <= fr.timestamp_ns + 400_000_000:
                j = min(gi + 20, len(g))
                if f is not None:
                    f.add_gyro(dc.replace(g, timestamps_ns=g.timestamps_ns[gi:j], omega_rad_s=g.omega_rad_s[gi:j]))
                gi = j
            if f is None:
                decode_image(jpg, "bench")
            elif decode_all or f.wants_frame():
                # decode and add_frame, as phonedeblur.live.SyncHook does
                est = f.add_frame(Frame(decode_image(jpg, "bench"), fr.sequence, fr.timestamp_ns, fr.exposure_ns,
                                        fr.readout_ns))
            else:
                est = f.skip_frame()
        return time.process_time() - t, f, est

    base = min(stream(None)[0] for _ in range(2))
    print(f"  JPEG decode alone: {base:.2f} CPU s = {100 * base / real_s:.1f} % of one core")
    stride = SyncConfig().live_converged_stride
    for label, sc, decode_all in (("every frame tracked (stride 1)", SyncConfig(live_converged_stride=1), True),
                                  (f"converged stride {stride}, every frame decoded", SyncConfig(), True),
                                  (f"converged stride {stride}, skipped frames not decoded", SyncConfig(), False)):
        cpu, f, est = min((stream(sc, decode_all) for _ in range(2)), key=lambda r: r[0])
        r = f.result()
        e_td = (r.calibration.td_ns - s.truth.calibration.td_ns) / 1e6
        e_f = 100 * (r.calibration.focal_px / s.truth.calibration.focal_px - 1)
        print(f"  {label}: {cpu:.2f} CPU s = {100 * cpu / real_s:.1f} % of one core (sync alone "
              f"{100 * (cpu - base) / real_s:.1f} %); {est.pairs_used} updates, {est.skipped} frames skipped; "
              f"td err {e_td:+.3f} ms, focal err {e_f:+.3f} %, {r.verdict}")
    return 0


def _half(session):
    import cv2

    from phonedeblur.model import CameraModel, Frame

    frames = tuple(Frame(cv2.resize(f.image, (f.width // 2, f.height // 2), interpolation=cv2.INTER_AREA), f.sequence,
                         f.timestamp_ns, f.exposure_ns, f.readout_ns) for f in session.frames)
    K = session.camera.K.copy()
    K[:2, :2] *= 0.5
    K[:2, 2] = (K[:2, 2] + 0.5) * 0.5 - 0.5
    cam = CameraModel(K, session.camera.width // 2, session.camera.height // 2)
    cal = dataclasses.replace(session.calibration, focal_px=session.calibration.focal_px * 0.5)
    return dataclasses.replace(session, frames=frames, camera=cam, calibration=cal)


def real(data: Path = REAL) -> int:
    from phonedeblur.importers import import_recording

    cases = [("videoimucapture_sevivi", "videoimucapture", {}), ("lhaippp_cc9_gyro_video", "cc9", {})]
    for name, fmt, opts in cases:
        src = data / name
        t = time.perf_counter()
        s = import_recording(src, fmt, **opts)
        t_imp = time.perf_counter() - t
        h = _half(s)
        for label, cfg in (("default", SyncConfig()), ("coarse gate off", SyncConfig(min_coarse_score=-1.0))):
            t = time.perf_counter()
            r = synchronise(h, cfg)
            el = time.perf_counter() - t
            c = r.calibration
            print(f"\n## {name} ({fmt}), config {label}: {len(s.frames)} frames {s.camera.width}x{s.camera.height} (synced at half size), "
                  f"gyro {len(s.gyro)} samples at {s.gyro.rate_hz:.0f} Hz; import {t_imp:.1f} s, sync {el:.1f} s")
            print(f"recorder claims: readout {s.calibration.readout_ns / 1e6:.3f} ms, clock source "
                  f"{s.device.clock_source!r}, focal {s.calibration.focal_px:.1f} px, td {s.calibration.td_ns / 1e6:.1f} ms, "
                  f"R_cam_imu {s.device.R_cam_imu.astype(int).tolist()}")
            for k in ("provenance.readout", "provenance.td", "provenance.frame_mapping"):
                if k in s.metadata:
                    print(f"  {k}: {s.metadata[k]}")
            sd = c.std
            print(f"estimate ({r.verdict}: {r.reason}):")
            print(f"  td {c.td_ns / 1e6:.3f} ± {sd.get('td_ns', np.nan) / 1e6:.3f} ms, focal {2 * c.focal_px:.1f} ± "
                  f"{2 * sd.get('focal_px', np.nan):.1f} px (full size), readout {c.readout_ns / 1e6:.3f} ± "
                  f"{sd.get('readout_ns', np.nan) / 1e6:.3f} ms, bias {np.round(c.bias_rad_s, 5).tolist()} rad/s")
            print(f"  R_cam_imu {r.R_cam_imu.astype(int).tolist()} (detected: {r.axes_detected}); coarse score "
                  f"{r.coarse.score if r.coarse else float('nan'):.3f}, runner-up "
                  f"{r.coarse.runner_up_score if r.coarse else float('nan'):.3f}")
            print(f"  feature-transfer RMS (half-size px): nominal {r.residual_before_px:.3f} → estimated "
                  f"{r.residual_after_px:.3f}; median {r.median_before_px:.3f} → {r.median_after_px:.3f}; "
                  f"{r.n_pairs} pairs, {r.accept_fraction:.0%} features accepted, median "
                  f"{np.median([len(p) for p in r.pairs]) if r.pairs else 0:.0f} features per pair")
            if r.verdict != "failed":
                break
    return 0


def centroid(n: int, size: str = "480x320", levels=(0, 1)) -> int:
    from bench_pipeline import sessions

    from phonedeblur.sync.config import ReblurConfig, TrackConfig
    from phonedeblur.sync.reblur import reblur_pairs
    from phonedeblur.sync.transfer import predict_pairs

    w, h = map(int, size.split("x"))

    def scale(track, pairs, tr, C, K):
        pred, obs, _ = predict_pairs(track, pairs, tr.td_ns, tr.focal_px, tr.readout_ns, np.zeros(3), C, K[0, 2],
                                     K[1, 2])
        p0 = np.concatenate([p.pts0 for p in pairs])
        dp, do = pred - p0, obs - p0
        return 100 * (np.sum(dp * do) / np.sum(dp * dp) - 1), float(np.median(np.linalg.norm(obs - pred, axis=1)))

    print(f"{n} default pipeline sessions at {size}; scale of tracked vs centroid-model displacement (true "
          f"calibration, noise-free gyro), median residual px")
    print("| session | level | plain scale | plain median | like-with-like scale | median | sync plain: focal / td / "
          "readout err (verdict) | sync as shipped: focal / td / readout err ± 1σ (verdict) |")
    print("|---|---|---|---|---|---|---|---|")
    agg = {}
    for name, s, _ in sessions(n, w, h):
        tr = s.truth.calibration
        track = RawGyroTrack.from_gyro(s.truth.gyro)
        C, K = s.device.R_cam_imu, s.camera.K
        for lvl in levels:
            tc = TrackConfig(track_level=lvl)
            pairs = [p for p in track_frames(s.frames, tc) if len(p) >= 6]
            rb = reblur_pairs(s.frames, pairs, track, tr.td_ns, tr.focal_px, tr.readout_ns, np.zeros(3), C, K[0, 2],
                              K[1, 2], tc)
            (a, ma), (b, mb) = scale(track, pairs, tr, C, K), scale(track, rb, tr, C, K)
            errs = []
            for cfg in (SyncConfig(tracking=tc, reblur=ReblurConfig(iterations=0)), SyncConfig(tracking=tc)):
                r = synchronise(s, cfg)
                c = r.calibration
                e = (100 * (c.focal_px / tr.focal_px - 1), (c.td_ns - tr.td_ns) / 1e6, (c.readout_ns - tr.readout_ns) / 1e6)
                sd = (100 * c.std.get("focal_px", np.nan) / c.focal_px, c.std.get("td_ns", np.nan) / 1e6,
                      c.std.get("readout_ns", np.nan) / 1e6)
                errs.append((e, sd, r.verdict))
                agg.setdefault((lvl, len(errs)), []).append((e, r.verdict, sd))
            (e0, _, v0), (e1, sd1, v1) = errs
            print(f"| {name} | {lvl} | {a:+.2f} % | {ma:.2f} | {b:+.2f} % | {mb:.2f} | {e0[0]:+.2f} % / {e0[1]:+.2f} / "
                  f"{e0[2]:+.2f} ms ({v0}) | {e1[0]:+.2f}±{sd1[0]:.2f} % / {e1[1]:+.2f}±{sd1[1]:.2f} / "
                  f"{e1[2]:+.2f}±{sd1[2]:.2f} ms ({v1}) |", flush=True)
    for (lvl, k), v in sorted(agg.items()):
        e = np.abs(np.array([x[0] for x in v]))
        good = [x for x in v if x[1] == "good"]
        g = np.abs(np.array([x[0] for x in good])) if good else np.zeros((0, 3))
        print(f"level {lvl}, {'plain' if k == 1 else 'as shipped'}: max |err| focal {e[:, 0].max():.2f} %, td "
              f"{e[:, 1].max():.2f} ms, readout {e[:, 2].max():.2f} ms; good {len(good)}/{len(v)}, of them within "
              f"focal 1 %, td 0.5 ms, readout 1 ms: "
              f"{int(np.sum((g[:, 0] <= 1) & (g[:, 1] <= 0.5) & (g[:, 2] <= 1)))}; wrong-good (> 2 %, > 2 ms): "
              f"{int(np.sum((g[:, 0] > 2) | (g[:, 1] > 2)))}; |err| <= stated 2σ: "
              + ", ".join(f"{n} {int(np.sum(e[:, j] <= 2 * np.array([x[2][j] for x in v])))}/{len(v)}"
                          for j, n in enumerate(("focal", "td", "readout"))))
    return 0


KINDS = ("rotation", "walking", "close", "objects", "walking+object", "assumed exposure", "distortion")


def realistic_config(seed: int, seconds: float):
    """The session of ``realistic`` number ``seed``: (kind, SimConfig, scene)."""
    from phonedeblur.simulate import Layer

    g = np.random.default_rng(5000 + seed)
    kind = KINDS[seed % len(KINDS)]
    td = int(g.uniform(-60e6, 60e6))
    base = dict(width=320, height=240, n_frames=int(round(30 * seconds)), focal_px=300.0, td_ns=td,
                readout_ns=int(g.uniform(10e6, 30e6)), exposure_ns=int(g.uniform(4e6, 12e6)),
                bias_rad_s=tuple(g.uniform(-0.006, 0.006, 3)),
                nominal_focal_px=300.0 * (1 + g.uniform(-0.15, 0.15)), nominal_readout_ns=16_700_000,
                nominal_td_ns=td + int(g.choice([-1, 1]) * 50e6))
    sc = [s for s in SCENES if s not in ("moon", "text")]
    tex = lambda: str(g.choice(sc))  # noqa: E731
    extra = {}

    def plane(depth, frac, speed=0.0):
        w = np.sqrt(frac * 1.3)
        x0, y0 = g.uniform(-0.1, 1.0 - w * 0.8), g.uniform(-0.1, 1.0 - w * 0.8)
        v = np.zeros(3)
        if speed:
            a = g.uniform(0, 2 * np.pi)
            v = speed * np.array([np.cos(a), 0.5 * np.sin(a), 0.0])
        return Layer(float(depth), (x0, y0, x0 + w, y0 + w / 1.3), tex(), tuple(v))

    if kind in ("walking", "walking+object"):
        sp = g.uniform(0.2, 0.5)
        a = g.uniform(-np.pi / 3, np.pi / 3)          # forward-ish, some sideways
        extra = dict(camera_velocity_m_s=(sp * np.sin(a), 0.0, sp * np.cos(a)), sway_speed_rms_m_s=0.01,
                     background_depth_m=20.0,
                     layers=tuple(plane(g.uniform(2, 15), g.uniform(0.05, 0.15)) for _ in range(int(g.integers(2, 4)))))
        if kind == "walking+object":
            extra["layers"] += (plane(g.uniform(2, 5), g.uniform(0.1, 0.3), g.uniform(0.2, 1.0)),)
    elif kind == "close":
        d = g.uniform(0.3, 1.0)
        extra = dict(sway_speed_rms_m_s=g.uniform(0.01, 0.03), background_depth_m=d,
                     layers=(plane(0.6 * d, g.uniform(0.05, 0.2)),))
    elif kind == "objects":
        extra = dict(background_depth_m=float(g.choice([np.inf, 10.0])),
                     layers=(plane(g.uniform(2, 5), g.uniform(0.1, 0.3), g.uniform(0.2, 1.0)),))
    elif kind == "assumed exposure":
        base["exposure_ns"] = int(g.uniform(15e6, 30e6))
        extra = dict(nominal_exposure_ns=10_000_000)
    elif kind == "distortion":
        extra = dict(distortion=(g.uniform(-0.15, -0.03), g.uniform(0.0, 0.05)))
    return kind, SimConfig(**base, **extra), SCENES[seed % len(SCENES)]


def realistic_sessions(first: int, seeds: int, seconds: float, kinds=None):
    """``(seed, kind, SimConfig, session)`` of the ``realistic`` sessions ``first … first + seeds - 1``
    (those of ``kinds`` only, when given)."""
    for seed in range(first, first + seeds):
        kind, cfg, scene = realistic_config(seed, seconds)
        if not kinds or kind in kinds:
            yield seed, kind, cfg, simulate_session(scene, cfg, rng=seed)[0]


def realistic(seeds: int, seconds: float, first: int = 0, kinds=None, coplanar: str = "auto") -> int:
    """Each session synced once with the shipped config (``SyncConfig(coplanar=coplanar)``; ``good``
    needs the explained fraction >= ``min_good_score`` for the EKF, the coplanarity stage runs where
    the EKF fails). The ``method`` column says which estimator the verdict is from."""
    print("| seed | kind | verdict | method | score | td err (ms) | focal err (%) | readout err (ms) | bias err (rad/s) | "
          "bias claimed | exposure (ms) true/used | kernel 2σ (px) | issue acc. at 2σ | sync (CPU s) | reason |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    rows = []
    for seed, kind, cfg, s in realistic_sessions(first, seeds, seconds, kinds):
        t = time.process_time()
        r = synchronise(s, SyncConfig(coplanar=coplanar))
        el = time.process_time() - t
        c, tr = r.calibration, s.truth.calibration
        e = ((c.td_ns - tr.td_ns) / 1e6, 100 * (c.focal_px / tr.focal_px - 1), (c.readout_ns - tr.readout_ns) / 1e6,
             float(np.abs(c.bias_rad_s - tr.bias_rad_s).max()))
        score = r.coarse.score if r.coarse is not None else float("nan")
        exposure = (cfg.exposure_ns / 1e6, r.exposure_ms) if r.exposure_note.startswith("assumed") else None
        kpx = float(r.kernel_cost.get("px", float("nan")))
        met = r.accuracy.get("met")
        cp = r.coplanar or {}
        rows.append(dict(kind=kind, verdict=r.verdict, score=score, e=e, bias=r.bias_observable, exposure=exposure,
                         kpx=kpx, met=met, method=r.method, cop_ran="verdict" in cp, cop_cpu=cp.get("cpu_s", 0.0),
                         cpu=el))
        print(f"| {seed} | {kind} | {r.verdict} | {r.method} | {score:.3f} | {e[0]:+.3f} | {e[1]:+.2f} | {e[2]:+.2f} | "
              f"{e[3]:.1e} | {'yes' if r.bias_observable else 'no'} | {cfg.exposure_ns / 1e6:.1f}/{r.exposure_ms:.1f} | "
              f"{kpx:.2f} | {'-' if met is None else ('met' if met else 'no')} | {el:.1f} | {r.reason[:90]} |", flush=True)
    ran = [x for x in rows if x["cop_ran"]]
    print(f"\ncoplanarity stage ran on {len(ran)}/{len(rows)} (where the EKF failed); good from it "
          f"{sum(1 for x in rows if x['method'] == 'coplanarity')}; its CPU "
          f"{sum(x['cop_cpu'] for x in ran):.1f} s of the total {sum(x['cpu'] for x in rows):.1f} s")
    for label, good_of in (("as shipped", lambda x: x["verdict"] == "good"),
                           ("EKF verdicts only (the coplanarity goods left out)",
                            lambda x: x["verdict"] == "good" and x["method"] == "ekf")):
        good = [x for x in rows if good_of(x)]
        print(f"\n## {label}: {len(rows)} sessions (seeds {first}–{first + seeds - 1}), good {len(good)}")
        print("by kind (good/total): " + ", ".join(f"{k} {sum(1 for x in good if x['kind'] == k)}/"
                                                   f"{sum(1 for x in rows if x['kind'] == k)}" for k in KINDS))
        if good:
            a = np.abs(np.array([x["e"] for x in good]))
            within = np.sum((a[:, 0] <= 0.5) & (a[:, 1] <= 1) & (a[:, 2] <= 1))
            print(f"where good: max |td| {a[:, 0].max():.3f} ms, focal {a[:, 1].max():.2f} %, readout "
                  f"{a[:, 2].max():.2f} ms; within |td| <= 0.5 ms, focal <= 1 %, readout <= 1 ms: {within}/{len(good)}; "
                  f"median |td| {np.median(a[:, 0]):.3f} ms, focal {np.median(a[:, 1]):.2f} %, readout "
                  f"{np.median(a[:, 2]):.2f} ms")
            k = np.array([x["kpx"] for x in good])
            print(f"where good: stated 2σ kernel error median {np.median(k):.2f} px, max {k.max():.2f} px; "
                  f"stated 2σ within the issue's td/focal/readout accuracy on {sum(1 for x in good if x['met'])}"
                  f"/{len(good)}")
            b = np.array([x["e"][3] for x in good if x["bias"]])
            print(f"bias claimed (observable) on {b.size}/{len(good)}; where claimed within 2e-3 rad/s: "
                  f"{int(np.sum(b <= 2e-3))}/{b.size}" + (f", max {b.max():.1e}" if b.size else "") +
                  f"; not claimed: {len(good) - b.size} (bias error there up to "
                  f"{max([x['e'][3] for x in good if not x['bias']], default=float('nan')):.1e} rad/s)")
        wrong = [x for x in good if abs(x["e"][0]) > 2 or abs(x["e"][1]) > 2]
        print(f"good with |td err| > 2 ms or focal err > 2 %: {len(wrong)} of {len(rows)} (target: never)"
              + "".join(f"\n  {x['kind']} ({x['method']}): td {x['e'][0]:+.2f} ms, focal {x['e'][1]:+.2f} %"
                        for x in wrong))
    ex = [x["exposure"] for x in rows if x["exposure"] is not None]
    if ex:
        ok = [abs(u - t) <= max(0.15 * t, 2.0) for t, u in ex]
        print(f"\nexposure assumed in the metadata: estimated within 15 % or 2 ms on {sum(ok)}/{len(ex)} "
              f"(errors {', '.join(f'{u - t:+.1f}' for t, u in ex)} ms)")
    return 0


def segments(data: Path = REAL, coplanar: str = "auto") -> int:
    from phonedeblur.importers import import_recording

    cases = [("cc9", "lhaippp_cc9_gyro_video", "cc9", {}), ("mars", "mars_honorv10_vio_common", "mars", {}),
             ("vic 0-59", "videoimucapture_sevivi", "videoimucapture", dict(first=0, stop=60)),
             ("vic 110-199", "videoimucapture_sevivi", "videoimucapture", dict(first=110, stop=200)),
             ("vic 520-632", "videoimucapture_sevivi", "videoimucapture", dict(first=520, stop=632))]
    for name, folder, fmt, opts in cases:
        s = import_recording(Path(data) / folder, fmt, **opts)
        h = _half(s) if s.camera.width > 960 else s
        scale = s.camera.width / h.camera.width
        tex = _texture(h)
        t = time.process_time()
        r = synchronise(h, SyncConfig(coplanar=coplanar))
        el = time.process_time() - t
        c, sd = r.calibration, r.calibration.std
        print(f"{name}: {r.verdict} [{r.method}] ({el:.1f} CPU s) — {r.reason}")
        print(f"   texture: Laplacian variance of the grey frames at {h.camera.width} px median {np.median(tex):.1f} "
              f"(10–90 %: {np.percentile(tex, 10):.1f}–{np.percentile(tex, 90):.1f}); median tracked features per "
              f"pair {np.median([len(p) for p in r.pairs]) if r.pairs else 0:.0f}")
        print(f"   td {c.td_ns / 1e6:.2f}±{sd.get('td_ns', np.nan) / 1e6:.2f} ms, focal {scale * c.focal_px:.1f}"
              f"±{scale * sd.get('focal_px', np.nan):.1f} px (full size; nominal {s.calibration.focal_px:.1f}), "
              f"readout {c.readout_ns / 1e6:.2f}±{sd.get('readout_ns', np.nan) / 1e6:.2f} ms, bias "
              f"{np.round(c.bias_rad_s, 4).tolist()}, rotation RMS {r.motion_rms_rad_s:.3f} rad/s")
        if r.kernel_cost:
            print(f"   kernel cost: {r.kernel_cost}")
        print(f"   transfer median {r.median_before_px:.2f} -> {r.median_after_px:.2f} px (at {h.camera.width}x"
              f"{h.camera.height}), {r.n_pairs} pairs; cross-validation {r.cross_validation}", flush=True)
        cp = dict(r.coplanar or {})
        if "verdict" in cp:
            cv = cp.get("cross_validation", {})
            print(f"   coplanarity stage ({cp.get('cpu_s', float('nan')):.1f} CPU s): {cp['verdict']}; td "
                  f"{cp['td_ms']:.2f} ms, focal {scale * cp['focal_px']:.1f} px (full size), readout "
                  f"{cp['readout_ms']:.2f} ms, bias {np.round(cp['bias_rad_s'], 4).tolist()}; Sampson median "
                  f"{cp['median_start_px']:.3f} -> {cp['median_px']:.3f} px; held-out Sampson median "
                  f"{cv.get('heldout_median_px', float('nan')):.3f} px vs nominal "
                  f"{cv.get('nominal_median_px', float('nan')):.3f} px (nominal/held-out "
                  f"{cv.get('heldout_ratio', float('nan')):.2f}); blocks' td {np.round(cv.get('td_ms', []), 2).tolist()}, "
                  f"readout {np.round(cv.get('readout_ms', []), 2).tolist()}", flush=True)
        elif r.pairs:
            q, el = _coplanar_of(h, r)
            print(f"   ({cp.get('skipped', '')}) coplanarity refinement from it ({el:.1f} CPU s): td "
                  f"{q.x[0]:.2f}±{q.std[0]:.2f} ms, focal "
                  f"{scale * q.x[1]:.1f}±{scale * q.std[1]:.1f} px (full size), readout {q.x[2]:.2f}±{q.std[2]:.2f} ms, "
                  f"bias {np.round(q.x[3:6], 4).tolist()} ±{np.round(q.std[3:6], 4).tolist()}; Sampson median "
                  f"{q.median_start_px:.3f} -> {q.median_px:.3f} px, {q.n_features} features in {q.n_pairs} pairs; "
                  f"{q.message}", flush=True)
    return 0


def _texture(session) -> np.ndarray:
    """Per frame, the variance of the Laplacian of its grey image (8-bit units²): how much
    trackable detail it holds (blank walls and strong blur: ≈ 1–5; a textured scene: 100s)."""
    import cv2

    out = []
    for f in session.frames:
        g = f.image if f.image.ndim == 2 else cv2.cvtColor(f.image, cv2.COLOR_BGR2GRAY)
        out.append(float(cv2.Laplacian(g.astype(np.float32), cv2.CV_32F).var()))
    return np.array(out)


def _coplanar_of(session, r, pairs_per_direction: int = 1):
    """:func:`~phonedeblur.sync.coplanar.coplanar_refine` from the EKF estimate of ``r`` on its pairs
    (the readout bounded by the frame period); returns (result, CPU s)."""
    from phonedeblur.sync.coplanar import coplanar_refine

    c = r.calibration
    x = np.array([c.td_ns / 1e6, c.focal_px, c.readout_ns / 1e6, *c.bias_rad_s])
    period = float(np.median(np.diff([f.timestamp_ns for f in session.frames]))) / 1e6
    K = session.camera.K
    t = time.process_time()
    q = coplanar_refine(list(r.pairs), RawGyroTrack.from_gyro(session.gyro), x, r.R_cam_imu, K[0, 2], K[1, 2],
                        pairs_per_direction=pairs_per_direction, max_readout_ms=period, margin_ms=10.0)
    return q, time.process_time() - t


def coplanar(seeds: int, seconds: float, first: int, kinds=None, ppd=(1,)) -> int:
    """EKF (as shipped) against the coplanarity refinement from it, on ``realistic`` sessions."""
    print("| seed | kind | EKF verdict | EKF td / focal / readout / bias err | " + " | ".join(
        f"coplanar ({k} pair{'s' if k > 1 else ''}/direction) td / focal / readout / bias err, 1σ" for k in ppd) + " |")
    print("|---|---|---|---|" + "---|" * len(ppd))
    rows = []
    for seed, kind, cfg, s in realistic_sessions(first, seeds, seconds, kinds):
        r = synchronise(s)
        tr = s.truth.calibration
        xt = np.array([tr.td_ns / 1e6, tr.focal_px, tr.readout_ns / 1e6, *tr.bias_rad_s])
        c = r.calibration
        xe = np.array([c.td_ns / 1e6, c.focal_px, c.readout_ns / 1e6, *c.bias_rad_s])
        err = lambda x: (x[0] - xt[0], 100 * (x[1] / xt[1] - 1), x[2] - xt[2], float(np.abs(x[3:6] - xt[3:6]).max()))  # noqa: E731
        fmt = lambda e: f"{e[0]:+.2f} / {e[1]:+.2f} % / {e[2]:+.2f} ms / {e[3]:.1e}"  # noqa: E731
        cells, row = [], {"kind": kind, "ekf": err(xe), "verdict": r.verdict}
        if not r.pairs:
            print(f"| {seed} | {kind} | {r.verdict} | {fmt(err(xe))} | no pairs |")
            continue
        for k in ppd:
            q, el = _coplanar_of(s, r, k)
            e = err(q.x)
            row[k] = (e, q.std)
            cells.append(f"{fmt(e)} (1σ {q.std[0]:.2f} ms, {100 * q.std[1] / q.x[1]:.2f} %, {q.std[2]:.2f} ms, "
                         f"{q.std[3:6].max():.1e}; {el:.1f} s)")
        rows.append(row)
        print(f"| {seed} | {kind} | {r.verdict} | {fmt(err(xe))} | " + " | ".join(cells) + " |", flush=True)
    for kd in KINDS:
        sel = [x for x in rows if x["kind"] == kd]
        if not sel:
            continue
        a = np.abs(np.array([x["ekf"] for x in sel]))
        line = (f"{kd} ({len(sel)}): median |err| EKF td {np.median(a[:, 0]):.2f} ms, focal {np.median(a[:, 1]):.2f} %, "
                f"readout {np.median(a[:, 2]):.2f} ms, bias {np.median(a[:, 3]):.1e}")
        for k in ppd:
            b = np.abs(np.array([x[k][0] for x in sel]))
            line += (f"; coplanar/{k}: {np.median(b[:, 0]):.2f} ms, {np.median(b[:, 1]):.2f} %, {np.median(b[:, 2]):.2f} ms, "
                     f"{np.median(b[:, 3]):.1e}")
        print(line)
    return 0


def burst(phones: int, seconds: float = 2.5) -> int:
    from phonedeblur.errors import PhonedeblurError
    from phonedeblur.kernels import KernelConfig
    from phonedeblur.motion import orientation_track
    from phonedeblur.response import GammaResponse
    from phonedeblur.simulate import ShakeConfig
    from phonedeblur.sync.profile import apply_profile, profile_from_results
    from white_dots import match_dots

    def dots_ncc(b, cal, K):
        resp = GammaResponse(b.metadata["simulator_gamma"])
        track = orientation_track(b.gyro, cal, b.device.R_cam_imu)
        out = []
        for f in b.frames:
            obs = resp.to_linear(f.image).mean(axis=2)
            lat = resp.to_linear(b.truth.latent[f.sequence]).mean(axis=2)
            m = match_dots(obs, lat, track, K, f, readout_ns=cal.readout_ns,
                           t_ref_ns=f.mid_exposure_ns(b.truth.calibration.readout_ns), config=KernelConfig())
            out.append(m.ncc)
        return np.concatenate(out)

    print("| phone | td true (ms) | focal true/nominal | readout (ms) | recordings good | profile td err (ms) | "
          "focal err (%) | readout err (ms) | burst alone | min NCC profile | truth | nominal | profile ≥ 0.9 |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    rows = []
    for p in range(phones):
        g = np.random.default_rng(7000 + p)
        focal = float(g.uniform(250, 350))
        phone = dict(width=320, height=240, focal_px=focal, td_ns=int(g.uniform(-60e6, 60e6)),
                     readout_ns=int(g.uniform(10e6, 30e6)), nominal_focal_px=focal * (1 + g.uniform(-0.15, 0.15)),
                     nominal_td_ns=0, nominal_readout_ns=16_700_000, bias_rad_s=tuple(g.uniform(-0.005, 0.005, 3)))
        sessions = [simulate_session(scene, SimConfig(n_frames=int(round(30 * seconds)), exposure_ns=8_000_000,
                                                      **phone), rng=100 * p + k)[0]
                    for k, scene in enumerate(("astronaut", "coffee"))]
        results = [synchronise(s) for s in sessions]
        n_good = sum(r.verdict == "good" for r in results)
        b = simulate_session("dots", SimConfig(n_frames=5, exposure_ns=30_000_000, noise_std=0.0002, jpeg_quality=98,
                                               shake=ShakeConfig(shake_scale=8.0), dots_spacing_px=48,
                                               gyro_margin_ns=300_000_000, **phone), rng=100 * p + 9)[0]
        alone = synchronise(b)
        tr = b.truth.calibration
        try:
            prof = profile_from_results(sessions, results)
        except PhonedeblurError as e:
            print(f"| {p} | {tr.td_ns / 1e6:.1f} | {focal:.0f}/{phone['nominal_focal_px']:.0f} | "
                  f"{tr.readout_ns / 1e6:.1f} | 0/2 | no profile: {str(e)[:60]} | | | {alone.verdict} | | | | |")
            rows.append(None)
            continue
        pb = apply_profile(b, prof)
        n_prof = dots_ncc(pb, pb.calibration, pb.camera.K)
        n_true = dots_ncc(b, tr, b.camera.with_focal(tr.focal_px).K)
        n_nom = dots_ncc(b, b.calibration, b.camera.K)
        e = (prof.td_ms - tr.td_ns / 1e6, 100 * (prof.focal_px / tr.focal_px - 1), prof.readout_ms - tr.readout_ns / 1e6)
        ok = bool(n_prof.min() >= 0.9)
        rows.append((ok, n_prof.min(), n_true.min(), n_nom.min()))
        print(f"| {p} | {tr.td_ns / 1e6:.1f} | {focal:.0f}/{phone['nominal_focal_px']:.0f} | {tr.readout_ns / 1e6:.1f} | "
              f"{n_good}/2 | {e[0]:+.3f} | {e[1]:+.2f} | {e[2]:+.2f} | {alone.verdict} | {n_prof.min():.3f} "
              f"({n_prof.size} dots) | {n_true.min():.3f} | {n_nom.min():.3f} | {'yes' if ok else 'NO'} |", flush=True)
        if p == 0:
            print(f"  burst alone: {alone.reason}")
    made = [r for r in rows if r is not None]
    print(f"\n{len(made)} of {len(rows)} phones got a profile; burst kernels with the profile: min NCC ≥ 0.9 on "
          f"{sum(r[0] for r in made)}/{len(made)}" + (f"; worst min NCC profile {min(r[1] for r in made):.3f}, truth "
                                                      f"{min(r[2] for r in made):.3f}, nominal "
                                                      f"{min(r[3] for r in made):.3f}" if made else ""))
    return 0


def levels(n: int, size: str = "480x320", lvls=(1, 0)) -> int:
    """Sync CPU and errors per tracking level on the default pipeline sessions (#15)."""
    from bench_pipeline import sessions

    from phonedeblur.sync.config import TrackConfig

    w, h = map(int, size.split("x"))
    auto = TrackConfig().level_for(w)
    print(f"{n} default pipeline sessions at {size} (track_level 'auto' picks {auto}); CPU s of synchronise "
          f"(process time, noisy on a shared machine), ratio to level {lvls[0]} in the same run")
    print("| session | " + " | ".join(f"level {lv}: CPU s, focal / td / readout err, verdict" for lv in lvls) + " |")
    print("|---|" + "---|" * len(lvls))
    cpu = {lv: [] for lv in lvls}
    for name, s, _ in sessions(n, w, h):
        tr = s.truth.calibration
        cells = []
        for lv in lvls:
            t = time.process_time()
            r = synchronise(s, SyncConfig(tracking=TrackConfig(track_level=lv)))
            cpu[lv].append(time.process_time() - t)
            c = r.calibration
            cells.append(f"{cpu[lv][-1]:.2f} s, {100 * (c.focal_px / tr.focal_px - 1):+.2f} % / "
                         f"{(c.td_ns - tr.td_ns) / 1e6:+.2f} / {(c.readout_ns - tr.readout_ns) / 1e6:+.2f} ms, {r.verdict}")
        print(f"| {name} | " + " | ".join(cells) + " |", flush=True)
    base = np.array(cpu[lvls[0]])
    print("CPU ratio to level %d: " % lvls[0] + ", ".join(
        f"level {lv} median {np.median(np.array(cpu[lv]) / base):.2f}x (range {np.min(np.array(cpu[lv]) / base):.2f}–"
        f"{np.max(np.array(cpu[lv]) / base):.2f})" for lv in lvls[1:]))
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("what", choices=("table", "throughput", "live", "real", "realistic", "segments", "burst",
                                    "centroid", "levels", "coplanar"))
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--first", type=int, default=0, help="realistic: first seed")
    p.add_argument("--kinds", default=None, help="realistic: comma-separated kinds to keep (of KINDS)")
    p.add_argument("--size", default="480x320", help="centroid: session size")
    p.add_argument("--coplanar", default="auto", choices=("auto", "off"),
                   help="realistic, segments: SyncConfig.coplanar (the coplanarity stage where the EKF fails)")
    p.add_argument("--ppd", default="1", help="coplanar: frame pairs per translation direction (comma-separated)")
    p.add_argument("--levels", default="0,1", help="centroid, levels: tracking levels (levels: the first is the "
                                                   "CPU baseline)")
    p.add_argument("--data", type=Path, default=REAL, help="real: the folder of the real sample recordings")
    a = p.parse_args(argv)
    if a.what == "table":
        return table(a.seeds, a.seconds)
    if a.what == "throughput":
        return throughput(a.seconds)
    if a.what == "live":
        return live(a.seconds)
    if a.what == "segments":
        return segments(a.data, a.coplanar)
    if a.what == "centroid":
        return centroid(a.seeds if a.seeds != 10 else 8, a.size, tuple(int(x) for x in a.levels.split(",")))
    if a.what == "coplanar":
        return coplanar(a.seeds, a.seconds if a.seconds != 10.0 else 2.5, a.first,
                        a.kinds.split(",") if a.kinds else None, tuple(int(k) for k in a.ppd.split(",")))
    if a.what == "levels":
        return levels(a.seeds if a.seeds != 10 else 8, a.size, tuple(int(x) for x in a.levels.split(",")))
    if a.what == "burst":
        return burst(a.seeds, a.seconds if a.seconds != 10.0 else 2.5)
    if a.what == "realistic":
        return realistic(a.seeds, a.seconds if a.seconds != 10.0 else 2.5, a.first,
                         a.kinds.split(",") if a.kinds else None, a.coplanar)
    return real(a.data)


if __name__ == "__main__":
    sys.exit(main())
