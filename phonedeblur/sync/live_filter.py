"""Live synchronisation: :class:`SyncFilter`, the offline filter fed frame by frame.

The same coarse stage, EKF and verdict as :func:`phonedeblur.sync.synchronise`
(:mod:`.offline`), started once ``SyncConfig.live_init_s`` seconds of frame pairs
are buffered and the gyro covers them.
"""

from __future__ import annotations

import collections
import logging
from dataclasses import dataclass

import numpy as np

from ..errors import GyroCoverageError
from ..model import Calibration, CameraModel, Frame, GyroSeries, Session
from .coarse import CoarseResult
from .config import SyncConfig, TrackConfig
from .ekf import CalibrationEKF, UpdateInfo, calibration_from_state
from .offline import SyncResult, _coarse, _failed, _finish, _judge, _x0_std0, undistort_pairs
from .tracks import FrameTracker
from .transfer import RawGyroTrack

__all__ = ["LiveEstimate", "SyncFilter", "live_tracking"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LiveEstimate:
    """What :meth:`SyncFilter.add_frame` returns: the current estimate (nominal before init).

    ``skipped`` counts the frames the converged policy did not track; ``converged`` is
    whether that policy is on now (see ``SyncConfig.live_converged_stride``).
    """

    initialised: bool
    calibration: Calibration
    R_cam_imu: np.ndarray
    frames: int
    pairs_used: int
    pending: int
    last_update: UpdateInfo | None = None
    skipped: int = 0
    converged: bool = False


# --------------------------------------------------------------------------- live
def live_tracking(tracking: TrackConfig, width: int) -> TrackConfig:
    """The tracking config of the live filter: ``track_level="auto"`` resolves to at least
    level 1 (half resolution) here. The live path has no like-with-like re-tracking, and
    plain tracks are the more biased the finer they are (the blurred-centroid bias:
    measured with ``benchmarks/bench_sync.py centroid``, plain tracks put the focal up to
    5.7 % off at full resolution and 2.4 % at half, on the 8 default 480×320 sessions)."""
    if not tracking.auto:
        return tracking
    from dataclasses import replace

    lvl = max(1, tracking.level_for(width))
    return replace(tracking, track_level=lvl, levels=max(int(tracking.levels), 4 - lvl))


class SyncFilter:
    """The same synchronisation, frame by frame, for the live link.

    Gyro arrives with :meth:`add_gyro`, frames with :meth:`add_frame`. The first
    ``config.live_init_s`` seconds of frame pairs are buffered; then the coarse stage runs
    on them, the EKF is started and fed those pairs, and every later pair updates the
    EKF as soon as the gyro covers it. :meth:`result` gives a :class:`SyncResult` at any
    time after initialisation.

    Converged policy (to bound the CPU of the live link): once the filter has made
    ``live_converged_updates`` updates and its td, focal and readout one-sigmas are below
    ``live_converged_fraction`` of ``max_std``, only one frame in
    ``live_converged_stride`` is tracked (against the previous tracked frame) and used;
    :meth:`wants_frame` says which, so that a caller may skip decoding the others
    (:meth:`skip_frame`). The first skipped or badly gated update (fewer than
    ``min_accept_fraction`` of its features accepted) returns to every frame.

    Parameters
    ----------
    camera : CameraModel
        Nominal intrinsics (principal point used; focal only bounds the coarse search).
    nominal : Calibration
        Nominal calibration (its readout is the starting value).
    R_cam_imu : (3, 3)
        Recorded axis mapping.
    config : SyncConfig
    """

    def __init__(self, camera: CameraModel, nominal: Calibration, R_cam_imu, config: SyncConfig = SyncConfig()):
        self.camera = camera
        self.nominal = nominal
        self.C_given = np.asarray(R_cam_imu, dtype=np.float64)
        self.config = config
        self.track = RawGyroTrack()
        self.tracker = FrameTracker(live_tracking(config.tracking, camera.width))
        self.ekf: CalibrationEKF | None = None
        self.coarse: CoarseResult | None = None
        self._pending: collections.deque = collections.deque()
        self._used: collections.deque = collections.deque(maxlen=config.live_keep_pairs)
        self._frames = 0
        self._prev_t: int | None = None
        self._offered = 0
        self._accepted = 0
        self._updates = 0
        self._last: UpdateInfo | None = None
        self._converged_at: int | None = None   # frame count when the converged policy started
        self._skipped = 0
        self._failed_init: tuple | None = None  # (t0, t1) of the pairs a failed coarse search used

    @classmethod
    def for_session(cls, session: Session, config: SyncConfig = SyncConfig()) -> "SyncFilter":
        """A filter set up with a session's camera, nominal calibration and ``R_cam_imu``."""
        return cls(session.camera, session.calibration, session.device.R_cam_imu, config)

    @property
    def initialised(self) -> bool:
        return self.ekf is not None

    def add_gyro(self, gyro: GyroSeries) -> None:
        """Append gyro samples (gyro clock; samples not after the last one are ignored).

        Before initialisation the new gyro may be what the buffered pairs waited for, so
        initialisation is tried here too, not only when a frame arrives."""
        self.track.extend(gyro)
        if self.ekf is None:
            self._try_init()
        self._drain()

    @property
    def converged(self) -> bool:
        """True while the converged policy skips frames (see ``SyncConfig.live_converged_stride``)."""
        return self._converged_at is not None

    def wants_frame(self) -> bool:
        """Whether the next :meth:`add_frame` will track its frame.

        False for frames the converged policy skips: a caller that can avoid decoding
        such a frame may call :meth:`skip_frame` instead of :meth:`add_frame`.
        """
        if self._converged_at is None:
            return True
        return (self._frames - self._converged_at) % max(1, int(self.config.live_converged_stride)) == 0

    def skip_frame(self) -> LiveEstimate:
        """Count a frame without tracking it (the converged policy); returns the estimate."""
        self._frames += 1
        self._skipped += 1
        return self.estimate()

    def _check_converged(self, info: UpdateInfo) -> None:
        cfg = self.config
        if cfg.live_converged_stride <= 1:
            return
        bad = bool(info.skipped) or (info.n_offered and info.n_accepted < cfg.min_accept_fraction * info.n_offered)
        if self._converged_at is not None:
            if bad:
                log.info("live sync: frame %d: update %s; tracking every frame again", self._frames,
                         info.skipped or f"accepted {info.n_accepted} of {info.n_offered}")
                self._converged_at = None
            return
        if bad or self._updates < cfg.live_converged_updates:
            return
        sd = np.sqrt(np.maximum(np.diag(self.ekf.P), 0.0))
        k, ms = cfg.live_converged_fraction, cfg.max_std
        if (sd[0] < k * ms["td_ms"] and sd[1] < k * ms["focal_rel"] * abs(self.ekf.x[1])
                and (not cfg.estimate_readout or sd[2] < k * ms["readout_ms"])):
            self._converged_at = self._frames
            log.info("live sync: converged after %d updates; tracking one frame in %d", self._updates,
                     cfg.live_converged_stride)

    def add_frame(self, frame: Frame) -> LiveEstimate:
        """Track the frame against the previous one, update when possible, return the estimate.

        Once converged, frames that :meth:`wants_frame` declines are only counted.
        """
        if not self.wants_frame():
            return self.skip_frame()
        pair = self.tracker.push(frame, self._frames)
        if pair is not None and self.camera.distortion is not None:
            pair = undistort_pairs([pair], self.camera)[0]
        self._frames += 1
        if pair is not None and len(pair) >= self.config.ekf.min_features:
            self._pending.append(pair)
        if self.ekf is None:
            self._try_init()
        self._drain()
        return self.estimate()

    def estimate(self) -> LiveEstimate:
        if self.ekf is None:
            return LiveEstimate(False, self.nominal, self.C_given, self._frames, 0, len(self._pending),
                                skipped=self._skipped)
        return LiveEstimate(True, calibration_from_state(self.ekf.x, self.ekf.P), self.ekf.C.copy(),
                            self._frames, self._updates, len(self._pending), self._last, self._skipped,
                            self._converged_at is not None)

    def _try_init(self) -> None:
        """Start the EKF from the coarse search on the buffered pairs whose whole td search
        window (``t1 + search_ms``) the gyro already covers.

        Only that covered prefix is used: while streaming, the gyro leads the newest frame
        by far less than ``search_ms`` (the live pipeline hands a frame over once the gyro
        is ~50 ms past it), so waiting for the gyro to pass the *newest* pair never ends.
        The later pairs stay buffered and update the EKF once it exists."""
        if len(self._pending) < 4:
            return
        reach = self.track.end_ns - self.config.search_ms * 1e6
        pairs = [p for p in self._pending if p.t1_ns <= reach]
        if len(pairs) < 4 or (pairs[-1].t1_ns - pairs[0].t0_ns) * 1e-9 < self.config.live_init_s:
            return
        key = (pairs[0].t0_ns, pairs[-1].t1_ns)
        if key == self._failed_init:
            return  # the coarse search already failed on exactly these pairs
        coarse = _coarse(self.config, pairs, self.track, self.camera, self.nominal, self.C_given)
        if not np.isfinite(coarse.score) or coarse.score < self.config.min_coarse_score:
            log.warning("live sync: coarse search failed (score %.2f); retrying with the next frames", coarse.score)
            self._failed_init = key
            # keep a sliding window so that a bad start (no motion yet) does not block forever
            while len(self._pending) > 4 and (self._pending[-1].t1_ns - self._pending[0].t0_ns) * 1e-9 > \
                    self.config.live_init_s * 0.5:
                self._pending.popleft()
            return
        self.coarse = coarse
        x0, std0 = _x0_std0(coarse, self.nominal, self.config)
        cam = self.camera
        self.ekf = CalibrationEKF(x0, std0, coarse.R_cam_imu, cam.K[0, 2], cam.K[1, 2], self.config.ekf)

    def _drain(self) -> None:
        if self.ekf is None:
            return
        while self._pending:
            p = self._pending[0]
            x = self.ekf.x
            t_need = p.t1_ns + 0.5 * p.exposure1_ns + max(x[2], 0) * 1e6 + x[0] * 1e6 + 5e6
            if self.track.end_ns < t_need:
                return
            self._pending.popleft()
            if not self.ekf.covers(p, self.track):
                continue
            dt = 0.0 if self._prev_t is None else (p.t1_ns - self._prev_t) * 1e-9
            self._prev_t = p.t1_ns
            self.ekf.predict(dt)
            try:
                info = self.ekf.update(p, self.track)
            except GyroCoverageError:   # a finite-difference step left the gyro span
                continue
            self._last = info
            self._offered += info.n_offered
            self._accepted += info.n_accepted
            self._updates += info.n_accepted > 0 and not info.skipped
            self._used.append(p)
            self._check_converged(info)

    def result(self) -> SyncResult:
        """The current estimate as a :class:`SyncResult` (``failed`` before initialisation).

        Judged as offline (:func:`phonedeblur.sync.offline._judge`): the block
        cross-validation over the pairs kept (at most ``live_keep_pairs``; ``cv_blocks``
        EKF passes, so it costs about that many times the filter's own work on them), the
        stated one-sigmas ``max(EKF, jackknife)`` with the residual variance factor applied
        only when it widens, and the kernel cost of that uncertainty over the frames of the
        kept pairs. The tracking-scale check is not run (the live filter keeps no frames to
        track again); ``cross_validation["scale_check"]`` says so.
        """
        if self.ekf is None:
            return _failed(f"not initialised: {self._frames} frames, {len(self._pending)} pairs buffered "
                           f"(need {self.config.live_init_s} s of frames with gyro and motion)",
                           self.nominal, self.C_given, tuple(self._pending))
        cam = self.camera
        pairs = list(self._used)
        res = _finish(self.config, self.coarse, self.ekf, pairs, self.track, self.nominal,
                      self.C_given, cam.K[0, 2], cam.K[1, 2], self._updates, self._offered, self._accepted,
                      self.coarse.axes_detected)
        frames = {}
        for p in pairs:
            frames.setdefault(p.index0, (p.t0_ns, p.exposure0_ns))
            frames.setdefault(p.index1, (p.t1_ns, p.exposure1_ns))
        gyro = GyroSeries(np.asarray(self.track.raw_times_ns, np.int64).copy(),
                          np.asarray(self.track.raw_omega, np.float64).copy())
        _, std0 = _x0_std0(self.coarse, self.nominal, self.config)
        return _judge(self.config, res, self.ekf, pairs, self.track, self.nominal, self.C_given, cam, std0, None,
                      gyro, [frames[k] for k in sorted(frames)], 0.0, "",
                      {"skipped": "live: the filter keeps no frames to track again"})
