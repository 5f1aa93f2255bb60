"""Benchmark of the robustness pieces (issue 16): saturated highlights, ringing on the real recordings.

Run from the repository root::

    python benchmarks/bench_robust.py saturation [--size 256] [--scenes camera coffee astronaut brick] [--motions 8]
    python benchmarks/bench_robust.py real [--out DIR] [--helpers 4] [recordings/real/*.mcap]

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
        for name, sat in (("data", None), ("excluded", SaturationConfig())):
            t = time.perf_counter()
            try:
                r = deblur_frame(session, idx, PipelineConfig(helpers=args.helpers, saturation=sat, sync_mode=sync_mode))
            except SyncError as e:
                print(f"{Path(path).name}: {e}; using the recording's calibration (sync_mode='recording')")
                sync_mode = "recording"
                r = deblur_frame(session, idx, PipelineConfig(helpers=args.helpers, saturation=sat, sync_mode=sync_mode))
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
    p.set_defaults(fn=cmd_real)
    args = ap.parse_args(argv)
    args.fn(args)


if __name__ == "__main__":
    main()
