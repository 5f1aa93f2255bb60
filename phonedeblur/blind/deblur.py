"""Blind deblurring of one frame: MDF estimation, then the final non-blind deconvolution.

:func:`deblur_image_blind` works on pixels and timing alone; :func:`deblur_frame_blind`
takes a session's frame (no gyro needed) and names every value it had to assume.
The final latent is the project's hyper-Laplacian deconvolution
(:func:`phonedeblur.deconv.deconvolve_tiles`) in linear colour, with one tile row per
block and the kernels of the estimated MDFs (efficient filter flow), referred to the centre
block's mean pose; the kernels carry each block's rolling-shutter offset, so the latent
comes out rectified.

Long work reports to and is cancelled through one :class:`~phonedeblur.job.Job`
(``job=``): stages ``ego_motion`` (the MDF estimation, progress ``"blind MDF"`` per
alternation) and ``latent`` (the final deconvolution, progress ``"tiles"``); a cancel
raises :class:`~phonedeblur.errors.Cancelled`, as everywhere in the package.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ..deconv import deconvolve_tiles, estimate_noise_std
from ..errors import ValidationError
from ..job import Job, as_job
from ..model import Session
from ..response import GammaResponse
from .estimate import BlindConfig, BlindEstimate, estimate_mdf
from .mdf import MDF, tile_grid_for, tile_kernels

__all__ = ["BlindResult", "deblur_frame_blind", "deblur_image_blind", "final_latent"]


@dataclass
class BlindResult:
    """A blind deblurring result.

    Attributes
    ----------
    image : (H, W[, 3]) uint8
        Display-referred deblurred image.
    latent : (H, W[, 3]) float32
        The linear latent estimate.
    mdf : MDF
        The per-block MDFs (reference: the centre block's mean pose, ``reference_rad``).
    kernels : list of lists of kernels, grid : TileGrid
        The final deconvolution's tiles and kernels.
    timings_s : dict
        ``ego_motion`` (MDF estimation), ``latent`` (final deconvolution), ``total``.
    assumed : dict
        Every value not read from the data, with where it came from.
    """

    image: np.ndarray
    latent: np.ndarray
    mdf: MDF
    kernels: list
    grid: object
    reference_rad: np.ndarray
    timings_s: dict = field(default_factory=dict)
    assumed: dict = field(default_factory=dict)
    noise_std: float = float("nan")


def final_latent(lin: np.ndarray, mdf: MDF, config: BlindConfig, *, lam: float | None = None,
                 noise_std: float | None = None, job: Job | None = None) -> tuple[np.ndarray, list, object, np.ndarray]:
    """Non-blind deconvolution with an MDF's kernels: ``(latent, kernels, grid, reference_rad)``
    (``job``: progress and cancel per tile)."""
    H, W = lin.shape[:2]
    centre = mdf.block_of_row((H - 1) / 2)
    ref = mdf.mean_pose(centre)
    n_cols = int(np.clip(round(W / config.final_cols_px), 1, 16))
    grid = tile_grid_for(mdf, n_cols, overlap_px=config.tile_overlap_px)
    kern = tile_kernels(mdf, grid, shift_rad=ref)
    if noise_std is None:
        noise_std = estimate_noise_std(lin)
    if lam is None:
        lam = 3.0 / max(noise_std, 1e-4)
    cfg = config.final_deconv if config.final_deconv.lam is not None else replace(config.final_deconv, lam=lam)
    out = deconvolve_tiles(lin, grid, kern, cfg, noise_std=noise_std, job=job)
    return out, kern, grid, ref


def deblur_image_blind(image: np.ndarray, K: np.ndarray, exposure_ns: int, readout_ns: int,
                       config: BlindConfig = BlindConfig(), *, jpeg_quality: int | None = None,
                       initial: MDF | None = None, job: Job | None = None) -> BlindResult:
    """Deblur a display-referred image blind (no gyro): seed 000's rolling-shutter method.

    Parameters
    ----------
    image : (H, W[, 3]) uint8/uint16
    K : (3, 3) intrinsics, pixels
    exposure_ns, readout_ns : int
    config : BlindConfig
    jpeg_quality : int, optional
        Sets the final λ by the pipeline's rule (:func:`phonedeblur.pipeline.lambda_per_noise_for`)
        unless ``config.final_lambda_per_noise`` is given.
    initial : MDF, optional
        Refine this MDF instead of starting blind (:func:`~phonedeblur.blind.estimate.refine_mdf`).
    job : Job, optional
        Progress and cancel (module docstring); its stage times are also added to the
        caller's ``job.timings_s``.

    Raises
    ------
    Cancelled
        The job was cancelled.
    """
    from ..pipeline import lambda_per_noise_for

    job = as_job(job).child()
    with job.stage("total"):
        with job.stage("ego_motion"):
            resp = GammaResponse(config.gamma)
            lin = resp.to_linear(np.asarray(image))
            est: BlindEstimate = estimate_mdf(lin, K, exposure_ns, readout_ns, config, initial=initial, job=job)
        with job.stage("latent"):
            noise = estimate_noise_std(lin)
            coef = config.final_lambda_per_noise
            if coef is None:
                coef = lambda_per_noise_for(jpeg_quality)
            latent, kern, grid, ref = final_latent(lin, est.mdf, config, lam=coef / max(noise, 1e-4),
                                                   noise_std=noise, job=job)
    return BlindResult(image=resp.to_display_u8(latent), latent=latent, mdf=est.mdf, kernels=kern, grid=grid,
                       reference_rad=ref, timings_s=dict(job.timings_s), noise_std=float(noise))


def deblur_frame_blind(session: Session, index: int | None = None, config: BlindConfig = BlindConfig(), *,
                       focal_px: float | None = None, readout_ns: int | None = None, initial: MDF | None = None,
                       job: Job | None = None) -> BlindResult:
    """Deblur frame ``index`` (default: the middle one) of a session without its gyro.

    The focal length is ``focal_px`` if given, else the session calibration's (nominal
    unless a sync or the recorder measured it); the readout time is ``readout_ns`` if
    given, else the frame's own, else the session calibration's. Both are reported in
    :attr:`BlindResult.assumed` with their source, as is the camera response. ``job``:
    progress and cancel (:class:`~phonedeblur.errors.Cancelled`), module docstring.
    """
    n = len(session.frames)
    if n == 0:
        raise ValidationError("the session has no frames")
    if index is None:
        index = n // 2
    if not -n <= index < n:
        raise ValidationError(f"frame index {index} out of range (0..{n - 1})")
    f = session.frames[index % n]
    cal = session.calibration
    assumed = {"gamma": f"{config.gamma} (assumed camera response)"}
    if focal_px is None:
        focal_px = cal.focal_px
        assumed["focal_px"] = f"{focal_px:.1f} (session calibration, source {cal.source})"
    else:
        assumed["focal_px"] = f"{focal_px:.1f} (given)"
    if readout_ns is None:
        if f.readout_ns > 0:
            readout_ns = f.readout_ns
            assumed["readout_ms"] = f"{readout_ns / 1e6:.3f} (the frame's metadata)"
        else:
            readout_ns = cal.readout_ns
            assumed["readout_ms"] = f"{readout_ns / 1e6:.3f} (session calibration, source {cal.source})"
    else:
        assumed["readout_ms"] = f"{readout_ns / 1e6:.3f} (given)"
    assumed["max_blur_px"] = f"{config.max_blur_px} (pose box, BlindConfig)"
    K = session.camera.with_focal(focal_px).K
    r = deblur_image_blind(f.image, K, f.exposure_ns, readout_ns, config, jpeg_quality=f.jpeg_quality,
                           initial=initial, job=job)
    r.assumed = assumed
    return r
