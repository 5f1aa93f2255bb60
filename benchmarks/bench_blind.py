"""Blind rolling-shutter deblurring (seed 000) against the gyro oracle and the block-wise ablation.

    python benchmarks/bench_blind.py quality [--size 400] [--motions 5] [--scenes astronaut coffee chelsea camera]
                                             [--seed 0] [--methods blockwise truth_mdf ...] [--config JSON]
    python benchmarks/bench_blind.py oracle  [--size 400] [--motions 5] [--scenes astronaut] [--seed 1] [--blind]
                                             [--config JSON]
    python benchmarks/bench_blind.py speed   [--sizes 400 800]
    python benchmarks/bench_blind.py real    [--out DIR] [RECORDING ...]

``quality``: simulator rolling-shutter sessions whose gyro is dropped (the blind methods
see the main frame, its exposure, readout and the nominal focal length only); each scene
× motion alternates wide (focal = 0.875 × width, 60° horizontal FOV) and narrow (focal =
3 × width, 19°) field of view, the readout runs over 10–33 ms, the shake is scaled so the
centre blur is 10–40 px. Scored against the sharp latent image after a global sub-pixel
translation (every method, oracle included: blind estimates choose their own latent pose;
:func:`phonedeblur.blind.compare.aligned_psnr`), interior (24 px border). Methods:
``blurred``; ``blind`` (the Γ prior); ``blockwise`` (prior off: the seed's ablation);
``latent_oracle`` (the MDF estimated against the simulator's sharp latent instead of the
latent step, then the blind final deconvolution: the MDF step's own limit); ``truth_pruned``
(the true MDF after the MDF step's prune, ``BlindConfig.prune`` of ``--config``);
``oracle_single`` / ``oracle_multi`` (the gyro pipeline with the true calibration and the
noise-free truth gyro, single frame and with 2 helpers); ``truth_mdf`` (the blind final
deconvolution with the true MDF: the ceiling of the blind machinery).
``speed``: ego-motion (MDF estimation) and latent (final deconvolution) seconds at each
size, beside the seed's table (their machine; ours is shared 2-core: noisy).
``real``: the given recordings (default the real ones in ``recordings/real/``) deblurred
blind and with the gyro pipeline, images written to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from phonedeblur.blind import BlindConfig, deblur_frame_blind, final_latent, mdf_from_track
from phonedeblur.blind.compare import aligned_psnr, kernel_ncc
from phonedeblur.motion import orientation_track
from phonedeblur.pipeline import PipelineConfig, deblur_frame, lambda_per_noise_for
from phonedeblur.response import GammaResponse
from phonedeblur.simulate import ShakeConfig, SimConfig, simulate_session

METHODS = ("blockwise", "truth_mdf", "oracle_single", "oracle_multi", "latent_oracle", "truth_pruned")
SEED_TABLE = {400: (10.34, 0.62), 800: (29.58, 1.44)}   # seed 000's "Ours" (s): ego-motion, latent


def make_session(scene: str, motion: int, size: int, *, target_blur_px: float, seed: int = 0):
    wide = motion % 2 == 0
    focal = (0.875 if wide else 3.0) * size
    readout = int(np.interp(motion % 5, [0, 4], [10e6, 33e6]))
    exposure = 30_000_000
    # the default shake moves ≈ 0.1 rad/s; blur ≈ focal · rate · exposure
    scale = float(target_blur_px / max(focal * 0.12 * exposure * 1e-9, 1e-9))
    cfg = SimConfig(width=size, height=size, n_frames=3, fps=30.0, exposure_ns=exposure, readout_ns=readout,
                    focal_px=focal, shake=ShakeConfig(shake_scale=scale), gyro_margin_ns=200_000_000)
    s, _ = simulate_session(scene, cfg, rng=1000 + 17 * motion + sum(map(ord, scene)) % 97 + 100_003 * seed)
    return s, {"scene": scene, "motion": motion, "fov": "wide" if wide else "narrow", "focal_px": focal,
               "readout_ms": readout / 1e6}


def truth_mdf(s, idx=1):
    t = s.truth
    tr = orientation_track(t.gyro, t.calibration, s.device.R_cam_imu)
    f = s.frames[idx]
    K = s.camera_for(t.calibration).K
    return mdf_from_track(tr, K, f, t.calibration.readout_ns, source="truth"), f, K


def centre_blur_px(m, f) -> float:
    k = m.kernel(m.block_of_row((f.height - 1) / 2), ((f.width - 1) / 2, (f.height - 1) / 2))
    ys, xs = np.nonzero(k > 0.02 * k.max())
    return float(np.hypot(np.ptp(xs), np.ptp(ys)))


def quality(args) -> None:
    rows = []
    methods = set(args.methods)
    targets = np.linspace(10, 40, args.motions)
    for scene in args.scenes:
        for motion in range(args.motions):
            target = float(targets[motion])
            s, meta = make_session(scene, motion, args.size, target_blur_px=target, seed=args.seed)
            m, f, K = truth_mdf(s)
            blur = centre_blur_px(m, f)
            if not 10 <= blur <= 40:          # one rescale of the shake towards the target
                s, meta = make_session(scene, motion, args.size, target_blur_px=target * target / max(blur, 1.0),
                                       seed=args.seed)
                m, f, K = truth_mdf(s)
            ref = s.truth.latent[1]
            meta["blur_px"] = centre_blur_px(m, f)
            score = lambda img: aligned_psnr(img, ref, border_px=24)[0]  # noqa: E731
            res = {"blurred": score(f.image)}
            cfg = BlindConfig(**json.loads(args.config))
            t0 = time.perf_counter()
            b = deblur_frame_blind(s, 1, cfg)
            meta["blind_s"] = time.perf_counter() - t0
            res["blind"] = score(b.image)
            nb = None
            if "blockwise" in methods:
                nb = deblur_frame_blind(s, 1, replace(cfg, prior_weight=0.0))
                res["blockwise"] = score(nb.image)
            if "truth_mdf" in methods:
                lin = GammaResponse(2.2).to_linear(f.image)
                lat, *_ = final_latent(lin, m, cfg, lam=lambda_per_noise_for(f.jpeg_quality) / max(b.noise_std, 1e-4))
                res["truth_mdf"] = score(GammaResponse(2.2).to_display_u8(lat))
            if "truth_pruned" in methods:       # the true MDF after the MDF step's prune (config.prune)
                from phonedeblur.blind import MDF
                from phonedeblur.blind.estimate import _prune_normalise
                mp = MDF(m.K, m.width, m.height, m.blocks, m.step, m.half, _prune_normalise(m.weights, cfg.prune))
                lin = GammaResponse(2.2).to_linear(f.image)
                lat, *_ = final_latent(lin, mp, cfg, lam=lambda_per_noise_for(f.jpeg_quality) / max(b.noise_std, 1e-4))
                res["truth_pruned"] = score(GammaResponse(2.2).to_display_u8(lat))
            if "latent_oracle" in methods:      # the MDF estimated against the true sharp latent
                from phonedeblur.blind import estimate_mdf
                lin = GammaResponse(2.2).to_linear(f.image)
                Lt = GammaResponse(2.2).to_linear(s.truth.latent[1]).mean(axis=2)
                Kn = s.camera.with_focal(s.calibration.focal_px).K
                est = estimate_mdf(lin, Kn, f.exposure_ns, f.readout_ns, replace(cfg, shock_iters=0, edge_fraction=1.0),
                                   fixed_latent=Lt)
                lat, *_ = final_latent(lin, est.mdf, cfg, lam=lambda_per_noise_for(f.jpeg_quality) / max(b.noise_std, 1e-4))
                res["latent_oracle"] = score(GammaResponse(2.2).to_display_u8(lat))
            for name, h in (("oracle_single", 0), ("oracle_multi", 2)):
                if name in methods:
                    o = deblur_frame(s, 1, PipelineConfig(helpers=h, align_mode="gyro"),
                                     calibration=s.truth.calibration, R_cam_imu=s.device.R_cam_imu)
                    res[name] = score(o.image)
            # kernel agreement (centre tile of each block) and block-offset error vs the truth
            ncc = {"blockwise": (float("nan"), float("nan"))}
            for name, est in (("blind", b), ("blockwise", nb)):
                if est is None:
                    continue
                vals, offs = [], []
                for k in range(m.n_blocks):
                    v = 0.5 * (m.blocks[k, 0] + m.blocks[k, 1] - 1)
                    u = (f.width - 1) / 2
                    vals.append(kernel_ncc(est.mdf.kernel(min(k, est.mdf.n_blocks - 1), (u, v)), m.kernel(k, (u, v))))
                    de = (est.mdf.mean_pose(k) - est.reference_rad) / m.step
                    dt = (m.mean_pose(k) - m.mean_pose(m.block_of_row((f.height - 1) / 2))) / m.step
                    offs.append(float(np.hypot(*(de - dt)[:2])))
                ncc[name] = (float(np.mean(vals)), float(np.mean(offs)))
            row = {**meta, **{k: round(v, 2) for k, v in res.items()},
                   "ncc_blind": round(ncc["blind"][0], 3), "ncc_blockwise": round(ncc["blockwise"][0], 3),
                   "offset_err_blind_px": round(ncc["blind"][1], 2),
                   "offset_err_blockwise_px": round(ncc["blockwise"][1], 2)}
            rows.append(row)
            print(json.dumps(row), flush=True)
    keys = [k for k in ["blurred", "blind", "blockwise", "latent_oracle", "truth_pruned", "truth_mdf", "oracle_single",
                        "oracle_multi"]
            if k == "blurred" or k in methods]
    print("\nmean PSNR (dB, aligned, interior) over", len(rows), "sessions:")
    for sub, sel in (("all", rows), ("blur<=25px", [r for r in rows if r["blur_px"] <= 25]),
                     ("wide", [r for r in rows if r["fov"] == "wide"]), ("narrow", [r for r in rows if r["fov"] == "narrow"])):
        if sel:
            print(f"  {sub:<11} n={len(sel):<3}" + "  ".join(f"{k} {np.mean([r[k] for r in sel]):.2f}" for k in keys)
                  + f"  ncc blind {np.mean([r['ncc_blind'] for r in sel]):.3f} blockwise "
                  f"{np.mean([r['ncc_blockwise'] for r in sel]):.3f}  offset err blind "
                  f"{np.mean([r['offset_err_blind_px'] for r in sel]):.2f} blockwise "
                  f"{np.mean([r['offset_err_blockwise_px'] for r in sel]):.2f} px")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


def kernel_rms_radius(k: np.ndarray) -> float:
    """RMS distance of a kernel's mass from its centroid (pixels)."""
    k = np.asarray(k, dtype=np.float64)
    ys, xs = np.mgrid[:k.shape[0], :k.shape[1]]
    m = k.sum()
    cy, cx = (k * ys).sum() / m, (k * xs).sum() / m
    return float(np.sqrt((k * ((ys - cy) ** 2 + (xs - cx) ** 2)).sum() / m))


def oracle(args) -> None:
    """The MDF step alone: the simulator's sharp latent in place of the latent step; kernel
    NCC against the truth (centre of each block, full-resolution pixels) after each level."""
    from phonedeblur.blind import MDF, estimate_mdf
    base = {} if args.blind else {"shock_iters": 0, "edge_fraction": 1.0}   # the true latent needs no edge prediction
    cfg = BlindConfig(**{**base, **json.loads(args.config)})
    targets = np.linspace(10, 40, args.motions)
    allf = []
    for scene in args.scenes:
        for motion in range(args.motions):
            s, meta = make_session(scene, motion, args.size, target_blur_px=float(targets[motion]), seed=args.seed)
            m, f, K = truth_mdf(s)
            resp = GammaResponse(2.2)
            lin = resp.to_linear(f.image)
            L = resp.to_linear(s.truth.latent[1]).mean(axis=2)
            Kn = s.camera.with_focal(s.calibration.focal_px).K
            per = []

            def score(scale, mdf_s, _lat):
                full = MDF(Kn, f.width, f.height, m.blocks, mdf_s.step, mdf_s.half, mdf_s.weights)
                cs = [((f.width - 1) / 2, 0.5 * (m.blocks[b, 0] + m.blocks[b, 1] - 1)) for b in range(m.n_blocks)]
                ncc = float(np.mean([kernel_ncc(full.kernel(b, c), m.kernel(b, c)) for b, c in enumerate(cs)]))
                cb = m.block_of_row((f.height - 1) / 2)
                per.append((scale, ncc, kernel_rms_radius(full.kernel(cb, cs[cb])), kernel_rms_radius(m.kernel(cb, cs[cb]))))

            t0 = time.perf_counter()
            estimate_mdf(lin, Kn, f.exposure_ns, f.readout_ns, cfg, on_level=score,
                         fixed_latent=None if args.blind else L)
            dt = time.perf_counter() - t0
            meta["blur_px"] = round(centre_blur_px(m, f), 1)
            print(json.dumps({**meta, "s": round(dt, 1), "levels": [
                f"{sc:.2f}: ncc {n:.2f} rms {r:.1f}/{rt:.1f}" for sc, n, r, rt in per]}), flush=True)
            allf.append(per[-1][1])
    print(f"mean final NCC over {len(allf)}: {np.mean(allf):.3f}  (min {np.min(allf):.3f})")


def _timed(fn):
    """``(result, wall s, CPU s)``: the CPU time (all threads of this process) is what the
    work cost; the wall time also counts waiting for the cores others hold (load average)."""
    w0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w0, time.process_time() - c0


def speed(args) -> None:
    import os

    from phonedeblur.blind import estimate_mdf
    from phonedeblur.deconv import DeconvConfig

    print("[this machine: 2 shared cores; wall times count waiting for the cores (load average shown), "
          "CPU = all threads of this process]")
    print("size  blocks  ego-motion wall/CPU s (seed)  latent wall/CPU s (seed)  fast latent β×16 wall/CPU s  "
          "PSNR blind / fast latent  load")
    for size in args.sizes:
        s, meta = make_session("astronaut", 2, size, target_blur_px=20.0)
        cfg = BlindConfig()
        f = s.frames[1]
        lin = GammaResponse(2.2).to_linear(f.image)
        K = s.camera.with_focal(s.calibration.focal_px).K
        est, t_ego, c_ego = _timed(lambda: estimate_mdf(lin, K, f.exposure_ns, f.readout_ns, cfg))
        from phonedeblur.deconv import estimate_noise_std
        noise = estimate_noise_std(lin)
        lam = lambda_per_noise_for(f.jpeg_quality) / max(noise, 1e-4)
        (lat, *_), t_lat, c_lat = _timed(lambda: final_latent(lin, est.mdf, cfg, lam=lam, noise_std=noise))
        fast_cfg = replace(cfg, final_deconv=DeconvConfig(beta_rate=16.0))
        (fast, *_), t_fast, c_fast = _timed(lambda: final_latent(lin, est.mdf, fast_cfg, lam=lam, noise_std=noise))
        ref = s.truth.latent[1]
        p_def = aligned_psnr(GammaResponse(2.2).to_display_u8(lat), ref, border_px=24)[0]
        p_fast = aligned_psnr(GammaResponse(2.2).to_display_u8(fast), ref, border_px=24)[0]
        seed = SEED_TABLE.get(size, (float("nan"), float("nan")))
        print(f"{size:>4}  {est.mdf.n_blocks:>6}  {t_ego:6.2f} / {c_ego:6.2f} ({seed[0]:.2f})"
              f"        {t_lat:5.2f} / {c_lat:5.2f} ({seed[1]:.2f})       {t_fast:5.2f} / {c_fast:5.2f}"
              f"                   {p_def:.2f} / {p_fast:.2f}              {os.getloadavg()[0]:.1f}", flush=True)


def real(args) -> None:
    import cv2

    from phonedeblur.recording import read_session
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for path in map(Path, args.recordings or sorted(str(p) for p in Path("recordings/real").glob("*.mcap"))):
        s, _ = read_session(path)
        idx = len(s.frames) // 2
        f = s.frames[idx]
        r = deblur_frame_blind(s, idx, BlindConfig())
        line = {"recording": path.name, "frame": idx, "size": [f.width, f.height], "exposure_ms": f.exposure_ns / 1e6,
                "blocks": r.mdf.n_blocks, "timings_s": {k: round(v, 2) for k, v in r.timings_s.items()},
                "assumed": r.assumed}
        imgs = [f.image, r.image]
        try:
            g = deblur_frame(s, idx, PipelineConfig(helpers=0))
            imgs.append(g.image)
            line["gyro"] = "ok"
        except Exception as e:  # noqa: BLE001 — a benchmark reports what happened
            line["gyro"] = f"failed: {e}"
        cv2.imwrite(str(out / f"{path.stem}_blurred_blind_gyro.jpg"), np.concatenate(imgs, axis=1)[..., ::-1])
        c = m_kernels_image(r)
        cv2.imwrite(str(out / f"{path.stem}_blind_kernels.png"), c)
        print(json.dumps(line), flush=True)


def m_kernels_image(r):
    import cv2
    ks = [k for row in r.kernels for k in row]
    n = max(max(k.shape) for k in ks)
    tiles = []
    for k in ks:
        t = np.zeros((n, n), np.float32)
        y0, x0 = (n - k.shape[0]) // 2, (n - k.shape[1]) // 2
        t[y0:y0 + k.shape[0], x0:x0 + k.shape[1]] = k / k.max()
        tiles.append(t)
    ny, nx = len(r.kernels), len(r.kernels[0])
    grid = np.block([[tiles[i * nx + j] for j in range(nx)] for i in range(ny)])
    return cv2.resize((grid * 255).astype(np.uint8), None, fx=4, fy=4, interpolation=cv2.INTER_NEAREST)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    q = sub.add_parser("quality")
    q.add_argument("--size", type=int, default=400)
    q.add_argument("--motions", type=int, default=5)
    q.add_argument("--scenes", nargs="+", default=["astronaut", "coffee", "chelsea", "camera"])
    q.add_argument("--json", help="write the rows here")
    q.add_argument("--seed", type=int, default=0,
                   help="0: the report set; another value draws other shakes (a disjoint set to check on)")
    q.add_argument("--methods", nargs="*", default=list(METHODS[:4]), choices=METHODS,
                   help="which methods to run besides blurred and blind (default all but latent_oracle; none: blind alone)")
    q.add_argument("--config", default="{}",
                   help='BlindConfig fields as JSON for blind and blockwise, e.g. \'{"alternations": 3}\'')
    o = sub.add_parser("oracle", help="the MDF step with the true latent: kernel NCC per pyramid level")
    o.add_argument("--size", type=int, default=400)
    o.add_argument("--motions", type=int, default=5)
    o.add_argument("--scenes", nargs="+", default=["astronaut"])
    o.add_argument("--seed", type=int, default=1)
    o.add_argument("--blind", action="store_true", help="estimate the latent as usual (the blind loop)")
    o.add_argument("--config", default="{}", help="BlindConfig fields as JSON (default with the true latent: "
                   "shock_iters 0, edge_fraction 1; with --blind: BlindConfig's defaults)")
    sp = sub.add_parser("speed")
    sp.add_argument("--sizes", type=int, nargs="+", default=[400, 800])
    r = sub.add_parser("real")
    r.add_argument("--out", default="blind_real")
    r.add_argument("recordings", nargs="*", help="recordings (default: recordings/real/*.mcap, from the repository root)")
    args = ap.parse_args()
    {"quality": quality, "speed": speed, "real": real, "oracle": oracle}[args.cmd](args)


if __name__ == "__main__":
    main()
