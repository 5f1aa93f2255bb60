"""The solver: the β continuation of half-quadratic splitting on one periodic domain, and :func:`deconvolve`.

Model and objective ([KF09] eq. 1 plus the multi-frame penalty of seed 001, "extension to
multiple frames")::

    E(I) = λ/2 ‖M ⊙ (k ⊛ I − B)‖²  +  λμ/2 Σ_i (μ_i/Σ_j μ_j) ‖m_i ⊙ (I − I_i)‖²  +  Σ_x |∂x I|^α + |∂y I|^α

Half-quadratic splitting ([KF09] eq. 2) introduces auxiliary gradients ``w`` with a coupling
``β/2 ‖∇I − w‖²`` and alternates the w-step (:mod:`.prior`) and the I-step
(:mod:`.spectral`), with the boundary completion (:mod:`.boundary`) between them, while
``β`` grows geometrically (``beta0 · beta_rate^n`` up to ``beta_max``). Colour images are
deconvolved per channel (one batched solve while the stack is small).

Helper masks: where helper ``i`` has no data (``m_i = 0``), its term is completed with the
main frame's own single-frame estimate ``I_0``: ``H = Σ_i w_i (m_i⊙I_i + (1−m_i)⊙I_0)``, so
the penalty weight stays spatially uniform (one FFT-diagonal term) while pixels no helper
covers are pulled only towards what the main frame alone gives (completing with the
current iterate instead acts as a proximal brake, measured in docs/deconvolution.md).
Outside the image the helper term is completed with the current iterate.

Joint data terms (``observations``, the alternative to the penalty): each helper's own
observation ``B_j``, warped to the main frame, with its own kernel ``k_j`` and weight
``λ_j`` enters the objective as one more masked data term ([CJLS09] eq. 3, the multi-image
data term of Cai, Ji, Liu, Shen; the same as Šroubek–Milanfar's multichannel fidelity)::

    E(I) = λ/2 ‖M ⊙ (k ⊛ I − B)‖²  +  Σ_j λ_j/2 ‖M_j ⊙ (k_j ⊛ I − B_j)‖²  +  Σ_x |∂x I|^α + |∂y I|^α

A blurrier helper then adds what its kernel keeps instead of pulling towards its (worse)
deblurred estimate. Each helper's mask ``M_j`` (its valid, observed, agreeing pixels and
the band outside the tile) is handled like the main frame's: majorise–minimise with the
completion ``B̃_j = M_j⊙B_j + (1−M_j)⊙(k_j⊛I_t)`` (extrapolated with the same momentum as
the main frame's band), one forward and one inverse FFT per helper and β step
(:class:`ObservationTerms`). The I-step denominator gains ``Σ_j λ_j |K_j|²``.

[KF09] D. Krishnan, R. Fergus, "Fast image deconvolution using hyper-Laplacian priors", NIPS 2009.
[CJLS09] J.-F. Cai, H. Ji, C. Liu, Z. Shen, "Blind motion deblurring using multiple images",
J. Comput. Phys. 228 (2009).
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np
import scipy.fft as sfft

from ..errors import ValidationError
from .boundary import COMPLETIONS, BandCompletion, FFTCompletion, band_is_small
from .config import DeconvConfig
from .noise import default_lambda, estimate_noise_std
from .parallel import THREAD_MIN_PIXELS, min_max, run_rows
from .prior import table_vmax, w_div_rows, w_table
from .spectral import check_kernel, otf, spectral_rows

#: Largest channels × domain pixels solved as one batch (bounds peak memory).
BATCH_PIXELS = 8_000_000


class Solver:
    """Per-kernel precomputation shared by all channels of one image (or tile).

    The observed ``(H, W)`` image sits at rows ``py:py+H``, columns ``px:px+W`` of a
    periodic ``shape`` domain (larger by the kernel radius plus ``config.pad_px``, rounded
    up to a fast FFT length); the rest is the unobserved *band*. :meth:`solve` runs the β
    continuation: per β the w-step (:mod:`.prior`), the boundary completion
    (:mod:`.boundary`, ``completion`` picks the variant) and the FFT I-step
    (:mod:`.spectral`).

    Parameters
    ----------
    shape : (H, W)
    kernel : odd float32 kernel, sum 1
    config : DeconvConfig
    lam, mu_eff : float
        λ and the multi-frame penalty weight (0 without helpers).
    data_mask : (H, W) float32 or None
        Observed pixels (None: all); holes force the FFT completion.
    completion : {"auto", "band", "fft"}
        ``"band"`` falls back to ``"fft"`` where the strips cannot be used (observed block
        not larger than the kernel, or a data mask).
    thread_min_pixels : int
        Smallest channels × domain pixels for which the pixel work is split over
        ``config.workers`` threads.
    """

    def __init__(self, shape, kernel, config: DeconvConfig, lam: float, mu_eff: float, *, data_mask=None,
                 completion: str = "auto", thread_min_pixels: int = THREAD_MIN_PIXELS, radius=None):
        if completion not in COMPLETIONS:
            raise ValidationError(f"completion must be one of {COMPLETIONS}, got {completion!r}")
        self.H, self.W = shape
        k = kernel
        self.config = config
        self.thread_min_pixels = int(thread_min_pixels)
        self.workers = config.workers if config.workers is not None else (os.cpu_count() or 1)
        self.ry, self.rx = k.shape[0] // 2, k.shape[1] // 2
        # the band is as wide as the largest kernel that reads it (``radius``: the helpers'
        # kernels of a joint solve); by default the main kernel's
        by, bx = (self.ry, self.rx) if radius is None else (max(self.ry, int(radius[0])), max(self.rx, int(radius[1])))
        if config.boundary == "circular":
            self.py, self.px = 0, 0
            self.shape = (self.H, self.W)
        else:
            self.py, self.px = by + config.pad_px, bx + config.pad_px
            self.shape = (sfft.next_fast_len(self.H + 2 * self.py, real=True),
                          sfft.next_fast_len(self.W + 2 * self.px, real=True))
        self.lam, self.mu_eff = lam, mu_eff
        self.k = k
        self.k_flip = np.ascontiguousarray(k[::-1, ::-1])
        self.kk = cv2.filter2D(np.pad(k, ((self.ry,) * 2, (self.rx,) * 2)), cv2.CV_32F, k,
                               borderType=cv2.BORDER_CONSTANT)   # kᵀ⋆k (autocorrelation, zero-phase)
        self.K = otf(k, self.shape, self.workers)
        self.Kc_lam = np.conj(self.K) * np.float32(lam)
        self.K2_lam = ((self.K.real ** 2 + self.K.imag ** 2) * np.float32(lam)).astype(np.float32)
        h_, w_ = self.shape       # |Dy|² + |Dx|² = fy[:, None] + fx[None, :] (separable)
        self.fy = (2 - 2 * np.cos(2 * np.pi * np.arange(h_) / h_)).astype(np.float32)
        self.fx = (2 - 2 * np.cos(2 * np.pi * np.arange(w_ // 2 + 1) / w_)).astype(np.float32)
        self.betas = config.betas()
        self.n_fft = 1  # the kernel's OTF
        self.n_ifft = 0
        # the boundary completion: band strips need the observed block larger than the
        # kernel and no holes inside the frame (those are completed on the whole domain)
        self.completion = None
        if config.boundary == "masked":
            band_ok = self.H > 2 * self.ry + 1 and self.W > 2 * self.rx + 1 and data_mask is None and radius is None
            if completion == "auto":
                band = band_ok and band_is_small(self.shape, self.H, self.W, self.ry, self.rx)
            else:
                band = band_ok and completion == "band"
            unobserved = None if data_mask is None else 1 - self.embed(np.asarray(data_mask, np.float32), "zero")
            self.completion = BandCompletion(self) if band else FFTCompletion(self, unobserved)

    def _fft(self, x):
        self.n_fft += 1 if x.ndim == 2 else x.shape[0]
        return sfft.rfft2(x, workers=self.workers)

    def _ifft(self, X, overwrite=False):
        self.n_ifft += 1 if X.ndim == 2 else X.shape[0]
        return sfft.irfft2(X, s=self.shape, workers=self.workers, overwrite_x=overwrite)

    def embed(self, img: np.ndarray, fill: str) -> np.ndarray:
        """Place ``(..., H, W)`` images at (py, px) of the domain, filling the rest."""
        ph, pw = self.shape
        top, left = self.py, self.px
        lead = ((0, 0),) * (img.ndim - 2)
        out = np.pad(img, lead + ((top, ph - self.H - top), (left, pw - self.W - left)),
                     mode="edge" if fill == "edge" else "constant")
        return np.ascontiguousarray(out, dtype=np.float32)

    def _pixel_step(self, I, D, table, inv_h, n, pool, scratches, extra=None):
        """``D = β ∂ᵀ w*(∂I)`` for every channel (plus ``extra ⊙ I``), rows split over threads."""
        def part(t, r0, r1):
            for c in range(I.shape[0]):
                ex = None if extra is None else (extra, I[c])
                w_div_rows(I[c], D[c], r0, r1, table, inv_h, n, scratches[t], ex)

        run_rows(pool, len(scratches), I.shape[1], part)

    def solve(self, B: np.ndarray, helper_target=None, helper_cover=None, init=None, observations=None) -> np.ndarray:
        """Deconvolve a stack of channels ``(C, H, W)`` (all with this kernel).

        ``helper_target``: ``(C, H, W)`` Σ w_i m_i I_i; ``helper_cover``: ``(H, W)``
        Σ w_i m_i, or None when every helper covers every pixel.
        ``init``: ``(C, H, W)`` starting estimate (e.g. the single-frame result before a
        multi-frame solve): the continuation then starts there and skips its first
        ``config.warm_start_betas`` β values (× ``inner_iters`` alternations; at least
        one alternation remains); the others take ``config.warm_inner_iters``
        alternations each where that is set.
        ``observations``: the helpers' joint data terms, an :class:`ObservationTerms` of
        this solver (module docstring, *Joint data terms*), or None.

        Per β: the w-step and ``β ∂ᵀw`` by table lookup on row chunks (threads share the
        rows when the stack is large), the boundary completion, then one ``rfft2``, the
        diagonal division and one ``irfft2`` (two more transforms for the FFT completion).
        """
        cfg = self.config
        alpha, lam, mu = cfg.alpha, self.lam, self.mu_eff
        comp = self.completion
        g_cfg = float(cfg.boundary_momentum)
        Bp = self.embed(B, "edge")
        I = Bp
        betas = self.betas
        if init is not None:
            I = self.embed(init, "edge")
            if cfg.warm_inner_iters is None or cfg.warm_inner_iters == cfg.inner_iters:
                betas = betas[min(cfg.warm_start_betas * cfg.inner_iters, len(betas) - 1):]
            else:                       # the β values after the skipped ones, each warm_inner_iters times
                values = betas[::cfg.inner_iters]
                values = values[min(cfg.warm_start_betas, len(values) - 1):]
                betas = [b for b in values for _ in range(cfg.warm_inner_iters)]
        if comp is not None:
            Bz = self.embed(B, "zero")
            if getattr(comp, "unobserved", None) is not None:
                Bz *= 1 - comp.unobserved
            N0 = self._fft(Bz)
            del Bz
            comp.start(Bp, None if init is None else I)
        else:
            N0 = self._fft(Bp)
        N0 *= self.Kc_lam
        use_helpers = helper_target is not None and mu > 0
        extra = None
        if use_helpers:
            A = self.embed(helper_target, "zero")
            if helper_cover is None and (self.py or self.px):
                helper_cover = np.ones(B.shape[-2:], np.float32)
            if helper_cover is not None:            # masked helper penalty (MM completion)
                extra = (1 - self.embed(helper_cover, "zero")) * np.float32(lam * mu)
            FA = self._fft(A)
            del A
            FA *= np.float32(lam * mu)
            N0 += FA
            del FA
        obs = observations
        if obs is not None:
            N0 += obs.constant()
            obs.start(I)
        D = np.empty_like(I)
        base_den = self.K2_lam + np.float32(lam * mu if use_helpers else 0.0)
        if obs is not None:
            base_den = base_den + obs.den
        nt = self.workers if I.size >= self.thread_min_pixels else 1
        scratches = [{} for _ in range(max(1, min(nt, I.shape[1] // 8)))]
        pool = ThreadPoolExecutor(max_workers=len(scratches)) if len(scratches) > 1 else None
        if cfg.i_step == "cg" and comp is not None and obs is None:
            try:
                I = self._solve_cg(I, betas, N0, base_den, extra, pool, scratches)
            finally:
                if pool is not None:
                    pool.shutdown()
            return I[:, self.py:self.py + self.H, self.px:self.px + self.W]
        try:
            nt = len(scratches)
            lo, hi = min_max(I, pool, nt)
            for it, beta in enumerate(betas):
                last = it == len(betas) - 1
                table, inv_h, n = w_table(float(alpha), float(beta), table_vmax(lo, hi))
                # momentum above 1 only across a β increase: at a repeated β the operator is
                # fixed and an extrapolation > 1 diverges (measured, docs/deconvolution.md)
                gamma = g_cfg if it == 0 or beta != betas[it - 1] else min(g_cfg, 1.0)
                self._pixel_step(I, D, table, inv_h, n, pool, scratches, extra)
                num = None if comp is None else comp.numerator(D, gamma)
                FD = self._fft(D)
                if obs is not None:
                    FD += obs.numerator(gamma)
                run_rows(pool, nt, FD.shape[1],
                         lambda t, a, b: spectral_rows(FD, N0, num, self.Kc_lam, base_den, self.fy, self.fx,
                                                       beta, a, b))
                del num
                if comp is not None and not last:
                    comp.keep(FD)
                if obs is not None and not last:
                    obs.keep(FD)
                I = self._ifft(FD, overwrite=True)
                del FD
                if last:
                    break
                lo, hi = min_max(I, pool, nt)
                if comp is not None:
                    comp.advance(I)
                if obs is not None:
                    obs.advance()
        finally:
            if pool is not None:
                pool.shutdown()
        return I[:, self.py:self.py + self.H, self.px:self.px + self.W]


    def unobserved(self) -> np.ndarray:
        """``1 − M`` on the domain, ``(Hp, Wp)`` float32: the band outside the image and the
        data mask's holes inside it."""
        u = getattr(self.completion, "unobserved", None)
        if u is None:
            u = 1 - self.embed(np.ones((self.H, self.W), np.float32), "zero")
        return u

    def _solve_cg(self, I, betas, N0, base_den, extra, pool, scratches):
        """The β continuation with the I-step solved by preconditioned conjugate gradients
        (``DeconvConfig.i_step="cg"``); returns the domain-sized iterate.

        *CG I-step.* At fixed β and ``w`` the I-step minimises the masked quadratic whose
        normal equations are ``A I = b`` with (spectra; ``U = 1 − M`` on the domain, ``E``
        the helper-cover term of the penalty, ``P`` the FFT-diagonal I-step operator of
        [KF09] eq. 3)::

            A X = P X − λ conj(K) F(U ⊙ F⁻¹(K X)) − F(E ⊙ F⁻¹ X),
            P   = λ|K|² + λμ + β(|Dx|² + |Dy|²),     b = N0 + F(β ∂ᵀw)

        (``A = λKᵀMK + β∇ᵀ∇ + λμ (1 − E/λμ)``: symmetric positive definite). One
        majorise–minimise step of :mod:`.boundary` is ``X ← X + P⁻¹(b − A X)``, a
        Richardson step with preconditioner ``P``; here ``config.cg_iters`` steps of
        conjugate gradients with the same preconditioner (Hestenes–Stiefel PCG, warm
        started from the current iterate) take its place, each two transforms (four with
        ``E``). The CG runs on the rfft2 half-spectrum with the real inner product
        ``⟨x, y⟩ = Σ_rfft c_u Re(conj(X) Y)`` (``c_u`` = 1 on the columns without a mirror
        image, 2 elsewhere), which equals ``N ⟨x, y⟩`` in the image domain, so the
        iterates are those of the spatial PCG. Channels are independent systems.
        """
        cfg = self.config
        alpha = float(cfg.alpha)
        U = self.unobserved()
        K, Kc_lam = self.K, self.Kc_lam
        nt = len(scratches)
        Wp = self.shape[1]
        C = I.shape[0]
        single = [0, -1] if Wp % 2 == 0 else [0]       # rfft columns without a mirror image

        def dot(a, b):
            """``⟨a, b⟩`` per channel, ``(C,)`` float64 (BLAS dots of the interleaved parts)."""
            av, bv = a.reshape(C, -1).view(np.float32), b.reshape(C, -1).view(np.float32)
            out = np.empty(C)
            for c in range(C):
                e = a[c][:, single].ravel()
                f = b[c][:, single].ravel()
                out[c] = 2.0 * float(np.dot(av[c], bv[c])) - float(np.vdot(e, f).real)
            return out

        def mul_real(X, r, out=None):
            """``X ⊙ r`` for complex64 ``X`` and a real float32 ``r`` (no complex promotion of ``r``)."""
            out = np.empty_like(X) if out is None else out
            np.multiply(X.view(np.float32).reshape(X.shape + (2,)), r[..., None],
                        out=out.view(np.float32).reshape(X.shape + (2,)))
            return out

        def apply_A(X, P):
            KX = self._ifft(X * K, overwrite=True)
            KX *= U
            out = self._fft(KX)
            del KX
            out *= -Kc_lam
            if extra is not None:
                x = self._ifft(X)
                x *= extra
                out -= self._fft(x)
            out += mul_real(X, P)
            return out

        D = np.empty_like(I)
        X = self._fft(I)
        n_cg = int(cfg.cg_iters)
        R = FD_prev = None
        fyx = self.fy[:, None] + self.fx[None, :]
        for it, beta in enumerate(betas):
            lo, hi = min_max(I, pool, nt)
            table, inv_h, n = w_table(alpha, float(beta), table_vmax(lo, hi))
            self._pixel_step(I, D, table, inv_h, n, pool, scratches, None)
            FD = self._fft(D)
            den = base_den + np.float32(beta) * fyx
            inv_den = np.reciprocal(den)
            if R is None:               # r = b − A x once; later by recurrence (no transforms)
                R = FD + N0
                R -= apply_A(X, den)
            else:                       # b and A change by β∂ᵀw and (β − β_prev)|D|²
                R += FD
                R -= FD_prev
                dX = mul_real(X, fyx * np.float32(beta - beta_prev))
                R -= dX
                del dX
            FD_prev, beta_prev = FD, beta
            Z = mul_real(R, inv_den)
            Pd = Z.copy()
            rz = dot(R, Z)
            for k in range(n_cg):
                Q = apply_A(Pd, den)
                pq = dot(Pd, Q)
                a = np.where(pq > 0, rz / np.where(pq > 0, pq, 1), 0.0).astype(np.float32)[:, None, None]
                X += a * Pd
                R -= a * Q
                if k == n_cg - 1:
                    break
                mul_real(R, inv_den, out=Z)
                rz_new = dot(R, Z)
                b_ = np.where(rz > 0, rz_new / np.where(rz > 0, rz, 1), 0.0).astype(np.float32)[:, None, None]
                Pd *= b_
                Pd += Z
                rz = rz_new
            del Z, Pd, Q
            I = self._ifft(X)
        return I


class ObservationTerms:
    """The helpers' data terms ``Σ_j λ_j/2 ‖M_j ⊙ (k_j ⊛ I − B_j)‖²`` of a joint solve on one domain.

    Majorise–minimise per helper (module docstring, *Joint data terms*): the I-step
    numerator gains ``Σ_j λ_j conj(K_j) F(M_j⊙B_j)`` (constant, :meth:`constant`) and
    ``Σ_j λ_j conj(K_j) F(C_j)`` with the completion
    ``C_j = (1−M_j)⊙(k_j⊛I_t + γ(k_j⊛I_t − k_j⊛I_{t−1}))`` (:meth:`numerator`), the
    denominator ``Σ_j λ_j |K_j|²`` (:attr:`den`).

    Parameters
    ----------
    solver : Solver
        Its domain must be padded by the largest helper kernel's radius (``radius=``).
    terms : list of (B_j, M_j, k_j, λ_j)
        ``B_j``: ``(C, H, W)`` float32 helper observation in the main frame's geometry;
        ``M_j``: ``(H, W)`` float32 weights in [0, 1] (None: all observed); ``k_j``: odd
        kernel with sum 1; ``λ_j`` > 0.
    """

    def __init__(self, solver: Solver, terms):
        self.s = solver
        self.K, self.Kc_lam, self.unobserved, self.MB = [], [], [], []
        self.den = np.zeros_like(solver.K2_lam)
        for Bj, Mj, kj, lj in terms:
            band_y, band_x = solver.py - solver.config.pad_px, solver.px - solver.config.pad_px
            if solver.config.boundary != "circular" and (kj.shape[0] // 2 > band_y or kj.shape[1] // 2 > band_x):
                raise ValidationError(f"helper kernel {kj.shape} does not fit the solve domain {solver.shape}")
            K = otf(kj, solver.shape, solver.workers)
            self.K.append(K)
            self.Kc_lam.append(np.conj(K) * np.float32(lj))
            self.den += ((K.real ** 2 + K.imag ** 2) * np.float32(lj)).astype(np.float32)
            m = np.ones((solver.H, solver.W), np.float32) if Mj is None else np.asarray(Mj, np.float32)
            md = solver.embed(m, "zero")
            self.unobserved.append(1 - md)
            self.MB.append(solver.embed(np.asarray(Bj, np.float32) * m, "zero"))
        self.KI = self.KI_prev = None
        self.KFD = None

    def __len__(self):
        return len(self.K)

    def constant(self):
        """``Σ_j λ_j conj(K_j) F(M_j⊙B_j)``, ``(C, Hp, Wf)`` complex64."""
        out = None
        for Kc, MB in zip(self.Kc_lam, self.MB):
            F = self.s._fft(MB)
            F *= Kc
            out = F if out is None else out + F
        self.MB = None
        return out

    def start(self, I0: np.ndarray) -> None:
        """``k_j⊛I₀`` for the first completion (``I₀``: the domain-embedded start)."""
        F0 = self.s._fft(I0)
        self.KI = [self.s._ifft(F0 * K) for K in self.K]
        self.KI_prev = None

    def numerator(self, gamma: float):
        """``Σ_j λ_j conj(K_j) F(C_j)`` for this β step (advances the momentum history)."""
        out = None
        for n, (Kc, U) in enumerate(zip(self.Kc_lam, self.unobserved)):
            C = self.KI[n] * U
            if gamma and self.KI_prev is not None:
                C += np.float32(gamma) * U * (self.KI[n] - self.KI_prev[n])
            F = self.s._fft(C)
            F *= Kc
            out = F if out is None else out + F
        self.KI_prev = self.KI
        return out

    def keep(self, FD: np.ndarray) -> None:
        """The divided spectrum ``F(I_{t+1})`` (before its inverse transform): ``K_j F(I_{t+1})``."""
        self.KFD = [FD * K for K in self.K]

    def advance(self) -> None:
        """``k_j⊛I_{t+1}`` for the next completion."""
        self.KI = [self.s._ifft(X, overwrite=True) for X in self.KFD]
        self.KFD = None


def deconvolve(blurred: np.ndarray, kernel: np.ndarray, config: DeconvConfig = DeconvConfig(), *,
               helpers=None, helper_weights=None, helper_masks=None, noise_std: float | None = None,
               main_estimate=None, data_mask=None, completion: str = "auto",
               stats: dict | None = None) -> np.ndarray:
    """Non-blind deconvolution of a uniformly blurred image ([KF09] with the seed-001
    multi-frame penalty and a non-circular boundary; see the module docstring).

    Parameters
    ----------
    blurred : (H, W) or (H, W, 3) float32
        Linear intensity (apply :meth:`GammaResponse.to_linear` first), ~[0, 1].
    kernel : (2r+1, 2c+1) float
        Blur kernel (normalised here to sum 1), convention of the module docstring.
    config : DeconvConfig
    helpers : list of arrays shaped like ``blurred``, optional
        Aligned deblurred helper images ``I_i`` (same space: linear intensity).
    helper_weights : list of float, optional
        ``μ_i`` (default all 1); the pipeline's are ``1/blurriness(k_i)``
        (:func:`phonedeblur.kernels.blurriness`). Only ratios matter; the overall strength
        is ``config.mu``.
    helper_masks : list of (H, W) arrays, optional
        1 where helper ``i`` has data, 0 where not (fractional values allowed). Where the
        masks leave a pixel uncovered, the helper target there is the main frame's own
        single-frame estimate (module docstring, *Helper masks*).
    noise_std : float, optional
        Noise std of ``blurred`` (linear units) for the default λ; estimated if None.
    main_estimate : array shaped like ``blurred``, optional
        Single-frame deconvolution of ``blurred`` (the pipeline has it from its first
        pass); computed here when helper masks need it and it is not given.
    data_mask : (H, W) array, optional
        1 where ``blurred`` was observed, 0 where not (e.g. where a rolling-shutter
        rectification had no source pixel; fractional values weigh the data). Unobserved
        pixels are handled like the band outside the frame (majorise–minimise completion;
        their values in ``blurred`` only start the iteration). Needs ``boundary="masked"``.
    completion : {"auto", "band", "fft"}
        Which variant computes the boundary completion (:mod:`.boundary`): the same
        minimiser either way; ``"auto"`` (what the pipeline uses) picks the faster by strip
        area, ``"fft"`` is the reference.
    stats : dict, optional
        Filled with ``domain_shape``, ``n_fft``, ``n_ifft`` (transforms per channel), ``lam``.

    Returns
    -------
    (H, W) or (H, W, 3) float32
        The latent image estimate, not clipped.

    Examples
    --------
    >>> import numpy as np
    >>> from scipy.signal import convolve
    >>> rng = np.random.default_rng(0)
    >>> sharp = rng.random((64, 64)).astype(np.float32)
    >>> k = np.zeros((5, 5), np.float32); k[2, :] = 0.2
    >>> out = deconvolve(convolve(sharp, k, mode="same").astype(np.float32), k, noise_std=0.01)
    >>> out.shape, out.dtype
    ((64, 64), dtype('float32'))
    """
    B = np.asarray(blurred, dtype=np.float32)
    if B.ndim not in (2, 3) or B.shape[0] < 2 or B.shape[1] < 2:
        raise ValidationError(f"deconvolve: blurred must be (H, W) or (H, W, C), got shape {B.shape}")
    if not np.all(np.isfinite(B)):
        raise ValidationError("deconvolve: blurred image has non-finite values")
    k = check_kernel(kernel, "deconvolve")
    if config.boundary == "circular" and (k.shape[0] > B.shape[0] or k.shape[1] > B.shape[1]):
        raise ValidationError(f"deconvolve: kernel {k.shape} larger than the image {B.shape[:2]}")
    if config.lam is not None:
        lam = float(config.lam)
    else:
        lam = default_lambda(estimate_noise_std(B) if noise_std is None else noise_std)
    target = cover = None
    if helpers is not None and len(helpers) > 0:
        target, cover = _helper_target(B, helpers, helper_weights, helper_masks)
        if cover is not None:
            # Where helpers lack data, complete the target with the main frame's own
            # single-frame estimate (its penalty-free optimum), so the penalty is neutral
            # there; see "Helper masks" in the module docstring.
            if main_estimate is None:
                main_estimate = deconvolve(B, k, config, noise_std=noise_std if config.lam is None else None,
                                           completion=completion)
            I0 = np.asarray(main_estimate, dtype=np.float32)
            if I0.shape != B.shape:
                raise ValidationError(f"main_estimate has shape {I0.shape}, expected {B.shape}")
            target += (1 - cover)[..., None] * (I0[..., None] if I0.ndim == 2 else I0)
    mask = check_data_mask(data_mask, B.shape[:2], config.boundary)
    return deconvolve_with_target(B, k, config, lam, target, data_mask=mask, main_estimate=main_estimate,
                                  completion=completion, stats=stats)


def deconvolve_with_target(B: np.ndarray, k: np.ndarray, config: DeconvConfig, lam: float, target=None, *,
                           data_mask=None, main_estimate=None, completion: str = "auto",
                           stats: dict | None = None, observations=None) -> np.ndarray:
    """The solve of :func:`deconvolve` after its checks (and :func:`deconvolve_tiles`' per tile).

    ``B``: ``(H, W[, C])`` finite float32; ``k``: a checked kernel (sum 1); ``lam``: λ;
    ``target``: ``(H, W, C)`` float32 (``C`` = 1 for a 2-D ``B``), the complete helper
    target ``Σ_i w_i (m_i⊙I_i + (1 − m_i)⊙I_0)`` (weights normalised), or None for a
    single-frame solve; ``data_mask``: checked (:func:`check_data_mask`) or None;
    ``main_estimate``: with a target and ``config.warm_start_betas`` > 0, the multi-frame
    continuation starts from it (see :meth:`Solver.solve`).
    ``observations``: the helpers' joint data terms (module docstring, *Joint data
    terms*), a list of ``(B_j, M_j, k_j, λ_j)``: ``B_j`` shaped like ``B`` (the helper's
    observation warped to the main frame), ``M_j`` ``(H, W)`` weights in [0, 1] or None,
    ``k_j`` a checked kernel, ``λ_j`` > 0; with ``main_estimate`` the solve is warm-started
    as a multi-frame one.
    """
    Bc = B[..., None] if B.ndim == 2 else B
    mu_eff = 0.0 if target is None else float(config.mu)
    obs = list(observations) if observations else []
    radius = None
    if obs:
        radius = (max(o[2].shape[0] for o in obs) // 2, max(o[2].shape[1] for o in obs) // 2)
    solver = Solver(B.shape[:2], k, config, lam, mu_eff, data_mask=data_mask, completion=completion, radius=radius)
    nch = Bc.shape[2]
    planes = np.ascontiguousarray(np.moveaxis(Bc, 2, 0))
    tplanes = None if target is None else np.ascontiguousarray(np.moveaxis(target, 2, 0))
    init = None
    if (target is not None or obs) and main_estimate is not None and config.warm_start_betas > 0:
        I0 = np.asarray(main_estimate, dtype=np.float32)
        if I0.shape != B.shape:
            raise ValidationError(f"main_estimate has shape {I0.shape}, expected {B.shape}")
        init = np.ascontiguousarray(np.moveaxis(I0[..., None] if I0.ndim == 2 else I0, 2, 0))
    # channels share one batched solve while the stack is small; big frames go one by one
    step = nch if nch * solver.shape[0] * solver.shape[1] <= BATCH_PIXELS else 1
    out = np.empty(Bc.shape, np.float32)
    for c0 in range(0, nch, step):
        sl = slice(c0, c0 + step)
        terms = None
        if obs:
            terms = ObservationTerms(solver, [(np.moveaxis(o[0][..., None] if o[0].ndim == 2 else o[0], 2, 0)[sl],
                                               o[1], o[2], o[3]) for o in obs])
        res = solver.solve(planes[sl], None if tplanes is None else tplanes[sl], None,
                           None if init is None else init[sl], terms)
        out[..., sl] = np.moveaxis(res, 0, 2)
    if stats is not None:
        stats.update(domain_shape=solver.shape, lam=lam, channels=nch,
                     n_fft=1 + (solver.n_fft - 1) // nch, n_ifft=solver.n_ifft // nch)
    return out[..., 0] if B.ndim == 2 else out


def check_data_mask(data_mask, shape, boundary):
    """The data mask as float32 in [0, 1], or None where it observes every pixel."""
    if data_mask is None:
        return None
    m = np.asarray(data_mask, dtype=np.float32)
    if m.shape != tuple(shape):
        raise ValidationError(f"data_mask has shape {m.shape}, expected {tuple(shape)}")
    if not np.all(np.isfinite(m)) or m.min() < 0 or m.max() > 1:
        raise ValidationError("data_mask must be finite values in [0, 1]")
    if m.min() >= 1:
        return None
    if boundary != "masked":
        raise ValidationError(f"data_mask needs boundary='masked', got {boundary!r}")
    if m.max() <= 0:
        raise ValidationError("data_mask marks no pixel as observed")
    return m


def frame_helper_terms(shape, helpers, masks) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per helper ``i``: ``(m_i⊙I_i, m_i)``, ``(H, W, C)`` and ``(H, W)`` float32, for an image of ``shape``.

    ``m_i`` is the helper's mask clipped to [0, 1] (1 where ``masks`` is None), 0 at pixels
    where the helper has a non-finite value (those values count as 0). Computed once per
    frame; :func:`tile_helper_target` then combines any block of them with its weights.
    """
    shape = tuple(shape)
    if masks is not None and len(masks) != len(helpers):
        raise ValidationError(f"helper_masks has {len(masks)} entries for {len(helpers)} helpers")
    out = []
    for i, h in enumerate(helpers):
        h = np.asarray(h, dtype=np.float32)
        if h.shape != shape:
            raise ValidationError(f"helper {i} has shape {h.shape}, expected {shape}")
        m = np.ones(shape[:2], np.float32) if masks is None else np.asarray(masks[i], dtype=np.float32)
        if m.shape != shape[:2]:
            raise ValidationError(f"helper_masks[{i}] has shape {m.shape}, expected {shape[:2]}")
        hc = h.reshape(shape[0], shape[1], -1)
        m = np.clip(np.nan_to_num(m), 0, 1) * ~np.any(~np.isfinite(hc), axis=2)
        out.append(((m[..., None] * np.nan_to_num(hc)).astype(np.float32, copy=False), m.astype(np.float32, copy=False)))
    return out


def _normalised_weights(weights, n: int) -> np.ndarray:
    wts = np.ones(n) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
    if wts.size != n or np.any(~np.isfinite(wts)) or np.any(wts < 0) or wts.sum() <= 0:
        raise ValidationError(f"helper_weights must be {n} finite non-negative numbers with a positive sum, got {weights}")
    return wts / wts.sum()


def tile_helper_target(terms, weights, region=(slice(None), slice(None))):
    """``(Σ w_i m_i I_i, Σ w_i m_i)`` on ``region`` of :func:`frame_helper_terms`' ``terms``
    (weights normalised to sum 1); the coverage is None where it is full (≥ 1 − 1e-6) everywhere."""
    wts = _normalised_weights(weights, len(terms))
    first = terms[0][0][region]
    target = np.zeros(first.shape, np.float32)
    cover = np.zeros(first.shape[:2], np.float32)
    for w, (masked, m) in zip(wts, terms):
        target += np.float32(w) * masked[region]
        cover += np.float32(w) * m[region]
    full = bool(np.all(cover >= 1 - 1e-6))
    return target, (None if full else cover)


def _helper_target(B, helpers, weights, masks):
    """Σ w_i m_i I_i per channel and the coverage Σ w_i m_i (None if full everywhere)."""
    _normalised_weights(weights, len(helpers))
    return tile_helper_target(frame_helper_terms(B.shape, helpers, masks), weights)


__all__ = ["BATCH_PIXELS", "ObservationTerms", "Solver", "check_data_mask", "deconvolve", "deconvolve_with_target", "frame_helper_terms",
           "tile_helper_target"]
