"""Consistency guard: the multi-frame result must explain the main observation where it is used.

The multi-frame deconvolution (seed 001, "extension to multiple frames") pulls the main
frame's estimate towards aligned deblurred helpers. Where a helper is misaligned, moved, or
wrong, the result acquires content the main frame did not see: re-blurred with the main
frame's own kernels it no longer reproduces the main observation. This module measures that,
region by region, and falls back to the single-frame result there.

Data residual
-------------
For an estimate ``I`` of the latent image, the residual of the forward model is
``r_I = M ⊙ (k ⊛ I − B)`` (linear intensity, per-tile kernels,
:func:`phonedeblur.reblur.reblur`; ``M`` the observed pixels). Its local energy is
``e_I(x) = G_s ⋆ (M Σ_c r_I²) / (C · G_s ⋆ M)``, a Gaussian window of σ = ``window_px``
(mean over the ``C`` colour channels). For the single-frame result ``e_single`` is about
the noise variance ``σ²`` (it is fitted to ``B``); an estimate that adds correct detail the
main frame could not see (frequencies its kernel removes) leaves ``e`` unchanged, one that
adds wrong content raises it. The guard therefore compares the relative excess
``Δ(x) = (e_multi(x) − e_single(x)) / e_single(x)`` with a tolerance ``τ``. Relative,
because the single-frame result over-fits the data: on simulated strong-blur sessions the
TRUE latent image's residual energy was 8–22 % above the single-frame result's, and 5–11
times the noise variance the deconvolution's estimator reads off a JPEG frame (model and
JPEG errors), so neither ``σ²`` nor ``e_single`` alone is the level of a correct answer;
``τ`` must exceed the truth's own excess. Measured (``benchmarks/bench_multi.py``, and
the 320×240 session of ``tests/test_pipeline.py``): a correct multi-frame result's median
excess is −0.1 to 0.2 on 40–60 px blur but 0.8 (90th percentile 2.5) on a 4× shake with
an estimated sync, where it is 1.3 dB better than the single frame; τ = 0.3 gave back 77 %
of that frame (−1.05 dB), τ = 1.5 16 % (−0.21 dB), τ = 3 3 % (−0.02 dB), while on six
strong-blur sessions τ = 0.3–1 gained up to +0.3 dB and τ = 3 ±0.02 dB; on the first
default session of ``bench_pipeline.py quality`` (rocket, seed 100, true calibration)
τ = 3 gave back 2.2 % (−0.15 dB), τ = 5 (ρ = 2) 0.6 % (−0.04 dB), τ = 10 nothing. The data
residual separates wrong content from correct detail only coarsely, so the default τ = 5
guards against gross inconsistency (ghosts of a misregistered helper, a moved object) and
leaves the rest to the multi-frame weights:

``α(x) = clip((Δ(x) − τ) / ρ, 0, 1)``, smoothed again by ``G_s`` (no seams), and

``I_out = (1 − α) · I_multi + α · I_single``.

Only regions whose multi-frame result explains the main observation worse than the
single-frame one by more than ``τ σ²`` fall back, and only as far as needed; the blend is
smooth at the scale of the window.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .errors import ValidationError
from .reblur import reblur
from .tiles import TileGrid


@dataclass(frozen=True)
class GuardConfig:
    """Settings of :func:`guard`.

    Attributes
    ----------
    window_px : float
        σ of the Gaussian window of the local residual energy and of the smoothing of the
        fallback weight, pixels (16).
    tolerance : float
        ``τ``: relative excess residual energy over the single-frame result accepted
        without falling back (5.0; see the module docs for the measurements).
    ramp : float
        ``ρ``: relative excess beyond ``τ`` over which the fallback weight rises from 0 to
        1 (2.0).
    """

    window_px: float = 16.0
    tolerance: float = 5.0
    ramp: float = 2.0

    def __post_init__(self):
        for name in ("window_px", "ramp"):
            if not getattr(self, name) > 0:
                raise ValidationError(f"GuardConfig.{name} must be > 0, got {getattr(self, name)}")
        if not self.tolerance >= 0:
            raise ValidationError(f"GuardConfig.tolerance must be >= 0, got {self.tolerance}")


@dataclass(frozen=True)
class GuardResult:
    """Output of :func:`guard`.

    Attributes
    ----------
    image : (H, W[, C]) float32
        The guarded result (linear).
    fallback : (H, W) float32
        ``α``: 0 where the multi-frame result is kept, 1 where the single-frame one is used.
    fallback_fraction : float
        Mean of ``α`` (fraction of the frame given back to the single-frame result).
    excess : (H, W) float32
        ``Δ``: local residual energy of the multi-frame result minus the single-frame
        one, relative to the single-frame one.
    """

    image: np.ndarray
    fallback: np.ndarray
    fallback_fraction: float
    excess: np.ndarray


def residual_energy(latent: np.ndarray, blurred: np.ndarray, grid: TileGrid, kernels, *,
                    data_mask: np.ndarray | None = None, window_px: float = 16.0) -> np.ndarray:
    """Local mean squared data residual ``e(x)`` of a latent estimate (see the module docs).

    Parameters
    ----------
    latent, blurred : (H, W[, C]) float, linear intensity
    grid, kernels : the blurred frame's tile grid and kernels
    data_mask : (H, W), optional
        Observed pixels of ``blurred`` (others do not count).
    window_px : float
        σ of the Gaussian window.

    Returns
    -------
    (H, W) float32
        Within a kernel radius of the image border the forward model uses a replicated
        border, so the residual there is only indicative.
    """
    L = np.asarray(latent, np.float32)
    B = np.asarray(blurred, np.float32)
    if L.shape != B.shape:
        raise ValidationError(f"residual_energy: latent {L.shape} and blurred {B.shape} differ")
    r = reblur(L, grid, kernels) - B
    r2 = r * r
    if r2.ndim == 3:
        r2 = r2.mean(axis=2)
    m = np.ones(r2.shape, np.float32) if data_mask is None else np.asarray(data_mask, np.float32)
    if m.shape != r2.shape:
        raise ValidationError(f"residual_energy: data_mask {m.shape} does not match {r2.shape}")
    num = cv2.GaussianBlur(r2 * m, (0, 0), window_px)
    den = cv2.GaussianBlur(m, (0, 0), window_px)
    return num / np.maximum(den, 1e-3)


def guard(multi: np.ndarray, single: np.ndarray, blurred: np.ndarray, grid: TileGrid, kernels,
          noise_std: float, config: GuardConfig = GuardConfig(), *,
          data_mask: np.ndarray | None = None) -> GuardResult:
    """Fall back to the single-frame result where the multi-frame one explains the data worse.

    Parameters
    ----------
    multi, single : (H, W[, C]) float32
        Multi-frame and single-frame latent estimates of the main frame, linear.
    blurred : (H, W[, C]) float32
        The main frame's linear (rectified) observation they were solved from.
    grid, kernels : the main frame's tile grid and kernels.
    noise_std : float
        Noise standard deviation of ``blurred`` (linear), > 0: a floor of the residual
        energy the excess is relative to (``max(e_single, σ²)``), so that a region the
        single-frame result fits exactly does not make every difference infinite.
    config : GuardConfig
    data_mask : (H, W), optional
        Observed pixels of ``blurred``.

    Returns
    -------
    GuardResult
    """
    if not noise_std > 0:
        raise ValidationError(f"guard: noise_std must be > 0, got {noise_std}")
    M = np.asarray(multi, np.float32)
    S = np.asarray(single, np.float32)
    if M.shape != S.shape:
        raise ValidationError(f"guard: multi {M.shape} and single {S.shape} differ")
    w = config.window_px
    e_m = residual_energy(M, blurred, grid, kernels, data_mask=data_mask, window_px=w)
    e_s = residual_energy(S, blurred, grid, kernels, data_mask=data_mask, window_px=w)
    excess = (e_m - e_s) / np.maximum(e_s, np.float32(noise_std ** 2))
    alpha = np.clip((excess - config.tolerance) / config.ramp, 0.0, 1.0).astype(np.float32)
    alpha = np.clip(cv2.GaussianBlur(alpha, (0, 0), w), 0.0, 1.0)
    a = alpha[..., None] if M.ndim == 3 else alpha
    out = M + a * (S - M)
    return GuardResult(image=out.astype(np.float32), fallback=alpha, fallback_fraction=float(alpha.mean()),
                       excess=excess.astype(np.float32))


__all__ = ["GuardConfig", "GuardResult", "guard", "residual_energy"]
