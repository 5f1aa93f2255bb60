"""The deblurring pipeline: a session and a main frame → a deblurred image and its record.

Stages (DESIGN.md, seed 001's algorithm outline), each a function of another module:

1. **calibration** — :func:`phonedeblur.prepare.prepare`, the one calibration policy: the
   recording's estimate, or :func:`phonedeblur.sync.synchronise` (refuses,
   :class:`~phonedeblur.errors.SyncError`, unless the verdict is ``good``), and the
   orientation track;
2. **kernels** — per-tile kernels from the gyro (:func:`phonedeblur.kernels.frame_kernels`);
3. **rolling shutter** — frames are first warped to their reference pose
   (:func:`phonedeblur.rolling_shutter.rectify_frame`, GL or CPU) and the kernels are
   centred on each tile row's own time; or (``rectify="none"``) the kernels carry each
   row's rolling-shutter shift relative to the latent reference, so the deconvolution
   itself undoes the skew;
4. **single-frame deconvolution** of the main frame and of each helper
   (:func:`phonedeblur.deconv.deconvolve_tiles`, linear intensity);
5. **alignment** of the deblurred helpers to the main frame
   (:func:`phonedeblur.align.align_pair`, the gyro homography as guess, check, fallback);
6. **multi-frame deconvolution** of the main frame with the aligned helpers: a pull towards
   their deblurred estimates, each tile weighted by the inverse of the helper's blurriness
   there (seed 001) and its consistency, and a solve with their own observations as data
   terms; per region the latter where it still explains the main observation, else the
   former (``PipelineConfig.multi_frame``, default ``"select"``);
7. the camera response is re-applied.

Every stage is timed (``DeblurResult.timings_s``) as a stage of the caller's
:class:`~phonedeblur.job.Job` (``job=``), which also carries progress — the sync's and
the deconvolution's included — and cancellation (:class:`~phonedeblur.errors.Cancelled`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace
from typing import NamedTuple

import cv2
import numpy as np

from .align import (AlignConfig, PhotometricConfig, agreement_mask, align_pair, alignment_confidence,
                    frame_blur_extent_px, frame_gyro_homography, gyro_homography_sigma_px, gyro_noise_std,
                    mapped_kernels, refine_helper, warp_to_main)
from .deconv import DeconvConfig, default_lambda, deconvolve_tiles, estimate_noise_std
from .deconv.tiled import HelperObservation
from .deconv.noise import LAMBDA_COEF, estimate_noise_level
from .guard import GuardConfig, HelperCheckConfig, SelectConfig, consistency_factor, guard as consistency_guard, \
    helper_consistency, helper_weights, residual_energy, select_joint, tile_means
from .errors import Cancelled, GyroCoverageError, SyncError, ValidationError  # noqa: F401 (Cancelled, SyncError: re-exported)
from .job import Job, as_job
from .lambda_select import LambdaChoice, LambdaSelectConfig, cross_validated_lambda
from .kernels import KernelConfig, TileKernels, blurriness, frame_kernels, render_kernels
from .model import Calibration, Frame, GyroSeries, Session
from .motion import RATE_INTERPOLATIONS, OrientationTrack, orientation_track
from .prepare import Prepared, prepare
from .reblur import reblur
from .refine import RefineConfig, RefineResult, refine_calibration
from .ringing import RingingGuardConfig, ringing_guard
from .response import GammaResponse
from .saturation import SaturationConfig, combine_weights, kernel_radius, saturated_config, saturation_weight
from .tiles import TileGrid

from .sync.config import SyncConfig  # light: dataclasses only (no filterpy/OpenCV import)

log = logging.getLogger(__name__)

SYNC_MODES = ("auto", "estimate", "recording")
RECTIFY_MODES = ("auto", "gl", "cpu", "none")
ALIGN_MODES = ("features", "gyro")
MULTI_MODES = ("penalty", "joint", "select")

#: The helper frames' deconvolution: β ×16 per step (see :attr:`PipelineConfig.helper_deconv`).
HELPER_DECONV = DeconvConfig(beta_rate=16.0)
#: The main frame's deconvolution: the tile solver's defaults, except that tiles at the
#: image border with a kernel half-extent of 12 px or more take the conjugate-gradient
#: I-step (``DeconvConfig.border_i_step``; docs/speed.md, *CG I-step*).
MAIN_DECONV = DeconvConfig(border_i_step="cg", border_min_radius_px=12)

#: Smallest noise std (linear units) the pipeline works with. The wavelet MAD of a flat,
#: noise-free decoded frame is exactly 0 (a clock face through H.264 at 0.1 bit/px, or a
#: JPEG 95 one), and the residual tests of the guards divide by σ²; such a frame is
#: deconvolved as if its noise were this (the λ rule's floor too).
NOISE_STD_MIN = 1e-4


@dataclass(frozen=True)
class PipelineConfig:
    """Pipeline settings.

    Attributes
    ----------
    helpers : int
        Neighbouring frames used as helpers (0: single-frame only). Default 4 (seed 001
        uses two before and two after).
    sync_mode : {"auto", "estimate", "recording"}
        ``"auto"``: use the recording's calibration if it is ``estimated`` or ``truth``,
        else run the sync; ``"estimate"``: always run it; ``"recording"``: use the
        recording's calibration as it is, whatever its source.
    rectify : {"auto", "gl", "cpu", "none"}
        ``"auto"`` (default): frames are first rectified to their reference pose, on GL
        (moderngl, EGL) when a context can be made, else on the CPU, and the kernels are
        centred on each tile row's own time; ``"gl"``/``"cpu"`` force a backend.
        ``"none"``: rolling shutter is undone by the deconvolution itself through kernels
        that carry each row's shift. Rectifying first measured +0.20 dB over ``"none"`` at
        the same time (8 sessions, ``benchmarks/bench_pipeline.py tune --only rectify``).
    align_mode : {"features", "gyro"}
        Register helpers by features (with the gyro as guess, check and fallback) or by
        the gyro homography alone.
    align_rates : {"cubic", "linear"}
        How the gyro rates are interpolated for the helpers' gyro homographies
        (:func:`~phonedeblur.motion.orientation_track`'s ``rates``; the kernels and the
        rectification keep the prepared track). ``"cubic"`` (default): a cubic spline
        through the samples over the frames' span. With the true calibration on the
        strong-blur sessions (``benchmarks/bench_multi.py align``, k0–19, 33 helpers with
        40–100 px blur) the gyro homography's corner error was 0.28 / 0.54 / 0.76 px
        (median / p90 / max) with ``"linear"`` (the trapezoid at 200 Hz on hand tremor) and
        0.036 / 0.057 / 0.077 px with ``"cubic"``.
    gamma : float
        Camera response (gamma curve) undone before and re-applied after deconvolution.
    lambda_per_noise : "auto", "measured", float or None
        How the data weight λ of every deconvolution is chosen. A number ``c``:
        ``λ = c / σ`` with ``σ`` the noise std that
        :func:`~phonedeblur.deconv.estimate_noise_std` reads off the linearised
        (rectified) frame. JPEG removes much of the fine-scale noise that estimator sees,
        the more the lower its quality, so the best coefficient grows with the quality:
        ``"auto"`` (default) takes ``c`` from :data:`LAMBDA_PER_NOISE_BY_JPEG` at the main
        frame's ``jpeg_quality`` (measured over simulated sessions of several scenes,
        noise levels and seeds: ``benchmarks/bench_pipeline.py tune --jpeg Q``) and caps λ
        at ``LAMBDA_COEF / lambda_noise_floor``. ``"measured"``: ``λ = LAMBDA_COEF /
        max(σ_c, lambda_noise_floor)`` (:data:`~phonedeblur.deconv.noise.LAMBDA_COEF` = 15,
        fitted on lossless frames) with ``σ_c`` the sensor noise that
        :func:`~phonedeblur.deconv.noise.estimate_noise_level` reads off the frame before
        rectification (luma, 4 px scale, flat cells: what JPEG keeps), independent of the
        encoder's quality number; as good as ``"auto"`` on JPEG sessions but fooled by
        fine texture (it reads 7× the noise on ``immunohistochemistry``: −1.05 dB there,
        −0.08 dB single / −0.25 dB multi over the 8 ``bench_pipeline.py quality``
        sessions), so not the default. ``None`` uses
        :func:`~phonedeblur.deconv.default_lambda` of ``σ``. Ignored when ``deconv.lam`` is
        set. Measured in docs/deconvolution.md, *λ on compressed frames*
        (``benchmarks/bench_robust.py lam``).
    lambda_noise_floor : float
        Assumed lower bound (linear units) on the effective noise of a compressed frame,
        for the ``"auto"`` and ``"measured"`` rules: quantisation and compression error
        that no noise measure sees, and frames whose encoder left no noise to measure
        (video: H.264/HEVC at phone bitrates; JPEG of very smooth scenes, where the
        fine-scale estimate reads ≈ 0 and ``"auto"`` gave λ up to 50 000). 0.008 caps λ at
        1875; of 0.004–0.015 tried on 40 sessions (``bench_robust.py lam``) the best on
        JPEG frames.
    kernels : KernelConfig
        The stage's own defaults (a stage called directly behaves as in the pipeline).
    deconv : DeconvConfig
        Deconvolution of the main frame (single and multi-frame). Default
        :data:`MAIN_DECONV`: the stage's defaults, with the CG I-step at the image border
        for kernels of half-extent ≥ 12 px (1920×1080, 40 px blur: single frame +0.23 dB;
        1280×720 single frames, 40 / 80 px: +0.34 / +0.16 dB at ×1.08 / ×1.19 the CPU time;
        smaller kernels unchanged; docs/speed.md).
    helper_deconv : DeconvConfig or None
        Deconvolution of the helper frames (``None``: the same as ``deconv``). Default
        :data:`HELPER_DECONV`: β grows ×16 per step (3 steps instead of 7): over 8
        sessions the multi-frame result is 0.33 dB *better* than with fully deconvolved
        helpers (less ringing and noise in the targets of the penalty) and the pipeline
        25 % faster (``benchmarks/bench_pipeline.py tune --only helper_deconv``).
    align_config : AlignConfig
        Feature registration of the helpers, the stage's defaults.
    sync_config : SyncConfig or None
        Settings of :func:`phonedeblur.sync.synchronise` (None: its defaults); checked
        when the sync runs (importing the sync module here would cost ~1.5 s).
    helper_agreement : float or None
        Leave out of each helper's mask the regions where it disagrees with the main
        frame's single-frame result (moved objects, parallax): the tolerance ``factor`` of
        :func:`~phonedeblur.align.agreement_mask`; ``None`` keeps every valid pixel.
    photometric : PhotometricConfig or None
        Refine each helper's homography on intensities, the main estimate re-blurred with
        the helper's kernels against the helper's observation
        (:func:`~phonedeblur.align.refine_helper`, the gyro homography as prior); ``None``
        (default) skips it (measured in docs/alignment.md, *Heavy blur*).
    guard : GuardConfig or None
        Consistency guard (:func:`phonedeblur.guard.guard`): where the multi-frame result
        explains the main observation worse than the single-frame one, fall back to it
        (smooth blend). ``None`` turns it off. On simulated strong-blur sessions
        (``benchmarks/bench_multi.py quality``) it rescued the sessions where the
        multi-frame result lost to the single frame (coins/k12: −1.69 → +0.18 dB,
        hubble/k13: −0.87 → −0.61 dB) and cost up to 1.0 dB in high-SNR scenes that
        multi-frame improved by 2–7 dB (clock); on the default sessions 0–0.04 dB
        (docs/alignment.md, *Heavy blur*).
    helper_check : HelperCheckConfig or None
        Judge each aligned helper by how well its estimate explains the main observation
        (:func:`phonedeblur.guard.helper_consistency`, ``ρ`` per tile), scale its weight
        by :func:`~phonedeblur.guard.consistency_factor` and give the main frame's own
        estimate the weight the helpers lack (:func:`~phonedeblur.guard.helper_weights`),
        so poor helpers pull less instead of sharing the full penalty. ``None``: the
        helper weights are ``1/blurriness`` × alignment confidence, normalised per tile
        (measured in docs/alignment.md, *Heavy blur*).
    multi_frame : {"penalty", "joint", "select"}
        How the aligned helpers enter the main frame's multi-frame deconvolution.
        ``"penalty"`` (seed 001): a pull towards each helper's deblurred estimate,
        ``λμ/2 Σ_i w_i ‖I − I_i‖²``. ``"joint"``: each helper's own observation, warped to
        the main frame, with its own kernels as one more data term
        ``λ_j/2 ‖M_j⊙(k_j ⊛ I − B_j)‖²`` ([CJLS09], :mod:`phonedeblur.deconv.solver`,
        *Joint data terms*), with the helper's kernels taken at the warped tile centres
        (:func:`~phonedeblur.align.mapped_kernels`), ``λ_j = λ · min(1, ē_0/ē_j)`` per tile × the alignment
        confidence (:func:`_joint_observation`), ``M_j`` its valid, observed and agreeing
        pixels; ``helper_check`` is then not used, the guard is. On 80 strong-blur
        sessions (``benchmarks/bench_multi.py quality --joint``, k0–39 and k80–119) the
        joint solve alone fell more than 0.05 dB below the single frame on 3 (worst
        −0.85 dB, hubble/k13), where the penalty never did (docs/alignment.md, *Joint data
        terms*). ``"select"`` (default since session 17): both solves, then per region the
        joint solve where it still explains the main observation about as well as the
        single-frame result, else the penalty's result (:func:`phonedeblur.guard.select_joint`,
        settings ``select``; then the guard); costs the joint solve's multi-frame stage on
        top of the penalty's (CPU 1.69× the penalty's on one 720×480 session with 4
        helpers, ``benchmarks/bench_multi.py speed --repeat 2``; 2.3–2.5× on two 400×300
        ones; noisy). Measured with ``benchmarks/bench_multi.py quality --select --skip-before`` on every session of
        the strong-blur sets run so far, it never fell more than 0.05 dB below the single
        frame and its mean gain was above +2.5 dB (docs/alignment.md, *Choosing per
        region*, with the figures and which sessions).
    select : SelectConfig
        Tolerance, ramp and window of the ``"select"`` choice
        (:class:`~phonedeblur.guard.SelectConfig`).
    saturation : SaturationConfig or None
        Clipped pixels (linear ≥ 0.98, any channel, grown 1 px) are left out of the data
        term of every deconvolution of the frame, with more alternations per β
        (:mod:`phonedeblur.saturation`; highlights stay highlights, no halos:
        ``benchmarks/bench_robust.py saturation``); on by default. ``None`` treats them as
        linear data. Frames with fewer than ``min_fraction`` (0.3 %) clipped pixels take the
        unchanged path.
    refine : RefineConfig or None
        Refine focal, td and readout per main frame by cross-frame consistency before any
        kernel is made (:func:`phonedeblur.refine.refine_calibration`; needs at least one
        helper); the result is ``DeblurResult.refinement``. ``None`` (default) uses the
        calibration as prepared.
    lambda_select : LambdaSelectConfig or None
        Choose the main frame's λ by cross-validation on the helpers: the main frame is
        deconvolved with λ_rule × each of ``factors`` and the λ whose estimate, blurred with
        each helper's kernels, best predicts that helper's own observation (stepped half an
        octave up) is used for the single- and multi-frame solves
        (:func:`phonedeblur.lambda_select.cross_validated_lambda`; ``DeblurResult.lambda_choice``).
        Needs a helper; costs 3–5 main-frame solves. ``None`` (default): the rule of
        ``lambda_per_noise`` (``deblur --lambda auto`` sets it for frames decoded from a video).
        On frames decoded from H.264 (seeds 1700–1705) it came within 0.3 dB of the best λ on
        10 of 12 sessions (the rule: 2), the multi-frame result +0.62 / +0.72 dB over the rule's
        (docs/deconvolution.md).
    ringing_guard : RingingGuardConfig or None
        Blend the main frame's single-frame estimate towards a more regularised one (λ ×
        ``lam_factor``) wherever its extra sharpening does not explain the observation
        better (:func:`phonedeblur.ringing.ringing_guard`: flat areas, wrong kernels); the
        blend is also the multi-frame solve's main estimate. ``None`` (default): off.
    """

    helpers: int = 4
    sync_mode: str = "auto"
    rectify: str = "auto"
    align_mode: str = "features"
    align_rates: str = "cubic"
    gamma: float = 2.2
    lambda_per_noise: float | str | None = "auto"
    lambda_noise_floor: float = 0.008
    kernels: KernelConfig = KernelConfig()
    deconv: DeconvConfig = MAIN_DECONV
    helper_deconv: DeconvConfig | None = HELPER_DECONV
    align_config: AlignConfig = AlignConfig()
    sync_config: SyncConfig | None = None
    helper_agreement: float | None = 8.0
    photometric: PhotometricConfig | None = None
    guard: GuardConfig | None = GuardConfig()
    helper_check: HelperCheckConfig | None = HelperCheckConfig()
    saturation: SaturationConfig | None = SaturationConfig()
    multi_frame: str = "select"
    select: SelectConfig = SelectConfig()
    refine: RefineConfig | None = None
    ringing_guard: RingingGuardConfig | None = None
    lambda_select: LambdaSelectConfig | None = None

    def __post_init__(self):
        for name, allowed in (("sync_mode", SYNC_MODES), ("rectify", RECTIFY_MODES), ("align_mode", ALIGN_MODES),
                              ("multi_frame", MULTI_MODES), ("align_rates", RATE_INTERPOLATIONS)):
            if getattr(self, name) not in allowed:
                raise ValidationError(f"PipelineConfig.{name} must be one of {allowed}, got {getattr(self, name)!r}")
        if self.helpers < 0:
            raise ValidationError(f"PipelineConfig.helpers must be >= 0, got {self.helpers}")
        lpn = self.lambda_per_noise
        if not (lpn is None or lpn in ("auto", "measured") or
                (isinstance(lpn, (int, float)) and not isinstance(lpn, bool) and lpn > 0)):
            raise ValidationError(f"PipelineConfig.lambda_per_noise must be > 0, 'measured', 'auto' or None, got {lpn!r}")
        if not (np.isfinite(self.lambda_noise_floor) and self.lambda_noise_floor > 0):
            raise ValidationError(f"PipelineConfig.lambda_noise_floor must be > 0, got {self.lambda_noise_floor}")
        if self.helper_agreement is not None and not self.helper_agreement > 0:
            raise ValidationError(f"PipelineConfig.helper_agreement must be > 0 or None, got {self.helper_agreement}")
        if self.sync_config is not None and not isinstance(self.sync_config, SyncConfig):
            raise ValidationError(f"PipelineConfig.sync_config must be a SyncConfig or None, "
                                  f"got {type(self.sync_config).__name__}")


@dataclass
class HelperRecord:
    """How one helper frame was used."""

    index: int
    sequence: int
    method: str
    weight_mean: float
    blurriness_mean: float
    n_inliers: int = 0
    gyro_disagreement_px: float = float("nan")
    valid_fraction: float = 0.0
    reason: str = ""
    used_fraction: float = 0.0      # of the frame, after the agreement mask (weights summed)
    align_sigma_px: float = float("nan")  # measured alignment uncertainty, corners px: gyro noise propagated (method "gyro"), photometric fit's, nan for features
    consistency: float = float("nan")  # ρ: its residual on the main data / the single frame's (whole frame)
    joint_consistency: float = float("nan")  # multi_frame="select": the joint term's ρ (median ē_j/ē_0 over tiles)


@dataclass
class DeblurResult:
    """A deblurred frame and how it was made.

    Attributes
    ----------
    image : (H, W[, 3]) uint8
        The final (multi-frame if helpers were used) display-referred image.
    single_image : (H, W[, 3]) uint8
        The single-frame result of the main frame.
    frame_index, sequence : int
    calibration : Calibration
        What was used; ``sync`` holds the sync summary when the sync ran.
    prepared : Prepared
        The calibration decision (:func:`phonedeblur.prepare.prepare`): ``how``, ``reason``.
    kernels : TileKernels
        The main frame's tile grid and kernels.
    helpers : list of HelperRecord
    timings_s : dict
        Seconds per stage (``sync``, ``kernels``, ``rectify``, ``deconv_main``,
        ``deconv_helpers``, ``align``, ``multiframe``, ``total``). ``sync`` is the time of
        the sync that made the calibration (run by this call or by the :class:`Prepared`
        it was given, then shared by every frame deblurred with it); ``total`` is this
        call's own time.
    """

    image: np.ndarray
    single_image: np.ndarray
    frame_index: int
    sequence: int
    calibration: Calibration
    kernels: TileKernels
    helpers: list = field(default_factory=list)
    timings_s: dict = field(default_factory=dict)
    sync: dict | None = None
    noise_std: float = float("nan")
    R_cam_imu: np.ndarray | None = None
    prepared: Prepared | None = None
    guard_fallback_fraction: float = 0.0  # of the frame given back to the single-frame result
    main_share: float = 0.0  # mean weight of the main frame's own estimate in the multi-frame penalty
    refinement: RefineResult | None = None  # PipelineConfig.refine's record (calibration: what was used)
    ringing_safe_fraction: float = 0.0  # of the single-frame result taken from the safer estimate
    lambda_choice: LambdaChoice | None = None  # PipelineConfig.lambda_select's record (without it: None)
    joint_fraction: float = float("nan")  # multi_frame="select": share of the frame taken from the joint solve


def choose_frame(session: Session, *, index: int | None = None, time_ns: int | None = None,
                 sharpest: bool = False, prepared: Prepared | None = None,
                 calibration: Calibration | None = None, R_cam_imu: np.ndarray | None = None) -> int:
    """Index of the main frame: given, nearest to a camera-clock time, or the sharpest.

    "Sharpest" is the frame whose gyro-predicted blur (mean kernel blurriness on a 3×3
    grid) is least among the frames the gyro covers, with ``prepared``'s calibration and
    track (default: :func:`~phonedeblur.prepare.prepare` with ``calibration`` /
    ``R_cam_imu`` given, else the recording's calibration). Default: the middle frame.
    """
    n = len(session.frames)
    if n == 0:
        raise ValidationError("the session has no frames")
    if index is not None:
        if not -n <= index < n:
            raise ValidationError(f"frame index {index} out of range (0..{n - 1})")
        return index % n
    if time_ns is not None:
        mids = np.array([f.mid_exposure_ns() for f in session.frames])
        return int(np.argmin(np.abs(mids - time_ns)))
    if not sharpest:
        return n // 2
    if prepared is None:
        prepared = prepare(session, calibration=calibration or session.calibration, R_cam_imu=R_cam_imu)
    cal, track, K = prepared.calibration, prepared.track, prepared.camera.K
    blur = np.full(n, np.inf)
    for i, f in enumerate(session.frames):
        try:
            grid = TileGrid.uniform(f.height, f.width, 3, 3, 0)
            blur[i] = frame_kernels(track, f, cal, K, grid=grid).blurriness.mean()
        except GyroCoverageError:
            continue
    if not np.isfinite(blur).any():
        raise GyroCoverageError("the gyro covers the exposure of no frame")
    return int(np.argmin(blur))


def choose_helpers(session: Session, main: int, count: int, track: OrientationTrack,
                   calibration: Calibration) -> list[int]:
    """Up to ``count`` nearest frames (alternating after/before) whose exposure the gyro covers."""
    out = []
    for d in range(1, len(session.frames)):
        for i in (main + d, main - d):
            if len(out) >= count:
                return out
            if 0 <= i < len(session.frames) and _covered(track, session.frames[i], calibration):
                out.append(i)
    return out


def _covered(track: OrientationTrack, f: Frame, cal: Calibration) -> bool:
    try:
        track.check_window(f.timestamp_ns, f.timestamp_ns + cal.readout_ns + f.exposure_ns)
        return True
    except GyroCoverageError:
        return False


def _centred_kernels(track, K, frame, cal, config: KernelConfig, grid) -> TileKernels:
    """Kernels for a rectified frame: each tile row centred on its own mid-exposure time.

    The tile grid follows the kernels' variation alone: the Γ rule bounds how far a tile's
    rows may be apart in readout time so that one kernel can carry their rolling-shutter
    shift, and rectified rows have none left (measured in docs/pipeline.md, *Strong
    rolling shutter*)."""
    base = frame_kernels(track, frame, cal, K, config=replace(config, gamma_threshold=0.0), grid=grid)
    ny, nx = base.grid.shape
    kernels = []
    for i in range(ny):
        v = base.centres_uv[i, 0, 1]
        t_ref = int(round(frame.row_start_ns(v, cal.readout_ns) + frame.exposure_ns / 2))
        kernels.append(render_kernels(track, K, frame, base.centres_uv[i], readout_ns=cal.readout_ns,
                                      t_ref_ns=t_ref, config=config))
    blur = np.array([[blurriness(k) for k in row] for row in kernels])
    return replace(base, kernels=kernels, blurriness=blur)


def _rectify(lin, track, K, frame, cal, backend):
    """Rolling-shutter rectified linear frame and its observed-pixel mask.

    Where the rectification has no source pixel (wedges along the edges when the camera
    turned during the readout) the image is filled with the nearest observed pixel, only
    to start the deconvolution, which treats those pixels as unobserved (``data_mask``)."""
    from .rolling_shutter import rectify_frame

    rect, valid = rectify_frame(lin, track, K, frame, readout_ns=cal.readout_ns, backend=backend)
    if valid.all():
        return rect.astype(np.float32, copy=False), None
    if not valid.any():
        raise ValidationError(f"frame {frame.sequence}: the rolling-shutter rectification left no valid pixel")
    # nearest observed pixel of each hole: OpenCV labels every zero (observed) pixel in
    # raster order and gives each hole pixel the label of its nearest one
    _, label = cv2.distanceTransformWithLabels((~valid).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_5,
                                               labelType=cv2.DIST_LABEL_PIXEL)
    out = np.array(rect, dtype=np.float32)
    holes = ~valid
    flat = out.reshape(holes.size, -1)                  # a view: rows are pixels
    flat[np.flatnonzero(holes)] = flat[np.flatnonzero(valid)[label[holes] - 1]]
    return out, valid


#: Best ``lambda_per_noise`` by JPEG quality, interpolated between and held beyond the ends
#: (``bench_pipeline.py tune --only lambda_per_noise --jpeg Q --sessions 8 --size 720x480``:
#: 80 → 3, 92 → 4, 95 → 5, 98 → 6, 100 → 6; docs/pipeline.md). Frames that are not JPEG
#: get the last value (measured at quality 100, the nearest to lossless).
LAMBDA_PER_NOISE_BY_JPEG = ((80, 3.0), (92, 4.0), (95, 5.0), (98, 6.0))


def lambda_per_noise_for(jpeg_quality: int | None) -> float:
    """The ``"auto"`` coefficient of :attr:`PipelineConfig.lambda_per_noise` for a frame."""
    q, c = zip(*LAMBDA_PER_NOISE_BY_JPEG)
    return float(c[-1] if jpeg_quality is None else np.interp(jpeg_quality, q, c))


def _deconv_config(config: PipelineConfig, noise_std: float, frame: Frame, *, helper: bool = False,
                   noise_level: float | None = None) -> DeconvConfig:
    base = config.helper_deconv if helper and config.helper_deconv is not None else config.deconv
    if base.lam is not None or config.lambda_per_noise is None:
        return base
    if config.lambda_per_noise == "measured":
        if noise_level is None:
            raise ValidationError("PipelineConfig.lambda_per_noise='measured' needs the frame's measured noise level")
        return replace(base, lam=LAMBDA_COEF / max(float(noise_level), config.lambda_noise_floor))
    if config.lambda_per_noise == "auto":
        lam = min(lambda_per_noise_for(frame.jpeg_quality) / max(noise_std, NOISE_STD_MIN), LAMBDA_COEF / config.lambda_noise_floor)
    else:
        lam = float(config.lambda_per_noise) / max(noise_std, NOISE_STD_MIN)
    return replace(base, lam=lam)


def _main_config(config: PipelineConfig, noise_std: float, frame: Frame, first) -> DeconvConfig:
    dc = _deconv_config(config, noise_std, frame, noise_level=first.noise_level)
    return saturated_config(dc, config.saturation) if first.saturated else dc


def _hole_args(config: PipelineConfig, dc: DeconvConfig, clipped, helper: bool = False) -> tuple[DeconvConfig, dict]:
    """The settings and extra :func:`deconvolve_tiles` arguments of a solve whose data weight
    excludes the clipped pixels ``clipped`` (:func:`saturation_weight`, or None: none):
    with ``SaturationConfig.per_tile`` only the tiles whose region holds an excluded pixel
    take :func:`saturated_config`'s alternations, otherwise every tile of the frame; a helper
    frame (``helper``) takes none of them unless ``SaturationConfig.helpers``."""
    if clipped is None or (helper and not config.saturation.helpers):
        return dc, {}
    sat = saturated_config(dc, config.saturation)
    if not config.saturation.per_tile:
        return sat, {}
    return dc, dict(hole_config=sat, holes=np.asarray(clipped) < 1)


class _Single(NamedTuple):
    """One frame deconvolved alone, and the (rectified) linear input it was solved from."""

    image: np.ndarray           # linear latent estimate
    kernels: TileKernels
    noise_std: float
    observed_image: np.ndarray  # the linear input (rectified unless rectify="none")
    observed: np.ndarray | None  # its data weight: observed and not clipped (None: every pixel)
    saturated: bool = False      # clipped pixels were excluded (phonedeblur.saturation)
    noise_level: float | None = None  # estimate_noise_level of the frame (before rectification)
    clipped: np.ndarray | None = None  # saturation_weight of the frame (0: excluded clipped pixel)


def _single(session, index, track, K, cal, config, job: Job, *, grid=None, noise_std=None) -> _Single:
    """Single-frame deconvolution of frame ``index`` (stages ``kernels``, ``rectify``,
    ``deconv_main`` or, with the main frame's ``grid``, ``deconv_helpers``)."""
    f = session.frames[index]
    resp = GammaResponse(config.gamma)
    lin = resp.to_linear(f.image)
    level = estimate_noise_level(lin) if config.lambda_per_noise == "measured" else None
    with job.stage("kernels"):
        if config.rectify == "none":
            tk = frame_kernels(track, f, cal, K, config=config.kernels, grid=grid)
        else:
            tk = _centred_kernels(track, K, f, cal, config.kernels, grid)
    observed = None
    if config.rectify != "none":
        with job.stage("rectify"):
            lin, observed = _rectify(lin, track, K, f, cal, config.rectify)
    if noise_std is None:
        noise_std = max(estimate_noise_std(lin), NOISE_STD_MIN)
    dc = _deconv_config(config, noise_std, f, helper=grid is not None, noise_level=level)
    clipped = None if config.saturation is None else saturation_weight(lin, config.saturation,
                                                                             kernel_radius_px=kernel_radius(tk.kernels))
    if clipped is not None:
        observed = combine_weights(observed, clipped)
    dc, holes = _hole_args(config, dc, clipped, helper=grid is not None)
    with job.stage("deconv_main" if grid is None else "deconv_helpers"):
        out = deconvolve_tiles(lin, tk.grid, tk.kernels, dc, noise_std=noise_std, data_mask=observed, job=job,
                               **holes)
    return _Single(out, tk, noise_std, lin, observed, clipped is not None, level, clipped)


def _tile_energy(r: np.ndarray, weight, grid: TileGrid) -> np.ndarray:
    """Weighted mean squared residual (over channels) per tile core, ``(ny, nx)``; nan where the
    weight covers less than 5 % of the core (:func:`~phonedeblur.guard.tile_means`)."""
    r2 = (r * r).mean(axis=2) if r.ndim == 3 else r * r
    w = np.ones(r2.shape, np.float32) if weight is None else np.asarray(weight, np.float32)
    return tile_means(r2, w, grid, 0.05)


def _joint_observation(h_single: _Single, H, mask, align_sigma_px, single, grid,
                       e0_tiles) -> tuple[HelperObservation, float]:
    """A helper's own observation, warped to the main frame, as a joint data term.

    ``mask``: its agreeing valid pixels in the main frame (:func:`agreement_mask`), times its
    own observed weight (saturation, rectification) carried by the same warp. The weight per
    tile, ``λ_j/λ = min(1, ē_0 / ē_j)`` × :func:`alignment_confidence`: ``ē_0`` the main
    frame's own mean squared residual ``‖k⊛Î − B‖²`` of its single-frame estimate ``Î``
    on the tile, ``ē_j`` the same of the helper's term, ``‖k_j⊛Î − B_j‖²`` over its mask:
    the helper's term gets the weight of its noise *and* model error (kernel, alignment)
    relative to the main frame's. Where the helper is sharper than the main frame,
    ``ē_j`` also holds detail ``Î`` lacks, so such a helper is weighted conservatively.
    Also returns ``ρ_j``, the median over tiles of ``ē_j / ē_0`` (nan without a tile).
    """
    shape = mask.shape
    obs, valid = warp_to_main(h_single.observed_image, H, shape)
    m = np.asarray(mask, np.float32) * valid
    if h_single.observed is not None:
        ow, _ = warp_to_main(np.asarray(h_single.observed, np.float32), H, shape)
        m = m * np.clip(ow, 0, 1)
    kern = mapped_kernels(h_single.kernels, H)
    ej = _tile_energy(reblur(single, grid, kern) - obs, m, grid)
    ratio = np.where(np.isfinite(ej) & np.isfinite(e0_tiles), np.minimum(1.0, e0_tiles / np.maximum(ej, 1e-20)), 0.0)
    w = ratio * alignment_confidence(align_sigma_px)
    rel = ej / e0_tiles
    rho = float(np.median(rel[np.isfinite(rel)])) if np.isfinite(rel).any() else float("nan")
    return HelperObservation(image=obs, mask=m.astype(np.float32), kernels=kern, weight=w), rho


def deblur_frame(session: Session, index: int | None = None, config: PipelineConfig = PipelineConfig(), *,
                 prepared: Prepared | None = None, calibration: Calibration | None = None,
                 R_cam_imu: np.ndarray | None = None, job: Job | None = None) -> DeblurResult:
    """Deblur one frame of ``session`` with the gyro and (optionally) its neighbours.

    Parameters
    ----------
    session : Session
    index : int, optional
        Main frame index (default: :func:`choose_frame`'s default, the middle frame).
    config : PipelineConfig
    prepared : Prepared, optional
        The calibration decision, camera and track (:func:`phonedeblur.prepare.prepare`);
        made here (with ``calibration`` / ``R_cam_imu`` if given) when None.
    calibration, R_cam_imu : optional
        Passed to :func:`~phonedeblur.prepare.prepare` when ``prepared`` is None, e.g. the
        ground truth for an oracle run.
    job : Job, optional
        Progress (this function's ``"main frame"``, ``"helper frames"``, ``"multi-frame"``
        steps, each stage's start and end, the sync's and the deconvolution's own) and
        cancellation. The stage times of this frame are ``DeblurResult.timings_s`` and are
        also added to ``job.timings_s``.

    Returns
    -------
    DeblurResult

    Raises
    ------
    SyncError
        The sync ran and failed (nothing is deblurred with a bad calibration).
    GyroCoverageError
        The gyro does not cover the main frame's exposure.
    Cancelled
        The job was cancelled.
    """
    job = as_job(job).child()
    given = prepared is not None
    with job.stage("total"):
        if prepared is None:
            prepared = prepare(session, config, job, calibration=calibration, R_cam_imu=R_cam_imu)
        result = _deblur_frame(session, index, config, prepared, job)
    result.timings_s = {**(prepared.timings_s if given else {}), **job.timings_s}
    return result


def _align_track(session, frame_ids, track, cal, R_cam_imu, config) -> OrientationTrack:
    """The orientation track of the helpers' gyro homographies (``config.align_rates``):
    ``track`` itself for ``"linear"``; for ``"cubic"`` the gyro over the frames' span (their
    exposures, plus 10 samples each side for the spline's ends) integrated on a cubic spline
    of the rates. Only relative rotations between these frames are taken from it."""
    if config.align_rates == "linear" or not frame_ids:
        return track
    g = _frames_gyro(session, frame_ids, cal)
    if len(g) < 4:
        return track
    return orientation_track(g, cal, R_cam_imu, rates=config.align_rates)


def _frames_gyro(session, frame_ids, cal) -> GyroSeries:
    """The gyro samples over the frames' exposures (camera clock), 10 samples more each side."""
    fr = [session.frames[i] for i in frame_ids]
    t = np.asarray(session.gyro.timestamps_ns, np.int64) - np.int64(cal.td_ns)
    period = float(np.median(np.diff(t)))
    lo = min(f.timestamp_ns for f in fr) - 10 * period
    hi = max(f.timestamp_ns + cal.readout_ns + f.exposure_ns for f in fr) + 10 * period
    sel = (t >= lo) & (t <= hi)
    return GyroSeries(session.gyro.timestamps_ns[sel], session.gyro.omega_rad_s[sel])


def _gyro_sigma(session, frame_ids, cal):
    """(noise std rad/s, sample period s) of the gyro over the frames' span
    (:func:`~phonedeblur.align.gyro_noise_std`), for the gyro homographies' σ."""
    g = _frames_gyro(session, frame_ids, cal)
    if len(g) < 16:
        return float("nan"), float("nan")
    return gyro_noise_std(g.omega_rad_s), float(np.median(np.diff(g.timestamps_ns))) * 1e-9


def _deblur_frame(session, index, config, prepared: Prepared, job: Job) -> DeblurResult:
    calibration, R_cam_imu, track, K = prepared.calibration, prepared.R_cam_imu, prepared.track, prepared.camera.K
    index = choose_frame(session, index=index)
    main = session.frames[index]
    track.check_window(main.timestamp_ns, main.timestamp_ns + calibration.readout_ns + main.exposure_ns)
    resp = GammaResponse(config.gamma)

    helper_ids = choose_helpers(session, index, config.helpers, track, calibration)
    refinement = None
    if config.refine is not None and helper_ids:
        with job.stage("refine"):
            refinement = refine_calibration(session, index, helper_ids, track, calibration, config.refine,
                                            gamma=config.gamma)
        if refinement.accepted:
            calibration = refinement.calibration
            track, K = orientation_track(session.gyro, calibration, R_cam_imu), session.camera_for(calibration).K
            helper_ids = choose_helpers(session, index, config.helpers, track, calibration)
    total = 2 + 2 * len(helper_ids)
    job.progress("main frame", 0, total)
    first = _single(session, index, track, K, calibration, config, job)
    safe_fraction = 0.0
    if config.ringing_guard is not None:
        with job.stage("ringing_guard"):
            dc = _main_config(config, first.noise_std, main, first)
            lam = dc.lam if dc.lam is not None else default_lambda(first.noise_std)
            safe = deconvolve_tiles(first.observed_image, first.kernels.grid, first.kernels.kernels,
                                    replace(dc, lam=lam * config.ringing_guard.lam_factor), noise_std=first.noise_std,
                                    data_mask=first.observed, job=job)
            rg = ringing_guard(first.image, safe, first.observed_image, first.kernels.grid, first.kernels.kernels,
                               first.noise_std, config.ringing_guard, data_mask=first.observed)
        first, safe_fraction = first._replace(image=rg.image), rg.safe_fraction
    single, tk, noise = first.image, first.kernels, first.noise_std
    single_u8 = resp.to_display_u8(single)
    final = single
    fallback = 0.0
    records, helpers, weights, masks = [], [], [], []
    e_single = None
    main_share = 0.0
    single_display = resp.to_display(single) if config.helper_agreement is not None else None
    joint = config.multi_frame in ("joint", "select")
    penalty = config.multi_frame in ("penalty", "select")
    observations, e0_tiles = [], None
    align_track = _align_track(session, [index, *helper_ids], track, calibration, R_cam_imu, config)
    gyro_noise, gyro_period = _gyro_sigma(session, [index, *helper_ids], calibration) if helper_ids else (0.0, 0.0)
    held_out = []           # the helpers' own observations for lambda_select (penalty mode)
    for n, h in enumerate(helper_ids):
        job.progress("helper frames", 1 + 2 * n, total)
        hf = session.frames[h]
        try:
            h_single = _single(session, h, track, K, calibration, config, job, grid=tk.grid)
        except ValidationError as e:
            # a helper that cannot be deconvolved (its blur exceeds max_kernel_px, its
            # rectification leaves no pixel) is left out; the main frame is still deblurred
            log.info("helper frame %d left out: %s", h, e)
            records.append(HelperRecord(index=h, sequence=hf.sequence, method="skipped", weight_mean=0.0,
                                        blurriness_mean=float("nan"), reason=f"left out: {e}"))
            continue
        h_lin, h_tk = h_single.image, h_single.kernels
        with job.stage("align"):
            H_gyro = frame_gyro_homography(align_track, K, main, hf, calibration.readout_ns)
            if config.align_mode == "features":
                blur = (frame_blur_extent_px(track, K, main, calibration.readout_ns),
                        frame_blur_extent_px(track, K, hf, calibration.readout_ns))
                al = align_pair(single_u8, resp.to_display_u8(h_lin), H_gyro, config.align_config,
                                deblurred_blur_extent_px=blur)
                H, method = al.H, al.method
                extra = dict(n_inliers=al.n_inliers, gyro_disagreement_px=al.gyro_disagreement_px, reason=al.reason)
            else:
                H, method, extra = H_gyro, "gyro", {"reason": "gyro alignment requested"}
            if method == "gyro":     # its σ from the gyro's measured noise over the frame gap
                gap_s = (hf.mid_exposure_ns(calibration.readout_ns) - main.mid_exposure_ns(calibration.readout_ns)) * 1e-9
                extra["align_sigma_px"] = gyro_homography_sigma_px(H_gyro, K, single.shape[1], single.shape[0],
                                                                   gyro_noise, gyro_period, gap_s)
            if config.photometric is not None:
                ph = refine_helper(single, h_single.observed_image, h_tk, H, config.photometric, H_prior=H_gyro,
                                   helper_mask=h_single.observed)
                if ph.accepted:
                    H, method = ph.H, method + "+photometric"
                extra["align_sigma_px"] = ph.sigma_px
            warped, valid = warp_to_main(h_lin, H, single.shape[:2])
            mask = valid
            if config.helper_agreement is not None:
                mask = agreement_mask(single_display, resp.to_display(warped), valid, factor=config.helper_agreement)
        if joint or config.lambda_select is not None:
            with job.stage("joint_terms"):
                if e0_tiles is None:
                    e0_tiles = _tile_energy(reblur(single, tk.grid, tk.kernels) - first.observed_image,
                                            first.observed, tk.grid)
                ob, rho_joint = _joint_observation(h_single, H, mask, extra.get("align_sigma_px"),
                                                   single, tk.grid, e0_tiles)
            (observations if joint else held_out).append(ob)
        if joint:
            extra["consistency"] = rho_joint
            if not penalty:
                w = observations[-1].weight
                records.append(HelperRecord(index=h, sequence=hf.sequence, method=method, weight_mean=float(w.mean()),
                                            blurriness_mean=float(h_tk.blurriness.mean()),
                                            valid_fraction=float(valid.mean()),
                                            used_fraction=float(np.mean(observations[-1].mask)), **extra))
                continue
            extra["joint_consistency"] = extra.pop("consistency")
        # weight: inverse blurriness (seed 001) times the alignment confidence (and the consistency)
        w = alignment_confidence(extra.get("align_sigma_px")) / np.maximum(h_tk.blurriness, 1e-6)
        if config.helper_check is not None:
            with job.stage("helper_check"):
                if e_single is None:
                    e_single = residual_energy(single, first.observed_image, tk.grid, tk.kernels,
                                               data_mask=first.observed, window_px=config.helper_check.window_px)
                rho, extra["consistency"] = helper_consistency(
                    warped, valid, single, first.observed_image, tk.grid, tk.kernels, config.helper_check,
                    data_mask=first.observed, single_energy=e_single, noise_std=noise)
            w = w * consistency_factor(rho, config.helper_check.scale)
        records.append(HelperRecord(index=h, sequence=hf.sequence, method=method, weight_mean=float(w.mean()),
                                    blurriness_mean=float(h_tk.blurriness.mean()),
                                    valid_fraction=float(valid.mean()), used_fraction=float(np.mean(mask)), **extra))
        helpers.append(warped)
        weights.append(w)
        masks.append(mask)
    main_dc = _deconv_config(config, noise, main, noise_level=first.noise_level)
    choice = None
    if config.lambda_select is not None and (observations or held_out):
        def solve(lam):
            dc, holes = _hole_args(config, replace(main_dc, lam=lam), first.clipped)
            return deconvolve_tiles(first.observed_image, tk.grid, tk.kernels, dc, noise_std=noise,
                                    data_mask=first.observed, job=job, **holes)

        with job.stage("lambda_select"):
            lam_rule = main_dc.lam if main_dc.lam is not None else default_lambda(noise)
            choice = cross_validated_lambda(solve, lam_rule, tk.grid, observations or held_out, config.lambda_select,
                                            rule_estimate=single if config.ringing_guard is None else None)
        single = final = choice.estimate
        single_u8 = resp.to_display_u8(single)
        main_dc = replace(main_dc, lam=choice.lam)
    joint_image = None
    if observations:
        job.progress("multi-frame", total - 1, total)
        with job.stage("multiframe"):
            dc, holes = _hole_args(config, main_dc, first.clipped)
            final = joint_image = deconvolve_tiles(first.observed_image, tk.grid, tk.kernels, dc,
                                                   noise_std=noise, main_estimate=single, data_mask=first.observed,
                                                   job=job, observations=observations, **holes)
    if helpers:
        job.progress("multi-frame", total - 1, total)
        if config.helper_check is not None:
            weights, mu_main = helper_weights(weights, tk.blurriness, main_share=config.helper_check.main_share)
            if mu_main is not None:      # the main frame's own estimate takes the weight the helpers lack
                main_share = float(np.mean(mu_main / (mu_main + sum(weights))))
                helpers, weights = helpers + [single], weights + [mu_main]
                masks = masks + [np.ones(single.shape[:2], np.float32)]
        with job.stage("multiframe"):
            dc, holes = _hole_args(config, main_dc, first.clipped)
            final = deconvolve_tiles(first.observed_image, tk.grid, tk.kernels, dc,
                                     helpers=helpers, helper_weights=weights, helper_masks=masks, noise_std=noise,
                                     main_estimate=single, data_mask=first.observed, job=job, **holes)
    select_fraction = float("nan")
    if joint_image is not None and helpers:
        # "select": the joint solve where it explains the main observation about as well as
        # the single-frame result does, the penalty's result where it does not
        with job.stage("select"):
            g = select_joint(joint_image, final, single, first.observed_image, tk.grid, tk.kernels, noise,
                             config.select, data_mask=first.observed)
        final, select_fraction = g.image, 1.0 - g.fallback_fraction
    if (helpers or observations) and config.guard is not None:
        with job.stage("guard"):
            g = consistency_guard(final, single, first.observed_image, tk.grid, tk.kernels, noise, config.guard,
                                  data_mask=first.observed)
        final, fallback = g.image, g.fallback_fraction
    job.progress("done", total, total)
    return DeblurResult(image=resp.to_display_u8(final), single_image=single_u8, frame_index=index,
                        sequence=main.sequence, calibration=calibration, kernels=tk, helpers=records,
                        sync=prepared.sync_summary(), noise_std=float(noise), R_cam_imu=R_cam_imu,
                        prepared=prepared, guard_fallback_fraction=float(fallback),
                        main_share=main_share, refinement=refinement, ringing_safe_fraction=safe_fraction,
                        lambda_choice=choice, joint_fraction=select_fraction)


__all__ = [
    "ALIGN_MODES", "DeblurResult", "MULTI_MODES", "HelperRecord", "LAMBDA_PER_NOISE_BY_JPEG", "PipelineConfig",
    "RECTIFY_MODES", "SYNC_MODES", "HELPER_DECONV", "MAIN_DECONV", "choose_frame", "choose_helpers", "deblur_frame", "lambda_per_noise_for",
]
