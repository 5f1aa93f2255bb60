"""What a calibration's uncertainty costs the blur kernels, in pixels (issue 15).

A sync estimate with one-sigmas ``σ`` (td, focal, readout, gyro bias and, when the
exposure was estimated, the exposure) is good enough for deblurring when the kernels
and the rolling-shutter rectification rendered from it stay within a fraction of a pixel
of those of the true calibration. This module measures that on the session's own gyro
and frames, with the kernels' own equations
(:func:`phonedeblur.kernels.kernel_trajectories`, DESIGN.md): a latent point ``p``
(referred to the orientation at the middle of the exposure of the centre row) of row
``v`` is seen during its row's exposure at

``x(τ) = π(K R(t_v + τ·t_e)ᵀ R_ref K⁻¹ p)``,  ``τ ∈ (0, 1)``,  ``t_v = t + v/(H−1)·r``

with ``R`` integrated from the bias-corrected gyro on the camera clock
(``t_cam = t_gyro − td``). Its offsets ``d(τ) = x(τ) − p`` split into

* the **displacement** ``d̄ = mean_τ d(τ)``: where the rectification puts the point's blur
  centroid; its error is taken after removing the mean over the probe points (a common
  shift of the whole frame moves the output image, not its sharpness);
* the **kernel shape** ``d(τ) − d̄``: the kernel the deconvolution uses; its error is the
  largest motion of any point of the path (its end points included) relative to the
  centroid.

For parameter ``i`` with one-sigma ``σᵢ`` the change per sigma ``Gᵢ = (d(θ + σᵢeᵢ) −
d(θ − σᵢeᵢ))/2`` is taken by central differences (re-integrating the gyro for the bias,
shifting the integrated track's knot times for td (:class:`_Tracks`), rescaling ``K`` for the focal, the row times for the readout, every exposure for
the exposure); with the parameters' correlation ``ρ`` the covariance of the 2-vector
error of every path sample is ``Σ = Σᵢⱼ ρᵢⱼ Gᵢ Gⱼᵀ``, and its ``k``-sigma bound is
``k·√λ_max(Σ)`` (first order: the error propagation of a linearised model). The cost is
the largest bound over the probe points (a 3×3 grid at 10/50/90 % of the width and height),
the path samples and the session's frames (at most ``max_frames``, evenly spread), i.e.
the calibration is judged for whichever frame of the session is deblurred.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ..errors import GyroCoverageError, ValidationError
from ..kernels import kernel_trajectories
from ..model import Calibration, Frame, GyroSeries
from ..motion import orientation_track

__all__ = ["KernelCost", "PARAMS", "kernel_cost", "stated_correlation"]

#: The parameters whose uncertainty is propagated, with their units in ``sigma``.
PARAMS = ("td_ms", "focal_px", "readout_ms", "bias_x_rad_s", "bias_y_rad_s", "bias_z_rad_s", "exposure_rel")
_LABEL = {"td_ms": "td", "focal_px": "focal", "readout_ms": "readout", "bias_x_rad_s": "bias x",
          "bias_y_rad_s": "bias y", "bias_z_rad_s": "bias z", "exposure_rel": "exposure"}


@dataclass(frozen=True)
class KernelCost:
    """The ``sigmas``-sigma error (px) of kernels and rectification implied by a calibration's σ.

    Attributes
    ----------
    shape_px : float
        Largest ``sigmas``-sigma motion of a kernel path sample relative to the kernel's
        centroid (px), over probe points, path samples and frames.
    shift_px : float
        Largest ``sigmas``-sigma error of the rectification displacement (px), a common
        shift of the frame removed.
    per_param_px : dict
        The same bound, ``max(shape, shift)``, for each parameter alone (``PARAMS``).
    sigmas : float
    frames : int
        Frames evaluated (those the gyro covers at every perturbed calibration).
    worst_frame : int
        Index (in the frames given) of the frame with the largest cost, -1 if none.
    blur_px : float
        Largest kernel extent (px, path end to end) over the frames evaluated: the scale
        against which the cost is seen.
    """

    shape_px: float
    shift_px: float
    per_param_px: dict = field(default_factory=dict)
    sigmas: float = 2.0
    frames: int = 0
    worst_frame: int = -1
    blur_px: float = float("nan")

    @property
    def px(self) -> float:
        """The cost: ``max(shape_px, shift_px)`` (NaN when no frame could be evaluated)."""
        return max(self.shape_px, self.shift_px)

    def worst_params(self, tolerance_px: float) -> list:
        """``(label, px)`` of the parameters whose bound alone exceeds ``tolerance_px / 2``, largest first."""
        out = [(_LABEL[k], v) for k, v in self.per_param_px.items() if v > 0.5 * tolerance_px]
        return sorted(out, key=lambda kv: -kv[1])

    def describe(self) -> str:
        parts = ", ".join(f"{_LABEL[k]} {v:.2f}" for k, v in self.per_param_px.items() if v >= 0.005)
        return (f"{self.sigmas:g}σ kernel error {self.px:.2f} px (shape {self.shape_px:.2f}, rectification "
                f"{self.shift_px:.2f}; {parts or 'all below 0.01'} px) over {self.frames} frames, blur up to "
                f"{self.blur_px:.1f} px")

    def as_dict(self) -> dict:
        return {"px": self.px, "shape_px": self.shape_px, "shift_px": self.shift_px,
                "per_param_px": dict(self.per_param_px), "sigmas": self.sigmas, "frames": self.frames,
                "worst_frame": self.worst_frame, "blur_px": self.blur_px}


def stated_correlation(P_ekf: np.ndarray, C_jack: np.ndarray | None) -> np.ndarray:
    """Correlation (6, 6) of ``P_ekf + C_jack``: the stated σ's are ``max(EKF, jackknife)``
    per parameter (``phonedeblur.sync.offline``); their correlation is taken from the sum
    of both covariances, which is positive semi-definite, so ``S ρ S`` with ``S`` the stated
    σ's is a valid covariance whose diagonal is the stated variances."""
    C = np.asarray(P_ekf, float).copy()
    if C_jack is not None:
        C = C + np.asarray(C_jack, float)
    d = np.sqrt(np.maximum(np.diag(C), 0.0))
    with np.errstate(invalid="ignore", divide="ignore"):
        rho = C / np.outer(d, d)
    rho = np.where(np.isfinite(rho), rho, 0.0)
    np.fill_diagonal(rho, 1.0)
    return np.clip(rho, -1.0, 1.0)


def _frames(frames, height: int) -> list:
    """``Frame`` objects with a zero-stride image of the right height (only timing is used)."""
    img = np.broadcast_to(np.zeros(1, np.uint8), (max(int(height), 2), 2))
    out = []
    for k, f in enumerate(frames):
        if isinstance(f, Frame):
            t, e = f.timestamp_ns, f.exposure_ns
        else:
            t, e = f
        out.append(Frame(image=img, sequence=k, timestamp_ns=int(t), exposure_ns=int(e)))
    return out


class _Tracks:
    """Orientation tracks of one gyro at perturbed calibrations, integrated once per bias.

    :func:`~phonedeblur.motion.orientation_track` integrates ``ω − b`` and maps the gyro
    clock to the camera clock by ``t_cam = t_gyro − td``; the integration depends only on
    time *differences*, so a track at another td is the same quaternions on knot times
    shifted by the td change (bit-identical to integrating again). Focal, readout and
    exposure perturbations use the base track itself. So the 14 perturbations of
    :func:`kernel_cost` integrate the gyro 1 + 2 × (bias components with σ > 0) times (at most
    7), where they integrated it 15 times.
    """

    def __init__(self, gyro, R_cam_imu):
        self.gyro, self.C = gyro, R_cam_imu
        self._by_bias: dict = {}
        self.integrations = 0

    def at(self, cal: Calibration):
        key = tuple(float(b) for b in np.asarray(cal.bias_rad_s, float))
        if key not in self._by_bias:
            self._by_bias[key] = (int(cal.td_ns), orientation_track(self.gyro, cal, self.C))
            self.integrations += 1
        td0, tr = self._by_bias[key]
        if int(cal.td_ns) == td0:
            return tr
        return replace(tr, times_ns=tr.times_ns - np.int64(int(cal.td_ns) - td0))


def _offsets(track, K, frames, pts, readout_ns, exposure_factor, n_samples):
    """Offsets (F, P, n, 2) of every frame, NaN for frames the gyro does not cover."""
    out = np.full((len(frames), pts.shape[0], n_samples, 2), np.nan)
    for k, f in enumerate(frames):
        g = replace(f, exposure_ns=max(int(round(f.exposure_ns * exposure_factor)), 1)) if exposure_factor != 1.0 else f
        try:
            out[k] = kernel_trajectories(track, K, g, pts, readout_ns=int(round(readout_ns)), n_samples=n_samples)
        except (GyroCoverageError, ValidationError):
            pass
    return out


def kernel_cost(gyro: GyroSeries, R_cam_imu, K, width: int, height: int, frames, calibration: Calibration,
                sigma: dict, correlation: np.ndarray | None = None, *, sigmas: float = 2.0, max_frames: int = 40,
                n_samples: int = 16) -> KernelCost:
    """The ``sigmas``-sigma kernel and rectification error (px) implied by ``sigma`` (see the module).

    Parameters
    ----------
    gyro : GyroSeries
        The session's gyro (IMU frame, gyro clock).
    R_cam_imu : (3, 3)
        The axis mapping of the estimate.
    K : (3, 3)
        Intrinsics of the estimate (its focal is rescaled for the focal's perturbation).
    width, height : int
        Image size (px).
    frames : sequence of Frame or (timestamp_ns, exposure_ns)
        The session's frames (camera clock; exposures as the estimate used them).
    calibration : Calibration
        The estimate (td, readout, bias used; ``K`` gives the focal).
    sigma : dict
        One-sigmas by :data:`PARAMS` name (missing or 0: exact); ``exposure_rel`` is a
        fraction of the exposure.
    correlation : (6, 6) or (7, 7), optional
        Correlation of the parameters (:func:`stated_correlation`); the exposure is taken
        as uncorrelated when only 6×6 is given. Default: uncorrelated.
    sigmas : float
        The bound is this many sigmas (default 2).
    max_frames, n_samples : int
        Frames evaluated at most (evenly spread) and samples per kernel path.
    """
    fr = _frames(frames, height)
    if len(fr) > max_frames:
        fr = [fr[int(i)] for i in np.linspace(0, len(fr) - 1, max_frames).round()]
    K = np.asarray(K, float)
    pts = np.array([(a * (width - 1), b * (height - 1)) for b in (0.1, 0.5, 0.9) for a in (0.1, 0.5, 0.9)])
    rho = np.eye(len(PARAMS))
    if correlation is not None:
        c = np.asarray(correlation, float)
        rho[:c.shape[0], :c.shape[1]] = c
    f0 = 0.5 * (K[0, 0] + K[1, 1])
    tracks = _Tracks(gyro, R_cam_imu)

    def at(i: int | None, step: float):
        cal, Ki, ro, ef = calibration, K, float(calibration.readout_ns), 1.0
        if i == 0:
            cal = replace(cal, td_ns=int(round(cal.td_ns + step * 1e6)))
        elif i == 1:
            Ki = K.copy()
            Ki[:2, :2] *= (f0 + step) / f0
        elif i == 2:
            ro = max(ro + step * 1e6, 0.0)
        elif i in (3, 4, 5):
            b = np.array(cal.bias_rad_s, float)
            b[i - 3] += step
            cal = replace(cal, bias_rad_s=b)
        elif i == 6:
            ef = max(1.0 + step, 1e-3)
        return _offsets(tracks.at(cal), Ki, fr, pts, ro, ef, n_samples)

    base = at(None, 0.0)
    G, used = [], []
    for i, name in enumerate(PARAMS):
        s = float(sigma.get(name, 0.0) or 0.0)
        if not np.isfinite(s):
            s = 0.0
        if s <= 0:
            continue
        G.append(0.5 * (at(i, s) - at(i, -s)))
        used.append(i)
    ok = np.all(np.isfinite(base), axis=(1, 2, 3))
    for g in G:
        ok &= np.all(np.isfinite(g), axis=(1, 2, 3))
    if not np.any(ok):
        return KernelCost(float("nan"), float("nan"), {n: float("nan") for n in PARAMS}, sigmas, 0, -1)
    extent = np.linalg.norm(base[ok, :, -1] - base[ok, :, 0], axis=-1)
    blur = float(np.max(extent))
    if not G:
        return KernelCost(0.0, 0.0, {n: 0.0 for n in PARAMS}, sigmas, int(ok.sum()), -1, blur)

    def split(d):     # (F, P, n, 2) -> shape part (F, P, n, 2), displacement part (F, P, 1, 2)
        m = d.mean(axis=2, keepdims=True)
        return d - m, m - m.mean(axis=1, keepdims=True)

    parts = [split(g[ok]) for g in G]

    def bound(which: int, idx) -> np.ndarray:
        a = b = c = 0.0
        for x in idx:
            for y in idx:
                r = rho[used[x], used[y]]
                if r == 0.0:
                    continue
                gx, gy = parts[x][which], parts[y][which]
                a = a + r * gx[..., 0] * gy[..., 0]
                b = b + r * gx[..., 0] * gy[..., 1]
                c = c + r * gx[..., 1] * gy[..., 1]
        lam = 0.5 * (a + c) + np.sqrt(0.25 * (a - c) ** 2 + b * b)
        return sigmas * np.sqrt(np.maximum(lam, 0.0))

    allidx = list(range(len(used)))
    shape_b, shift_b = bound(0, allidx), bound(1, allidx)
    per_frame = np.maximum(shape_b.max(axis=(1, 2)), shift_b.max(axis=(1, 2)))
    frame_ids = np.flatnonzero(ok)
    per = {n: 0.0 for n in PARAMS}
    for x, i in enumerate(used):
        per[PARAMS[i]] = float(max(bound(0, [x]).max(), bound(1, [x]).max()))
    return KernelCost(float(shape_b.max()), float(shift_b.max()), per, sigmas, int(ok.sum()),
                      int(fr[frame_ids[int(np.argmax(per_frame))]].sequence), blur)
