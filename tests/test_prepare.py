"""The one calibration policy (phonedeblur.prepare): given, recording, estimated, forced, refused."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from phonedeblur.errors import Cancelled, SyncError
from phonedeblur.job import Job
from phonedeblur.motion import orientation_track
from phonedeblur.pipeline import PipelineConfig, deblur_frame
from phonedeblur.prepare import HOWS, prepare


def test_given_and_recording(small_session):
    s = small_session
    assert s.calibration.source == "nominal"
    p = prepare(s, calibration=s.truth.calibration)
    assert p.how == "given" and p.sync is None and p.calibration is s.truth.calibration
    np.testing.assert_array_equal(p.R_cam_imu, s.device.R_cam_imu)
    assert p.camera.K[0, 0] == pytest.approx(s.truth.calibration.focal_px)
    ref = orientation_track(s.gyro, s.truth.calibration, s.device.R_cam_imu)
    t = s.frames[2].mid_exposure_ns()
    np.testing.assert_allclose(p.track.matrix_at(t), ref.matrix_at(t))
    est = replace(s.truth.calibration, source="estimated")
    assert prepare(s, calibration=est).how == "estimated"
    R = np.diag([1.0, -1.0, -1.0])
    assert np.array_equal(prepare(s, calibration=est, R_cam_imu=R).R_cam_imu, R)
    # a recording that holds an estimate (or the truth) is used as it is in "auto"
    rec = replace(s, calibration=est)
    p = prepare(rec, PipelineConfig(sync_mode="auto"))
    assert p.how == "recording" and p.calibration is est and "estimated" in p.reason
    # "recording" with a nominal calibration: forced, no sync
    p = prepare(s, PipelineConfig(sync_mode="recording"))
    assert p.how == "forced" and p.sync is None and p.calibration is s.calibration and p.how in HOWS


def test_failed_sync_refuses_or_is_forced(small_session):
    """6 frames of 160x120: the sync fails; refused by default, forced when allowed."""
    s = small_session
    with pytest.raises(SyncError, match="Refusing to deblur"):
        prepare(s, PipelineConfig(sync_mode="estimate"))
    p = prepare(s, PipelineConfig(sync_mode="estimate"), allow_unsynced=True)
    assert p.how == "forced" and p.sync is not None and p.sync.verdict != "good"
    assert "Refusing" in p.sync_failure and p.calibration is s.calibration and "sync" in p.timings_s
    # deblur_frame makes the same decision when not given one
    with pytest.raises(SyncError):
        deblur_frame(s, 3, PipelineConfig(sync_mode="estimate", helpers=0))
    r = deblur_frame(s, 3, PipelineConfig(helpers=0), prepared=p)
    assert r.prepared is p and r.timings_s["sync"] == p.timings_s["sync"] and r.sync["verdict"] == p.sync.verdict


def test_cancel_during_the_sync_of_prepare(small_session):
    job = Job(cancel=lambda: True)
    with pytest.raises(Cancelled):
        prepare(small_session, PipelineConfig(sync_mode="estimate"), job)
