"""The pipeline end to end on simulated sessions, scored against ground truth."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from phonedeblur.errors import GyroCoverageError, SyncError, ValidationError
from phonedeblur.metrics import psnr
from phonedeblur.model import GyroSeries
from phonedeblur.motion import orientation_track
from phonedeblur.job import Job
from phonedeblur.pipeline import Cancelled, PipelineConfig, _rectify, choose_frame, deblur_frame
from phonedeblur.response import GammaResponse
from phonedeblur.rolling_shutter import rectify_frame
from phonedeblur.simulate import ShakeConfig, SimConfig, simulate_session

CFG = replace(SimConfig(), width=320, height=240, focal_px=330.0, n_frames=16, latent_frames=3,
              shake=ShakeConfig(shake_scale=4.0), td_ns=-18_000_000)


@pytest.fixture(scope="module")
def session():
    return simulate_session("astronaut", CFG, rng=21)[0]


@pytest.fixture(scope="module")
def results(session):
    idx = 8
    est = deblur_frame(session, idx, PipelineConfig())
    oracle = deblur_frame(replace(session, gyro=session.truth.gyro), idx, PipelineConfig(align_mode="gyro"),
                          calibration=session.truth.calibration, R_cam_imu=session.device.R_cam_imu)
    return idx, est, oracle


def test_multi_frame_beats_single_frame_beats_blurred(session, results):
    idx, est, oracle = results
    ref = session.truth.latent[session.frames[idx].sequence]
    p_blur = psnr(session.frames[idx].image, ref)
    p_single, p_multi = psnr(est.single_image, ref), psnr(est.image, ref)
    p_oracle = psnr(oracle.image, ref)
    assert p_single > p_blur + 1.0
    assert p_multi > p_single + 0.5
    assert p_multi > p_oracle - 1.0  # within 1 dB of the oracle with the true kernels
    assert est.sync is not None and est.sync["verdict"] == "good"
    assert est.prepared.how == "estimated" and oracle.prepared.how == "given"
    assert abs(est.calibration.td_ns - CFG.td_ns) < 2e6
    assert len(est.helpers) == 4 and all(h.method in ("features", "gyro") for h in est.helpers)
    # static scene: the agreement mask keeps nearly all of each helper's valid area
    assert all(0.8 < h.used_fraction <= h.valid_fraction + 1e-6 for h in est.helpers), est.helpers
    with pytest.raises(ValidationError, match="helper_agreement"):
        PipelineConfig(helper_agreement=0.0)
    assert set(est.timings_s) >= {"sync", "kernels", "deconv_main", "deconv_helpers", "align", "multiframe", "total"}


def test_lambda_follows_the_jpeg_quality():
    from phonedeblur.pipeline import LAMBDA_PER_NOISE_BY_JPEG, lambda_per_noise_for
    (q0, c0), (q1, c1) = LAMBDA_PER_NOISE_BY_JPEG[:2]
    assert lambda_per_noise_for(q0 - 20) == c0 and lambda_per_noise_for(100) == LAMBDA_PER_NOISE_BY_JPEG[-1][1]
    assert lambda_per_noise_for((q0 + q1) / 2) == pytest.approx((c0 + c1) / 2)
    assert lambda_per_noise_for(None) == LAMBDA_PER_NOISE_BY_JPEG[-1][1]
    for bad in (0.0, -1.0, "fast"):
        with pytest.raises(ValidationError, match="lambda_per_noise"):
            PipelineConfig(lambda_per_noise=bad)


def test_refuses_a_failed_sync(session):
    short = replace(session, frames=session.frames[:3])
    with pytest.raises(SyncError, match="Refusing"):
        deblur_frame(short, 1)


def test_refuses_when_the_gyro_does_not_cover_the_exposure(session):
    f = session.frames[8]
    g = session.gyro
    keep = (g.timestamps_ns - session.truth.calibration.td_ns < f.timestamp_ns - 5_000_000) | \
           (g.timestamps_ns - session.truth.calibration.td_ns > f.timestamp_ns + 80_000_000)
    holed = replace(session, gyro=GyroSeries(g.timestamps_ns[keep], g.omega_rad_s[keep]))
    with pytest.raises(GyroCoverageError, match="gap"):
        deblur_frame(holed, 8, PipelineConfig(helpers=0), calibration=session.truth.calibration)


def test_cancel_and_progress(session):
    seen = []
    job = Job(progress=lambda stage, d, t: seen.append(stage), cancel=lambda: "helper frames" in seen)
    with pytest.raises(Cancelled, match="helper frames"):
        deblur_frame(session, 8, PipelineConfig(helpers=2), calibration=session.truth.calibration, job=job)
    steps = [s for s in seen if s in ("main frame", "helper frames", "multi-frame")]
    assert steps == ["main frame", "helper frames"]
    # the main frame's stages ran (and were timed) before the cancel; the deconvolution's own progress came through
    assert {"kernels", "deconv_main"} <= set(job.timings_s) and "tiles" in seen


def test_choose_frame(session):
    assert choose_frame(session) == len(session.frames) // 2
    assert choose_frame(session, index=-1) == len(session.frames) - 1
    assert choose_frame(session, time_ns=session.frames[3].mid_exposure_ns() + 1000) == 3
    sharp = choose_frame(session, sharpest=True, calibration=session.truth.calibration)
    from phonedeblur.kernels import frame_kernels
    from phonedeblur.tiles import TileGrid

    g = TileGrid.uniform(CFG.height, CFG.width, 3, 3, 0)
    blur = [frame_kernels(session, i, session.truth.calibration, grid=g).blurriness.mean()
            for i in range(2, len(session.frames) - 2)]
    assert sharp == 2 + int(np.argmin(blur))


@pytest.mark.parametrize("backend", ["cpu", "gl", "none"])
def test_rolling_shutter_paths(session, backend):
    idx = 8
    ref = session.truth.latent[session.frames[idx].sequence]
    r = deblur_frame(session, idx, PipelineConfig(helpers=0, rectify=backend), calibration=session.truth.calibration)
    assert psnr(r.image, ref) > psnr(session.frames[idx].image, ref) + 1.0
    assert (r.timings_s.get("rectify", 0) > 0) == (backend != "none")


def test_rectification_holes_are_not_data():
    """Short exposure, long readout, strong shake: the rectified frame has empty wedges
    along its edges. They are filled from the nearest observed pixel and left out of the
    data term; filled with the unrectified pixels and taken as data (as before) this frame
    lost 5.9 dB to the no-rectification path."""
    cfg = replace(SimConfig(), width=720, height=480, focal_px=698.0, n_frames=8, latent_frames=1,
                  exposure_ns=6_000_000, readout_ns=29_000_000, shake=ShakeConfig(shake_scale=8.0), noise_std=0.01)
    s = simulate_session("brick", cfg, rng=207)[0]
    idx, cal = 4, s.truth.calibration
    frame = s.frames[idx]
    track = orientation_track(s.truth.gyro, cal, s.device.R_cam_imu)
    lin = GammaResponse().to_linear(frame.image)
    filled, observed = _rectify(lin, track, s.camera_for(cal).K, frame, cal, "cpu")
    assert observed is not None and 0.9 < observed.mean() < 0.995
    rect, valid = rectify_frame(lin, track, s.camera_for(cal).K, frame, readout_ns=cal.readout_ns, backend="cpu")
    assert np.array_equal(valid, observed) and np.array_equal(filled[valid], rect[valid])
    assert np.isin(filled[~valid][:, 0], rect[valid][:, 0]).all()       # copied from observed pixels
    ref = s.truth.latent[frame.sequence]
    p = {b: psnr(deblur_frame(s, idx, PipelineConfig(helpers=0, rectify=b), calibration=cal).image, ref)
         for b in ("cpu", "none")}
    assert p["cpu"] > p["none"] - 0.3 and p["cpu"] > psnr(frame.image, ref) + 10, p


def test_a_frame_whose_noise_measures_zero_is_deblurred_with_the_noise_floor():
    """A flat, noise-free frame decoded from JPEG 95 measures σ = 0 exactly (wavelet MAD); the
    guards' residual tests divide by σ², which failed with 'noise_std must be > 0' (found on an
    H.264 clock session of ``bench_robust.py lam``). The pipeline works at NOISE_STD_MIN."""
    from phonedeblur.deconv import estimate_noise_std
    from phonedeblur.pipeline import NOISE_STD_MIN
    from phonedeblur.response import GammaResponse
    from phonedeblur.simulate import SimConfig, simulate_session
    s, _ = simulate_session("clock", replace(SimConfig(), width=160, height=120, focal_px=155, n_frames=5,
                                             latent_frames=1, noise_std=0.0, jpeg_quality=95,
                                             shake=ShakeConfig(shake_scale=4.0)), rng=3)
    assert estimate_noise_std(GammaResponse(2.2).to_linear(s.frames[2].image)) == 0.0     # the case itself
    r = deblur_frame(s, 2, PipelineConfig(helpers=2, rectify="none"), calibration=s.truth.calibration)
    assert r.noise_std == NOISE_STD_MIN and len(r.helpers) == 2 and np.isfinite(r.image.astype(float)).all()
    truth = s.truth.latent[s.frames[2].sequence]
    assert psnr(r.image, truth) > psnr(s.frames[2].image, truth) + 1.0      # measured +2.5 dB (3.2 px blur)
