"""Benchmark of the robustness pieces (issue 16): saturated highlights, ringing on the real recordings.

Run from the repository root (``PYTHONPATH=$PWD``)::

    python benchmarks/bench_robust.py saturation [--size 256] [--scenes camera coffee astronaut brick] [--motions 8]
    python benchmarks/bench_robust.py real [--out DIR] [--helpers 4] [--guard] [--refine] [recordings/real/*.mcap]
    python benchmarks/bench_robust.py warp [--size 720 1280] [--repeat 20]
    python benchmarks/bench_robust.py noise [--sessions 8] [--seed 500] [--codecs jpeg100 jpeg92 jpeg80 h264:0.25 h264:0.1]
    python benchmarks/bench_robust.py calib [--sessions 8] [--first 0] [--size 400x300] [--helpers 2] [--refine-set FIELD=VALUE ...]
    python benchmarks/bench_robust.py ringing [--sessions 8] [--first 0] [--size 300x225] [--guard-set FIELD=VALUE ...]
    python benchmarks/bench_robust.py lam_pipeline [--sessions 8] [--size 480x320] [--measured] [--guard]
    python benchmarks/bench_robust.py lam [--sessions 8] [--codecs jpeg100 jpeg92 jpeg80 h264:0.25 h264:0.1]

``saturation``: a simulator scene (``phonedeblur.simulate.make_canvas``, grey, linear) gets
highlights above white in linear light *before* the blur — 8 point lights (discs of radius
2–3 px, 2–8× white) and 2 bright windows (18–33 px rectangles, 1.5–3× white) — then a random
smooth motion kernel of 20–60 px (``bench_deconv.motion_kernel``, physical valid-part
blur), 1 % Gaussian noise and the γ = 2.2 response. The *clipped* observation is quantised
to 8 bits (so everything above white is 255); the *unclipped* twin has the same noise and
8-bit display steps but no ceiling (what a sensor with headroom would give). Both are
deconvolved with the same kernel and noise std; truth is the sharp scene clipped to white
(what a sharp exposure shows). Scores, display domain, against truth:

* ``near``: PSNR over the pixels within 30 px of a highlight (latent > 1), highlights
  included;
* ``halo``: RMS error on the ring 3–30 px from the highlights (the halo ring) and ``dark``,
  the mean undershoot ``max(truth − out, 0)`` there (dark halos), each also as a ratio to
  the unclipped twin's.

Variants: ``noclip`` (unclipped twin, default deconvolution: the reference; ``noclip16``
the same with the saturated solve's 16 alternations per β, to separate the gain of more
iterations from that of the exclusion), ``plain``
(clipped, pixels treated as data), ``mask`` (clipped pixels excluded, default
alternations), ``saturated`` (:func:`phonedeblur.saturation.deconvolve_saturated`, what
the pipeline does) and ``footprint`` (the exclusion grown by the kernel footprint).
Small cases (256 px, grey) because the machine is shared.

``real``: the pipeline (defaults; where the sync refuses, the recording's calibration,
said so in the output) on the middle frame of each
real recording, with clipped pixels as data and excluded (``PipelineConfig.saturation``):
the flat-region ringing ratio (:func:`phonedeblur.ringing.flat_ringing_ratio`, target
≤ 1.2), the clipped fraction, and with ``--out`` side-by-side crops (input | output) of the
busiest and the flattest 256 px windows as PNG.

``--guard`` adds the variant ``guarded``: excluded, plus ``PipelineConfig.ringing_guard``;
``--refine`` the variant ``refined``: excluded, plus ``PipelineConfig.refine`` (and prints
what the refinement did).

``ringing``: the ringing guard (:func:`phonedeblur.ringing.ringing_guard`) off and on, on the
``calib`` sessions with the true and the perturbed calibration: PSNR single and multi, the
flat-region ringing ratio of both, and the fraction given to the safe estimate.

``warp``: :func:`phonedeblur.align.warp_to_main` (numpy source map + ``cv2.remap``, thread
invariant) against the previous implementation (``cv2.warpPerspective`` computing the map
itself, plus the same numpy validity mask), same images and homographies in the same run:
the time ratio, and the largest output change when ``cv2.setNumThreads`` goes 1 → 2 → 4.

``noise``: :func:`~phonedeblur.deconv.estimate_noise_std` and
:func:`~phonedeblur.deconv.noise.estimate_noise_level` against the simulator's true σ on the
main frame of the ``lam`` sessions, per codec. Codecs: ``jpegQ`` (the simulator's JPEG at
quality Q) and ``h264:B`` (:func:`h264_roundtrip` at B bit/px: libx264 through PyAV, then
JPEG 95 as the importers store frames).

``lam``: single frame, true calibration and truth gyro (320×240, 7 frames, 8 scenes,
noise 0.005/0.01/0.02, shake ×2–4): the pipeline's λ rule (``--rule``, ``--floor``), then
a grid of ``--grid`` octaves around it and half-octaves around the best; the loss of the
rule against the best λ, per codec (``--json`` keeps the grids and noise measures).
``lam_pipeline``: the 8 ``bench_pipeline.py quality`` sessions (true calibration, no
sync), single and multi-frame, the λ rule without the cap against the default (``--guard``:
also the default with the ringing guard on).

``calib``: what a wrong calibration costs: strong-blur sessions
(``bench_multi.strong_session``, 20–65 px) deblurred with the true calibration and with
one off by focal ×(1 ± U(0, 5 %)), td ± U(0, 3 ms), readout ± U(0, 3 ms) and 3× the gyro
noise; PSNR single and multi, and the loss; then both again with ``PipelineConfig.refine``
(:func:`phonedeblur.refine.refine_calibration`, settings by ``--refine-set FIELD=VALUE``):
the loss of the refined perturbed runs, the cost of refining the true calibration, the
calibration error before/after and the refinement's time against the pipeline's.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np

from bench_deconv import RESP, blur_valid, motion_kernel
from phonedeblur.deconv import DeconvConfig, deconvolve
from phonedeblur.saturation import (SaturationConfig, deconvolve_saturated, footprint_weight,
                                    saturated_config, saturation_weight)
from phonedeblur.simulate import make_canvas


def add_highlights(h: int, w: int, rng: np.random.Generator, lights: int = 8, windows: int = 2) -> np.ndarray:
    """Linear highlight layer (0 elsewhere): point lights 2–8× white, windows 1.5–3× white."""
    H = np.zeros((h, w), np.float32)
    for _ in range(lights):
        y, x = rng.integers(20, h - 20), rng.integers(20, w - 20)
        cv2.circle(H, (int(x), int(y)), int(rng.integers(2, 4)), float(rng.uniform(2, 8)), -1)
    for _ in range(windows):
        y, x = rng.integers(30, h - 60), rng.integers(30, w - 60)
        hh, ww = rng.integers(18, 34, 2)
        H[y:y + hh, x:x + ww] = np.maximum(H[y:y + hh, x:x + ww], rng.uniform(1.5, 3))
    return H


def observe_unclipped(blur_lin: np.ndarray) -> np.ndarray:
    """γ display, 8-bit steps without a ceiling, back to linear."""
    d = np.round(np.maximum(blur_lin, 0) ** (1 / 2.2) * 255) / 255
    return (d ** 2.2).astype(np.float32)


def saturation_case(scene: str, seed: int, size: int, sigma: float = 0.01):
    """(truth linear clipped, clipped obs, unclipped obs, kernel, highlight mask)."""
    rng = np.random.default_rng(seed)
    k = motion_kernel(int(rng.integers(20, 61)), rng)
    r = k.shape[0] // 2
    R = r + 2
    n = size + 2 * R
    latent = np.maximum(make_canvas(scene, n, n, RESP).mean(axis=2), add_highlights(n, n, rng))
    blur = blur_valid(latent[R - r:size + R + r, R - r:size + R + r], k)
    blur += rng.normal(scale=sigma, size=blur.shape).astype(np.float32)
    clipped = RESP.to_linear(RESP.to_display_u8(blur))
    inner = latent[R:R + size, R:R + size]
    return np.clip(inner, 0, 1), clipped, observe_unclipped(blur), k, inner > 1


def scores(out: np.ndarray, truth_lin: np.ndarray, highlight: np.ndarray, near_px: int = 30) -> dict:
    dist = cv2.distanceTransform((~highlight).astype(np.uint8), cv2.DIST_L2, 5)
    near = dist <= near_px
    ring = (dist > 3) & near
    e = RESP.to_display(np.clip(out, 0, 1)) - RESP.to_display(truth_lin)
    return dict(near=float(10 * np.log10(1 / np.mean(e[near] ** 2))), halo=float(np.sqrt(np.mean(e[ring] ** 2))),
                dark=float(np.mean(np.maximum(-e[ring], 0))),
                full=float(10 * np.log10(1 / np.mean(e ** 2))))


def cmd_saturation(args):
    cfg = DeconvConfig()
    sat = SaturationConfig(**{k: v for k, v in (("depth", args.depth), ("grow_px", args.grow), ("inner_iters", args.iters),
                                                 ("threshold", args.threshold)) if v is not None})
    print(f"saturation: {sat}")
    names = ["noclip", "noclip16", "plain", "mask", "saturated", "footprint"]
    rows = []
    print(f"{'case':16s} {'blur':>4s} {'clip%':>5s} " + " ".join(f"{n:>10s}" for n in names) + "   (near-highlight PSNR dB)")
    for si, scene in enumerate(args.scenes):
        for mi in range(args.motions):
            truth, obs, obs_nc, k, hl = saturation_case(scene, 1000 * si + mi, args.size)
            s = args.sigma
            t0 = time.perf_counter()
            outs = {"noclip": deconvolve(obs_nc, k, cfg, noise_std=s)}
            outs["noclip16"] = deconvolve(obs_nc, k, saturated_config(cfg, sat), noise_std=s)
            t_plain = time.perf_counter()
            outs["plain"] = deconvolve(obs, k, cfg, noise_std=s)
            t_plain = time.perf_counter() - t_plain
            outs["mask"] = deconvolve(obs, k, cfg, noise_std=s, data_mask=saturation_weight(obs, sat))
            t_sat = time.perf_counter()
            outs["saturated"] = deconvolve_saturated(obs, k, cfg, saturation=sat, noise_std=s)
            t_sat = time.perf_counter() - t_sat
            outs["footprint"] = deconvolve(obs, k, cfg, noise_std=s, data_mask=footprint_weight(obs, k, sat))
            del t0
            sc = {n: scores(o, truth, hl) for n, o in outs.items()}
            clip = float((obs >= sat.threshold).mean() * 100)
            rows.append(dict(sc=sc, clip=clip, ratio=t_sat / t_plain))
            print(f"{scene + '/' + str(mi):16s} {k.shape[0]:4d} {clip:5.1f} "
                  + " ".join(f"{sc[n]['near']:10.2f}" for n in names), flush=True)
    print()
    print(f"{'variant':10s} {'near dB':>8s} {'Δ vs noclip':>11s} {'worst Δ':>8s} {'halo rms':>8s} {'halo/noclip':>11s} "
          f"{'dark':>7s} {'full dB':>8s}")
    big = [r for r in rows if r["clip"] >= 2.0]
    for n in names:
        sel = np.array([r["sc"][n]["near"] - r["sc"]["noclip"]["near"] for r in big])
        print(f"  {n:10s} cases with >= 2 % clipped ({len(big)}): mean Δ {sel.mean():+.2f} dB, worst {sel.min():+.2f} dB, "
              f"within 1 dB (or better) in {int(np.sum(sel >= -1))}/{len(big)}")
    print()
    for n in names:
        near = np.array([r["sc"][n]["near"] for r in rows])
        ref = np.array([r["sc"]["noclip"]["near"] for r in rows])
        halo = np.array([r["sc"][n]["halo"] for r in rows])
        href = np.array([r["sc"]["noclip"]["halo"] for r in rows])
        dark = np.array([r["sc"][n]["dark"] for r in rows])
        full = np.array([r["sc"][n]["full"] for r in rows])
        print(f"{n:10s} {near.mean():8.2f} {np.mean(near - ref):+11.2f} {np.min(near - ref):+8.2f} {halo.mean():8.4f} "
              f"{np.mean(halo / href):11.2f} {dark.mean():7.4f} {full.mean():8.2f}")
    clip = np.array([r["clip"] for r in rows])
    print(f"\nclipped pixels: {clip.min():.1f}–{clip.max():.1f} % (mean {clip.mean():.1f} %); "
          f"time saturated / plain (same run, noisy on a shared machine): {np.mean([r['ratio'] for r in rows]):.1f}x")


def cmd_real(args):
    from phonedeblur.errors import SyncError
    from phonedeblur.pipeline import PipelineConfig, deblur_frame
    from phonedeblur.recording import read_session
    from phonedeblur.ringing import flat_ringing_ratio
    from phonedeblur.saturation import clipped_pixels

    paths = args.recordings or sorted(str(p) for p in (Path(__file__).resolve().parents[1] / "recordings" / "real").glob("*.mcap"))
    out = Path(args.out) if args.out else None
    if out:
        out.mkdir(parents=True, exist_ok=True)
    print(f"{'recording':42s} {'frame':>5s} {'size':>9s} {'clip%':>5s} {'blur px':>7s} {'variant':9s} "
          f"{'ringing':>7s} {'flat n':>6s} {'time s':>6s}")
    for path in paths:
        session, _ = read_session(path)
        idx = len(session.frames) // 2
        f = session.frames[idx]
        clip = float(clipped_pixels(RESP.to_linear(f.image)).mean() * 100)
        sync_mode = "auto"
        from phonedeblur.ringing import RingingGuardConfig
        from phonedeblur.refine import RefineConfig
        variants = [("data", None, None, None), ("excluded", SaturationConfig(), None, None)]
        if args.guard:
            variants.append(("guarded", SaturationConfig(), RingingGuardConfig(), None))
        if args.refine:
            variants.append(("refined", SaturationConfig(), None, RefineConfig()))
        for name, sat, rg, rf in variants:
            t = time.perf_counter()
            try:
                r = deblur_frame(session, idx, PipelineConfig(helpers=args.helpers, saturation=sat, sync_mode=sync_mode,
                                                              ringing_guard=rg, refine=rf))
            except SyncError as e:
                print(f"{Path(path).name}: {e}; using the recording's calibration (sync_mode='recording')")
                sync_mode = "recording"
                r = deblur_frame(session, idx, PipelineConfig(helpers=args.helpers, saturation=sat, sync_mode=sync_mode,
                                                              ringing_guard=rg, refine=rf))
            if r.refinement is not None:
                m = r.refinement.moved
                print(f"{Path(path).name}: refinement {'used' if r.refinement.accepted else 'not used'}: "
                      f"{r.refinement.reason}; moved focal {m['focal_pct']:+.2f} %, td {m['td_ms']:+.2f} ms, "
                      f"readout {m['readout_ms']:+.2f} ms ({r.refinement.seconds:.1f} s)")
            dt = time.perf_counter() - t
            for label, img in (("single", r.single_image), ("multi", r.image)):
                if label == "multi" and not r.helpers:
                    continue
                rep = flat_ringing_ratio(f.image, img)
                print(f"{Path(path).name:42s} {idx:5d} {f.image.shape[1]}x{f.image.shape[0]:<4d} {clip:5.2f} "
                      f"{float(r.kernels.blurriness.mean()):7.1f} {name + '/' + label:9s} {rep.ratio:7.3f} "
                      f"{rep.n_patches:6d} {dt:6.1f}", flush=True)
                if out:
                    _crops(out / f"{Path(path).stem}_{name}_{label}.png", f.image, img)


def _crops(path: Path, inp: np.ndarray, outp: np.ndarray, size: int = 256):
    """Input | output for the window of most and of least gradient energy (display, RGB)."""
    g = cv2.cvtColor(inp, cv2.COLOR_RGB2GRAY).astype(np.float32)
    e = cv2.blur(cv2.Sobel(g, cv2.CV_32F, 1, 0) ** 2 + cv2.Sobel(g, cv2.CV_32F, 0, 1) ** 2, (size, size))
    h, w = g.shape
    half = size // 2
    inner = e[half:h - half, half:w - half]
    tiles = []
    for pick in (np.argmax, np.argmin):
        y, x = np.unravel_index(pick(inner), inner.shape)
        sl = (slice(y, y + size), slice(x, x + size))
        tiles.append(np.concatenate([inp[sl], outp[sl]], axis=1))
    cv2.imwrite(str(path), np.concatenate(tiles, axis=0)[..., ::-1])


def _warp_previous(img, H, shape):
    """The previous warp_to_main core: cv2.warpPerspective plus the numpy validity mask."""
    Hinv = np.linalg.inv(H)
    out_h, out_w = shape
    warped = cv2.warpPerspective(img, Hinv, (out_w, out_h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    u = np.arange(out_w, dtype=np.float64)[None, :]
    v = np.arange(out_h, dtype=np.float64)[:, None]
    Z = Hinv[2, 0] * u + Hinv[2, 1] * v + Hinv[2, 2]
    xs = (Hinv[0, 0] * u + Hinv[0, 1] * v + Hinv[0, 2]) / Z
    ys = (Hinv[1, 0] * u + Hinv[1, 1] * v + Hinv[1, 2]) / Z
    valid = (Z > 0) & (xs >= 0) & (xs <= img.shape[1] - 1) & (ys >= 0) & (ys <= img.shape[0] - 1)
    return warped * valid[..., None], valid


def cmd_warp(args):
    from phonedeblur.align import warp_to_main
    rng = np.random.default_rng(0)
    h, w = args.size
    img = cv2.GaussianBlur(rng.random((h, w, 3)).astype(np.float32), (0, 0), 1.0)
    Hs = [np.eye(3) + np.array([[0.02, 0.02, 5], [0.02, 0.02, 5], [2e-5, 2e-5, 0]]) * rng.standard_normal((3, 3))
          for _ in range(args.repeat)]
    old_threads = cv2.getNumThreads()
    times = {"previous": 0.0, "warp_to_main": 0.0}
    for _ in range(2):                          # interleaved, twice, to share the machine's noise
        for name, fn in (("previous", _warp_previous), ("warp_to_main", warp_to_main)):
            t = time.perf_counter()
            for H in Hs:
                fn(img, H, (h, w))
            times[name] += time.perf_counter() - t
    diffs = {}
    for name, fn in (("previous", _warp_previous), ("warp_to_main", warp_to_main)):
        outs = []
        for n in (1, 2, 4):
            cv2.setNumThreads(n)
            outs.append([fn(img, H, (h, w))[0] for H in Hs[:5]])
        diffs[name] = max(float(np.abs(a - b).max()) for o in outs[1:] for a, b in zip(o, outs[0]))
    cv2.setNumThreads(old_threads)
    print(f"{w}x{h} RGB float32, {args.repeat} homographies x 2, OpenCV threads {old_threads} (shared machine: noisy)")
    for name in times:
        print(f"  {name:13s} {1e3 * times[name] / (2 * args.repeat):7.2f} ms/warp   "
              f"max |out(threads n) - out(1)| = {diffs[name]:.3g}")
    print(f"  time ratio warp_to_main / previous: {times['warp_to_main'] / times['previous']:.2f}")


def h264_roundtrip(images: list, bits_per_px: float, *, fps: int = 30, reencode_quality: int = 95) -> list:
    """Frames as a phone video gives them: H.264 (libx264 through PyAV, yuv420p, constant
    bitrate ``bits_per_px`` × width × height × fps) decoded, then JPEG at ``reencode_quality``
    as the importers store them. 1080p30 at 17 Mbit/s is 0.27 bit/px; at 8 Mbit/s 0.13."""
    import io

    import av

    from phonedeblur.recording import decode_image, encode_image
    h, w = images[0].shape[:2]
    buf = io.BytesIO()
    with av.open(buf, "w", format="mp4") as c:
        st = c.add_stream("libx264", rate=fps)
        st.width, st.height, st.pix_fmt = w, h, "yuv420p"
        st.bit_rate = int(bits_per_px * w * h * fps)
        st.options = {"preset": "medium", "threads": "1"}
        for img in images:
            for pkt in st.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")):
                c.mux(pkt)
        for pkt in st.encode():
            c.mux(pkt)
    buf.seek(0)
    out = []
    with av.open(buf, "r") as c:
        for fr in c.decode(video=0):
            out.append(fr.to_ndarray(format="rgb24"))
    if len(out) != len(images):
        raise RuntimeError(f"H.264 round trip returned {len(out)} frames for {len(images)}")
    return [decode_image(encode_image(o, "jpeg", reencode_quality), "re-encoded frame") for o in out]


def lam_session(k: int, codec: str, size=(320, 240), frames: int = 7, seed: int = 500):
    """Session ``k`` (scene, noise, shake vary with k) through ``codec``: ``jpegQ`` (the
    simulator's JPEG at quality Q) or ``h264:B`` (frames simulated at JPEG 100, then
    :func:`h264_roundtrip` at B bit/px). The truth gyro and calibration are attached."""
    from dataclasses import replace as rep

    from phonedeblur.simulate import ShakeConfig, SimConfig, simulate_session
    scenes = ["camera", "coffee", "astronaut", "brick", "rocket", "chelsea", "coins", "clock"]
    w, h = size
    q = int(codec[4:]) if codec.startswith("jpeg") else 100
    cfg = rep(SimConfig(), width=w, height=h, focal_px=w * 0.97, n_frames=frames, latent_frames=1,
              shake=ShakeConfig(shake_scale=2.0 + (k % 3)), noise_std=(0.005, 0.01, 0.02)[k % 3], jpeg_quality=q)
    s, _ = simulate_session(scenes[k % len(scenes)], cfg, rng=seed + k)
    if codec.startswith("h264:"):
        imgs = h264_roundtrip([f.image for f in s.frames], float(codec[5:]))
        s = rep(s, frames=[rep(f, image=im, jpeg_quality=95) for f, im in zip(s.frames, imgs)])
    return rep(s, gyro=s.truth.gyro), f"{scenes[k % len(scenes)]}/{k}", cfg.noise_std


def noise_features(image_u8: np.ndarray) -> dict:
    """Candidate measurements for a λ rule (exploration): Haar-HH MAD noise at levels 1–3 on
    linear and display intensities, and 8-px blockiness (display)."""
    lin = RESP.to_linear(image_u8).astype(np.float64)
    disp = image_u8.astype(np.float64) / 255.0

    def mad(img, level):
        out = []
        for c in range(img.shape[2]):
            x = img[..., c]
            for _ in range(level):
                h, w = (x.shape[0] // 2) * 2, (x.shape[1] // 2) * 2
                x = x[:h, :w]
                a, b, cc, d = x[0::2, 0::2], x[0::2, 1::2], x[1::2, 0::2], x[1::2, 1::2]
                x, hh = 0.5 * (a + b + cc + d), 0.5 * (a - b - cc + d)
            out.append(np.median(np.abs(hh)) / 0.6745)
        return float(np.median(out))

    g = disp.mean(axis=2)
    dx = np.abs(np.diff(g, axis=1))
    at = dx[:, 7::8].mean()
    off = np.delete(dx, np.s_[7::8], axis=1).mean()
    f = {f"lin{k}": mad(lin, k) for k in (1, 2, 3)}
    f.update({f"disp{k}": mad(disp, k) for k in (1, 2, 3)})
    f["block8"] = float(at / max(off, 1e-9))
    return f


def cmd_noise(args):
    """Noise estimators against the simulator's true σ, per codec, over many seeds."""
    from phonedeblur.deconv.noise import estimate_noise_level, estimate_noise_std
    print(f"{'codec':10s} {'n':>3s}  ratio estimate / true σ: mean (min–max)")
    for codec in args.codecs:
        r = {"estimate_noise_std": [], "estimate_noise_level": []}
        for k in range(args.sessions):
            s, _, sig = lam_session(k, codec, seed=args.seed)
            lin = RESP.to_linear(s.frames[len(s.frames) // 2].image)
            r["estimate_noise_std"].append(estimate_noise_std(lin) / sig)
            r["estimate_noise_level"].append(estimate_noise_level(lin) / sig)
        print(f"{codec:10s} {args.sessions:3d}  " + "   ".join(
            f"{n} {np.mean(v):.2f} ({np.min(v):.2f}–{np.max(v):.2f})" for n, v in r.items()), flush=True)


def perturbed_calibration(s, rng, focal=0.05, td_ms=3.0, readout_ms=3.0, gyro_noise_x=3.0):
    """(session with gyro noise × ``gyro_noise_x``, calibration off by focal ×(1 ± U(0, focal)),
    td ± U(0, td_ms), readout ± U(0, readout_ms)) from the true one; the draws as a dict."""
    from dataclasses import replace as rep

    from phonedeblur.simulate import SimConfig
    true = s.truth.calibration
    d = dict(focal=float(rng.choice([-1, 1]) * rng.uniform(0, focal)),
             td_ms=float(rng.choice([-1, 1]) * rng.uniform(0, td_ms)),
             readout_ms=float(rng.choice([-1, 1]) * rng.uniform(0, readout_ms)))
    cal = rep(true, focal_px=true.focal_px * (1 + d["focal"]), td_ns=true.td_ns + int(d["td_ms"] * 1e6),
              readout_ns=max(0, true.readout_ns + int(d["readout_ms"] * 1e6)))
    g = s.gyro
    extra = SimConfig().gyro_noise_rad_s * np.sqrt(gyro_noise_x ** 2 - 1)      # same white noise, × gyro_noise_x
    noisy = rep(g, omega_rad_s=g.omega_rad_s + extra * rng.standard_normal(g.omega_rad_s.shape))
    return rep(s, gyro=noisy), cal, d


def cmd_calib(args):
    """What a wrong calibration costs (issue 16, item 1): the pipeline with the true calibration
    against the same pipeline with a perturbed one, strong-blur sessions, single and multi; and
    with ``PipelineConfig.refine`` (cross-frame refinement) on, for both."""
    from dataclasses import replace as rep

    from bench_multi import strong_session

    from phonedeblur.blind.compare import aligned_psnr
    from phonedeblur.metrics import psnr
    from phonedeblur.pipeline import PipelineConfig, deblur_frame
    from phonedeblur.refine import RefineConfig
    w, h = map(int, args.size.split("x"))
    cfg = PipelineConfig(helpers=args.helpers)
    fields = {}
    for kv in args.refine_set:
        key, val = kv.split("=", 1)
        fields[key] = int(val) if val.lstrip("-").isdigit() else float(val)
    rcfg = rep(cfg, refine=RefineConfig(**fields))
    rng = np.random.default_rng(args.seed)
    print(f"refinement: {rcfg.refine}")
    print(f"{'session':24s} {'blur':>5s} {'focal%':>6s} {'td ms':>6s} {'ro ms':>6s} | {'true 1':>6s} {'pert 1':>6s} "
          f"{'true M':>6s} {'pert M':>6s} | with refinement: {'true 1':>6s} {'pert 1':>6s} {'true M':>6s} {'pert M':>6s} "
          f"| error after (pert): focal% td ro ; moved (true) ; refine s / pipeline s")
    rows = []
    for k in range(args.first, args.first + args.sessions):
        s, info = strong_session(k, w, h)
        idx = len(s.frames) // 2
        ref = s.truth.latent[s.frames[idx].sequence]
        R = s.device.R_cam_imu
        true = s.truth.calibration
        sp, cal, d = perturbed_calibration(s, rng)
        r, tm = [], []
        outs = {}
        for name, c, ses in (("t", cfg, s), ("p", cfg, sp), ("tr", rcfg, s), ("pr", rcfg, sp)):
            t0 = time.perf_counter()
            o = deblur_frame(ses, idx, c, calibration=true if name.startswith("t") else cal, R_cam_imu=R)
            tm.append(time.perf_counter() - t0)
            outs[name] = o
        r = [psnr(outs[n].single_image, ref) for n in ("t", "p")] + [psnr(outs[n].image, ref) for n in ("t", "p")] + \
            [psnr(outs[n].single_image, ref) for n in ("tr", "pr")] + [psnr(outs[n].image, ref) for n in ("tr", "pr")]
        # the same after undoing a global sub-pixel shift (16 px border for both): a td error
        # moves the latent's reference time, i.e. shifts a sharp result
        ra = [aligned_psnr(getattr(outs[n], a_), ref, border_px=16)[0]
              for a_ in ("single_image", "image") for n in ("t", "p", "pr")]
        pr, tr = outs["pr"].refinement, outs["tr"].refinement
        c1 = outs["pr"].calibration
        err = (100 * (c1.focal_px / true.focal_px - 1), (c1.td_ns - true.td_ns) / 1e6, (c1.readout_ns - true.readout_ns) / 1e6)
        mv = tr.moved if tr is not None and tr.accepted else {"focal_pct": 0.0, "td_ms": 0.0, "readout_ms": 0.0}
        t_ref = np.mean([x.seconds for x in (pr, tr) if x is not None]) if (pr or tr) else float("nan")
        rows.append(dict(r=r, ra=ra, err0=(100 * d["focal"], d["td_ms"], d["readout_ms"]), err1=err, t_ref=t_ref,
                         t_pipe=float(np.mean(tm[:2]))))
        print(f"{info['name']:24s} {float(outs['t'].kernels.blurriness.mean()):5.1f} {100 * d['focal']:+6.1f} "
              f"{d['td_ms']:+6.1f} {d['readout_ms']:+6.1f} | " + " ".join(f"{v:6.2f}" for v in r[:4]) +
              " | " + " " * 17 + " ".join(f"{v:6.2f}" for v in r[4:]) +
              f" | {err[0]:+5.1f} {err[1]:+5.1f} {err[2]:+5.1f} ; {mv['focal_pct']:+4.1f} {mv['td_ms']:+4.1f} "
              f"{mv['readout_ms']:+4.1f} ; {t_ref:4.1f} / {np.mean(tm[:2]):4.1f}", flush=True)
    a = np.array([x["r"] for x in rows])
    n = len(a)

    def loss(i, j):
        d = a[:, i] - a[:, j]
        return f"mean {d.mean():+.2f} dB (worst {d.max():+.2f})"
    print(f"{n} sessions, loss against the true calibration without refinement (positive = worse):")
    print(f"  perturbed, no refinement:    single {loss(0, 1)}, multi {loss(2, 3)}")
    print(f"  perturbed, refined:          single {loss(0, 5)}, multi {loss(2, 7)}")
    print(f"  true, refined (cost):        single {loss(0, 4)}, multi {loss(2, 6)}")
    b = np.array([x["ra"] for x in rows])
    da = lambda i, j: f"mean {(b[:, i] - b[:, j]).mean():+.2f} dB (worst {(b[:, i] - b[:, j]).max():+.2f})"  # noqa: E731
    print(f"  after a global sub-pixel shift (aligned PSNR, 16 px border): perturbed single {da(0, 1)}, multi {da(3, 4)}; "
          f"perturbed refined single {da(0, 2)}, multi {da(3, 5)}")
    e0 = np.abs([x["err0"] for x in rows])
    e1 = np.abs([x["err1"] for x in rows])
    print(f"  |calibration error| mean before -> after refinement: focal {e0[:, 0].mean():.2f} -> {e1[:, 0].mean():.2f} %, "
          f"td {e0[:, 1].mean():.2f} -> {e1[:, 1].mean():.2f} ms, readout {e0[:, 2].mean():.2f} -> {e1[:, 2].mean():.2f} ms")
    print(f"  refinement time {np.mean([x['t_ref'] for x in rows]):.1f} s per frame against "
          f"{np.mean([x['t_pipe'] for x in rows]):.1f} s for the pipeline without it (same run; noisy on a shared machine)")


def cmd_ringing(args):
    """The ringing guard (``PipelineConfig.ringing_guard``, issue 16 item 4) on the strong-blur
    sessions with the true and a perturbed calibration (the errors of ``calib``, same seed),
    single and multi: PSNR and the flat-region ringing ratio, guard off / on."""
    from dataclasses import replace as rep

    from bench_multi import strong_session

    from phonedeblur.metrics import psnr
    from phonedeblur.pipeline import PipelineConfig, deblur_frame
    from phonedeblur.ringing import RingingGuardConfig, flat_ringing_ratio
    w, h = map(int, args.size.split("x"))
    fields = {}
    for kv in args.guard_set:
        key, val = kv.split("=", 1)
        fields[key] = float(val)
    off = PipelineConfig(helpers=args.helpers)
    on = rep(off, ringing_guard=RingingGuardConfig(**fields))
    print(f"guard: {on.ringing_guard}")
    rng = np.random.default_rng(args.seed)
    print(f"{'session':24s} {'calib':5s} | {'PSNR 1 off':>10s} {'on':>6s} {'M off':>6s} {'on':>6s} | "
          f"{'ring 1 off':>10s} {'on':>5s} {'M off':>5s} {'on':>5s} | safe %")
    rows = []
    for k in range(args.first, args.first + args.sessions):
        s, info = strong_session(k, w, h)
        idx = len(s.frames) // 2
        ref = s.truth.latent[s.frames[idx].sequence]
        sp, cal, _ = perturbed_calibration(s, rng)
        for cname, ses, c in (("true", s, s.truth.calibration), ("pert", sp, cal)):
            a = deblur_frame(ses, idx, off, calibration=c, R_cam_imu=s.device.R_cam_imu)
            b = deblur_frame(ses, idx, on, calibration=c, R_cam_imu=s.device.R_cam_imu)
            img = s.frames[idx].image
            r = [psnr(a.single_image, ref), psnr(b.single_image, ref), psnr(a.image, ref), psnr(b.image, ref),
                 flat_ringing_ratio(img, a.single_image).ratio, flat_ringing_ratio(img, b.single_image).ratio,
                 flat_ringing_ratio(img, a.image).ratio, flat_ringing_ratio(img, b.image).ratio]
            rows.append((cname, r))
            print(f"{info['name']:24s} {cname:5s} | {r[0]:10.2f} {r[1]:6.2f} {r[2]:6.2f} {r[3]:6.2f} | {r[4]:10.3f} "
                  f"{r[5]:5.3f} {r[6]:5.3f} {r[7]:5.3f} | {100 * b.ringing_safe_fraction:5.1f}", flush=True)
    for cname in ("true", "pert"):
        d = np.array([r for c, r in rows if c == cname])
        print(f"{cname}: guard on - off: single {np.mean(d[:, 1] - d[:, 0]):+.2f} dB (min {np.min(d[:, 1] - d[:, 0]):+.2f}), "
              f"multi {np.mean(d[:, 3] - d[:, 2]):+.2f} dB (min {np.min(d[:, 3] - d[:, 2]):+.2f}); ringing single "
              f"{d[:, 4].mean():.3f} -> {d[:, 5].mean():.3f}, multi {d[:, 6].mean():.3f} -> {d[:, 7].mean():.3f}")


def cmd_lam_pipeline(args):
    """The λ rule's cap on the standard sessions (``bench_pipeline.sessions``: the 8 of
    ``bench_pipeline.py quality``), true calibration (no sync), single and multi-frame:
    the "auto" rule without the cap (lambda_noise_floor 1e-9, as before) against the default."""
    from bench_pipeline import sessions

    from phonedeblur.metrics import psnr
    from phonedeblur.pipeline import PipelineConfig, deblur_frame
    variants = {"uncapped": PipelineConfig(lambda_noise_floor=1e-9), "default": PipelineConfig()}
    if args.measured:
        variants["measured"] = PipelineConfig(lambda_per_noise="measured")
    if args.guard:
        from phonedeblur.ringing import RingingGuardConfig
        variants["guard"] = PipelineConfig(ringing_guard=RingingGuardConfig())
    w, h = map(int, args.size.split("x"))
    print(f"{'session':28s} {'blurred':>7s} " + " ".join(f"{n + ' 1':>12s} {n + ' M':>12s}" for n in variants))
    rows = []
    for name, s, idx in sessions(args.sessions, w, h):
        ref = s.truth.latent[s.frames[idx].sequence]
        r = [psnr(s.frames[idx].image, ref)]
        for cfg in variants.values():
            out = deblur_frame(s, idx, cfg, calibration=s.truth.calibration, R_cam_imu=s.device.R_cam_imu)
            r += [psnr(out.single_image, ref), psnr(out.image, ref)]
        rows.append(r)
        print(f"{name:28s} " + " ".join(f"{v:12.2f}" if i else f"{v:7.2f}" for i, v in enumerate(r)), flush=True)
    m = np.mean(rows, axis=0)
    print(f"{'mean':28s} " + " ".join(f"{v:12.2f}" if i else f"{v:7.2f}" for i, v in enumerate(m)))
    d = np.array(rows)
    for j, n in enumerate(list(variants)[1:], start=1):
        print(f"{n} - uncapped: single {np.mean(d[:, 1 + 2 * j] - d[:, 1]):+.2f} dB (min {np.min(d[:, 1 + 2 * j] - d[:, 1]):+.2f}), "
              f"multi {np.mean(d[:, 2 + 2 * j] - d[:, 2]):+.2f} dB (min {np.min(d[:, 2 + 2 * j] - d[:, 2]):+.2f})")


def cmd_lam(args):
    """λ per session: a grid around the pipeline's own λ, the best of it, and what the rule gives."""
    from dataclasses import replace as rep

    from phonedeblur.deconv import DeconvConfig as DC
    from phonedeblur.deconv.noise import LAMBDA_COEF, estimate_noise_level
    from phonedeblur.metrics import psnr
    from phonedeblur.pipeline import PipelineConfig, deblur_frame, lambda_per_noise_for

    def lambda_for(config, noise_std, frame):
        """The λ the pipeline's rule gives the main frame (PipelineConfig.lambda_per_noise)."""
        if config.lambda_per_noise == "measured":
            level = estimate_noise_level(RESP.to_linear(frame.image))
            return LAMBDA_COEF / max(level, config.lambda_noise_floor)
        if config.lambda_per_noise == "auto":
            return min(lambda_per_noise_for(frame.jpeg_quality) / max(noise_std, 1e-4),
                       LAMBDA_COEF / config.lambda_noise_floor)
        return config.lambda_per_noise / max(noise_std, 1e-4)

    base = PipelineConfig(helpers=0, lambda_per_noise=args.rule)
    if args.floor is not None:
        base = rep(base, lambda_noise_floor=args.floor)
    print(f"rule: lambda_per_noise={args.rule!r}, lambda_noise_floor={base.lambda_noise_floor}; "
          f"sessions from seed {args.seed}" + ("; --select: PipelineConfig.lambda_select with 4 helpers" if args.select else ""))
    print(f"{'session':14s} {'codec':9s} {'σ true':>7s} {'σ est':>7s} {'λ rule':>8s} {'PSNR rule':>9s} "
          f"{'λ best':>8s} {'PSNR best':>9s} {'loss':>6s}  grid (log2 λ/λ_rule: PSNR)")
    rows = []
    for codec in args.codecs:
        for k in range(args.sessions):
            s, name, sig = lam_session(k, codec, seed=args.seed)
            idx = len(s.frames) // 2
            ref = s.truth.latent[s.frames[idx].sequence]
            run = dict(calibration=s.truth.calibration, R_cam_imu=s.device.R_cam_imu)
            r0 = deblur_frame(s, idx, base, **run)
            sig_est = r0.noise_std
            lam0 = lambda_for(base, r0.noise_std, s.frames[idx])
            p0 = psnr(r0.single_image, ref)
            grid = {0.0: p0}
            steps = [float(x) for x in args.grid]
            for e in steps:
                r = deblur_frame(s, idx, rep(base, deconv=rep(DC(), lam=lam0 * 2.0 ** e)), **run)
                grid[e] = psnr(r.single_image, ref)
            e_best = max(grid, key=grid.get)
            for e in (e_best - 0.5, e_best + 0.5):      # refine by half an octave around the best
                if e not in grid:
                    r = deblur_frame(s, idx, rep(base, deconv=rep(DC(), lam=lam0 * 2.0 ** e)), **run)
                    grid[e] = psnr(r.single_image, ref)
            e_best = max(grid, key=grid.get)
            sel = {}
            if args.select:            # the cross-validated λ (its single-frame result) and both multi-frame results
                from phonedeblur.lambda_select import LambdaSelectConfig
                with_h = rep(base, helpers=4)
                rs = deblur_frame(s, idx, rep(with_h, lambda_select=LambdaSelectConfig()), **run)
                rm = deblur_frame(s, idx, with_h, **run)
                sel = dict(select_factor=rs.lambda_choice.factor, select_single=psnr(rs.single_image, ref),
                           select_multi=psnr(rs.image, ref), rule_multi=psnr(rm.image, ref))
                sel["select_loss"] = grid[e_best] - sel["select_single"]
            rows.append(dict(codec=codec, loss=grid[e_best] - p0, e_best=e_best, name=name, sigma=sig, **sel,
                             sigma_est=sig_est, lam0=lam0, grid={str(e): v for e, v in grid.items()},
                             features=noise_features(s.frames[idx].image),
                             blur_px=float(r0.kernels.blurriness.mean()), quality=s.frames[idx].jpeg_quality))
            print(f"{name:14s} {codec:9s} {sig:7.4f} {sig_est:7.4f} {lam0:8.0f} {p0:9.2f} {lam0 * 2 ** e_best:8.0f} "
                  f"{grid[e_best]:9.2f} {grid[e_best] - p0:6.2f}  " +
                  " ".join(f"{e:+.1f}:{grid[e]:.2f}" for e in sorted(grid)) +
                  (f" | select ×{sel['select_factor']:g}: single {sel['select_single']:.2f} (loss {sel['select_loss']:.2f}), "
                   f"multi {sel['select_multi']:.2f} vs rule's {sel['rule_multi']:.2f}" if sel else ""), flush=True)
    if args.json:
        import json
        Path(args.json).write_text(json.dumps(rows, indent=1))
    print()
    for codec in args.codecs:
        loss = np.array([r["loss"] for r in rows if r["codec"] == codec])
        eb = np.array([r["e_best"] for r in rows if r["codec"] == codec])
        print(f"{codec:9s} rule vs best λ: mean loss {loss.mean():.2f} dB, worst {loss.max():.2f} dB, "
              f"within 0.3 dB in {int(np.sum(loss <= 0.3))}/{len(loss)}; best log2(λ/λ_rule) {eb.mean():+.2f} "
              f"(range {eb.min():+.1f}..{eb.max():+.1f})")
        if args.select:
            sl = np.array([r["select_loss"] for r in rows if r["codec"] == codec])
            dm = np.array([r["select_multi"] - r["rule_multi"] for r in rows if r["codec"] == codec])
            print(f"{'':9s} cross-validated λ vs best: mean loss {sl.mean():.2f} dB, worst {sl.max():.2f} dB, within 0.3 dB "
                  f"in {int(np.sum(sl <= 0.3))}/{len(sl)}; multi-frame result {dm.mean():+.2f} dB vs the rule's "
                  f"(worst {dm.min():+.2f})")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("saturation")
    p.add_argument("--size", type=int, default=256)
    p.add_argument("--scenes", nargs="+", default=["camera", "coffee", "astronaut", "brick"])
    p.add_argument("--motions", type=int, default=8)
    p.add_argument("--sigma", type=float, default=0.01)
    p.add_argument("--depth", type=float, help="SaturationConfig.depth (default: its default)")
    p.add_argument("--grow", type=int, help="SaturationConfig.grow_px")
    p.add_argument("--iters", type=int, help="SaturationConfig.inner_iters")
    p.add_argument("--threshold", type=float, help="SaturationConfig.threshold")
    p.set_defaults(fn=cmd_saturation)
    p = sub.add_parser("real")
    p.add_argument("recordings", nargs="*")
    p.add_argument("--out")
    p.add_argument("--helpers", type=int, default=4)
    p.add_argument("--guard", action="store_true", help="also with PipelineConfig.ringing_guard (saturation excluded)")
    p.add_argument("--refine", action="store_true", help="also with PipelineConfig.refine (saturation excluded)")
    p.set_defaults(fn=cmd_real)
    p = sub.add_parser("warp")
    p.add_argument("--size", type=int, nargs=2, default=[720, 1280], metavar=("H", "W"))
    p.add_argument("--repeat", type=int, default=20)
    p.set_defaults(fn=cmd_warp)
    p = sub.add_parser("noise")
    p.add_argument("--sessions", type=int, default=8)
    p.add_argument("--seed", type=int, default=500, help="first simulator seed (500: the sessions of lam)")
    p.add_argument("--codecs", nargs="+", default=["jpeg100", "jpeg92", "jpeg80", "h264:0.25", "h264:0.1"])
    p.set_defaults(fn=cmd_noise)
    p = sub.add_parser("calib")
    p.add_argument("--sessions", type=int, default=8)
    p.add_argument("--first", type=int, default=0)
    p.add_argument("--size", default="400x300")
    p.add_argument("--helpers", type=int, default=2)
    p.add_argument("--seed", type=int, default=16, help="seed of the calibration errors")
    p.add_argument("--refine-set", nargs="*", default=[], metavar="FIELD=VALUE",
                   help="RefineConfig fields (numbers) for the refined runs, e.g. prior_weight=0.01")
    p.set_defaults(fn=cmd_calib)
    p = sub.add_parser("ringing")
    p.add_argument("--sessions", type=int, default=8)
    p.add_argument("--first", type=int, default=0)
    p.add_argument("--size", default="300x225")
    p.add_argument("--helpers", type=int, default=2)
    p.add_argument("--seed", type=int, default=16, help="seed of the calibration errors (as calib)")
    p.add_argument("--guard-set", nargs="*", default=[], metavar="FIELD=VALUE", help="RingingGuardConfig fields")
    p.set_defaults(fn=cmd_ringing)
    p = sub.add_parser("lam_pipeline")
    p.add_argument("--sessions", type=int, default=8)
    p.add_argument("--size", default="480x320")
    p.add_argument("--measured", action="store_true", help="also lambda_per_noise='measured'")
    p.add_argument("--guard", action="store_true", help="also the default with PipelineConfig.ringing_guard on")
    p.set_defaults(fn=cmd_lam_pipeline)
    p = sub.add_parser("lam")
    p.add_argument("--sessions", type=int, default=8)
    p.add_argument("--codecs", nargs="+", default=["jpeg100", "jpeg92", "jpeg80", "h264:0.25", "h264:0.1"])
    p.add_argument("--grid", nargs="+", default=["-3", "-2", "-1", "1", "2", "3"],
                   help="log2 of λ / λ_rule tried (then ±0.5 around the best)")
    p.add_argument("--json", help="write every session's grid and noise measurements here")
    p.add_argument("--select", action="store_true",
                   help="also PipelineConfig.lambda_select (cross-validation on 4 helpers): its single-frame loss "
                        "against the grid's best, and the multi-frame result with and without it")
    p.add_argument("--seed", type=int, default=500, help="first simulator seed")
    p.add_argument("--rule", default="auto", type=lambda v: v if v in ("measured", "auto") else float(v),
                   help="PipelineConfig.lambda_per_noise under test: auto (default), measured or a number")
    p.add_argument("--floor", type=float, help="PipelineConfig.lambda_noise_floor (default: its default; "
                   "1e-9: the auto rule without its cap, as before issue 16)")
    p.set_defaults(fn=cmd_lam)
    args = ap.parse_args(argv)
    args.fn(args)


if __name__ == "__main__":
    main()
