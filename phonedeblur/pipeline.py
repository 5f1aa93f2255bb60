"""The deblurring pipeline: session + main frame → deblurred image and a result record.

First end-to-end version: one blur kernel for the whole frame, rendered from the gyro at
the image centre with the session's calibration, and a Wiener deconvolution in linear
intensity. Later stages (per-tile kernels, hyper-Laplacian deconvolution, rolling-shutter
rectification, helper frames) replace its parts.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .errors import ValidationError
from .model import Session
from .motion import orientation_track, rotation_homography
from .response import GammaResponse


@dataclass(frozen=True)
class PipelineConfig:
    """Pipeline settings. ``gamma``: camera response; ``snr``: Wiener signal-to-noise ratio."""

    gamma: float = 2.2
    snr: float = 100.0


@dataclass
class DeblurResult:
    """A deblurred frame and how it was made."""

    image: np.ndarray
    frame_index: int
    sequence: int
    kernel: np.ndarray
    timings_s: dict = field(default_factory=dict)


def centre_kernel(session: Session, index: int, *, substep_px: float = 0.25) -> np.ndarray:
    """Blur kernel at the image centre of frame ``index``, rendered from the gyro (sum 1)."""
    f = session.frames[index]
    cal = session.calibration
    track = orientation_track(session.gyro, cal, session.device.R_cam_imu)
    K = session.camera_for(cal).K
    v = (f.height - 1) / 2
    t0 = f.row_start_ns(v, cal.readout_ns)
    t_ref = f.mid_exposure_ns(cal.readout_ns)
    n = 400
    t = t0 + np.linspace(0, f.exposure_ns, n)
    H = rotation_homography(K, track.relative(np.full(n, t_ref), t))
    p = np.array([(f.width - 1) / 2, v, 1.0])
    x = H @ p
    xy = x[:, :2] / x[:, 2:]
    off = xy - p[:2]
    r = int(np.ceil(np.abs(off).max())) + 2
    k = np.zeros((2 * r + 1, 2 * r + 1))
    for (dx, dy) in off:
        ix, iy = int(np.floor(dx)), int(np.floor(dy))
        fx, fy = dx - ix, dy - iy
        for (ox, oy, w) in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
            k[r + iy + oy, r + ix + ox] += w
    return k / k.sum()


def wiener(image: np.ndarray, kernel: np.ndarray, snr: float) -> np.ndarray:
    """Wiener deconvolution of a linear (H, W) image with edge-replicated padding."""
    pad = kernel.shape[0]
    big = np.pad(image, pad, mode="edge")
    kh, kw = kernel.shape
    kp = np.zeros_like(big)
    kp[:kh, :kw] = kernel
    kp = np.roll(kp, (-(kh // 2), -(kw // 2)), axis=(0, 1))
    Kf = np.fft.rfft2(kp)
    out = np.fft.irfft2(np.fft.rfft2(big) * np.conj(Kf) / (np.abs(Kf) ** 2 + 1.0 / snr), s=big.shape)
    return out[pad:-pad, pad:-pad]


def deblur_frame(session: Session, index: int, config: PipelineConfig = PipelineConfig()) -> DeblurResult:
    """Deblur frame ``index`` of ``session``; returns a display-referred uint8 image."""
    if not 0 <= index < len(session.frames):
        raise ValidationError(f"frame index {index} out of range (0..{len(session.frames) - 1})")
    t = time.perf_counter()
    f = session.frames[index]
    k = centre_kernel(session, index)
    t_kernel = time.perf_counter()
    resp = GammaResponse(config.gamma)
    lin = resp.to_linear(f.image)
    chans = lin[..., None] if lin.ndim == 2 else lin
    out = np.stack([wiener(chans[..., c], k, config.snr) for c in range(chans.shape[2])], axis=-1)
    out = out[..., 0] if lin.ndim == 2 else out
    img = resp.to_display_u8(out)
    t_end = time.perf_counter()
    return DeblurResult(img, index, f.sequence, k, {"kernels": t_kernel - t, "deconvolution": t_end - t_kernel})
