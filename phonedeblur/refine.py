"""Gyro-initialised calibration refinement by cross-frame consistency (issue 16, item 1).

The gyro gives the shape of every frame's blur; the calibration (focal length, clock offset
``td``, rolling-shutter readout) decides how that shape lands in pixels. A wrong calibration
gives every frame a slightly wrong kernel, and several differently blurred frames of one
static scene say so: with the right kernels one latent image explains them all, with wrong
ones it does not.

The criterion (the multichannel cross-relation, read where it is exact)
-----------------------------------------------------------------------
On a patch, frame ``j`` of the burst observes ``B_j = L ⊛ k_j + n_j``: one latent ``L``
(the main frame's latent reference, DESIGN.md) and each frame's kernel ``k_j(θ)`` rendered
from the gyro with the calibration ``θ = (focal scale, Δtd, Δreadout)`` *relative to the
main frame's latent orientation* (so ``k_j`` also carries the inter-frame motion). For every
pair the cross-relation ``B_i ⊛ k_j − B_j ⊛ k_i = n_i ⊛ k_j − n_j ⊛ k_i`` holds with the
true kernels (Harikumar & Bresler 1999; Šroubek & Milanfar 2012), whatever ``L`` is. The
criterion is::

    R(θ) = Σ_patches Σ_{i<j} ‖int(g ⊛ (B_i ⊛ k_j − B_j ⊛ k_i))‖² / mean_ω W(ω)(|K̂_i|² + |K̂_j|²)

``g`` is a gradient filter (``|Ĝ|² = W(ω) = |∇(ω)|² · exp(−|ω|²/f_max²)``: edges, not
shading, and not the finest scales, which hold mostly noise, JPEG error and the splatting's
discretisation). ``int`` keeps the interior of an *unwindowed* patch whose margin exceeds
the kernels' reach, so the circular products there are the linear convolutions and the
identity is exact; the normaliser is the expected energy of the filtered noise per pixel
for white noise, so the noise term is ``σ² · |int|`` for every pair and every ``θ``: the
criterion favours neither wider nor narrower kernels. (The first version windowed the
patches with a Hann window and eliminated the latent per frequency; the window tapers the
data after the blur and the model before it, which pulled the focal 2–4 % low on the exact
calibration.) The refined ``θ`` minimises ``R(θ)/R(θ₀) + κ Σ ((θ − θ₀)/σ)²`` (a Gaussian
prior from the sync's one-sigmas, or assumed ones) inside ``±bound_sigmas·σ``, by per-axis
line scans and Nelder–Mead; it is accepted only if ``R`` fell by at least ``min_gain`` and
the patches agree (``t ≥ min_t``, :class:`RefineConfig`).

Cheap by construction: grey linear frames downscaled so that the longer side is at most
``max_side_px``, patches on a grid over the main frame, the patch of each other frame cut
around where the gyro (at ``θ₀``) says the latent patch landed, and the kernels splatted
straight into the patch's FFT grid. Nothing is deconvolved.

Kernel model (the convention of :mod:`phonedeblur.kernels`): for a latent point ``p`` of
the main frame at its reference time ``t_ref`` and a frame ``j`` starting at ``t_j``,
``x(t) = π(K R(t)ᵀ R(t_ref) K⁻¹ p)``, and a sample of ``x`` counts while ``t`` is inside the
exposure window of the row it falls on, ``[t_j + y(t)·t_row, + t_e]`` (the observed-row
window). ``Δtd`` shifts every camera time by ``+Δtd`` (``t_gyro = t_cam + td``: a larger
``td`` reads the gyro later); ``readout`` sets ``t_row = readout/(H − 1)``; the focal scales
``K``'s focal terms. Each instant is weighted by the area magnification ``w⁻³`` (KernelConfig's default
``weighting="area"``, the simulator's radiance-warp model).

Measured (docs/deconvolution.md, *calibration refinement*; ``benchmarks/bench_robust.py
calib``): on the exact calibration of strong-blur simulator sessions the minimum still sits
up to focal +1.1 % and td/readout ±1.3 ms away (a model mismatch not found yet), worth
0.7–6.4 % of ``R``, hence ``min_gain`` = 0.05; calibrations off by focal ±5 %, td ±3 ms,
readout ±3 ms fall by 7–88 %. ``PipelineConfig.refine`` is off by default (``deblur
--refine-calibration``).

What it cannot see: a pure translation common to all frames (no frame observes the latent
position itself), and anything on a frame whose patches are clipped (left out,
``max_clipped``) or outside the others' view (left out per patch).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import cv2
import numpy as np
import scipy.fft as sfft

from .align import warp_to_main
from .errors import GyroCoverageError, ValidationError
from .kernels import _coverage, _project_offsets
from .model import Calibration, Session
from .motion import OrientationTrack

#: Parameter names, in the order of :attr:`RefineResult.moved`.
PARAMETERS = ("focal", "td", "readout")


@dataclass(frozen=True)
class RefineConfig:
    """Settings of :func:`refine_calibration` (lengths in working-resolution pixels unless said).

    Attributes
    ----------
    max_side_px : int
        The frames are downscaled (area) so that their longer side is at most this (never
        upscaled). 400 (assumed): enough pixels per kernel at 20–65 px of blur.
    patch_px : int or None
        Side of a patch's interior, where the residual is read; None (default): half the
        longest kernel extent at ``θ₀``, clipped to 16–64. Each patch adds a margin of 1.2 ×
        the kernel's half-extent + 3 on every side.
    max_patches : int
        The patch centres are spaced so that there are at most about this many (96).
    helpers : int
        Frames used besides the main one, nearest first (4).
    sigma_focal, sigma_td_ms, sigma_readout_ms : float
        Prior one-sigmas (relative focal; ms) used where the calibration's ``std`` does not
        give them (assumed: 3 %, 2 ms, 2 ms: what a sync that the pipeline accepts may
        still be off by on real phones).
    bound_sigmas : float
        Search box ``±bound_sigmas·σ`` about ``θ₀`` (3).
    prior_weight : float
        ``κ``: the criterion is ``R/R₀``, so moving 1σ costs ``κ`` of the initial
        residual (0.002, assumed).
    min_gain : float
        Smallest relative decrease of ``R`` for the refined ``θ`` to be used (0.05, assumed).
        On the exact calibration of 11 strong-blur simulator sessions at 640×480 the search
        still found 0.7–6.4 % (moving focal ≤ 1.1 %, td and readout ≤ 1.3 ms: a model
        mismatch not found yet, worth up to 0.2 dB); calibrations off by focal ±5 %, td ±3 ms,
        readout ±3 ms fell by 7–88 % (docs/deconvolution.md).
    max_evals : int
        Criterion evaluations of the search (120).
    max_clipped : float
        A frame's patch with more than this fraction of clipped pixels (linear ≥ 0.98) is
        left out of that patch (0.002).
    min_patches : int
        Fewer patches seen by the main frame and at least one neighbour than this: no
        refinement (6, assumed; two or three patches were seen to pull td off by 1.5 ms).
    min_t : float
        The decrease must also be consistent over the patches: the mean of their relative
        changes over its standard error, ``t``, at least this (2, assumed). On the true
        calibration of a 7-patch session the search found 0.5 % by moving td 1.7 ms
        (costing 2.2 dB), with patches disagreeing.
    substep_px : float
        Largest step between trajectory samples (0.25).
    max_frequency : float
        The criterion's frequency weight ``|∇(ω)|²`` rolls off as ``exp(−|ω|²/max_frequency²)``
        (cycles per working pixel; 0.25): the finest scales hold mostly noise, JPEG error
        and the splatting's own discretisation.
    """

    max_side_px: int = 400
    patch_px: int | None = None
    max_patches: int = 96
    helpers: int = 4
    sigma_focal: float = 0.03
    sigma_td_ms: float = 2.0
    sigma_readout_ms: float = 2.0
    bound_sigmas: float = 3.0
    prior_weight: float = 0.002
    min_gain: float = 0.05
    max_evals: int = 120
    max_clipped: float = 0.002
    min_patches: int = 6
    min_t: float = 2.0
    substep_px: float = 0.25
    max_frequency: float = 0.25

    def __post_init__(self):
        if self.max_side_px < 32:
            raise ValidationError(f"RefineConfig.max_side_px must be >= 32, got {self.max_side_px}")
        if self.max_patches < 1:
            raise ValidationError(f"RefineConfig.max_patches must be >= 1, got {self.max_patches}")
        if self.patch_px is not None and self.patch_px < 16:
            raise ValidationError(f"RefineConfig.patch_px must be >= 16 or None, got {self.patch_px}")
        for name in ("sigma_focal", "sigma_td_ms", "sigma_readout_ms", "bound_sigmas", "substep_px", "max_frequency"):
            if not getattr(self, name) > 0:
                raise ValidationError(f"RefineConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.helpers < 1 or self.max_evals < 1:
            raise ValidationError(f"RefineConfig.helpers and max_evals must be >= 1, got {self.helpers}, {self.max_evals}")
        if self.prior_weight < 0 or self.min_gain < 0 or not 0 <= self.max_clipped <= 1:
            raise ValidationError("RefineConfig.prior_weight, min_gain must be >= 0 and max_clipped in [0, 1]")


@dataclass
class RefineResult:
    """What :func:`refine_calibration` found.

    Attributes
    ----------
    calibration : Calibration
        The refined calibration when ``accepted``, else the initial one unchanged.
    initial : Calibration
    accepted : bool
    reason : str
        One line: why it was (not) used.
    moved : dict
        ``{"focal_pct", "td_ms", "readout_ms"}``: refined minus initial (also when not
        accepted: what the search found).
    sigmas : dict
        The prior one-sigmas used (``focal_pct``, ``td_ms``, ``readout_ms``) and whether each
        was ``assumed`` (not in the calibration's ``std``).
    residual_initial, residual_refined : float
        ``R(θ₀)`` and ``R(θ*)`` (working units).
    n_patches, n_frames, n_evals : int
    t_statistic : float
        Mean relative decrease of the patches' residuals over its standard error.
    scale : float
        Working-resolution scale (≤ 1).
    seconds : float
    """

    calibration: Calibration
    initial: Calibration
    accepted: bool
    reason: str
    moved: dict = field(default_factory=dict)
    sigmas: dict = field(default_factory=dict)
    residual_initial: float = float("nan")
    residual_refined: float = float("nan")
    n_patches: int = 0
    n_frames: int = 0
    n_evals: int = 0
    scale: float = 1.0
    seconds: float = 0.0
    t_statistic: float = float("nan")

    def summary(self) -> dict:
        """JSON-ready record."""
        return {"accepted": self.accepted, "reason": self.reason, "moved": dict(self.moved),
                "sigmas": dict(self.sigmas), "residual_initial": self.residual_initial,
                "residual_refined": self.residual_refined, "n_patches": self.n_patches,
                "n_frames": self.n_frames, "n_evals": self.n_evals, "scale": self.scale,
                "seconds": self.seconds, "t_statistic": self.t_statistic, "initial": self.initial.as_dict(),
                "refined": self.calibration.as_dict()}


def _grey_linear(image: np.ndarray, gamma: float) -> np.ndarray:
    a = np.asarray(image)
    x = a.astype(np.float64) / (255.0 if a.dtype == np.uint8 else 65535.0 if a.dtype == np.uint16 else 1.0)
    x = np.clip(x, 0.0, 1.0) ** gamma
    return x.mean(axis=2) if x.ndim == 3 else x


def _prior_sigmas(cal: Calibration, config: RefineConfig) -> tuple[np.ndarray, dict]:
    """One-sigmas of (relative focal, td ns, readout ns) and their record."""
    std = cal.std or {}
    f = std.get("focal_px")
    td = std.get("td_ns")
    ro = std.get("readout_ns")
    s = np.array([f / cal.focal_px if f else config.sigma_focal,
                  td if td else config.sigma_td_ms * 1e6,
                  ro if ro else config.sigma_readout_ms * 1e6], dtype=np.float64)
    # never narrower than a tenth of the assumed ones: a tiny sync σ must not freeze the search
    s = np.maximum(s, 0.1 * np.array([config.sigma_focal, config.sigma_td_ms * 1e6, config.sigma_readout_ms * 1e6]))
    rec = {"focal_pct": 100 * s[0], "td_ms": s[1] / 1e6, "readout_ms": s[2] / 1e6,
           "assumed": [n for n, v in zip(PARAMETERS, (f, td, ro)) if not v]}
    return s, rec


class _Problem:
    """The criterion of the module docstring for one main frame and its neighbours."""

    def __init__(self, session: Session, index: int, others: list, track: OrientationTrack, cal: Calibration,
                 config: RefineConfig, gamma: float):
        main = session.frames[index]
        H, W = main.height, main.width
        self.a = a = min(1.0, config.max_side_px / max(H, W))
        self.Hw, self.Ww = Hw, Ww = max(int(round(H * a)), 8), max(int(round(W * a)), 8)
        self.track, self.cal, self.config = track, cal, config
        K = session.camera_for(cal).K.astype(np.float64)
        Kw = K.copy()
        Kw[:2, :] *= a
        Kw[0, 2] = (K[0, 2] + 0.5) * a - 0.5
        Kw[1, 2] = (K[1, 2] + 0.5) * a - 0.5
        self.Kw = Kw
        self.frames = [session.frames[i] for i in [index] + list(others)]
        # each neighbour is resampled into the main frame's latent geometry by the gyro's
        # homography between the latent orientation and its own mid-exposure (at θ0), so that a
        # patch differs from the main one by its blur only; its kernels go through the same map
        main = self.frames[0]
        R_ref = track.matrix_at(float(main.mid_exposure_ns(cal.readout_ns)))
        self.Hinv = []
        imgs, clipped = [], []
        for n, f in enumerate(self.frames):
            g = _grey_linear(f.image, gamma)
            lin_max = g if f.image.ndim == 2 else \
                (np.clip(np.asarray(f.image, np.float64) / (255.0 if f.image.dtype == np.uint8 else 65535.0), 0, 1)
                 ** gamma).max(axis=2)
            g = cv2.resize(g, (Ww, Hw), interpolation=cv2.INTER_AREA) if a < 1 else g
            c = (lin_max >= 0.98).astype(np.float32)
            c = cv2.resize(c, (Ww, Hw), interpolation=cv2.INTER_AREA) > 0 if a < 1 else c > 0
            if n == 0:
                self.Hinv.append(None)
            else:
                R_j = track.matrix_at(float(f.mid_exposure_ns(cal.readout_ns)))
                H = Kw @ R_j.T @ R_ref @ np.linalg.inv(Kw)                 # main latent pixel → frame j pixel
                Hi = np.linalg.inv(H)
                g, valid = warp_to_main(g.astype(np.float32), Hi, (Hw, Ww))
                cw, _ = warp_to_main(c.astype(np.float32), Hi, (Hw, Ww))
                c = (cw > 0) | ~valid
                self.Hinv.append(Hi)
            imgs.append(np.asarray(g, np.float64))
            clipped.append(c)
        self.imgs, self.clipped = imgs, clipped
        # first pass at θ0: kernel extent → patch size, sample count and each frame's patch shift
        self.n_samples = 64
        cx, cy = (Ww - 1) / 2, (Hw - 1) / 2
        probe = np.array([[cx, cy], [cx - 0.3 * Ww, cy - 0.3 * Hw], [cx + 0.3 * Ww, cy + 0.3 * Hw],
                          [cx - 0.3 * Ww, cy + 0.3 * Hw], [cx + 0.3 * Ww, cy - 0.3 * Hw]])
        off, _ = self._trajectories(np.zeros(3), np.round(probe))
        ext = off - off.mean(axis=2, keepdims=True)
        half = float(np.max(np.abs(ext)))
        extent = half * 2 + 1
        length = float(np.max(np.sum(np.linalg.norm(np.diff(off, axis=2), axis=-1), axis=2)))
        self.n_samples = int(np.clip(np.ceil(1.5 * length / config.substep_px), 64, 4096))
        # interior P (the residual is read there) and margin m: every kernel offset, with the
        # search's slack, stays inside ±m, so the interior sees only data of its own patch
        P = int(config.patch_px) if config.patch_px is not None else int(np.clip(0.5 * extent, 16, 64))
        m = int(np.ceil(1.2 * half + 3))
        Q = P + 2 * m
        Q += Q % 2
        if P < 16:
            raise ValidationError(f"refine: frame {Ww}x{Hw} at scale {a:.2f} too small for patches")
        self.P, self.Q, self.m = P, Q, m
        # patch centres: the interiors apart (so patches are independent for the t-test) and
        # at most about max_patches of them, every patch inside the main frame
        step = max(P, np.sqrt(max(Ww - Q, 1) * max(Hw - Q, 1) / config.max_patches))

        def centres(n):
            lo, hi = Q / 2, n - Q / 2
            if hi <= lo:
                return np.array([(n - 1) / 2])
            k = max(1, int(np.floor((hi - lo) / step)) + 1)
            return np.linspace(lo, hi, k)
        us, vs = centres(Ww), centres(Hw)
        pts = np.round(np.array([(u, v) for v in vs for u in us], dtype=np.float64))
        off, wts = self._trajectories(np.zeros(3), pts)
        shift = np.round(np.sum(off * wts[..., None], axis=2) / np.maximum(wts.sum(axis=2), 1e-12)[..., None])
        self.pts, self.shift = pts, shift                          # shift: (n_pts, n_frames, 2) integer px
        # observed patches (unwindowed, FFT) and validity
        fy = np.fft.fftfreq(Q)[:, None]
        fx = np.fft.rfftfreq(Q)[None, :]
        roll = np.exp(-(fx ** 2 + fy ** 2) / config.max_frequency ** 2)
        self.Wf = ((2 * np.sin(np.pi * fx)) ** 2 + (2 * np.sin(np.pi * fy)) ** 2) * roll
        # gradient filters with |Gx|² + |Gy|² = Wf, and each rfft column's multiplicity
        self.G = np.stack([(1 - np.exp(-2j * np.pi * fx)) * np.sqrt(roll),
                           (1 - np.exp(-2j * np.pi * fy)) * np.sqrt(roll)])
        mult = np.full(Q // 2 + 1, 2.0)
        mult[0] = 1.0
        mult[-1] = 1.0 if Q % 2 == 0 else 2.0
        self.mult = mult / (Q * Q)
        nP, nF = len(pts), len(self.frames)
        B = np.zeros((nP, nF, Q, Q // 2 + 1), np.complex128)
        valid = np.zeros((nP, nF), bool)
        for i, p in enumerate(pts):
            for j in range(nF):
                u0 = int(p[0] + shift[i, j, 0]) - Q // 2
                v0 = int(p[1] + shift[i, j, 1]) - Q // 2
                if u0 < 0 or v0 < 0 or u0 + Q > Ww or v0 + Q > Hw:
                    continue
                if self.clipped[j][v0:v0 + Q, u0:u0 + Q].mean() > config.max_clipped:
                    continue
                patch = imgs[j][v0:v0 + Q, u0:u0 + Q]
                B[i, j] = sfft.rfft2(patch - patch.mean())
                valid[i, j] = True
        keep = valid[:, 0] & (valid.sum(axis=1) >= 2)
        self.B, self.valid, self.pts, self.shift = B[keep], valid[keep], pts[keep], shift[keep]

    # θ = (relative focal change, Δtd ns, Δreadout ns)
    def _trajectories(self, theta, pts):
        """Offsets (n_pts, n_frames, n, 2) of latent points of the main frame and sample weights."""
        s, dtd, dro = float(theta[0]), float(theta[1]), float(theta[2])
        K = self.Kw.copy()
        K[0, 0] *= 1 + s
        K[1, 1] *= 1 + s
        K[0, 1] *= 1 + s
        readout = max(self.cal.readout_ns + dro, 0.0)
        t_row = readout / max(self.Hw - 1, 1)
        main = self.frames[0]
        base = int(main.timestamp_ns)
        t_ref = 0.5 * readout + 0.5 * main.exposure_ns + dtd           # main's centre row, mid exposure (rel. base)
        R_ref = self.track.matrix_at(t_ref, base_ns=base)
        h = np.column_stack([pts, np.ones(len(pts))])
        rays = h @ np.linalg.inv(K).T @ R_ref.T
        n = self.n_samples
        offs, wts = [], []
        for f in self.frames:
            t0 = float(int(f.timestamp_ns) - base) + dtd
            te = float(f.exposure_ns)
            # pass 1: the latent row's window → rows visited; pass 2: the window of those rows
            tau = (np.arange(16) + 0.5) / 16
            t1 = t0 + pts[:, 1, None] * t_row + tau[None, :] * te
            o1 = _project_offsets(self.track, K, rays, pts, t1, base, main)
            lo = pts[:, 1] + o1[..., 1].min(axis=1) - 2.0
            hi = pts[:, 1] + o1[..., 1].max(axis=1) + 2.0
            w0 = t0 + lo * t_row
            span = (hi - lo) * t_row + te
            dt = span / n
            t = w0[:, None] + (np.arange(n) + 0.5)[None, :] * dt[:, None]
            o, depth = _project_offsets(self.track, K, rays, pts, t, base, main, with_depth=True)
            rows = pts[:, 1, None] + o[..., 1]
            c = _coverage(t - t0, dt[:, None], rows, t_row, te) if t_row > 0 else \
                _coverage(t - t0, dt[:, None], np.zeros_like(rows), 1.0, te)
            c = c * depth ** -3.0                               # area weighting, as KernelConfig's default
            Hi = self.Hinv[len(offs)]
            if Hi is not None:                                  # into the resampled neighbour's pixels
                x = pts[:, None, 0] + o[..., 0]
                y = pts[:, None, 1] + o[..., 1]
                z = Hi[2, 0] * x + Hi[2, 1] * y + Hi[2, 2]
                o = np.stack([(Hi[0, 0] * x + Hi[0, 1] * y + Hi[0, 2]) / z - pts[:, None, 0],
                              (Hi[1, 0] * x + Hi[1, 1] * y + Hi[1, 2]) / z - pts[:, None, 1]], axis=-1)
            offs.append(o)
            wts.append(c)
        return np.stack(offs, axis=1), np.stack(wts, axis=1)

    def kernels_hat(self, theta) -> np.ndarray:
        """K̂ (n_pts, n_frames, Q, Q/2+1): each frame's kernel at each patch, relative to its patch shift."""
        off, w = self._trajectories(theta, self.pts)
        Q = self.Q
        s = off - self.shift[:, :, None, :]
        ix, iy = np.floor(s[..., 0]), np.floor(s[..., 1])
        fx, fy = s[..., 0] - ix, s[..., 1] - iy
        nP, nF = s.shape[:2]
        blk = (np.arange(nP * nF).reshape(nP, nF, 1) * Q * Q).astype(np.int64)
        ix, iy = ix.astype(np.int64), iy.astype(np.int64)
        idx, val = [], []
        for dy, wy in ((0, 1 - fy), (1, fy)):
            for dx, wx in ((0, 1 - fx), (1, fx)):
                idx.append(blk + ((iy + dy) % Q) * Q + (ix + dx) % Q)
                val.append(w * wy * wx)
        k = np.bincount(np.concatenate(idx, axis=None), weights=np.concatenate(val, axis=None),
                        minlength=nP * nF * Q * Q).reshape(nP, nF, Q, Q)
        tot = k.sum(axis=(2, 3), keepdims=True)
        k = k / np.maximum(tot, 1e-300)
        return sfft.rfft2(k)

    def residual(self, theta, *, per_patch: bool = False):
        """``R(θ)`` (float), or each patch's share of it ((n_pts,) array)."""
        r = self._cross_relation(self.kernels_hat(theta))
        return r if per_patch else float(np.sum(r))

    def _cross_relation(self, Kh):
        """Per patch: ``Σ_{i<j} ‖int(g ⊛ (B_i ⊛ k_j − B_j ⊛ k_i))‖² / mean_ω W(|K̂_i|² + |K̂_j|²)``.

        ``int`` keeps the interior (``P``×``P``), where the circular products are the linear
        convolutions of the unwindowed patches: with the true kernels the difference is zero
        up to noise, whose expected energy there is ``σ² P²`` for every pair whatever the
        kernels (the normaliser), so the criterion favours neither wider nor narrower kernels.
        """
        m, P = self.m, self.P
        nF = Kh.shape[1]
        power = np.sum(self.Wf * np.abs(Kh) ** 2 * self.mult, axis=(2, 3))     # (n_pts, n_frames)
        out = np.zeros(len(Kh))
        for i in range(nF):
            for j in range(i + 1, nF):
                both = self.valid[:, i] & self.valid[:, j]
                if not both.any():
                    continue
                D = self.B[both, i] * Kh[both, j] - self.B[both, j] * Kh[both, i]
                e = sfft.irfft2(self.G[:, None] * D[None], s=(self.Q, self.Q), axes=(-2, -1))
                e = np.sum(e[..., m:m + P, m:m + P] ** 2, axis=(0, 2, 3))
                out[both] += e / np.maximum(power[both, i] + power[both, j], 1e-300)
        return out


def refine_calibration(session: Session, index: int, others, track: OrientationTrack, calibration: Calibration,
                       config: RefineConfig = RefineConfig(), *, gamma: float = 2.2) -> RefineResult:
    """Refine focal, td and readout of ``calibration`` from frame ``index`` and its neighbours.

    Parameters
    ----------
    session : Session
    index : int
        The main frame (its latent reference is the criterion's latent).
    others : sequence of int
        Neighbouring frames (e.g. the pipeline's helpers); the first ``config.helpers`` are used.
    track : OrientationTrack
        ``orientation_track(session.gyro, calibration, R_cam_imu)`` (camera clock).
    calibration : Calibration
        ``θ₀``; its ``std`` (when the sync gave one) sets the prior.
    config : RefineConfig
    gamma : float
        Camera response (gamma) undone before anything is compared.

    Returns
    -------
    RefineResult
        ``calibration`` is the refined one only when the search found a decrease of at least
        ``config.min_gain``; ``reason`` says otherwise. A session with no usable neighbour
        (none given, out of the gyro's span, no common patch) returns the initial one.
    """
    from scipy.optimize import minimize

    t_start = time.perf_counter()
    sig, sig_rec = _prior_sigmas(calibration, config)
    res = RefineResult(calibration=calibration, initial=calibration, accepted=False, reason="", sigmas=sig_rec,
                       moved={"focal_pct": 0.0, "td_ms": 0.0, "readout_ms": 0.0})
    use = []
    margin = config.bound_sigmas * (sig[1] + sig[2])
    for i in list(others)[:config.helpers]:
        f = session.frames[i]
        try:
            track.check_window(f.timestamp_ns - margin, f.timestamp_ns + calibration.readout_ns + margin + f.exposure_ns)
            use.append(i)
        except GyroCoverageError:
            continue
    main = session.frames[index]
    try:
        track.check_window(main.timestamp_ns - margin, main.timestamp_ns + calibration.readout_ns + margin + main.exposure_ns)
    except GyroCoverageError:
        use = []
    if not use:
        res.reason = "no neighbouring frame inside the gyro's span: nothing to compare"
        res.seconds = time.perf_counter() - t_start
        return res
    prob = _Problem(session, index, use, track, calibration, config, gamma)
    res.scale, res.n_frames, res.n_patches = prob.a, len(use) + 1, len(prob.pts)
    if len(prob.pts) < config.min_patches:
        res.reason = (f"{len(prob.pts)} patches seen by the main frame and a neighbour (< min_patches "
                      f"{config.min_patches}: clipped, out of view or too little image for the blur)")
        res.seconds = time.perf_counter() - t_start
        return res
    r0 = prob.residual(np.zeros(3))
    res.residual_initial = r0
    lim = config.bound_sigmas
    n_evals = 0

    def objective(z):
        nonlocal n_evals
        n_evals += 1
        zc = np.clip(z, -lim, lim)
        out = prob.residual(zc * sig) / r0 + config.prior_weight * float(np.sum(zc ** 2))
        return out + 10.0 * float(np.sum((z - zc) ** 2))          # outside the box: steep wall

    # coarse: each parameter alone on a 5-point line (independent scans), then Nelder–Mead
    # from the per-axis minima
    zs = np.zeros(3)
    for d in range(3):
        vals = {}
        for v in (-2.0, -1.0, 0.0, 1.0, 2.0):
            zt = np.zeros(3)
            zt[d] = v
            vals[v] = objective(zt)
        zs[d] = min(vals, key=vals.get)
    simplex = np.array([zs, zs + [0.7, 0, 0], zs + [0, 0.7, 0], zs + [0, 0, 0.7]])
    opt = minimize(objective, zs, method="Nelder-Mead",
                   options=dict(initial_simplex=simplex, maxfev=max(config.max_evals - n_evals, 10),
                                xatol=0.02, fatol=1e-5))
    zb = np.clip(opt.x, -lim, lim)
    r1 = prob.residual(zb * sig)
    th = zb * sig
    refined = replace(calibration, focal_px=calibration.focal_px * (1 + th[0]),
                      td_ns=int(round(calibration.td_ns + th[1])),
                      readout_ns=max(0, int(round(calibration.readout_ns + th[2]))))
    res.moved = {"focal_pct": 100 * th[0], "td_ms": th[1] / 1e6, "readout_ms": th[2] / 1e6}
    res.residual_refined, res.n_evals = r1, n_evals
    gain = 1 - r1 / r0
    # consistency over patches: each patch's relative change, its mean against its standard error
    r0_patch = prob.residual(np.zeros(3), per_patch=True)
    d = (prob.residual(th, per_patch=True) - r0_patch) / np.maximum(r0_patch, 1e-300)
    t_stat = float(-d.mean() / max(d.std(ddof=1) / np.sqrt(len(d)), 1e-12)) if len(d) > 1 else 0.0
    res.t_statistic = t_stat
    edge = [n for n, z in zip(PARAMETERS, zb) if abs(z) >= lim - 0.02]
    if edge:
        res.reason = (f"the search ended at the edge of its box (±{lim:g} σ) in {', '.join(edge)}: the images do "
                      f"not bound it there (residual down {100 * gain:.1f} %, t = {t_stat:.1f}); initial calibration kept")
    elif gain >= config.min_gain and t_stat >= config.min_t:
        res.calibration, res.accepted = refined, True
        res.reason = (f"cross-frame residual down {100 * gain:.1f} %, t = {t_stat:.1f} over {len(prob.pts)} patches "
                      f"({len(use) + 1} frames)")
    else:
        res.reason = (f"cross-frame residual down {100 * gain:.2f} % (needs {100 * config.min_gain:.1f} %), "
                      f"t = {t_stat:.1f} over {len(prob.pts)} patches (needs {config.min_t}): initial calibration kept")
    res.seconds = time.perf_counter() - t_start
    return res


__all__ = ["PARAMETERS", "RefineConfig", "RefineResult", "refine_calibration"]
