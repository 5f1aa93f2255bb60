"""Noise level and the noise-aware data weight λ of the deconvolution.

``estimate_noise_std`` (Donoho's wavelet MAD) reads σ off an image; ``default_lambda``
maps it to λ (fitted in docs/deconvolution.md). σ and images in linear intensity.
"""

from __future__ import annotations

import numpy as np

from ..errors import ValidationError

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


__all__ = ["LAMBDA_COEF", "LAMBDA_EXP", "NOISE_FLOOR", "default_lambda", "estimate_noise_std"]
