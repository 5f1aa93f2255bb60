"""Image quality measures: full-reference (PSNR, SSIM) and a no-reference sharpness.

Full-reference scores compare display-referred images (what a person sees) in ``[0, 1]``
via scikit-image's metrics. ``border_px`` crops a margin on every side first (the
"interior" score); a border of 0 scores the full frame.
"""

from __future__ import annotations

import numpy as np
from skimage.metrics import peak_signal_noise_ratio, structural_similarity


def _as_unit(img: np.ndarray) -> np.ndarray:
    a = np.asarray(img)
    if a.dtype == np.uint8:
        return a.astype(np.float64) / 255.0
    if a.dtype == np.uint16:
        return a.astype(np.float64) / 65535.0
    return np.clip(a.astype(np.float64), 0.0, 1.0)


def _crop(a: np.ndarray, border_px: int) -> np.ndarray:
    return a[border_px:a.shape[0] - border_px, border_px:a.shape[1] - border_px] if border_px else a


def psnr(image: np.ndarray, reference: np.ndarray, *, border_px: int = 0) -> float:
    """PSNR in dB of ``image`` against ``reference`` (uint8/uint16 or float in [0, 1])."""
    a, b = _crop(_as_unit(image), border_px), _crop(_as_unit(reference), border_px)
    return float(peak_signal_noise_ratio(b, a, data_range=1.0))


def ssim(image: np.ndarray, reference: np.ndarray, *, border_px: int = 0) -> float:
    """Mean SSIM (Wang et al. 2004, Gaussian window σ = 1.5) against ``reference``."""
    a, b = _crop(_as_unit(image), border_px), _crop(_as_unit(reference), border_px)
    kw = dict(channel_axis=2) if a.ndim == 3 else {}
    return float(structural_similarity(b, a, data_range=1.0, gaussian_weights=True, sigma=1.5,
                                       use_sample_covariance=False, **kw))


def sharpness(image: np.ndarray, *, border_px: int = 0, percentile: float = 99.0) -> float:
    """No-reference sharpness: strength of the strongest edges, robust to noise.

    The ``percentile`` (99 %) of the gradient magnitude of the grey image in [0, 1], after a
    light Gaussian smoothing (σ = 0.7 px) that removes pixel noise but not edges, ×100
    (grey levels per pixel, in %). Blur lowers the strongest edges' slope; noise and JPEG
    artefacts hardly reach the top percentile (the variance of the Laplacian, by contrast,
    rises with noise and ranks a noisy blurred frame above its sharp truth). Over-sharpening
    and ringing raise it too: compare images of one scene only.
    """
    import cv2

    a = _crop(_as_unit(image), border_px)
    g = (a.mean(axis=2) if a.ndim == 3 else a).astype(np.float32)
    g = cv2.GaussianBlur(g, (0, 0), 0.7)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    return float(100.0 * np.percentile(np.hypot(gx, gy), percentile))


__all__ = ["psnr", "sharpness", "ssim"]
