"""Camera orientation from gyro: exact per-interval integration, slerp, relative rotations.

Quaternions are ``(w, x, y, z)`` float64 arrays (Hamilton product), unit norm, and
represent the world-from-camera orientation ``R(t)`` of ``phonedeblur.model``:
``dR/dt = R·[ω_cam]×``. Between two gyro samples the rate is taken constant and equal to
the mean of the two samples (trapezoidal rate, exact exponential map), so a constant
rate about a fixed axis integrates exactly.

Times here are on the camera clock (ns): :func:`orientation_track` converts the gyro
clock with ``t_cam = t_gyro - td_ns``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import GyroCoverageError, ValidationError
from .model import Calibration, GyroSeries

#: A gap longer than this many median sample periods inside a requested window is an error.
MAX_GAP_PERIODS = 4.0


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a ⊗ b`` of (..., 4) quaternions."""
    aw, ax, ay, az = np.moveaxis(np.asarray(a, dtype=np.float64), -1, 0)
    bw, bx, by, bz = np.moveaxis(np.asarray(b, dtype=np.float64), -1, 0)
    return np.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], axis=-1)


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    """Inverse of unit quaternion(s) (..., 4)."""
    q = np.asarray(q, dtype=np.float64)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_from_rotvec(rv: np.ndarray) -> np.ndarray:
    """Exponential map: rotation vector(s) (..., 3) in rad → unit quaternion(s) (..., 4)."""
    rv = np.asarray(rv, dtype=np.float64)
    angle = np.linalg.norm(rv, axis=-1, keepdims=True)
    half = 0.5 * angle
    # sin(half)/angle, with its Taylor series near zero
    k = np.where(angle > 1e-8, np.sin(half) / np.where(angle > 1e-8, angle, 1.0), 0.5 - angle**2 / 48.0)
    return np.concatenate([np.cos(half), rv * k], axis=-1)


def quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    """Logarithmic map: unit quaternion(s) (..., 4) → rotation vector(s) (..., 3), angle ≤ π."""
    q = np.asarray(q, dtype=np.float64)
    q = np.where(q[..., :1] < 0, -q, q)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., :1])
    k = np.where(s > 1e-12, angle / np.where(s > 1e-12, s, 1.0), 2.0)
    return v * k


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Unit quaternion(s) (..., 4) → rotation matrices (..., 3, 3)."""
    w, x, y, z = np.moveaxis(np.asarray(q, dtype=np.float64), -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], axis=-2)


def slerp(q0: np.ndarray, q1: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Spherical linear interpolation between (..., 4) quaternions at fractions ``s`` in [0, 1]."""
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64)
    s = np.asarray(s, dtype=np.float64)[..., None]
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_t = np.sin(theta)
    small = sin_t < 1e-9
    safe = np.where(small, 1.0, sin_t)
    w0 = np.where(small, 1.0 - s, np.sin((1.0 - s) * theta) / safe)
    w1 = np.where(small, s, np.sin(s * theta) / safe)
    out = w0 * q0 + w1 * q1
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


@dataclass(frozen=True)
class OrientationTrack:
    """World-from-camera orientations at knot times, interpolated by slerp.

    Attributes
    ----------
    times_ns : (N,) int64
        Knot times on the camera clock.
    quats : (N, 4) float64
        Orientation at each knot, ``quats[0]`` is the identity.
    max_gap_ns : float
        Knot spacing beyond which a requested window is refused (a gap in the gyro).
    """

    times_ns: np.ndarray
    quats: np.ndarray
    max_gap_ns: float

    @property
    def start_ns(self) -> int:
        return int(self.times_ns[0])

    @property
    def end_ns(self) -> int:
        return int(self.times_ns[-1])

    def check_window(self, t0_ns: float, t1_ns: float, *, base_ns: int = 0) -> None:
        """Raise :class:`GyroCoverageError` unless ``[t0, t1]`` is covered without a gap.

        Parameters
        ----------
        t0_ns, t1_ns : float
            Window bounds, camera clock, ns, relative to ``base_ns``.
        base_ns : int
            Integer origin added to both bounds (exact int64 arithmetic, so that
            epoch-scale timestamps keep ns resolution).
        """
        tk = self.times_ns - np.int64(base_ns)
        if t0_ns < tk[0] or t1_ns > tk[-1]:
            raise GyroCoverageError(
                f"window [{t0_ns + base_ns:.0f}, {t1_ns + base_ns:.0f}] ns (camera clock) is outside "
                f"the gyro span [{self.times_ns[0]}, {self.times_ns[-1]}] ns")
        i0 = max(int(np.searchsorted(tk, t0_ns, side="right")) - 1, 0)
        i1 = min(int(np.searchsorted(tk, t1_ns, side="left")), tk.size - 1)
        if i1 > i0:
            d = np.diff(tk[i0:i1 + 1])
            j = int(np.argmax(d))
            if d[j] > self.max_gap_ns:
                a = self.times_ns[i0 + j]
                raise GyroCoverageError(
                    f"gyro gap of {d[j] / 1e6:.1f} ms between {a} and {a + d[j]} ns (camera clock) "
                    f"inside the requested window [{t0_ns + base_ns:.0f}, {t1_ns + base_ns:.0f}] ns")

    def at(self, t_ns, *, base_ns: int = 0) -> np.ndarray:
        """Orientation quaternion(s) (..., 4) at camera-clock time(s) ``base_ns + t_ns`` by slerp.

        Parameters
        ----------
        t_ns : float or array_like
            Times, ns, relative to ``base_ns``.
        base_ns : int
            Integer origin; knot offsets are formed in int64 before conversion to float, so
            sub-ns fractions of ``t_ns`` survive even for epoch-scale ``base_ns``.

        Raises :class:`GyroCoverageError` if any time is outside the span or the window
        ``[min(t), max(t)]`` contains a gap.
        """
        t = np.asarray(t_ns, dtype=np.float64)
        if t.size:
            self.check_window(float(t.min()), float(t.max()), base_ns=base_ns)
        tk = (self.times_ns - np.int64(base_ns)).astype(np.float64)
        i = np.clip(np.searchsorted(tk, t, side="right") - 1, 0, tk.size - 2)
        span = tk[i + 1] - tk[i]
        s = np.clip((t - tk[i]) / span, 0.0, 1.0)
        return slerp(self.quats[i], self.quats[i + 1], s)

    def matrix_at(self, t_ns, *, base_ns: int = 0) -> np.ndarray:
        """Rotation matrices (..., 3, 3) at camera-clock time(s) ``base_ns + t_ns``."""
        return quat_to_matrix(self.at(t_ns, base_ns=base_ns))

    def relative(self, t_from_ns, t_to_ns) -> np.ndarray:
        """``R(t_to)ᵀ R(t_from)`` (..., 3, 3): maps camera rays at ``t_from`` to camera at ``t_to``.

        A pixel ``x0`` seen at ``t_from`` appears at ``K · relative(t_from, t_to) · K⁻¹ · x0``.
        """
        q = quat_multiply(quat_conjugate(self.at(t_to_ns)), self.at(t_from_ns))
        return quat_to_matrix(q)


def integrate_rates(times_ns: np.ndarray, omega_cam: np.ndarray) -> np.ndarray:
    """Integrate camera-frame rates (N, 3) rad/s at ``times_ns`` (N,) to quaternions (N, 4).

    Rate over ``[t_i, t_i+1]`` is ``(ω_i + ω_i+1)/2`` (exact exponential map per interval);
    the first orientation is the identity.
    """
    t = np.asarray(times_ns, dtype=np.int64)
    w = np.asarray(omega_cam, dtype=np.float64)
    n = t.size
    q = np.empty((n, 4))
    q[0] = (1.0, 0.0, 0.0, 0.0)
    if n < 2:
        return q
    dt = np.diff(t).astype(np.float64) * 1e-9
    steps = quat_from_rotvec(0.5 * (w[1:] + w[:-1]) * dt[:, None])
    # sequential product: q_{i+1} = q_i ⊗ step_i. A loop over ≤ 1e5 samples is fast enough
    # and keeps rounding from accumulating differently than a textbook reader would expect.
    cur = q[0]
    for i in range(n - 1):
        cur = quat_multiply(cur, steps[i])
        cur /= np.linalg.norm(cur)
        q[i + 1] = cur
    return q


#: Rate interpolations of :func:`orientation_track`.
RATE_INTERPOLATIONS = ("linear", "cubic")


def cubic_rates(times_ns: np.ndarray, omega: np.ndarray, substeps: int, max_gap_ns: float):
    """Rates (N, 3) at ``times_ns`` (N,) resampled ``substeps`` times finer on a cubic spline.

    Each run of samples without a gap (spacing ≤ ``max_gap_ns``) and with at least 4 samples
    is interpolated by a not-a-knot cubic spline per axis (``scipy.interpolate.CubicSpline``)
    and every interval is cut into ``substeps`` equal parts (integer ns); shorter runs and
    the gaps themselves are kept as they are, so a gap stays one long interval that
    :meth:`OrientationTrack.check_window` still refuses. Returns ``(times_ns, omega)``.
    """
    from scipy.interpolate import CubicSpline

    t = np.asarray(times_ns, np.int64)
    w = np.asarray(omega, np.float64)
    cuts = np.flatnonzero(np.diff(t) > max_gap_ns) + 1
    ts, ws = [], []
    for a, b in zip(np.r_[0, cuts], np.r_[cuts, t.size]):
        tt, ww = t[a:b], w[a:b]
        if tt.size >= 4 and substeps > 1:
            rel = (tt - tt[0]).astype(np.float64)
            frac = np.arange(substeps, dtype=np.float64) / substeps
            dense = (rel[:-1, None] + np.diff(rel)[:, None] * frac[None, :]).ravel()
            dense = np.unique(np.r_[np.round(dense), rel[-1]])
            tt, ww = tt[0] + dense.astype(np.int64), CubicSpline(rel, ww, axis=0)(dense)
        ts.append(tt)
        ws.append(ww)
    return np.concatenate(ts), np.concatenate(ws)


def orientation_track(gyro: GyroSeries, calibration: Calibration, R_cam_imu: np.ndarray,
                      *, max_gap_periods: float = MAX_GAP_PERIODS, rates: str = "linear",
                      substeps: int = 8) -> OrientationTrack:
    """Camera orientation over the gyro's span, on the camera clock.

    Parameters
    ----------
    gyro : GyroSeries
        Measured rates (IMU frame, gyro clock).
    calibration : Calibration
        ``bias_rad_s`` is subtracted, ``td_ns`` maps the gyro clock to the camera clock.
    R_cam_imu : (3, 3)
        IMU-to-camera rotation.
    max_gap_periods : float
        Sample spacing, in median periods, beyond which a window spanning it is refused.
    rates : {"linear", "cubic"}
        How the rate runs between samples. ``"linear"``: the trapezoidal rate of
        :func:`integrate_rates` per sample interval, with the knots at the samples (slerp
        between them). ``"cubic"``: the rates on a cubic spline through the samples,
        integrated on ``substeps`` sub-intervals per sample interval (:func:`cubic_rates`;
        the knots are then ``substeps`` times denser). The trapezoid's error on the angle
        is ``dt²/12 · ω'`` per interval and slerp's between knots up to ``dt²/8 · ω'``, so on
        hand tremor (8–12 Hz, rates of 0.1–1 rad/s) sampled at 200 Hz it reaches tenths of a
        pixel over a frame gap (``benchmarks/bench_multi.py align``); the spline's is of
        order ``dt⁴``. ``max_gap_ns`` stays that of the samples.
    substeps : int
        Sub-intervals per sample interval for ``rates="cubic"`` (8).
    """
    if len(gyro) < 2:
        raise GyroCoverageError(f"need at least 2 gyro samples, got {len(gyro)}")
    if rates not in RATE_INTERPOLATIONS:
        raise ValidationError(f"orientation_track: rates must be one of {RATE_INTERPOLATIONS}, got {rates!r}")
    if int(substeps) < 1:
        raise ValidationError(f"orientation_track: substeps must be >= 1, got {substeps}")
    omega_cam = (np.asarray(gyro.omega_rad_s) - calibration.bias_rad_s) @ np.asarray(R_cam_imu).T
    t_cam = gyro.timestamps_ns - np.int64(calibration.td_ns)
    period = float(np.median(np.diff(t_cam)))
    if rates == "cubic":
        t_cam, omega_cam = cubic_rates(t_cam, omega_cam, int(substeps), max_gap_periods * period)
    q = integrate_rates(t_cam, omega_cam)
    return OrientationTrack(times_ns=t_cam, quats=q, max_gap_ns=max_gap_periods * period)


def rotation_homography(K: np.ndarray, R_rel: np.ndarray) -> np.ndarray:
    """``K · R_rel · K⁻¹`` (..., 3, 3): the pixel map of a pure camera rotation."""
    K = np.asarray(K, dtype=np.float64)
    return K @ np.asarray(R_rel) @ np.linalg.inv(K)


__all__ = [
    "MAX_GAP_PERIODS", "OrientationTrack", "RATE_INTERPOLATIONS", "cubic_rates", "integrate_rates", "orientation_track", "quat_conjugate",
    "quat_from_rotvec", "quat_multiply", "quat_to_matrix", "quat_to_rotvec",
    "rotation_homography", "slerp"
]
