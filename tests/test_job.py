"""The one job object: progress, cancel from a progress callback, stage timing.

Cancelling from inside a progress callback must stop sync, deconvolution, rectification,
import and the pipeline with the same :class:`phonedeblur.errors.Cancelled`."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from phonedeblur.deconv import deconvolve_tiles
from phonedeblur.errors import Cancelled, PhonedeblurError, SyncError
from phonedeblur.job import Job, as_job
from phonedeblur.tiles import TileGrid


def cancelling_at(stage: str, after: int = 1):
    """A job whose progress callback cancels it the ``after``-th time ``stage`` reports."""
    seen = []

    def progress(s, done, total):
        seen.append((s, done, total))
        if sum(x[0] == stage for x in seen) >= after:
            job.cancel()

    job = Job(progress=progress)
    return job, seen


def test_job_basics():
    job = Job()
    job.progress("a", 1, 2)           # no callback: nothing happens
    with job.stage("x"):
        pass
    with job.stage("x"):
        pass
    assert set(job.timings_s) == {"x"} and job.timings_s["x"] >= 0
    child = job.child()
    with child.stage("y"):
        pass
    assert "y" in child.timings_s and "y" in job.timings_s and "x" not in child.timings_s
    child.cancel()                    # cancelling a child cancels the whole job
    assert job.cancelled
    with pytest.raises(Cancelled, match="during z"):
        job.progress("z", 0, 1)
    assert issubclass(Cancelled, PhonedeblurError) and not issubclass(Cancelled, SyncError)
    assert as_job(job) is job and isinstance(as_job(None), Job)
    ev = threading.Event()
    j2 = Job(cancel=ev)
    j2.check()
    ev.set()
    with pytest.raises(Cancelled):
        j2.check("here")
    with pytest.raises(TypeError):
        Job(cancel=True)


def test_stage_times_even_on_error():
    job = Job()
    with pytest.raises(ZeroDivisionError):
        with job.stage("bad"):
            1 / 0
    assert "bad" in job.timings_s


def test_cancel_from_progress_during_sync(small_session):
    from phonedeblur.sync import synchronise

    job, seen = cancelling_at("tracking", after=2)
    with pytest.raises(Cancelled, match="tracking"):
        synchronise(small_session, job=job)
    assert [s for s, _, _ in seen] == ["tracking", "tracking"]   # stopped right at the cancelling call


def test_cancel_from_progress_during_deconvolution():
    rng = np.random.default_rng(0)
    img = rng.random((64, 96)).astype(np.float32)
    k = np.full((3, 3), 1 / 9, np.float32)
    grid = TileGrid.uniform(64, 96, 2, 2, overlap_px=8)
    job, seen = cancelling_at("tiles", after=1)
    with pytest.raises(Cancelled, match="tiles"):
        deconvolve_tiles(img, grid, [[k, k], [k, k]], noise_std=0.01, job=job)
    assert seen == [("tiles", 1, 4)]


def test_cancel_from_progress_during_rectification(small_session):
    from phonedeblur.rolling_shutter import rectify_session

    job, seen = cancelling_at("rectify", after=2)
    with pytest.raises(Cancelled, match="rectify"):
        rectify_session(small_session, calibration=small_session.truth.calibration, backend="cpu", job=job)
    assert seen == [("rectify", 1, len(small_session.frames)), ("rectify", 2, len(small_session.frames))]


def test_cancel_from_progress_during_pipeline_sync(small_session):
    """The pipeline forwards the sync's progress: a cancel there stops deblur_frame."""
    from phonedeblur.pipeline import PipelineConfig, deblur_frame

    job, seen = cancelling_at("tracking", after=1)
    with pytest.raises(Cancelled, match="tracking"):
        deblur_frame(small_session, 3, PipelineConfig(sync_mode="estimate", helpers=0), job=job)
    assert seen[0] == ("total", 0, 1) and ("sync", 0, 1) in seen and seen[-1][0] == "tracking"
    assert "sync" in job.timings_s


def test_cancel_from_progress_during_import():
    from pathlib import Path

    from phonedeblur.importers import import_recording

    fix = Path(__file__).resolve().parent / "fixtures" / "importers" / "opencamera_sensors"
    job, seen = cancelling_at("import", after=2)
    with pytest.raises(Cancelled, match="import"):
        import_recording(fix, job=job)
    assert [s for s, _, _ in seen] == ["import", "import"]


@pytest.mark.parametrize("stage, after", [("blind MDF", 2), ("tiles", 1)])
def test_cancel_from_progress_during_blind_deblurring(small_session, stage, after):
    """The blind (no-gyro) path takes the same Job: a cancel in the MDF estimation or in its
    final deconvolution raises the one Cancelled, at the cancelling call."""
    from phonedeblur.blind import BlindConfig, deblur_frame_blind

    job, seen = cancelling_at(stage, after=after)
    with pytest.raises(Cancelled, match=stage):
        deblur_frame_blind(small_session, 2, BlindConfig(alternations=1, final_alternations=1), job=job)
    assert seen[-1][0] == stage and sum(s == stage for s, _, _ in seen) == after
    if stage == "tiles":   # the estimation ran to its end first, reporting every alternation
        mdf = [d for s, d, t in seen if s == "blind MDF"]
        assert mdf == list(range(len(mdf))) and mdf[-1] == next(t for s, _, t in seen if s == "blind MDF")


def test_blind_deblurring_reports_its_stages(small_session):
    from phonedeblur.blind import BlindConfig, deblur_frame_blind

    seen = []
    job = Job(progress=lambda s, d, t: seen.append(s))
    r = deblur_frame_blind(small_session, 2, BlindConfig(alternations=1, final_alternations=1), job=job)
    assert {"ego_motion", "latent", "total"} <= set(r.timings_s) <= set(job.timings_s)
    assert r.timings_s["total"] >= r.timings_s["ego_motion"] + r.timings_s["latent"] - 1e-6
    assert {"blind MDF", "tiles", "ego_motion", "latent"} <= set(seen)
