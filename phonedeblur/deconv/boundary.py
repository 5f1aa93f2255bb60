"""Boundary completion of the masked data term (majorise–minimise), two variants behind one interface.

Real blur is not circular. The image sits in a periodic domain larger by at least the
kernel radius and the data term is restricted to the observed pixels ``M``. A masked
quadratic has no diagonal Fourier form, so each I-step minimises the majoriser obtained
by completing the data with the current estimate: ``B̃ = M⊙B + (1−M)⊙(k ⊛ I_t)``. Because
``‖M⊙(kI−B)‖² ≤ ‖kI − B̃‖²`` with equality at ``I = I_t``, every step decreases the true
objective and the fixed point is the exact minimiser of the masked problem. The completion
is extrapolated, ``C_t = (1−M)⊙(k⊛I_t + γ(k⊛I_t − k⊛I_{t−1}))`` (``boundary_momentum``),
and the first one is ``kᵀ⋆k⊛`` of the edge-extended image (zero-phase; docs/deconvolution.md).

Both variants have the same four steps, called by the solver once per β:

* ``start(Bp, init)`` — the first ``k⊛I`` from the edge-extended image ``Bp`` (``kᵀ⋆k⊛Bp``),
  or ``k⊛init`` from a starting estimate (a warm-started solve);
* ``numerator(D, gamma)`` — put the (extrapolated) completion into the I-step: either
  ``D += λ kᵀ⋆C`` in place (returns None) or the spectrum ``F(C)`` that the spectral
  division multiplies by ``λ conj(K)``;
* ``keep(FD)`` — the divided spectrum, before its inverse transform (another β follows);
* ``advance(I)`` — the next ``k⊛I`` from the new iterate.

:class:`FFTCompletion` (the reference the tests compare against) does it with domain
FFTs, two more transforms per iteration, on every unobserved pixel (the band outside the
frame and, with a data mask, holes inside it). :class:`BandCompletion` computes ``k⊛I``
and ``kᵀ⋆C`` on the band strips alone with OpenCV correlations (periodic slices), which
is faster while the strips are a small part of the domain (:data:`SPATIAL_STRIP_FRACTION`).
"""

from __future__ import annotations

import cv2
import numpy as np

#: ``completion="auto"`` uses band strips when they cover less than this part of the domain:
#: strips cost ~4 small correlations per iteration, the FFT route 2 domain transforms;
#: measured break-even where the strips are ~1/5 of the domain (strip fraction 0.16 and
#: 0.15: strips faster; 0.27, 0.33, 0.36: FFTs).
SPATIAL_STRIP_FRACTION = 0.2

COMPLETIONS = ("auto", "band", "fft")


# ----------------------------------------------------------------------------- periodic blocks
def wrap(start: int, n: int, size: int) -> np.ndarray:
    """Indices ``start, start+1, …, start+n−1`` modulo ``size`` (periodic domain)."""
    return (start + np.arange(n)) % size


def pieces(start: int, n: int, size: int) -> list[tuple[slice, slice]]:
    """``(domain slice, block slice)`` pairs covering ``start … start+n−1`` modulo ``size``."""
    out, pos, at = [], 0, start % size
    while pos < n:
        take = min(n - pos, size - at)
        out.append((slice(at, at + take), slice(pos, pos + take)))
        pos += take
        at = 0
    return out


def get_block(a: np.ndarray, spec) -> np.ndarray:
    """The ``(nr, nc)`` block of the periodic 2-D ``a`` at ``spec = (r0, nr, c0, nc)``
    (a view when it does not wrap, else a copy assembled from slices)."""
    r0, nr, c0, nc = spec
    rp, cp = pieces(r0, nr, a.shape[0]), pieces(c0, nc, a.shape[1])
    if len(rp) == 1 and len(cp) == 1:
        return a[rp[0][0], cp[0][0]]
    out = np.empty((nr, nc), a.dtype)
    for rs, rb in rp:
        for cs, cb in cp:
            out[rb, cb] = a[rs, cs]
    return out


def put_block(a: np.ndarray, spec, x: np.ndarray, add: bool = False):
    """``a[block] = x`` (or ``+= x``) for the periodic block ``spec`` of :func:`get_block`."""
    r0, nr, c0, nc = spec
    for rs, rb in pieces(r0, nr, a.shape[0]):
        for cs, cb in pieces(c0, nc, a.shape[1]):
            if add:
                a[rs, cs] += x[rb, cb]
            else:
                a[rs, cs] = x[rb, cb]


def conv_valid(block: np.ndarray, kernel: np.ndarray, ry: int, rx: int) -> np.ndarray:
    """'valid' part of the 2-D correlation of a float32 block with ``kernel`` (pass the
    flipped kernel for a convolution)."""
    out = cv2.filter2D(block, cv2.CV_32F, kernel, borderType=cv2.BORDER_CONSTANT)
    return out[ry:out.shape[0] - ry, rx:out.shape[1] - rx]


def band_is_small(shape, H: int, W: int, ry: int, rx: int) -> bool:
    """Whether the band strips of an ``(H, W)`` image in a ``shape`` domain (kernel radii
    ``ry, rx``) are under :data:`SPATIAL_STRIP_FRACTION` of the domain."""
    Hp, Wp = shape
    strips = (Hp - H + 4 * ry) * Wp + H * (Wp - W + 4 * rx)
    return strips < SPATIAL_STRIP_FRACTION * Hp * Wp


# ----------------------------------------------------------------------------- the two variants
class FFTCompletion:
    """Completion by domain FFTs on every unobserved pixel (the reference variant).

    ``solver``: the :class:`~phonedeblur.deconv.solver.Solver` (domain geometry, ``K``,
    ``lam``, its counted ``_fft``/``_ifft``); ``unobserved``: ``1 − M`` on the domain when a
    data mask marks holes inside the frame, else None (then only the band is completed).
    """

    name = "fft"

    def __init__(self, solver, unobserved: np.ndarray | None = None):
        self.s = solver
        self.unobserved = unobserved
        Hp, Wp = solver.shape
        py, px, H, W = solver.py, solver.px, solver.H, solver.W
        # the band as rectangles: rows below / above the image, columns right / left of it
        self.band_rects = [r for r in ((slice(py + H, Hp), slice(0, Wp)), (slice(0, py), slice(0, Wp)),
                                       (slice(py, py + H), slice(px + W, Wp)), (slice(py, py + H), slice(0, px)))
                           if r[0].stop > r[0].start and r[1].stop > r[1].start]

    def start(self, Bp: np.ndarray, init: np.ndarray | None = None) -> None:
        s = self.s
        self.C = np.zeros_like(Bp)              # completion, written on the unobserved pixels only
        if init is None:
            self.KI = s._ifft(s.K2_lam * np.float32(1 / s.lam) * s._fft(Bp))
        else:
            self.KI = s._ifft(s.K * s._fft(init))
        self.KI_prev = None
        self.KFD = None

    def numerator(self, D: np.ndarray, gamma: float):
        self._complete(self.C, self.KI, None if not gamma else self.KI_prev, gamma)
        self.KI_prev = self.KI
        return self.s._fft(self.C)

    def keep(self, FD: np.ndarray) -> None:
        self.KFD = FD * self.s.K                # k⊛I for the next completion

    def advance(self, I: np.ndarray) -> None:
        self.KI = self.s._ifft(self.KFD, overwrite=True)
        self.KFD = None

    def _complete(self, C, KI, KI_prev, gamma: float):
        """Write ``(1 − M)⊙(k⊛I_t + γ(k⊛I_t − k⊛I_{t−1}))`` into ``C`` on the unobserved
        pixels: the band rectangles, or, with a data mask, the whole domain."""
        if self.unobserved is not None:
            np.multiply(KI, self.unobserved, out=C)
            if KI_prev is not None:
                C += np.float32(gamma) * self.unobserved * (KI - KI_prev)
            return
        g1, g0 = np.float32(1 + gamma), np.float32(-gamma)
        for rs, cs in self.band_rects:
            dst = C[:, rs, cs]
            if KI_prev is None:
                dst[...] = KI[:, rs, cs]
            else:
                np.multiply(KI[:, rs, cs], g1, out=dst)
                dst += g0 * KI_prev[:, rs, cs]


class BandCompletion:
    """Completion on the band strips with OpenCV correlations: one FFT pair per iteration.

    The completion ``(1−M)⊙(k⊛I)`` and its contribution ``λ kᵀ⋆C`` to the numerator live on
    the band (dilated by the kernel radius), so they are computed spatially on band strips
    and folded into the one forward FFT of ``β ∂ᵀw``. Needs the observed block to be larger
    than the kernel and no holes inside the frame.
    """

    name = "band"
    unobserved = None

    def __init__(self, solver):
        self.s = solver
        Hp, Wp = solver.shape
        py, px, ry, rx, H, W = solver.py, solver.px, solver.ry, solver.rx, solver.H, solver.W
        nb, nv = Hp - H, Wp - W
        # band strips: horizontal (all columns, rows below+above the image, wrapping) and
        # vertical (image rows, columns right+left of the image, wrapping)
        self.h_rows, self.v_cols = wrap(py + H, nb, Hp), wrap(px + W, nv, Wp)
        self.v_rows = np.arange(py, py + H)
        self.all_cols = np.arange(Wp)
        # periodic blocks (r0, rows, c0, cols): the band strips themselves, the inputs of
        # k⊛I there (dilated by the radius), the outputs of kᵀ⋆C (band dilated by the
        # radius) and their inputs
        self.h_band, self.v_band = (py + H, nb, 0, Wp), (py, H, px + W, nv)
        self.h_in, self.v_in = self._strip_inputs(ry, rx)
        self.ch_out = (py + H - ry, nb + 2 * ry, 0, Wp)
        self.ch_in = (py + H - 2 * ry, nb + 4 * ry, -rx, Wp + 2 * rx)
        self.cv_out = (py + ry, H - 2 * ry, px + W - rx, nv + 2 * rx)
        self.cv_in = (py, H, px + W - 2 * rx, nv + 4 * rx)

    def start(self, Bp: np.ndarray, init: np.ndarray | None = None) -> None:
        self.C = np.zeros_like(Bp)              # completion, nonzero on the band only
        self.KI = self.band_blur(Bp, self.s.kk) if init is None else self.band_blur(init)
        self.KI_prev = None

    def numerator(self, D: np.ndarray, gamma: float):
        KI, KI_prev = self.KI, self.KI_prev
        if KI_prev is None or not gamma:
            ch, cv = KI
        else:
            ch = KI[0] + np.float32(gamma) * (KI[0] - KI_prev[0])
            cv = KI[1] + np.float32(gamma) * (KI[1] - KI_prev[1])
        for c in range(self.C.shape[0]):
            put_block(self.C[c], self.h_band, ch[c])
            put_block(self.C[c], self.v_band, cv[c])
        self._add_band_adjoint(D, self.C, self.s.lam)
        self.KI_prev = KI
        return None

    def keep(self, FD: np.ndarray) -> None:
        pass

    def advance(self, I: np.ndarray) -> None:
        self.KI = self.band_blur(I)

    def _strip_inputs(self, ry: int, rx: int):
        """Blocks whose 'valid' correlation with a (2ry+1, 2rx+1) kernel is the band strips."""
        s = self.s
        Hp, Wp = s.shape
        py, px, H, W = s.py, s.px, s.H, s.W
        nb, nv = Hp - H, Wp - W
        return (py + H - ry, nb + 2 * ry, -rx, Wp + 2 * rx), (py - ry, H + 2 * ry, px + W - rx, nv + 2 * rx)

    def band_blur(self, I: np.ndarray, kernel=None):
        """``k⊛I`` on the two band strips: ``(C, nb, Wp)`` and ``(C, H, nv)``.

        ``kernel``: another odd kernel to correlate with instead (e.g. ``kk``, whose strips
        are dilated by its own radius).
        """
        s = self.s
        if kernel is None:
            (h_in, v_in), kern, ry, rx = (self.h_in, self.v_in), s.k_flip, s.ry, s.rx
        else:
            ry, rx = kernel.shape[0] // 2, kernel.shape[1] // 2
            h_in, v_in = self._strip_inputs(ry, rx)
            kern = np.ascontiguousarray(kernel[::-1, ::-1])
        h = np.stack([conv_valid(get_block(c, h_in), kern, ry, rx) for c in I])
        v = np.stack([conv_valid(get_block(c, v_in), kern, ry, rx) for c in I])
        return h, v

    def _add_band_adjoint(self, D: np.ndarray, C: np.ndarray, scale: float):
        """``D += scale · kᵀ⋆C`` per channel, where ``C`` is zero outside the band."""
        s = self.s
        f = np.float32(scale)
        for d, c in zip(D, C):
            x = conv_valid(get_block(c, self.ch_in), s.k, s.ry, s.rx)
            x *= f
            put_block(d, self.ch_out, x, add=True)
            if self.cv_out[1] > 0:
                x = conv_valid(get_block(c, self.cv_in), s.k, s.ry, s.rx)
                x *= f
                put_block(d, self.cv_out, x, add=True)


__all__ = [
    "BandCompletion", "COMPLETIONS", "FFTCompletion", "SPATIAL_STRIP_FRACTION", "band_is_small",
    "conv_valid", "get_block", "pieces", "put_block", "wrap"
]
