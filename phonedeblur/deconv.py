"""Fast non-blind deconvolution under a hyper-Laplacian gradient prior (Krishnan & Fergus 2009).

Model and objective
-------------------
The blurred image is ``B = k ⊛ L + n`` (DESIGN.md; kernel convention of
:mod:`phonedeblur.kernels`: odd ``(2r+1, 2c+1)`` float32, sum 1,
``k[r+dy, c+dx]`` = fraction of the exposure during which a latent point is seen at
``p + (dx, dy)``, so ``B = scipy.signal.convolve(L, k, mode="same")`` for uniform blur).
Images are linear float32 intensity, roughly in ``[0, 1]``. We minimise ([KF09] eq. 1,
plus the multi-frame penalty of seed 001, "extension to multiple frames")::

    E(I) = λ/2 ‖M ⊙ (k ⊛ I − B)‖²  +  λμ/2 Σ_i (μ_i/Σ_j μ_j) ‖m_i ⊙ (I − I_i)‖²  +  Σ_x |∂x I|^α + |∂y I|^α

``M`` marks the observed pixels (the solve runs on a larger, periodic domain so that the
blur is not circular: see *Boundaries*), ``I_i`` are aligned deblurred helper images with
weights ``μ_i`` (inversely proportional to their blurriness, :func:`kernel_blurriness`) and
masks ``m_i`` of valid pixels. Note ``μ`` is relative to ``λ`` (dimensionless).

Half-quadratic splitting ([KF09] eq. 2) introduces auxiliary gradients ``w`` with a coupling
``β/2 ‖∇I − w‖²`` and alternates, while ``β`` grows geometrically (continuation,
``beta0 · beta_rate^n`` up to ``beta_max``):

* **w-subproblem** ([KF09] eq. 5), per pixel and per gradient component,
  ``w* = argmin_w |w|^α + β/2 (w − v)²``, ``v = ∂I``. With ``w = β^{-1/(2−α)} ω`` and
  ``v = β^{-1/(2−α)} s`` it becomes the β-free ``ω*(s) = argmin |ω|^α + ½(ω − s)²``: zero
  below a threshold ``s*(α)``, otherwise the larger root of ``α ω^{α−1} + ω − s = 0``.
  For α = 1/2 that root is a cubic ([KF09] eq. 11) solved in closed form (trigonometric
  Cardano); for α = 2/3 a quartic ([KF09] eq. 12) solved in closed form (Ferrari, whose
  resolvent cubic here reduces to ``y³ − d y − d/8 = 0``); α = 1 is soft-thresholding; any
  other α uses a lookup table of ``ω*(s)`` built once by Newton's method ([KF09] §4).
  Inside the solver these exact solutions are tabulated once per (α, β) as ``β·w*(v)`` on
  a grid of step ``2^-14`` covering the iterate's range ([KF09] §4 suggests the same kind
  of table), so the w-step is one rounding and one gather per gradient, fused with the
  divergence ``β ∂ᵀw`` on cache-sized row chunks (threads share the rows of large images).
* **I-subproblem** ([KF09] eq. 3), quadratic, solved by real FFTs (circular domain)::

      F(I) = [λ conj(K)·F(B̃) + λμ F(H̃) + β F(∂xᵀw_x + ∂yᵀw_y)] / [λ|K|² + λμ + β(|Dx|²+|Dy|²)]

  where ``B̃``/``H̃`` are the data / helper targets completed on the unobserved pixels as
  described next. Everything but the three spatial arrays is precomputed per kernel; the
  denominator is built per row chunk from the separable ``|Dy|² + |Dx|²`` and never stored.

Boundaries (majorise–minimise)
------------------------------
Real blur is not circular. The image is placed in a periodic domain larger by at least the
kernel radius (rounded up to a fast FFT length) and the data term is restricted to observed
pixels ``M``. A masked quadratic has no diagonal Fourier form, so each I-step minimises the
majoriser obtained by completing the data with the current estimate:
``B̃ = M⊙B + (1−M)⊙(k ⊛ I_t)``. Because ``‖M⊙(kI−B)‖² ≤ ‖kI − B̃‖²`` with equality at
``I = I_t``, every step decreases the true objective and the fixed point is the exact
minimiser of the masked problem (not an edge taper). The completion costs two small
correlations on band strips per iteration (or two more domain FFTs for small frames), and
``boundary_momentum`` extrapolates it to speed up the otherwise slow convergence there.
Pixels inside the frame that were not observed (``data_mask``, e.g. the empty wedges of a
rolling-shutter rectification) are treated the same way: ``M`` is then the mask embedded in
the domain and the completion is written wherever ``M < 1``.
The first completion is ``kᵀ⋆k⊛`` of the edge-extended image (zero-phase): measured
better than ``k⊛`` of it, and much better than the edge-extended image itself, because
the momentum extrapolates from that first value (docs/deconvolution.md).

Helper masks
------------
Where helper ``i`` has no data (``m_i = 0``), its term is completed with the main frame's
own single-frame estimate ``I_0`` (the minimiser without the penalty):
``H = Σ_i w_i (m_i⊙I_i + (1−m_i)⊙I_0)`` so the penalty weight stays spatially uniform (one
FFT-diagonal term, closed form) while pixels no helper covers are pulled only towards what
the main frame alone gives. (Completing with the current iterate instead would be an exact
majoriser but acts as a proximal brake: measured, it leaves uncovered regions far from
converged in the few iterations of the β schedule.) Outside the image, on the unobserved
band, the helper term is completed with the current iterate (it has no data there either).

Colour
------
Colour images are deconvolved per channel (the default, ``colour="rgb"``) or in an
orthonormal opponent space (``colour="opponent"``: luma ``(R+G+B)/√3`` and two chroma
axes; iid noise stays iid with the same σ). The measured comparison is in
``docs/deconvolution.md``.

References
----------
[KF09] D. Krishnan, R. Fergus, "Fast image deconvolution using hyper-Laplacian priors",
NIPS 2009.
"""

from __future__ import annotations

import functools
import logging
import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace

import cv2
import numpy as np
import scipy.fft as sfft

from .errors import ValidationError
from .job import Job, as_job
from .tiles import TileGrid, blend_tiles, tile_region

log = logging.getLogger(__name__)

__all__ = [
    "DeconvConfig",
    "deconvolve",
    "deconvolve_tiles",
    "estimate_noise_std",
    "default_lambda",
    "kernel_blurriness",
    "shrink",
    "OPPONENT",
]

#: Orthonormal opponent colour transform (rows: luma, red-green, yellow-blue); ``O @ rgb``.
OPPONENT = np.array([[1, 1, 1], [1, -1, 0], [1, 1, -2]], dtype=np.float64)
OPPONENT = (OPPONENT / np.linalg.norm(OPPONENT, axis=1, keepdims=True)).astype(np.float32)


@dataclass(frozen=True)
class DeconvConfig:
    """Settings of :func:`deconvolve` (defaults chosen by measurement, docs/deconvolution.md).

    Attributes
    ----------
    alpha : float
        Exponent of the gradient prior ``|∇I|^α``, in (0, 1]. 2/3 and 1/2 use closed-form
        w-solvers, 1 soft-thresholding, others a lookup table.
    lam : float or None
        Data-term weight λ. ``None``: :func:`default_lambda` of the noise std (given or
        estimated by :func:`estimate_noise_std`).
    beta0, beta_rate, beta_max : float
        Continuation schedule of the splitting weight β: ``beta0 · beta_rate**n ≤ beta_max``.
    inner_iters : int
        Alternations (w-step then I-step) per β value.
    mu : float
        Multi-frame penalty weight relative to λ (the objective has ``λμ/2 · Σ w_i‖I − I_i‖²``
        with ``w_i = μ_i/Σμ_j``). Used only when helpers are given.
    pad_px : int
        Extra unobserved margin beyond the kernel radius on each side of the periodic
        domain (the domain is then rounded up to a fast FFT length). 2 measured equal to
        4 (0 loses 0.05 dB) and it shrinks many domains to a smaller fast length.
    boundary : {"masked", "replicate", "circular"}
        ``"masked"``: exact non-circular model (majorise–minimise, see module docs).
        ``"replicate"``: pad with edge values, treat them as data (cheaper, loses dB).
        ``"circular"``: no padding (only for synthetic circular blur).
    colour : {"rgb", "opponent"}
        How (H, W, 3) images are split into channels.
    w_solver : {"auto", "exact", "lut"}
        ``"auto"``: closed form for α ∈ {1/2, 2/3, 1}, lookup table otherwise.
    workers : int or None
        ``scipy.fft`` worker threads, also the threads that share the w-step and the
        spectral division of large images; ``None``: all CPUs (one per tile when tiles run
        in parallel).
    tile_threads : int or None
        Threads solving tiles of :func:`deconvolve_tiles` in parallel; ``None``: all CPUs.
    boundary_momentum : float
        Extrapolation ``γ`` of the boundary completion, ``C_t = k⊛(I_t + γ(I_t − I_{t−1}))``
        on the unobserved band (speeds up the slow majorise–minimise convergence there;
        0 is plain MM). 1.5 measured best with one step per β (2 is worse); when β
        repeats (``inner_iters`` > 1) it is capped at 1 there, where more diverges
        (docs/deconvolution.md).
    completion : {"auto", "spatial", "fft"}
        How the boundary completion is computed: on band strips with OpenCV (one FFT pair
        per iteration) or with two more domain FFTs; ``"auto"`` picks by strip area.
    completion_steps : int
        Extra majorise–minimise steps per β with ``w`` fixed (completion from the latest
        iterate, no momentum, four domain transforms each). A convergence reference for the
        boundary (``bench_deconv.py boundary``), not a default: it costs ≈ +40 % time per
        step (docs/deconvolution.md).
    """

    alpha: float = 2.0 / 3.0
    lam: float | None = None
    beta0: float = 4.0
    beta_rate: float = 2.0 * math.sqrt(2.0)
    beta_max: float = 4096.0
    inner_iters: int = 1
    mu: float = 0.3
    pad_px: int = 2
    boundary: str = "masked"
    colour: str = "rgb"
    w_solver: str = "auto"
    workers: int | None = None
    tile_threads: int | None = None
    boundary_momentum: float = 1.5
    completion: str = "auto"
    completion_steps: int = 0

    def __post_init__(self):
        if not 0.0 < self.alpha <= 1.0:
            raise ValidationError(f"DeconvConfig.alpha must be in (0, 1], got {self.alpha}")
        if self.lam is not None and not self.lam > 0:
            raise ValidationError(f"DeconvConfig.lam must be > 0 or None, got {self.lam}")
        if not (self.beta0 > 0 and self.beta_rate > 1 and self.beta_max >= self.beta0):
            raise ValidationError(f"DeconvConfig beta schedule invalid: beta0={self.beta0}, "
                                  f"beta_rate={self.beta_rate}, beta_max={self.beta_max}")
        if self.inner_iters < 1 or self.pad_px < 0 or self.mu < 0 or self.completion_steps < 0:
            raise ValidationError(f"DeconvConfig: inner_iters={self.inner_iters} must be >= 1, "
                                  f"pad_px={self.pad_px}, mu={self.mu} and "
                                  f"completion_steps={self.completion_steps} >= 0")
        for name, value, allowed in (("boundary", self.boundary, ("masked", "replicate", "circular")),
                                     ("colour", self.colour, ("rgb", "opponent")),
                                     ("w_solver", self.w_solver, ("auto", "exact", "lut")),
                                     ("completion", self.completion, ("auto", "spatial", "fft"))):
            if value not in allowed:
                raise ValidationError(f"DeconvConfig.{name} must be one of {allowed}, got {value!r}")

    def betas(self) -> list[float]:
        """The β continuation schedule, one entry per alternation."""
        out, b = [], float(self.beta0)
        while b <= self.beta_max * (1 + 1e-9):
            out.extend([b] * self.inner_iters)
            b *= self.beta_rate
        return out


# ----------------------------------------------------------------------------- noise, λ

def estimate_noise_std(image: np.ndarray) -> float:
    """Robust std of additive white noise in an image (Donoho's wavelet MAD estimator).

    Parameters
    ----------
    image : (H, W[, C]) array
        Any float or integer image; the estimate is in the image's own units.

    Returns
    -------
    float
        ``median(|HH|) / 0.6745`` of the finest orthonormal Haar diagonal sub-band
        ``HH = (a − b − c + d)/2`` over 2×2 blocks, the median of the per-channel values for
        colour. Blur removes the image's own diagonal detail, so on blurred images the
        sub-band is dominated by noise (Donoho & Johnstone 1994). Residual image detail
        biases it up at low noise: measured ×1.2–1.3 at σ = 0.003, ×1.05 at σ = 0.01 on
        300 px blurred skimage scenes.
    """
    img = np.asarray(image, dtype=np.float32)
    if img.ndim not in (2, 3) or img.shape[0] < 4 or img.shape[1] < 4:
        raise ValidationError(f"estimate_noise_std needs an (H, W[, C]) image with H, W >= 4, got {img.shape}")
    chans = img[..., None] if img.ndim == 2 else img
    h, w = (chans.shape[0] // 2) * 2, (chans.shape[1] // 2) * 2
    c = chans[:h, :w]
    hh = 0.5 * (c[0::2, 0::2] - c[0::2, 1::2] - c[1::2, 0::2] + c[1::2, 1::2])
    sig = [float(np.median(np.abs(hh[..., i]))) / 0.6745 for i in range(hh.shape[-1])]
    return float(np.median(sig))


#: default_lambda(σ) = LAMBDA_COEF · σ^-LAMBDA_EXP, fitted in docs/deconvolution.md.
LAMBDA_COEF = 15.0
LAMBDA_EXP = 1.0
#: Floor on σ used by :func:`default_lambda` (8-bit quantisation in linear units).
NOISE_FLOOR = 1e-3


def default_lambda(noise_std: float) -> float:
    """Noise-aware data weight ``λ(σ) = LAMBDA_COEF · max(σ, NOISE_FLOOR)^-LAMBDA_EXP``.

    A Gaussian likelihood alone would give λ ∝ 1/σ², but the best λ measured on
    physically blurred simulator scenes (4 scenes, blur 5–40 px, 8-bit, γ 2.2) is
    1500 at σ = 0.01, 3000 at σ = 0.005 and 750 at σ = 0.02 (of 375…12000 tried):
    λ ≈ 15/σ (docs/deconvolution.md, ``bench_deconv.py tune``). σ is in linear units.
    """
    s = float(noise_std)
    if not np.isfinite(s) or s < 0:
        raise ValidationError(f"default_lambda: noise_std must be finite and >= 0, got {noise_std}")
    return LAMBDA_COEF * max(s, NOISE_FLOOR) ** (-LAMBDA_EXP)


def kernel_blurriness(kernel: np.ndarray) -> float:
    """Blurriness of a kernel in pixels: its RMS radius about its centroid, plus 0.5.

    ``sqrt(Σ k(s) |s − s̄|²) + 0.5``; a delta gives 0.5, a 20 px line about 6.3. Helper
    weights ``μ_i`` for the multi-frame penalty are ``1 / kernel_blurriness(k_i)`` (seed 001:
    "penalty weights ... inversely proportional to the blurriness").
    """
    k = _check_kernel(kernel, "kernel_blurriness")
    ys, xs = np.mgrid[:k.shape[0], :k.shape[1]]
    w = k.astype(np.float64)
    my, mx = (w * ys).sum(), (w * xs).sum()
    return float(np.sqrt((w * ((ys - my) ** 2 + (xs - mx) ** 2)).sum()) + 0.5)


# ----------------------------------------------------------------------------- w-subproblem

def _scaled_root_newton(s: np.ndarray, alpha: float, iters: int = 60) -> np.ndarray:
    """Larger root ω of α ω^{α−1} + ω − s = 0 (float64), NaN where none exists."""
    s = np.asarray(s, dtype=np.float64)
    w = s.copy()
    for _ in range(iters):
        f = alpha * w ** (alpha - 1) + w - s
        fp = alpha * (alpha - 1) * w ** (alpha - 2) + 1
        w_new = w - f / fp
        w = np.where(np.isfinite(w_new) & (w_new > 0), w_new, w * 0.5)
    ok = np.abs(alpha * w ** (alpha - 1) + w - s) < 1e-9 * np.maximum(s, 1)
    ok &= (alpha * (alpha - 1) * w ** (alpha - 2) + 1) > 0
    return np.where(ok, w, np.nan)


@functools.lru_cache(maxsize=16)
def _threshold(alpha: float) -> float:
    """s*(α): for s > s* the nonzero root beats ω = 0 in |ω|^α + ½(ω − s)²."""
    if alpha == 1.0:
        return 1.0
    wm = (alpha * (1 - alpha)) ** (1 / (2 - alpha))        # where f' = 0
    lo = alpha * wm ** (alpha - 1) + wm                     # smallest s with a root
    hi = lo + 4.0

    def gain(s):                                            # E(0) − E(ω*) (> 0: nonzero wins)
        w = float(_scaled_root_newton(np.array([s]), alpha)[0])
        return 0.5 * s * s - (w ** alpha + 0.5 * (w - s) ** 2) if np.isfinite(w) else -1.0

    lo = lo * (1 + 1e-12)
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if gain(mid) > 0 else (mid, hi)
    return hi


_LUT_N = 8192
_LUT_SPAN = 64.0


@functools.lru_cache(maxsize=16)
def _lut(alpha: float) -> tuple[float, float, np.ndarray]:
    """Table of ω*(s) on a uniform grid from s* to s* + _LUT_SPAN (float32)."""
    s0 = _threshold(alpha)
    grid = s0 + np.arange(_LUT_N + 1) * (_LUT_SPAN / _LUT_N)
    w = _scaled_root_newton(grid, alpha)
    w[0] = _scaled_root_newton(np.array([s0 * (1 + 1e-9)]), alpha)[0]
    if not np.all(np.isfinite(w)):
        raise ValidationError(f"w-subproblem table for alpha={alpha} failed to converge")
    return s0, _LUT_N / _LUT_SPAN, w.astype(np.float32)


def _shrink_lut(s: np.ndarray, alpha: float) -> np.ndarray:
    s0, inv_h, table = _lut(alpha)
    x = (s - np.float32(s0)) * np.float32(inv_h)
    np.clip(x, 0, _LUT_N - 1e-3, out=x)
    i = x.astype(np.int32)
    x -= i
    lo = table[i]
    out = lo + x * (table[i + 1] - lo)
    big = s > np.float32(s0 + _LUT_SPAN)
    if np.any(big):
        sb = s[big]
        wb = sb - alpha * sb ** np.float32(alpha - 1)
        out[big] = sb - alpha * wb ** np.float32(alpha - 1)
    out[s <= np.float32(s0)] = 0
    return out


def _shrink_half(s: np.ndarray) -> np.ndarray:
    """α = 1/2 closed form: t = ω/s solves t(1−t)² = 1/(4 s³) (cubic, [KF09] eq. 11).

    Trigonometric Cardano: with φ = arccos(27 c/2 − 1), c = 1/(4 s³), the middle root (the
    one in (1/3, 1), the local minimum of the energy) is t = (2/3)(1 + cos(φ/3 − 2π/3)).
    """
    s0 = np.float32(_threshold(0.5))
    keep = s > s0
    ss = np.where(keep, s, np.float32(2.0))
    c = np.float32(3.375) / (ss * ss * ss)                  # 27/2 · 1/(4 s³)
    c -= 1
    np.clip(c, -1, 1, out=c)
    phi = np.arccos(c)
    phi *= np.float32(1 / 3)
    phi -= np.float32(2 * np.pi / 3)
    t = np.cos(phi)
    t += 1
    t *= np.float32(2 / 3)
    t *= ss
    t[~keep] = 0
    return t


def _shrink_two_thirds(s: np.ndarray) -> np.ndarray:
    """α = 2/3 closed form: σ = 1 − ω/s solves σ⁴ − σ³ + d = 0, d = 8/(27 s⁴) (quartic,
    [KF09] eq. 12), solved by Ferrari's method.

    Depressing ``σ = z + 1/4`` gives ``z⁴ − 3/8 z² − 1/8 z + d − 3/256``; its resolvent cubic
    in ``m`` shifted by ``m = y + 1/8`` is ``y³ − d y − d/8 = 0``, which for the valid range
    ``d < 27/256`` has one real root (Cardano). The wanted root (smallest σ, the energy's
    local minimum) is ``σ = 1/4 + (√(2m) − √(3/4 − 2m + 1/(4√(2m))))/2``.
    """
    s0 = np.float32(_threshold(2.0 / 3.0))
    keep = s > s0
    ss = np.where(keep, s, np.float32(2.0))
    s2 = ss * ss
    d = np.float32(8 / 27) / (s2 * s2)
    disc = d * d * np.float32(1 / 256) - d * d * d * np.float32(1 / 27)
    np.maximum(disc, 0, out=disc)
    np.sqrt(disc, out=disc)
    a = d * np.float32(1 / 16)
    y = np.cbrt(a + disc)
    y += np.cbrt(a - disc)
    y += np.float32(1 / 8)                                  # m
    y *= 2
    r = np.sqrt(y)                                          # √(2m)
    q = np.float32(0.75) - y + np.float32(0.25) / r
    np.maximum(q, 0, out=q)
    np.sqrt(q, out=q)
    sigma = (r - q) * np.float32(0.5) + np.float32(0.25)
    out = (1 - sigma) * ss
    out[~keep] = 0
    return out


def shrink(v: np.ndarray, beta: float, alpha: float, method: str = "auto") -> np.ndarray:
    """Solve the w-subproblem ``argmin_w |w|^α + β/2 (w − v)²`` elementwise ([KF09] eq. 5).

    Parameters
    ----------
    v : ndarray float32
        Gradient values.
    beta : float
        Splitting weight β > 0.
    alpha : float
        Prior exponent in (0, 1].
    method : {"auto", "exact", "lut"}
        ``"exact"``/``"auto"``: closed form for α ∈ {1/2, 2/3} (and soft-threshold for
        α = 1); ``"lut"`` (or any other α): lookup table of the scaled solution.

    Returns
    -------
    ndarray float32, same shape as ``v``.
    """
    v = np.asarray(v, dtype=np.float32)
    if alpha == 1.0:
        return np.sign(v) * np.maximum(np.abs(v) - np.float32(1.0 / beta), 0)
    scale = np.float32(beta ** (1.0 / (2.0 - alpha)))
    # Only |v| above the threshold s*/scale has a nonzero solution; on natural images that
    # is a small fraction, so the root is evaluated on those entries alone.
    flat = v.ravel()
    idx = np.flatnonzero(np.abs(flat) > np.float32(_threshold(float(alpha))) / scale)
    out = np.zeros_like(v)
    if idx.size == 0:
        return out
    sv = flat[idx]
    s = np.abs(sv)
    s *= scale
    if method in ("auto", "exact") and abs(alpha - 0.5) < 1e-12:
        om = _shrink_half(s)
    elif method in ("auto", "exact") and abs(alpha - 2.0 / 3.0) < 1e-12:
        om = _shrink_two_thirds(s)
    else:
        if method == "exact":
            log.debug("no closed form for alpha=%g, using the lookup table", alpha)
        om = _shrink_lut(s, float(alpha))
    om *= np.float32(1.0) / scale
    out.ravel()[idx] = np.copysign(om, sv, out=om)
    return out


# ----------------------------------------------------------------------------- w-step table

#: Spacing of the solver's w-step table in gradient units (linear intensity): 2^-14.
TABLE_STEP = 2.0 ** -14
#: Largest table (entries); wider gradient ranges get a coarser spacing.
_TABLE_MAX = 2 ** 18 + 1


@functools.lru_cache(maxsize=64)
def _w_table(alpha: float, beta: float, vmax: float, method: str) -> tuple[np.ndarray, float, int]:
    """``β·w*(v)`` tabulated on ``v = (j − n)·h``, ``j = 0 … 2n`` (``h·n ≥ vmax``).

    The solver's w-step is then one rounding ``j = round(v/h) + n`` and one gather, instead
    of the closed-form roots per pixel: ``h = TABLE_STEP`` bounds the error of ``w`` by
    ``h/2 · |dw/dv|`` (≈ 3e-5 away from the threshold jump, i.e. far below 8-bit
    quantisation). The entries are the exact solutions of :func:`shrink`. The factor β is
    folded in because the I-step needs ``β ∂ᵀw``.

    Returns
    -------
    table : (2n + 1,) float32
    inv_h : float
        ``1/h``.
    n : int
        Index of ``v = 0``.
    """
    h = TABLE_STEP
    n = int(math.ceil(vmax / h))
    if 2 * n + 1 > _TABLE_MAX:
        n = (_TABLE_MAX - 1) // 2
        h = vmax / n
    v = (np.arange(-n, n + 1, dtype=np.float64) * h).astype(np.float32)
    table = shrink(v, beta, alpha, method)
    table *= np.float32(beta)
    return table, 1.0 / h, n


def _table_vmax(lo: float, hi: float) -> float:
    """Table half-width for iterates in ``[lo, hi]``: a power of two ≥ ``hi − lo`` (≥ 1),
    so that every gradient (a difference of two pixels) is inside the table."""
    span = max(float(hi) - float(lo), 1.0)
    if not np.isfinite(span):
        raise ValidationError("deconvolve: the iterate became non-finite")
    return float(2.0 ** math.ceil(math.log2(span)))


def _w_div_rows(I: np.ndarray, D: np.ndarray, r0: int, r1: int, table: np.ndarray, inv_h: float, n: int,
                scratch: dict, extra=None):
    """``D[r0:r1] = ∂ᵀ w*(∂I)`` (times β, folded into ``table``) for one channel, rows r0…r1−1.

    ``I``, ``D``: (Hp, Wp) float32, periodic. The rows are processed in small chunks so that
    the intermediate index and ``w`` arrays stay in cache; each chunk recomputes the
    y-gradient of the row above it, so chunks (and threads) are independent.
    ``extra``: optional ``(A, X)`` with ``D += A ⊙ X`` on the rows (helper-mask term).
    """
    Hp, Wp = I.shape
    R = max(1, min(r1 - r0, _CHUNK_ELEMS // Wp))
    s = float(inv_h)
    off = float(n)
    last = 2 * n
    ix = scratch.get("ix")
    if ix is None or ix.shape[0] < R:
        ix = scratch["ix"] = np.empty((R, Wp), np.int32)
        scratch["iy"] = np.empty((R + 1, Wp), np.int32)
        scratch["wx"] = np.empty((R, Wp), np.float32)
        scratch["wy"] = np.empty((R + 1, Wp), np.float32)
        scratch["col"] = np.empty(R + 1, np.float32)
    iy_all, wx_all, wy_all, col_all = scratch["iy"], scratch["wx"], scratch["wy"], scratch["col"]
    for a in range(r0, r1, R):
        b = min(a + R, r1)
        m = b - a
        ixc, iyc, wxc, wyc, col = ix[:m], iy_all[:m + 1], wx_all[:m], wy_all[:m + 1], col_all[:m + 1]
        rows = I[a:b]
        # x: j = round(s·(I[:, x+1] − I[:, x])) + n, the last column wrapping to column 0
        cv2.addWeighted(rows[:, 1:], s, rows[:, :-1], -s, off, dst=ixc[:, :-1], dtype=cv2.CV_32S)
        np.subtract(rows[:, 0], rows[:, -1], out=col[:m])
        col[:m] *= np.float32(s)
        col[:m] += np.float32(off)
        np.rint(col[:m], out=col[:m])
        np.clip(col[:m], 0, last, out=col[:m])
        ixc[:, -1] = col[:m]
        table.take(ixc, mode="clip", out=wxc)
        # y for rows a−1 … b−1: I[r+1] − I[r] (periodic)
        if a > 0 and b < Hp:
            src = I[a - 1:b + 1]
        else:
            src = I.take(np.arange(a - 1, b + 1) % Hp, axis=0)
        cv2.addWeighted(src[1:], s, src[:-1], -s, off, dst=iyc, dtype=cv2.CV_32S)
        table.take(iyc, mode="clip", out=wyc)
        d = D[a:b]
        np.subtract(wyc[:-1], wyc[1:], out=d)
        d[:, 1:] += wxc[:, :-1]
        d[:, 1:] -= wxc[:, 1:]
        d[:, 0] += wxc[:, -1]
        d[:, 0] -= wxc[:, 0]
        if extra is not None:
            d += extra[0][a:b] * extra[1][a:b]


#: Elements per chunk of :func:`_w_div_rows` (a few hundred kB of scratch: stays in L2).
_CHUNK_ELEMS = 48 * 1024
#: Smallest stack (channels × domain pixels) for which the pixel work is split over threads.
_THREAD_MIN_PIXELS = 400_000


# ----------------------------------------------------------------------------- FFT solve

def _check_kernel(kernel, where: str) -> np.ndarray:
    k = np.asarray(kernel, dtype=np.float32)
    if k.ndim != 2 or k.shape[0] % 2 != 1 or k.shape[1] % 2 != 1:
        raise ValidationError(f"{where}: kernel must be a 2-D odd-shaped array, got shape {k.shape}")
    if not np.all(np.isfinite(k)) or k.sum() <= 0:
        raise ValidationError(f"{where}: kernel must be finite with a positive sum")
    return k / k.sum()


def _otf(kernel: np.ndarray, shape: tuple[int, int], workers) -> np.ndarray:
    """rfft2 of the kernel placed with its centre at (0, 0) of a periodic ``shape`` array."""
    kh, kw = kernel.shape
    if kh > shape[0] or kw > shape[1]:
        raise ValidationError(f"kernel {kernel.shape} larger than the solve domain {shape}")
    big = np.zeros(shape, np.float32)
    big[:kh, :kw] = kernel
    big = np.roll(big, (-(kh // 2), -(kw // 2)), axis=(0, 1))
    return sfft.rfft2(big, workers=workers)


def _scale_complex(X: np.ndarray, real: np.ndarray):
    """``X *= real`` for complex64 ``X`` and a float32 array broadcast over its last axes,
    without promoting ``real`` to complex (a real multiply of the interleaved parts)."""
    Xv = X.view(np.float32).reshape(X.shape + (2,))
    Xv *= real[..., None]


def _spectral_rows(FD, N0, num, Kc, base_den, fy, fx, beta: float, r0: int, r1: int):
    """I-step division on spectrum rows r0…r1−1 of every channel ([KF09] eq. 3)::

        FD ← (FD + N0 [+ Kc·num]) / (base_den + β(|Dy|² + |Dx|²))

    ``FD``, ``N0``, ``num``: (C, Hp, Wf) complex64; ``Kc``, ``base_den``: (Hp, Wf);
    ``fy``: (Hp,), ``fx``: (Wf,) float32 (the separable ``|Dy|²``, ``|Dx|²``). Chunked so
    the denominator is built in cache and never stored whole.
    """
    Wf = FD.shape[-1]
    R = max(1, min(r1 - r0, _CHUNK_ELEMS // Wf))
    b32 = np.float32(beta)
    inv = np.empty((R, Wf), np.float32)
    tmp = np.empty((R, Wf), np.complex64) if num is not None else None
    for a in range(r0, r1, R):
        b = min(a + R, r1)
        m = b - a
        iv = inv[:m]
        np.add(fy[a:b, None], fx[None, :], out=iv)
        iv *= b32
        iv += base_den[a:b]
        np.reciprocal(iv, out=iv)
        for c in range(FD.shape[0]):
            f = FD[c, a:b]
            f += N0[c, a:b]
            if num is not None:
                np.multiply(num[c, a:b], Kc[a:b], out=tmp[:m])
                f += tmp[:m]
            _scale_complex(f, iv)


def _run_rows(pool, nthreads: int, nrows: int, fn):
    """Call ``fn(t, r0, r1)`` on ``nthreads`` contiguous row ranges, on ``pool`` if given."""
    bounds = np.linspace(0, nrows, nthreads + 1).astype(int)
    if pool is None or nthreads == 1:
        for t in range(nthreads):
            fn(t, int(bounds[t]), int(bounds[t + 1]))
        return None
    futures = [pool.submit(fn, t, int(bounds[t]), int(bounds[t + 1])) for t in range(nthreads)]
    return [f.result() for f in futures]


def _min_max(I: np.ndarray, pool, nthreads: int) -> tuple[float, float]:
    """Smallest and largest value of a (C, Hp, Wp) stack."""
    flat = I.reshape(-1, I.shape[-1])
    res = _run_rows(pool, nthreads, flat.shape[0], lambda t, a, b: cv2.minMaxLoc(flat[a:b])[:2])
    if res is None:
        return cv2.minMaxLoc(flat)[:2]
    return min(r[0] for r in res), max(r[1] for r in res)


def _wrap(start: int, n: int, size: int) -> np.ndarray:
    """Indices ``start, start+1, …, start+n−1`` modulo ``size`` (periodic domain)."""
    return (start + np.arange(n)) % size


def _pieces(start: int, n: int, size: int) -> list[tuple[slice, slice]]:
    """``(domain slice, block slice)`` pairs covering ``start … start+n−1`` modulo ``size``."""
    out, pos, at = [], 0, start % size
    while pos < n:
        take = min(n - pos, size - at)
        out.append((slice(at, at + take), slice(pos, pos + take)))
        pos += take
        at = 0
    return out


def _get_block(a: np.ndarray, spec) -> np.ndarray:
    """The ``(nr, nc)`` block of the periodic 2-D ``a`` at ``spec = (r0, nr, c0, nc)``
    (a view when it does not wrap, else a copy assembled from slices)."""
    r0, nr, c0, nc = spec
    rp, cp = _pieces(r0, nr, a.shape[0]), _pieces(c0, nc, a.shape[1])
    if len(rp) == 1 and len(cp) == 1:
        return a[rp[0][0], cp[0][0]]
    out = np.empty((nr, nc), a.dtype)
    for rs, rb in rp:
        for cs, cb in cp:
            out[rb, cb] = a[rs, cs]
    return out


def _put_block(a: np.ndarray, spec, x: np.ndarray, add: bool = False):
    """``a[block] = x`` (or ``+= x``) for the periodic block ``spec`` of :func:`_get_block`."""
    r0, nr, c0, nc = spec
    for rs, rb in _pieces(r0, nr, a.shape[0]):
        for cs, cb in _pieces(c0, nc, a.shape[1]):
            if add:
                a[rs, cs] += x[rb, cb]
            else:
                a[rs, cs] = x[rb, cb]


def _conv_valid(block: np.ndarray, kernel: np.ndarray, ry: int, rx: int) -> np.ndarray:
    """'valid' part of the 2-D correlation of a float32 block with ``kernel`` (pass the
    flipped kernel for a convolution)."""
    out = cv2.filter2D(block, cv2.CV_32F, kernel, borderType=cv2.BORDER_CONSTANT)
    return out[ry:out.shape[0] - ry, rx:out.shape[1] - rx]


class _Solver:
    """Per-kernel precomputation shared by all channels of one image (or tile).

    The observed ``(H, W)`` image sits at rows ``py:py+H``, columns ``px:px+W`` of a
    periodic ``shape`` domain; the rest is the unobserved *band*. For the masked boundary
    model the completion ``(1−M)⊙(k⊛I)`` and its contribution ``λ kᵀ⋆C`` to the numerator
    live on the band (dilated by the kernel radius), so they are computed spatially on
    band strips (OpenCV ``filter2D``) and folded into the one forward FFT per iteration:
    each iteration costs one ``rfft2`` and one ``irfft2``. (``spatial=False`` does the same
    with full-domain FFTs, four per iteration: the reference the tests compare against.)
    """

    def __init__(self, shape, kernel, config: DeconvConfig, lam: float, mu_eff: float, spatial=None,
                 data_mask=None):
        self.H, self.W = shape
        k = kernel
        self.config = config
        self.workers = config.workers if config.workers is not None else (os.cpu_count() or 1)
        self.ry, self.rx = k.shape[0] // 2, k.shape[1] // 2
        if config.boundary == "circular":
            self.py, self.px = 0, 0
            self.shape = (self.H, self.W)
        else:
            self.py, self.px = self.ry + config.pad_px, self.rx + config.pad_px
            self.shape = (sfft.next_fast_len(self.H + 2 * self.py, real=True),
                          sfft.next_fast_len(self.W + 2 * self.px, real=True))
        # strips need the observed block to be larger than the kernel
        if spatial is None:
            if config.completion == "auto":
                # strips cost ~4 small correlations per iteration, the FFT route 2 domain
                # transforms; measured break-even where the strips are ~1/5 of the domain
                # (strip fraction 0.16 and 0.15: strips faster; 0.27, 0.33, 0.36: FFTs)
                Hp, Wp = self.shape
                strips = (Hp - self.H + 4 * self.ry) * Wp + self.H * (Wp - self.W + 4 * self.rx)
                spatial = strips < SPATIAL_STRIP_FRACTION * Hp * Wp
            else:
                spatial = config.completion == "spatial"
        self.spatial = spatial and self.H > 2 * self.ry + 1 and self.W > 2 * self.rx + 1
        # unobserved pixels inside the frame too: the completion runs on the whole domain,
        # weighted by 1 − M (the FFT route; the strips cover the band only)
        self.unobserved = None
        if data_mask is not None:
            self.spatial = False
            self.unobserved = 1 - self.embed(np.asarray(data_mask, np.float32), "zero")
        self.lam, self.mu_eff = lam, mu_eff
        self.k = k
        self.k_flip = np.ascontiguousarray(k[::-1, ::-1])
        self.kk = cv2.filter2D(np.pad(k, ((self.ry,) * 2, (self.rx,) * 2)), cv2.CV_32F, k,
                               borderType=cv2.BORDER_CONSTANT)   # kᵀ⋆k (autocorrelation, zero-phase)
        self.K = _otf(k, self.shape, self.workers)
        self.Kc_lam = np.conj(self.K) * np.float32(lam)
        self.K2_lam = ((self.K.real ** 2 + self.K.imag ** 2) * np.float32(lam)).astype(np.float32)
        h_, w_ = self.shape       # |Dy|² + |Dx|² = fy[:, None] + fx[None, :] (separable)
        self.fy = (2 - 2 * np.cos(2 * np.pi * np.arange(h_) / h_)).astype(np.float32)
        self.fx = (2 - 2 * np.cos(2 * np.pi * np.arange(w_ // 2 + 1) / w_)).astype(np.float32)
        self.betas = config.betas()
        self.n_fft = 1  # the kernel's OTF
        self.n_ifft = 0
        Hp, Wp = self.shape
        py, px, ry, rx, H, W = self.py, self.px, self.ry, self.rx, self.H, self.W
        nb, nv = Hp - H, Wp - W
        # band strips: horizontal (all columns, rows below+above the image, wrapping) and
        # vertical (image rows, columns right+left of the image, wrapping)
        self.h_rows, self.v_cols = _wrap(py + H, nb, Hp), _wrap(px + W, nv, Wp)
        self.v_rows = np.arange(py, py + H)
        # the band as rectangles: rows below / above the image, columns right / left of it
        self.band_rects = [r for r in ((slice(py + H, Hp), slice(0, Wp)), (slice(0, py), slice(0, Wp)),
                                       (slice(py, py + H), slice(px + W, Wp)), (slice(py, py + H), slice(0, px)))
                           if r[0].stop > r[0].start and r[1].stop > r[1].start]
        self.all_cols = np.arange(Wp)
        # periodic blocks (r0, rows, c0, cols): the band strips themselves, the inputs of
        # k⊛I there (dilated by the radius), the outputs of kᵀ⋆C (band dilated by the
        # radius) and their inputs
        self.h_band, self.v_band = (py + H, nb, 0, Wp), (py, H, px + W, nv)
        self.h_in, self.v_in = self._strip_inputs(ry, rx)
        self.ch_out = (py + H - ry, nb + 2 * ry, 0, Wp)
        self.ch_in = (py + H - 2 * ry, nb + 4 * ry, -rx, Wp + 2 * rx)
        self.cv_out = (py + ry, H - 2 * ry, px + W - rx, nv + 2 * rx)
        self.cv_in = (py, H, px + W - 2 * rx, nv + 4 * rx)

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

    def _strip_inputs(self, ry: int, rx: int):
        """Blocks whose 'valid' correlation with a (2ry+1, 2rx+1) kernel is the band strips."""
        Hp, Wp = self.shape
        py, px, H, W = self.py, self.px, self.H, self.W
        nb, nv = Hp - H, Wp - W
        return (py + H - ry, nb + 2 * ry, -rx, Wp + 2 * rx), (py - ry, H + 2 * ry, px + W - rx, nv + 2 * rx)

    def _band_blur(self, I: np.ndarray, kernel=None):
        """``k⊛I`` on the two band strips: ``(C, nb, Wp)`` and ``(C, H, nv)``.

        ``kernel``: another odd kernel to correlate with instead (e.g. ``kk``, whose strips
        are dilated by its own radius).
        """
        if kernel is None:
            (h_in, v_in), kern, ry, rx = (self.h_in, self.v_in), self.k_flip, self.ry, self.rx
        else:
            ry, rx = kernel.shape[0] // 2, kernel.shape[1] // 2
            h_in, v_in = self._strip_inputs(ry, rx)
            kern = np.ascontiguousarray(kernel[::-1, ::-1])
        h = np.stack([_conv_valid(_get_block(c, h_in), kern, ry, rx) for c in I])
        v = np.stack([_conv_valid(_get_block(c, v_in), kern, ry, rx) for c in I])
        return h, v

    def _add_band_adjoint(self, D: np.ndarray, C: np.ndarray, scale: float):
        """``D += scale · kᵀ⋆C`` per channel, where ``C`` is zero outside the band."""
        s = np.float32(scale)
        for d, c in zip(D, C):
            x = _conv_valid(_get_block(c, self.ch_in), self.k, self.ry, self.rx)
            x *= s
            _put_block(d, self.ch_out, x, add=True)
            if self.cv_out[1] > 0:
                x = _conv_valid(_get_block(c, self.cv_in), self.k, self.ry, self.rx)
                x *= s
                _put_block(d, self.cv_out, x, add=True)

    def _complete(self, C, KI, KI_prev, gamma: float):
        """Write the completion ``(1 − M)⊙(k⊛I_t + γ(k⊛I_t − k⊛I_{t−1}))`` into ``C`` on the
        unobserved pixels: the band rectangles, or, with a data mask, the whole domain."""
        if self.unobserved is not None:
            np.multiply(KI, self.unobserved, out=C)
            if KI_prev is not None:
                C += np.float32(gamma) * self.unobserved * (KI - KI_prev)
            return
        g1, g0 = np.float32(1 + gamma), np.float32(-gamma)
        for rs, cs in self.band_rects:
            dst = C[:, rs, cs]
            if KI_prev is None:
                dst[...] = KI[:, rs, cs]
            else:
                np.multiply(KI[:, rs, cs], g1, out=dst)
                dst += g0 * KI_prev[:, rs, cs]

    def _pixel_step(self, I, D, table, inv_h, n, pool, scratches, extra=None):
        """``D = β ∂ᵀ w*(∂I)`` for every channel (plus ``extra ⊙ I``), rows split over threads."""
        def part(t, r0, r1):
            for c in range(I.shape[0]):
                ex = None if extra is None else (extra, I[c])
                _w_div_rows(I[c], D[c], r0, r1, table, inv_h, n, scratches[t], ex)

        _run_rows(pool, len(scratches), I.shape[1], part)

    def solve(self, B: np.ndarray, helper_target=None, helper_cover=None) -> np.ndarray:
        """Deconvolve a stack of channels ``(C, H, W)`` (all with this kernel).

        ``helper_target``: ``(C, H, W)`` Σ w_i m_i I_i; ``helper_cover``: ``(H, W)``
        Σ w_i m_i, or None when every helper covers every pixel.

        Per β: the w-step and ``β ∂ᵀw`` by table lookup on row chunks (threads share the
        rows when the stack is large), the boundary completion, then one ``rfft2``, the
        diagonal division and one ``irfft2`` (two more transforms for the FFT completion).
        """
        cfg = self.config
        alpha, lam, mu = cfg.alpha, self.lam, self.mu_eff
        masked = cfg.boundary == "masked"
        spatial = masked and self.spatial
        g_cfg = float(cfg.boundary_momentum)
        nc = B.shape[0]
        Bp = self.embed(B, "edge")
        I = Bp
        betas = self.betas
        if masked:
            Bz = self.embed(B, "zero")
            if self.unobserved is not None:
                Bz *= 1 - self.unobserved
            N0 = self._fft(Bz)
            del Bz
            # initial completion: kᵀ⋆k⊛ of the edge-extended image (zero-phase; measured
            # better than k⊛Bp, and far better than Bp itself, see docs/deconvolution.md)
            if spatial:
                C = np.zeros_like(Bp)               # completion, nonzero on the band only
                KI = self._band_blur(Bp, self.kk)
            else:
                Cf = np.zeros_like(Bp)              # completion, written on the band only
                KI = self._ifft(self.K2_lam * np.float32(1 / lam) * self._fft(Bp))
            KI_prev = None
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
        D = np.empty_like(I)
        base_den = self.K2_lam + np.float32(lam * mu if use_helpers else 0.0)
        nt = self.workers if I.size >= _THREAD_MIN_PIXELS else 1
        scratches = [{} for _ in range(max(1, min(nt, I.shape[1] // 8)))]
        pool = ThreadPoolExecutor(max_workers=len(scratches)) if len(scratches) > 1 else None
        try:
            nt = len(scratches)
            lo, hi = _min_max(I, pool, nt)
            for it, beta in enumerate(betas):
                last = it == len(betas) - 1
                table, inv_h, n = _w_table(float(alpha), float(beta), _table_vmax(lo, hi), cfg.w_solver)
                # momentum above 1 only across a β increase: at a repeated β the operator is
                # fixed and an extrapolation > 1 diverges (measured, docs/deconvolution.md)
                gamma = g_cfg if it == 0 or beta != betas[it - 1] else min(g_cfg, 1.0)
                self._pixel_step(I, D, table, inv_h, n, pool, scratches, extra)
                n_extra = cfg.completion_steps if masked else 0
                D0 = D.copy() if n_extra and spatial else D     # β∂ᵀw without the band adjoint
                num = None
                if spatial:
                    if KI_prev is None or not gamma:
                        ch, cv = KI
                    else:
                        ch = KI[0] + np.float32(gamma) * (KI[0] - KI_prev[0])
                        cv = KI[1] + np.float32(gamma) * (KI[1] - KI_prev[1])
                    for c in range(nc):
                        _put_block(C[c], self.h_band, ch[c])
                        _put_block(C[c], self.v_band, cv[c])
                    self._add_band_adjoint(D, C, lam)
                    KI_prev = KI
                elif masked:
                    self._complete(Cf, KI, None if not gamma else KI_prev, gamma)
                    num = self._fft(Cf)
                    KI_prev = KI
                FD = self._fft(D)
                _run_rows(pool, nt, FD.shape[1],
                          lambda t, a, b: _spectral_rows(FD, N0, num, self.Kc_lam, base_den, self.fy, self.fx,
                                                         beta, a, b))
                del num
                if masked and not spatial and not last:
                    KFD = FD * self.K               # k⊛I for the next completion
                I = self._ifft(FD, overwrite=True)
                del FD
                for _ in range(n_extra):            # w fixed: plain MM on the completion only
                    KIx = self._ifft(self._fft(I) * self.K, overwrite=True)
                    Cx = np.zeros_like(I)
                    self._complete(Cx, KIx, None, 0.0)
                    del KIx
                    numx = self._fft(Cx)
                    del Cx
                    FD = self._fft(D0)
                    _run_rows(pool, nt, FD.shape[1],
                              lambda t, a, b: _spectral_rows(FD, N0, numx, self.Kc_lam, base_den, self.fy,
                                                             self.fx, beta, a, b))
                    del numx
                    if masked and not spatial and not last:
                        KFD = FD * self.K
                    I = self._ifft(FD, overwrite=True)
                    del FD
                if last:
                    break
                lo, hi = _min_max(I, pool, nt)
                if spatial:
                    KI = self._band_blur(I)
                elif masked:
                    KI = self._ifft(KFD, overwrite=True)
                    del KFD
        finally:
            if pool is not None:
                pool.shutdown()
        return I[:, self.py:self.py + self.H, self.px:self.px + self.W]


# ----------------------------------------------------------------------------- public API

#: ``completion="auto"`` uses band strips when they cover less than this part of the domain.
SPATIAL_STRIP_FRACTION = 0.2

#: Largest channels × domain pixels solved as one batch (bounds peak memory).
BATCH_PIXELS = 8_000_000

def _as_channels(x: np.ndarray, colour: str) -> np.ndarray:
    """(H, W) → (H, W, 1); (H, W, 3) → (H, W, 3) in the working colour space."""
    if x.ndim == 2:
        return x[..., None]
    if colour == "opponent":
        if x.shape[2] != 3:
            raise ValidationError(f"colour='opponent' needs 3 channels, got {x.shape}")
        return np.einsum("ij,hwj->hwi", OPPONENT, x, dtype=np.float32, optimize=True)
    return x


def _from_channels(x: np.ndarray, ndim: int, colour: str) -> np.ndarray:
    if ndim == 2:
        return x[..., 0]
    if colour == "opponent":
        return np.einsum("ji,hwj->hwi", OPPONENT, x, dtype=np.float32, optimize=True)
    return x


def deconvolve(blurred: np.ndarray, kernel: np.ndarray, config: DeconvConfig = DeconvConfig(), *,
               helpers=None, helper_weights=None, helper_masks=None, noise_std: float | None = None,
               main_estimate=None, data_mask=None, stats: dict | None = None) -> np.ndarray:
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
        ``μ_i`` (default all 1); e.g. ``1/kernel_blurriness(k_i)``. Only ratios matter;
        the overall strength is ``config.mu``.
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
    k = _check_kernel(kernel, "deconvolve")
    if config.boundary == "circular" and (k.shape[0] > B.shape[0] or k.shape[1] > B.shape[1]):
        raise ValidationError(f"deconvolve: kernel {k.shape} larger than the image {B.shape[:2]}")
    if config.lam is not None:
        lam = float(config.lam)
    else:
        lam = default_lambda(estimate_noise_std(B) if noise_std is None else noise_std)
    Bc = _as_channels(B, config.colour)
    target = cover = None
    mu_eff = 0.0
    if helpers is not None and len(helpers) > 0:
        target, cover = _helper_target(B, helpers, helper_weights, helper_masks, config.colour)
        mu_eff = float(config.mu)
        if cover is not None:
            # Where helpers lack data, complete the target with the main frame's own
            # single-frame estimate (its penalty-free optimum), so the penalty is neutral
            # there; see "Helper masks" in the module docstring.
            if main_estimate is None:
                main_estimate = deconvolve(B, k, config, noise_std=noise_std if config.lam is None else None)
            I0 = np.asarray(main_estimate, dtype=np.float32)
            if I0.shape != B.shape:
                raise ValidationError(f"main_estimate has shape {I0.shape}, expected {B.shape}")
            target += (1 - cover)[..., None] * _as_channels(I0, config.colour)
            cover = None
    mask = _check_data_mask(data_mask, B.shape[:2], config.boundary)
    solver = _Solver(B.shape[:2], k, config, lam, mu_eff, data_mask=mask)
    nch = Bc.shape[2]
    planes = np.ascontiguousarray(np.moveaxis(Bc, 2, 0))
    tplanes = None if target is None else np.ascontiguousarray(np.moveaxis(target, 2, 0))
    # channels share one batched solve while the stack is small; big frames go one by one
    step = nch if nch * solver.shape[0] * solver.shape[1] <= BATCH_PIXELS else 1
    out = np.empty(Bc.shape, np.float32)
    for c0 in range(0, nch, step):
        sl = slice(c0, c0 + step)
        res = solver.solve(planes[sl], None if tplanes is None else tplanes[sl], cover)
        out[..., sl] = np.moveaxis(res, 0, 2)
    if stats is not None:
        stats.update(domain_shape=solver.shape, lam=lam, channels=nch,
                     n_fft=1 + (solver.n_fft - 1) // nch, n_ifft=solver.n_ifft // nch)
    return _from_channels(out, B.ndim, config.colour)


def _check_data_mask(data_mask, shape, boundary):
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


def _helper_target(B, helpers, weights, masks, colour):
    """Σ w_i m_i I_i per channel and the coverage Σ w_i m_i (None if full everywhere)."""
    n = len(helpers)
    wts = np.ones(n) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
    if wts.size != n or np.any(~np.isfinite(wts)) or np.any(wts < 0) or wts.sum() <= 0:
        raise ValidationError(f"helper_weights must be {n} finite non-negative numbers with a positive sum, got {weights}")
    if masks is not None and len(masks) != n:
        raise ValidationError(f"helper_masks has {len(masks)} entries for {n} helpers")
    wts = wts / wts.sum()
    target = np.zeros(B.shape if B.ndim == 3 else B.shape + (1,), np.float32)
    cover = np.zeros(B.shape[:2], np.float32)
    for i, h in enumerate(helpers):
        h = np.asarray(h, dtype=np.float32)
        if h.shape != B.shape:
            raise ValidationError(f"helper {i} has shape {h.shape}, expected {B.shape}")
        m = np.ones(B.shape[:2], np.float32) if masks is None else np.asarray(masks[i], dtype=np.float32)
        if m.shape != B.shape[:2]:
            raise ValidationError(f"helper_masks[{i}] has shape {m.shape}, expected {B.shape[:2]}")
        m = np.clip(np.nan_to_num(m), 0, 1) * ~np.any(~np.isfinite(h.reshape(B.shape[0], B.shape[1], -1)), axis=2)
        hc = _as_channels(np.nan_to_num(h), colour)
        target += np.float32(wts[i]) * m[..., None] * hc
        cover += np.float32(wts[i]) * m
    full = bool(np.all(cover >= 1 - 1e-6))
    return target, (None if full else cover)


def deconvolve_tiles(blurred: np.ndarray, grid: TileGrid, kernels, config: DeconvConfig = DeconvConfig(), *,
                     helpers=None, helper_weights=None, helper_masks=None, noise_std: float | None = None,
                     main_estimate=None, data_mask=None, job: Job | None = None) -> np.ndarray:
    """Deconvolve each tile with its own kernel and blend the tiles with smooth windows.

    Each tile ``(i, j)`` is solved on its extent (core + ``grid.overlap_px``) enlarged by the
    kernel radius plus ``config.pad_px`` on every side, clipped to the image (beyond the
    image the masked boundary model takes over), cropped back to its extent and blended
    with :func:`phonedeblur.tiles.blend_tiles` (raised-cosine partition of unity across the
    overlaps, so no seams).

    Parameters
    ----------
    blurred : (H, W[, 3]) float32, linear intensity
    grid : TileGrid of the image (``grid.height, grid.width == H, W``)
    kernels : list of ny lists of nx kernels
    config : DeconvConfig
    helpers : list of (H, W[, 3]) arrays, optional
        Aligned deblurred helper images.
    helper_weights : list of (ny, nx) arrays, optional
        Per-tile ``μ_i`` of each helper (default 1).
    helper_masks : list of (H, W) arrays, optional
        Valid-pixel masks of the helpers.
    noise_std : float, optional
        Noise std for the default λ; estimated once on the whole image if None.
    main_estimate : (H, W[, 3]) array, optional
        Single-frame result for the main image, used where helper masks leave pixels
        uncovered (see :func:`deconvolve`).
    data_mask : (H, W) array, optional
        Observed pixels of ``blurred`` (see :func:`deconvolve`), cut per tile like it.
    job : Job, optional
        Progress ``("tiles", done, ny·nx)`` after each tile; cancellation is checked before
        each tile and raises :class:`~phonedeblur.errors.Cancelled` naming it.

    Returns
    -------
    (H, W[, 3]) float32
    """
    B = np.asarray(blurred, dtype=np.float32)
    if B.ndim not in (2, 3) or B.shape[:2] != (grid.height, grid.width):
        raise ValidationError(f"deconvolve_tiles: image shape {B.shape} does not match grid "
                              f"{grid.height}x{grid.width}")
    ny, nx = grid.shape
    if len(kernels) != ny or any(len(row) != nx for row in kernels):
        raise ValidationError(f"deconvolve_tiles: kernels must be {ny} lists of {nx} kernels")
    nh = 0 if helpers is None else len(helpers)
    if helper_weights is not None:
        if len(helper_weights) != nh:
            raise ValidationError(f"helper_weights has {len(helper_weights)} entries for {nh} helpers")
        helper_weights = [np.asarray(w, dtype=np.float64) for w in helper_weights]
        for h, w in enumerate(helper_weights):
            if w.shape != (ny, nx):
                raise ValidationError(f"helper_weights[{h}] has shape {w.shape}, expected {(ny, nx)}")
    mask = _check_data_mask(data_mask, B.shape[:2], config.boundary)
    if config.lam is None and noise_std is None:
        noise_std = estimate_noise_std(B)
    total = ny * nx
    outs = [[None] * nx for _ in range(ny)]
    job = as_job(job)

    def solve(i, j):
        job.check(f"before deconvolving tile ({i}, {j}) of {ny}x{nx}")
        k = _check_kernel(kernels[i][j], f"deconvolve_tiles tile ({i}, {j})")
        margin = (k.shape[0] // 2 + config.pad_px, k.shape[1] // 2 + config.pad_px)
        region, inner = tile_region(grid, i, j, margin)
        kw = {}
        if mask is not None:
            kw["data_mask"] = mask[region]
        if nh:
            kw["helpers"] = [np.asarray(h)[region] for h in helpers]
            if helper_weights is not None:
                kw["helper_weights"] = [w[i, j] for w in helper_weights]
            if helper_masks is not None:
                kw["helper_masks"] = [np.asarray(m)[region] for m in helper_masks]
            if main_estimate is not None:
                kw["main_estimate"] = np.asarray(main_estimate)[region]
        outs[i][j] = deconvolve(B[region], k, tile_config, noise_std=noise_std, **kw)[inner]

    # Tiles are independent: solve them on a thread pool (numpy and scipy.fft release the
    # GIL), each tile's FFTs single-threaded so the pool does not oversubscribe the cores.
    threads = config.tile_threads or (os.cpu_count() or 1)
    tile_config = replace(config, workers=1) if threads > 1 and config.workers is None else config
    order = [(i, j) for i in range(ny) for j in range(nx)]
    if threads > 1 and total > 1:
        with ThreadPoolExecutor(max_workers=min(threads, total)) as pool:
            futures = [pool.submit(solve, i, j) for i, j in order]
            for n, fut in enumerate(futures):
                fut.result()
                job.progress("tiles", n + 1, total)
    else:
        for n, (i, j) in enumerate(order):
            solve(i, j)
            job.progress("tiles", n + 1, total)
    return blend_tiles(outs, grid)


def deconvolve_display(image: np.ndarray, grid: TileGrid, kernels, config: DeconvConfig = DeconvConfig(), *,
                       response=None, **kwargs) -> np.ndarray:
    """Display-referred image in, display-referred uint8 out: undo the camera response,
    :func:`deconvolve_tiles` in linear intensity, re-apply the response.

    ``response`` defaults to :class:`phonedeblur.response.GammaResponse` (γ = 2.2); any
    object with ``to_linear`` and ``to_display_u8`` works. Helpers in ``kwargs`` must already
    be linear.
    """
    from .response import GammaResponse
    resp = GammaResponse() if response is None else response
    lin = resp.to_linear(image)
    return resp.to_display_u8(deconvolve_tiles(lin, grid, kernels, config, **kwargs))
