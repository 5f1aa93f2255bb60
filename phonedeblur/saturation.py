"""Saturated (clipped) pixels: find them and keep them out of the deconvolution's data term.

A sensor clips: the observation is ``B = min(k ⊛ L + n, 1)`` in linear intensity, so
where ``k ⊛ L`` exceeds the white level the pixel says only ``k ⊛ L ≥ 1``, not its value.
Treating such a pixel as linear data (``k ⊛ L = 1``) makes the latent explain too little
light there: the solver removes energy from the highlight's blur footprint and pays for it
with dark rings and ripples around it (the halos of lamps and windows in deblurred phone
frames). Whyte, Sivic & Zisserman ("Deblurring shaken and partially saturated images",
IJCV 2014) model the clipping in the likelihood; Cho, Wang & Lee ("Handling outliers in
non-blind image deconvolution", ICCV 2011) classify such pixels as outliers and drop them
from the data term. We take the second, simplest form, which the deconvolution already
supports: a per-pixel data weight ``M`` in ``λ/2 ‖M ⊙ (k ⊛ I − B)‖²``
(:func:`phonedeblur.deconv.deconvolve`'s ``data_mask``). Pixels with ``M = 0`` are
completed by the solver's majorise–minimise step like the unobserved band outside the
frame, so the latent under a clipped area is free to exceed 1 as far as the unclipped
blur tails around it (which *are* linear data) require.

Which pixels: those at or above ``threshold`` (linear, any channel, default 0.98 ≈ display
250/255 at γ 2.2: a pixel one or two codes below white is already compressed by the tone
curve and JPEG ringing of real phones), grown by ``grow_px`` (a small dilation: demosaicing
and JPEG spread the clipping's non-linearity to neighbours). The weight is 0 on them and 1
elsewhere. Growing by the whole kernel footprint (every pixel whose blur footprint touches
a clipped one) would discard the unclipped streak tails the latent's highlight is
recovered from: measured −5.9 dB (``benchmarks/bench_robust.py saturation``, docs/deconvolution.md).

The completion of a large masked area converges slowly (the majorise–minimise step is
one per alternation): with the default 8 alternations a masked window or lamp streak comes
out striped at the kernel's period. :func:`saturated_config` therefore raises the
alternations per β to ``SaturationConfig.inner_iters`` (16) when a frame has clipped
pixels. Measured (``benchmarks/bench_robust.py saturation``: 4 scenes × 8 motions of
20–60 px, 256 px grey, point lights 2–8× and windows 1.5–3× white; the 22 cases with ≥ 2 %
clipped), PSNR within 30 px of the highlights against the same scene observed without
clipping: clipped pixels as data −6.4 dB, excluded with the default 8 alternations −6.7 dB,
excluded with 16: +2.1 dB (worst −1.4 dB; 19/22 within 1 dB), halo-ring error ×0.89 of the
unclipped one's (as data ×2.4). The unclipped scene solved with 16 alternations too is
+4.7 dB, so part of the gain is convergence, not the exclusion. The solve costs ≈ 14× on
such frames only (docs/deconvolution.md).

All images are linear intensity (``GammaResponse.to_linear``), white level 1.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from .deconv.config import DeconvConfig
from .errors import ValidationError


@dataclass(frozen=True)
class SaturationConfig:
    """How clipped pixels are found (:func:`saturation_weight`).

    Attributes
    ----------
    threshold : float
        Linear intensity at or above which a pixel (any channel) counts as clipped, in
        (0, 1]. 0.98 is display code ≈ 250 at γ = 2.2 (an assumed white level of 1.0: the
        frame's own maximum is not read, a dark frame has no clipped pixel).
    grow_px : int
        Dilation radius (px, square structuring element) applied to the clipped set.
    min_fraction : float
        Below this fraction of clipped pixels the weight is None (nothing excluded, the
        solve not slowed; isolated hot pixels and specks stay data). 0.3 %: the main frames
        of the 8 default ``bench_pipeline.py quality`` sessions have ≤ 0.11 % clipped, so
        they take the unchanged path.
    inner_iters : int
        Alternations per β of a solve with clipped pixels excluded (:func:`saturated_config`).
    per_tile : bool
        The pipeline gives ``inner_iters`` only to the tiles whose solve region holds an
        excluded pixel (:func:`phonedeblur.deconv.deconvolve_tiles`' ``hole_config``);
        the other tiles of the frame keep the unsaturated settings, as in a frame without
        clipping. False: every tile of a frame with clipped pixels (the behaviour before).
        Measured in docs/speed.md, *Saturated tiles only*.
    helpers : bool
        The pipeline's helper frames take the saturated alternations too (True: the
        behaviour before); False (default): their clipped pixels are still excluded but
        they are solved with the plain settings (the helper frames' deconvolution is
        deliberately short, ``PipelineConfig.helper_deconv``). Measured in docs/speed.md,
        *Helpers*: on 6 sessions with clipping in every tile the final image +0.26 to
        +3.2 dB at ×0.6 the CPU time, on two with a few clipped tiles −0.05 / −0.07 dB.
    warm_inner_iters : int or None
        Alternations per β of the saturated tiles in a warm-started (multi-frame) solve,
        which starts from the single-frame estimate that already took ``inner_iters``
        (``DeconvConfig.warm_inner_iters``); None: ``inner_iters`` (the behaviour before).
        4 (chosen on the 960×540 20 px case among 16, 8, 4, 1), on 6 standard sessions
        brightened ×1.6 (clipping in every tile) and the 1080p case brightened alike: final
        image −0.001…+0.354 dB (mean +0.078), CPU time ×0.71–0.90; 1 swung −1.0…+1.2 dB.
        Measured in docs/speed.md, *Warm-started saturated tiles*.
    depth : float
        Clipped pixels farther than ``depth`` × the kernel radius from every unclipped pixel
        stay data (:func:`saturation_weight`). 2 measured as good as no limit on the
        benchmark (1: worst case −2.5 dB instead of −1.4 dB) and keeps an overexposed sky white.
    """

    threshold: float = 0.98
    grow_px: int = 1
    min_fraction: float = 3e-3
    inner_iters: int = 16
    depth: float = 2.0
    per_tile: bool = True
    helpers: bool = False
    warm_inner_iters: int | None = 4

    def __post_init__(self):
        if not 0.0 < self.threshold <= 1.0:
            raise ValidationError(f"SaturationConfig.threshold must be in (0, 1], got {self.threshold}")
        if self.grow_px < 0:
            raise ValidationError(f"SaturationConfig.grow_px must be >= 0, got {self.grow_px}")
        if not 0.0 <= self.min_fraction < 1.0:
            raise ValidationError(f"SaturationConfig.min_fraction must be in [0, 1), got {self.min_fraction}")
        if not self.depth > 0:
            raise ValidationError(f"SaturationConfig.depth must be > 0, got {self.depth}")
        if self.inner_iters < 1:
            raise ValidationError(f"SaturationConfig.inner_iters must be >= 1, got {self.inner_iters}")
        if self.warm_inner_iters is not None and self.warm_inner_iters < 1:
            raise ValidationError(f"SaturationConfig.warm_inner_iters must be >= 1 or None, got {self.warm_inner_iters}")


def clipped_pixels(linear: np.ndarray, threshold: float = SaturationConfig.threshold) -> np.ndarray:
    """Boolean ``(H, W)``: some channel of ``linear`` is at or above ``threshold``."""
    img = np.asarray(linear)
    if img.ndim not in (2, 3):
        raise ValidationError(f"clipped_pixels needs an (H, W[, C]) image, got shape {img.shape}")
    hit = img >= np.float32(threshold)
    return hit.any(axis=2) if hit.ndim == 3 else hit


def saturation_weight(linear: np.ndarray, config: SaturationConfig = SaturationConfig(), *,
                      kernel_radius_px: float | None = None) -> np.ndarray | None:
    """Data weight ``(H, W)`` float32: 0 on clipped pixels (grown by ``config.grow_px``) that
    lie within ``config.depth * kernel_radius_px`` of an unclipped pixel, 1 elsewhere; None
    when fewer than ``config.min_fraction`` of the pixels are clipped.

    Clipped pixels deeper inside a clipped area than that stay data (target: white): no
    unclipped observation constrains the latent there, and with nothing in the data term a
    large clipped area (an overexposed sky) is left to the prior alone and comes out at
    arbitrary levels (measured: a frame with 74 % clipped deblurred to a mean of 0.40 with
    values down to −3.6 inside the clipped area when all of it was excluded).
    ``kernel_radius_px`` None excludes every clipped pixel.
    """
    hit = clipped_pixels(linear, config.threshold)
    if hit.mean() < config.min_fraction:
        return None
    m = hit.astype(np.uint8)
    if config.grow_px > 0:
        g = 2 * int(config.grow_px) + 1
        m = cv2.dilate(m, np.ones((g, g), np.uint8))
    if kernel_radius_px is not None:
        # distance of each clipped pixel to the nearest unclipped one (L2, px)
        depth = cv2.distanceTransform(m, cv2.DIST_L2, 5)
        m = m * (depth <= max(1.0, config.depth * float(kernel_radius_px)))
    w = (1 - m).astype(np.float32)
    if w.max() <= 0:
        raise ValidationError("saturation_weight: every pixel is clipped; there is no linear data to deblur")
    return w


def kernel_radius(kernels) -> float:
    """Largest half-extent (px) of a kernel or of a nested list of kernels."""
    if isinstance(kernels, np.ndarray):
        return float(max(kernels.shape[0], kernels.shape[1]) // 2)
    return max(kernel_radius(k) for k in kernels)


def combine_weights(*weights) -> np.ndarray | None:
    """Product of data weights (None entries mean "all observed"); None if all are None."""
    out = None
    for w in weights:
        if w is None:
            continue
        w = np.asarray(w, dtype=np.float32)
        out = w.copy() if out is None else out * w
    return out


def saturated_config(config: DeconvConfig, saturation: SaturationConfig = SaturationConfig()) -> DeconvConfig:
    """``config`` with at least ``saturation.inner_iters`` alternations per β (for a solve
    whose data weight excludes clipped pixels; the momentum is then capped at 1 by the solver
    at repeated β; a warm-started solve ``saturation.warm_inner_iters``), each with the
    majorise–minimise I-step (``i_step="mm"``, also at the
    image border: three conjugate-gradient steps per I-step with one alternation per β
    instead lost 7.5 dB near the highlights of ``benchmarks/bench_robust.py saturation``,
    docs/speed.md)."""
    return replace(config, inner_iters=max(int(config.inner_iters), int(saturation.inner_iters)),
                   i_step="mm", border_i_step="mm", warm_inner_iters=saturation.warm_inner_iters)


def deconvolve_saturated(blurred: np.ndarray, kernel: np.ndarray, config: DeconvConfig = DeconvConfig(), *,
                         saturation: SaturationConfig = SaturationConfig(), data_mask=None, **kwargs) -> np.ndarray:
    """:func:`phonedeblur.deconv.deconvolve` with clipped pixels kept out of the data term.

    The data weight is ``data_mask`` (if any) times :func:`saturation_weight` of ``blurred``
    (clipped pixels up to the kernel's radius from unclipped ones);
    with no clipped pixels this is exactly ``deconvolve(blurred, kernel, config, ...)``.
    Other keyword arguments go to ``deconvolve``.
    """
    from .deconv import deconvolve

    w = saturation_weight(blurred, saturation, kernel_radius_px=kernel_radius(np.asarray(kernel)))
    if w is None:
        return deconvolve(blurred, kernel, config, data_mask=data_mask, **kwargs)
    return deconvolve(blurred, kernel, saturated_config(config, saturation),
                      data_mask=combine_weights(data_mask, w), **kwargs)


def footprint_weight(linear: np.ndarray, kernel: np.ndarray, config: SaturationConfig = SaturationConfig()) -> np.ndarray | None:
    """The alternative the module docstring measures: 0 on every pixel whose blur footprint
    (the kernel's support, ``k > 0.1 max k``) touches a clipped one. Kept for the benchmark."""
    hit = clipped_pixels(linear, config.threshold)
    if hit.mean() < config.min_fraction:
        return None
    k = np.asarray(kernel, dtype=np.float32)
    se = (k > 0.1 * k.max()).astype(np.uint8)
    m = cv2.dilate(hit.astype(np.uint8), se)
    return (1 - m).astype(np.float32)


__all__ = ["SaturationConfig", "clipped_pixels", "combine_weights", "deconvolve_saturated", "footprint_weight",
           "kernel_radius", "saturated_config", "saturation_weight"]
