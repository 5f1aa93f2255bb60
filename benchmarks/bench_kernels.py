"""Blur-kernel benchmarks: speed against one FFT of the frame, and white-dots accuracy.

Run::

    python benchmarks/bench_kernels.py            # both parts
    python benchmarks/bench_kernels.py --timing   # speed only
    python benchmarks/bench_kernels.py --accuracy [--seeds 3]

Timing: all tile kernels of a 720×480 frame (grid choice + rendering, ``frame_kernels``),
and rendering alone on a given grid, as a ratio to one ``numpy.fft.rfft2`` of the same
frame in float32, measured in the same run (median of repeats).

Accuracy (seed 001's white dots): simulated "dots" sessions with rolling shutter (15 ms
readout) at blur sizes of about 5, 12, 25 and 40 px; kernels from the oracle track
(``truth.gyro`` + ``truth.calibration``) are compared with the observed dots
(:func:`phonedeblur.kernels.match_dots`): minimum NCC and maximum centroid error over every
dot away from the border, then the same with ``td`` perturbed by ±5 and ±20 ms, with the
readout ignored, and with the measured 200 Hz gyro (noise, true calibration).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np

from phonedeblur.kernels import KernelConfig, frame_kernels, match_dots
from phonedeblur.motion import orientation_track
from phonedeblur.response import GammaResponse
from phonedeblur.simulate import ShakeConfig, SimConfig, simulate_session

#: name: (shake_scale, exposure_ns, first seed, dot spacing px, width px)
CASES = {
    "5px": (6, 30_000_000, 2, 64, 240),
    "12px": (10, 40_000_000, 3, 64, 240),
    "25px": (16, 60_000_000, 5, 80, 240),
    "40px": (20, 60_000_000, 6, 96, 320),
}
NOISE = {"low": (0.0002, 98), "moderate": (0.002, 92)}


def _median_time(fn, repeats):
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def timing(repeats: int = 30) -> None:
    for scale in (1.0, 5.0):
        cfg = replace(SimConfig(), n_frames=3, gyro_margin_ns=100_000_000,
                      shake=replace(ShakeConfig(), shake_scale=scale))
        session, _ = simulate_session("flat", cfg, rng=3)
        truth = session.truth
        track = orientation_track(truth.gyro, truth.calibration, session.device.R_cam_imu)
        K = session.camera_for(truth.calibration).K
        img = np.asarray(session.frames[1].image[..., 1], dtype=np.float32)
        t_fft = _median_time(lambda: np.fft.rfft2(img), repeats)
        print(f"frame {cfg.width}x{cfg.height}, exposure {cfg.exposure_ns / 1e6:.0f} ms, readout "
              f"{cfg.readout_ns / 1e6:.0f} ms, shake_scale {scale}; baseline rfft2 float32: {t_fft * 1e3:.2f} ms "
              f"(median of {repeats})")
        print(f"{'frame':>5} {'tiles':>6} {'max kernel':>10} {'frame_kernels':>14} {'ratio':>6} "
              f"{'render only':>12} {'ratio':>6}")
        for i, f in enumerate(session.frames):
            tk = frame_kernels(track, f, truth.calibration, K)
            t_all = _median_time(lambda: frame_kernels(track, f, truth.calibration, K), repeats)
            t_ren = _median_time(lambda: frame_kernels(track, f, truth.calibration, K, grid=tk.grid), repeats)
            kmax = max(max(k.shape) for row in tk.kernels for k in row)
            ny, nx = tk.shape
            print(f"{i:>5} {ny:>3}x{nx:<2} {kmax:>10} {t_all * 1e3:>11.2f} ms {t_all / t_fft:>6.1f} "
                  f"{t_ren * 1e3:>9.2f} ms {t_ren / t_fft:>6.1f}")


def _dots(name, seed, noise):
    scale, te, _, spacing, width = CASES[name]
    n_std, q = NOISE[noise]
    cfg = replace(SimConfig(), width=width, height=width * 3 // 4, n_frames=1, focal_px=300.0, exposure_ns=te,
                  readout_ns=15_000_000, noise_std=n_std, jpeg_quality=q, gyro_margin_ns=100_000_000,
                  shake=replace(ShakeConfig(), shake_scale=scale), dots_spacing_px=spacing)
    return simulate_session("dots", cfg, rng=seed)[0]


def _match(session, calibration, gyro=None):
    resp = GammaResponse(session.metadata["simulator_gamma"])
    truth = session.truth
    track = orientation_track(gyro or truth.gyro, calibration, session.device.R_cam_imu)
    f = session.frames[0]
    obs = resp.to_linear(f.image).mean(axis=2)
    lat = resp.to_linear(truth.latent[f.sequence]).mean(axis=2)
    return match_dots(obs, lat, track, session.camera.with_focal(calibration.focal_px).K, f,
                      readout_ns=calibration.readout_ns,
                      t_ref_ns=f.mid_exposure_ns(truth.calibration.readout_ns), config=KernelConfig())


def accuracy(seeds: int = 3) -> None:
    variants = [("truth", {}), ("td+5ms", {"td": 5_000_000}), ("td-5ms", {"td": -5_000_000}),
                ("td+20ms", {"td": 20_000_000}), ("td-20ms", {"td": -20_000_000}),
                ("readout=0", {"readout": True}), ("gyro 200Hz", {"measured": True})]
    print(f"white dots, rolling shutter 15 ms readout, {seeds} seed(s) per case; per cell: "
          f"min NCC / max centroid error px over all dots away from the border")
    for noise in NOISE:
        n_std, q = NOISE[noise]
        print(f"\nnoise {noise}: sensor std {n_std} (linear), JPEG quality {q}")
        head = f"| {'blur':>5} | {'dots':>4} | {'extent px':>9} | " + " | ".join(f"{v:>13}" for v, _ in variants) + " |"
        print(head)
        print("|" + "|".join("-" * (len(c) + 0) for c in head.split("|")[1:-1]) + "|")
        for name in CASES:
            sessions = [_dots(name, CASES[name][2] + k, noise) for k in range(seeds)]
            cells, n_dots, ext = [], 0, []
            for label, v in variants:
                nccs, errs = [], []
                for s in sessions:
                    cal = s.truth.calibration
                    if "td" in v:
                        cal = replace(cal, td_ns=cal.td_ns + v["td"])
                    if v.get("readout"):
                        cal = replace(cal, readout_ns=0)
                    m = _match(s, cal, gyro=s.gyro if v.get("measured") else None)
                    nccs.append(m.ncc)
                    errs.append(m.centroid_err_px)
                    if label == "truth":
                        n_dots += len(m.ncc)
                        ext.append(m.extent_px)
                nccs, errs = np.concatenate(nccs), np.concatenate(errs)
                cells.append(f"{nccs.min():.3f} / {errs.max():5.2f}")
            ext = np.concatenate(ext)
            print(f"| {name:>5} | {n_dots:>4} | {ext.min():>4.0f}-{ext.max():<4.0f} | " + " | ".join(f"{c:>13}" for c in cells)
                  + " |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--timing", action="store_true")
    ap.add_argument("--accuracy", action="store_true")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=30)
    a = ap.parse_args()
    both = not (a.timing or a.accuracy)
    if a.timing or both:
        timing(a.repeats)
    if a.accuracy or both:
        print()
        accuracy(a.seeds)


if __name__ == "__main__":
    main()
