"""CPU reference of the rolling-shutter warp: inverse map by fixed-point iteration + ``cv2.remap``.

For each output pixel ``x_out`` (global shutter at ``t_ref``) we need the source row
``v`` that satisfies ``v = y(M(v)·x_out)`` with ``M(v) = K R(t(v))ᵀ R(t_ref) K⁻¹``
(:mod:`.geometry`). Starting from ``v₀ = v_out`` we iterate

.. math:: v_{k+1} = \\pi_y\\big(M(v_k)\\,x_{out}\\big),

a contraction whenever the image moves by less than one row per row of readout
(``|dv_src/dv| = f·|ω|·readout/(H-1) ≪ 1`` for hand shake: ~0.05 at 1 rad/s, f = 700 px,
readout 30 ms, H = 480), so a handful of iterations reach 1e-3 px. ``M(v)`` at fractional
``v`` is interpolated linearly between the homographies of whole rows (rows ``-1 … H``).
The source position is then sampled with ``cv2.remap`` (bilinear, edge pixels
replicated); an output pixel is valid when its source lies inside the image area
``[-0.5, W-0.5] × [-0.5, H-0.5]``.

``cv2.remap`` quantises sub-pixel positions to 1/32 px (OpenCV's ``INTER_BITS = 5``);
the map itself is float32 and exact to the iteration tolerance.
"""

from __future__ import annotations

import logging

import cv2
import numpy as np

from .geometry import RowWarp

log = logging.getLogger(__name__)

#: Default convergence tolerance of the row fixed-point iteration (pixels).
TOL_PX = 1e-3
#: Default iteration cap.
MAX_ITER = 30


def table_rows(height: int) -> np.ndarray:
    """Source rows at which the CPU path evaluates ``M(v)`` exactly: ``-1, 0, …, H``."""
    return np.arange(-1, height + 1, dtype=np.float64)


def inverse_map(warp: RowWarp, *, tol_px: float = TOL_PX, max_iter: int = MAX_ITER
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Source position of every output pixel.

    Parameters
    ----------
    warp : RowWarp
        Per-row homographies (rows should bracket ``[-0.5, H-0.5]``, e.g. :func:`table_rows`).
    tol_px : float
        Stop when no row estimate moves by more than this (pixels).
    max_iter : int
        Iteration cap; pixels that have not converged by then are marked invalid (logged).

    Returns
    -------
    map_u, map_v : (H, W) float32
        Source column and row of each output pixel (pixel convention of the model).
    valid : (H, W) bool
        Source inside the image area ``[-0.5, W-0.5] × [-0.5, H-0.5]`` and converged.
    """
    H, W = warp.height, warp.width
    uu, vv = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    rows = warp.rows
    Mf = warp.M.reshape(-1, 9)
    r0, r1 = rows[0], rows[-1]
    uniform = np.allclose(np.diff(rows), rows[1] - rows[0])
    step = rows[1] - rows[0]

    def M_at(v):
        v = np.clip(v, r0, r1)
        if uniform:
            i = np.minimum(((v - r0) / step).astype(np.intp), rows.size - 2)
        else:
            i = np.clip(np.searchsorted(rows, v, side="right") - 1, 0, rows.size - 2)
        a = (v - rows[i]) / (rows[i + 1] - rows[i])
        return i, a

    def project(v, need_x):
        i, a = M_at(v)
        comps = {}
        for r in range(9) if need_x else range(3, 9):
            m0 = Mf[i, r]
            comps[r] = m0 + a * (Mf[i + 1, r] - m0)
        Z = comps[6] * uu + comps[7] * vv + comps[8]
        Y = (comps[3] * uu + comps[4] * vv + comps[5]) / Z
        if not need_x:
            return None, Y, Z
        X = (comps[0] * uu + comps[1] * vv + comps[2]) / Z
        return X, Y, Z

    v = vv.copy()
    moving = np.ones((H, W), bool)
    for k in range(max_iter):
        _, v_new, _ = project(v, False)
        delta = np.abs(v_new - v)
        v = v_new
        moving = delta > tol_px
        if not moving.any():
            log.debug("row fixed point converged in %d iterations", k + 1)
            break
    else:
        log.warning("row fixed point: %d of %d pixels not converged to %.1e px after %d iterations",
                    int(moving.sum()), moving.size, tol_px, max_iter)
    X, Y, Z = project(v, True)
    valid = (~moving) & (Z > 0) & (X >= -0.5) & (X <= W - 0.5) & (Y >= -0.5) & (Y <= H - 0.5)
    return X.astype(np.float32), Y.astype(np.float32), valid


def remap(image: np.ndarray, map_u: np.ndarray, map_v: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Bilinear resampling of ``image`` at ``(map_u, map_v)``; invalid pixels are 0.

    ``image`` (H, W[, 3]) any real dtype; the result is float32 in the same units.
    """
    src = np.ascontiguousarray(image, dtype=np.float32)
    out = cv2.remap(src, map_u, map_v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    out[~valid] = 0.0
    return out


def rectify(image: np.ndarray, warp: RowWarp, *, tol_px: float = TOL_PX,
            max_iter: int = MAX_ITER) -> tuple[np.ndarray, np.ndarray]:
    """Rectify one frame on the CPU: :func:`inverse_map` then :func:`remap`.

    Returns ``(rectified float32 same shape as image, valid (H, W) bool)``.
    """
    map_u, map_v, valid = inverse_map(warp, tol_px=tol_px, max_iter=max_iter)
    return remap(image, map_u, map_v, valid), valid


__all__ = ["MAX_ITER", "TOL_PX", "inverse_map", "rectify", "remap", "table_rows"]
