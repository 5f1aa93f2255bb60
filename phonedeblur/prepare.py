"""One calibration policy: what a session's frames are deblurred with, decided in one place.

:func:`prepare` turns a session and the pipeline settings into a :class:`Prepared`: the
calibration (td, focal, readout, gyro bias), ``R_cam_imu``, the camera intrinsics for that
calibration and the orientation track (the gyro integrated on the camera clock). Every
caller that deblurs uses it — :func:`phonedeblur.pipeline.deblur_frame` (when not given
one), ``phonedeblur deblur`` (once for ``--all``), :func:`phonedeblur.evaluate.evaluate_session`
and the live path — so the same session and settings always give the same decision.

The decision (``Prepared.how``), in this order:

* **given** / **estimated** — the caller passed ``calibration=`` (and optionally
  ``R_cam_imu=``): an oracle's truth, or an estimate made elsewhere, e.g. the live
  :class:`~phonedeblur.sync.SyncFilter`; ``how`` is ``"estimated"`` when that calibration's
  ``source`` is ``"estimated"``, else ``"given"``. No sync runs.
* **recording** — ``config.sync_mode == "auto"`` and the recording's calibration is an estimate
  or the simulator's truth (``source`` ``"estimated"``/``"truth"``): used as it is.
* **estimated** — otherwise (``"auto"`` with a nominal calibration, or ``"estimate"``) the
  offline sync (:func:`phonedeblur.sync.synchronise`) runs; its verdict must be ``good``.
* **forced** — the recording's calibration used although it is not an estimate:
  ``config.sync_mode == "recording"``, or the sync failed and the caller passed
  ``allow_unsynced=True`` (evaluation, a live session that allows it); ``sync_failure``
  says why.
* **refused** — the sync failed and ``allow_unsynced`` is False: :class:`SyncError` is
  raised (nothing is deblurred with a bad calibration). Its message names the verdict and
  says how to force.

From a live session (``phonedeblur.live``), for the window session of a deblur request::

    est = sync_hook.calibration()          # the live SyncFilter's estimate, or None
    p = prepare(window, PipelineConfig(), job, calibration=est,
                R_cam_imu=sync_hook.R_cam_imu() if est is not None else None,
                allow_unsynced=live_config.allow_unsynced)
    result = deblur_frame(window, pos, prepared=p, job=job)
    p.decision                              # e.g. "estimated (given)", for the status line

Everything here is on the camera clock of :mod:`phonedeblur.model` (``t_gyro = t_cam + td``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from .errors import SyncError
from .job import Job, as_job
from .model import Calibration, CameraModel, Session
from .motion import OrientationTrack, orientation_track

if TYPE_CHECKING:  # pragma: no cover
    from .pipeline import PipelineConfig

HOWS = ("given", "estimated", "recording", "forced")


@dataclass(frozen=True)
class Prepared:
    """What a session's frames are deblurred with (see the module docstring).

    Attributes
    ----------
    calibration : Calibration
    R_cam_imu : (3, 3) float64
        Camera-from-IMU rotation (the sync's detected axis mapping when it ran).
    camera : CameraModel
        ``session.camera_for(calibration)``: intrinsics with the calibration's focal.
    track : OrientationTrack
        ``orientation_track(session.gyro, calibration, R_cam_imu)`` (camera clock).
    how : {"given", "estimated", "recording", "forced"}
    reason : str
        One line on why, for reports.
    sync : SyncResult or None
        The offline sync's result when it ran (also when it failed and was forced past).
    sync_failure : str or None
        The refusal message when the sync failed and ``allow_unsynced`` forced past it.
    timings_s : dict
        ``{"sync": seconds}`` when the sync ran.
    """

    calibration: Calibration
    R_cam_imu: np.ndarray
    camera: CameraModel
    track: OrientationTrack
    how: str
    reason: str
    sync: object = None
    sync_failure: str | None = None
    timings_s: dict = field(default_factory=dict)

    @property
    def decision(self) -> str:
        """``how`` and ``reason`` in one line."""
        return f"{self.how} ({self.reason})"

    def sync_summary(self) -> dict | None:
        """The sync's JSON-ready summary, or None when no sync ran."""
        return None if self.sync is None else self.sync.summary()


def uses_recording(session: Session, config: "PipelineConfig") -> bool:
    """Whether :func:`prepare` (given no calibration) takes the recording's calibration
    without running the sync: ``sync_mode`` "recording", or "auto" with an estimate or
    the truth in the recording."""
    return config.sync_mode == "recording" or (
        config.sync_mode == "auto" and session.calibration.source in ("estimated", "truth"))


def prepare(session: Session, config: "PipelineConfig | None" = None, job: Job | None = None, *,
            calibration: Calibration | None = None, R_cam_imu: np.ndarray | None = None,
            allow_unsynced: bool = False) -> Prepared:
    """Decide the calibration of ``session`` and build the camera and orientation track.

    Parameters
    ----------
    session : Session
    config : PipelineConfig, optional
        Its ``sync`` mode and ``sync_config`` (default ``PipelineConfig()``).
    job : Job, optional
        Progress and cancellation of the sync (stage ``"sync"``, timed).
    calibration, R_cam_imu : optional
        Use these (``how`` ``"given"``/``"estimated"``); ``R_cam_imu`` alone keeps the
        policy for the calibration and replaces the axis mapping.
    allow_unsynced : bool
        A failed sync falls back to the recording's calibration (``how="forced"``)
        instead of raising.

    Raises
    ------
    SyncError
        The sync ran, its verdict is not ``good`` and ``allow_unsynced`` is False.
    Cancelled
        The job was cancelled during the sync.
    """
    if config is None:
        from .pipeline import PipelineConfig

        config = PipelineConfig()
    job = as_job(job)
    sync, failure, timings = None, None, {}
    R = session.device.R_cam_imu
    if calibration is not None:
        cal = calibration
        how = "estimated" if cal.source == "estimated" else "given"
        reason = f"{cal.source} calibration given by the caller"
    elif uses_recording(session, config):
        cal = session.calibration
        how = "recording" if cal.source in ("estimated", "truth") else "forced"
        reason = f"the recording's {cal.source} calibration" + (
            "" if how == "recording" else ", used as it is (sync 'recording')")
    else:
        from .errors import ValidationError
        from .sync import SyncConfig, synchronise

        if config.sync_config is not None and not isinstance(config.sync_config, SyncConfig):
            raise ValidationError(f"PipelineConfig.sync_config must be a SyncConfig or None, "
                                  f"got {type(config.sync_config).__name__}")
        sync_job = job.child()
        with sync_job.stage("sync"):
            sync = synchronise(session, config.sync_config or SyncConfig(), job=sync_job)
        timings = dict(sync_job.timings_s)
        if sync.verdict == "good":
            cal, R, how = sync.calibration, sync.R_cam_imu, "estimated"
            reason = f"sync good: {sync.reason}"
        else:
            failure = (f"gyro-camera sync {sync.verdict}: {sync.reason}. Refusing to deblur with an "
                       f"unreliable calibration (use --sync recording to force the recording's calibration)")
            if not allow_unsynced:
                raise SyncError(failure)
            cal, how = session.calibration, "forced"
            reason = f"sync {sync.verdict}, the recording's {cal.source} calibration used instead"
    if R_cam_imu is not None:
        R = np.asarray(R_cam_imu, dtype=np.float64)
    track = orientation_track(session.gyro, cal, R)
    return Prepared(calibration=cal, R_cam_imu=np.asarray(R, dtype=np.float64), camera=session.camera_for(cal),
                    track=track, how=how, reason=reason, sync=sync, sync_failure=failure, timings_s=timings)


__all__ = ["HOWS", "Prepared", "prepare", "uses_recording"]
