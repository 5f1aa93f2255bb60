"""Rotation-only feature transfer between frames at per-row times (the sync measurement model).

A feature seen at pixel ``x0`` (row ``v0``) of frame ``i`` and at ``x1`` (row ``v1``) of
frame ``j`` is predicted, for a purely rotating camera (DESIGN.md), at

``x1 ≈ π( K · R_rel · K⁻¹ · x0 )``,   ``R_rel = R(t1)ᵀ R(t0)``,

with ``t0 = t_i + v0/(H-1)·r`` and ``t1 = t_j + v1/(H-1)·r`` the row start times on the
camera clock, ``r`` the readout time, and each orientation the average over that row's
exposure ``[t + td, t + td + e]`` on the gyro clock (a blurred feature is tracked at
its blur centroid; see :meth:`RawGyroTrack.window_mean`). This is the measurement of Jia & Evans (2014), eq. (6)–(9),
with the observed row standing in for the unknown row of the prediction (a standard
approximation: the row moves by a few pixels, i.e. microseconds).

The gyro is integrated once, raw (no bias), in the IMU frame (:class:`RawGyroTrack`); a
bias ``b`` (IMU frame) changes a relative rotation over ``Δt = s1 - s0`` to
``Exp(b·Δt) · R_rel_raw`` to first order (the error is of order ``|b|·Δt·θ``, below
1e-5 rad for frame pairs), so the estimator never re-integrates. Camera-frame relative
rotations are ``C R_rel_imu Cᵀ`` with ``C = R_cam_imu``.

References
----------
C. Jia, B. L. Evans, "Online calibration and synchronization of cellphone camera and
gyroscope", IEEE GlobalSIP 2013 / "Online camera-gyroscope autocalibration for cell
phones", IEEE TIP 23(12), 2014.
"""

from __future__ import annotations

import numpy as np

from ..errors import GyroCoverageError
from ..model import GyroSeries
from ..motion import quat_conjugate, quat_from_rotvec, quat_multiply, quat_to_matrix, slerp


def skew(v: np.ndarray) -> np.ndarray:
    """(..., 3) → (..., 3, 3) cross-product matrices ``[v]×``."""
    v = np.asarray(v, dtype=np.float64)
    z = np.zeros(v.shape[:-1])
    return np.stack([np.stack([z, -v[..., 2], v[..., 1]], -1),
                     np.stack([v[..., 2], z, -v[..., 0]], -1),
                     np.stack([-v[..., 1], v[..., 0], z], -1)], -2)


def _cumulative_quats(q0: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """``q0 ⊗ s_0 ⊗ … ⊗ s_k`` for every k: (K, 4), by a log-depth (Hillis–Steele) scan."""
    x = np.asarray(steps, dtype=np.float64).copy()
    d = 1
    while d < x.shape[0]:
        x[d:] = quat_multiply(x[:-d], x[d:])
        d *= 2
    x = quat_multiply(q0[None, :], x)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


class _Growing:
    """An append-only array whose capacity doubles when full: appending ``k`` rows costs
    ``O(k)`` amortised, where concatenating onto the whole array cost ``O(N)`` per append
    (quadratic over a live session). :attr:`view` is the filled part (a view: rows never
    change once appended, so an earlier view keeps its content)."""

    def __init__(self, dtype, width: int | None = None):
        self._shape = () if width is None else (width,)
        self._a = np.zeros((0,) + self._shape, dtype)
        self.n = 0

    def append(self, rows: np.ndarray) -> None:
        rows = np.asarray(rows, self._a.dtype).reshape((-1,) + self._shape)
        need = self.n + rows.shape[0]
        if need > self._a.shape[0]:
            grown = np.empty((max(need, 2 * self._a.shape[0], 64),) + self._shape, self._a.dtype)
            grown[:self.n] = self._a[:self.n]
            self._a = grown
        self._a[self.n:need] = rows
        self.n = need

    @property
    def view(self) -> np.ndarray:
        return self._a[:self.n]


class RawGyroTrack:
    """IMU-frame orientation integrated from raw (bias-uncorrected) gyro, on the gyro clock.

    The rate between samples is reconstructed by a local cubic (Catmull–Rom Hermite with
    finite-difference tangents) at ``upsample`` points per sample interval, then
    integrated with the exact exponential map of the mean rate of each fine step (as
    :func:`phonedeblur.motion.integrate_rates`). The cubic matters: piecewise-linear
    rates under-estimate the rotation of a 10 Hz tremor sampled at 200 Hz by about
    ``(π·10/200)²/3 ≈ 0.8 %``, which would bias the focal length by as much; with the
    cubic the error is far below 0.1 %. Intervals longer than 3 median periods (gaps)
    are linear. Slerp between fine knots is exact for the piecewise-constant fine rate.

    Grows incrementally with :meth:`extend` (the live link appends batches); the last
    sample interval waits for the next sample (its cubic needs it) unless
    :meth:`flush` is called. It also keeps ``Ω(t) = ∫ω dt`` (IMU frame, rad), whose
    differences are the small-angle rotations used by the coarse search.
    """

    def __init__(self, upsample: int = 4, max_gap_periods: float = 4.0):
        self.upsample = max(int(upsample), 1)
        self.max_gap_periods = max_gap_periods
        # append-only buffers (amortised O(1) per sample: a live session appends a batch
        # of ~20 samples at a time for hours); the public arrays are views of their filled part
        self._raw_t_buf = _Growing(np.int64)
        self._raw_w_buf = _Growing(np.float64, 3)
        self._done = 0           # raw intervals [i, i+1] already expanded, i < _done
        self._t_buf = _Growing(np.float64)
        self._omega_buf = _Growing(np.float64, 3)
        self._q_buf = _Growing(np.float64, 4)
        self._c_buf = _Growing(np.float64, 3)
        self._qi_buf = _Growing(np.float64, 4)   # ∫ q dt (s), for exposure-window averages

    @property
    def _raw_t(self) -> np.ndarray:
        return self._raw_t_buf.view

    @property
    def _raw_w(self) -> np.ndarray:
        return self._raw_w_buf.view

    @property
    def times_ns(self) -> np.ndarray:
        """Fine knot times (N,), gyro clock, ns (float64)."""
        return self._t_buf.view

    @property
    def omega(self) -> np.ndarray:
        """Reconstructed rate at the knots (N, 3), IMU frame, rad/s."""
        return self._omega_buf.view

    @property
    def quats(self) -> np.ndarray:
        """Orientation at the knots (N, 4), ``(w, x, y, z)``, identity at the first."""
        return self._q_buf.view

    @property
    def cumulative(self) -> np.ndarray:
        """``Ω(t) = ∫ω dt`` at the knots (N, 3), rad."""
        return self._c_buf.view

    @property
    def quat_integral(self) -> np.ndarray:
        """``∫ q dt`` at the knots (N, 4), s (trapezoid rule over the knots)."""
        return self._qi_buf.view

    @classmethod
    def from_gyro(cls, gyro: GyroSeries, upsample: int = 4) -> "RawGyroTrack":
        t = cls(upsample)
        t.extend(gyro)
        t.flush()
        return t

    def __len__(self) -> int:
        return int(self.times_ns.size)

    @property
    def start_ns(self) -> float:
        return float(self.times_ns[0]) if len(self) else np.inf

    @property
    def end_ns(self) -> float:
        return float(self.times_ns[-1]) if len(self) else -np.inf

    @property
    def raw_times_ns(self) -> np.ndarray:
        return self._raw_t

    @property
    def raw_omega(self) -> np.ndarray:
        return self._raw_w

    def extend(self, gyro: GyroSeries) -> None:
        """Append samples later than the last one (earlier or equal ones are ignored)."""
        t = np.asarray(gyro.timestamps_ns, np.int64)
        w = np.asarray(gyro.omega_rad_s, np.float64)
        if self._raw_t.size:
            keep = t > self._raw_t[-1]
            t, w = t[keep], w[keep]
        if t.size == 0:
            return
        self._raw_t_buf.append(t)
        self._raw_w_buf.append(w)
        self._expand(self._raw_t.size - 2)

    def flush(self) -> None:
        """Expand the last sample interval too (end of data)."""
        self._expand(self._raw_t.size - 1)

    def _expand(self, upto: int) -> None:
        """Expand raw intervals ``_done .. upto-1`` to fine knots and integrate them."""
        t, w = self._raw_t, self._raw_w
        n = t.size
        if upto <= self._done or n < 2:
            if n == 1 and len(self) == 0:
                pass
            return
        i = np.arange(self._done, upto)
        h = (t[i + 1] - t[i]).astype(np.float64)
        period = float(np.median(np.diff(t[-min(n, 200):]))) if n > 2 else float(h[0])
        im1 = np.maximum(i - 1, 0)
        ip2 = np.minimum(i + 2, n - 1)
        # finite-difference tangents (rad/s per ns), one-sided at the ends
        m0 = (w[i + 1] - w[im1]) / (t[i + 1] - t[im1]).astype(np.float64)[:, None]
        m1 = (w[ip2] - w[i]) / (t[ip2] - t[i]).astype(np.float64)[:, None]
        U = self.upsample
        s = np.arange(U) / U                                   # fractions within the interval
        h00 = 2 * s**3 - 3 * s**2 + 1
        h10 = s**3 - 2 * s**2 + s
        h01 = -2 * s**3 + 3 * s**2
        h11 = s**3 - s**2
        cubic = (h00[None, :, None] * w[i][:, None] + h10[None, :, None] * (h * 1.0)[:, None, None] * m0[:, None]
                 + h01[None, :, None] * w[i + 1][:, None] + h11[None, :, None] * h[:, None, None] * m1[:, None])
        linear = (1 - s)[None, :, None] * w[i][:, None] + s[None, :, None] * w[i + 1][:, None]
        gap = (h > 3.0 * period)[:, None, None]
        wf = np.where(gap, linear, cubic).reshape(-1, 3)
        tf = (t[i][:, None] + s[None, :] * h[:, None]).reshape(-1)
        last = upto >= n - 1
        if last:  # close with the final raw sample
            tf = np.concatenate([tf, t[-1:].astype(np.float64)])
            wf = np.vstack([wf, w[-1:]])
        self._append_fine(tf, wf)
        self._done = upto

    def _append_fine(self, tf: np.ndarray, wf: np.ndarray) -> None:
        if len(self) == 0:
            q_prev, c_prev = np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3)
            tt, ww = tf, wf
            head_q, head_c = q_prev[None], c_prev[None]
        else:
            q_prev, c_prev = self.quats[-1], self.cumulative[-1]
            tt = np.concatenate([self.times_ns[-1:], tf])
            ww = np.vstack([self.omega[-1:], wf])
            head_q, head_c = np.zeros((0, 4)), np.zeros((0, 3))
        if tt.size < 2:
            if len(self) == 0:
                self._t_buf.append(tt)
                self._omega_buf.append(ww)
                self._q_buf.append(head_q)
                self._c_buf.append(head_c)
                self._qi_buf.append(np.zeros((head_q.shape[0], 4)))
            return
        dt = np.diff(tt) * 1e-9
        inc = 0.5 * (ww[1:] + ww[:-1]) * dt[:, None]
        q = _cumulative_quats(q_prev, quat_from_rotvec(inc))
        c = c_prev + np.cumsum(inc, axis=0)
        q_before = self.quats[-1:] if self.quats.shape[0] else head_q
        qi_prev = self.quat_integral[-1] if self.quat_integral.shape[0] else np.zeros(4)
        qq = np.vstack([q_before, q])
        qi = qi_prev + np.cumsum(0.5 * (qq[1:] + qq[:-1]) * dt[:, None], axis=0)
        self._t_buf.append(tf)
        self._omega_buf.append(wf)
        self._q_buf.append(head_q)
        self._q_buf.append(q)
        self._c_buf.append(head_c)
        self._c_buf.append(c)
        self._qi_buf.append(np.zeros((head_q.shape[0], 4)))
        self._qi_buf.append(qi)

    def covers(self, s0: float, s1: float) -> bool:
        """True if ``[s0, s1]`` (gyro clock) lies inside the span."""
        return len(self) >= 2 and s0 >= self.times_ns[0] and s1 <= self.times_ns[-1]

    def _check_span(self, s: np.ndarray) -> np.ndarray:
        """The knot times, after checking that every time in ``s`` (gyro clock) is inside them."""
        tk = self.times_ns
        if len(self) < 2:
            raise GyroCoverageError(f"need at least 2 gyro samples, have {len(self)}")
        if s.size and (s.min() < tk[0] or s.max() > tk[-1]):
            raise GyroCoverageError(
                f"times [{s.min():.0f}, {s.max():.0f}] ns (gyro clock) outside the gyro span "
                f"[{tk[0]}, {tk[-1]}] ns")
        return tk

    def at(self, s_ns: np.ndarray) -> np.ndarray:
        """Orientation quaternions (..., 4) at gyro-clock times by slerp (raises outside)."""
        s = np.asarray(s_ns, dtype=np.float64)
        tk = self._check_span(s)
        i = np.clip(np.searchsorted(tk, s, side="right") - 1, 0, tk.size - 2)
        span = (tk[i + 1] - tk[i]).astype(np.float64)
        f = np.clip((s - tk[i]) / span, 0.0, 1.0)
        return slerp(self.quats[i], self.quats[i + 1], f)

    def _integral_at(self, s: np.ndarray) -> np.ndarray:
        """``∫ q dt`` from the first knot to ``s`` (..., 4): exact for quaternions interpolated
        linearly between the fine knots, which differs from the slerp'd track by O(step²)."""
        tk = self._check_span(s)
        i = np.clip(np.searchsorted(tk, s, side="right") - 1, 0, tk.size - 2)
        f = ((s - tk[i]) / (tk[i + 1] - tk[i]))[..., None]
        q_i = self.quats[i]
        # the running integral is the trapezoid rule over the knots, i.e. the exact integral of
        # the quaternions interpolated linearly between knots; continue it the same way to s
        q_s = q_i + f * (self.quats[i + 1] - q_i)
        return self.quat_integral[i] + ((s - tk[i]) * 1e-9)[..., None] * 0.5 * (q_i + q_s)

    def window_mean(self, s_ns: np.ndarray, exposure_ns) -> np.ndarray:
        """Orientation averaged over ``[s, s + exposure]`` (normalised quaternion mean), (..., 4).

        A feature tracked in a blurred frame sits at the centroid of its blur, i.e. at the
        time average of its positions over the row's exposure; to first order in the
        rotation this is the projection through the time-averaged orientation. Using the
        mid-exposure orientation instead attenuates a tremor of frequency ``F`` by
        ``sinc(F·exposure)`` (−1 % for 10 Hz and 8 ms), which biases the focal length.
        """
        s = np.asarray(s_ns, dtype=np.float64)
        e = np.broadcast_to(np.asarray(exposure_ns, dtype=np.float64), s.shape)
        point = e < 1.0
        q = np.empty(s.shape + (4,))
        if np.any(point):
            q[point] = self.at(s[point])
        w = ~point
        if np.any(w):
            a, b = s[w], s[w] + e[w]
            ib = self._integral_at(np.concatenate([a, b]))
            m = (ib[a.size:] - ib[:a.size]) / ((b - a) * 1e-9)[:, None]
            q[w] = m / np.linalg.norm(m, axis=-1, keepdims=True)
        return q

    def relative_raw(self, s0: np.ndarray, s1: np.ndarray, exposure0_ns=0.0, exposure1_ns=0.0) -> np.ndarray:
        """IMU-frame ``R(s1)ᵀ R(s0)`` (N, 3, 3) from the raw track (no bias).

        With exposures, the orientations are averaged over ``[s, s + exposure]``
        (:meth:`window_mean`); without, they are taken at ``s``.
        """
        s0 = np.asarray(s0, dtype=np.float64)
        n = s0.size
        q = self.window_mean(np.concatenate([s0.ravel(), np.asarray(s1, dtype=np.float64).ravel()]),
                             np.concatenate([np.broadcast_to(np.asarray(exposure0_ns, np.float64), (n,)),
                                             np.broadcast_to(np.asarray(exposure1_ns, np.float64), (n,))]))
        return quat_to_matrix(quat_multiply(quat_conjugate(q[n:]), q[:n]))

    def integral(self, s_ns: np.ndarray) -> np.ndarray:
        """Cumulative rate integral ``Ω(s)`` (..., 3) rad, linear between knots; NaN outside."""
        s = np.asarray(s_ns, dtype=np.float64)
        tk = self.times_ns
        if len(self) < 2:
            return np.full(s.shape + (3,), np.nan)
        i = np.clip(np.searchsorted(tk, s, side="right") - 1, 0, tk.size - 2)
        f = ((s - tk[i]) / (tk[i + 1] - tk[i]))[..., None]
        c0 = self.cumulative[i]
        out = c0 + f * (self.cumulative[i + 1] - c0)
        out[(s < tk[0]) | (s > tk[-1])] = np.nan
        return out


def exp_so3(rv: np.ndarray) -> np.ndarray:
    """Rodrigues ``Exp(rv)`` (..., 3) → (..., 3, 3), with the series for small angles."""
    rv = np.asarray(rv, dtype=np.float64)
    th2 = np.sum(rv * rv, axis=-1)
    small = th2 < 1e-8
    th = np.sqrt(np.where(small, 1.0, th2))
    A = np.where(small, 1.0 - th2 / 6.0, np.sin(th) / th)
    B = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(th)) / np.where(small, 1.0, th2))
    Kx = skew(rv)
    return np.eye(3) + A[..., None, None] * Kx + B[..., None, None] * (Kx @ Kx)


def camera_rotations(R_rel_imu_raw: np.ndarray, dt_s: np.ndarray, bias_rad_s: np.ndarray,
                     C: np.ndarray) -> np.ndarray:
    """Camera-frame relative rotations ``C · Exp(b·Δt) · R_raw · Cᵀ`` (N, 3, 3)."""
    R_b = exp_so3(np.asarray(bias_rad_s, dtype=np.float64)[None, :] * np.asarray(dt_s)[:, None])
    return C @ (R_b @ R_rel_imu_raw) @ C.T


def rotated_rays(R_cam: np.ndarray, pts0: np.ndarray, focal_px: float, cx: float, cy: float) -> np.ndarray:
    """``p = R_cam · K⁻¹ x0`` (N, 3) for pixels ``pts0`` (N, 2), square pixels."""
    ray = np.empty((pts0.shape[0], 3))
    ray[:, 0] = (pts0[:, 0] - cx) / focal_px
    ray[:, 1] = (pts0[:, 1] - cy) / focal_px
    ray[:, 2] = 1.0
    return np.einsum("nij,nj->ni", R_cam, ray)


def project_rays(p: np.ndarray, focal_px: float, cx: float, cy: float) -> np.ndarray:
    """Pixels ``π(K p)`` (N, 2) of camera-frame rays ``p`` (N, 3)."""
    out = np.empty((p.shape[0], 2))
    out[:, 0] = focal_px * p[:, 0] / p[:, 2] + cx
    out[:, 1] = focal_px * p[:, 1] / p[:, 2] + cy
    return out


def transfer_jacobian(R_cam: np.ndarray, p: np.ndarray, dt_s: np.ndarray, focal_px: float,
                      C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Analytic ``∂h/∂f`` (N, 2) and ``∂h/∂b`` (N, 2, 3) of the transfer ``h = π(K p)``.

    With ``p = R_cam·K⁻¹x0``, ``h = f·p_xy/p_z + c``:

    * focal: ``K⁻¹x0 = ((u−cx)/f, (v−cy)/f, 1)``, so ``∂p/∂f = −(p − R_cam e_z)/f`` and
      ``∂h/∂f = p_xy/p_z + f·(∂p_xy·p_z − p_xy·∂p_z)/p_z²``;
    * bias (IMU frame): ``R_cam = C Exp(bΔt) R_raw Cᵀ``; a change ``δb`` rotates by
      ``Exp(J_l δb Δt)`` on the left of ``Exp(bΔt)`` (``J_l ≈ I`` for ``|bΔt| ≪ 1``, here
      ≲ 1e-3), so ``∂p/∂b_j = Δt · C (e_j × Cᵀp)``, i.e. ``∂p/∂b = −Δt · C [Cᵀp]×``.

    Both are chained through ``∂h/∂p = f/p_z · [[1, 0, −p_x/p_z], [0, 1, −p_y/p_z]]``.
    """
    pz = p[:, 2]
    hx, hy = p[:, 0] / pz, p[:, 1] / pz
    # ∂h/∂p rows (N, 2, 3)
    Jp = np.zeros((p.shape[0], 2, 3))
    Jp[:, 0, 0] = focal_px / pz
    Jp[:, 0, 2] = -focal_px * hx / pz
    Jp[:, 1, 1] = focal_px / pz
    Jp[:, 1, 2] = -focal_px * hy / pz
    dp_df = -(p - R_cam[:, :, 2]) / focal_px
    dh_df = np.stack([hx, hy], -1) + np.einsum("nij,nj->ni", Jp, dp_df)
    q = p @ C                                   # Cᵀp per row
    dp_db = -dt_s[:, None, None] * (C[None] @ skew(q))
    dh_db = Jp @ dp_db
    return dh_df, dh_db


def project_transfer(R_rel_imu_raw: np.ndarray, dt_s: np.ndarray, pts0: np.ndarray, focal_px: float,
                     cx: float, cy: float, bias_rad_s: np.ndarray, C: np.ndarray,
                     aspect: float = 1.0) -> np.ndarray:
    """Predicted pixel positions (N, 2) of ``pts0`` after the bias-corrected relative rotations.

    Parameters
    ----------
    R_rel_imu_raw : (N, 3, 3)
        Raw IMU-frame relative rotations ``R(s1)ᵀR(s0)``.
    dt_s : (N,)
        ``s1 - s0`` in seconds (for the bias correction ``Exp(b·Δt)``).
    pts0 : (N, 2)
        Pixels in the first frame.
    focal_px, cx, cy : float
        ``fx = focal·aspect^½``-free model: ``fx = focal_px·√aspect``, ``fy = focal_px/√aspect``
        (``aspect = fx/fy``, 1 by default; the mean stays close to ``focal_px``).
    bias_rad_s : (3,)
        Gyro bias, IMU frame.
    C : (3, 3)
        ``R_cam_imu``.
    """
    R_cam = camera_rotations(R_rel_imu_raw, dt_s, bias_rad_s, C)
    if aspect == 1.0:
        return project_rays(rotated_rays(R_cam, pts0, focal_px, cx, cy), focal_px, cx, cy)
    sa = np.sqrt(aspect)
    fx, fy = focal_px * sa, focal_px / sa
    x = (pts0[:, 0] - cx) / fx
    y = (pts0[:, 1] - cy) / fy
    ray = np.stack([x, y, np.ones_like(x)], axis=-1)
    p = np.einsum("nij,nj->ni", R_cam, ray)
    return np.stack([fx * p[:, 0] / p[:, 2] + cx, fy * p[:, 1] / p[:, 2] + cy], axis=-1)


def covered_pairs(track: RawGyroTrack, pairs, td_ns: float, readout_ns: float, margin_ns: float = 0.0) -> list:
    """Indices of the non-empty pairs whose observation windows the gyro spans (gyro clock, ± margin)."""
    out = []
    for k, p in enumerate(pairs):
        if len(p) == 0:
            continue
        t0, t1 = p.row_start_ns(readout_ns)
        if track.covers(t0.min() + td_ns - margin_ns, t1.max() + p.exposure1_ns + td_ns + margin_ns):
            out.append(k)
    return out


def predict_pairs(track: RawGyroTrack, pairs, td_ns: float, focal_px: float, readout_ns: float, bias_rad_s, C,
                  cx: float, cy: float, margin_ns: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gyro-predicted positions of the tracked features of many pairs, in one gyro interpolation.

    Returns ``(pred, obs, pair)``: predicted and observed ``pts1`` (M, 2) of every feature
    of every pair the gyro covers, and the index of its pair in ``pairs`` (M,).
    """
    idx = covered_pairs(track, pairs, td_ns, readout_ns, margin_ns)
    if not idx:
        return np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, int)
    sel = [pairs[k] for k in idx]
    s0, s1, e0, e1 = [], [], [], []
    for p in sel:
        t0, t1 = p.row_start_ns(readout_ns)
        s0.append(t0 + td_ns)
        s1.append(t1 + td_ns)
        e0.append(np.full(len(p), float(p.exposure0_ns)))
        e1.append(np.full(len(p), float(p.exposure1_ns)))
    s0, s1 = np.concatenate(s0), np.concatenate(s1)
    R = track.relative_raw(s0, s1, np.concatenate(e0), np.concatenate(e1))
    pts0 = np.concatenate([p.pts0 for p in sel])
    pred = project_transfer(R, (s1 - s0) * 1e-9, pts0, focal_px, cx, cy, np.asarray(bias_rad_s, np.float64),
                            np.asarray(C, np.float64))
    obs = np.concatenate([p.pts1 for p in sel])
    which = np.concatenate([np.full(len(p), k) for k, p in zip(idx, sel)])
    return pred, obs, which


def transfer_errors(track: RawGyroTrack, pairs, td_ns: float, focal_px: float, readout_ns: float,
                    bias_rad_s, C, cx: float, cy: float, margin_ns: float = 0.0) -> np.ndarray:
    """Transfer error norms (px) of every feature of every pair the gyro covers, concatenated."""
    pred, obs, _ = predict_pairs(track, pairs, td_ns, focal_px, readout_ns, bias_rad_s, C, cx, cy, margin_ns)
    return np.linalg.norm(pred - obs, axis=1)


__all__ = [
    "RawGyroTrack", "camera_rotations", "covered_pairs", "exp_so3", "predict_pairs", "project_rays",
    "project_transfer", "rotated_rays", "skew", "transfer_errors", "transfer_jacobian"
]
