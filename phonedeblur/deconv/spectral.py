"""The I-subproblem of half-quadratic splitting: a quadratic solved by real FFTs ([KF09] eq. 3).

On the periodic solve domain::

    F(I) = [λ conj(K)·F(B̃) + λμ F(H̃) + β F(∂xᵀw_x + ∂yᵀw_y)] / [λ|K|² + λμ + β(|Dx|²+|Dy|²)]

``B̃``/``H̃`` are the data / helper targets completed on the unobserved pixels
(:mod:`.boundary`). Everything but the three spatial arrays is precomputed per kernel
(:func:`otf`); the denominator is built per row chunk from the separable
``|Dy|² + |Dx|²`` and never stored (:func:`spectral_rows`).
"""

from __future__ import annotations

import numpy as np
import scipy.fft as sfft

from ..errors import ValidationError
from .parallel import CHUNK_ELEMS


def check_kernel(kernel, where: str) -> np.ndarray:
    """The kernel as float32 normalised to sum 1; ValidationError (naming ``where``) unless odd-shaped, finite, positive sum."""
    k = np.asarray(kernel, dtype=np.float32)
    if k.ndim != 2 or k.shape[0] % 2 != 1 or k.shape[1] % 2 != 1:
        raise ValidationError(f"{where}: kernel must be a 2-D odd-shaped array, got shape {k.shape}")
    if not np.all(np.isfinite(k)) or k.sum() <= 0:
        raise ValidationError(f"{where}: kernel must be finite with a positive sum")
    return k / k.sum()


def otf(kernel: np.ndarray, shape: tuple[int, int], workers) -> np.ndarray:
    """rfft2 of the kernel placed with its centre at (0, 0) of a periodic ``shape`` array."""
    kh, kw = kernel.shape
    if kh > shape[0] or kw > shape[1]:
        raise ValidationError(f"kernel {kernel.shape} larger than the solve domain {shape}")
    big = np.zeros(shape, np.float32)
    big[:kh, :kw] = kernel
    big = np.roll(big, (-(kh // 2), -(kw // 2)), axis=(0, 1))
    return sfft.rfft2(big, workers=workers)


def scale_complex(X: np.ndarray, real: np.ndarray):
    """``X *= real`` for complex64 ``X`` and a float32 array broadcast over its last axes,
    without promoting ``real`` to complex (a real multiply of the interleaved parts)."""
    Xv = X.view(np.float32).reshape(X.shape + (2,))
    Xv *= real[..., None]


def spectral_rows(FD, N0, num, Kc, base_den, fy, fx, beta: float, r0: int, r1: int):
    """I-step division on spectrum rows r0…r1−1 of every channel ([KF09] eq. 3)::

        FD ← (FD + N0 [+ Kc·num]) / (base_den + β(|Dy|² + |Dx|²))

    ``FD``, ``N0``, ``num``: (C, Hp, Wf) complex64; ``Kc``, ``base_den``: (Hp, Wf);
    ``fy``: (Hp,), ``fx``: (Wf,) float32 (the separable ``|Dy|²``, ``|Dx|²``). Chunked so
    the denominator is built in cache and never stored whole.
    """
    Wf = FD.shape[-1]
    R = max(1, min(r1 - r0, CHUNK_ELEMS // Wf))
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
            scale_complex(f, iv)


__all__ = ["check_kernel", "otf", "scale_complex", "spectral_rows"]
