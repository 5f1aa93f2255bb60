"""Does an objective that changes near the frame edge close the border gap? (issue 6)

An independent, slow reference of the masked objective of ``phonedeblur.deconv``
(``λ/2‖M⊙(k⊛I − B)‖² + Σ ρ(x)(|∂x I|^α + |∂y I|^α)``, α = 2/3, the default β schedule and λ)
whose I-steps are solved *exactly* (preconditioned conjugate gradients, the circulant
``λ|K|² + β|D|²`` as preconditioner, float64), with a prior weight ``ρ(x)`` that may differ

* on the observed strip within one kernel radius of the frame edge (``--edge-rho``), where
  the data constrain the latent image from one side only, and
* on the unobserved margin of the solver's domain (``--margin-rho``).

ρ = 1 everywhere is the exact minimiser of the default objective: the bound that the fast
solver's (since removed, see docs/deconvolution.md) ``completion_steps`` approach. Cases as in ``bench_deconv.py boundary --canvas``.

    python benchmarks/boundary_prior.py --edge-rho 0.5 2 --margin-rho 0.25 0.5 2
"""
from __future__ import annotations

import argparse
import itertools
import sys
import time

import numpy as np
import scipy.fft as sfft

# bench_deconv is a sibling: Python puts the script's own folder first on the path
from bench_deconv import disp, make_case, motion_kernel, psnr
from phonedeblur.deconv import DeconvConfig, default_lambda, shrink


def exact_masked(B: np.ndarray, k: np.ndarray, lam: float, *, edge_rho: float = 1.0,
                 margin_rho: float = 1.0, cg_iters: int = 15, pad_px: int = 2) -> np.ndarray:
    """Masked HQS with exact I-steps and the prior weight map described in the module doc."""
    H, W = B.shape
    r = max(k.shape) // 2
    p = r + pad_px
    shp = (sfft.next_fast_len(H + 2 * p, real=True), sfft.next_fast_len(W + 2 * p, real=True))
    z = np.zeros(shp)
    z[:k.shape[0], :k.shape[1]] = k
    K = sfft.rfft2(np.roll(z, (-(k.shape[0] // 2), -(k.shape[1] // 2)), (0, 1)))
    fy = 2 - 2 * np.cos(2 * np.pi * np.arange(shp[0]) / shp[0])
    fx = 2 - 2 * np.cos(2 * np.pi * np.arange(shp[1] // 2 + 1) / shp[1])
    D2 = fy[:, None] + fx[None, :]
    frame = (slice(p, p + H), slice(p, p + W))
    M = np.zeros(shp)
    M[frame] = 1
    Bp = np.pad(B.astype(np.float64), ((p, shp[0] - H - p), (p, shp[1] - W - p)), mode="edge")
    yy, xx = np.mgrid[:H, :W]
    d = np.minimum(np.minimum(yy, H - 1 - yy), np.minimum(xx, W - 1 - xx))
    rho = np.full(shp, float(margin_rho))
    rho[frame] = np.where(d < r, edge_rho, 1.0)

    def conv(X, F):
        return sfft.irfft2(sfft.rfft2(X) * F, s=shp)

    rhs_data = lam * conv(M * Bp, np.conj(K))
    I = Bp.copy()
    for beta in DeconvConfig().betas():
        gx, gy = np.roll(I, -1, 1) - I, np.roll(I, -1, 0) - I
        wx, wy = np.zeros_like(gx), np.zeros_like(gy)
        for rv in np.unique(rho):                       # w-step with β/ρ per region
            sel = rho == rv
            wx[sel] = shrink(gx[sel].astype(np.float32), beta / rv, 2 / 3)
            wy[sel] = shrink(gy[sel].astype(np.float32), beta / rv, 2 / 3)
        rhs = rhs_data + beta * ((np.roll(wx, 1, 1) - wx) + (np.roll(wy, 1, 0) - wy))
        den = lam * (K.real ** 2 + K.imag ** 2) + beta * D2

        def A(X):
            return lam * conv(M * conv(X, K), np.conj(K)) + beta * conv(X, D2)

        x, res = I, rhs - A(I)
        zv = conv(res, 1 / den)
        pv, rz = zv.copy(), np.vdot(res, zv)
        for _ in range(cg_iters):
            Ap = A(pv)
            a = rz / np.vdot(pv, Ap)
            x, res = x + a * pv, res - a * Ap
            zv = conv(res, 1 / den)
            rz, rz_old = np.vdot(res, zv), rz
            pv = zv + (rz / rz_old) * pv
        I = x
    return I[frame].astype(np.float32)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenes", nargs="+", default=["camera", "astronaut", "coffee", "rocket", "chelsea", "brick",
                                                    "immunohistochemistry", "gravel"])
    p.add_argument("--sizes", nargs="+", type=int, default=[5, 10, 20, 30, 40])
    p.add_argument("--size", type=int, default=384)
    p.add_argument("--canvas", type=int, default=512)
    p.add_argument("--sigma", type=float, default=0.01)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--edge-rho", nargs="*", type=float, default=[0.5, 2.0])
    p.add_argument("--margin-rho", nargs="*", type=float, default=[0.5, 2.0])
    args = p.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    cases = []
    for scene, size in itertools.product(args.scenes, args.sizes):
        k = motion_kernel(size, rng)
        truth, B, _ = make_case(scene, k, (args.size, args.size), args.sigma, rng, canvas_px=args.canvas)
        cases.append((truth, B, k, size))
    variants = [("exact, rho 1", {})] + [(f"edge strip rho {v:g}", {"edge_rho": v}) for v in args.edge_rho] \
        + [(f"margin rho {v:g}", {"margin_rho": v}) for v in args.margin_rho]
    print(f"{len(cases)} cases, {args.size} px random crops of a {args.canvas} px canvas, sigma {args.sigma}; "
          f"gap = interior (crop = kernel size) - full-frame PSNR")
    for name, kw in variants:
        t0 = time.perf_counter()
        d = np.array([(psnr(o, t), psnr(o, t, crop=k.shape[0]), s) for t, B, k, s in cases
                      for o in [disp(exact_masked(B, k, default_lambda(args.sigma), **kw))]])
        gap = d[:, 1] - d[:, 0]
        by = " ".join(f"{s}:{gap[d[:, 2] == s].mean():+.2f}" for s in args.sizes)
        print(f"{name:20s} full {d[:, 0].mean():6.2f} interior {d[:, 1].mean():6.2f} gap {gap.mean():+.2f} "
              f"(by kernel px {by})  {time.perf_counter() - t0:.0f} s", flush=True)


if __name__ == "__main__":
    sys.exit(main())
