"""Blind rolling-shutter deblurring: block-wise MDFs tied by the Γ prior (seed 000, ICCV 2017).

The image splits into blocks of rows that share at least ``Γ(r) ≥ 0.8`` of their poses
(:func:`~phonedeblur.blind.mdf.block_rows`); each block ``b`` has an MDF ``w_b`` on one
rotation grid and all blocks share one latent image ``L`` (:mod:`phonedeblur.blind.mdf`).
We alternate, coarse to fine over an image pyramid,

* **latent step**: ``L = argmin Σ_b ‖k_b ⊛ L − B‖²_{block b} + |∇L|^α`` with the per-tile
  kernels the MDFs give (efficient filter flow) — the project's fast hyper-Laplacian
  solver, :func:`phonedeblur.deconv.deconvolve_tiles` (FFTs and per-pixel solves; this is
  where the seed gains its speed over Su & Heidrich's per-row model);
* **MDF step** (non-negative, sparse), for every block jointly::

      min_{w ≥ 0}  Σ_b Σ_{c ∈ patches(b)} ‖(P_{b,c} w_b) ⊛ ∇L − ∇B‖²_{Ω_{b,c}}
                   + γ_Γ Σ_i Σ_{j>i} ‖Γ(r_b (j−i+1)) (w_i − w_j)‖²          (seed 000 eq. 6)
                   + γ₂ ‖w‖² + γ₁ ‖w‖₁

  ``P_{b,c}`` splats the poses into the kernel at patch ``c``'s centre (bilinear, exact
  homography offsets), so each patch of a block sees its own kernel of the one MDF (wide
  field of view and roll). The data term is in the gradient domain on tapered patches,
  circular in Fourier (Cho & Lee, "Fast motion deblurring", SIGGRAPH Asia 2009): its
  gradient costs one real FFT pair per patch. It is solved by accelerated projected
  gradient (FISTA, Beck & Teboulle 2009) with the step from a power-iteration Lipschitz
  bound; the ℓ₁ term on a non-negative MDF is linear. After each solve, weights below
  ``prune`` of a block's maximum are dropped (sparsity, as in Fergus et al. 2006 and
  Cho & Lee) and each block is renormalised to sum 1.

Options measured against the kernels' compactness (docs/blind.md, *Session 15*; all off by
default, none beat the defaults on the report set): an L0 intermediate latent
(``latent_prior="l0"``, Xu et al. 2013, :mod:`phonedeblur.blind.latent`), each MDF step
started from the patches' closed-form Fourier kernels (``mdf_start="closed-form"``, Cho &
Lee 2009 eq. 9 projected onto the pose grid as Hirsch et al. 2011 do), FISTA restarts and
pruning of small connected sets of poses.

The prior is convex (it is ``‖G w‖²``, seed 000 *Claim 2*); ``prior_weight = 0`` gives
the seed's ablation, block-wise global-shutter deblurring, whose blocks may each settle on
a shifted MDF with a shifted latent (seed 000 eq. 4–5, the block ambiguity).

Gauge: the whole problem is invariant to one rotation of every MDF and the latent
together; after each MDF step the grid is re-centred (whole cells) on the centre block's
mean pose, and the final latent is referred to the centre block's mean pose (close to the
mid-exposure of the centre row, DESIGN.md's reference, when the motion is smooth).

Assumed values (settable, reported in :attr:`BlindResult.assumed`): the focal length
(the session's nominal camera when no calibration is known), the readout time (the frame's
own ``readout_ns``, else the session calibration's), the camera response (gamma 2.2), the
largest motion the pose grid holds (``max_blur_px``, ``max_roll_px``).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field, replace

import cv2
import numpy as np
import scipy.fft as sfft
from scipy import ndimage

from ..deconv import DeconvConfig, deconvolve_tiles, estimate_noise_std
from ..errors import ValidationError
from ..job import Job, as_job
from ..response import GammaResponse
from .latent import l0_deconvolve_tiles
from .mdf import MDF, block_overlap_weights, block_rows, grid_indices, pose_offsets, pose_steps, splat_matrix, \
    tile_grid_for, tile_kernels

__all__ = ["BlindConfig", "BlindEstimate", "estimate_mdf", "refine_mdf"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BlindConfig:
    """Settings of the blind estimation. Lengths in pixels of the full-resolution image.

    Attributes
    ----------
    threshold : float
        Γ every block must keep (0.8, seed 000).
    max_blur_px : float
        Half size of the pose box in θx, θy (pixels of motion at the image centre) — it
        must hold the blur *and* the rolling-shutter drift of the top and bottom blocks
        relative to the centre (40).
    max_roll_px : float
        Half size in θz, pixels of motion at the farthest corner (12).
    prior_weight : float
        ``γ_Γ`` of seed 000's prior relative to the data term's curvature (its
        largest eigenvalue, by power iteration) (0.1); 0: block-wise estimation without the prior (the ablation).
    l2_weight, l1_weight : float
        ``γ₂``, ``γ₁`` relative to the data term's curvature.
    prune : float
        After each MDF step, weights below ``prune`` × the block's maximum are dropped (0.15).
    final_prune : float or None
        ``prune`` at the finest level (None: ``prune``).
    polish_steps : int
        After the finest level, this many further MDF steps with the last latent, each on
        the support dilated by one cell, pruned at ``polish_prune`` (0: none).
    polish_prune : float
        The polish steps' prune (0.02).
    level_ratio : float
        Pyramid scale ratio between levels (√2).
    coarse_blur_px : float
        The coarsest level is where ``max_blur_px`` shrinks to about this (5).
    min_level_px : int
        Smallest image side of a level (48).
    max_levels : int
        At most this many levels (8).
    alternations : int
        Latent/MDF alternations per level (1; the finest level takes ``final_alternations``).
        With ``mdf_start="closed-form"``, 3 per level (2 at the finest) gained +0.95 dB over
        the blurred frame against +0.55 for the defaults on 10 sessions of another seed than
        the report's, but not on the report set (docs/blind.md, *Session 15*); with the
        previous-estimate start more alternations had let the kernels drift compact.
    final_alternations : int
        Alternations at the finest level (1).
    mdf_iters : int
        FISTA iterations per MDF step (40).
    fista_restart : bool
        Gradient-based adaptive restart of FISTA's momentum (O'Donoghue & Candès 2015) (off).
    mdf_start : {"previous", "closed-form"}
        Where each MDF step starts: ``"previous"`` (the last estimate; a delta at the
        coarsest level; the default) or ``"closed-form"`` from the patches' unconstrained
        Fourier kernels projected onto the pose grid (:func:`_closed_form_start`; with the
        true latent of a 30 px blur, 40 iterations reach NCC 0.67–0.70 against the true
        kernels where a delta start stays at 0.42 — but in the blind loop alone it changed
        nothing, docs/blind.md *Session 15*).
    rmap_tau : float
        Xu & Jia's edge usefulness: the MDF step sees only gradients where the blurred
        image's r-map (:func:`edge_usefulness`) exceeds ``rmap_tau`` (0: off).
    rmap_px : int
        The r-map's window, pixels of the level (5).
    data_term : {"circular", "masked"}
        The MDF step's data term: ``"circular"`` (each block's column patch, tapered, taken
        circular in Fourier: one FFT pair per patch and iteration; its residual includes the
        neighbouring blocks' rows within the kernel's reach) or ``"masked"`` (the exact linear
        convolution's residual on the block's own pixels only, :func:`_patches`; three FFT
        pairs).
    closed_form_eps : float
        Tikhonov weight of the closed-form kernels relative to the mean gradient power (0.1).
    prune_components : float
        Also drop connected sets of poses holding less than this fraction of a block's
        mass (0: off; 0.05 with prune 0.05 measured worse, docs/blind.md).
    patch_px : int
        Width of the column patches of a block, pixels of the level (128).
    min_block_rows : int
        At a level where blocks are shorter than this, neighbouring blocks share one MDF
        (the limit of an infinitely strong prior; off when ``prior_weight`` is 0) (32).
    min_roll_cells : float
        Roll (θz) is estimated only at levels where ``max_roll_px`` spans at least this many
        cells (2); coarser levels fix θz = 0.
    latent_lam_per_noise : float
        Data weight of the intermediate latent steps, ``λ = latent_lam_per_noise / σ``
        (σ: noise std of the full-resolution linear grey image) — a stronger prior than
        the final deconvolution's, whose sparse edges drive the MDF step (0.5).
    latent_alpha : float
        Exponent of the intermediate latent's prior (0.5).
    edge_fraction : float
        The MDF step sees only the strongest ``edge_fraction`` of the latent's gradients
        (Cho & Lee's salient-edge selection; 1: all) (0.15).
    shock_iters : int
        Shock-filter iterations of the edge prediction before the MDF step (2; 0: none).
    final_lambda_per_noise : float or None
        Final deconvolution ``λ = final_lambda_per_noise / σ``; None: the pipeline's
        JPEG-quality rule (:func:`phonedeblur.pipeline.lambda_per_noise_for`).
    tile_overlap_px : int
        Overlap of the final deconvolution's tiles (16).
    final_cols_px : int
        Column width of the final deconvolution's tiles (160).
    refine_levels : int
        Levels used when started from an initial MDF (:func:`refine_mdf`): the finest
        ``refine_levels`` of the pyramid (1).
    latent_prior : {"hyper-laplacian", "l0"}
        Prior of the intermediate latents that the MDF step is fitted against:
        ``"hyper-laplacian"`` (``|∇L|^latent_alpha``, the project's solver with
        ``latent_lam_per_noise``, then the shock filter; the default) or ``"l0"`` (Xu et al.
        2013, :mod:`phonedeblur.blind.latent`: piecewise-constant latents with step edges;
        measured no better here, docs/blind.md *Session 15*).
    l0_lambda : float
        λ of the L0 latent at the first alternation (linear grey units, ``|∇S|²``).
    l0_decay, l0_lambda_min : float
        λ is multiplied by ``l0_decay`` after every alternation, down to ``l0_lambda_min``
        (Xu et al. 2013: fewer, then more, edges as the kernel sharpens).
    gamma : float
        Camera response undone before estimation (2.2, assumed).
    final_deconv : DeconvConfig
        The final deconvolution's settings (its ``lam`` is set from the noise unless given);
        ``DeconvConfig(beta_rate=16.0)`` is the fast schedule (docs/blind.md, *Speed*).
    """

    threshold: float = 0.8
    max_blur_px: float = 40.0
    max_roll_px: float = 12.0
    prior_weight: float = 0.1
    l2_weight: float = 1e-3
    l1_weight: float = 0.0
    prune: float = 0.15
    final_prune: float | None = None
    polish_steps: int = 0
    polish_prune: float = 0.02
    level_ratio: float = math.sqrt(2.0)
    coarse_blur_px: float = 5.0
    min_level_px: int = 48
    max_levels: int = 8
    alternations: int = 1
    final_alternations: int = 1
    mdf_iters: int = 40
    patch_px: int = 128
    min_block_rows: int = 32
    min_roll_cells: float = 2.0
    latent_lam_per_noise: float = 0.5
    latent_alpha: float = 0.5
    edge_fraction: float = 0.15
    shock_iters: int = 2
    final_lambda_per_noise: float | None = None
    tile_overlap_px: int = 16
    final_cols_px: int = 160
    refine_levels: int = 1
    fista_restart: bool = False
    prune_components: float = 0.0
    mdf_start: str = "previous"
    closed_form_eps: float = 0.1
    data_term: str = "circular"
    rmap_tau: float = 0.0
    rmap_px: int = 5
    latent_prior: str = "hyper-laplacian"
    l0_lambda: float = 2e-3
    l0_decay: float = 0.9
    l0_lambda_min: float = 1e-4
    gamma: float = 2.2
    final_deconv: DeconvConfig = DeconvConfig()

    def __post_init__(self):
        if not 0.0 <= self.threshold < 1.0:
            raise ValidationError(f"BlindConfig.threshold must be in [0, 1), got {self.threshold}")
        for name in ("max_blur_px", "coarse_blur_px", "latent_lam_per_noise", "latent_alpha", "gamma"):
            if not getattr(self, name) > 0:
                raise ValidationError(f"BlindConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.final_prune is not None and not self.final_prune >= 0:
            raise ValidationError(f"BlindConfig.final_prune must be >= 0 or None, got {self.final_prune}")
        for name in ("max_roll_px", "prior_weight", "l2_weight", "l1_weight", "prune"):
            if not getattr(self, name) >= 0:
                raise ValidationError(f"BlindConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.latent_prior not in ("l0", "hyper-laplacian"):
            raise ValidationError(f"BlindConfig.latent_prior must be 'l0' or 'hyper-laplacian', got {self.latent_prior!r}")
        if not (self.l0_lambda > 0 and self.l0_lambda_min > 0 and 0 < self.l0_decay <= 1):
            raise ValidationError(f"BlindConfig: l0_lambda {self.l0_lambda} and l0_lambda_min {self.l0_lambda_min} "
                                  f"must be > 0, l0_decay {self.l0_decay} in (0, 1]")
        if self.mdf_start not in ("closed-form", "previous"):
            raise ValidationError(f"BlindConfig.mdf_start must be 'closed-form' or 'previous', got {self.mdf_start!r}")
        if self.data_term not in ("circular", "masked"):
            raise ValidationError(f"BlindConfig.data_term must be 'circular' or 'masked', got {self.data_term!r}")
        if not self.closed_form_eps > 0:
            raise ValidationError(f"BlindConfig.closed_form_eps must be > 0, got {self.closed_form_eps}")
        if not self.level_ratio > 1:
            raise ValidationError(f"BlindConfig.level_ratio must be > 1, got {self.level_ratio}")
        for name in ("alternations", "final_alternations", "mdf_iters", "max_levels", "refine_levels",
                     "patch_px", "min_level_px", "final_cols_px"):
            if getattr(self, name) < 1:
                raise ValidationError(f"BlindConfig.{name} must be >= 1, got {getattr(self, name)}")


@dataclass
class BlindEstimate:
    """The estimated MDF, the intermediate latent and how long it took."""

    mdf: MDF
    latent_grey: np.ndarray
    levels: list = field(default_factory=list)
    seconds: float = 0.0


# --------------------------------------------------------------------------- helpers
def _grey(lin: np.ndarray) -> np.ndarray:
    return (lin.mean(axis=2) if lin.ndim == 3 else lin).astype(np.float32)


def _scaled_K(K: np.ndarray, s: float) -> np.ndarray:
    """Intrinsics of an image resized by ``s`` (pixel centres: ``u' = (u + ½) s − ½``)."""
    Ks = np.array(K, dtype=np.float64)
    Ks[0, 0] *= s
    Ks[1, 1] *= s
    Ks[0, 2] = (K[0, 2] + 0.5) * s - 0.5
    Ks[1, 2] = (K[1, 2] + 0.5) * s - 0.5
    return Ks


def _scaled_blocks(blocks: np.ndarray, height: int, s: float, hs: int) -> np.ndarray:
    edges = np.concatenate([blocks[:, 0], blocks[-1:, 1]]).astype(np.float64)
    e = np.round(edges * hs / height).astype(np.int64)
    for i in range(1, len(e)):                       # keep at least one row per block
        e[i] = max(e[i], e[i - 1] + 1)
    e[-1] = hs
    for i in range(len(e) - 2, 0, -1):
        e[i] = min(e[i], e[i + 1] - 1)
    return np.stack([e[:-1], e[1:]], axis=1)


def _levels(width: int, height: int, config: BlindConfig) -> list[float]:
    """Scales of the pyramid, coarse to fine (the last is 1)."""
    s_min = max(config.coarse_blur_px / config.max_blur_px, config.min_level_px / min(width, height))
    n = 1
    while n < config.max_levels and 1.0 / config.level_ratio ** n >= s_min:
        n += 1
    return [1.0 / config.level_ratio ** k for k in range(n - 1, -1, -1)]


def _resample_weights(w_old: np.ndarray, step_old, half_old, step_new, half_new) -> np.ndarray:
    """MDF weights moved to another grid by trilinear interpolation of their density."""
    idx = grid_indices(half_new).astype(np.float64)
    pos = idx * (np.asarray(step_new) / np.asarray(step_old)) + np.asarray(half_old)
    out = np.empty((w_old.shape[0], *(2 * np.asarray(half_new) + 1)))
    for b in range(w_old.shape[0]):
        out[b] = ndimage.map_coordinates(w_old[b], pos.T, order=1, mode="constant", cval=0.0).reshape(out.shape[1:])
    s = out.reshape(len(out), -1).sum(axis=1)
    for b in range(len(out)):
        if s[b] <= 0:          # lost: start that block from a delta
            out[b][tuple(np.asarray(half_new))] = 1.0
        else:
            out[b] /= s[b]
    return out


class _Patch:
    """One column patch of one block at one level: its Fourier data term."""

    __slots__ = ("block", "S", "T", "map", "P", "shape", "energy", "FL", "Bm", "M")

    def __init__(self, block, S, T, idx_map, P, shape, FL=None, Bm=None, M=None):
        self.block, self.S, self.T, self.map, self.P, self.shape = block, S, T, idx_map, P, shape
        # masked data term (``data_term="masked"``): the latent gradients' spectra (2, Dh, Dw//2+1),
        # the observed gradients times the mask (2, Dh, Dw) and the mask (Dh, Dw); None: circular
        self.FL, self.Bm, self.M = FL, Bm, M


def _taper(n: int, m: int) -> np.ndarray:
    w = np.ones(n)
    m = min(m, n // 2)
    if m > 0:
        ramp = 0.5 - 0.5 * np.cos(np.pi * (np.arange(m) + 0.5) / m)
        w[:m] = ramp
        w[n - m:] = ramp[::-1]
    return w


def edge_usefulness(B: np.ndarray, window_px: int, eps_rel: float = 0.5) -> np.ndarray:
    """Xu & Jia's (ECCV 2010, eq. 4) r-map of a blurred image: ``r(x) = ‖Σ_{N(x)} ∇B‖ /
    (Σ_{N(x)} ‖∇B‖ + ε)`` over a ``window_px`` square ``N(x)``. Near 1 where the window holds
    one edge (its gradients add up), small on texture and thin structure narrower than the
    blur (they cancel), which mislead the kernel estimate. ``ε = eps_rel · |N| · mean‖∇B‖``
    (their 0.5 for 8-bit images, made relative to this image's gradients)."""
    B = np.asarray(B, dtype=np.float32)
    bx = np.diff(B, axis=1, append=B[:, -1:])
    by = np.diff(B, axis=0, append=B[-1:, :])
    n = max(int(window_px), 1)
    box = lambda a: cv2.boxFilter(a, -1, (n, n), normalize=False, borderType=cv2.BORDER_REFLECT)  # noqa: E731
    mag = np.hypot(bx, by)
    eps = eps_rel * n * n * float(mag.mean())
    return np.hypot(box(bx), box(by)) / (box(mag) + max(eps, 1e-12))


def _patches(B: np.ndarray, L: np.ndarray, blocks: np.ndarray, K: np.ndarray, rotvecs: np.ndarray,
             patch_px: int, edge_fraction: float = 1.0, masked: bool = False, rmap_tau: float = 0.0,
             rmap_px: int = 5) -> tuple[list[_Patch], int]:
    """Fourier data terms of every patch for the active poses ``rotvecs``.

    ``masked``: also the exact data term of the block's own pixels, ``‖M ⊙ (k ⊛ ∇L − ∇B)‖²``
    with ``M`` the block's rows × the column's pixels where the kernel's whole support lies
    inside the image (linear convolution by zero-padded FFTs; no taper, no rows of
    neighbouring blocks in the residual), beside the tapered circular one (``S``, ``T``,
    which the closed-form start uses)."""
    H, W = B.shape
    gx = lambda a: np.diff(a, axis=1, append=a[:, -1:])  # noqa: E731 (forward differences)
    gy = lambda a: np.diff(a, axis=0, append=a[-1:, :])  # noqa: E731
    Lx, Ly, Bx, By = gx(L), gy(L), gx(B), gy(B)
    if rmap_tau > 0:
        rm = edge_usefulness(B, rmap_px) > rmap_tau
        Lx, Ly = Lx * rm, Ly * rm
    if edge_fraction < 1.0:
        mag = np.hypot(Lx, Ly)
        keep = mag >= np.quantile(mag, 1.0 - edge_fraction)
        Lx, Ly = Lx * keep, Ly * keep
    n_cols = int(np.clip(round(W / patch_px), 1, 8))
    cols = np.round(np.linspace(0, W, n_cols + 1)).astype(np.int64)
    # kernel half size: the box the active poses reach anywhere
    corners = np.array([[0, 0], [W - 1, 0], [0, H - 1], [W - 1, H - 1], [W / 2, H / 2]])
    r = int(np.ceil(np.abs(pose_offsets(rotvecs, K, corners)).max(initial=1.0))) + 1
    out = []
    for b, (r0, r1) in enumerate(blocks):
        for c in range(n_cols):
            c0, c1 = cols[c], cols[c + 1]
            y0, y1 = max(r0 - r, 0), min(r1 + r, H)
            x0, x1 = max(c0 - r, 0), min(c1 + r, W)
            h, w = y1 - y0, x1 - x0
            win = np.outer(_taper(h, min(r, h // 4) + 1), _taper(w, min(r, w // 4) + 1)).astype(np.float32)
            Dh, Dw = sfft.next_fast_len(h + 2 * r + 1, real=True), sfft.next_fast_len(w + 2 * r + 1, real=True)
            S = 0.0
            T = 0.0
            for La, Ba in ((Lx, Bx), (Ly, By)):
                FL = sfft.rfft2(La[y0:y1, x0:x1] * win, s=(Dh, Dw))
                FB = sfft.rfft2(Ba[y0:y1, x0:x1] * win, s=(Dh, Dw))
                S = S + (FL.real ** 2 + FL.imag ** 2)
                T = T + np.conj(FL) * FB
            centre = (0.5 * (c0 + c1 - 1), 0.5 * (r0 + r1 - 1))
            off = pose_offsets(rotvecs, K, [centre])[0]
            P = splat_matrix(off, (2 * r + 1, 2 * r + 1), (r, r))
            ky, kx = np.divmod(np.arange((2 * r + 1) ** 2), 2 * r + 1)
            idx_map = ((ky - r) % Dh) * Dw + ((kx - r) % Dw)
            extra = {}
            if masked:
                M = np.zeros((Dh, Dw))
                m0, m1 = max(r0, y0 + r) - y0, min(r1, y1 - r) - y0
                n0, n1 = max(c0, x0 + r) - x0, min(c1, x1 - r) - x0
                if m1 <= m0 or n1 <= n0:          # image smaller than the kernel: the block's pixels
                    m0, m1, n0, n1 = r0 - y0, r1 - y0, c0 - x0, c1 - x0
                M[m0:m1, n0:n1] = 1.0
                Bm = np.zeros((2, Dh, Dw))
                Bm[0, :h, :w], Bm[1, :h, :w] = Bx[y0:y1, x0:x1], By[y0:y1, x0:x1]
                extra = dict(FL=np.stack([sfft.rfft2(Lx[y0:y1, x0:x1], s=(Dh, Dw)),
                                          sfft.rfft2(Ly[y0:y1, x0:x1], s=(Dh, Dw))]).astype(np.complex128),
                             Bm=Bm * M, M=M)
            out.append(_Patch(b, S.astype(np.float64), T.astype(np.complex128), idx_map, P, (Dh, Dw), **extra))
    return out, r


def _masked_apply(p: "_Patch", k: np.ndarray, with_data: bool) -> np.ndarray:
    """``Σ_ch ∇L_ch ⋆ (M ⊙ (k ⊛ ∇L_ch − [∇B_ch]))`` on the padded domain (flat)."""
    Kf = sfft.rfft2(k.reshape(p.shape))
    R = sfft.irfft2(p.FL * Kf[None], s=p.shape, axes=(1, 2)) * p.M[None]
    if with_data:
        R -= p.Bm
    FR = sfft.rfft2(R, axes=(1, 2))
    return sfft.irfft2((np.conj(p.FL) * FR).sum(axis=0), s=p.shape).ravel()


def _data_grad(patches: list[_Patch], w: np.ndarray) -> np.ndarray:
    """Gradient of ``Σ ‖(P w_b) ⊛ ∇L − ∇B‖²`` (circular Fourier model, or masked where the
    patches carry one), same shape as ``w``."""
    g = np.zeros_like(w)
    for p in patches:
        k = np.zeros(p.shape[0] * p.shape[1])
        k[p.map] = p.P @ w[p.block]
        if p.M is not None:
            G = _masked_apply(p, k, True)
        else:
            Kf = sfft.rfft2(k.reshape(p.shape))
            G = sfft.irfft2(p.S * Kf - p.T, s=p.shape).ravel()
        g[p.block] += 2.0 * (p.P.T @ G[p.map])
    return g


def _data_hess_apply(patches, w):
    g = np.zeros_like(w)
    for p in patches:
        k = np.zeros(p.shape[0] * p.shape[1])
        k[p.map] = p.P @ w[p.block]
        if p.M is not None:
            G = _masked_apply(p, k, False)
        else:
            G = sfft.irfft2(p.S * sfft.rfft2(k.reshape(p.shape)), s=p.shape).ravel()
        g[p.block] += 2.0 * (p.P.T @ G[p.map])
    return g


def _lipschitz(patches, shape, rng, iters: int = 8) -> float:
    v = rng.random(shape)
    v /= np.linalg.norm(v)
    lam = 1.0
    for _ in range(iters):
        u = _data_hess_apply(patches, v)
        lam = float(np.linalg.norm(u))
        if lam <= 0:
            return 1.0
        v = u / lam
    return 1.1 * lam


def _prior_matrix(G: np.ndarray) -> np.ndarray:
    """``Q`` with ``Σ_{i<j} G_ij² ‖w_i − w_j‖² = Σ_ij Q_ij ⟨w_i, w_j⟩`` (a graph Laplacian)."""
    A = G ** 2
    A = A + A.T
    return np.diag(A.sum(axis=1)) - A


def _mdf_step(patches, w0: np.ndarray, Q: np.ndarray, config: BlindConfig, rng) -> tuple[np.ndarray, dict]:
    """FISTA on the active poses (``w0``: (n_b, n_active))."""
    L_data = _lipschitz(patches, w0.shape, rng)
    gp = config.prior_weight * L_data
    g2 = config.l2_weight * L_data
    g1 = config.l1_weight * L_data / max(w0.shape[1], 1)
    L = L_data + 2 * gp * max(np.abs(np.linalg.eigvalsh(Q)).max(initial=0.0), 0.0) + 2 * g2
    x = w0.copy()
    y = x.copy()
    t = 1.0
    restarts = 0
    for _ in range(config.mdf_iters):
        grad = _data_grad(patches, y) + 2 * gp * (Q @ y) + 2 * g2 * y + g1
        x_new = np.maximum(y - grad / L, 0.0)
        if config.fista_restart and float(np.vdot(y - x_new, x_new - x)) > 0:
            # gradient-based adaptive restart (O'Donoghue & Candès 2015): momentum that points
            # uphill is dropped, so the iterates do not oscillate
            t = 1.0
            restarts += 1
        t_new = 0.5 * (1 + math.sqrt(1 + 4 * t * t))
        y = x_new + ((t - 1) / t_new) * (x_new - x)
        x, t = x_new, t_new
    return x, {"lipschitz": L_data, "restarts": restarts}


def _closed_form_start(patches: list[_Patch], n_groups: int, n_active: int, eps_rel: float,
                       iters: int = 100) -> np.ndarray:
    """A start for the MDF step from each patch's unconstrained kernel (Cho & Lee 2009, eq. 9):
    ``k_c = F⁻¹[Σ conj(F∂L)·F∂B / (Σ|F∂L|² + ε)]`` (``ε = eps_rel`` × the mean of
    ``Σ|F∂L|²``), its negative part and values below 1/20 of its peak set to 0, then each
    block's MDF fitted to its patches' kernels, ``min_{w ≥ 0} Σ_c ‖P_c w − k_c/Σk_c‖²``
    (projected gradient; the projection of local kernels onto the camera-motion space of
    Hirsch et al., ICCV 2011). The data term's own solver converges slowly away from a
    delta start (the optimiser's no-blur bias: 40 iterations from a delta left the centre
    kernel of a 30 px blur at NCC 0.42 against the truth, even with the true latent)."""
    import scipy.sparse as sp_
    rows = [[] for _ in range(n_groups)]
    rhs = [[] for _ in range(n_groups)]
    for p in patches:
        eps = eps_rel * float(p.S.mean())
        k = sfft.irfft2(p.T / (p.S + eps), s=p.shape).ravel()[p.map]
        k = np.maximum(k, 0.0)
        k[k < 0.05 * k.max(initial=0.0)] = 0.0
        if k.sum() <= 0:
            continue
        rows[p.block].append(p.P)
        rhs[p.block].append(k / k.sum())
    w = np.zeros((n_groups, n_active))
    for b in range(n_groups):
        if not rows[b]:
            continue
        A = sp_.vstack(rows[b]).tocsr()
        y = np.concatenate(rhs[b])
        At = A.T.tocsr()
        L = float(abs(A).sum(axis=0).max() * abs(A).sum(axis=1).max()) or 1.0   # ‖A‖₂² ≤ ‖A‖₁‖A‖∞
        x = np.maximum(At @ y, 0.0)
        x /= max(x.sum(), 1e-300)
        z, t = x.copy(), 1.0
        for _ in range(iters):
            x_new = np.maximum(z - (At @ (A @ z - y)) / L, 0.0)
            t_new = 0.5 * (1 + math.sqrt(1 + 4 * t * t))
            z = x_new + ((t - 1) / t_new) * (x_new - x)
            x, t = x_new, t_new
        w[b] = x
    return w


def _prune_normalise(w: np.ndarray, prune: float, components: float = 0.0) -> np.ndarray:
    """Weights below ``prune`` × each block's maximum dropped; with ``components`` > 0 also
    every connected set of poses (26-neighbours in the grid) holding less than
    ``components`` of the block's mass (isolated noise, as Cho & Lee 2009 and Xu & Jia 2010
    clean their kernels); each block renormalised to sum 1."""
    w = w.copy()
    for b in range(len(w)):
        m = w[b].max(initial=0.0)
        if m <= 0:
            continue
        w[b][w[b] < prune * m] = 0.0
        if components > 0:
            lab, n = ndimage.label(w[b] > 0, structure=np.ones((3,) * w[b].ndim, bool))
            if n > 1:
                mass = ndimage.sum(w[b], lab, np.arange(1, n + 1))
                drop = np.flatnonzero(mass < components * mass.sum()) + 1
                w[b][np.isin(lab, drop)] = 0.0
        w[b] /= w[b].sum()
    return w


def _recentre(w: np.ndarray, half: np.ndarray, centre_block: int) -> np.ndarray:
    """Shift every block by the whole cells of the centre block's mean pose (the gauge)."""
    idx = grid_indices(half)
    wc = w[centre_block].ravel()
    if wc.sum() <= 0:
        return w
    shift = np.round((idx * wc[:, None]).sum(axis=0) / wc.sum()).astype(np.int64)
    if not shift.any():
        return w
    out = np.zeros_like(w)
    src = [slice(max(s, 0), n - max(-s, 0)) for s, n in zip(shift, w.shape[1:])]
    dst = [slice(max(-s, 0), n - max(s, 0)) for s, n in zip(shift, w.shape[1:])]
    out[(slice(None), *dst)] = w[(slice(None), *src)]
    return out


def _shock(I: np.ndarray, iters: int, dt: float = 0.5) -> np.ndarray:
    """Osher–Rudin shock filter ``I ← I − dt · sign(ΔI) · |∇I|`` after a bilateral filter
    (Cho & Lee 2009's edge prediction: restores step edges the MDF step can lock on to)."""
    if iters <= 0:
        return I
    rng_ = float(np.percentile(I, 99) - np.percentile(I, 1)) or 1.0
    J = cv2.bilateralFilter(I.astype(np.float32), 5, 0.2 * rng_, 2.0)
    for _ in range(iters):
        gy, gx = np.gradient(J)
        lap = cv2.Laplacian(J, cv2.CV_32F)
        J = J - dt * np.sign(lap) * np.hypot(gx, gy).astype(np.float32)
    return J


def _groups(blocks: np.ndarray, min_rows: int) -> list[list[int]]:
    """Contiguous groups of blocks, each at least ``min_rows`` high (0: every block alone)."""
    n = len(blocks)
    if min_rows <= 0:
        return [[b] for b in range(n)]
    total = int(blocks[-1, 1] - blocks[0, 0])
    k = int(np.clip(total // max(min_rows, 1), 1, n))
    edges = np.round(np.linspace(0, n, k + 1)).astype(int)
    return [list(range(edges[i], edges[i + 1])) for i in range(k)]


def _latent(B: np.ndarray, mdf: MDF, lam: float, alpha: float, patch_px: int, overlap: int, *,
            l0_lambda: float | None = None) -> np.ndarray:
    """The intermediate latent: L0 (``l0_lambda`` given, :mod:`.latent`) or hyper-Laplacian."""
    n_cols = int(np.clip(round(mdf.width / patch_px), 1, 8))
    grid = tile_grid_for(mdf, n_cols, overlap_px=min(overlap, max(1, int(np.diff(mdf.blocks).min()) // 2)))
    kern = tile_kernels(mdf, grid)
    if l0_lambda is not None:
        return l0_deconvolve_tiles(B, grid, kern, l0_lambda)
    cfg = DeconvConfig(alpha=alpha, lam=lam, beta_rate=4.0)
    return deconvolve_tiles(B, grid, kern, cfg)


# --------------------------------------------------------------------------- estimation
def _support_step(Bs, L_pred, w, active, gbl, groups, Ks, step, half, Qg, config, rng_, prune, centre_block,
                  *, closed_form=False):
    """One MDF step of :func:`estimate_mdf` on the ``active`` poses: patches of the predicted
    latent at each pose, the MDF solve from the current ``w`` (block groups averaged; the
    closed-form start where asked), then prune, normalise and recentre. Returns ``(w, stats)``."""
    act_idx = np.flatnonzero(active.ravel())
    rotvecs = grid_indices(half)[act_idx] * step
    patches, _ = _patches(Bs, L_pred, gbl, Ks, rotvecs, config.patch_px, config.edge_fraction,
                          masked=config.data_term == "masked", rmap_tau=config.rmap_tau, rmap_px=config.rmap_px)
    flat = w.reshape(w.shape[0], -1)[:, act_idx]
    w0 = np.stack([flat[g].mean(axis=0) for g in groups])
    if closed_form:
        wc = _closed_form_start(patches, len(groups), len(act_idx), config.closed_form_eps)
        ok = wc.sum(axis=1) > 0
        w0[ok] = wc[ok]
    wa, st = _mdf_step(patches, w0, Qg, config, rng_)
    full = np.zeros((w.shape[0], active.size))
    for gi, g in enumerate(groups):
        full[np.ix_(g, act_idx)] = wa[gi]
    w = _prune_normalise(full.reshape(w.shape), prune, config.prune_components)
    return _recentre(w, half, centre_block), st


def estimate_mdf(image_linear: np.ndarray, K: np.ndarray, exposure_ns: int, readout_ns: int,
                 config: BlindConfig = BlindConfig(), *, initial: MDF | None = None, job: Job | None = None,
                 rng: int = 0, on_level=None, fixed_latent: np.ndarray | None = None) -> BlindEstimate:
    """Estimate per-block MDFs of a rolling-shutter blurred image (module docstring).

    Parameters
    ----------
    image_linear : (H, W[, 3]) float32
        Linear intensity (inverse camera response applied).
    K : (3, 3)
        Intrinsics, pixels (assumed by the caller where no calibration is known).
    exposure_ns, readout_ns : int
        Row exposure and readout time (first row start to last row start); they fix the
        blocks (Γ rule) and the prior's weights.
    config : BlindConfig
    initial : MDF, optional
        Start from this MDF (e.g. the gyro's, :func:`~phonedeblur.blind.mdf.mdf_from_track`)
        at the finest ``config.refine_levels`` levels; its blocks are kept.
    job : Job, optional
        Progress ``("blind MDF", alternations done, alternations in all levels)`` before
        each alternation; a cancel raises :class:`~phonedeblur.errors.Cancelled` there.
    on_level : callable(scale: float, mdf: MDF, latent: ndarray), optional
        Called after each level with that level's MDF (its own image size) and latent.
    fixed_latent : (H, W) float32, optional
        A linear grey latent used (area-resized to each level) instead of the latent step:
        the oracle-latent diagnostic of the MDF step alone (with the simulator's sharp
        image; ``config.shock_iters`` and ``edge_fraction`` still apply).

    Returns
    -------
    BlindEstimate
    """
    t_start = time.perf_counter()
    lin = np.asarray(image_linear, dtype=np.float32)
    if lin.ndim not in (2, 3) or min(lin.shape[:2]) < 16:
        raise ValidationError(f"estimate_mdf: image must be (H, W[, 3]) with sides >= 16, got {lin.shape}")
    if exposure_ns <= 0 or readout_ns < 0:
        raise ValidationError(f"estimate_mdf: exposure_ns {exposure_ns} must be > 0 and readout_ns {readout_ns} >= 0")
    H, W = lin.shape[:2]
    grey = _grey(lin)
    if fixed_latent is not None and np.shape(fixed_latent) != (H, W):
        raise ValidationError(f"estimate_mdf: fixed_latent has shape {np.shape(fixed_latent)}, expected {(H, W)}")
    sigma = max(estimate_noise_std(grey), 1e-3)
    if initial is not None:
        if (initial.width, initial.height) != (W, H):
            raise ValidationError(f"estimate_mdf: initial MDF is for {initial.width}x{initial.height}, "
                                  f"image is {W}x{H}")
        blocks = initial.blocks
    else:
        blocks = block_rows(H, exposure_ns, readout_ns, config.threshold)
    G = block_overlap_weights(blocks, exposure_ns, readout_ns, H)
    Q = _prior_matrix(G)
    scales = _levels(W, H, config)
    if initial is not None:
        scales = scales[-config.refine_levels:]
    rng_ = np.random.default_rng(rng)
    centre_block = int(np.clip(np.searchsorted(blocks[:, 1], (H - 1) / 2, side="right"), 0, len(blocks) - 1))
    job = as_job(job)
    n_total = sum(config.final_alternations if s == 1.0 else config.alternations for s in scales)
    n_done = 0
    prev = None                  # (weights, step, half)
    levels = []
    lam = config.latent_lam_per_noise / sigma
    L_s = None
    l0_lam = config.l0_lambda
    for s in scales:
        hs, ws = max(int(round(H * s)), 8), max(int(round(W * s)), 8)
        Bs = grey if s == 1.0 else cv2.resize(grey, (ws, hs), interpolation=cv2.INTER_AREA)
        if fixed_latent is not None:
            Lf = np.asarray(fixed_latent, dtype=np.float32)
            Ls_fixed = Lf if s == 1.0 else cv2.resize(Lf, (ws, hs), interpolation=cv2.INTER_AREA)
        Ks = _scaled_K(K, ws / W)
        bl = _scaled_blocks(blocks, H, s, hs)
        step = pose_steps(Ks, ws, hs)
        half = np.array([math.ceil(config.max_blur_px * s), math.ceil(config.max_blur_px * s),
                         math.ceil(config.max_roll_px * s) if config.max_roll_px * s >= config.min_roll_cells else 0],
                        dtype=np.int64)
        if prev is None and initial is None:
            w = np.zeros((len(blocks), *(2 * half + 1)))
            w[:, half[0], half[1], half[2]] = 1.0
            active = np.ones(w.shape[1:], bool)
        else:
            src = (initial.weights, initial.step, initial.half) if prev is None else prev
            w = _resample_weights(*src, step, half)
            active = ndimage.binary_dilation((w > 0).any(axis=0), structure=np.ones((3, 3, 3), bool),
                                             iterations=1 if prev is not None else 2)
        # blocks too short for their own MDF at this level are pooled (the limit of an
        # infinitely strong prior), unless the prior is off (the block-wise ablation)
        groups = _groups(bl, config.min_block_rows if config.prior_weight > 0 else 0)
        gbl = np.array([[bl[g[0], 0], bl[g[-1], 1]] for g in groups])
        Qg = _prior_matrix(block_overlap_weights(gbl, exposure_ns, readout_ns, hs)) if len(groups) > 1 \
            else np.zeros((1, 1))
        n_alt = config.final_alternations if s == 1.0 else config.alternations
        info = {"scale": s, "size": (hs, ws), "active_poses": int(active.sum()), "groups": len(groups)}
        for a in range(n_alt):
            job.progress("blind MDF", n_done, n_total)
            n_done += 1
            mdf_s = MDF(Ks, ws, hs, bl, step, half, w)
            if fixed_latent is not None:
                L_s = Ls_fixed
            else:
                L_s = _latent(Bs, mdf_s, lam, config.latent_alpha, config.patch_px, config.tile_overlap_px,
                              l0_lambda=l0_lam if config.latent_prior == "l0" else None)
            l0_lam = max(l0_lam * config.l0_decay, config.l0_lambda_min)
            L_pred = _shock(L_s, config.shock_iters)
            prune = config.prune if (s != 1.0 or config.final_prune is None) else config.final_prune
            w, st = _support_step(Bs, L_pred, w, active, gbl, groups, Ks, step, half, Qg, config, rng_, prune,
                                  centre_block, closed_form=config.mdf_start == "closed-form")
            info.setdefault("lipschitz", []).append(st["lipschitz"])
        if s == 1.0:
            # polish: the pruned support only selects poses; re-solve on it, dilated by one
            # cell, with the finest latent and a light prune (the 0.15 prune alone costs the
            # true MDF 2.4 dB, docs/blind.md)
            for _ in range(config.polish_steps):
                active = ndimage.binary_dilation((w > 0).any(axis=0), structure=np.ones((3, 3, 3), bool))
                w, _ = _support_step(Bs, L_pred, w, active, gbl, groups, Ks, step, half, Qg, config, rng_,
                                     config.polish_prune, centre_block)
        prev = (w, step, half)
        levels.append(info)
        if on_level is not None:
            on_level(s, MDF(Ks, ws, hs, bl, step, half, w), L_s)
    job.progress("blind MDF", n_total, n_total)
    w, step, half = prev
    mdf = MDF(K, W, H, blocks, step, half, w, source="blind" if initial is None else f"refined {initial.source}",
              info={"levels": levels, "prior_weight": config.prior_weight, "noise_std": sigma})
    return BlindEstimate(mdf=mdf, latent_grey=L_s, levels=levels, seconds=time.perf_counter() - t_start)


def refine_mdf(image_linear: np.ndarray, initial: MDF, exposure_ns: int, readout_ns: int,
               config: BlindConfig = BlindConfig(), **kw) -> BlindEstimate:
    """The same MDF machinery started from a given MDF (e.g. the gyro's): the kernel
    refinement shared with the robust-deblurring issue. ``initial.K`` is the intrinsics;
    the finest ``config.refine_levels`` levels run. See :func:`estimate_mdf`."""
    return estimate_mdf(image_linear, initial.K, exposure_ns, readout_ns, config, initial=initial, **kw)
