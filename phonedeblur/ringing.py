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
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .errors import ValidationError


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


__all__ = ["RingingReport", "flat_ringing_ratio"]
