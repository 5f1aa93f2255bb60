"""Per-row rolling-shutter geometry shared by the CPU and GL warps.

Conventions are those of :mod:`phonedeblur.model`. A rolling-shutter frame of ``H`` rows
starting at ``T = frame.timestamp_ns`` (camera clock) exposes row ``v`` over
``[T + v/(H-1)·readout, +exposure]``; we give each row the orientation at its
**mid-exposure**

.. math:: t(v) = T + \\frac{v}{H-1}\\,\\text{readout} + \\frac{\\text{exposure}}{2}.

Under pure rotation a scene direction seen at pixel ``x_out`` by a global-shutter camera
at orientation ``R_ref = R(t_ref)`` (same ``K``) is seen by row ``v`` of the rolling-shutter
frame at

.. math:: x_{src} \\sim M(v)\\,x_{out}, \\qquad M(v) = K\\,R(t(v))^\\top R(t_{ref})\\,K^{-1}

(DESIGN.md, "Pure rotation"). Since ``x_src`` must lie in the row ``v`` it was read from,
``v = y(M(v)·x_out)`` is an implicit equation in ``v`` (solved by fixed-point iteration in
:mod:`.cpu`); the forward direction ``x_out ~ M(v)^{-1} x_src`` is explicit because a
source pixel knows its own row (used by the mesh of :mod:`.gl`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import GyroCoverageError, ValidationError
from ..model import Frame
from ..motion import (OrientationTrack, quat_conjugate, quat_multiply, quat_to_matrix,
                      rotation_homography)


@dataclass(frozen=True)
class RowWarp:
    """Output→source homographies of a set of (possibly fractional) source rows.

    Attributes
    ----------
    rows : (n,) float64
        Source row coordinates ``v`` (pixels, increasing), at which ``M`` is exact.
    M : (n, 3, 3) float64
        ``M[i] = K R(t(rows[i]))ᵀ R(t_ref) K⁻¹`` maps output pixels (global shutter at
        ``t_ref``) to source pixels of row ``rows[i]``.
    width, height : int
        Image size in pixels.
    t_ref_ns : int
        Reference time (camera clock).
    """

    rows: np.ndarray
    M: np.ndarray
    width: int
    height: int
    t_ref_ns: int

    def interpolate(self, v: np.ndarray) -> np.ndarray:
        """``M`` at fractional rows ``v`` (any shape) by linear interpolation, (..., 3, 3).

        Rows outside ``[rows[0], rows[-1]]`` are clamped. Between table rows a few tens of
        µs apart the rotation is nearly linear, so the interpolation error is
        O((ω·Δt)²) rad — far below 1e-3 px for hand shake.
        """
        v = np.clip(np.asarray(v, dtype=np.float64), self.rows[0], self.rows[-1])
        i = np.clip(np.searchsorted(self.rows, v, side="right") - 1, 0, self.rows.size - 2)
        a = ((v - self.rows[i]) / (self.rows[i + 1] - self.rows[i]))[..., None, None]
        return (1.0 - a) * self.M[i] + a * self.M[i + 1]


def row_times_ns(frame: Frame, rows, readout_ns: int) -> np.ndarray:
    """Mid-exposure time ``t(v)`` (camera clock, float64 ns) of source row(s) ``rows``."""
    H = frame.height
    return (frame.timestamp_ns + np.asarray(rows, dtype=np.float64) * (readout_ns / max(H - 1, 1))
            + 0.5 * frame.exposure_ns)


def row_warp(track: OrientationTrack, K: np.ndarray, frame: Frame, rows, *, readout_ns: int,
             t_ref_ns: int) -> RowWarp:
    """The per-row homographies ``M(v)`` of a frame at source rows ``rows``.

    Parameters
    ----------
    track : OrientationTrack
        Camera orientation, camera clock (``orientation_track(gyro, calibration, R_cam_imu)``).
    K : (3, 3)
        Intrinsics of both the source and the output image.
    frame : Frame
        Gives the timestamp, exposure and size.
    rows : (n,) array_like
        Increasing source row coordinates (may extend past ``[0, H-1]``; their times are
        extrapolated linearly).
    readout_ns : int
        Rolling-shutter readout to use (usually the calibration's, not the frame's).
    t_ref_ns : int
        Reference time of the output (camera clock).

    Raises
    ------
    GyroCoverageError
        If the gyro does not cover the rows' times or ``t_ref_ns``; the message names the
        frame.
    """
    rows = np.asarray(rows, dtype=np.float64)
    if rows.ndim != 1 or rows.size < 2 or np.any(np.diff(rows) <= 0):
        raise ValidationError(f"frame {frame.sequence}: rows must be >= 2 increasing values")
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValidationError(f"frame {frame.sequence}: K must be 3x3, got {K.shape}")
    if readout_ns < 0:
        raise ValidationError(f"frame {frame.sequence}: readout_ns must be >= 0, got {readout_ns}")
    # times relative to the frame's integer timestamp, so epoch-scale clocks keep ns precision
    base = int(frame.timestamp_ns)
    t_rel = rows * (readout_ns / max(frame.height - 1, 1)) + 0.5 * frame.exposure_ns
    try:
        q_rows = track.at(t_rel, base_ns=base)
        q_ref = track.at(float(int(t_ref_ns) - base), base_ns=base)
        R_rel = quat_to_matrix(quat_multiply(quat_conjugate(q_rows), q_ref))  # R(t(v))ᵀ R(t_ref)
    except GyroCoverageError as e:
        raise GyroCoverageError(f"frame {frame.sequence} (t={frame.timestamp_ns} ns): {e}") from e
    M = rotation_homography(K, R_rel)
    return RowWarp(rows=rows, M=M, width=frame.width, height=frame.height, t_ref_ns=int(t_ref_ns))


def apply_homographies(M: np.ndarray, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(x, y)`` of ``M · (u, v, 1)`` after the perspective division, elementwise.

    ``M`` is (..., 3, 3) broadcast against ``u``, ``v`` (...).
    """
    X = M[..., 0, 0] * u + M[..., 0, 1] * v + M[..., 0, 2]
    Y = M[..., 1, 0] * u + M[..., 1, 1] * v + M[..., 1, 2]
    Z = M[..., 2, 0] * u + M[..., 2, 1] * v + M[..., 2, 2]
    return X / Z, Y / Z


__all__ = ["RowWarp", "apply_homographies", "row_times_ns", "row_warp"]
