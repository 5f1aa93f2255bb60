"""The intermediate latent of the blind estimation: L0-regularised deconvolution per tile.

Xu, Zheng & Jia, "Unnatural L0 sparse representation for natural image deblurring" (CVPR
2013) and Pan et al. ("Deblurring text images via L0-regularized intensity and gradient
prior", CVPR 2014) estimate the kernel against a latent that is *not* a natural image: the
minimiser of ::

    min_S  ‖k ⊛ S − B‖² + λ ‖∇S‖₀                                     (Xu et al. 2013, eq. 5)

is piecewise constant with step edges, so the kernel step cannot explain the blur by a
latent that is itself still blurred (the MAP "no-blur" bias of a natural-image prior,
Levin et al. 2009, which made our kernels too compact). It is solved by half-quadratic
splitting (Xu et al. 2011, "Image smoothing via L0 gradient minimization"): with auxiliary
gradients ``(h, v)`` and a weight ``β`` that doubles from ``2λ`` to ``beta_max``,

* ``(h, v) = ∇S`` where ``|∇S|² ≥ λ/β``, else ``0`` (hard threshold, exact for the L0 term);
* ``S = F⁻¹[(conj(K)·F(B) + β(conj(Dx)·F(h) + conj(Dy)·F(v))) / (|K|² + β(|Dx|² + |Dy|²))]``.

Spatially varying blur is handled as the rest of the package does (efficient filter flow):
each tile of a :class:`~phonedeblur.tiles.TileGrid` is solved with its own kernel on its
extent plus a margin of the kernel radius (edge-replicated to a periodic domain), and the
tiles are blended with the raised-cosine windows of :func:`phonedeblur.tiles.blend_tiles`.
Intensities are those of ``B`` (linear grey, about [0, 1]); λ is in the units of ``|∇S|²``.
"""

from __future__ import annotations

import numpy as np
import scipy.fft as sfft

from ..errors import ValidationError
from ..tiles import TileGrid, blend_tiles, tile_region

__all__ = ["l0_deconvolve", "l0_deconvolve_tiles"]


def _psf2otf(k: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Real-FFT transfer function of kernel ``k`` centred at the origin of a ``shape`` domain."""
    pad = np.zeros(shape, np.float64)
    kh, kw = k.shape
    pad[:kh, :kw] = k
    pad = np.roll(pad, (-(kh // 2), -(kw // 2)), axis=(0, 1))
    return sfft.rfft2(pad)


def l0_deconvolve(B: np.ndarray, kernel: np.ndarray, lam: float, *, beta_max: float = 1e5,
                  beta_rate: float = 2.0) -> np.ndarray:
    """``argmin_S ‖k ⊛ S − B‖² + λ‖∇S‖₀`` on a periodic domain (module docstring).

    ``B`` (H, W) float, already padded by the caller where circularity matters; ``kernel``
    odd-sized, sum 1 (the convention of :mod:`phonedeblur.kernels`). Returns float32 (H, W).
    """
    B = np.asarray(B, dtype=np.float64)
    if B.ndim != 2:
        raise ValidationError(f"l0_deconvolve: B must be (H, W), got {B.shape}")
    if not lam > 0 or not beta_rate > 1:
        raise ValidationError(f"l0_deconvolve: lam {lam} must be > 0 and beta_rate {beta_rate} > 1")
    shape = B.shape
    Fk = _psf2otf(np.asarray(kernel, dtype=np.float64), shape)
    dx = np.zeros(shape)
    dx[0, 0], dx[0, -1] = -1.0, 1.0            # S[y, x+1] − S[y, x] as a circular correlation
    dy = np.zeros(shape)
    dy[0, 0], dy[-1, 0] = -1.0, 1.0
    Fdx, Fdy = sfft.rfft2(dx), sfft.rfft2(dy)      # transfer functions of the forward differences
    num_data = np.conj(Fk) * sfft.rfft2(B)
    den_data = (Fk * np.conj(Fk)).real
    den_grad = (Fdx * np.conj(Fdx)).real + (Fdy * np.conj(Fdy)).real
    S = B.copy()
    beta = 2.0 * lam
    while beta < beta_max:
        h = np.roll(S, -1, axis=1) - S
        v = np.roll(S, -1, axis=0) - S
        small = h * h + v * v < lam / beta
        h[small] = 0.0
        v[small] = 0.0
        Fg = np.conj(Fdx) * sfft.rfft2(h) + np.conj(Fdy) * sfft.rfft2(v)
        S = sfft.irfft2((num_data + beta * Fg) / (den_data + beta * den_grad), s=shape)
        beta *= beta_rate
    return S.astype(np.float32)


def l0_deconvolve_tiles(B: np.ndarray, grid: TileGrid, kernels, lam: float, *, beta_max: float = 1e5,
                        beta_rate: float = 2.0) -> np.ndarray:
    """:func:`l0_deconvolve` per tile of ``grid`` with ``kernels[i][j]``, blended (module docstring).

    Each tile is solved on its extent plus a margin of its kernel radius + 2 (clipped to the
    image), edge-replicated by the kernel radius again to a periodic domain, then cropped
    back to its extent.
    """
    B = np.asarray(B, dtype=np.float32)
    if B.ndim != 2 or B.shape != (grid.height, grid.width):
        raise ValidationError(f"l0_deconvolve_tiles: image {B.shape} does not match grid {grid.height}x{grid.width}")
    ny, nx = grid.shape
    outs = [[None] * nx for _ in range(ny)]
    for i in range(ny):
        for j in range(nx):
            k = np.asarray(kernels[i][j], dtype=np.float64)
            ry, rx = k.shape[0] // 2, k.shape[1] // 2
            region, inner = tile_region(grid, i, j, (ry + 2, rx + 2))
            Bt = np.pad(B[region], ((ry + 1, ry + 1), (rx + 1, rx + 1)), mode="edge")
            dom = (sfft.next_fast_len(Bt.shape[0], real=True), sfft.next_fast_len(Bt.shape[1], real=True))
            Bt = np.pad(Bt, ((0, dom[0] - Bt.shape[0]), (0, dom[1] - Bt.shape[1])), mode="edge")
            S = l0_deconvolve(Bt, k, lam, beta_max=beta_max, beta_rate=beta_rate)
            S = S[ry + 1:ry + 1 + (region[0].stop - region[0].start), rx + 1:rx + 1 + (region[1].stop - region[1].start)]
            outs[i][j] = S[inner]
    return blend_tiles(outs, grid)
