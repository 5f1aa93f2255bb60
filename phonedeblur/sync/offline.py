"""Offline synchronisation of a session: :func:`synchronise` and its verdict.

Coarse initialisation (:mod:`.coarse`), EKF passes (:mod:`.ekf`) over the feature tracks
(:mod:`.tracks`), the exposure scan when the exposure is assumed, the verdict
(``good`` / ``weak_motion`` / ``failed``) with its reason and the split-half
cross-validation. See :mod:`phonedeblur.sync` for the overview.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from ..errors import GyroCoverageError
from ..job import Job, as_job
from ..model import Calibration, CameraModel, Session
from ..provenance import NAMES as PROVENANCE_NAMES
from ..provenance import SYNC_ESTIMATES, assumptions, gyro_coverage
from .coarse import CoarseResult, coarse_sync
from .config import EKFConfig, SyncConfig
from .ekf import STATE_NAMES, CalibrationEKF, calibration_from_state
from .reblur import reblur_pairs
from .tracks import track_frames
from .transfer import RawGyroTrack, predict_pairs, transfer_errors

__all__ = ["SyncResult", "synchronise", "feature_transfer_rms", "undistort_pairs", "VERDICTS"]

log = logging.getLogger(__name__)

VERDICTS = ("good", "weak_motion", "failed")




@dataclass(frozen=True)
class SyncResult:
    """Estimated calibration with its confidence.

    Attributes
    ----------
    calibration : Calibration
        ``source="estimated"``, ``std`` filled (``td_ns``, ``focal_px``, ``readout_ns``
        in their units, ``bias_rad_s`` a list of 3).
    R_cam_imu : (3, 3)
        The axis mapping used (detected if the recording's was wrong).
    verdict : {"good", "weak_motion", "failed"}
    reason : str
        Why the verdict is what it is (human-readable).
    residual_before_px, residual_after_px : float
        RMS feature-transfer error (px) with the nominal calibration and ``R_cam_imu`` of
        the session, and with the estimate.
    covariance : (6, 6)
        State covariance in the units of ``state_names`` (focal in px).
    state_names : tuple of str
    coarse : CoarseResult or None
    axes_detected : bool
    n_pairs, n_updates : int
        Frame pairs tracked; EKF updates made (last pass).
    accept_fraction : float
        Fraction of offered features that passed the gate (last pass).
    motion_rms_rad_s : float
        RMS camera rotation rate over the frames (weak-motion check).
    median_before_px, median_after_px : float
        Median transfer errors (robust companions of the RMS values).
    pairs : tuple of PairTracks
        The tracks used (for plots and diagnostics).
    assumptions : tuple of str
        The session's assumed values the estimate rests on (``provenance.*`` marked
        ``assumed``, see :mod:`phonedeblur.provenance`), those the sync estimates itself
        said so.
    coverage : str
        Which frames the gyro covers (frame indices); frames it does not cover are left out.
    exposure_ms, exposure_note : float, str
        The (median) exposure the estimate used and how it was obtained (stated, or
        estimated by the exposure scan when assumed).
    cross_validation : dict
        The block cross-validation (:func:`_block_jackknife`): the blocks' estimates,
        the jackknife standard errors (``jack_std``, units of ``state_names``), the
        held-out / in-sample / nominal transfer medians, and ``region_bias`` (how far the
        image regions disagree on the bias, :func:`_region_bias`).
    bias_observable : bool
        True only when the cross-validation ran and found the bias pinned down. False when the data do not pin the gyro bias to ``SyncConfig.accuracy["bias_rad_s"]``
        (a steady translation — walking — looks like a bias to a rotation-only model): the
        estimate is still used, its ``std`` says how little it is worth and ``bias_note``
        why; do not take it as the gyro's bias.
    bias_note : str
    kernel_cost : dict
        What the stated uncertainty costs the kernels (:class:`.kernel_cost.KernelCost`
        ``as_dict()`` plus ``tolerance_px``): ``px`` is the ``accuracy_sigmas``-sigma error of
        the kernel paths and the rectification over the session's frames; ``good`` needs
        it within ``SyncConfig.kernel_tolerance_px``. Empty when not judged (failed early).
    reblur : dict
        The like-with-like re-tracking (:func:`_reblur_passes`): per iteration the pairs
        kept, the fraction of features kept and the change of the estimate it made
        (units of ``state_names``); ``skipped`` when off.
    method : {"ekf", "coplanarity"}
        Which estimator the calibration and verdict come from: the rotation-only EKF, or
        the translation-tolerant coplanarity refinement (``SyncConfig.coplanar``), used
        only when the EKF failed and the refinement was judged ``good``.
    coplanar : dict
        The coplanarity stage when it ran (:func:`_coplanar_stage`): its estimate, one-sigmas,
        Sampson medians, cross-validation, verdict and reason, CPU seconds, and the EKF's
        verdict and reason it was run after; ``skipped`` otherwise.
    track_level : int or None
        The pyramid level the features were tracked at (``TrackConfig.track_level``
        resolved for the image width; None when the sync failed before tracking).
    variance_factor : float
        The a-posteriori variance factor of the residuals (:func:`_variance_factor`); the
        covariance is scaled by it only when it is above 1.
    accuracy : dict
        Whether ``accuracy_sigmas`` times the stated one-sigmas meet the issue's parameter
        accuracy (``SyncConfig.accuracy``): ``met``, the ``missed`` parameters and the
        bounds (``td_ms``, ``focal_rel``, ``readout_ms``). Reported, not required.
    """

    calibration: Calibration
    R_cam_imu: np.ndarray
    verdict: str
    reason: str
    residual_before_px: float
    residual_after_px: float
    covariance: np.ndarray
    state_names: tuple = STATE_NAMES
    coarse: CoarseResult | None = None
    axes_detected: bool = False
    n_pairs: int = 0
    n_updates: int = 0
    accept_fraction: float = 0.0
    motion_rms_rad_s: float = 0.0
    median_before_px: float = float("nan")
    median_after_px: float = float("nan")
    pairs: tuple = field(default=(), repr=False, compare=False)
    assumptions: tuple = ()
    coverage: str = ""
    exposure_ms: float = float("nan")
    exposure_note: str = ""
    cross_validation: dict = field(default_factory=dict)
    bias_observable: bool = False
    bias_note: str = "gyro bias not checked (no cross-validation ran)"
    kernel_cost: dict = field(default_factory=dict)
    accuracy: dict = field(default_factory=dict)
    variance_factor: float = 1.0
    reblur: dict = field(default_factory=dict)
    track_level: int | None = None
    method: str = "ekf"
    coplanar: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.verdict == "good"

    def summary(self) -> dict:
        """A JSON-friendly dict of the estimate and its confidence."""
        c = self.calibration
        return {"verdict": self.verdict, "reason": self.reason, "td_ms": c.td_ns / 1e6,
                "td_std_ms": c.std.get("td_ns", float("nan")) / 1e6, "focal_px": c.focal_px,
                "focal_std_px": c.std.get("focal_px", float("nan")), "readout_ms": c.readout_ns / 1e6,
                "readout_std_ms": c.std.get("readout_ns", float("nan")) / 1e6,
                "bias_rad_s": c.bias_rad_s.tolist(),
                "bias_std_rad_s": [c.std.get(f"bias_{a}_rad_s", float("nan")) for a in "xyz"],
                "R_cam_imu": np.asarray(self.R_cam_imu).tolist(), "axes_detected": self.axes_detected,
                "residual_before_px": self.residual_before_px, "residual_after_px": self.residual_after_px,
                "median_before_px": self.median_before_px, "median_after_px": self.median_after_px,
                "n_pairs": self.n_pairs, "n_updates": self.n_updates, "accept_fraction": self.accept_fraction,
                "motion_rms_rad_s": self.motion_rms_rad_s,
                "coarse_score": None if self.coarse is None else self.coarse.score,
                "coarse_runner_up_score": None if self.coarse is None else self.coarse.runner_up_score,
                "assumptions": list(self.assumptions), "coverage": self.coverage,
                "exposure_ms": self.exposure_ms, "exposure_note": self.exposure_note,
                "cross_validation": dict(self.cross_validation), "reblur": dict(self.reblur), "track_level": self.track_level,
                "bias_observable": self.bias_observable, "method": self.method,
                "coplanar": dict(self.coplanar),
                "bias_note": self.bias_note, "kernel_cost": dict(self.kernel_cost), "accuracy": dict(self.accuracy)}




# --------------------------------------------------------------------------- helpers
def _x0_std0(coarse: CoarseResult, nominal: Calibration, config: SyncConfig) -> tuple[np.ndarray, np.ndarray]:
    x0 = np.array([coarse.td_ns / 1e6, coarse.focal_px, nominal.readout_ns / 1e6, *coarse.bias_rad_s])
    s = np.asarray(config.init_std, dtype=np.float64).copy()
    s[1] *= coarse.focal_px
    if not config.estimate_readout:
        s[2] = 1e-6
    return x0, s


def feature_transfer_rms(pairs, track: RawGyroTrack, calibration: Calibration, R_cam_imu, cx: float,
                         cy: float) -> tuple[float, float]:
    """RMS and median (px) of the rotation-only transfer error of all tracked features."""
    e = transfer_errors(track, pairs, calibration.td_ns, calibration.focal_px, calibration.readout_ns,
                        calibration.bias_rad_s, np.asarray(R_cam_imu), cx, cy)
    if e.size == 0:
        return float("nan"), float("nan")
    return float(np.sqrt(np.mean(e ** 2))), float(np.median(e))


def _motion_rms(track: RawGyroTrack, pairs, td_ns: float, bias) -> float:
    if not pairs or len(track) < 2:
        return 0.0
    t0 = pairs[0].t0_ns + td_ns
    t1 = pairs[-1].t1_ns + td_ns
    m = (track.times_ns >= t0) & (track.times_ns <= t1)
    if m.sum() < 2:
        return 0.0
    w = track.omega[m] - np.asarray(bias)
    return float(np.sqrt(np.mean(np.sum(w ** 2, axis=1))))


def _run_pass(ekf: CalibrationEKF, pairs, track: RawGyroTrack, job: Job | None = None,
              stage: str = "ekf") -> tuple[int, int, int]:
    """One EKF pass over ``pairs``; returns (updates, offered, accepted)."""
    job = as_job(job)
    n_up = n_off = n_acc = 0
    prev_t = None
    for k, p in enumerate(pairs):
        job.check(f"in the EKF at frame pair {k} of {len(pairs)}")
        if not ekf.covers(p, track, margin_ms=2.0):
            continue
        dt = 0.0 if prev_t is None else (p.t1_ns - prev_t) * 1e-9
        prev_t = p.t1_ns
        ekf.predict(dt)
        try:
            info = ekf.update(p, track)
        except GyroCoverageError:   # a finite-difference step left the gyro span: skip the pair
            continue
        n_off += info.n_offered
        n_acc += info.n_accepted
        n_up += info.n_accepted > 0 and not info.skipped
        if k % 10 == 0:
            job.progress(stage, k + 1, len(pairs))
    return n_up, n_off, n_acc


def _variance_factor(config: EKFConfig, residuals: np.ndarray) -> float:
    """A-posteriori variance factor: mean squared gated residual / σ² at the final estimate.

    ``residuals`` (M, 2) are the transfer errors of all features under the estimate; those
    with a norm above ``max(√gate_chi2, 3)·σ`` are left out (the gate's outliers).
    The caller applies it only when it widens (``P·max(1, factor)``): residuals far below
    ``pixel_sigma_px`` (0.05–0.33 px RMS on the simulator) would shrink the one-sigmas
    3–13× while the errors are dominated by what per-feature noise does not describe
    (errors shared by the features of a pair and by neighbouring pairs, model
    approximations); measured on the live link, ``benchmarks/live_sync_coverage.py``
    (issue 23), where the shrunk σ covered 17–67 % of the errors at 2σ.
    """
    lim = max(np.sqrt(config.gate_chi2), 3.0) * config.pixel_sigma_px
    r = residuals[np.linalg.norm(residuals, axis=1) < lim] if residuals.size else residuals
    n = 2 * r.shape[0]
    if n < 10:
        return 1.0
    return max(float(np.sum(r ** 2)) / n / config.pixel_sigma_px ** 2, 1e-3)


def _rms_median(err: np.ndarray) -> tuple[float, float]:
    if err.size == 0:
        return float("nan"), float("nan")
    return float(np.sqrt(np.mean(err ** 2))), float(np.median(err))


def _assess(config: SyncConfig, coarse: CoarseResult, cal: Calibration, n_pairs: int, accept: float,
            rms_rate: float, before: float, after: float, med_before: float = float("nan"),
            med_after: float = float("nan"), nominal: Calibration | None = None,
            frame_period_ns: float = float("nan"), features_per_pair: float = float("nan"),
            max_features: int = 0) -> tuple[str, str]:
    if n_pairs < config.min_pairs:
        return "failed", f"only {n_pairs} frame pairs with tracks (need {config.min_pairs})"
    if not np.isfinite(coarse.score) or coarse.score < config.min_coarse_score:
        return "failed", (f"image motion does not match the gyro for any td in ±{config.search_ms:.0f} ms "
                          f"and axis mapping (best explained fraction {coarse.score:.2f} < "
                          f"{config.min_coarse_score})")
    if accept < config.min_accept_fraction:
        few = ""
        if np.isfinite(features_per_pair) and max_features and features_per_pair < 0.5 * max_features:
            few = (f"; only {features_per_pair:.0f} tracked features per pair (median; up to {max_features} are "
                   f"detected per frame): frames with little texture or strong blur track poorly")
        return "failed", f"only {accept:.0%} of the tracked features agree with the estimate (gating){few}"
    k = config.max_worse
    if np.isfinite(before) and np.isfinite(after) and after > before * k:
        return "failed", (f"the estimate transfers features worse than nominal: RMS {before:.2f} → {after:.2f} px "
                          f"(median {med_before:.2f} → {med_after:.2f} px)")
    if np.isfinite(med_before) and np.isfinite(med_after) and med_after > med_before * k:
        return "failed", (f"the estimate transfers the bulk of the features worse than nominal: median "
                          f"{med_before:.2f} → {med_after:.2f} px (RMS {before:.2f} → {after:.2f} px)")
    implausible = []
    ro_sd = cal.std.get("readout_ns", 0.0)
    if (config.estimate_readout and np.isfinite(frame_period_ns) and frame_period_ns > 0
            and cal.readout_ns - 3 * ro_sd > frame_period_ns):
        implausible.append(f"readout {cal.readout_ns / 1e6:.1f} ± {ro_sd / 1e6:.1f} ms is longer than the frame "
                           f"period {frame_period_ns / 1e6:.1f} ms")
    if nominal is not None:
        db = np.asarray(cal.bias_rad_s) - np.asarray(nominal.bias_rad_s)
        if np.max(np.abs(db)) > config.max_bias_rad_s:
            implausible.append(f"gyro bias {np.round(cal.bias_rad_s, 4).tolist()} rad/s differs from the nominal by "
                               f"up to {np.max(np.abs(db)):.3f} rad/s (> {config.max_bias_rad_s}, more than a phone "
                               f"gyro's offset)")
    if implausible:
        return "failed", ("implausible estimate: " + "; ".join(implausible) + ": the rotation-only model is "
                          "absorbing something else (parallax, moving objects, frame mapping); transfer RMS "
                          f"{before:.2f} → {after:.2f} px, median {med_before:.2f} → {med_after:.2f} px")
    if rms_rate < config.min_rate_rad_s:
        return "weak_motion", (f"camera rotation RMS {rms_rate:.3f} rad/s < {config.min_rate_rad_s} rad/s: "
                               "too little motion to observe the calibration")
    ms = config.max_std
    s = cal.std
    problems = []
    if s.get("td_ns", 0) / 1e6 > ms["td_ms"]:
        problems.append(f"td std {s['td_ns'] / 1e6:.2f} ms > {ms['td_ms']} ms")
    if s.get("focal_px", 0) / cal.focal_px > ms["focal_rel"]:
        problems.append(f"focal std {100 * s['focal_px'] / cal.focal_px:.1f} % > {100 * ms['focal_rel']:.0f} %")
    if config.estimate_readout and s.get("readout_ns", 0) / 1e6 > ms["readout_ms"]:
        problems.append(f"readout std {s['readout_ns'] / 1e6:.2f} ms > {ms['readout_ms']} ms")
    if problems:
        return "weak_motion", ("too little signal to pin the calibration: " + "; ".join(problems) +
                               f" (camera rotation RMS {rms_rate:.3f} rad/s over {n_pairs} frame pairs)")
    return "good", (f"explained fraction {coarse.score:.3f}, {accept:.0%} features accepted, transfer RMS "
                    f"{before:.2f} → {after:.2f} px, median {med_before:.2f} → {med_after:.2f} px")


def _finish(config, coarse, ekf, pairs, track, session_cal, session_C, cx, cy, n_updates, offered, accepted,
            axes_detected):
    x = ekf.x
    pred, obs, _ = predict_pairs(track, pairs, x[0] * 1e6, x[1], max(x[2], 0.0) * 1e6, x[3:6], ekf.C, cx, cy)
    res = obs - pred
    factor = _variance_factor(ekf.config, res)
    P = ekf.P * max(1.0, factor)
    cal = calibration_from_state(x, P)
    before, med_b = feature_transfer_rms(pairs, track, session_cal, session_C, cx, cy)
    after, med_a = _rms_median(np.linalg.norm(res, axis=1))
    accept = accepted / offered if offered else 0.0
    rate = _motion_rms(track, pairs, cal.td_ns, cal.bias_rad_s)
    steps = [(p.t1_ns - p.t0_ns) / (p.index1 - p.index0) for p in pairs if p.index1 > p.index0]
    period = float(np.median(steps)) if steps else float("nan")
    n_feat = float(np.median([len(p) for p in pairs])) if pairs else float("nan")
    verdict, reason = _assess(config, coarse, cal, len(pairs), accept, rate, before, after, med_b, med_a,
                              session_cal, period, n_feat, int(config.tracking.max_features))
    log.info("sync %s: %s", verdict, reason)
    return SyncResult(calibration=cal, R_cam_imu=ekf.C.copy(), verdict=verdict, reason=reason,
                      residual_before_px=before, residual_after_px=after, covariance=P, coarse=coarse,
                      axes_detected=axes_detected, n_pairs=len(pairs), n_updates=n_updates,
                      accept_fraction=accept, motion_rms_rad_s=rate, median_before_px=med_b,
                      median_after_px=med_a, pairs=tuple(pairs), variance_factor=float(factor))


def _failed(reason: str, session_cal: Calibration, C, pairs=(), coarse=None) -> SyncResult:
    cal = Calibration(td_ns=session_cal.td_ns, focal_px=session_cal.focal_px, readout_ns=session_cal.readout_ns,
                      bias_rad_s=session_cal.bias_rad_s, source="estimated", std={})
    return SyncResult(calibration=cal, R_cam_imu=np.asarray(C), verdict="failed", reason=reason,
                      residual_before_px=float("nan"), residual_after_px=float("nan"),
                      covariance=np.full((6, 6), np.nan), coarse=coarse, n_pairs=len(pairs), pairs=tuple(pairs))


def _coarse(config: SyncConfig, pairs, track, camera: CameraModel, nominal: Calibration, C) -> CoarseResult:
    return coarse_sync(pairs, track, cx=camera.K[0, 2], cy=camera.K[1, 2], width=camera.width,
                       nominal_focal_px=nominal.focal_px, readout_ns=nominal.readout_ns, R_cam_imu=C,
                       search_ns=config.search_ms * 1e6, step_ns=config.search_step_ms * 1e6,
                       detect_axes=config.detect_axes, axis_margin=config.axis_margin)


# --------------------------------------------------------------------------- offline
def synchronise(session: Session, config: SyncConfig = SyncConfig(), *, job: Job | None = None) -> SyncResult:
    """Estimate td, focal, readout and gyro bias (and the axis mapping) of a session.

    Parameters
    ----------
    session : Session
        Frames and gyro; its ``calibration`` and ``camera`` are the nominal guess (only
        the readout guess and the principal point are used directly; td and focal come
        from the coarse search).
    config : SyncConfig
    job : Job, optional
        Progress as ``(stage, done, total)`` with stages ``"tracking"`` (frames),
        ``"coarse"`` (0 or 1) and ``"ekf pass k/n"`` (frame pairs); cancellation is checked
        once per frame and per frame pair and raises :class:`~phonedeblur.errors.Cancelled`.

    Returns
    -------
    SyncResult
        Never raises for bad data: an unusable session gives ``verdict="failed"`` and
        the reason (a session with no gyro at all, too few frames, a gyro that covers too
        few frames — said in frame indices). Frames outside the gyro's span (at the
        nominal td) are left out and the reason says which. ``assumptions`` lists the
        session's assumed values the estimate rests on, ``coverage`` the frames the gyro
        covers.

    Examples
    --------
    >>> from phonedeblur.simulate import SimConfig, simulate_session
    >>> s, _ = simulate_session("astronaut", SimConfig(width=320, height=240, n_frames=60,
    ...                         focal_px=300, exposure_ns=8_000_000, nominal_td_ns=0))
    >>> r = synchronise(s)
    >>> r.verdict, abs(r.calibration.td_ns - s.truth.calibration.td_ns) < 2_000_000
    ('good', True)
    """
    notes = _assumption_notes(session.metadata)
    try:
        res = _synchronise(session, config, job)
    except GyroCoverageError as e:
        # a pair window left the gyro span (td or readout moved far): say where, in frames
        cov = gyro_coverage(session)
        res = _failed(f"the gyro does not cover the frames the estimate needs ({cov.describe()}): {e}",
                      session.calibration, session.device.R_cam_imu)
    from dataclasses import replace
    if not res.coverage:
        res = replace(res, coverage=gyro_coverage(session).describe())
    return replace(res, assumptions=notes)


def _assumption_notes(metadata: dict) -> tuple:
    """The assumed values a sync rests on, as text (estimated ones said so)."""
    out = []
    for name, detail in assumptions(metadata).items():
        label = PROVENANCE_NAMES.get(name, name)
        if name in SYNC_ESTIMATES:
            out.append(f"{label}: {detail} (only the starting point: estimated here)")
        else:
            out.append(f"{label}: {detail}")
    return tuple(out)


def _synchronise(session: Session, config: SyncConfig, job: Job | None) -> SyncResult:
    from dataclasses import replace

    C = session.device.R_cam_imu
    cam = session.camera
    config = replace(config, tracking=config.tracking.for_width(cam.width))   # "auto" → this size's level
    cx, cy = cam.K[0, 2], cam.K[1, 2]
    nominal = session.calibration
    if len(session.gyro) < 2:
        return _failed(f"the session has {len(session.gyro)} gyro samples", nominal, C)
    if len(session.frames) < 3:
        return _failed(f"the session has {len(session.frames)} frames (need at least 3)", nominal, C)
    cov = gyro_coverage(session)
    frames = session.frames
    if not cov.complete:
        if cov.n_covered < 3:
            return _failed(f"{cov.describe()}: need at least 3 frames inside the gyro's span "
                           f"(record the gyro over the whole video, or check the clocks: the nominal td is "
                           f"{nominal.td_ns / 1e6:.1f} ms)", nominal, C)
        frames = tuple(f for f, ok in zip(frames, cov.covered) if ok)
        log.warning("sync: %s; the others are left out", cov.describe())

    job = as_job(job)
    raw = track_frames(frames, config.tracking, job=job)
    n_tracked = len(raw)
    raw = [p for p in raw if len(p) >= config.ekf.min_features]
    pairs = undistort_pairs(raw, cam)
    track = RawGyroTrack.from_gyro(session.gyro)
    if len(pairs) < config.min_pairs:
        if len(pairs) == len(frames) - 1:
            why = (f"every pair of the {len(frames)} frames tracked, but the sync needs {config.min_pairs} "
                   f"pairs (SyncConfig.min_pairs, `sync --min-pairs`): calibrate the phone on a longer recording "
                   f"(`phonedeblur calibrate LONG.mcap --save-profile P.json`, then `sync --profile P.json`), or "
                   f"lower min_pairs and let the uncertainties decide")
        else:
            why = (f"{n_tracked - len(pairs)} of {n_tracked} pairs had fewer than {config.ekf.min_features} "
                   f"tracked features (need {config.min_pairs} pairs): blur, no texture or no overlap")
        return _failed(f"only {len(pairs)} usable frame pairs: {why}", nominal, C, pairs)
    job.progress("coarse", 0, 1)
    coarse = _coarse(config, pairs, track, cam, nominal, C)
    job.progress("coarse", 1, 1)
    if not np.isfinite(coarse.score) or coarse.score < config.min_coarse_score:
        r = _failed(f"image motion does not match the gyro for any td in ±{config.search_ms:.0f} ms and axis "
                    f"mapping (best explained fraction {coarse.score:.2f} < {config.min_coarse_score})",
                    nominal, coarse.R_cam_imu, pairs, coarse)
        before, med_b = feature_transfer_rms(pairs, track, nominal, C, cx, cy)
        from dataclasses import replace
        return replace(r, residual_before_px=before, median_before_px=med_b, axes_detected=coarse.axes_detected)
    x0, std0 = _x0_std0(coarse, nominal, config)
    ekf = None
    n_up = off = acc = 0
    passes = max(1, int(config.passes))
    stride = max(1, int(config.early_pass_stride))
    for k in range(passes):
        ekf = CalibrationEKF(x0, std0, coarse.R_cam_imu, cx, cy, config.ekf)
        use = pairs if k == passes - 1 else pairs[::stride]
        n_up, off, acc = _run_pass(ekf, use, track, job, f"ekf pass {k + 1}/{passes}")
        x0 = ekf.x
        if not config.estimate_readout:
            x0[2] = nominal.readout_ns / 1e6
        log.info("EKF pass %d: x = %s", k + 1, np.array2string(ekf.x, precision=5))
    from dataclasses import replace
    stated_ms = float(np.median([f.exposure_ns for f in frames])) / 1e6
    exp_note, exp_problem, factor, exp_spread = f"stated {stated_ms:.3g} ms", "", 1.0, (0.0, 0.0, 0.0, 0.0)
    assumed_exposure = "exposure" in assumptions(session.metadata)
    if config.estimate_exposure == "always" or (config.estimate_exposure == "auto" and assumed_exposure):
        factor, exp_note, exp_problem, best, exp_spread = _exposure_scan(config, ekf, pairs, track, cx, cy, std0,
                                                                         job, stated_ms)
        if best is not None:
            ekf, n_up, off, acc = best
            pairs = _with_exposure(pairs, factor)
    reblur = {"skipped": "off (SyncConfig.reblur.iterations = 0)"}
    if int(config.reblur.iterations) > 0:
        rb = _reblur_passes(config, ekf, frames, raw, cam, track, job, factor, std0)
        reblur = rb["info"]
        if rb.get("result") is not None:
            ekf, n_up, off, acc = rb["result"]
            pairs = rb["pairs"]
    scale = {"skipped": "not run (SyncConfig.scale_check)"}
    if config.scale_check:
        scale = _scale_check(config, ekf, frames, cam, track, job, factor, std0)
        if scale.get("adopted"):       # the coarser tracks' estimate (see _scale_check)
            ekf, n_up, off, acc = scale.pop("result")
            pairs = scale.pop("pairs_list")
        scale.pop("result", None)
        scale.pop("pairs_list", None)
    res = _finish(config, coarse, ekf, pairs, track, nominal, C, cx, cy, n_up, off, acc, coarse.axes_detected)
    res = replace(res, exposure_ms=stated_ms * factor, exposure_note=exp_note, reblur=reblur,
                  track_level=int(config.tracking.track_level))
    exposure_sigma_rel = 0.0
    if exp_spread != (0.0, 0.0, 0.0, 0.0):      # the exposure's ambiguity is part of the stated uncertainty
        exposure_sigma_rel = 0.5 * (exp_spread[3] - exp_spread[2]) / max(stated_ms * factor, 1e-6)
        c = res.calibration
        std = dict(c.std, td_ns=max(c.std.get("td_ns", 0.0), 0.5e6 * exp_spread[0]),
                   focal_px=max(c.std.get("focal_px", 0.0), 0.5 * exp_spread[1] * c.focal_px))
        res = replace(res, calibration=replace(c, std=std))
    if res.verdict == "good" and np.isfinite(coarse.score) and coarse.score < config.min_good_score:
        res = replace(res, verdict="failed", reason=(
            f"the camera rotation explains only {coarse.score:.1%} of the image motion (a good calibration needs "
            f"{config.min_good_score:.0%}): the rest is parallax of a close scene or moving objects, which the "
            f"rotation-only estimate absorbs in part; {res.reason}"))
    frame_times = [(f.timestamp_ns, int(round(f.exposure_ns * factor))) for f in frames]
    res = _judge(config, res, ekf, pairs, track, nominal, C, cam, std0, job, session.gyro, frame_times,
                 exposure_sigma_rel, exp_problem, scale)
    res = _coplanar_stage(config, res, ekf, pairs, track, nominal, cam, job, session.gyro, frame_times,
                          exposure_sigma_rel, exp_problem)
    if not cov.complete:
        from dataclasses import replace
        res = replace(res, reason=f"{res.reason}; {cov.describe()}, the others left out")
    return res



def undistort_pairs(pairs, camera: CameraModel) -> list:
    """Tracked positions moved to ideal (undistorted) pixels when the camera states a distortion.

    ``cv2.undistortPoints`` with the camera's ``K`` and OpenCV coefficients, re-projected
    with the same ``K``, so the rotation-only model (a pinhole) applies. The row times
    then use the undistorted row, which differs from the sensor row by the distortion's
    vertical shift (a few pixels at the corners: a few µs of readout per pixel).
    """
    if camera.distortion is None:
        return list(pairs)
    import cv2
    from dataclasses import replace

    d = np.asarray(camera.distortion, np.float64).ravel()
    if d.size < 4:
        d = np.concatenate([d, np.zeros(4 - d.size)])
    K = camera.K
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-6)

    def und(p):
        if p.shape[0] == 0:
            return p
        return cv2.undistortPoints(p.reshape(-1, 1, 2).astype(np.float64), K, d, None, None, K, crit).reshape(-1, 2)
    return [replace(p, pts0=und(p.pts0), pts1=und(p.pts1)) for p in pairs]


# --------------------------------------------------------------------------- exposure, cross-validation
def _with_exposure(pairs, factor: float) -> list:
    """The pairs with every stated exposure multiplied by ``factor``."""
    if factor == 1.0:
        return list(pairs)
    from dataclasses import replace
    return [replace(p, exposure0_ns=max(int(round(p.exposure0_ns * factor)), 1),
                    exposure1_ns=max(int(round(p.exposure1_ns * factor)), 1)) for p in pairs]


def _pass_from(config: SyncConfig, x0, std0, C, cx, cy, pairs, track, job, stage):
    ekf = CalibrationEKF(np.asarray(x0, float).copy(), std0, C, cx, cy, config.ekf)
    n_up, off, acc = _run_pass(ekf, pairs, track, job, stage)
    return ekf, n_up, off, acc


def _robust_cost(config: SyncConfig, ekf: CalibrationEKF, pairs, track, cx, cy) -> tuple[float, int]:
    """Mean squared transfer error (px²), each error truncated at 3 px: outliers count as 9."""
    x = ekf.x
    pred, obs, _ = predict_pairs(track, pairs, x[0] * 1e6, x[1], max(x[2], 0.0) * 1e6, x[3:6], ekf.C, cx, cy)
    e2 = np.minimum(np.sum((pred - obs) ** 2, axis=1), 9.0)
    return (float(np.mean(e2)) if e2.size else float("inf")), int(e2.size)


def _exposure_scan(config: SyncConfig, ekf: CalibrationEKF, pairs, track, cx, cy, std0, job, stated_ms: float):
    """Scan the exposure when it is assumed: the orientation is averaged over each row's
    exposure (:meth:`~.transfer.RawGyroTrack.window_mean`), so the exposure shifts the
    effective observation time by half its error (td absorbs it) and low-passes the
    tremor (the focal absorbs that). For every factor of ``config.exposure_factors``
    (exposures within 0.3 ms … the frame period) one EKF pass from the current estimate
    gives a truncated mean squared transfer error; the best factor (parabola in log
    factor) is used. If factors whose cost is within the statistical noise of the best
    (``max(1 %, 3·√(2/N))``) give td spread > ``max_std["td_ms"]`` or focal spread >
    ``max_std["focal_rel"]``, the exposure is not determined by the data: the estimate
    rests on the assumption and the verdict cannot be ``good``.

    The interval of exposures that fit is the union of the grid factors within the
    tolerance and the part of the parabola within it (a grid step is a factor ~1.25, so
    one factor alone within the tolerance does not mean a sharp minimum); td and focal
    are interpolated over that interval, and their spread there (``td_ms``, relative
    focal) must stay within ``SyncConfig.accuracy`` for a ``good`` verdict; half of it
    joins the stated one-sigma.

    Returns ``(factor, note, problem, (ekf, n_up, off, acc) or None, (td_spread_ms, focal_spread_rel,
    exposure_lo_ms, exposure_hi_ms))``.
    """
    steps = [(p.t1_ns - p.t0_ns) / (p.index1 - p.index0) for p in pairs if p.index1 > p.index0]
    period_ms = float(np.median(steps)) / 1e6 if steps else 33.0
    cands = sorted({f for f in config.exposure_factors if 0.3 <= stated_ms * f <= period_ms} | {1.0})
    x0 = ekf.x
    runs = []
    for f in cands:
        pf = _with_exposure(pairs, f)
        r = _pass_from(config, x0, std0, ekf.C, cx, cy, pf, track, job, f"exposure scan x{f:g}")
        cost, n = _robust_cost(config, r[0], pf, track, cx, cy)
        runs.append((f, cost, n, r))
    costs = np.array([c for _, c, _, _ in runs])
    k = int(np.argmin(costs))
    n = runs[k][2]
    tol = max(0.01, 3.0 * np.sqrt(2.0 / max(n, 1)))
    lf = np.log([r[0] for r in runs])
    f_best = runs[k][0]
    lo = hi = lf[k]
    if 0 < k < len(runs) - 1:        # parabola through the neighbours in log factor
        a, b, c = np.polyfit(lf[k - 1:k + 2], costs[k - 1:k + 2], 2)
        if a > 0:
            l_star = float(np.clip(-b / (2 * a), lf[k - 1], lf[k + 1]))
            f_best = float(np.exp(l_star))
            # where the parabola stays within the noise tolerance of its minimum
            c_min = c - b * b / (4 * a)
            half = np.sqrt(max(c_min, 0.0) * tol / a)
            lo, hi = max(l_star - half, lf[k - 1]), min(l_star + half, lf[k + 1])
    near = [j for j, r in enumerate(runs) if r[1] <= costs[k] * (1 + tol)]
    lo, hi = min(lo, lf[near[0]]), max(hi, lf[near[-1]])
    tds = np.array([r[3][0].x[0] for r in runs])
    fs = np.array([r[3][0].x[1] for r in runs])
    grid = np.unique(np.r_[lo, hi, lf[(lf > lo) & (lf < hi)]])   # td, focal interpolated over [lo, hi]
    td_in, f_in = np.interp(grid, lf, tds), np.interp(grid, lf, fs)
    td_spread, f_spread = float(np.ptp(td_in)), float(np.ptp(f_in) / np.median(f_in))
    e_lo, e_hi = stated_ms * float(np.exp(lo)), stated_ms * float(np.exp(hi))
    problem = ""
    acc = config.accuracy
    if td_spread > acc["td_ms"] or f_spread > acc["focal_rel"]:
        problem = (f"the exposure is assumed ({stated_ms:.3g} ms) and the tracks do not pin it down: exposures "
                   f"{e_lo:.3g}–{e_hi:.3g} ms fit equally well and move td by {td_spread:.2f} ms and the focal by "
                   f"{100 * f_spread:.1f} % (a good calibration promises {acc['td_ms']:g} ms, "
                   f"{100 * acc['focal_rel']:g} %); give the exposure (import --exposure-ms) or use a recorder that "
                   f"logs it")
    best = _pass_from(config, x0, std0, ekf.C, cx, cy, _with_exposure(pairs, f_best), track, job,
                      "exposure scan best") if f_best != 1.0 else None
    note = (f"assumed {stated_ms:.3g} ms; estimated {stated_ms * f_best:.3g} ms from the tracks "
            f"(fits within noise: {e_lo:.3g}–{e_hi:.3g} ms, moving td by {td_spread:.2f} ms and the focal by "
            f"{100 * f_spread:.1f} %)")
    log.info("exposure scan: %s", note)
    return f_best, note, problem, best, (td_spread, f_spread, e_lo, e_hi)


def _block_jackknife(config: SyncConfig, ekf: CalibrationEKF, pairs, track, nominal: Calibration, C, cx, cy,
                     std0, job) -> dict:
    """Delete-one-block jackknife and held-out transfer (K-fold cross-validation in time).

    The pairs are cut into ``K = config.cv_blocks`` contiguous blocks in time (no frame
    pair in two blocks). For each block ``k`` one EKF pass from the estimate over the
    *other* blocks gives ``x₋ₖ``; its transfer errors on block ``k`` (which it never saw)
    are the held-out errors. The spread of the ``x₋ₖ`` is the delete-one jackknife
    standard error (Efron & Tibshirani 1993, §11.2; blocks of consecutive pairs keep the
    errors that persist over a block — parallax, a moving object — inside one block, so
    they count as one sample, not many, as in Künsch 1989):

    ``σ²_jack = (K−1)/K · Σₖ (x₋ₖ − x̄)²``

    It measures what the EKF's covariance cannot: how much the estimate moves when part
    of the recording is left out, whatever the cause (tracking noise, translation
    parallax or moving objects that correlate with the rotation over a short recording, a
    clock that drifts). Returns per-state ``jack_std`` (units of ``STATE_NAMES``), the
    per-block estimates, and the held-out / in-sample / nominal transfer medians (px) on
    the same features.
    """
    K = int(config.cv_blocks)
    n = len(pairs)
    if K < 3 or n < 2 * K:
        return {"skipped": f"too few pairs for {K}-block cross-validation ({n}, need {2 * K})"}
    edges = np.linspace(0, n, K + 1).round().astype(int)
    blocks = [list(pairs[edges[k]:edges[k + 1]]) for k in range(K)]
    x_full = ekf.x.copy()
    xs, held, insample, nom = [], [], [], []
    for k in range(K):
        train = [p for j, b in enumerate(blocks) if j != k for p in b]
        e = _pass_from(config, x_full, std0, ekf.C, cx, cy, train, track, job, f"cross-validation {k + 1}/{K}")[0]
        x = e.x.copy()
        xs.append(x)
        held.append(transfer_errors(track, blocks[k], x[0] * 1e6, x[1], max(x[2], 0.0) * 1e6, x[3:6], ekf.C, cx, cy))
        insample.append(transfer_errors(track, blocks[k], x_full[0] * 1e6, x_full[1], max(x_full[2], 0.0) * 1e6,
                                        x_full[3:6], ekf.C, cx, cy))
        nom.append(transfer_errors(track, blocks[k], nominal.td_ns, nominal.focal_px, nominal.readout_ns,
                                   nominal.bias_rad_s, np.asarray(C), cx, cy))
    X = np.array(xs)
    jack = np.sqrt((K - 1) / K * np.sum((X - X.mean(axis=0)) ** 2, axis=0))
    cat = lambda a: np.concatenate(a) if a else np.zeros(0)  # noqa: E731
    med = lambda a: float(np.median(a)) if a.size else float("nan")  # noqa: E731
    h, i, m = cat(held), cat(insample), cat(nom)
    return {"blocks": K, "pairs": [len(b) for b in blocks], "jack_std": jack.tolist(),
            "td_ms": X[:, 0].tolist(), "focal_px": X[:, 1].tolist(), "readout_ms": X[:, 2].tolist(),
            "bias_rad_s": X[:, 3:6].tolist(),
            "heldout_median_px": med(h), "insample_median_px": med(i), "nominal_median_px": med(m)}


def _region_bias(track, pairs, x, C, cx: float, cy: float, width: float, height: float, grid=(3, 3)) -> dict:
    """How far the image regions disagree on the gyro bias (rad/s), at the estimate ``x``.

    A gyro bias ``b`` is a rotation: it moves every feature by ``≈ f·(b_y, −b_x)·Δt`` (the
    small-angle flow of a rotation about the camera's y and x axes, DESIGN.md's OpenCV
    frame), the same everywhere in the image. A steady translation ``v`` moves a feature
    at depth ``Z`` by ``f·v·Δt/Z``: the same everywhere only if the scene is one plane.
    So, per cell of a ``grid`` over the image, the median of the transfer residual per
    second of pair span, divided by the focal, is the bias correction that cell asks
    for (rad/s, camera axes); if cells ask for corrections that differ by more than the
    bias accuracy wanted, the "bias" is absorbing parallax and is not observable here.
    Returns the per-cell corrections and their spread ``max − min`` over cells with at
    least 20 features (per axis, rad/s).
    """
    pred, obs, which = predict_pairs(track, pairs, x[0] * 1e6, x[1], max(x[2], 0.0) * 1e6, x[3:6], C, cx, cy)
    if pred.shape[0] == 0:
        return {"spread_rad_s": float("nan"), "cells": []}
    dt = np.array([(pairs[k].t1_ns - pairs[k].t0_ns) * 1e-9 for k in which])
    rate = (obs - pred) / np.maximum(dt, 1e-3)[:, None] / float(x[1])   # rad/s: (u, v) flow ↔ (b_y, -b_x)
    gx = np.clip((obs[:, 0] / max(width, 1) * grid[0]).astype(int), 0, grid[0] - 1)
    gy = np.clip((obs[:, 1] / max(height, 1) * grid[1]).astype(int), 0, grid[1] - 1)
    cells = []
    for a in range(grid[0]):
        for b in range(grid[1]):
            m = (gx == a) & (gy == b)
            if m.sum() >= 20:
                cells.append(np.median(rate[m], axis=0))
    if len(cells) < 2:
        return {"spread_rad_s": float("nan"), "cells": [c.tolist() for c in cells]}
    c = np.array(cells)
    spread = float(np.max(c.max(axis=0) - c.min(axis=0)))
    return {"spread_rad_s": spread, "cells": c.tolist()}


def _check_level(config: SyncConfig, width: int) -> int | None:
    """The pyramid level of the tracking-scale check: one coarser than ``tracking.track_level``
    if the image stays at least 100 px wide there (enough corners for ``min_pairs`` pairs), else
    None (not run). Not finer: the blur-localisation error grows at finer scales (measured:
    full-resolution tracks put the focal 1–4 % further off than half-resolution ones on
    the 480×320 default pipeline sessions), so a finer check measures mostly its own error."""
    lvl = int(config.tracking.track_level)
    if lvl + 1 <= 4 and width / 2 ** (lvl + 1) >= 100:
        return lvl + 1
    return None


def _passes(config: SyncConfig, x0, std0, C, cx, cy, pairs, track, job, stage):
    """``config.passes`` re-linearised EKF passes from ``x0`` (the early ones over every
    ``early_pass_stride``-th pair, the last over all), as the main estimate runs them."""
    passes = max(1, int(config.passes))
    x = np.asarray(x0, float)
    r = None
    for k in range(passes):
        use = pairs if k == passes - 1 else pairs[::max(1, int(config.early_pass_stride))]
        r = _pass_from(config, x, std0, C, cx, cy, use, track, job, f"{stage} pass {k + 1}/{passes}")
        x = r[0].x
        if not config.estimate_readout:
            x[2] = x0[2]
    return r


def _reblur_passes(config: SyncConfig, ekf: CalibrationEKF, frames, raw, cam: CameraModel, track, job,
                   factor: float, std0) -> dict:
    """Re-track like with like at the current estimate and estimate again, ``reblur.iterations`` times.

    ``raw`` are the plain tracks in sensor pixels (before :func:`undistort_pairs`). Each
    iteration renders every feature's kernels at the current estimate, re-tracks its
    ``pts1`` between the re-blurred patches (:func:`.reblur.reblur_pairs`) and runs the
    EKF passes (:func:`_passes`) from the current estimate over them. Returns
    ``{"result": (ekf, n_up, off, acc) or None, "pairs": the undistorted pairs used,
    "info": a JSON-friendly summary}``; ``result`` is None (the plain estimate stays) when
    fewer than ``min_pairs`` pairs keep ``ekf.min_features`` features.
    """
    cx, cy = cam.K[0, 2], cam.K[1, 2]
    cur, out = ekf, None
    pairs = None
    steps = []
    for it in range(int(config.reblur.iterations)):
        x = cur.x
        rb = reblur_pairs(frames, raw, track, x[0] * 1e6, x[1], max(x[2], 0.0) * 1e6, x[3:6], cur.C, cx, cy,
                          config.tracking, config.reblur, factor, cam)
        kept = [p for p in rb if len(p) >= config.ekf.min_features]
        n_in, n_out = sum(len(p) for p in raw), sum(len(p) for p in kept)
        if len(kept) < config.min_pairs:
            steps.append({"iteration": it + 1, "pairs": len(kept), "features_kept": n_out / max(n_in, 1),
                          "stopped": f"only {len(kept)} pairs with {config.ekf.min_features} re-tracked features"})
            break
        pairs = _with_exposure(undistort_pairs(kept, cam), factor)
        out = _passes(config, x, std0, cur.C, cx, cy, pairs, track, job, f"like-with-like {it + 1}")
        d = out[0].x - x
        steps.append({"iteration": it + 1, "pairs": len(kept), "features_kept": n_out / max(n_in, 1),
                      "delta": d.tolist()})
        log.info("like-with-like %d: td %+.3f ms, focal %+.2f %%, readout %+.3f ms", it + 1, d[0],
                 100 * d[1] / max(x[1], 1e-9), d[2])
        cur = out[0]
    return {"result": out, "pairs": pairs, "info": {"iterations": steps}}


def _scale_check(config: SyncConfig, ekf: CalibrationEKF, frames, cam: CameraModel, track, job, factor: float,
                 std0) -> dict:
    """Re-estimate from tracks at another pyramid level; the change is a systematic error.

    A feature in a blurred frame is tracked where the tracker's window finds the best
    match between two differently blurred patches. The measurement model puts it at
    the blur's centroid (:meth:`~.transfer.RawGyroTrack.window_mean`), which holds to
    first order for blur small against the window; for blur comparable to it the match
    point moves, by an amount that depends on the scale the patches are compared at.
    Measured on the 8 default ``bench_pipeline.py quality`` sessions (720×480, 30 ms
    exposures, blur 10–24 px): the focal came out 0.3–4.1 % high from half-resolution
    tracks and 0.2–1.7 % from quarter-resolution ones, at 5–15 EKF one-sigmas, with all
    five jackknife blocks agreeing (the error is shared by the whole recording, so no
    resampling of its pairs can see it). So the features are tracked again at
    :func:`_check_level` (one level coarser) and the EKF passes are run on them from the
    estimate (exposures as the estimate used them); ``delta`` (units of ``STATE_NAMES``) is
    that estimate minus the main one. A change beyond 2σ of the difference (both EKF
    covariances, taken as independent) in td, focal or readout is systematic: the coarser
    tracks' estimate is then *adopted* (``adopted``; the blur at their scale is half as
    large, and on 14 of the 16 default pipeline sessions at 480×320 and 720×480 their focal
    was nearer the truth: 0.1–1.7 % against 0.7–4.1 %) and half the change becomes a floor of
    its one-sigmas (``floor``, used by :func:`_judge_cross_validation`); a significant change
    that is not adopted (bias only) floors the one-sigma at the full change. Costs one more
    tracking (a quarter of the main one) and ``passes`` EKF passes; not run on images under
    400 px wide at the default tracking level 1 (:func:`_check_level`).
    """
    lvl = _check_level(config, cam.width)
    if lvl is None:
        return {"skipped": "no other pyramid level to track at"}
    from dataclasses import replace
    tc = replace(config.tracking, track_level=lvl)
    raw2 = [p for p in track_frames(frames, tc, job=job) if len(p) >= config.ekf.min_features]
    if int(config.reblur.iterations) > 0:      # compared like with like, as the main tracks
        x = ekf.x
        raw2 = [p for p in reblur_pairs(frames, raw2, track, x[0] * 1e6, x[1], max(x[2], 0.0) * 1e6, x[3:6], ekf.C,
                                        cam.K[0, 2], cam.K[1, 2], tc, config.reblur, factor, cam)
                if len(p) >= config.ekf.min_features]
    pairs2 = _with_exposure(undistort_pairs(raw2, cam), factor)
    if len(pairs2) < config.min_pairs:
        return {"skipped": f"only {len(pairs2)} usable pairs at tracking level {lvl}", "level": lvl}
    passes = max(1, int(config.passes))
    x = ekf.x
    for k in range(passes):          # as the main estimate: re-linearised passes, the last over every pair
        r2 = _pass_from(config, x, std0, ekf.C, cam.K[0, 2], cam.K[1, 2], pairs2 if k == passes - 1 else
                        pairs2[::max(1, int(config.early_pass_stride))], track, job, f"scale check (level {lvl})")
        x = r2[0].x
    e2 = r2[0]
    d = e2.x - ekf.x
    # the two estimates share the gyro and most of the scene: only a change beyond what their own
    # one-sigmas allow (2σ of the difference, taken as independent) is a systematic error
    sd = np.sqrt(np.maximum(np.diag(ekf.P), 0.0) + np.maximum(np.diag(e2.P), 0.0))
    significant = np.abs(d) > 2.0 * sd
    adopted = bool(np.any(significant[:3]))
    floor = np.where(significant, np.abs(d), 0.0) * (0.5 if adopted else 1.0)
    out = {"level": lvl, "main_level": int(config.tracking.track_level), "pairs": len(pairs2),
           "delta": d.tolist(), "delta_sd": sd.tolist(), "significant": significant.tolist(),
           "adopted": adopted, "floor": floor.tolist(), "result": r2, "pairs_list": pairs2}
    return out


def _judge(config: SyncConfig, res: SyncResult, ekf: CalibrationEKF, pairs, track, nominal: Calibration, C,
           cam: CameraModel, std0, job, gyro, frame_times, exposure_sigma_rel: float = 0.0,
           exposure_problem: str = "", scale: dict | None = None) -> SyncResult:
    """Cross-validate (when configured) and judge: the one verdict of the offline and live paths.

    Runs :func:`_block_jackknife` and :func:`_region_bias` when ``config.cross_validate``
    and the verdict so far is not ``failed``, then :func:`_judge_cross_validation`.
    ``frame_times`` are ``(timestamp_ns, exposure_ns)`` of the session's frames (the
    exposures the estimate used), ``exposure_sigma_rel`` the exposure's relative one-sigma
    when it was estimated (0 when stated).
    """
    cx, cy = cam.K[0, 2], cam.K[1, 2]
    if res.verdict == "failed":
        return res
    if config.cross_validate:
        cv = _block_jackknife(config, ekf, pairs, track, nominal, C, cx, cy, std0, job)
        rb = _region_bias(track, pairs, ekf.x, ekf.C, cx, cy, cam.width, cam.height)
    else:
        cv, rb = {"skipped": "cross-validation off (SyncConfig.cross_validate)"}, {}
    ctx = dict(gyro=gyro, frames=list(frame_times), width=cam.width, height=cam.height, cx=cx, cy=cy,
               exposure_sigma_rel=float(exposure_sigma_rel), exposure_problem=exposure_problem,
               scale=scale or {"skipped": "not run"})
    return _judge_cross_validation(config, res, cv, rb, ctx)


def _jack_cov(cv: dict) -> np.ndarray | None:
    """The jackknife covariance ``(K−1)/K · Σₖ (x₋ₖ − x̄)(x₋ₖ − x̄)ᵀ`` (6, 6) of the blocks' estimates."""
    if "jack_std" not in cv:
        return None
    X = np.column_stack([cv["td_ms"], cv["focal_px"], cv["readout_ms"], np.asarray(cv["bias_rad_s"], float)])
    K = X.shape[0]
    D = X - X.mean(axis=0)
    return (K - 1) / K * D.T @ D


def _cost(config: SyncConfig, res: SyncResult, std: dict, rho, ctx: dict):
    """:func:`~.kernel_cost.kernel_cost` of ``std`` (Calibration.std keys) at the estimate of ``res``."""
    from .kernel_cost import kernel_cost

    cal = res.calibration
    K = np.array([[cal.focal_px, 0.0, ctx["cx"]], [0.0, cal.focal_px, ctx["cy"]], [0.0, 0.0, 1.0]])
    sigma = {"td_ms": std.get("td_ns", 0.0) / 1e6, "focal_px": std.get("focal_px", 0.0),
             "readout_ms": std.get("readout_ns", 0.0) / 1e6 if config.estimate_readout else 0.0,
             "bias_x_rad_s": std.get("bias_x_rad_s", 0.0), "bias_y_rad_s": std.get("bias_y_rad_s", 0.0),
             "bias_z_rad_s": std.get("bias_z_rad_s", 0.0), "exposure_rel": ctx["exposure_sigma_rel"]}
    return kernel_cost(ctx["gyro"], res.R_cam_imu, K, ctx["width"], ctx["height"], ctx["frames"], cal, sigma, rho,
                       sigmas=float(config.accuracy_sigmas))


def _judge_cross_validation(config: SyncConfig, res: SyncResult, cv: dict, rb: dict, ctx: dict) -> SyncResult:
    """Fold the cross-validation into the stated uncertainty, price it in kernel pixels, judge.

    * The stated one-sigma of every state becomes ``max(EKF σ, jackknife σ)``; their
      correlation is that of the sum of both covariances (:func:`.kernel_cost.stated_correlation`).
    * The bias is observable when ``accuracy_sigmas·σ`` and the regions' disagreement are
      both within ``accuracy["bias_rad_s"]``; if not, its σ is widened to the disagreement.
    * The cost: the ``accuracy_sigmas``-sigma error these σ's (and the exposure's, when it
      was estimated) imply for the kernels and the rectification of this session's frames
      (:func:`.kernel_cost.kernel_cost`).
    * ``good`` needs: the cost within ``kernel_tolerance_px``; ``accuracy_sigmas·σ`` of td
      and focal within ``hard_accuracy``; the held-out transfer median below the nominal
      calibration's on the same held-out features (else ``failed``). When the cost or a
      hard bound is missed, the cause is said: the EKF's own σ already miss
      (``weak_motion``: too little signal), or only the cross-validation's spread does —
      with blocks of fewer than ``cv_min_block_pairs`` pairs that spread is mostly noise
      (``weak_motion``: too few pairs per block), with larger blocks the estimate moves
      with the part of the recording it is fit on (``failed``: parallax, moving objects,
      a clock that jumps or drifts). The reason names the parameters whose σ cost most
      and what to do.
    * Whether the issue's parameter accuracy (``accuracy``) holds at ``accuracy_sigmas`` is
      reported in ``SyncResult.accuracy``; the kernel cost in ``SyncResult.kernel_cost``.
    """
    from dataclasses import replace

    from .kernel_cost import stated_correlation

    cv = dict(cv, region_bias=rb)
    cal = res.calibration
    keys = ("td_ns", "focal_px", "readout_ns", "bias_x_rad_s", "bias_y_rad_s", "bias_z_rad_s")
    unit = (1e6, 1.0, 1e6, 1.0, 1.0, 1.0)
    ekf_sd = {k: float(cal.std.get(k, 0.0)) for k in keys}
    acc, k_sig = config.accuracy, float(config.accuracy_sigmas)
    tol = float(config.kernel_tolerance_px)
    P = np.asarray(res.covariance, float)
    P = np.where(np.isfinite(P), P, 0.0)
    verdict, reason = res.verdict, res.reason
    has_cv = "jack_std" in cv
    if has_cv:
        jk = np.asarray(cv["jack_std"], float)
        std = {k: max(ekf_sd[k], float(j) * u) for k, j, u in zip(keys, jk, unit)}
    else:
        std = dict(ekf_sd)
    std_cv = dict(std)
    C_jack = _jack_cov(cv)
    sc = ctx.get("scale", {})
    cv["scale_check"] = sc
    D = np.asarray(sc.get("delta", np.zeros(6)), float)
    Fl = np.asarray(sc.get("floor", np.zeros(6)), float)
    for k, d, u in zip(keys, Fl, unit):      # the tracking-scale change is a one-sigma floor (_scale_check)
        std[k] = max(std[k], abs(float(d)) * u)
    rho = stated_correlation(P, (C_jack if C_jack is not None else 0.0) + np.outer(Fl, Fl))
    # -- bias observability: the claim asks what the residuals say (the EKF σ scaled by the
    # variance factor also when it shrinks, or the jackknife's, whichever is larger; claimed on
    # 18/29 good fresh sessions, all within 2e-3 rad/s, issue 15's note), the stated σ stays the larger
    shrink = np.sqrt(min(1.0, float(res.variance_factor)))
    b_sd = max(max(ekf_sd[k] * shrink, float(jk[i]) if has_cv else 0.0, abs(float(Fl[i])))
               for i, k in enumerate(keys) if i >= 3)
    spread = float(rb.get("spread_rad_s", float("nan")))
    lim_b = acc["bias_rad_s"]
    problems = []
    if not has_cv:
        problems.append(cv.get("skipped", "no cross-validation"))
    if k_sig * b_sd > lim_b:
        problems.append(f"its one-sigma is {b_sd:.4f} rad/s")
    if rb.get("skipped"):
        problems.append(rb["skipped"])
    elif has_cv and not spread <= lim_b:
        problems.append(f"image regions disagree on it by {spread:.4f} rad/s (a steady translation with "
                        f"parallax — walking — looks like a bias to the rotation-only model)")
    observable = not problems
    note = (f"gyro bias observable (one-sigma {b_sd:.4f} rad/s, regions agree within {spread:.4f} rad/s)" if observable
            else f"gyro bias not observable to ±{lim_b:g} rad/s here: " + "; ".join(problems) +
            " — not a measurement of the gyro's bias")
    std_bias = dict(std_cv)        # the cross-validated σ with the bias widening alone (for the cause)
    if not observable and np.isfinite(spread):
        for k in keys[3:]:
            std[k] = max(std[k], spread)
            std_bias[k] = max(std_bias[k], spread)
    # -- the parameter accuracy, reported
    limits = {"td_ns": acc["td_ms"] * 1e6, "focal_px": acc["focal_rel"] * cal.focal_px,
              "readout_ns": acc["readout_ms"] * 1e6}
    if not config.estimate_readout:
        limits.pop("readout_ns")
    label = {"td_ns": ("td", 1e-6, "ms"), "focal_px": ("focal", 100.0 / cal.focal_px, "%"),
             "readout_ns": ("readout", 1e-6, "ms")}
    sd_text = lambda sd, ks: ", ".join(f"{label[k][0]} ±{sd[k] * label[k][1]:.2f} {label[k][2]}"  # noqa: E731
                                       for k in ks)
    accuracy = {"sigmas": k_sig, "met": all(k_sig * std[k] <= limits[k] for k in limits),
                "missed": [k for k in limits if k_sig * std[k] > limits[k]],
                "td_ms": k_sig * std["td_ns"] / 1e6, "focal_rel": k_sig * std["focal_px"] / cal.focal_px,
                "readout_ms": k_sig * std["readout_ns"] / 1e6, "wanted": {k: acc[k] for k in ("td_ms", "focal_rel",
                                                                                             "readout_ms")}}
    hard = config.hard_accuracy

    def hard_missed(sd):
        out = []
        if k_sig * sd["td_ns"] / 1e6 > hard["td_ms"]:
            out.append(f"td {k_sig:g}σ {k_sig * sd['td_ns'] / 1e6:.2f} ms > {hard['td_ms']:g} ms")
        if k_sig * sd["focal_px"] / cal.focal_px > hard["focal_rel"]:
            out.append(f"focal {k_sig:g}σ {100 * k_sig * sd['focal_px'] / cal.focal_px:.2f} % > "
                       f"{100 * hard['focal_rel']:g} %")
        return out

    cost = _cost(config, res, std, rho, ctx)
    cost_d = dict(cost.as_dict(), tolerance_px=tol)
    costly = lambda c: ", ".join(f"{n} {px:.2f} px" for n, px in c.worst_params(tol)) or "spread over them"  # noqa: E731
    held, nom = cv.get("heldout_median_px", float("nan")), cv.get("nominal_median_px", float("nan"))
    if verdict == "good":
        hm = hard_missed(std)
        if not has_cv:
            why = cv.get("skipped", "no cross-validation")
            verdict, reason = "weak_motion", (f"{why}: a good verdict needs the cross-validation; use a longer "
                                              f"recording or a device profile (calibrate --save-profile); {reason}")
        elif np.isfinite(held) and np.isfinite(nom) and not held < nom:
            verdict, reason = "failed", (f"cross-validation: on pairs it was not fit on the estimate "
                                         f"{'fits the coplanarity' if cv.get('method') == 'coplanarity' else 'transfers features'}"
                                         f" no better than nominal (median {held:.2f} vs {nom:.2f} px)")
        elif not np.isfinite(cost.px):
            verdict, reason = "weak_motion", ("the kernel error of the estimate could not be evaluated (the gyro "
                                              "covers no frame's exposure at the perturbed calibrations)")
        elif cost.px > tol or hm:
            ekf_cost = _cost(config, res, ekf_sd, stated_correlation(P, None), ctx)
            cv_cost = _cost(config, res, std_cv, stated_correlation(P, C_jack), ctx)
            what = (f"one-sigma {sd_text(std, limits)} cost {cost.px:.2f} px in the kernels at {k_sig:g}σ "
                    f"(tolerance {tol:g} px; most: {costly(cost)}; frame {cost.worst_frame}, blur up to "
                    f"{cost.blur_px:.1f} px)" + (f"; {'; '.join(hm)}" if hm else ""))
            blocks = cv["pairs"]
            bias_cost = _cost(config, res, std_bias, stated_correlation(P, C_jack), ctx)
            passes_at = lambda c, sd: not (c.px > tol or hard_missed(sd))  # noqa: E731
            if passes_at(ekf_cost, ekf_sd) and passes_at(cv_cost, std_cv) and not passes_at(bias_cost, std_bias):
                verdict, reason = "failed", (
                    f"{note}; with that bias uncertainty {what} (with the bias pinned {cv_cost.px:.2f} px): a "
                    f"translation the rotation-only model takes for a gyro bias moves the kernels and the "
                    f"rectification; use a recording without walking or close objects, or a device profile "
                    f"(calibrate --save-profile)")
            elif passes_at(ekf_cost, ekf_sd) and passes_at(cv_cost, std_cv):
                lv = {0: "full", 1: "half", 2: "quarter", 3: "eighth", 4: "sixteenth"}
                verdict, reason = "failed", (
                    f"the blurred features' positions depend on the scale they are tracked at: tracks at "
                    f"{lv.get(sc.get('level'), sc.get('level'))} resolution (pyramid level {sc.get('level')}, "
                    f"the others at level {sc.get('main_level')}) move td by {D[0]:+.2f} ms, the focal by "
                    f"{100 * D[1] / cal.focal_px:+.2f} %, the readout by {D[2]:+.2f} ms"
                    + (" (the coarser tracks' estimate is used, half the change joins the one-sigma)"
                       if sc.get("adopted") else "") +
                    f", a systematic error no resampling of the pairs shows: {what} (without it "
                    f"{cv_cost.px:.2f} px): record with a shorter exposure (less blur) or use a device profile "
                    f"(calibrate --save-profile)")
            elif ekf_cost.px > tol or hard_missed(ekf_sd):
                verdict, reason = "weak_motion", (
                    f"too little signal to pin the calibration for these kernels: {what}; the filter's own "
                    f"one-sigmas already cost {ekf_cost.px:.2f} px: record more frames or more rotation, or use "
                    f"a device profile (calibrate --save-profile)")
            elif min(blocks) < int(config.cv_min_block_pairs):
                n_need = int(config.cv_min_block_pairs) * int(cv["blocks"]) + 1
                verdict, reason = "weak_motion", (
                    f"too few pairs per cross-validation block ({cv['blocks']} blocks of {min(blocks)}–"
                    f"{max(blocks)} pairs): the blocks' spread gives {what}; the filter's own one-sigmas cost "
                    f"{ekf_cost.px:.2f} px: record at least {n_need} frames ({config.cv_min_block_pairs} pairs "
                    f"per block) or use a device profile (calibrate --save-profile)")
            else:
                verdict, reason = "failed", (
                    f"cross-validation: leaving out a fifth of the recording at a time moves the estimate "
                    f"(jackknife over {cv['blocks']} blocks of {min(blocks)}–{max(blocks)} pairs): {what}, where "
                    f"the filter's own one-sigmas cost {ekf_cost.px:.2f} px: the rotation-only model fits the "
                    "parts of the recording differently (parallax of a close scene, moving objects, a clock "
                    "that jumps or drifts); " + reason)
            if ctx.get("exposure_problem") and cost.per_param_px.get("exposure_rel", 0.0) > 0.25 * tol:
                reason += "; " + ctx["exposure_problem"]
        else:
            what_held = "Sampson distance" if cv.get("method") == "coplanarity" else "transfer"
            reason += (f"; held-out {what_held} median {held:.2f} px (nominal {nom:.2f} px); {cost.describe()} "
                       f"(tolerance {tol:g} px); {k_sig:g}σ " + ", ".join(
                           f"{label[k][0]} {k_sig * std[k] * label[k][1]:.2f} {label[k][2]}" for k in limits) +
                       (" (within the issue's accuracy)" if accuracy["met"] else
                        " (wider than the issue's accuracy " + ", ".join(label[k][0] for k in accuracy["missed"]) +
                        ", but within what these kernels tolerate)"))
            if not observable:
                reason += "; " + note
    else:   # not good already: say how uncertain the estimate really is
        reason += (("; cross-validated one-sigma " if has_cv else "; one-sigma ") + sd_text(std, limits) +
                   (f" ({cost.px:.2f} px in the kernels at {k_sig:g}σ)" if np.isfinite(cost.px) else ""))
        if ctx.get("exposure_problem") and ctx["exposure_problem"] not in reason:
            reason += "; " + ctx["exposure_problem"]
    return replace(res, calibration=replace(cal, std=std), verdict=verdict, reason=reason, cross_validation=cv,
                   bias_observable=observable, bias_note=note, kernel_cost=cost_d, accuracy=accuracy)


# --------------------------------------------------------------------------- coplanarity stage
def _coplanar_stage(config: SyncConfig, res: SyncResult, ekf: CalibrationEKF, pairs, track, nominal: Calibration,
                    cam: CameraModel, job, gyro, frame_times, exposure_sigma_rel: float = 0.0,
                    exposure_problem: str = "") -> SyncResult:
    """Translation-tolerant second opinion where the rotation-only EKF failed (``SyncConfig.coplanar``).

    Runs only when the EKF ran and its verdict is ``failed`` (not before it: too few
    pairs, no td/axis mapping explaining the motion). From the EKF's estimate (the readout
    clipped to the frame period), :func:`~.coplanar.coplanar_refine` minimises the robust
    Sampson coplanarity residuals over td, focal, readout and bias with each pair's
    translation direction profiled out. That estimate is judged on its own:

    1. ``failed`` if its bias differs from the nominal by more than ``max_bias_rad_s``, its
       readout sits at the frame-period bound, or fewer than ``min_accept_fraction`` of the
       features keep a robust weight above 0.5; ``weak_motion`` below ``min_rate_rad_s``;
    2. block cross-validation (:func:`~.coplanar.coplanar_cross_validate`, ``cv_blocks``
       blocks): the held-out Sampson median must beat the nominal calibration's on the same
       features, and the stated one-sigma is ``max(Gauss–Newton σ, jackknife σ)``;
    3. the kernel cost and hard accuracy of :func:`_judge_cross_validation`, as for the EKF.
       The gyro bias is never *claimed* from it (a bias about x/y is observed only through
       perspective terms once a free translation direction absorbs uniform flow).

    The result replaces the EKF's only when judged ``good`` (``method="coplanarity"``);
    otherwise the EKF's verdict stands and the reason says what the refinement found.
    ``SyncResult.coplanar`` holds the stage either way.
    """
    import time
    from dataclasses import replace

    from .coplanar import coplanar_cross_validate, coplanar_refine

    if config.coplanar == "off":
        return replace(res, coplanar={"skipped": "off (SyncConfig.coplanar)"})
    if res.verdict != "failed" or ekf is None or res.n_updates == 0:
        return replace(res, coplanar={"skipped": f"not needed (EKF verdict {res.verdict})" if res.verdict != "failed"
                                      else "the EKF did not run"})
    cx, cy = cam.K[0, 2], cam.K[1, 2]
    steps = [(p.t1_ns - p.t0_ns) / (p.index1 - p.index0) for p in pairs if p.index1 > p.index0]
    period_ms = float(np.median(steps)) / 1e6 if steps else float("nan")
    max_ro = period_ms if (np.isfinite(period_ms) and period_ms > 0) else None
    kw = dict(pairs_per_direction=int(config.coplanar_pairs_per_direction), scale_px=config.ekf.pixel_sigma_px,
              estimate_readout=config.estimate_readout, max_readout_ms=max_ro, margin_ms=10.0)
    x0 = ekf.x.copy()
    if not config.estimate_readout:
        x0[2] = nominal.readout_ns / 1e6
    t_cpu = time.process_time()
    job = as_job(job)
    job.progress("coplanarity", 0, 1)
    try:
        q = coplanar_refine(list(pairs), track, x0, ekf.C, cx, cy, **kw)
    except GyroCoverageError as e:
        return replace(res, coplanar={"skipped": f"the gyro does not cover the refinement's pairs: {e}"},
                       reason=f"{res.reason}; coplanarity refinement not run (gyro coverage)")
    info = {"ekf_verdict": res.verdict, "ekf_reason": res.reason, **q.as_dict()}
    if not q.success or not np.all(np.isfinite(q.x)):
        info.update(verdict="failed", cpu_s=time.process_time() - t_cpu)
        return replace(res, coplanar=info, reason=f"{res.reason}; coplanarity refinement did not converge "
                                                   f"({q.message})")
    cal = calibration_from_state(q.x, q.covariance)
    db = np.asarray(cal.bias_rad_s) - np.asarray(nominal.bias_rad_s)
    implausible = []
    if np.max(np.abs(db)) > config.max_bias_rad_s:
        implausible.append(f"gyro bias {np.round(cal.bias_rad_s, 4).tolist()} rad/s differs from the nominal by up "
                           f"to {np.max(np.abs(db)):.3f} rad/s (> {config.max_bias_rad_s})")
    if config.estimate_readout and max_ro is not None and q.x[2] >= max_ro - 0.05:
        implausible.append(f"readout {q.x[2]:.1f} ms at its bound, the frame period {max_ro:.1f} ms")
    rate = _motion_rms(track, pairs, cal.td_ns, cal.bias_rad_s)
    head = (f"coplanarity refinement (translation-tolerant, after the rotation-only EKF failed): td "
            f"{q.x[0]:.2f} ms, focal {q.x[1]:.1f} px, readout {q.x[2]:.2f} ms, Sampson median "
            f"{q.median_start_px:.3f} → {q.median_px:.3f} px, {q.inlier_fraction:.0%} of {q.n_features} features "
            f"inliers")
    verdict, why = "good", ""
    if implausible:
        verdict, why = "failed", "implausible estimate: " + "; ".join(implausible)
    elif q.inlier_fraction < config.min_accept_fraction:
        verdict, why = "failed", f"only {q.inlier_fraction:.0%} of the features fit it (robust weight > 0.5)"
    elif rate < config.min_rate_rad_s:
        verdict, why = "weak_motion", f"camera rotation RMS {rate:.3f} rad/s < {config.min_rate_rad_s} rad/s"
    if verdict != "good":
        info.update(verdict=verdict, reason=why, cpu_s=time.process_time() - t_cpu)
        return replace(res, coplanar=info, reason=f"{res.reason}; {head}: {verdict}, {why}")
    if config.cross_validate:
        xn = np.array([nominal.td_ns / 1e6, nominal.focal_px, nominal.readout_ns / 1e6, *nominal.bias_rad_s])
        cv = coplanar_cross_validate(list(pairs), track, q, xn, ekf.C, cx, cy, blocks=int(config.cv_blocks), **kw)
    else:
        cv = {"skipped": "cross-validation off (SyncConfig.cross_validate)"}
    before, med_b = res.residual_before_px, res.median_before_px
    after, med_a = feature_transfer_rms(pairs, track, cal, ekf.C, cx, cy)
    cand = replace(res, calibration=cal, covariance=np.asarray(q.covariance), verdict="good", reason=head,
                   residual_after_px=after, median_after_px=med_a, accept_fraction=q.inlier_fraction,
                   motion_rms_rad_s=rate, variance_factor=1.0, method="coplanarity")
    rb = {"spread_rad_s": float("nan"),
          "skipped": "the coplanarity fit does not claim a gyro bias (about x/y it is observed only through "
                     "perspective terms once each pair's translation direction is free)"}
    ctx = dict(gyro=gyro, frames=list(frame_times), width=cam.width, height=cam.height, cx=cx, cy=cy,
               exposure_sigma_rel=float(exposure_sigma_rel), exposure_problem=exposure_problem,
               scale={"skipped": "not run"})
    judged = _judge_cross_validation(config, cand, cv, rb, ctx)
    info.update(verdict=judged.verdict, reason=judged.reason, cross_validation=judged.cross_validation,
                kernel_cost=judged.kernel_cost, cpu_s=time.process_time() - t_cpu,
                transfer_median_px=[med_b, med_a])
    job.progress("coplanarity", 1, 1)
    if judged.verdict == "good":
        return replace(judged, coplanar=info,
                       reason=f"{judged.reason}; the rotation-only EKF had failed: {res.reason}")
    return replace(res, coplanar=info, reason=f"{res.reason}; {head}: {judged.verdict}, {judged.reason}")
