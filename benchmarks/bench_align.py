"""Alignment benchmark: accuracy against simulator truth and speed, per detector and setting.

For each scenario a session is simulated (720x480, f = 700 px unless ``--small``); every
frame is aligned to the middle one. The truth is the pure-rotation homography of the
noise-free gyro between the frames' reference times (mid-exposure, centre row); the gyro
homography given to :func:`align_pair` comes from the *measured* (noisy, biased) gyro with
the true calibration (what a perfect sync gives). Printed per scenario and variant: the
methods chosen, the median / max corner error (px, :func:`corner_error_px`) of the chosen
homography and of the feature homography alone, and the time per pair as a ratio to the
baseline variant (ORB, gyro-guided, LK-refined: the default) timed in the same run.

Run: ``python benchmarks/bench_align.py [--small] [--repeat N]``.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace

import numpy as np

from phonedeblur import align as A
from phonedeblur.motion import orientation_track
from phonedeblur.simulate import ShakeConfig, SimConfig, simulate_session

SCENARIOS = {
    # name: (scene, exposure_ms, readout_ms, shake_scale)
    "sharp (2 ms, global shutter)": ("astronaut", 2, 0, 1.0),
    "moderate blur (30 ms)": ("astronaut", 30, 0, 1.0),
    "heavy blur (60 ms, shake x3)": ("astronaut", 60, 0, 3.0),
    "rolling shutter (2 ms, 25 ms readout)": ("astronaut", 2, 25, 1.0),
    "repetitive (checker, 2 ms)": ("checker", 2, 0, 1.0),
    "texture-less (flat)": ("flat", 2, 0, 1.0),
}

VARIANTS = {
    "orb (default)": (A.AlignConfig(), False),
    "orb + blur extent": (A.AlignConfig(), True),
    "orb, no LK refine": (A.AlignConfig(refine="none"), False),
    "orb, unguided": (A.AlignConfig(gyro_guided=False), False),
    "sift": (A.AlignConfig(detector="sift"), False),
    "akaze": (A.AlignConfig(detector="akaze"), False),
}
BASELINE = "orb (default)"


def make_pairs(scene, exposure_ms, readout_ms, shake, base, seed):
    cfg = replace(base, exposure_ns=exposure_ms * 1_000_000, readout_ns=readout_ms * 1_000_000,
                  shake=ShakeConfig(shake_scale=shake))
    s, _ = simulate_session(scene, cfg, rng=seed)
    cal = s.truth.calibration
    K = s.camera_for(cal).K
    truth = orientation_track(s.truth.gyro, cal, s.device.R_cam_imu)
    meas = orientation_track(s.gyro, cal, s.device.R_cam_imu)
    main = s.frames[len(s.frames) // 2]
    out = []
    for f in s.frames:
        if f is main:
            continue
        out.append(dict(main=main.image, helper=f.image,
                        H_true=A.frame_gyro_homography(truth, K, main, f),
                        H_gyro=A.frame_gyro_homography(meas, K, main, f),
                        blur=(A.frame_blur_extent_px(meas, K, main), A.frame_blur_extent_px(meas, K, f))))
    return out, cfg.width, cfg.height


def run_variant(pairs, w, h, config, use_blur, repeat):
    times, err, err_f, methods = [], [], [], {"features": 0, "gyro": 0}
    for p in pairs:
        best = np.inf
        for _ in range(repeat):
            t0 = time.perf_counter()
            a = A.align_pair(p["main"], p["helper"], p["H_gyro"], config,
                             blur_extent_px=p["blur"] if use_blur else None)
            best = min(best, time.perf_counter() - t0)
        times.append(best)
        methods[a.method] += 1
        err.append(A.corner_error_px(a.H, p["H_true"], w, h))
        if a.H_features is not None:
            err_f.append(A.corner_error_px(a.H_features, p["H_true"], w, h))
    return float(np.mean(times)), np.array(err), np.array(err_f), methods


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--small", action="store_true", help="320x240, f = 320 px (faster)")
    ap.add_argument("--repeat", type=int, default=1, help="timing repeats per pair (best of)")
    ap.add_argument("--frames", type=int, default=7)
    ap.add_argument("--seed", type=int, default=11)
    args = ap.parse_args(argv)
    base = SimConfig(n_frames=args.frames, width=720, height=480, focal_px=700.0)
    if args.small:
        base = replace(base, width=320, height=240, focal_px=320.0)
    print(f"frames {base.width}x{base.height}, f = {base.focal_px:.0f} px, {args.frames - 1} pairs per scenario; "
          f"available detectors: {', '.join(A.available_detectors())}")
    for name, (scene, e_ms, r_ms, shake) in SCENARIOS.items():
        pairs, w, h = make_pairs(scene, e_ms, r_ms, shake, base, args.seed)
        motion = np.median([A.corner_error_px(np.eye(3), p["H_true"], w, h) for p in pairs])
        gyro_err = np.median([A.corner_error_px(p["H_gyro"], p["H_true"], w, h) for p in pairs])
        blur = np.median([max(p["blur"]) for p in pairs])
        print(f"\n{name}: motion median {motion:.2f} px, blur extent median {blur:.1f} px, "
              f"measured-gyro homography error median {gyro_err:.3f} px")
        print(f"  {'variant':22s} {'methods':>18s} {'chosen med/max px':>18s} {'features med/max px':>20s}"
              f" {'ms/pair':>8s} {'x baseline':>10s}")
        results = {v: run_variant(pairs, w, h, c, ub, args.repeat) for v, (c, ub) in VARIANTS.items()}
        t_base = results[BASELINE][0]
        for v, (t, err, err_f, methods) in results.items():
            fe = f"{np.median(err_f):7.3f}/{np.max(err_f):7.3f}" if err_f.size else f"{'-':>15s}"
            meth = f"F{methods['features']} G{methods['gyro']}"
            print(f"  {v:22s} {meth:>18s} {np.median(err):8.3f}/{np.max(err):8.3f} {fe:>20s} "
                  f"{t * 1e3:8.1f} {t / t_base:10.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
