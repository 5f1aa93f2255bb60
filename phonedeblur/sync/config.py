"""Settings of the synchronisation, light to import.

:class:`SyncConfig` (with its :class:`TrackConfig` and :class:`EKFConfig`) is plain
frozen dataclasses: this module imports nothing beyond the standard library, so that
``phonedeblur.pipeline.PipelineConfig``, the CLI's argument parsers and anything else that
only *configures* a sync can name and check the type without importing OpenCV, filterpy or
scipy (``import phonedeblur.sync.config``; the estimator itself is
:func:`phonedeblur.sync.synchronise`). Every name stays importable from
``phonedeblur.sync`` (and ``TrackConfig`` / ``EKFConfig`` from ``.tracks`` / ``.ekf``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

__all__ = ["SyncConfig", "TrackConfig", "EKFConfig", "ReblurConfig"]


@dataclass(frozen=True)
class TrackConfig:
    """Feature tracking settings.

    Distances (``min_distance_px``, ``fb_max_px``, ``ransac_px``, ``border_px``) are in
    full-resolution pixels; ``win_px`` is the Lucas–Kanade window at the tracking level.

    Attributes
    ----------
    max_features : int
        Corners kept per frame after bucketing (default 120).
    grid : (int, int)
        Buckets (columns, rows) over which corners are spread (default 6x6).
    quality_level : float
        Shi–Tomasi quality relative to the best corner (default 0.005).
    min_distance_px : float
        Minimum corner spacing (default 10 px).
    track_level : int or "auto"
        Pyramid level the corners are detected and tracked on: 0 full resolution, 1 half
        size, 2 quarter size. Positions are reported at full resolution. Default
        ``"auto"`` (:meth:`for_width`): the finest level at which the image is at most
        ``auto_max_width_px`` wide, i.e. full resolution up to 960 px wide, half size up to
        1920. Measured with the like-with-like re-tracking on the default pipeline
        sessions (``benchmarks/bench_sync.py levels``; the blur in pixels grows with the
        image size, the shake being the same in angle): at 480×320 full-resolution tracks
        put all 8 estimates within issue 15's accuracy where half-resolution ones missed
        one (clock: td +1.00 ms, readout −1.99 ms), for about 1.2× the sync CPU; at
        720×480 both levels are within it; at 1280×720 the full-resolution tracks were
        the worse ones (blur of 25–65 px against an 11 px window: focal −3.8 %, td
        −1.8 ms where half size gave −0.6 %, −0.01 ms).
    auto_max_width_px : int
        See ``track_level`` (default 960).
    win_px : int
        Lucas–Kanade window side at each pyramid level, in pixels of the tracking level
        (default 11, i.e. 22 full-resolution pixels at level 1).
    levels : int
        Pyramid levels above the tracking level (default 3: motions up to about
        ``win_px/2·2^(track_level+levels)`` ≈ 90 full-resolution px per frame are caught at
        level 1, as with the former full-resolution 21 px window and 3 levels). With
        ``track_level="auto"`` the level chosen gets at least ``4 − level`` pyramid levels
        above it, so the largest motion caught does not shrink at full resolution.
    lk_iterations, lk_epsilon : int, float
        Lucas–Kanade stopping criteria per level (default 20 iterations or a step below
        0.03 px of the tracking level).
    fb_max_px : float
        Largest forward–backward round-trip error kept (default 1.5 px).
    ransac_px : float
        RANSAC homography inlier threshold, at least (default 4 px: rolling shutter bends
        the homography, the EKF's gating does the fine rejection).
    ransac_flow_frac : float
        The threshold grows to this fraction of the median flow (default 0.35): under
        fast motion the rolling-shutter skew departs from any homography by a fraction
        of the flow, and a fixed threshold would keep only one band of rows.
    border_px : float
        Observations closer than this to the border are dropped (default 6 px).
    reuse : bool
        Track the previous pair's surviving end points on, detecting new corners only to
        top up (default True; saves the corner detection on most frames).
    """

    max_features: int = 120
    grid: tuple = (6, 6)
    quality_level: float = 0.005
    min_distance_px: float = 10.0
    track_level: int | str = "auto"
    auto_max_width_px: int = 960
    win_px: int = 11
    levels: int = 3
    lk_iterations: int = 20
    lk_epsilon: float = 0.03
    fb_max_px: float = 1.5
    ransac_px: float = 4.0
    ransac_flow_frac: float = 0.35
    border_px: float = 6.0
    reuse: bool = True

    def __post_init__(self):
        if self.track_level == "auto":
            if int(self.auto_max_width_px) < 16:
                raise ValueError(f"TrackConfig.auto_max_width_px must be >= 16, got {self.auto_max_width_px}")
        elif isinstance(self.track_level, str) or not 0 <= int(self.track_level) <= 4:
            raise ValueError(f"TrackConfig.track_level must be 0..4 or 'auto', got {self.track_level!r}")

    @property
    def auto(self) -> bool:
        """True when the tracking level is chosen from the image width (:meth:`for_width`)."""
        return self.track_level == "auto"

    def level_for(self, width: int) -> int:
        """The pyramid level used for images ``width`` px wide: ``track_level`` when it is set,
        else the finest level ``L`` (0..4) with ``width / 2^L <= auto_max_width_px``."""
        if not self.auto:
            return int(self.track_level)
        lvl = 0
        while lvl < 4 and width / 2 ** lvl > int(self.auto_max_width_px):
            lvl += 1
        return lvl

    def for_width(self, width: int) -> "TrackConfig":
        """This config with the level resolved for images ``width`` px wide (unchanged when
        ``track_level`` is set; with ``"auto"`` also at least ``4 − level`` pyramid levels)."""
        if not self.auto:
            return self
        from dataclasses import replace

        lvl = self.level_for(width)
        return replace(self, track_level=lvl, levels=max(int(self.levels), 4 - lvl))

    @property
    def scale(self) -> float:
        """Full-resolution pixels per pixel of the tracking level (``2^track_level``); an
        ``"auto"`` config must be resolved first (:meth:`for_width`)."""
        if self.auto:
            raise ValueError("TrackConfig.track_level is 'auto': resolve it with for_width(image width) first")
        return float(2 ** int(self.track_level))


@dataclass(frozen=True)
class EKFConfig:
    """EKF noises and gating (units of :data:`STATE_NAMES`).

    Attributes
    ----------
    pixel_sigma_px : float
        Measurement noise of one tracked coordinate (default 0.5 px).
    gate_chi2 : float
        Per-feature gate on the 2-dof Mahalanobis distance (default 13.8: p = 0.999).
    q_per_s : tuple of 6 float
        Random-walk variances per second: td (ms²), focal (px²), readout (ms²), bias
        ((rad/s)²). Defaults keep the parameters nearly constant.
    min_features : int
        A pair with fewer inliers after gating is skipped (default 6).
    max_features : int
        At most this many features of a pair enter one update (evenly subsampled).
    """

    pixel_sigma_px: float = 0.5
    gate_chi2: float = 13.8
    q_per_s: tuple = (1e-6, 1e-4, 1e-6, 1e-12, 1e-12, 1e-12)
    min_features: int = 6
    max_features: int = 150


@dataclass(frozen=True)
class ReblurConfig:
    """Like-with-like re-tracking (:mod:`phonedeblur.sync.reblur`): each feature's two
    patches re-blurred by the other frame's gyro-predicted kernel before Lucas–Kanade.

    Attributes
    ----------
    iterations : int
        Offline: how many times the features are re-tracked at the current estimate and
        the EKF passes re-run on them (default 1; 0 turns it off: plain tracks only).
    gamma : float
        Gamma of the display response undone before convolving (default 2.2, the
        project's default response, :class:`phonedeblur.response.GammaResponse`;
        **assumed**: recordings do not state it).
    win_px : int
        Lucas–Kanade window in pixels of the tracking level (default 15: the re-blurred
        patches carry both frames' blur).
    max_shift_px : float
        A re-tracked position moving more than this (full-resolution px) from the plain
        track is dropped (default 3).
    samples_per_px : float
        Kernel path samples per pixel of path length at the tracking level (default 2,
        at least 8).
    """

    iterations: int = 1
    gamma: float = 2.2
    win_px: int = 15
    max_shift_px: float = 3.0
    samples_per_px: float = 2.0


@dataclass(frozen=True)
class SyncConfig:
    """Synchronisation settings, with their defaults.

    Attributes
    ----------
    search_ms : float
        td is searched over ``[-search_ms, +search_ms]`` around 0 by the coarse stage
        (default 300 ms).
    search_step_ms : float
        Coarse grid step (default 1 ms; refined to ~0.05 ms and a parabola).
    detect_axes : {"auto", "always", "never"}
        Axis-mapping detection (see :func:`~phonedeblur.sync.coarse.coarse_sync`);
        default ``"auto"``: keep the recording's ``R_cam_imu`` unless one of the 24
        signed permutations explains the image motion better by ``axis_margin``.
    axis_margin : float
        Score margin for ``"auto"`` (default 0.05).
    tracking : TrackConfig
    ekf : EKFConfig
    init_std : (6,) tuple
        Initial one-sigma of the EKF state after the coarse stage, in the units of
        ``STATE_NAMES``; the focal entry is relative (fraction of the focal).
        Default (3 ms, 5 %, 8 ms, 5e-3, 5e-3, 5e-3 rad/s).
    estimate_readout : bool
        False pins the readout to its nominal value (global shutter or a trusted value).
    passes : int
        Offline: the EKF runs over the pairs this many times, each pass restarting from the
        previous estimate with the initial uncertainty (re-linearisation; default 2).
    early_pass_stride : int
        Offline: passes before the last use every ``early_pass_stride``-th pair only
        (default 3). They only move the linearisation point into the basin of the final
        pass, which uses every pair; measured on the accuracy table, the errors stay
        within the issue's bounds while the EKF time drops by a third.
    min_coarse_score : float
        Below this explained fraction of the image motion the sync is ``failed`` (0.5).
    min_good_score : float
        A ``good`` verdict also needs the rotation to explain at least this fraction of
        the image motion (default 0.9): below, a tenth or more of the motion is something
        else (parallax of a close scene, moving objects), which the rotation-only
        estimate partly absorbs (measured: close-range hand-held sessions explained
        0.88–0.90 had focal errors of 1.1–2.3 %; ``benchmarks/bench_sync.py realistic``).
    min_accept_fraction : float
        ``failed`` if fewer features than this pass the gate (0.5).
    min_rate_rad_s : float
        ``weak_motion`` if the RMS camera rotation rate over the frames is below (0.03).
    max_std : dict
        ``weak_motion`` if a one-sigma exceeds: ``td_ms`` 1.0, ``focal_rel`` 0.02,
        ``readout_ms`` 2.0.
    min_pairs : int
        Fewer usable frame pairs means ``failed`` (default 10).
    max_bias_rad_s : float
        ``failed`` if the estimated bias differs from the nominal one by more than this in
        any axis (default 0.03 rad/s ≈ 1.7 °/s, above the zero-rate offset of phone MEMS
        gyros, typically ≤ 1 °/s): a larger "bias" means the rotation-only model is
        absorbing something else (translation parallax, moving objects, a wrong frame
        mapping). Likewise ``failed`` if the readout exceeds the frame period by more than
        three of its one-sigmas (a sensor cannot read out slower than it delivers frames).
    max_worse : float
        ``failed`` if the transfer RMS *or* median with the estimate exceeds the nominal
        one by more than this factor (default 1.05): the median catches a bulk that fits
        worse, the RMS a tail that grows.
    live_init_s : float
        :class:`SyncFilter`: seconds of frames collected before the coarse stage (3 s).
    live_keep_pairs : int
        :class:`SyncFilter`: pairs kept for the residuals of :meth:`SyncFilter.result`.
    live_converged_stride : int
        :class:`SyncFilter`: once converged, only one frame in ``live_converged_stride`` is
        tracked (against the previous tracked frame, so pairs then span that many frame
        periods) and fed to the EKF; the others are counted and dropped (default 3; 1
        tracks every frame). See :meth:`SyncFilter.wants_frame`.
    live_converged_fraction : float
        Converged means: at least ``live_converged_updates`` updates, and the one-sigmas
        of td, focal and readout below this fraction of ``max_std`` (default 0.5). Every
        frame is tracked again as soon as an update is skipped or accepts fewer than
        ``min_accept_fraction`` of its features (the motion or the scene changed).
    live_converged_updates : int
        See ``live_converged_fraction`` (default 30, one second at 30 fps).
    estimate_exposure : {"auto", "always", "never"}
        Offline: scan the exposure (a factor on every frame's stated exposure, see
        :func:`_exposure_scan`) when the session's exposure is *assumed* in its provenance
        (``"auto"``, default), always, or never.
    exposure_factors : tuple
        The factors scanned (default 0.25 … 4, clipped to 0.3 ms … the frame period).
    cross_validate : bool
        Offline: block cross-validation of the estimate (default True; see
        :func:`phonedeblur.sync.offline._block_jackknife`): ``cv_blocks`` refits, each
        leaving out one block of consecutive pairs. Their spread (the jackknife standard
        error) joins the EKF's one-sigma in the stated uncertainty, and a ``good`` verdict
        needs the held-out transfer to beat the nominal calibration's on the same features.
    cv_blocks : int
        Blocks of the cross-validation (default 5: each refit sees four fifths).
    accuracy : dict
        Issue 15's parameter accuracy: ``td_ms`` 0.5, ``focal_rel`` 0.01, ``readout_ms``
        1.0, ``bias_rad_s`` 2e-3. Whether ``accuracy_sigmas`` times the stated one-sigma
        (the larger of the EKF's and the jackknife's) is within these for td, focal and
        readout is reported (``SyncResult.accuracy``), not required: ``good`` asks what
        the uncertainty costs the kernels (``kernel_tolerance_px``) and ``hard_accuracy``.
        The bias is *claimed* only
        when its one-sigma and the disagreement between image regions
        (:func:`phonedeblur.sync.offline._region_bias`) are within ``bias_rad_s``, else
        the result says it is not observable (``SyncResult.bias_observable``).
    accuracy_sigmas : float
        See ``accuracy`` (default 2).
    kernel_tolerance_px : float
        Offline and live: ``good`` needs the ``accuracy_sigmas``-sigma error that the
        stated uncertainty implies for the blur kernels and the rolling-shutter
        rectification (:func:`phonedeblur.sync.kernel_cost.kernel_cost`: the motion of the
        kernel's path samples, end points included, about its centroid, and of the
        rectification displacement, over this session's frames and gyro) within this
        many pixels (default 0.5 px: half the pixel pitch the kernels are rendered at,
        the rounding error a rendered kernel carries anyway, and the registration error
        below which a shift of the blur leaves the deconvolution's data term unchanged
        to first order). So a short, lightly blurred session whose focal is known to
        ±0.6 % is good (0.6 % of a 10 px blur is 0.06 px), a strongly blurred one with
        the same σ may not be. ``accuracy`` is still reported (``SyncResult.accuracy``:
        whether the issue's parameter bounds hold at ``accuracy_sigmas``).
    hard_accuracy : dict
        Bounds ``good`` needs whatever the kernels tolerate (default ``td_ms`` 2.0,
        ``focal_rel`` 0.02: issue 15's "never good with |td error| > 2 ms or focal error
        > 2 %", held at ``accuracy_sigmas``).
    cv_min_block_pairs : int
        When only the cross-validation's spread makes the cost too high and its blocks
        hold fewer pairs than this (default 10), the refusal is ``weak_motion`` with "too
        few pairs per block" (the spread of 5 refits on 3–4 pairs each is mostly noise);
        with larger blocks it is ``failed`` (the estimate moves with the part of the
        recording: parallax, moving objects, a drifting clock).
    reblur : ReblurConfig
        Offline: after the first estimate the features are re-tracked between patches
        re-blurred by each other's gyro-predicted kernel (like with like), which removes
        the blurred-centroid bias of plain tracks, and the EKF passes run again on them
        (default on, one iteration; see :mod:`phonedeblur.sync.reblur`).
    scale_check : bool
        Offline: track the features again one pyramid level coarser (finer when the image
        would be under 160 px wide) and re-estimate; the change is a systematic error of
        blurred-feature localisation that no resampling of the pairs shows, and becomes a
        floor of the stated one-sigmas (see :func:`phonedeblur.sync.offline._scale_check`).
        Default False since the like-with-like re-tracking (``reblur``) removes the
        scale-dependent bias it was built to detect: measured on the 8 default
        ``bench_pipeline.py quality`` sessions (480×320) with re-blurred tracks at both
        levels, the quarter-resolution estimate it adopts was the *worse* one (hubble focal
        −0.61 → −1.12 %, clock td +1.00 → +2.38 ms against the truth) and it refused 2 of 8
        sessions whose errors are within the issue's focal accuracy.
    coplanar : {"auto", "off"}
        Offline: when the rotation-only EKF's verdict is ``failed`` after it ran (an
        implausible readout or bias, rotation explaining under ``min_good_score`` of the
        motion, too few features passing its gate, a cross-validation that moves the
        estimate — what a translating camera does to it), ``"auto"`` (default) refines the
        calibration on the coplanarity (epipolar) residuals, which tolerate translation
        (:mod:`phonedeblur.sync.coplanar`), and judges that estimate with its own block
        cross-validation (:func:`~phonedeblur.sync.coplanar.coplanar_cross_validate`) and
        the same kernel-cost and hard-accuracy rules; it replaces the EKF's only when
        judged ``good`` (``SyncResult.method``). ``"off"``: the EKF's verdict stands.
    coplanar_pairs_per_direction : int
        Consecutive frame pairs sharing one translation direction in that refinement
        (default 1: every pair its own).
    """

    search_ms: float = 300.0
    search_step_ms: float = 1.0
    detect_axes: str = "auto"
    axis_margin: float = 0.05
    tracking: TrackConfig = TrackConfig()
    ekf: EKFConfig = EKFConfig()
    init_std: tuple = (3.0, 0.05, 8.0, 5e-3, 5e-3, 5e-3)
    estimate_readout: bool = True
    passes: int = 2
    early_pass_stride: int = 3
    min_coarse_score: float = 0.5
    min_good_score: float = 0.9
    min_accept_fraction: float = 0.5
    min_rate_rad_s: float = 0.03
    max_std: dict = field(default_factory=lambda: {"td_ms": 1.0, "focal_rel": 0.02, "readout_ms": 2.0})
    min_pairs: int = 10
    max_bias_rad_s: float = 0.03
    max_worse: float = 1.05
    live_init_s: float = 3.0
    live_keep_pairs: int = 900
    live_converged_stride: int = 3
    live_converged_fraction: float = 0.5
    live_converged_updates: int = 30
    estimate_exposure: str = "auto"
    exposure_factors: tuple = (0.25, 0.4, 0.6, 0.8, 1.0, 1.25, 1.6, 2.0, 2.5, 3.2, 4.0)
    cross_validate: bool = True
    cv_blocks: int = 5
    accuracy: dict = field(default_factory=lambda: {"td_ms": 0.5, "focal_rel": 0.01, "readout_ms": 1.0,
                                                    "bias_rad_s": 2e-3})
    accuracy_sigmas: float = 2.0
    kernel_tolerance_px: float = 0.5
    hard_accuracy: dict = field(default_factory=lambda: {"td_ms": 2.0, "focal_rel": 0.02})
    cv_min_block_pairs: int = 10
    scale_check: bool = False
    reblur: ReblurConfig = ReblurConfig()
    coplanar: str = "auto"
    coplanar_pairs_per_direction: int = 1

    def __post_init__(self):
        if self.detect_axes not in ("auto", "always", "never"):
            raise ValueError(f"SyncConfig.detect_axes must be auto, always or never, got {self.detect_axes!r}")
        if self.search_ms <= 0 or self.search_step_ms <= 0:
            raise ValueError("SyncConfig.search_ms and search_step_ms must be > 0")
        if self.estimate_exposure not in ("auto", "always", "never"):
            raise ValueError(f"SyncConfig.estimate_exposure must be auto, always or never, "
                             f"got {self.estimate_exposure!r}")
        if int(self.cv_blocks) < 3:
            raise ValueError(f"SyncConfig.cv_blocks must be >= 3, got {self.cv_blocks}")
        if not self.kernel_tolerance_px > 0:
            raise ValueError(f"SyncConfig.kernel_tolerance_px must be > 0, got {self.kernel_tolerance_px}")
        if self.coplanar not in ("auto", "off"):
            raise ValueError(f"SyncConfig.coplanar must be auto or off, got {self.coplanar!r}")
        if int(self.coplanar_pairs_per_direction) < 1:
            raise ValueError(f"SyncConfig.coplanar_pairs_per_direction must be >= 1, "
                             f"got {self.coplanar_pairs_per_direction}")
        if int(self.min_pairs) < 2:
            raise ValueError(f"SyncConfig.min_pairs must be >= 2, got {self.min_pairs}")
