"""Comparing kernels up to the blind problem's translation ambiguity."""

from __future__ import annotations

import numpy as np
from scipy.signal import fftconvolve

__all__ = ["aligned_psnr", "kernel_ncc", "register_translation"]


def kernel_ncc(estimate: np.ndarray, reference: np.ndarray, *, max_shift_px: int | None = None) -> float:
    """Normalised cross-correlation of two kernels, maximised over integer shifts.

    Blind estimates are defined up to one translation of kernel and latent together
    (seed 000 eq. 4–5 for a single block), so the score is the best over shifts of at most
    ``max_shift_px`` (default: any). Kernels of different odd sizes are compared about
    their centres. 1: the same shape.
    """
    a = np.asarray(estimate, dtype=np.float64)
    b = np.asarray(reference, dtype=np.float64)
    n = max(a.shape[0], b.shape[0], a.shape[1], b.shape[1])

    def pad(k):
        out = np.zeros((n, n))
        y0, x0 = (n - k.shape[0]) // 2, (n - k.shape[1]) // 2
        out[y0:y0 + k.shape[0], x0:x0 + k.shape[1]] = k
        return out - out.mean()

    a, b = pad(a), pad(b)
    den = np.sqrt((a * a).sum() * (b * b).sum())
    if den <= 0:
        return 0.0
    xc = fftconvolve(a, b[::-1, ::-1], mode="full")
    if max_shift_px is not None:
        c = n - 1
        m = int(max_shift_px)
        xc = xc[max(c - m, 0):c + m + 1, max(c - m, 0):c + m + 1]
    return float(xc.max() / den)


def register_translation(image: np.ndarray, reference: np.ndarray) -> tuple[float, float]:
    """Sub-pixel translation ``(dx, dy)`` of ``image`` relative to ``reference`` (phase
    correlation with a Hann window, OpenCV), pixels: ``image(x) ≈ reference(x − d)``."""
    import cv2

    def grey(a):
        a = np.asarray(a, dtype=np.float32)
        return a.mean(axis=2) if a.ndim == 3 else a

    a, b = grey(image), grey(reference)
    win = cv2.createHanningWindow(a.shape[::-1], cv2.CV_32F)
    (dx, dy), _ = cv2.phaseCorrelate(b, a, win)
    return float(dx), float(dy)


def aligned_psnr(image: np.ndarray, reference: np.ndarray, *, border_px: int = 0,
                 max_shift_px: float = 8.0) -> tuple[float, tuple[float, float]]:
    """PSNR after undoing a global sub-pixel translation (at most ``max_shift_px``).

    A blind result is referred to its own estimate of the latent pose, not the simulator's
    mid-exposure pose; the benchmark scores every method (gyro oracle included) this way,
    as Köhler et al. (ECCV 2012) align before scoring. Returns ``(psnr_db, (dx, dy))``.
    """
    import cv2

    from ..metrics import psnr

    dx, dy = register_translation(image, reference)
    if np.hypot(dx, dy) > max_shift_px:
        dx = dy = 0.0
    img = np.asarray(image)
    M = np.float32([[1, 0, -dx], [0, 1, -dy]])
    moved = cv2.warpAffine(img, M, (img.shape[1], img.shape[0]), flags=cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_REFLECT)
    return psnr(moved, reference, border_px=border_px), (dx, dy)
