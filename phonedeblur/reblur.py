"""Re-blurring: a latent image convolved with per-tile kernels (the forward model ``k ⊛ I``).

Used to compare like with like (the main estimate re-blurred with a helper's kernels against
the helper's own observation, :func:`phonedeblur.align.refine_helper`) and for data
residuals (:mod:`phonedeblur.guard`).

Kernel convention of :mod:`phonedeblur.kernels`: ``k[r+dy, c+dx]`` is the fraction of the
exposure during which a latent point ``p`` is seen at ``p + (dx, dy)``, so a uniform blur is
``B(x) = Σ_s k(s) L(x − s)`` (a true convolution). Each tile's convolution is computed on its
extent with :func:`cv2.filter2D` (a correlation, so the kernel is flipped), the border
replicated, and the tiles blended with the raised-cosine windows of
:func:`phonedeblur.tiles.blend_tiles` (no seams).
"""

from __future__ import annotations

import cv2
import numpy as np

from .errors import ValidationError
from .tiles import TileGrid, blend_tiles, tile_region


def convolve(image: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    """``k ⊛ image`` (same size, replicated border) for ``(H, W[, C])`` float images; float32."""
    img = np.ascontiguousarray(np.asarray(image, dtype=np.float32))
    k = np.asarray(kernel, dtype=np.float32)
    if k.ndim != 2 or k.shape[0] % 2 != 1 or k.shape[1] % 2 != 1:
        raise ValidationError(f"reblur: kernel must be 2-D with odd sides, got shape {k.shape}")
    out = cv2.filter2D(img, cv2.CV_32F, np.ascontiguousarray(k[::-1, ::-1]), borderType=cv2.BORDER_REPLICATE)
    return out.reshape(img.shape)


def reblur(image: np.ndarray, grid: TileGrid, kernels) -> np.ndarray:
    """The image blurred by tile ``(i, j)``'s kernel on that tile, blended across tiles.

    Parameters
    ----------
    image : (H, W[, C]) float, linear intensity
    grid : TileGrid of the image
    kernels : ny lists of nx kernels (module convention of :mod:`phonedeblur.kernels`)

    Returns
    -------
    (H, W[, C]) float32
        Each tile is convolved on its extent enlarged by the kernel radius (so the result is
        exact on the extent up to the image border, where the border is replicated).
    """
    img = np.asarray(image, dtype=np.float32)
    if img.shape[:2] != (grid.height, grid.width):
        raise ValidationError(f"reblur: image shape {img.shape} does not match grid {grid.height}x{grid.width}")
    ny, nx = grid.shape
    if len(kernels) != ny or any(len(row) != nx for row in kernels):
        raise ValidationError(f"reblur: kernels must be {ny} lists of {nx} kernels")
    if ny == 1 and nx == 1:
        return convolve(img, kernels[0][0])
    outs = [[None] * nx for _ in range(ny)]
    for i in range(ny):
        for j in range(nx):
            k = np.asarray(kernels[i][j])
            region, inner = tile_region(grid, i, j, (k.shape[0] // 2, k.shape[1] // 2))
            outs[i][j] = convolve(img[region], k)[inner]
    return blend_tiles(outs, grid)


__all__ = ["convolve", "reblur"]
