"""Consistency guard: the multi-frame result must explain the main observation where it is used.

The multi-frame deconvolution (seed 001, "extension to multiple frames") pulls the main
frame's estimate towards aligned deblurred helpers. Where a helper is misaligned, moved, or
wrong, the result acquires content the main frame did not see: re-blurred with the main
frame's own kernels it no longer reproduces the main observation. This module measures that,
region by region, and falls back to the single-frame result there.

Data residual
-------------
For an estimate ``I`` of the latent image, the residual of the forward model is
``r_I = M ⊙ (k ⊛ I − B)`` (linear intensity, per-tile kernels,
:func:`phonedeblur.reblur.reblur`; ``M`` the observed pixels). Its local energy is
``e_I(x) = G_s ⋆ (M Σ_c r_I²) / (C · G_s ⋆ M)``, a Gaussian window of σ = ``window_px``
(mean over the ``C`` colour channels). For the single-frame result ``e_single`` is about
the noise variance ``σ²`` (it is fitted to ``B``); an estimate that adds correct detail the
main frame could not see (frequencies its kernel removes) leaves ``e`` unchanged, one that
adds wrong content raises it. The guard therefore compares the relative excess
``Δ(x) = (e_multi(x) − e_single(x)) / e_single(x)`` with a tolerance ``τ``. Relative,
because the single-frame result over-fits the data: on simulated strong-blur sessions the
TRUE latent image's residual energy was 8–22 % above the single-frame result's, and 5–11
times the noise variance the deconvolution's estimator reads off a JPEG frame (model and
JPEG errors), so neither ``σ²`` nor ``e_single`` alone is the level of a correct answer;
``τ`` must exceed the truth's own excess. Measured (``benchmarks/bench_multi.py``, and
the 320×240 session of ``tests/test_pipeline.py``): a correct multi-frame result's median
excess is −0.1 to 0.2 on 40–60 px blur but 0.8 (90th percentile 2.5) on a 4× shake with
an estimated sync, where it is 1.3 dB better than the single frame; τ = 0.3 gave back 77 %
of that frame (−1.05 dB), τ = 1.5 16 % (−0.21 dB), τ = 3 3 % (−0.02 dB), while on six
strong-blur sessions τ = 0.3–1 gained up to +0.3 dB and τ = 3 ±0.02 dB; on the first
default session of ``bench_pipeline.py quality`` (rocket, seed 100, true calibration)
τ = 3 gave back 2.2 % (−0.15 dB), τ = 5 (ρ = 2) 0.6 % (−0.04 dB), τ = 10 nothing. The data
residual separates wrong content from correct detail only coarsely, so the default τ = 5
guards against gross inconsistency (ghosts of a misregistered helper, a moved object) and
leaves the rest to the multi-frame weights:

``α(x) = clip((Δ(x) − τ) / ρ, 0, 1)``, smoothed again by ``G_s`` (no seams), and

``I_out = (1 − α) · I_multi + α · I_single``.

Only regions whose multi-frame result explains the main observation worse than the
single-frame one by more than ``τ σ²`` fall back, and only as far as needed; the blend is
smooth at the scale of the window.

Helper consistency (before the fusion)
--------------------------------------
The same residual judges each aligned helper *before* it is used:
``ρ_i = ē_{H_i} / max(ē_single, σ²)`` per tile (``ē`` the tile mean of ``e`` over the
helper's valid pixels, the helper estimate completed with the single-frame one elsewhere;
the floor ``σ²`` as in the guard; :func:`helper_consistency`). A helper estimate that explains the main observation about
as well as the main frame's own (``ρ ≈ 1``; the truth itself is at 1.08–1.22) carries
correct content; ``ρ ≫ 1`` means it is wrong at the frequencies the main frame does see,
and so, most likely, at those it does not. The multi-frame penalty's helper weights
(``λμ/2 Σ_i w_i ‖I − I_i‖²`` with ``w_i = μ_i / Σ_j μ_j``, :mod:`phonedeblur.deconv`)
are normalised per tile: however poor every helper is, their pull is the full ``μ``.
Measured (``benchmarks/bench_multi.py quality``, strong blur, true calibration): the
sessions that lost to the single frame were those whose helpers all had ``ρ`` of 6–130
(deblurred to 16–23 dB against the main frame's 24–29 dB, though some were *less* blurred
than the main frame by ``1/Σk²``). :func:`helper_weights` therefore scales each helper's
``1/blurriness`` by ``q_i = 1 / (1 + (max(ρ_i − 1, 0) / c)²)`` and, per tile, gives the
main frame's own single-frame estimate the weight left over,
``μ_0 = max(0, 1 − Σ_i q_i b_0 / b_i) / b_0`` (``b`` the blurriness), so the helpers' total
pull is ``μ · min(1, Σ_i q_i b_0/b_i)``: full when the consistent helpers are together
at least as sharp as the main frame, proportionally less when they are not, nothing when
none is consistent.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .errors import ValidationError
from .reblur import reblur
from .tiles import TileGrid


@dataclass(frozen=True)
class GuardConfig:
    """Settings of :func:`guard`.

    Attributes
    ----------
    window_px : float
        σ of the Gaussian window of the local residual energy and of the smoothing of the
        fallback weight, pixels (16).
    tolerance : float
        ``τ``: relative excess residual energy over the single-frame result accepted
        without falling back (5.0; see the module docs for the measurements).
    ramp : float
        ``ρ``: relative excess beyond ``τ`` over which the fallback weight rises from 0 to
        1 (2.0).
    """

    window_px: float = 16.0
    tolerance: float = 5.0
    ramp: float = 2.0

    def __post_init__(self):
        for name in ("window_px", "ramp"):
            if not getattr(self, name) > 0:
                raise ValidationError(f"GuardConfig.{name} must be > 0, got {getattr(self, name)}")
        if not self.tolerance >= 0:
            raise ValidationError(f"GuardConfig.tolerance must be >= 0, got {self.tolerance}")


@dataclass(frozen=True)
class GuardResult:
    """Output of :func:`guard`.

    Attributes
    ----------
    image : (H, W[, C]) float32
        The guarded result (linear).
    fallback : (H, W) float32
        ``α``: 0 where the multi-frame result is kept, 1 where the single-frame one is used.
    fallback_fraction : float
        Mean of ``α`` (fraction of the frame given back to the single-frame result).
    excess : (H, W) float32
        ``Δ``: local residual energy of the multi-frame result minus the single-frame
        one, relative to the single-frame one.
    """

    image: np.ndarray
    fallback: np.ndarray
    fallback_fraction: float
    excess: np.ndarray


def residual_energy(latent: np.ndarray, blurred: np.ndarray, grid: TileGrid, kernels, *,
                    data_mask: np.ndarray | None = None, window_px: float = 16.0) -> np.ndarray:
    """Local mean squared data residual ``e(x)`` of a latent estimate (see the module docs).

    Parameters
    ----------
    latent, blurred : (H, W[, C]) float, linear intensity
    grid, kernels : the blurred frame's tile grid and kernels
    data_mask : (H, W), optional
        Observed pixels of ``blurred`` (others do not count).
    window_px : float
        σ of the Gaussian window.

    Returns
    -------
    (H, W) float32
        Within a kernel radius of the image border the forward model uses a replicated
        border, so the residual there is only indicative.
    """
    L = np.asarray(latent, np.float32)
    B = np.asarray(blurred, np.float32)
    if L.shape != B.shape:
        raise ValidationError(f"residual_energy: latent {L.shape} and blurred {B.shape} differ")
    r = reblur(L, grid, kernels) - B
    r2 = r * r
    if r2.ndim == 3:
        r2 = r2.mean(axis=2)
    m = np.ones(r2.shape, np.float32) if data_mask is None else np.asarray(data_mask, np.float32)
    if m.shape != r2.shape:
        raise ValidationError(f"residual_energy: data_mask {m.shape} does not match {r2.shape}")
    num = cv2.GaussianBlur(r2 * m, (0, 0), window_px)
    den = cv2.GaussianBlur(m, (0, 0), window_px)
    return num / np.maximum(den, 1e-3)


def guard(multi: np.ndarray, single: np.ndarray, blurred: np.ndarray, grid: TileGrid, kernels,
          noise_std: float, config: GuardConfig = GuardConfig(), *,
          data_mask: np.ndarray | None = None) -> GuardResult:
    """Fall back to the single-frame result where the multi-frame one explains the data worse.

    Parameters
    ----------
    multi, single : (H, W[, C]) float32
        Multi-frame and single-frame latent estimates of the main frame, linear.
    blurred : (H, W[, C]) float32
        The main frame's linear (rectified) observation they were solved from.
    grid, kernels : the main frame's tile grid and kernels.
    noise_std : float
        Noise standard deviation of ``blurred`` (linear), > 0: a floor of the residual
        energy the excess is relative to (``max(e_single, σ²)``), so that a region the
        single-frame result fits exactly does not make every difference infinite.
    config : GuardConfig
    data_mask : (H, W), optional
        Observed pixels of ``blurred``.

    Returns
    -------
    GuardResult
    """
    if not noise_std > 0:
        raise ValidationError(f"guard: noise_std must be > 0, got {noise_std}")
    M = np.asarray(multi, np.float32)
    S = np.asarray(single, np.float32)
    if M.shape != S.shape:
        raise ValidationError(f"guard: multi {M.shape} and single {S.shape} differ")
    excess = residual_excess(M, S, blurred, grid, kernels, noise_std, window_px=config.window_px,
                             data_mask=data_mask)
    alpha = np.clip((excess - config.tolerance) / config.ramp, 0.0, 1.0).astype(np.float32)
    out, alpha = blend_towards(M, S, alpha, config.window_px)
    return GuardResult(image=out, fallback=alpha, fallback_fraction=float(alpha.mean()),
                       excess=excess.astype(np.float32))


def residual_excess(candidate: np.ndarray, reference: np.ndarray, blurred: np.ndarray, grid: TileGrid, kernels,
                    noise_std: float, *, window_px: float, data_mask: np.ndarray | None = None) -> np.ndarray:
    """How much worse ``candidate`` explains ``blurred`` than ``reference`` does, per pixel:
    ``(e_c − e_r) / max(e_r, σ²)``, with ``e`` the local data-residual energy of
    :func:`residual_energy` (same window, kernels and mask for both) and σ = ``noise_std``.
    Positive where the candidate fits worse; (H, W) float32."""
    e_c = residual_energy(candidate, blurred, grid, kernels, data_mask=data_mask, window_px=window_px)
    e_r = residual_energy(reference, blurred, grid, kernels, data_mask=data_mask, window_px=window_px)
    return (e_c - e_r) / np.maximum(e_r, np.float32(noise_std ** 2))


def blend_towards(image: np.ndarray, other: np.ndarray, alpha: np.ndarray, window_px: float):
    """``image + α̃ · (other − image)`` per pixel, with ``α̃`` the weight map ``alpha`` (H, W) in
    [0, 1] smoothed by a Gaussian of σ = ``window_px`` px (so the blend has no seams) and
    clipped to [0, 1]. Returns ``(blended float32, α̃)``."""
    alpha = np.clip(cv2.GaussianBlur(alpha, (0, 0), window_px), 0.0, 1.0)
    a = alpha[..., None] if image.ndim == 3 else alpha
    return (image + a * (other - image)).astype(np.float32), alpha


@dataclass(frozen=True)
class SelectConfig:
    """Settings of :func:`select_joint` (``PipelineConfig.select``).

    Attributes
    ----------
    window_px : float
        σ of the Gaussian window of the residual energies and of the smoothing of the
        choice, pixels (16).
    tolerance : float
        ``τ_s``: relative excess residual energy of the joint solve over the
        single-frame result up to which the joint solve is kept.
    ramp : float
        ``ρ_s``: excess beyond ``τ_s`` over which the choice moves from the joint solve to
        the penalty's result.
    penalty_tolerance : float or None
        ``τ_p``: also take the penalty's result where the joint solve explains the main
        observation worse than the penalty's result does by more than ``τ_p`` (relative
        excess ``Δ_JP = (e_J − e_P)/max(e_P, σ²)``, the same ramp ``ρ_s``):
        ``α = max(α_S, clip((Δ_JP − τ_p)/ρ_s, 0, 1))``. None (default): off, the choice
        compares the joint solve with the single-frame result only. Opt-in, measured on
        few sessions (docs/alignment.md).
    """

    window_px: float = 16.0
    tolerance: float = 0.1
    ramp: float = 0.2
    penalty_tolerance: float | None = None

    def __post_init__(self):
        for name in ("window_px", "ramp"):
            if not getattr(self, name) > 0:
                raise ValidationError(f"SelectConfig.{name} must be > 0, got {getattr(self, name)}")
        if not self.tolerance >= 0:
            raise ValidationError(f"SelectConfig.tolerance must be >= 0, got {self.tolerance}")
        if self.penalty_tolerance is not None and not self.penalty_tolerance >= 0:
            raise ValidationError(f"SelectConfig.penalty_tolerance must be >= 0 or None, got {self.penalty_tolerance}")


def select_joint(joint: np.ndarray, penalty: np.ndarray, single: np.ndarray, blurred: np.ndarray, grid: TileGrid,
                 kernels, noise_std: float, config: SelectConfig = SelectConfig(), *,
                 data_mask: np.ndarray | None = None) -> GuardResult:
    """Per region, the joint solve where it still explains the main observation, else the penalty's result.

    ``Δ_J(x) = (e_J(x) − e_S(x)) / max(e_S(x), σ²)`` (:func:`residual_excess` of the joint
    solve ``J`` against the single-frame result ``S``), ``α = clip((Δ_J − τ_s) / ρ_s, 0, 1)``
    smoothed by ``G_s`` (:func:`blend_towards`), ``out = (1 − α) J + α P``. The joint solve
    fits the helpers' own observations as data; where a helper is misregistered or its
    kernel wrong, ``J`` compromises between the observations and its residual on the main
    observation rises above the single-frame result's, while the penalty's result ``P``
    (pulled towards deblurred helpers with consistency-checked weights) keeps the main
    frame's data term in charge. With ``config.penalty_tolerance`` ``τ_p`` the joint solve
    is also compared with ``P`` itself (``α = max(α, clip((Δ_JP − τ_p)/ρ_s, 0, 1))``, see
    :class:`SelectConfig`). ``GuardResult.fallback``: ``α``, the share taken from ``P``.
    """
    if not noise_std > 0:
        raise ValidationError(f"select_joint: noise_std must be > 0, got {noise_std}")
    J, Pn, S = (np.asarray(x, np.float32) for x in (joint, penalty, single))
    if not (J.shape == Pn.shape == S.shape):
        raise ValidationError(f"select_joint: joint {J.shape}, penalty {Pn.shape} and single {S.shape} differ")
    excess = residual_excess(J, S, blurred, grid, kernels, noise_std, window_px=config.window_px, data_mask=data_mask)
    alpha = np.clip((excess - config.tolerance) / config.ramp, 0.0, 1.0).astype(np.float32)
    if config.penalty_tolerance is not None:     # the joint solve also against the penalty's result
        d_jp = residual_excess(J, Pn, blurred, grid, kernels, noise_std, window_px=config.window_px,
                               data_mask=data_mask)
        alpha = np.maximum(alpha, np.clip((d_jp - config.penalty_tolerance) / config.ramp, 0.0, 1.0)
                           ).astype(np.float32)
    out, alpha = blend_towards(J, Pn, alpha, config.window_px)
    return GuardResult(image=out, fallback=alpha, fallback_fraction=float(alpha.mean()),
                       excess=excess.astype(np.float32))


@dataclass(frozen=True)
class HelperCheckConfig:
    """Settings of :func:`helper_consistency` and :func:`helper_weights`.

    Attributes
    ----------
    scale : float
        ``c``: excess relative residual ``ρ − 1`` at which a helper's weight halves (3.0,
        assumed: a correct estimate's ``ρ`` reaches about 2 on high-SNR scenes; the
        helpers of losing sessions had 6–130; see the module docs). Settable.
    window_px : float
        σ of the residual energy's Gaussian window, pixels (16).
    min_valid : float
        A tile where the helper's valid pixels cover less than this fraction takes the
        helper's whole-frame ``ρ`` (0.05).
    main_share : bool
        Give the main frame's own estimate the weight the helpers lack (True; False keeps
        the per-tile normalisation of the helper weights alone).
    """

    scale: float = 3.0
    window_px: float = 16.0
    min_valid: float = 0.05
    main_share: bool = True

    def __post_init__(self):
        for name in ("scale", "window_px"):
            if not getattr(self, name) > 0:
                raise ValidationError(f"HelperCheckConfig.{name} must be > 0, got {getattr(self, name)}")
        if not 0 <= self.min_valid < 1:
            raise ValidationError(f"HelperCheckConfig.min_valid must be in [0, 1), got {self.min_valid}")


def tile_means(x: np.ndarray, weight: np.ndarray, grid: TileGrid, min_valid: float) -> np.ndarray:
    """Weighted mean of ``x`` over each tile's core; nan where ``weight`` covers < ``min_valid``."""
    ny, nx = grid.shape
    out = np.full((ny, nx), np.nan)
    for i in range(ny):
        for j in range(nx):
            sl = grid.core(i, j)
            w = weight[sl]
            sw = float(w.sum())
            if sw > 0 and sw >= min_valid * w.size:
                out[i, j] = float((x[sl] * w).sum()) / sw
    return out


def helper_consistency(helper: np.ndarray, valid: np.ndarray, single: np.ndarray, blurred: np.ndarray,
                       grid: TileGrid, kernels, config: HelperCheckConfig = HelperCheckConfig(), *,
                       data_mask: np.ndarray | None = None, single_energy: np.ndarray | None = None,
                       noise_std: float | None = None) -> tuple[np.ndarray, float]:
    """``ρ`` per tile and for the whole frame: how well an aligned helper explains the main data.

    Parameters
    ----------
    helper : (H, W[, C]) float32
        The helper's deblurred estimate warped to the main frame (linear).
    valid : (H, W) bool or float
        Where ``helper`` has data; elsewhere it is completed with ``single``.
    single : (H, W[, C]) float32
        The main frame's single-frame estimate (linear).
    blurred : (H, W[, C]) float32
        The main frame's linear (rectified) observation.
    grid, kernels : the main frame's tile grid and kernels.
    config : HelperCheckConfig
    data_mask : (H, W), optional
        Observed pixels of ``blurred``.
    single_energy : (H, W), optional
        :func:`residual_energy` of ``single`` (computed when not given; pass it to share it
        between helpers).
    noise_std : float, optional
        Noise standard deviation of ``blurred`` (linear): ``ē_single`` is floored at ``σ²``
        (as in :func:`guard`), so that where the single-frame result fits the data more
        closely than the noise (little blur: it is almost the observation itself) a helper
        with its own, independent noise is not judged by a vanishing denominator.

    Returns
    -------
    rho : (ny, nx) float64
        ``ē_helper / max(ē_single, σ²)`` per tile over the helper's valid pixels (the
        whole-frame value where a tile has too few).
    rho_frame : float
        The same over the whole frame (nan when the helper has no valid pixel).
    """
    v = np.asarray(valid, np.float32)
    Hh, S = np.asarray(helper, np.float32), np.asarray(single, np.float32)
    if Hh.shape != S.shape or v.shape != S.shape[:2]:
        raise ValidationError(f"helper_consistency: helper {Hh.shape}, single {S.shape}, valid {v.shape} differ")
    vv = v[..., None] if S.ndim == 3 else v
    filled = vv * Hh + (1 - vv) * S
    w = config.window_px
    e0 = residual_energy(S, blurred, grid, kernels, data_mask=data_mask, window_px=w) if single_energy is None \
        else np.asarray(single_energy, np.float32)
    eh = residual_energy(filled, blurred, grid, kernels, data_mask=data_mask, window_px=w)
    floor = float(noise_std) ** 2 if noise_std is not None and noise_std > 0 else 1e-12
    sv = max(float((e0 * v).sum()), floor * float(v.sum()))
    rho_frame = float((eh * v).sum()) / max(sv, 1e-30) if v.sum() > 0 else float("nan")
    num, den = tile_means(eh, v, grid, config.min_valid), tile_means(e0, v, grid, config.min_valid)
    rho = num / np.maximum(den, floor)
    rho = np.where(np.isfinite(rho), rho, rho_frame if np.isfinite(rho_frame) else 1.0)
    return rho, rho_frame


def consistency_factor(rho, scale: float = 3.0):
    """``q = 1 / (1 + (max(ρ − 1, 0) / c)²)``: a helper's weight factor for its consistency."""
    r = np.maximum(np.asarray(rho, np.float64) - 1.0, 0.0)
    return 1.0 / (1.0 + (r / float(scale)) ** 2)


def helper_weights(helper_mu: list, main_blurriness: np.ndarray, *, main_share: bool = True
                   ) -> tuple[list, np.ndarray | None]:
    """Per-tile helper weights and the main frame's own share (see the module docs).

    Parameters
    ----------
    helper_mu : list of (ny, nx) arrays
        ``q_i / b_i`` (times any alignment confidence) of each helper, ≥ 0.
    main_blurriness : (ny, nx)
        ``b_0``, the main frame's kernel blurriness per tile (pixels, > 0).
    main_share : bool
        Compute ``μ_0`` (else None).

    Returns
    -------
    helper_mu : list of (ny, nx) float64
        Unchanged (as arrays).
    mu_main : (ny, nx) float64 or None
        ``max(0, 1 − Σ_i μ_i b_0) / b_0``; None when it is zero everywhere (the helpers
        carry the full weight) or ``main_share`` is False.
    """
    b0 = np.maximum(np.asarray(main_blurriness, np.float64), 1e-6)
    mus = [np.broadcast_to(np.asarray(m, np.float64), b0.shape).copy() for m in helper_mu]
    if any(np.any(~np.isfinite(m)) or np.any(m < 0) for m in mus):
        raise ValidationError("helper_weights: helper weights must be finite and >= 0")
    if not main_share:
        return mus, None
    total = sum((m * b0 for m in mus), np.zeros_like(b0))
    mu0 = np.maximum(0.0, 1.0 - total) / b0
    return mus, (mu0 if np.any(mu0 > 0) else None)


__all__ = ["GuardConfig", "GuardResult", "HelperCheckConfig", "SelectConfig", "blend_towards", "consistency_factor",
           "guard", "select_joint",
           "helper_consistency", "residual_excess", "tile_means",
           "helper_weights", "residual_energy"]
