"""Whole-pipeline benchmark: quality against the oracle and speed per stage, over many sessions.

    python benchmarks/bench_pipeline.py quality [--sessions 6] [--size 720x480]
    python benchmarks/bench_pipeline.py speed   [--repeat 3]
    python benchmarks/bench_pipeline.py tune    [--sessions 6]
    python benchmarks/bench_pipeline.py strong_rs --sessions 8 [--helpers 0]
    python benchmarks/bench_pipeline.py moving_object --sessions 8 [--factors none 3 5 8 12]

``quality``: fresh simulator sessions (scenes and seeds other than the shipped samples),
sync estimated by the pipeline (a session the sync refuses is listed and left out of the
means); PSNR of blurred, single-frame, multi-frame and the oracle
(true calibration, noise-free truth gyro, gyro alignment), mean over sessions.
``speed``: a 720×480 main frame with 4 helpers, end to end with sync already done, per
stage, beside the single-frame time measured in the same run (ratio).
``tune``: the pipeline's λ-per-noise, kernel-grid tolerance and rolling-shutter mode
(kernels carrying the row shifts vs rectify first), over the same sessions (true
calibration and truth gyro, so only these choices differ).
``strong_rs``: 720×480 sessions with a short exposure (4–8 ms), a long readout (25–33 ms)
and a fast shake (×6–10): rectify first vs kernels carrying the shear, true calibration.
``moving_object``: the helper agreement mask with and without a block that moves between
frames (static PSNR, full-frame PSNR with the moved block, PSNR inside the block).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np

from phonedeblur.deconv import DeconvConfig
from phonedeblur.errors import SyncError
from phonedeblur.kernels import KernelConfig
from phonedeblur.metrics import psnr
from phonedeblur.pipeline import PipelineConfig, deblur_frame
from phonedeblur.prepare import prepare
from phonedeblur.simulate import ShakeConfig, SimConfig, simulate_session

SCENES = ["rocket", "chelsea", "camera", "immunohistochemistry", "coins", "hubble_deep_field", "clock", "brick"]


def sessions(n: int, width: int, height: int, frames: int = 20, jpeg_quality: int | None = None, seed: int = 100):
    """(name, session, main index) for n fresh simulated sessions (seeds ``seed``, ``seed`` + 1, ...)."""
    for k in range(n):
        scene = SCENES[k % len(SCENES)]
        cfg = replace(SimConfig(), width=width, height=height, focal_px=width * 0.97, n_frames=frames,
                      latent_frames=1, shake=ShakeConfig(shake_scale=2.0 + (k % 3)), td_ns=int((k * 37 % 81 - 40) * 1e6),
                      readout_ns=int((10 + (k * 7) % 23) * 1e6), noise_std=(0.005, 0.01, 0.02)[k % 3])
        if jpeg_quality is not None:
            cfg = replace(cfg, jpeg_quality=jpeg_quality)
        s, _ = simulate_session(scene, cfg, rng=seed + k)
        yield f"{scene}/seed{seed + k}", s, frames // 2


def quality(args):
    w, h = map(int, args.size.split("x"))
    rows, refused = [], []
    print(f"{'session':28s} {'blur':>6s} {'single':>7s} {'multi':>7s} {'oracle1':>7s} {'oracleM':>7s} "
          f"{'gap1':>6s} {'gapM':>6s}  td_err_ms  tiles")
    for name, s, idx in sessions(args.sessions, w, h):
        ref = s.truth.latent[s.frames[idx].sequence]
        try:
            p = prepare(s, PipelineConfig())
        except SyncError as e:          # the sync's verdict refused it: counted, not averaged
            refused.append(name)
            print(f"{name:28s} refused by the sync: {e}", flush=True)
            continue
        cal = p.calibration
        est = deblur_frame(s, idx, PipelineConfig(), calibration=cal, R_cam_imu=p.R_cam_imu)
        o = deblur_frame(replace(s, gyro=s.truth.gyro), idx, PipelineConfig(align_mode="gyro"),
                         calibration=s.truth.calibration, R_cam_imu=s.device.R_cam_imu)
        # border gap: interior PSNR (crop = the largest kernel's size) minus full-frame PSNR
        crop = max(max(k.shape) for row in est.kernels.kernels for k in row)
        r = [psnr(s.frames[idx].image, ref), psnr(est.single_image, ref), psnr(est.image, ref),
             psnr(o.single_image, ref), psnr(o.image, ref)]
        r += [psnr(est.single_image, ref, border_px=crop) - r[1], psnr(est.image, ref, border_px=crop) - r[2]]
        rows.append(r)
        print(f"{name:28s} " + " ".join(f"{v:7.2f}" for v in r[:5]) + " " + " ".join(f"{v:+6.2f}" for v in r[5:]) +
              f"  {(cal.td_ns - s.truth.calibration.td_ns) / 1e6:9.2f}  {est.kernels.grid.shape}", flush=True)
    print(f"{len(rows)} of {len(rows) + len(refused)} sessions synced; refused: {', '.join(refused) or 'none'}")
    m = np.mean(rows, axis=0)
    print(f"{'mean':28s} " + " ".join(f"{v:7.2f}" for v in m[:5]) + " " + " ".join(f"{v:+6.2f}" for v in m[5:]))
    print(f"single - blurred {m[1] - m[0]:+.2f} dB; multi - single {m[2] - m[1]:+.2f} dB; "
          f"multi - oracle multi {m[2] - m[4]:+.2f} dB; interior - full (border gap): single {m[5]:+.2f}, "
          f"multi {m[6]:+.2f} dB")


def speed(args):
    name, s, idx = next(sessions(1, 720, 480))
    p = prepare(s, PipelineConfig())
    cal, R = p.calibration, p.R_cam_imu
    single, multi = [], []
    for _ in range(args.repeat):
        t = time.perf_counter()
        deblur_frame(s, idx, PipelineConfig(helpers=0), calibration=cal, R_cam_imu=R)
        single.append(time.perf_counter() - t)
        r = deblur_frame(s, idx, PipelineConfig(), calibration=cal, R_cam_imu=R)
        multi.append(r.timings_s)
    best = min(multi, key=lambda t: t["total"])
    print(f"720x480 RGB, {r.kernels.grid.shape} tiles, 4 helpers, sync done; best of {args.repeat}")
    for k, v in best.items():
        print(f"  {k:15s} {v:7.3f} s")
    print(f"single-frame alone: {min(single):.3f} s; whole pipeline / single-frame = "
          f"{best['total'] / min(single):.2f}")


def tune(args):
    w, h = map(int, args.size.split("x"))
    data = list(sessions(args.sessions, w, h, jpeg_quality=args.jpeg, seed=args.seed))
    for label, cfg in [(f"lambda_per_noise={c}", PipelineConfig(helpers=0, lambda_per_noise=c))
                       for c in (1.5, 3.0, 4.0, 5.0, 6.0, "auto", None)] + \
                      [(f"tolerance_px={t}", PipelineConfig(helpers=0, kernels=replace(KernelConfig(), tolerance_px=t)))
                       for t in (0.5, 1.0, 2.0)] + \
                      [(f"rectify={m} (2 helpers)", PipelineConfig(helpers=2, rectify=m)) for m in ("none", "auto")] + \
                      [(f"pad_px={p}", PipelineConfig(helpers=0, deconv=replace(DeconvConfig(), pad_px=p)))
                       for p in (2, 6, 10)] + \
                      [(f"gamma_threshold={g}", PipelineConfig(helpers=0, kernels=replace(PipelineConfig().kernels, gamma_threshold=g)))
                       for g in (0.8, 0.5, 0.0)] + \
                      [(f"helper_deconv {label} (4 helpers)", PipelineConfig(helper_deconv=hd))
                       for label, hd in (("default", None), ("beta_rate=8", DeconvConfig(beta_rate=8.0)),
                                         ("beta_max=256", DeconvConfig(beta_max=256.0)),
                                         ("beta_rate=16", DeconvConfig(beta_rate=16.0)),
                                         ("beta_rate=8,beta_max=256", DeconvConfig(beta_rate=8.0, beta_max=256.0)))]:
        if args.only not in label:
            continue
        gains, times = [], []
        for name, s, idx in data:
            ref = s.truth.latent[s.frames[idx].sequence]
            t = time.perf_counter()
            r = deblur_frame(replace(s, gyro=s.truth.gyro), idx, cfg, calibration=s.truth.calibration)
            times.append(time.perf_counter() - t)
            gains.append(psnr(r.image, ref) - psnr(s.frames[idx].image, ref))
        print(f"{label:24s} gain over blurred {np.mean(gains):+.2f} dB (min {np.min(gains):+.2f}), "
              f"time {np.mean(times):.2f} s", flush=True)


def strong_rs(args):
    """Short exposure, long readout, fast shake: rectified vs kernels that carry the shear."""
    data = []
    for k in range(args.sessions):
        cfg = replace(SimConfig(), width=720, height=480, focal_px=720 * 0.97, n_frames=20, latent_frames=1,
                      exposure_ns=int((4 + 2 * (k % 3)) * 1e6), readout_ns=int((25 + (k * 7) % 9) * 1e6),
                      shake=ShakeConfig(shake_scale=6.0 + 2 * (k % 3)), noise_std=(0.005, 0.01, 0.02)[k % 3])
        data.append((SCENES[k % len(SCENES)], simulate_session(SCENES[k % len(SCENES)], cfg, rng=200 + k)[0]))
    for rect in ("none", "auto"):
        p, t = [], []
        for name, s in data:
            ref = s.truth.latent[s.frames[10].sequence]
            t0 = time.perf_counter()
            r = deblur_frame(replace(s, gyro=s.truth.gyro), 10, PipelineConfig(helpers=args.helpers, rectify=rect),
                             calibration=s.truth.calibration)
            t.append(time.perf_counter() - t0)
            p.append(psnr(r.image, ref))
        print(f"rectify={rect:5s} mean {np.mean(p):.2f} dB, {np.mean(t):.2f} s per frame  "
              + " ".join(f"{n}:{v:.2f}" for (n, _), v in zip(data, p)), flush=True)


def moving_object(args):
    """Helper agreement masks: each session as it is and with an 'object' (a 130×150 block)
    moved by 6 px per frame in every frame but the main one; truth calibration and gyro."""
    Y, X = slice(150, 280), slice(250, 400)
    factors = [None if f == "none" else float(f) for f in args.factors]
    res = {f: [] for f in factors}
    for name, s, idx in sessions(args.sessions, 720, 480):
        s = replace(s, gyro=s.truth.gyro)
        ref = s.truth.latent[s.frames[idx].sequence]
        frames = []
        for j, f in enumerate(s.frames):
            img = f.image.copy()
            dx = int(np.clip(6 * (j - idx), -200, 200))
            img[Y, X] = f.image[Y, slice(X.start + dx, X.stop + dx)]
            frames.append(f if j == idx else replace(f, image=img))
        moved = replace(s, frames=frames)
        for fac in factors:
            cfg = PipelineConfig(helper_agreement=fac)
            a = deblur_frame(s, idx, cfg, calibration=s.truth.calibration).image
            b = deblur_frame(moved, idx, cfg, calibration=s.truth.calibration).image
            res[fac].append((psnr(a, ref), psnr(b, ref), psnr(b[Y, X], ref[Y, X])))
        print(name, " ".join(f"{fac}: {r[-1][0]:.2f}/{r[-1][1]:.2f}/{r[-1][2]:.2f}" for fac, r in res.items()), flush=True)
    for fac, r in res.items():
        m = np.mean(r, axis=0)
        print(f"helper_agreement={fac}: static {m[0]:.2f} dB, moved object {m[1]:.2f} dB, in the object {m[2]:.2f} dB")


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("mode", choices=["quality", "speed", "tune", "strong_rs", "moving_object"])
    p.add_argument("--sessions", type=int, default=6)
    p.add_argument("--size", default="480x320")
    p.add_argument("--only", default="", help="tune: only the settings whose label contains this")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--helpers", type=int, default=0, help="strong_rs: helper frames")
    p.add_argument("--seed", type=int, default=100, help="tune: first simulator seed")
    p.add_argument("--jpeg", type=int, default=None, help="tune: JPEG quality of the sessions (default: the simulator's)")
    p.add_argument("--factors", nargs="+", default=["none", "3", "5", "8", "12"],
                   help="moving_object: helper_agreement factors ('none': off)")
    args = p.parse_args()
    {"quality": quality, "speed": speed, "tune": tune, "strong_rs": strong_rs,
     "moving_object": moving_object}[args.mode](args)


if __name__ == "__main__":
    main()
