"""Extended Kalman filter for gyro-camera calibration (Jia & Evans 2014), with filterpy.

State (``STATE_NAMES``, units chosen so that the entries have similar magnitudes)::

    x = [td_ms, focal_px, readout_ms, b_x, b_y, b_z]     (bias in rad/s, IMU frame)

Process model: constant parameters with a small random walk, ``F = I``,
``Q = diag(q)·Δt`` (Δt in s between frames). Measurement per frame pair: the stacked
pixel positions ``z = [u1_1, v1_1, …, u1_N, v1_N]`` of the features tracked into the new
frame, predicted by the rotation-only transfer of :mod:`phonedeblur.sync.transfer`
from their positions in the previous frame at their row times, ``h(x)``; noise
``R = σ²·I``; the update is given to filterpy in compressed form (QR of ``H``,
six rows that carry all the information of the 2N, see :meth:`CalibrationEKF.update`).
The Jacobian ``H = ∂h/∂x`` is analytic in focal and bias
(:func:`~phonedeblur.sync.transfer.transfer_jacobian`) and a forward difference in td and
readout, whose shifted times share one gyro interpolation with the base point.

Gating: a feature whose innovation ``y_k`` (2-vector) has Mahalanobis distance
``y_kᵀ S_k⁻¹ y_k`` above ``gate_chi2`` (χ² with 2 dof; ``S_k`` its 2x2 block of
``H P Hᵀ + R``) is dropped before the update, which then runs on the inliers only.

References
----------
C. Jia, B. L. Evans, "Online camera-gyroscope autocalibration for cell phones",
IEEE Trans. Image Processing 23(12), 2014, sec. III–IV (state, measurement, EKF).
R. Labbe, filterpy, ``filterpy.kalman.ExtendedKalmanFilter``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from ..model import Calibration
from .config import EKFConfig
from .tracks import PairTracks
from .transfer import RawGyroTrack, camera_rotations, project_rays, project_transfer, rotated_rays, transfer_jacobian

log = logging.getLogger(__name__)

STATE_NAMES = ("td_ms", "focal_px", "readout_ms", "bias_x_rad_s", "bias_y_rad_s", "bias_z_rad_s")
#: Forward-difference steps of the Jacobian, per state entry.
_EPS = np.array([0.01, 0.01, 0.01, 1e-5, 1e-5, 1e-5])




@dataclass(frozen=True)
class UpdateInfo:
    """What one EKF update did: features offered, accepted, and the inlier RMS innovation (px)."""

    n_offered: int
    n_accepted: int
    rms_innovation_px: float
    skipped: str = ""


def calibration_from_state(x: np.ndarray, P: np.ndarray | None = None, source: str = "estimated") -> Calibration:
    """Calibration from a state vector (readout clipped at 0); ``std`` from ``P`` if given."""
    x = np.asarray(x, dtype=np.float64).ravel()
    std = {}
    if P is not None:
        s = np.sqrt(np.maximum(np.diag(P), 0.0))
        std = {"td_ns": float(s[0] * 1e6), "focal_px": float(s[1]), "readout_ns": float(s[2] * 1e6),
               "bias_x_rad_s": float(s[3]), "bias_y_rad_s": float(s[4]), "bias_z_rad_s": float(s[5])}
    return Calibration(td_ns=int(round(x[0] * 1e6)), focal_px=float(max(x[1], 1e-6)),
                       readout_ns=int(round(max(x[2], 0.0) * 1e6)), bias_rad_s=x[3:6].copy(),
                       source=source, std=std)


class CalibrationEKF:
    """The calibration filter: ``predict(dt_s)`` then ``update(pair, track)``, frame by frame.

    Parameters
    ----------
    x0 : (6,) initial state (:data:`STATE_NAMES`)
    std0 : (6,) initial one-sigma uncertainty
    R_cam_imu : (3, 3)
    cx, cy : principal point (px), kept fixed
    config : EKFConfig
    """

    def __init__(self, x0, std0, R_cam_imu, cx: float, cy: float, config: EKFConfig = EKFConfig()):
        self.config = config
        self.C = np.asarray(R_cam_imu, dtype=np.float64)
        self.cx, self.cy = float(cx), float(cy)
        self.kf = ExtendedKalmanFilter(dim_x=6, dim_z=2)
        self.kf.x = np.asarray(x0, dtype=np.float64).reshape(6, 1).copy()
        self.kf.P = np.diag(np.asarray(std0, dtype=np.float64) ** 2)
        self.kf.F = np.eye(6)
        self.n_updates = 0
        self.n_accepted = 0
        self.n_offered = 0

    @property
    def x(self) -> np.ndarray:
        return self.kf.x.ravel().copy()

    @property
    def P(self) -> np.ndarray:
        return self.kf.P.copy()

    def predict(self, dt_s: float) -> None:
        """Constant-parameter prediction with random-walk noise over ``dt_s`` seconds."""
        self.kf.Q = np.diag(np.asarray(self.config.q_per_s, dtype=np.float64) * max(dt_s, 0.0))
        self.kf.predict()

    # ------------------------------------------------------------------ measurement model
    def _rel(self, track: RawGyroTrack, pair: PairTracks, td_ms: float, readout_ms: float):
        t0, t1 = pair.row_start_ns(readout_ms * 1e6)
        s0, s1 = t0 + td_ms * 1e6, t1 + td_ms * 1e6
        return track.relative_raw(s0, s1, pair.exposure0_ns, pair.exposure1_ns), (s1 - s0) * 1e-9

    def _h(self, x, R, dt, pts0):
        return project_transfer(R, dt, pts0, x[1], self.cx, self.cy, x[3:6], self.C)

    def measurement(self, x: np.ndarray, pair: PairTracks, track: RawGyroTrack, with_jacobian: bool = True):
        """``h(x)`` as (N, 2) and, if asked, ``H`` as (2N, 6) (rows interleaved u, v per feature).

        The focal and bias columns are analytic (:func:`~phonedeblur.sync.transfer.transfer_jacobian`);
        the td and readout columns are forward differences (steps ``_EPS``), their shifted
        observation times interpolated in the same gyro look-up as the base point.
        """
        x = np.asarray(x, dtype=np.float64).ravel()
        if not with_jacobian:
            R, dt = self._rel(track, pair, x[0], x[2])
            return self._h(x, R, dt, pair.pts0), None
        n = len(pair)
        t0, t1 = pair.row_start_ns(x[2] * 1e6)
        k_eps = _EPS[2] * 1e6 / max(pair.height - 1, 1)       # readout step per row (ns)
        td0, td1 = x[0] * 1e6, (x[0] + _EPS[0]) * 1e6
        s0 = np.concatenate([t0 + td0, t0 + td1, t0 + td0 + pair.pts0[:, 1] * k_eps])
        s1 = np.concatenate([t1 + td0, t1 + td1, t1 + td0 + pair.pts1[:, 1] * k_eps])
        Rall = track.relative_raw(s0, s1, pair.exposure0_ns, pair.exposure1_ns)
        dtall = (s1 - s0) * 1e-9
        R_cam = camera_rotations(Rall, dtall, x[3:6], self.C)
        pts = np.concatenate([pair.pts0, pair.pts0, pair.pts0])
        p = rotated_rays(R_cam, pts, x[1], self.cx, self.cy)
        h = project_rays(p, x[1], self.cx, self.cy)
        h0 = h[:n]
        H = np.empty((n, 2, 6))
        H[:, :, 0] = (h[n:2 * n] - h0) / _EPS[0]
        H[:, :, 2] = (h[2 * n:] - h0) / _EPS[2]
        dh_df, dh_db = transfer_jacobian(R_cam[:n], p[:n], dtall[:n], x[1], self.C)
        H[:, :, 1] = dh_df
        H[:, :, 3:6] = dh_db
        return h0, H.reshape(2 * n, 6)

    def covers(self, pair: PairTracks, track: RawGyroTrack, margin_ms: float = 0.0) -> bool:
        """True if the gyro spans the pair's observation times under the current estimate (± margin)."""
        x = self.x
        t0, t1 = pair.row_start_ns(max(x[2], 0.0) * 1e6 + margin_ms * 1e6)
        return track.covers(t0.min() + (x[0] - margin_ms) * 1e6,
                            t1.max() + pair.exposure1_ns + (x[0] + margin_ms) * 1e6)

    def update(self, pair: PairTracks, track: RawGyroTrack) -> UpdateInfo:
        """One gated EKF update with the features of ``pair`` (call :meth:`predict` first)."""
        cfg = self.config
        n = len(pair)
        if n < cfg.min_features:
            return UpdateInfo(n, 0, float("nan"), "too few features")
        if n > cfg.max_features:
            sel = np.linspace(0, n - 1, cfg.max_features).round().astype(int)
            pair = PairTracks(pair.index0, pair.index1, pair.t0_ns, pair.t1_ns, pair.exposure0_ns,
                              pair.exposure1_ns, pair.height, pair.pts0[sel], pair.pts1[sel])
            n = len(pair)
        x = self.x
        h0, H = self.measurement(x, pair, track)
        y = (pair.pts1 - h0)                           # (N, 2)
        P = self.kf.P
        sig2 = cfg.pixel_sigma_px ** 2
        Hk = H.reshape(n, 2, 6)
        S = np.einsum("nij,jk,nlk->nil", Hk, P, Hk) + sig2 * np.eye(2)[None]
        d2 = np.einsum("ni,nij,nj->n", y, np.linalg.inv(S), y)
        keep = d2 < cfg.gate_chi2
        m = int(keep.sum())
        self.n_offered += n
        if m < cfg.min_features:
            return UpdateInfo(n, m, float("nan"), f"{n - m} of {n} features gated out")
        Hin = Hk[keep].reshape(2 * m, 6)
        yin = y[keep].reshape(2 * m)
        # Measurement compression (exact for the linearised update with R = σ²I): with the
        # thin QR H = Q·T, the 2m rows carry the same information about x as the 6 rows
        # z' = Qᵀ(z − h(x)) + T·x with H' = T and R' = σ²I₆; the rest of z is orthogonal
        # to every state direction. It keeps filterpy's update at 6x6 instead of 2m x 2m.
        Q, T = np.linalg.qr(Hin)
        xc = self.kf.x
        zc = (Q.T @ yin).reshape(6, 1) + T @ xc
        self.kf.update(zc, HJacobian=lambda _x: T, Hx=lambda _x: T @ _x, R=sig2 * np.eye(6))
        self.n_updates += 1
        self.n_accepted += m
        return UpdateInfo(n, m, float(np.sqrt(np.mean(y[keep] ** 2))))


__all__ = ["CalibrationEKF", "EKFConfig", "STATE_NAMES", "UpdateInfo", "calibration_from_state"]
