"""Benchmark of phonedeblur.deconv: quality against ground truth and baselines, and speed.

Run from the repository root::

    python benchmarks/bench_deconv.py quality      # PSNR table + RL/Wiener ratios
    python benchmarks/bench_deconv.py speed        # 720x480 RGB, 1080p, 12 MP vs FFT floor
    python benchmarks/bench_deconv.py boundary     # full-frame vs interior PSNR
    python benchmarks/bench_deconv.py boundary --size 256 --variants "" "inner_iters=4"
    python benchmarks/bench_deconv.py boundary --size 480 --variants "" "boundary_momentum=1.0" --oracle
    python benchmarks/bench_deconv.py boundary --size 384 --canvas 512 --crops 2 \
        --scenes camera astronaut coffee rocket chelsea brick immunohistochemistry gravel \
        --variants "" --helpers 4 --helper-shift 16      # random framing; multi-frame border
    python benchmarks/bench_deconv.py tune         # λ, α, μ sweeps

(with the package installed, ``pip install -e .``, or ``PYTHONPATH=.`` from the root)

Test data: a simulator scene canvas (``phonedeblur.simulate.make_canvas``, linear) larger
than the frame by the kernel radius is blurred with a random smooth motion-path kernel
and cropped to the *valid* part (physical, non-circular blur), then 1 % Gaussian noise in
linear intensity, the γ = 2.2 response and 8-bit quantisation. PSNR is measured in the
display domain ([0, 1], full frame unless said otherwise) against the sharp crop.
Every time is compared with a baseline measured in the same run.
"""

from __future__ import annotations

import argparse
import itertools
import os
import sys
import time
import tracemalloc

import cv2
import numpy as np
import scipy.fft as sfft
from scipy.signal import fftconvolve

from phonedeblur.deconv import DeconvConfig, deconvolve, estimate_noise_std
from phonedeblur.kernels import blurriness
from phonedeblur.response import GammaResponse
from phonedeblur.simulate import make_canvas

RESP = GammaResponse(2.2)
SCENES = ("camera", "astronaut", "coffee", "rocket", "brick")
SIZES = (5, 10, 20, 30, 40)


def motion_kernel(size_px: int, rng: np.random.Generator) -> np.ndarray:
    """Random smooth hand-shake-like path whose bounding box spans ``size_px`` pixels,
    sampled uniformly in time (slow parts weigh more), splatted bilinearly; odd, sum 1."""
    n = 400
    acc = rng.normal(size=(n, 2))
    ker = np.exp(-0.5 * (np.arange(-60, 61) / 20.0) ** 2)
    vel = np.stack([np.convolve(acc[:, i], ker, mode="same") for i in range(2)], 1)
    vel += rng.normal(size=2) * vel.std(0).mean() * 1.5
    path = np.cumsum(vel, 0)
    path -= 0.5 * (path.max(0) + path.min(0))
    ext = (path.max(0) - path.min(0)).max()
    path *= (size_px - 1) / max(ext, 1e-9)
    r = int(np.ceil(np.abs(path).max())) + 1
    k = np.zeros((2 * r + 1, 2 * r + 1))
    for dx, dy in path:
        ix, iy = int(np.floor(dx)), int(np.floor(dy))
        fx, fy = dx - ix, dy - iy
        k[r + iy, r + ix] += (1 - fx) * (1 - fy)
        k[r + iy, r + ix + 1] += fx * (1 - fy)
        k[r + iy + 1, r + ix] += (1 - fx) * fy
        k[r + iy + 1, r + ix + 1] += fx * fy
    return (k / k.sum()).astype(np.float32)


def blur_valid(sharp_big: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Physical blur: ``k ⊛ L`` on the part of a larger sharp image where it is defined."""
    if sharp_big.ndim == 3:
        return np.stack([blur_valid(sharp_big[..., c], k) for c in range(sharp_big.shape[2])], -1)
    return fftconvolve(sharp_big, k, mode="valid").astype(np.float32)


def observe(blur_lin: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Linear noise, γ response, 8-bit; returns the linear image the deblurrer gets."""
    noisy = blur_lin + rng.normal(scale=sigma, size=blur_lin.shape).astype(np.float32)
    return RESP.to_linear(RESP.to_display_u8(noisy))


def make_case(scene: str, kernel: np.ndarray, shape: tuple[int, int], sigma: float,
              rng: np.random.Generator, gray: bool = True, n_helpers: int = 0, helper_size=None,
              canvas_px: int | None = None, helper_shift: int = 0):
    """Sharp (display float) truth, observed linear main image, helper observations/kernels.

    Framing: by default the scene is scaled to the frame plus a thin margin (``max(r, 21)``
    px), so the frame's border is the photograph's own border. With ``canvas_px`` the scene
    is scaled to a ``canvas_px`` square and the frame is a crop at a random position in it
    (at least the margin from the canvas edge): the frame's border then shows arbitrary
    scene content, as a phone frame's border does.

    Helpers are ``(observation, kernel, (dy, dx))``: helper pixel ``(y, x)`` sees the scene
    at main pixel ``(y + dy, x + dx)``; the shift is 0 unless ``helper_shift`` > 0, then
    uniform in ``[-helper_shift, helper_shift]`` (neighbouring frames moved by the shake)."""
    r = kernel.shape[0] // 2
    h, w = shape
    R = max(r, 21) + helper_shift
    if canvas_px is None:
        canvas = make_canvas(scene, w + 2 * R, h + 2 * R, RESP)
        y0 = x0 = R
    else:
        if canvas_px < max(h, w) + 2 * R:
            raise SystemExit(f"--canvas {canvas_px} is smaller than the frame + 2 x {R} px")
        canvas = make_canvas(scene, canvas_px, canvas_px, RESP)
        y0, x0 = (int(rng.integers(R, canvas_px - n - R + 1)) for n in (h, w))
    if gray:
        canvas = canvas.mean(axis=2)
    truth = canvas[y0:y0 + h, x0:x0 + w]

    def obs(k, dy=0, dx=0):
        rk = k.shape[0] // 2
        ys, xs = y0 + dy, x0 + dx
        return observe(blur_valid(canvas[ys - rk:ys + h + rk, xs - rk:xs + w + rk], k), sigma, rng)

    helpers = []
    for _ in range(n_helpers):
        kh = motion_kernel(helper_size or (kernel.shape[0] - 2), rng)
        shift = tuple(int(v) for v in rng.integers(-helper_shift, helper_shift + 1, size=2)) if helper_shift else (0, 0)
        helpers.append((obs(kh, *shift), kh, shift))
    return RESP.to_display(truth), obs(kernel), helpers


def psnr(a: np.ndarray, b: np.ndarray, crop: int = 0) -> float:
    if crop:
        a, b = a[crop:-crop, crop:-crop], b[crop:-crop, crop:-crop]
    return float(10 * np.log10(1.0 / np.mean((np.clip(a, 0, 1) - np.clip(b, 0, 1)) ** 2)))


def disp(lin: np.ndarray) -> np.ndarray:
    return RESP.to_display(lin)


def timed(fn, *a, **kw):
    t = time.perf_counter()
    out = fn(*a, **kw)
    return out, time.perf_counter() - t


def multi_frame(main, k, helpers, config, sigma=None):
    """Single-frame deblur of the helpers, then the penalised deblur of the main frame
    (shifted helpers are moved back exactly, with masks where they have no data)."""
    deb, masks = [], []
    for hb, hk, (dy, dx) in helpers:
        d = deconvolve(hb, hk, config, noise_std=sigma)
        h, w = d.shape[:2]
        aligned, mask = np.zeros_like(d), np.zeros((h, w), np.float32)
        dst = (slice(max(dy, 0), h + min(dy, 0)), slice(max(dx, 0), w + min(dx, 0)))
        src = (slice(max(-dy, 0), h + min(-dy, 0)), slice(max(-dx, 0), w + min(-dx, 0)))
        aligned[dst], mask[dst] = d[src], 1
        deb.append(aligned)
        masks.append(mask)
    mu = [1.0 / blurriness(hk) for _, hk, _ in helpers]
    shifted = any(shift != (0, 0) for _, _, shift in helpers)
    return deconvolve(main, k, config, helpers=deb, helper_weights=mu, noise_std=sigma,
                      helper_masks=masks if shifted else None)


# ----------------------------------------------------------------------------- commands

def cmd_quality(args):
    from skimage.restoration import richardson_lucy, wiener
    rng = np.random.default_rng(args.seed)
    cfg = DeconvConfig()
    shape = (args.size, args.size)
    rows = []
    print(f"quality: {len(args.scenes)} scenes x sizes {args.sizes}, {shape[0]}x{shape[1]} gray, "
          f"sigma={args.sigma}, 8-bit; PSNR dB full frame (display domain)")
    print(f"{'scene':10s} {'size':>4s} {'blurred':>8s} {'single':>7s} {'multi4':>7s} {'RL30':>7s} {'wiener':>7s} "
          f"{'t_kf':>6s} {'t_rl':>6s} {'t_wie':>6s} {'t_fft':>6s}")
    for scene in args.scenes:
        for size in args.sizes:
            k = motion_kernel(size, rng)
            truth, B, helpers = make_case(scene, k, shape, args.sigma, rng, n_helpers=4, helper_size=size)
            p_blur = psnr(disp(B), truth)
            deconvolve(B[:32, :32], np.ones((1, 1), np.float32), cfg)   # warm-up (w-solver tables)
            stats = {}
            single, t_kf = timed(deconvolve, B, k, cfg, stats=stats)
            # the solver's own transforms alone (its FFT floor), to compare Wiener's total with
            t_fft = fft_floor(stats["domain_shape"], stats["n_fft"], stats["n_ifft"], os.cpu_count(), repeat=3)
            multi = multi_frame(B, k, helpers, cfg)
            # baselines get the same help at the border: edge-replicated padding, then crop
            pad = k.shape[0]
            Bpad = np.pad(B, pad, mode="edge").astype(np.float64)
            crop = (slice(pad, -pad), slice(pad, -pad))
            rl, t_rl = timed(lambda: richardson_lucy(Bpad, k.astype(np.float64), num_iter=30, clip=False)[crop])
            best_w = -1.0
            t_w = np.inf
            for bal in (0.003, 0.01, 0.03, 0.1):       # oracle balance for wiener (its best)
                wi, t = timed(lambda: wiener(Bpad, k.astype(np.float64), bal, clip=False)[crop])
                t_w = min(t, t_w)
                best_w = max(best_w, psnr(disp(wi), truth))
            row = (p_blur, psnr(disp(single), truth), psnr(disp(multi), truth), psnr(disp(rl), truth), best_w,
                   t_kf, t_rl, t_w, t_fft)
            rows.append(row)
            print(f"{scene:10s} {size:4d} " + " ".join(f"{v:7.2f}" for v in row[:5]) + " "
                  + " ".join(f"{v:6.3f}" for v in row[5:]), flush=True)
    a = np.array(rows)
    m = a.mean(0)
    print(f"{'mean':10s} {'':4s} " + " ".join(f"{v:7.2f}" for v in m[:5]) + " " + " ".join(f"{v:6.3f}" for v in m[5:]))
    print(f"single - blurred: {m[1] - m[0]:+.2f} dB   multi4 - single: {m[2] - m[1]:+.2f} dB   "
          f"single - RL30: {m[1] - m[3]:+.2f} dB   single - wiener(oracle balance): {m[1] - m[4]:+.2f} dB")
    print(f"time ratio RL30/KF: {a[:, 6].sum() / a[:, 5].sum():.2f}   wiener/KF: {a[:, 7].sum() / a[:, 5].sum():.2f}"
          f"   (min over cases RL/KF {np.min(a[:, 6] / a[:, 5]):.2f}, wiener/KF {np.min(a[:, 7] / a[:, 5]):.2f})")
    print(f"wiener / KF's transforms alone (its FFT floor): {a[:, 7].sum() / a[:, 8].sum():.2f} "
          f"(per case {np.min(a[:, 7] / a[:, 8]):.2f}-{np.max(a[:, 7] / a[:, 8]):.2f}); KF's FFT floor is "
          f"{a[:, 8].sum() / a[:, 5].sum():.0%} of its time")


def cmd_boundary(args):
    """Full-frame vs interior PSNR per boundary mode, or per ``--variants`` (DeconvConfig
    keyword strings such as ``"boundary_momentum=1.0"``, ``"inner_iters=4"``), all on the
    same cases; the gap is also split by kernel size.

    ``--oracle`` adds a bound on what any boundary handling can reach: the frame is observed
    with an extra margin of ``ORACLE_MARGIN`` × the kernel radius (the same noise on the
    frame itself), deconvolved with the default config and cropped back to the frame, so
    the frame's border pixels are no longer at the edge of the data. Its interior − full
    gap is what remains from the scene content alone (border vs interior texture and the
    8-bit/noise floor), not from missing information. The cases then have a larger canvas
    margin, so their figures differ slightly from a run without ``--oracle``.

    ``--canvas N`` frames each case as a random crop of the scene scaled to an N px square
    (the border shows arbitrary content instead of the photograph's own border; ``--crops``
    cases per scene and kernel size). ``--helpers N`` adds, per variant, the multi-frame
    result with N helpers (other kernels of the same size, true alignment), which see the
    scene shifted by up to ``--helper-shift`` px."""
    rng = np.random.default_rng(args.seed)
    shape = (args.size, args.size)
    cases = []
    if args.oracle and (args.canvas or args.helpers):
        raise SystemExit("--oracle cannot be combined with --canvas or --helpers")
    for scene, size, _ in itertools.product(args.scenes, args.sizes, range(args.crops)):
        k = motion_kernel(size, rng)
        if args.oracle:
            r = k.shape[0] // 2
            e = ORACLE_MARGIN * r
            truth, Bx, _ = make_case(scene, k, (shape[0] + 2 * e, shape[1] + 2 * e), args.sigma, rng)
            truth = truth[e:e + shape[0], e:e + shape[1]]
            cases.append((truth, Bx[e:e + shape[0], e:e + shape[1]], k, size, (Bx, e)))
        else:
            truth, B, helpers = make_case(scene, k, shape, args.sigma, rng, canvas_px=args.canvas,
                                          n_helpers=args.helpers, helper_size=size, helper_shift=args.helper_shift)
            cases.append((truth, B, k, size, helpers or None))
    framing = "photo border" if not args.canvas else f"random crops of a {args.canvas} px canvas"
    print(f"boundary: full-frame PSNR vs interior PSNR (crop = 2 x kernel radius); {len(cases)} cases, "
          f"{shape[0]} px, framing: {framing}")
    if args.variants:
        variants = [(v or "default", eval(f"dict({v})", {"__builtins__": {}, "dict": dict})) for v in args.variants]
    else:
        variants = [(mode, {"boundary": mode}) for mode in ("masked", "replicate", "circular")]
    if args.oracle:
        variants.append(("oracle (observed margin)", None))
    sizes = sorted({c[3] for c in cases})
    runs = [(label, kw, multi) for label, kw in variants for multi in ((False, True) if args.helpers else (False,))]
    for label, kw, multi in runs:
        cfg = DeconvConfig(**(kw or {}))
        d = []
        t0 = time.perf_counter()
        for truth, B, k, size, ext in cases:
            if kw is None:
                Bx, e = ext
                out = disp(deconvolve(Bx, k, cfg)[e:e + B.shape[0], e:e + B.shape[1]])
            elif multi:
                out = disp(multi_frame(B, k, ext, cfg))
            else:
                out = disp(deconvolve(B, k, cfg))
            d.append((psnr(out, truth), psnr(out, truth, crop=k.shape[0]), size))
        t = time.perf_counter() - t0
        d = np.array(d)
        gap = d[:, 1] - d[:, 0]
        by_size = " ".join(f"{s}:{gap[d[:, 2] == s].mean():+.2f}" for s in sizes)
        if multi:
            label = f"{label}, {args.helpers} helpers"
        print(f"{label:28s} full {d[:, 0].mean():6.2f} interior {d[:, 1].mean():6.2f}  "
              f"interior-full mean {np.mean(gap):+.2f} max {np.max(gap):+.2f} dB"
              f"  time {t:.1f} s   gap by kernel px {by_size}", flush=True)


#: ``boundary --oracle``: observed margin around the frame, in kernel radii.
ORACLE_MARGIN = 3


def cmd_tune(args):
    rng = np.random.default_rng(args.seed)
    shape = (args.size, args.size)
    cases = {}
    for sigma in args.sigmas:
        cases[sigma] = []
        for scene in args.scenes:
            for size in args.sizes:
                k = motion_kernel(size, rng)
                truth, B, helpers = make_case(scene, k, shape, sigma, rng, n_helpers=4 if args.mu else 0,
                                              helper_size=size)
                cases[sigma].append((truth, B, k, helpers))
    for sigma, cs in cases.items():
        est = np.mean([estimate_noise_std(B) for _, B, _, _ in cs])
        print(f"sigma={sigma}: estimated {est:.4f}")
        for alpha in args.alphas:
            for lam in args.lams:
                cfg = DeconvConfig(alpha=alpha, lam=lam)
                if args.mu:
                    for mu in args.mus:
                        c2 = DeconvConfig(alpha=alpha, lam=lam, mu=mu)
                        p = np.mean([psnr(disp(multi_frame(B, k, h, c2)), t) for t, B, k, h in cs])
                        print(f"  alpha={alpha:.3f} lam={lam:8.1f} mu={mu:5.2f}  multi {p:6.2f}", flush=True)
                else:
                    p = np.mean([psnr(disp(deconvolve(B, k, cfg)), t) for t, B, k, _ in cs])
                    print(f"  alpha={alpha:.3f} lam={lam:8.1f}  single {p:6.2f}  lam*sigma^2={lam * sigma ** 2:.3f}",
                          flush=True)
        p = np.mean([psnr(disp(deconvolve(B, k, DeconvConfig())), t) for t, B, k, _ in cs])
        print(f"  default (lam=None, estimated sigma): {p:6.2f}")


def fft_floor(shape, n_fft, n_ifft, workers, repeat=3):
    """Time of ``n_fft`` rfft2 + ``n_ifft`` irfft2 at ``shape`` (best of ``repeat``)."""
    x = np.random.default_rng(0).random(shape, dtype=np.float32)
    X = sfft.rfft2(x, workers=workers)
    best = np.inf
    for _ in range(repeat):
        t = time.perf_counter()
        for _ in range(n_fft):
            sfft.rfft2(x, workers=workers)
        for _ in range(n_ifft):
            sfft.irfft2(X, s=shape, workers=workers)
        best = min(best, time.perf_counter() - t)
    return best


def cmd_speed(args):
    workers = args.workers or os.cpu_count()
    rng = np.random.default_rng(args.seed)
    k = motion_kernel(args.kernel, rng)
    print(f"speed: kernel {k.shape}, workers={workers}, cpu_count={os.cpu_count()}")
    print(f"{'frame':16s} {'domain':>12s} {'ffts':>9s} {'t_deconv':>9s} {'t_floor':>8s} {'ratio':>6s} {'peak MB':>8s}")
    cfg = DeconvConfig(workers=workers)
    for name, (h, w, c) in (("720x480 RGB", (480, 720, 3)), ("1080p gray", (1080, 1920, 1)),
                            ("1080p RGB", (1080, 1920, 3)), ("12MP gray", (3000, 4000, 1)),
                            ("12MP RGB", (3000, 4000, 3))):
        if name not in args.frames:
            continue
        img = make_canvas(args.scene, w, h, RESP)
        img = img.mean(axis=2) if c == 1 else img
        img = observe(np.stack([cv2.filter2D(img[..., i] if c > 1 else img, -1, k[::-1, ::-1])
                                for i in range(c)], -1).squeeze(), 0.01, rng)
        deconvolve(img[:64, :64], k, cfg)  # warm-up (tables, plans)
        stats = {}
        t_dec = np.inf
        for _ in range(args.repeat):                       # best of N: the machine is shared
            t = time.perf_counter()
            deconvolve(img, k, cfg, noise_std=0.01, stats=stats)
            t_dec = min(t_dec, time.perf_counter() - t)
        tracemalloc.start()
        deconvolve(img, k, cfg, noise_std=0.01)
        peak = tracemalloc.get_traced_memory()[1] / 2**20
        tracemalloc.stop()
        fl = c * fft_floor(stats["domain_shape"], stats["n_fft"], stats["n_ifft"], workers, repeat=args.repeat)
        nf = f"{stats['n_fft']}+{stats['n_ifft']}"
        print(f"{name:16s} {str(stats['domain_shape']):>12s} {nf:>9s} {t_dec:9.3f} {fl:8.3f} {t_dec / fl:6.2f} {peak:8.0f}",
              flush=True)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("command", choices=("quality", "speed", "boundary", "tune"))
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--size", type=int, default=256, help="square test image side (px)")
    p.add_argument("--sigma", type=float, default=0.01)
    p.add_argument("--scenes", nargs="+", default=list(SCENES[:4]))
    p.add_argument("--sizes", nargs="+", type=int, default=list(SIZES))
    p.add_argument("--sigmas", nargs="+", type=float, default=[0.01])
    p.add_argument("--alphas", nargs="+", type=float, default=[2 / 3])
    p.add_argument("--lams", nargs="+", type=float, default=[3000.0])
    p.add_argument("--mu", action="store_true", help="tune: sweep mu on multi-frame cases")
    p.add_argument("--mus", nargs="+", type=float, default=[0.5])
    p.add_argument("--workers", type=int, default=None)
    p.add_argument("--scene", default="astronaut", help="speed: scene")
    p.add_argument("--repeat", type=int, default=3, help="speed: best of N")
    p.add_argument("--kernel", type=int, default=25, help="speed: kernel size (px)")
    p.add_argument("--variants", nargs="*", default=None,
                   help='boundary: DeconvConfig keywords per variant, e.g. "" "boundary_momentum=1.0" "inner_iters=4"')
    p.add_argument("--oracle", action="store_true",
                   help="boundary: add the bound with the frame observed on a larger margin")
    p.add_argument("--canvas", type=int, default=None,
                   help="boundary: frames are random crops of the scene scaled to this square (px)")
    p.add_argument("--crops", type=int, default=1, help="boundary: cases per scene and kernel size")
    p.add_argument("--helpers", type=int, default=0,
                   help="boundary: also the multi-frame result with this many helpers (true alignment)")
    p.add_argument("--helper-shift", type=int, default=0,
                   help="boundary: helpers see the scene shifted by up to this many px (moved back exactly)")
    p.add_argument("--frames", nargs="+", default=["720x480 RGB", "1080p gray", "1080p RGB", "12MP gray", "12MP RGB"])
    args = p.parse_args(argv)
    {"quality": cmd_quality, "speed": cmd_speed, "boundary": cmd_boundary, "tune": cmd_tune}[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
