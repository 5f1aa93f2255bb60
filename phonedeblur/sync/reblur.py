"""Like-with-like tracking: each feature's patches re-blurred by the other frame's kernel.

A feature tracked between two blurred frames is matched between two *differently*
blurred patches, ``I₀ = L₀ ⊛ k₀`` and ``I₁ = L₁ ⊛ k₁``. Lucas–Kanade then lands where the
two blurs' cross-correlation peaks, which is the difference of the kernels' centroids
only for kernels of the same shape: a hand-shake kernel is uneven (slow parts of the
path weigh more), and at fine scales the match follows its dense parts, which move
with the motion more than the centroid does. Measured on the 8 default
``bench_pipeline.py quality`` sessions (480×320, 30 ms exposures) with the true
calibration: the tracked displacements are 1.3–3.9 % longer than the centroid model
predicts at full resolution and 0.2–1.7 % at half resolution — the focal bias of
issue 15 (``python benchmarks/bench_sync.py centroid``).

Re-blurring removes the mismatch: with ``k₀``, ``k₁`` the gyro-predicted kernels of the
feature in its two frames, each centred on its centroid,

``I₀ ⊛ k₁ = L₀ ⊛ k₀ ⊛ k₁``   and   ``I₁ ⊛ k₀ = L₁ ⊛ k₁ ⊛ k₀``,

the same blur on both sides, so the match is the displacement of the latent points
referred to the kernels' centroids, i.e. the orientations averaged over the rows'
exposures — exactly the sync's measurement model (:mod:`.transfer`, Jia & Evans 2014
eq. 6–9 with the window-mean orientation). The kernels depend on the calibration being
estimated (td, focal, readout, bias, exposure); an error ``ε`` in them leaves a mismatch
of ``k₀ ⊛ k₁'`` against ``k₁ ⊛ k₀'`` of order ``ε`` times the kernels' difference in shape,
so the synchroniser re-tracks at its first estimate and estimates again
(:func:`phonedeblur.sync.offline.synchronise`). This is the "blur-aware" matching of
feature points between blurred images (cf. Jin, Favaro, Cipolla, "Visual tracking in the
presence of motion blur", CVPR 2005, who blur the template by the frame's blur).

Kernel of a feature at pixel ``x`` (row ``v``) of a frame starting at ``t``: the points
``x(τ) = π(K · C·Exp(b·(τ−τ̄))·R(τ)ᵀR̄·Cᵀ · K⁻¹ x)`` for ``τ`` spread over the row's exposure
``[t + v/(H−1)·r + td, … + e]`` (gyro clock, raw IMU track ``R``, ``R̄`` its window mean,
``C = R_cam_imu``), minus their mean, splatted bilinearly with equal weights. Convolution
happens in linear intensity (the response's gamma undone; the blur is linear there).
"""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np

from ..motion import quat_conjugate, quat_multiply, quat_to_matrix
from .config import ReblurConfig, TrackConfig
from .tracks import tracking_image
from .transfer import RawGyroTrack, camera_rotations, project_rays, rotated_rays

__all__ = ["ReblurConfig", "feature_kernel_paths", "reblur_pairs", "splat_kernel"]


def feature_kernel_paths(track: RawGyroTrack, pts: np.ndarray, row_start_ns: np.ndarray, exposure_ns: float,
                         td_ns: float, focal_px: float, bias_rad_s, C, cx: float, cy: float,
                         n_samples: int) -> np.ndarray:
    """Kernel paths (N, M, 2) px of features at ``pts`` (N, 2): offsets over the exposure minus their mean.

    ``row_start_ns`` (N,) is each feature's row start (camera clock); the path samples
    ``τ_j = s + (j + ½)/M · e`` on the gyro clock ``s = row start + td``.
    """
    n, m = pts.shape[0], int(n_samples)
    s = np.asarray(row_start_ns, np.float64) + td_ns
    e = float(exposure_ns)
    tau = s[:, None] + (np.arange(m) + 0.5)[None, :] / m * e          # (N, M)
    q_bar = track.window_mean(s, np.full(n, e))                      # (N, 4)
    q_t = track.at(tau.ravel()).reshape(n, m, 4)
    # raw IMU-frame R(τ)ᵀ R̄ for every sample
    rel = quat_multiply(quat_conjugate(q_t), np.repeat(q_bar[:, None, :], m, axis=1))
    R_raw = quat_to_matrix(rel.reshape(-1, 4))
    dt = ((tau - (s + 0.5 * e)[:, None]) * 1e-9).ravel()
    R_cam = camera_rotations(R_raw, dt, np.asarray(bias_rad_s, np.float64), np.asarray(C, np.float64))
    p0 = np.repeat(pts, m, axis=0)
    x = project_rays(rotated_rays(R_cam, p0, focal_px, cx, cy), focal_px, cx, cy).reshape(n, m, 2)
    d = x - pts[:, None, :]
    return d - d.mean(axis=1, keepdims=True)


def splat_kernel(path: np.ndarray, radius: int) -> np.ndarray:
    """Bilinear splat of path offsets (M, 2) ``(u, v)`` into a ``(2r+1)²`` kernel summing to 1 (centre = offset 0)."""
    size = 2 * radius + 1
    k = np.zeros((size, size), np.float64)
    u = np.clip(path[:, 0] + radius, 0, size - 1.000001)
    v = np.clip(path[:, 1] + radius, 0, size - 1.000001)
    iu, iv = np.floor(u).astype(int), np.floor(v).astype(int)
    fu, fv = u - iu, v - iv
    w = 1.0 / path.shape[0]
    np.add.at(k, (iv, iu), w * (1 - fu) * (1 - fv))
    np.add.at(k, (iv, iu + 1), w * fu * (1 - fv))
    np.add.at(k, (iv + 1, iu), w * (1 - fu) * fv)
    np.add.at(k, (iv + 1, iu + 1), w * fu * fv)
    return k / k.sum()


def _convolve(patch: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    """``patch ⊛ kernel`` (true convolution: cv2.filter2D correlates, so the kernel is flipped)."""
    return cv2.filter2D(patch, cv2.CV_32F, np.ascontiguousarray(kernel[::-1, ::-1]).astype(np.float32),
                        borderType=cv2.BORDER_REPLICATE)


def reblur_pairs(frames, pairs, track: RawGyroTrack, td_ns: float, focal_px: float, readout_ns: float, bias_rad_s,
                 C, cx: float, cy: float, tracking: TrackConfig = TrackConfig(),
                 config: ReblurConfig = ReblurConfig(), exposure_factor: float = 1.0, camera=None) -> list:
    """The pairs with every ``pts1`` re-tracked between the re-blurred patches (``pts0`` kept).

    Parameters
    ----------
    frames : sequence of Frame
        The frames the pairs index (``PairTracks.index0/index1``).
    pairs : list of PairTracks
        Tracks in full-resolution pixels (from :func:`~.tracks.track_frames`).
    td_ns, focal_px, readout_ns, bias_rad_s, C, cx, cy
        The calibration the kernels are rendered with (the current estimate).
    tracking : TrackConfig
        Its ``track_level`` is the pyramid level the patches are compared at (``"auto"``:
        resolved for the frames' width, :meth:`~.config.TrackConfig.level_for`).
    exposure_factor : float
        Multiplies every stated exposure (when the exposure was estimated).
    camera : CameraModel, optional
        When it states a distortion, ``pairs`` are in sensor (distorted) pixels, as the
        patches are: the kernels are rendered at the undistorted positions and rows
        (:func:`~.offline.undistort_pairs`) with the pinhole model, and used unchanged on
        the distorted patches (the distortion's change of the kernel's shape across a
        kernel, a fraction of a percent of its length for the distortions we simulate, is
        neglected).

    Returns
    -------
    list of PairTracks
        Same order; features whose re-track failed, left the gyro span or moved more than
        ``max_shift_px`` are dropped. Frames a pair's windows leave the gyro span are kept
        unchanged.
    """
    from .offline import undistort_pairs

    lvl = tracking.level_for(frames[pairs[0].index0].width) if pairs else 0
    sc = float(2 ** lvl)
    lin = {}

    def image(i):
        if i not in lin:
            g = tracking_image(frames[i].image, lvl).astype(np.float32) / 255.0
            lin[i] = np.power(g, np.float32(config.gamma)) if config.gamma != 1 else g
        return lin[i]

    win = int(config.win_px)
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
    out = []
    for p in pairs:
        if len(p) == 0:
            out.append(p)
            continue
        ideal = p if camera is None or camera.distortion is None else undistort_pairs([p], camera)[0]
        r0, r1 = ideal.row_start_ns(readout_ns)
        e0, e1 = p.exposure0_ns * exposure_factor, p.exposure1_ns * exposure_factor
        if not (track.covers(r0.min() + td_ns, r0.max() + td_ns + e0)
                and track.covers(r1.min() + td_ns, r1.max() + td_ns + e1)):
            out.append(p)
            continue
        # path samples from a first estimate of the blur length
        n_s = 8
        paths = []
        for pts, r, e in ((ideal.pts0, r0, e0), (ideal.pts1, r1, e1)):
            d = feature_kernel_paths(track, pts, r, e, td_ns, focal_px, bias_rad_s, C, cx, cy, 8)
            length = float(np.max(np.sum(np.linalg.norm(np.diff(d, axis=1), axis=2), axis=1))) / sc
            n_s = max(n_s, int(np.ceil(config.samples_per_px * length)) + 1)
            paths.append((pts, r, e))
        ks = [feature_kernel_paths(track, pts, r, e, td_ns, focal_px, bias_rad_s, C, cx, cy, n_s) / sc
              for pts, r, e in paths]
        I0, I1 = image(p.index0), image(p.index1)
        keep = np.zeros(len(p), bool)
        new1 = p.pts1.copy()
        for j in range(len(p)):
            d0, d1 = ks[0][j], ks[1][j]
            rad = int(np.ceil(max(np.abs(d0).max(), np.abs(d1).max()))) + 1
            half = win // 2 + rad + 3
            size = 2 * half + 1
            a = p.pts0[j] / sc
            b = p.pts1[j] / sc
            ca, cb = np.round(a), np.round(b)
            P0 = cv2.getRectSubPix(I0, (size, size), (float(ca[0]), float(ca[1])))
            P1 = cv2.getRectSubPix(I1, (size, size), (float(cb[0]), float(cb[1])))
            Q0 = _convolve(P0, splat_kernel(d1, rad))
            Q1 = _convolve(P1, splat_kernel(d0, rad))
            # to 8-bit display-like range for LK (LK wants uint8); a common affine map keeps the match
            lo, hi = min(Q0.min(), Q1.min()), max(Q0.max(), Q1.max())
            if hi - lo < 1e-6:
                continue
            Q0 = np.round((Q0 - lo) / (hi - lo) * 255.0).astype(np.uint8)
            Q1 = np.round((Q1 - lo) / (hi - lo) * 255.0).astype(np.uint8)
            q0 = (a - ca + half).astype(np.float32).reshape(1, 1, 2)
            q1 = (b - cb + half).astype(np.float32).reshape(1, 1, 2)
            q1n, st, _ = cv2.calcOpticalFlowPyrLK(Q0, Q1, q0, q1.copy(), winSize=(win, win), maxLevel=0,
                                                  criteria=crit, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
            if st is None or st.ravel()[0] != 1:
                continue
            nb = (q1n.reshape(2) - half + cb) * sc
            if np.linalg.norm(nb - p.pts1[j]) > config.max_shift_px:
                continue
            new1[j] = nb
            keep[j] = True
        out.append(replace(p, pts0=p.pts0[keep], pts1=new1[keep]))
    return out
