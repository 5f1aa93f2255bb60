"""Gyro-camera synchronisation: coarse search, EKF, live filter, CLI (issue 4)."""

import dataclasses
import json

import numpy as np
import pytest

from phonedeblur.errors import SyncError
from phonedeblur.model import GyroSeries
from phonedeblur.simulate import ShakeConfig, SimConfig, simulate_session
from phonedeblur.sync import SyncConfig, SyncFilter, signed_permutations, synchronise
from phonedeblur.sync.coarse import coarse_sync
from phonedeblur.sync.tracks import track_frames
from phonedeblur.sync.transfer import RawGyroTrack

TRUE = dict(td_ns=-47_000_000, focal_px=290.0, readout_ns=24_000_000, bias_rad_s=(0.007, -0.004, 0.005))


@pytest.fixture(scope="module")
def session():
    cfg = SimConfig(width=320, height=240, n_frames=75, exposure_ns=8_000_000, nominal_focal_px=330.0,
                    nominal_readout_ns=18_000_000, nominal_td_ns=53_000_000, **TRUE)
    s, _ = simulate_session("astronaut", cfg, rng=11)
    return s


@pytest.fixture(scope="module")
def result(session):
    return synchronise(session)


def _errors(cal, truth):
    return (abs(cal.td_ns - truth.td_ns) / 1e6, abs(cal.focal_px / truth.focal_px - 1),
            abs(cal.readout_ns - truth.readout_ns) / 1e6, np.abs(cal.bias_rad_s - truth.bias_rad_s).max())


def test_synchronise_recovers_calibration_from_a_wrong_guess(session, result):
    truth = session.truth.calibration
    assert abs(session.calibration.td_ns - truth.td_ns) == 100_000_000  # the guess is 100 ms off
    td, focal, readout, bias = _errors(result.calibration, truth)
    assert td < 0.5 and focal < 0.01 and readout < 1.0 and bias < 2e-3, (td, focal, readout, bias)
    assert result.verdict == "good", result.reason
    assert result.calibration.source == "estimated"
    assert set(result.calibration.std) >= {"td_ns", "focal_px", "readout_ns", "bias_x_rad_s"}
    assert 0 < result.calibration.std["td_ns"] < 1e6
    assert result.residual_after_px < 0.5 * result.residual_before_px
    assert result.covariance.shape == (6, 6) and len(result.state_names) == 6
    np.testing.assert_allclose(result.R_cam_imu, session.device.R_cam_imu)


def test_wrong_axis_mapping_is_detected(session):
    wrong = dataclasses.replace(session, device=dataclasses.replace(session.device, R_cam_imu=np.eye(3)))
    r = synchronise(wrong, SyncConfig(passes=1))
    assert r.axes_detected
    np.testing.assert_allclose(r.R_cam_imu, session.device.R_cam_imu)
    assert abs(r.calibration.td_ns - session.truth.calibration.td_ns) < 1e6
    assert r.residual_after_px < r.residual_before_px


def test_signed_permutations_are_the_24_cube_rotations():
    P = signed_permutations()
    assert len(P) == 24
    assert len({m.tobytes() for m in P}) == 24
    for m in P:
        np.testing.assert_allclose(m @ m.T, np.eye(3))
        assert np.linalg.det(m) == pytest.approx(1.0)


def test_coarse_search_alone_lands_in_the_ekf_basin(session):
    pairs = track_frames(session.frames)
    track = RawGyroTrack.from_gyro(session.gyro)
    K = session.camera.K
    c = coarse_sync(pairs, track, cx=K[0, 2], cy=K[1, 2], width=320, nominal_focal_px=330.0,
                    readout_ns=18e6, R_cam_imu=session.device.R_cam_imu)
    truth = session.truth.calibration
    # readout guess is 6 ms short: the mean row time, hence td, is off by about 3 ms
    assert abs(c.td_ns - truth.td_ns) < 5e6
    assert abs(c.focal_px / truth.focal_px - 1) < 0.05
    assert c.score > 0.9 and c.runner_up_score < c.score - 0.2


def test_live_filter_matches_offline(session):
    f = SyncFilter.for_session(session, SyncConfig(live_init_s=1.5))
    g = session.gyro
    est = None
    first = f.add_frame(session.frames[0])
    assert not first.initialised
    # gyro arrives in batches, slightly ahead of the frames (as a phone streams it)
    period = 1e9 / 30
    for i, frame in enumerate(session.frames[1:], start=1):
        upto = frame.timestamp_ns + 0.4e9
        f.add_gyro(g.slice_ns(int(g.timestamps_ns[0]), int(upto)))
        est = f.add_frame(frame)
    f.add_gyro(g)
    assert est.initialised
    r = f.result()
    truth = session.truth.calibration
    td, focal, readout, bias = _errors(r.calibration, truth)
    assert td < 1.0 and focal < 0.02 and readout < 2.0, (td, focal, readout)
    assert r.residual_after_px < r.residual_before_px


def test_incremental_gyro_track_equals_batch_and_cubic_beats_linear():
    t = (np.arange(0, 800) * 5_000_000).astype(np.int64)
    w = np.zeros((t.size, 3))
    w[:, 0] = 0.3 * np.cos(2 * np.pi * 10 * t * 1e-9)
    w[:, 2] = 0.05
    g = GyroSeries(t, w)
    batch = RawGyroTrack.from_gyro(g)
    inc = RawGyroTrack()
    for k in range(0, t.size, 23):
        inc.extend(GyroSeries(t[k:k + 23], w[k:k + 23]))
    inc.flush()
    np.testing.assert_allclose(inc.quats, batch.quats, atol=1e-12)
    s0, s1 = np.array([1.0e9, 2.3e9]), np.array([1.033e9, 2.35e9])
    exact = 0.3 / (2 * np.pi * 10) * (np.sin(2 * np.pi * 10 * s1 * 1e-9) - np.sin(2 * np.pi * 10 * s0 * 1e-9))
    err_cubic = np.abs(batch.integral(s1)[:, 0] - batch.integral(s0)[:, 0] - exact).max()
    lin = RawGyroTrack.from_gyro(g, upsample=1)
    err_lin = np.abs(lin.integral(s1)[:, 0] - lin.integral(s0)[:, 0] - exact).max()
    assert err_cubic < err_lin / 5
    # a zero exposure window is the point orientation
    np.testing.assert_allclose(batch.window_mean(s0, 0.0), batch.at(s0))


def test_flat_scene_fails_with_a_reason():
    s, _ = simulate_session("flat", SimConfig(width=160, height=120, n_frames=15, exposure_ns=5_000_000), rng=1)
    r = synchronise(s)
    assert r.verdict == "failed"
    assert "pairs" in r.reason or "match" in r.reason


def test_too_little_motion_is_not_good():
    cfg = SimConfig(width=240, height=180, n_frames=40, exposure_ns=5_000_000, focal_px=220.0,
                    shake=ShakeConfig(shake_scale=0.03))
    s, _ = simulate_session("astronaut", cfg, rng=2)
    r = synchronise(s)
    assert r.verdict in ("weak_motion", "failed"), r.reason


def test_cancel_raises(session):
    with pytest.raises(SyncError, match="cancelled"):
        synchronise(session, cancel=lambda: True)


def test_cli_writes_a_new_file_and_refuses_in_place(session, tmp_path, capsys):
    from phonedeblur.cli import main
    from phonedeblur.recording import read_session, write_session

    src = tmp_path / "rec.mcap"
    short = dataclasses.replace(session, frames=session.frames[:50])
    write_session(src, short)
    out = tmp_path / "synced.mcap"
    rc = main(["sync", str(src), "-o", str(out), "--json"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["verdict"] == "good" and summary["written"] == str(out)
    got, _ = read_session(out)
    assert got.calibration.source == "estimated"
    assert abs(got.calibration.td_ns - session.truth.calibration.td_ns) < 1e6
    before = src.read_bytes()
    assert main(["sync", str(src), "-o", str(src)]) == 2
    assert src.read_bytes() == before
