"""The w-subproblem of half-quadratic splitting: the hyper-Laplacian prior's shrinkage ([KF09] eq. 5).

Per pixel and gradient component, ``w* = argmin_w |w|^α + β/2 (w − v)²``. With
``w = β^{-1/(2−α)} ω`` and ``v = β^{-1/(2−α)} s`` it becomes the β-free
``ω*(s) = argmin |ω|^α + ½(ω − s)²``: zero below a threshold ``s*(α)``, otherwise the larger
root of ``α ω^{α−1} + ω − s = 0``. α = 1/2: a cubic ([KF09] eq. 11), trigonometric
Cardano; α = 2/3: a quartic ([KF09] eq. 12), Ferrari; α = 1: soft-thresholding; other α:
a lookup table of ``ω*(s)`` built once by Newton's method ([KF09] §4) (:func:`shrink`).

Inside the solver these exact solutions are tabulated once per (α, β) as ``β·w*(v)`` on a
grid of step :data:`TABLE_STEP` covering the iterate's range (:func:`w_table`), so the
w-step is one rounding and one gather per gradient, fused with the divergence ``β ∂ᵀw``
on cache-sized row chunks (:func:`w_div_rows`).

[KF09] D. Krishnan, R. Fergus, "Fast image deconvolution using hyper-Laplacian priors", NIPS 2009.
"""

from __future__ import annotations

import functools
import logging
import math

import cv2
import numpy as np

from ..errors import ValidationError
from .parallel import CHUNK_ELEMS

log = logging.getLogger(__name__)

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



TABLE_STEP = 2.0 ** -14
#: Largest table (entries); wider gradient ranges get a coarser spacing.
_TABLE_MAX = 2 ** 18 + 1


@functools.lru_cache(maxsize=64)
def w_table(alpha: float, beta: float, vmax: float) -> tuple[np.ndarray, float, int]:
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
    table = shrink(v, beta, alpha)
    table *= np.float32(beta)
    return table, 1.0 / h, n


def table_vmax(lo: float, hi: float) -> float:
    """Table half-width for iterates in ``[lo, hi]``: a power of two ≥ ``hi − lo`` (≥ 1),
    so that every gradient (a difference of two pixels) is inside the table."""
    span = max(float(hi) - float(lo), 1.0)
    if not np.isfinite(span):
        raise ValidationError("deconvolve: the iterate became non-finite")
    return float(2.0 ** math.ceil(math.log2(span)))


def w_div_rows(I: np.ndarray, D: np.ndarray, r0: int, r1: int, table: np.ndarray, inv_h: float, n: int,
               scratch: dict, extra=None, chunk_elems: int = CHUNK_ELEMS):
    """``D[r0:r1] = ∂ᵀ w*(∂I)`` (times β, folded into ``table``) for one channel, rows r0…r1−1.

    ``I``, ``D``: (Hp, Wp) float32, periodic. The rows are processed in small chunks so that
    the intermediate index and ``w`` arrays stay in cache; each chunk recomputes the
    y-gradient of the row above it, so chunks (and threads) are independent.
    ``extra``: optional ``(A, X)`` with ``D += A ⊙ X`` on the rows (helper-mask term).
    ``chunk_elems``: elements per row chunk (the result does not depend on it).
    """
    Hp, Wp = I.shape
    R = max(1, min(r1 - r0, chunk_elems // Wp))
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




__all__ = ["TABLE_STEP", "shrink", "table_vmax", "w_div_rows", "w_table"]
