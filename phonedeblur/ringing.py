"""A no-reference ringing measure: high-pass energy on the flat patches of the input.

Deconvolution with a wrong kernel, or with too little regularisation, "amplifies structure
that is not there": flat areas (walls, sky, a table top) get ripples, banding and blotchy
noise. Where the *input* is flat no real detail is hidden (blur does not remove a flat
area's content), so any high-pass energy the output adds there is an artefact. Measure::

    hp(I)   = I − G_σ ⋆ I                         (grey, display domain [0, 1], σ = 2 px)
    flat    = patches (``patch_px`` squares) of the input whose gradient energy
              mean |∇ G_1 ⋆ B|² is in the lowest ``flat_quantile`` of all patches
    ratio   = sqrt( mean_flat hp(out)² / mean_flat hp(in)² )

1 means the output is no busier than the input on its flat patches; the issue's target for
the real recordings is ≤ 1.2. The input's own high-pass energy there is its noise (and JPEG
artefacts), so a deconvolution that only amplifies the noise also raises the ratio. Images
are display-referred (uint8 or float in [0, 1]), the same size; colour is averaged to grey.

A residual-based guard against ringing (issue 16, item 4)
---------------------------------------------------------
:func:`ringing_guard` takes the deconvolution's estimate ``I`` and a *safer* one ``S`` of the
same frame (more regularised: the data weight λ × ``lam_factor``, so less sharpening, less
ringing, less amplified noise) and keeps ``I`` only where its extra sharpening is needed to
explain the observation. With the local data-residual energies ``e_I, e_S``
(:func:`phonedeblur.guard.residual_energy`, forward model ``k ⊛ · − B`` with the frame's
own kernels, Gaussian window ``window_px``) and the noise floor ``σ²``::

    Δ(x) = (e_S(x) − e_I(x)) / max(e_I(x), σ²)        how much worse S explains the data
    α(x) = G ⋆ clip(1 − (Δ(x) − τ)/ρ, 0, 1)            weight of S (1: take S)
    out  = (1 − α) · I + α · S

Where the input is flat, both explain it equally (``Δ ≈ 0``): ``S`` is taken, and the
ripples and blotchy noise that deconvolution adds there go. Where the kernel is wrong, the
sharper estimate's extra structure does not fit the data better than the safe one (it is
structure that is not there): ``S`` again. Where real detail was recovered, ``I``
reproduces the observation clearly better than ``S`` (``Δ > τ + ρ``) and is kept.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .errors import ValidationError
from .guard import blend_towards, residual_energy, residual_excess


@dataclass(frozen=True)
class RingingReport:
    """Result of :func:`flat_ringing_ratio`.

    Attributes
    ----------
    ratio : float
        RMS high-pass of the output over that of the input, on the flat patches.
    n_patches : int
        Flat patches used.
    rms_input, rms_output : float
        The two RMS high-pass values (display units, [0, 1] scale).
    flat_mask : (H, W) bool
        The pixels of the flat patches.
    """

    ratio: float
    n_patches: int
    rms_input: float
    rms_output: float
    flat_mask: np.ndarray


def _grey(img: np.ndarray) -> np.ndarray:
    a = np.asarray(img)
    a = a.astype(np.float32) / (255.0 if a.dtype == np.uint8 else 1.0)
    return a.mean(axis=2) if a.ndim == 3 else a


def flat_ringing_ratio(input_image: np.ndarray, output_image: np.ndarray, *, patch_px: int = 16,
                       flat_quantile: float = 0.25, sigma_px: float = 2.0, border_px: int = 16) -> RingingReport:
    """Flat-region ringing ratio of ``output_image`` against ``input_image`` (module docstring).

    ``border_px`` is left out on every side (the deconvolution's boundary is not what is
    measured); patches are laid on a grid from there.
    """
    a, b = _grey(input_image), _grey(output_image)
    if a.shape != b.shape or a.ndim != 2:
        raise ValidationError(f"flat_ringing_ratio: images differ in size: {np.shape(input_image)} vs {np.shape(output_image)}")
    if not 0 < flat_quantile <= 1 or patch_px < 4:
        raise ValidationError(f"flat_ringing_ratio: flat_quantile in (0, 1] and patch_px >= 4, got {flat_quantile}, {patch_px}")
    H, W = a.shape
    ny, nx = (H - 2 * border_px) // patch_px, (W - 2 * border_px) // patch_px
    if ny < 2 or nx < 2:
        raise ValidationError(f"flat_ringing_ratio: image {a.shape} too small for {patch_px} px patches")
    s = cv2.GaussianBlur(a, (0, 0), 1.0)
    g = cv2.Sobel(s, cv2.CV_32F, 1, 0, ksize=3) ** 2 + cv2.Sobel(s, cv2.CV_32F, 0, 1, ksize=3) ** 2
    hp_a = a - cv2.GaussianBlur(a, (0, 0), sigma_px)
    hp_b = b - cv2.GaussianBlur(b, (0, 0), sigma_px)

    def blocks(x):
        x = x[border_px:border_px + ny * patch_px, border_px:border_px + nx * patch_px]
        return x.reshape(ny, patch_px, nx, patch_px).mean(axis=(1, 3))

    ge = blocks(g)
    flat = ge <= np.quantile(ge, flat_quantile)
    ea, eb = blocks(hp_a ** 2)[flat].mean(), blocks(hp_b ** 2)[flat].mean()
    mask = np.zeros((H, W), bool)
    mask[border_px:border_px + ny * patch_px, border_px:border_px + nx * patch_px] = np.kron(
        flat, np.ones((patch_px, patch_px), bool))
    ratio = float(np.sqrt(eb / ea)) if ea > 0 else float("inf") if eb > 0 else 1.0
    return RingingReport(ratio=ratio, n_patches=int(flat.sum()), rms_input=float(np.sqrt(ea)),
                         rms_output=float(np.sqrt(eb)), flat_mask=mask)


@dataclass(frozen=True)
class RingingGuardConfig:
    """Settings of :func:`ringing_guard` (see the module docstring).

    Attributes
    ----------
    lam_factor : float
        The safe estimate's data weight relative to the estimate's (0.25: two octaves more
        regularisation, assumed).
    tolerance : float
        ``τ``: relative residual excess of the safe estimate still taken in full (0.05).
    ramp : float
        ``ρ``: from ``τ`` to ``τ + ρ`` the weight of the safe estimate falls from 1 to 0 (0.25).
    window_px : float
        σ of the residual's Gaussian window and of the weight's smoothing (8 px).
    """

    lam_factor: float = 0.25
    tolerance: float = 0.05
    ramp: float = 0.25
    window_px: float = 8.0

    def __post_init__(self):
        if not 0 < self.lam_factor < 1:
            raise ValidationError(f"RingingGuardConfig.lam_factor must be in (0, 1), got {self.lam_factor}")
        if not (self.ramp > 0 and self.window_px > 0 and np.isfinite(self.tolerance)):
            raise ValidationError(f"RingingGuardConfig: ramp and window_px must be > 0, tolerance finite "
                                  f"(got {self.ramp}, {self.window_px}, {self.tolerance})")


@dataclass(frozen=True)
class RingingGuardResult:
    """Result of :func:`ringing_guard`.

    Attributes
    ----------
    image : (H, W[, C]) float32
        The blend, linear.
    safe_weight : (H, W) float32
        ``α``: the weight given to the safe estimate.
    safe_fraction : float
        Mean of ``α``.
    excess : (H, W) float32
        ``Δ``.
    """

    image: np.ndarray
    safe_weight: np.ndarray
    safe_fraction: float
    excess: np.ndarray


def ringing_guard(estimate: np.ndarray, safe: np.ndarray, blurred: np.ndarray, grid, kernels, noise_std: float,
                  config: RingingGuardConfig = RingingGuardConfig(), *,
                  data_mask: np.ndarray | None = None) -> RingingGuardResult:
    """Blend ``estimate`` towards ``safe`` where its extra sharpening does not explain the data.

    Parameters
    ----------
    estimate, safe : (H, W[, C]) float32
        Latent estimates of one frame (linear): the deconvolution's and a more regularised one.
    blurred : (H, W[, C]) float32
        The linear observation both were solved from.
    grid, kernels : the frame's tile grid and kernels (the forward model).
    noise_std : float
        Noise std of ``blurred`` (linear), > 0: the floor of the residual the excess is relative to.
    config : RingingGuardConfig
    data_mask : (H, W), optional
        Observed pixels of ``blurred``.
    """
    if not noise_std > 0:
        raise ValidationError(f"ringing_guard: noise_std must be > 0, got {noise_std}")
    Ie = np.asarray(estimate, np.float32)
    Sf = np.asarray(safe, np.float32)
    if Ie.shape != Sf.shape:
        raise ValidationError(f"ringing_guard: estimate {Ie.shape} and safe {Sf.shape} differ")
    excess = residual_excess(Sf, Ie, blurred, grid, kernels, noise_std, window_px=config.window_px,
                             data_mask=data_mask)
    alpha = np.clip(1.0 - (excess - config.tolerance) / config.ramp, 0.0, 1.0).astype(np.float32)
    out, alpha = blend_towards(Ie, Sf, alpha, config.window_px)
    return RingingGuardResult(image=out, safe_weight=alpha, safe_fraction=float(alpha.mean()),
                              excess=excess.astype(np.float32))


__all__ = ["RingingGuardConfig", "RingingGuardResult", "RingingReport", "flat_ringing_ratio", "ringing_guard"]
