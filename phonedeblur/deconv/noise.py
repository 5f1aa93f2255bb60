"""Noise level and the noise-aware data weight λ of the deconvolution.

``estimate_noise_std`` (Donoho's wavelet MAD) reads σ off an image; ``default_lambda``
maps it to λ (fitted in docs/deconvolution.md). ``estimate_noise_level`` reads σ off a
compressed (JPEG, 4:2:0) colour frame, where the finest scale no longer carries the noise.
σ and images in linear intensity.
"""

from __future__ import annotations

import cv2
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


#: Rec. 601 luma weights (what JPEG and H.264 keep at full resolution).
LUMA_WEIGHTS = (0.299, 0.587, 0.114)


def _haar_level(x: np.ndarray):
    """One orthonormal 2-D Haar step: (LL, HH, LH, HL), each half the size."""
    h, w = (x.shape[0] // 2) * 2, (x.shape[1] // 2) * 2
    x = x[:h, :w]
    a, b, c, d = x[0::2, 0::2], x[0::2, 1::2], x[1::2, 0::2], x[1::2, 1::2]
    return 0.5 * (a + b + c + d), 0.5 * (a - b - c + d), 0.5 * (a + b - c - d), 0.5 * (a - b + c - d)


def estimate_noise_level(image: np.ndarray, *, level: int = 2, flat_quantile: float = 0.3,
                         window: int = 5) -> float:
    """Std of the sensor's white noise in a compressed frame, per channel, linear units.

    JPEG quantises the finest DCT frequencies of the luma to zero and subsamples the chroma
    (4:2:0), so the finest-scale estimator :func:`estimate_noise_std` reads what is left of
    the noise there: measured 0.58× the simulator's true σ at JPEG 92 (down to 0.28×),
    0.31× at JPEG 80 (``benchmarks/bench_robust.py noise``). Here:

    1. luma ``Y = Σ w_c I_c / ‖w‖`` (:data:`LUMA_WEIGHTS`; dividing by ‖w‖ keeps the std
       of white per-channel noise σ, so the result is in per-channel units) — chroma
       subsampling does not touch it;
    2. the ``level``-th orthonormal Haar level (default 2: 4 px cells, DCT frequencies 2–3
       of 8, which JPEG at quality ≥ 80 keeps), white noise of std σ stays σ there;
    3. ``median(|HH|) / 0.6745`` (Donoho & Johnstone 1994) over the ``flat_quantile``
       (30 %) of cells whose horizontal + vertical detail energy, averaged over ``window``
       × ``window`` cells, is lowest: at this scale the image's own content is much
       stronger than at the finest, and the flat cells are where it is weakest.

    Measured against the simulator's σ (0.005–0.02, 8 scenes, blurred, 320×240): mean
    1.18× (0.86–1.46) at JPEG 100 and 92, 0.85× at JPEG 80. It cannot read noise that the
    encoder removed: H.264 at phone bitrates (0.1–0.25 bit/px) keeps 0.11–0.37× of it.
    """
    img = np.asarray(image, dtype=np.float64)
    if img.ndim == 3 and img.shape[2] == 3:
        wts = np.asarray(LUMA_WEIGHTS)
        y = img @ (wts / np.linalg.norm(wts))
    elif img.ndim == 2 or (img.ndim == 3 and img.shape[2] == 1):
        y = img.reshape(img.shape[:2])
    else:
        raise ValidationError(f"estimate_noise_level needs an (H, W), (H, W, 1) or (H, W, 3) image, got {img.shape}")
    if level < 1 or not 0 < flat_quantile <= 1 or window < 1:
        raise ValidationError(f"estimate_noise_level: level >= 1, flat_quantile in (0, 1], window >= 1; got "
                              f"{level}, {flat_quantile}, {window}")
    if min(y.shape) < 2 ** level * 4:
        raise ValidationError(f"estimate_noise_level: image {img.shape} too small for Haar level {level}")
    for _ in range(level):
        y, hh, lh, hl = _haar_level(y)
    energy = cv2.blur((np.abs(lh) + np.abs(hl)).astype(np.float32), (window, window))
    flat = energy <= np.quantile(energy, flat_quantile)
    return float(np.median(np.abs(hh[flat])) / 0.6745)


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


__all__ = ["LAMBDA_COEF", "LAMBDA_EXP", "LUMA_WEIGHTS", "NOISE_FLOOR", "default_lambda", "estimate_noise_level",
           "estimate_noise_std"]
