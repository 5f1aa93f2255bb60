"""Gyro-camera synchronisation: coarse search, EKF, live filter, CLI (issue 4)."""

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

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
    assert "too little" in r.reason, r.reason


def test_cancel_raises(session):
    from phonedeblur.errors import Cancelled
    from phonedeblur.job import Job

    with pytest.raises(Cancelled, match="tracking frame 0"):
        synchronise(session, job=Job(cancel=lambda: True))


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


# --------------------------------------------------------------------------- speed-ups keep the numerics
def test_analytic_jacobian_matches_forward_differences(session):
    from phonedeblur.sync.ekf import _EPS, CalibrationEKF

    pairs = track_frames(session.frames[:12])
    track = RawGyroTrack.from_gyro(session.gyro)
    tr = session.truth.calibration
    x = np.array([tr.td_ns / 1e6 + 0.4, tr.focal_px * 1.02, tr.readout_ns / 1e6 - 2, *(tr.bias_rad_s + 0.003)])
    ekf = CalibrationEKF(x, np.ones(6), session.device.R_cam_imu, session.camera.K[0, 2], session.camera.K[1, 2])
    p = max(pairs, key=len)
    h0, H = ekf.measurement(x, p, track)
    cols = []
    for i in range(6):
        xe = x.copy()
        xe[i] += _EPS[i]
        he, _ = ekf.measurement(xe, p, track, with_jacobian=False)
        cols.append(((he - h0) / _EPS[i]).reshape(-1))
    H_fd = np.stack(cols, 1)
    np.testing.assert_allclose(h0, ekf.measurement(x, p, track, with_jacobian=False)[0])
    scale = np.abs(H_fd).max(0)
    assert np.all(scale > 0)
    assert np.all(np.abs(H - H_fd).max(0) <= 1e-3 * scale + 1e-9), np.abs(H - H_fd).max(0) / scale


def test_coarse_fit_from_moments_equals_direct_residuals(session):
    from phonedeblur.sync import coarse as C

    pairs = track_frames(session.frames[:40])
    track = RawGyroTrack.from_gyro(session.gyro)
    K = session.camera.K
    m = C.pair_motion(pairs, K[0, 2], K[1, 2], 20e6)
    # pair_motion equals a per-pair least-squares fit with one trimmed refit
    for k, p in enumerate([q for q in pairs if len(q) >= 8][:5]):
        u, v = p.pts0[:, 0] - K[0, 2], p.pts0[:, 1] - K[1, 2]
        d = p.pts1 - p.pts0
        n = len(p)
        A = np.zeros((2 * n, 3))
        A[:n, 0], A[:n, 2], A[n:, 1], A[n:, 2] = 1, -v, 1, u
        y = np.concatenate([d[:, 0], d[:, 1]])
        sol = np.linalg.lstsq(A, y, rcond=None)[0]
        res = np.abs(A @ sol - y)
        keep = res < 4 * 1.4826 * (np.median(res) + 1e-3) + 0.5
        sol = np.linalg.lstsq(A[keep], y[keep], rcond=None)[0]
        np.testing.assert_allclose(m.abc[k], sol, atol=1e-9)
    grid = np.arange(-60e6, 60e6 + 1, 10e6)
    th = track.integral(m.tau1[None] + grid[:, None]) - track.integral(m.tau0[None] + grid[:, None])
    dt = (m.tau1 - m.tau0) * 1e-9
    mom = C._moments(th, dt, m)
    for Cm in [session.device.R_cam_imu] + C.signed_permutations()[:3]:
        score, f, b = C._fit_scores(mom, Cm, m.r_typ_px, (10.0, 1e4), 4)
        for g in range(grid.size):
            if not np.isfinite(score[g]):
                continue
            phi = -(th[g] @ Cm.T)
            a, bb, c = m.abc.T
            ra = a - (f[g] * phi[:, 1] + f[g] * b[g, 1] * dt)      # bias_cam = -(fby/f, fbx/f, bz) convention
            rb = bb - (-f[g] * phi[:, 0] - f[g] * b[g, 0] * dt)
            rc = (c - (phi[:, 2] + b[g, 2] * dt)) * m.r_typ_px
            direct = 1 - np.sum(ra ** 2 + rb ** 2 + rc ** 2) / np.sum(a ** 2 + bb ** 2 + (c * m.r_typ_px) ** 2)
            assert score[g] == pytest.approx(direct, abs=1e-8)


def test_tracking_on_pyramid_level_reports_full_resolution_pixels():
    from phonedeblur.model import Frame
    from phonedeblur.sync.tracks import TrackConfig

    rng = np.random.default_rng(3)
    import cv2

    base = cv2.GaussianBlur((rng.random((300, 400)) * 255).astype(np.uint8), (0, 0), 2.0)
    shift = (5.25, -3.5)
    M = np.float32([[1, 0, shift[0]], [0, 1, shift[1]]])
    moved = cv2.warpAffine(base, M, (400, 300), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    crop = (slice(40, 260), slice(50, 350))
    f0 = Frame(np.ascontiguousarray(base[crop]), 0, 0, 5_000_000, 0)
    f1 = Frame(np.ascontiguousarray(moved[crop]), 1, 33_000_000, 5_000_000, 0)
    for level in (0, 1, 2):
        pairs = track_frames([f0, f1], TrackConfig(track_level=level))
        p = pairs[0]
        assert len(p) > 30
        d = np.median(p.pts1 - p.pts0, axis=0)
        np.testing.assert_allclose(d, shift, atol=0.1 * 2 ** level)
        assert p.pts0[:, 0].max() > 200 and p.pts0[:, 1].max() > 150  # full-resolution coordinates


def test_auto_tracking_level_follows_the_image_width(session, result):
    from phonedeblur.sync.live_filter import live_tracking
    from phonedeblur.sync.tracks import TrackConfig

    auto = TrackConfig()
    assert auto.auto and [auto.level_for(w) for w in (320, 960, 961, 1920, 1921, 7680)] == [0, 0, 1, 1, 2, 3]
    with pytest.raises(ValueError, match="auto"):
        auto.scale
    full = auto.for_width(640)
    assert (full.track_level, full.levels, full.scale) == (0, 4, 1.0)     # the largest motion caught is kept
    assert TrackConfig(track_level=2).for_width(640).track_level == 2      # a set level is kept
    assert TrackConfig(auto_max_width_px=200).level_for(640) == 2
    assert live_tracking(auto, 640).track_level == 1                       # live: no re-tracking, half size
    assert live_tracking(TrackConfig(track_level=0), 640).track_level == 0
    with pytest.raises(ValueError):
        TrackConfig(track_level="fine")
    # the offline sync resolves it for the session's size and says which level it used
    assert result.track_level == auto.level_for(session.camera.width)
    assert result.summary()["track_level"] == result.track_level


def test_live_filter_skips_frames_once_converged(session):
    cfg = SyncConfig(live_init_s=1.0, live_converged_updates=8, live_converged_stride=3)
    f = SyncFilter.for_session(session, cfg)
    f.add_gyro(session.gyro)
    skipped_seen = False
    for frame in session.frames:
        wanted = f.wants_frame()
        est = f.add_frame(frame)
        skipped_seen |= not wanted
    assert est.initialised and est.converged and est.skipped > 10 and skipped_seen
    assert est.frames == len(session.frames)
    r = f.result()
    td, focal, readout, bias = _errors(r.calibration, session.truth.calibration)
    assert td < 1.0 and focal < 0.02 and readout < 2.0, (td, focal, readout)


def test_verdict_refuses_implausible_bias_and_a_worse_median(session, result):
    from phonedeblur.sync.offline import _assess

    cfg = SyncConfig()
    cal = result.calibration
    nominal = session.calibration
    ok = _assess(cfg, result.coarse, cal, 50, 0.9, 0.3, 2.0, 0.2, 1.5, 0.15, nominal)
    assert ok[0] == "good", ok
    biased = dataclasses.replace(cal, bias_rad_s=nominal.bias_rad_s + np.array([0.0, 0.05, 0.0]))
    v, why = _assess(cfg, result.coarse, biased, 50, 0.9, 0.3, 2.0, 0.2, 1.5, 0.15, nominal)
    assert v == "failed" and "implausible" in why and "gyro bias" in why
    v, why = _assess(cfg, result.coarse, cal, 50, 0.9, 0.3, 2.0, 1.9, 1.0, 1.2, nominal)
    assert v == "failed" and "median" in why
    slow = dataclasses.replace(cal, readout_ns=40_000_000)
    v, why = _assess(cfg, result.coarse, slow, 50, 0.9, 0.3, 2.0, 0.2, 1.5, 0.15, nominal, 33_333_333)
    assert v == "failed" and "frame period" in why
    assert _assess(cfg, result.coarse, cal, 50, 0.9, 0.3, 2.0, 0.2, 1.5, 0.15, nominal, 33_333_333)[0] == "good"
    # few features through the gate: the reason says how few were tracked when that is the likely cause
    # (VideoIMUCapture's fast segments: 17-22 per pair on a blank desk, Laplacian variance ~2)
    v, why = _assess(cfg, result.coarse, cal, 50, 0.06, 2.0, 9.8, 9.6, 9.8, 9.6, nominal, 33_333_333, 17.0, 120)
    assert v == "failed" and "gating" in why and "only 17 tracked features per pair" in why, why
    v, why = _assess(cfg, result.coarse, cal, 50, 0.06, 2.0, 9.8, 9.6, 9.8, 9.6, nominal, 33_333_333, 100.0, 120)
    assert v == "failed" and "gating" in why and "texture" not in why, why


def test_video_offset_is_the_one_the_gyro_explains():
    from phonedeblur.importers.videoimucapture import choose_video_offset

    rng = np.random.default_rng(5)
    t = np.arange(0, 12e9, 5e6)
    w = np.stack([np.convolve(rng.standard_normal(t.size), np.ones(40) / 40, "same") for _ in range(3)], 1) * 3
    rec_mid = 1e9 + np.arange(300) * 33.3e6
    cum = np.vstack([np.zeros((1, 3)), np.cumsum(0.5 * (w[1:] + w[:-1]) * (np.diff(t) * 1e-9)[:, None], axis=0)])
    Om = np.stack([np.interp(rec_mid, t, cum[:, k]) for k in range(3)], 1)
    true_c, n_v = 1, 302
    G = np.array([[0.0, 900.0], [-900.0, 0.0], [30.0, -20.0]])
    flows = np.full((n_v - 1, 2), np.nan)
    for v in range(n_v - 1):
        r0, r1 = v - true_c, v + 1 - true_c
        if 0 <= r0 and r1 < 300:
            flows[v] = (Om[r1] - Om[r0]) @ G + rng.normal(0, 0.5, 2)
    c, scores = choose_video_offset(flows, set(), rec_mid, t, w, range(0, 3))
    assert c == true_c and scores[1] > 0.9 and scores[1] > max(scores[0], scores[2]) + 0.1, scores


def test_gyro_covering_some_frames_is_said_in_frame_indices(session):
    # the gyro stops at frame 40 of 75: the rest is left out, the reason says which (frame indices)
    cut = dataclasses.replace(session, gyro=session.gyro.slice_ns(0, session.frames[40].timestamp_ns + 53_000_000))
    r = synchronise(cut, SyncConfig(passes=1))
    assert "frame indices" in r.reason and "of 75" in r.reason, r.reason
    assert "of 75" in r.coverage
    assert abs(r.calibration.td_ns - session.truth.calibration.td_ns) < 1e6, r.reason
    # covering only two frames: refused with the frame indices, not raw ns
    tiny = dataclasses.replace(session, gyro=session.gyro.slice_ns(0, session.frames[1].timestamp_ns + 80_000_000))
    r = synchronise(tiny)
    assert r.verdict == "failed" and "covers frame 0 of 75 (frame indices" in r.reason, r.reason
    assert " ns" not in r.reason


def test_gyro_coverage_error_never_escapes(session, monkeypatch):
    from phonedeblur.errors import GyroCoverageError
    from phonedeblur.sync import ekf as E
    real = E.CalibrationEKF.update
    calls = {"n": 0}

    def flaky(self, pair, track):   # every 5th pair's window "leaves the gyro span"
        calls["n"] += 1
        if calls["n"] % 5 == 0:
            raise GyroCoverageError("outside the gyro span")
        return real(self, pair, track)

    monkeypatch.setattr(E.CalibrationEKF, "update", flaky)
    r = synchronise(session, SyncConfig(passes=1))
    assert r.verdict == "good", r.reason     # those pairs are skipped
    import phonedeblur.sync.offline as S

    def broken(*a, **k):
        raise GyroCoverageError("times [1, 2] ns outside")
    monkeypatch.setattr(S, "_synchronise", broken)
    r = synchronise(session)
    assert r.verdict == "failed" and "frames" in r.reason


def test_short_burst_says_what_is_missing_and_min_pairs_is_an_option():
    s, _ = simulate_session("astronaut", SimConfig(width=320, height=240, n_frames=7, focal_px=300,
                                                   exposure_ns=8_000_000, nominal_td_ns=0), rng=5)
    s = dataclasses.replace(s, metadata={**s.metadata, "provenance.exposure": "assumed: 8 ms (test)",
                                         "provenance.td": "assumed: 0 ms"})
    r = synchronise(s)
    assert r.verdict == "failed" and "every pair of the 7 frames tracked" in r.reason and "min-pairs" in r.reason
    r = synchronise(s, SyncConfig(min_pairs=4))
    assert r.verdict == "weak_motion", r.reason
    assert "too few pairs" in r.cross_validation["skipped"]
    # with the exposure stated, the same 6 pairs are still too few to cross-validate: never promised as good
    stated = dataclasses.replace(s, metadata={k: v for k, v in s.metadata.items() if k != "provenance.exposure"})
    r2 = synchronise(stated, SyncConfig(min_pairs=4))
    assert r2.verdict == "weak_motion" and "needs the cross-validation" in r2.reason, r2.reason
    assert any(a.startswith("exposure time: 8 ms") for a in r.assumptions)
    assert any("estimated here" in a for a in r.assumptions if a.startswith("gyro-camera clock offset"))
    assert r.summary()["assumptions"] == list(r.assumptions)


@pytest.fixture(scope="module")
def long_exposure_session():
    """True exposure 30 ms, the recording states 10 ms (assumed, as a ROS bag import would)."""
    cfg = SimConfig(width=320, height=240, n_frames=75, focal_px=300, exposure_ns=30_000_000,
                    nominal_exposure_ns=10_000_000, nominal_td_ns=0, nominal_focal_px=330)
    s, _ = simulate_session("astronaut", cfg, rng=1)
    return s


def test_assumed_exposure_is_scanned_and_a_wrong_one_never_passes(long_exposure_session):
    s = long_exposure_session
    tr = s.truth.calibration
    assert s.metadata["provenance.exposure"].startswith("assumed")
    # trusting the assumption reproduces the issue's worst failure: a 'good' 10 ms off
    blind = synchronise(s, SyncConfig(estimate_exposure="never"))
    assert abs(blind.calibration.td_ns - tr.td_ns) > 5e6
    r = synchronise(s)
    assert r.verdict != "good", r.reason
    assert "exposure is assumed" in r.reason and "--exposure-ms" in r.reason
    assert r.exposure_ms == pytest.approx(30.0, rel=0.15), r.exposure_note
    assert any(a.startswith("exposure time") for a in r.assumptions)
    # with the exposure given, the same session syncs good and right
    given = dataclasses.replace(s, frames=tuple(dataclasses.replace(f, exposure_ns=30_000_000) for f in s.frames),
                                metadata={**s.metadata, "provenance.exposure": "given: 30 ms"})
    g = synchronise(given)
    assert g.verdict == "good", g.reason
    assert abs(g.calibration.td_ns - tr.td_ns) < 0.5e6 and abs(g.calibration.focal_px / tr.focal_px - 1) < 0.01


def test_cross_validation_blocks_agree_or_refuse(session, result):
    cv = result.cross_validation
    assert cv["blocks"] == 5 and sum(cv["pairs"]) == result.n_pairs and max(cv["td_ms"]) - min(cv["td_ms"]) < 0.5
    assert cv["heldout_median_px"] < 0.5 * cv["nominal_median_px"]
    # the stated one-sigma is at least the jackknife's
    jk = cv["jack_std"]
    assert result.calibration.std["td_ns"] >= jk[0] * 1e6 - 1 and result.calibration.std["focal_px"] >= jk[1] - 1e-9
    # a clock that jumps by 8 ms in the middle: each part fits, leaving parts out moves td
    g = session.gyro
    mid = session.frames[len(session.frames) // 2].timestamp_ns + session.truth.calibration.td_ns
    t = g.timestamps_ns.copy()
    later = t > mid
    t[later] += 8_000_000
    keep = np.concatenate([[True], np.diff(t) > 0])
    jumped = dataclasses.replace(session, gyro=GyroSeries(t[keep], g.omega_rad_s[keep]))
    r = synchronise(jumped)
    assert r.verdict == "failed" and "cross-validation" in r.reason and "td" in r.reason, r.reason
    assert max(r.cross_validation["td_ms"]) - min(r.cross_validation["td_ms"]) > 1.0
    assert r.calibration.std["td_ns"] > 0.5e6      # the stated uncertainty says it too


def test_a_good_verdict_promises_the_kernel_accuracy_it_states(session, result):
    # good ⇒ the 2σ kernel error of the stated uncertainty is within the tolerance and the hard bounds hold
    cfg, c = SyncConfig(), result.calibration
    assert result.verdict == "good", result.reason
    kc = result.kernel_cost
    assert 0 < kc["px"] <= cfg.kernel_tolerance_px and kc["frames"] > 0 and kc["blur_px"] > 0
    assert 2 * c.std["td_ns"] / 1e6 <= cfg.hard_accuracy["td_ms"]
    assert 2 * c.std["focal_px"] / c.focal_px <= cfg.hard_accuracy["focal_rel"]
    # the issue's parameter accuracy is reported beside it, from the same one-sigmas
    a = result.accuracy
    assert a["td_ms"] == pytest.approx(2 * c.std["td_ns"] / 1e6) and a["met"] == (not a["missed"])
    assert "kernel error" in result.reason and "px" in result.reason
    # demanding kernels more exact than the data give refuses, naming the cost and the parameters
    r = synchronise(session, SyncConfig(kernel_tolerance_px=0.01, passes=1))
    assert r.verdict in ("weak_motion", "failed") and "px in the kernels" in r.reason, r.reason
    assert r.kernel_cost["px"] > 0.01 and "tolerance 0.01 px" in r.reason


def test_kernel_cost_of_a_focal_error_is_the_blur_scaled():
    # a constant rate about the camera's y axis blurs every point by L = f·ω·e along u; a focal
    # one-sigma s moves the path's end points about the centroid by (s/f)·L/2 (plus the tilt of
    # the projection off-centre, small here): the 2σ cost is about (s/f)·L
    from phonedeblur.model import Calibration, GyroSeries
    from phonedeblur.sync.kernel_cost import kernel_cost
    t = np.arange(0, 400) * 5_000_000
    w = np.tile([0.0, 1.0, 0.0], (t.size, 1))             # IMU = camera axes here
    gyro = GyroSeries(t.astype(np.int64), w)
    f, e = 400.0, 20_000_000
    K = np.array([[f, 0, 159.5], [0, f, 119.5], [0, 0, 1.0]])
    frames = [(int(0.5e9 + k * 33_333_333), e) for k in range(10)]
    cal = Calibration(td_ns=0, focal_px=f, readout_ns=0)
    blur = f * 1.0 * e * 1e-9                              # 8 px
    kc = kernel_cost(gyro, np.eye(3), K, 320, 240, frames, cal, {"focal_px": 4.0})   # 1 %
    # 16 samples: end to end is 15/16 of L; the corner probes (u − cx = 128 px) see (1 + (128/f)²) more
    assert kc.blur_px == pytest.approx(blur * 15 / 16 * (1 + (127.6 / f) ** 2), rel=0.02)
    assert kc.per_param_px["focal_px"] == pytest.approx(2 * 0.01 * kc.blur_px / 2, rel=0.3)
    assert kc.shift_px < 0.5 * kc.shape_px          # a rotation rate: shape, not displacement
    # the same σ on twice the exposure costs twice as much; no σ, no cost
    kc2 = kernel_cost(gyro, np.eye(3), K, 320, 240, [(t0, 2 * e) for t0, _ in frames], cal, {"focal_px": 4.0})
    assert kc2.px == pytest.approx(2 * kc.px, rel=0.1)
    assert kernel_cost(gyro, np.eye(3), K, 320, 240, frames, cal, {}).px == 0.0
    # a td error under a constant rate changes nothing but a common shift; under a changing rate it costs
    assert kernel_cost(gyro, np.eye(3), K, 320, 240, frames, cal, {"td_ms": 1.0}).px < 0.02
    w2 = np.column_stack([np.zeros(t.size), np.sin(2 * np.pi * 10 * t * 1e-9), np.zeros(t.size)])
    kc3 = kernel_cost(GyroSeries(t.astype(np.int64), w2), np.eye(3), K, 320, 240, frames, cal, {"td_ms": 1.0})
    assert kc3.px > 0.1


def test_kernel_cost_integrates_the_gyro_once_per_bias_and_gives_what_fresh_tracks_give(monkeypatch):
    # issue 15: td, focal, readout and exposure perturbations share one integration (a td change
    # shifts the knot times only); the result is the same as integrating afresh for every one
    from phonedeblur.model import Calibration
    from phonedeblur.motion import orientation_track
    from phonedeblur.sync import kernel_cost as KC
    t = np.arange(0, 400) * 5_000_000
    g = np.random.default_rng(3)
    w = np.column_stack([np.sin(2 * np.pi * f * t * 1e-9 + g.uniform(0, 6)) for f in (3.0, 7.0, 11.0)])
    gyro = GyroSeries(t.astype(np.int64), 0.3 * w)
    K = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1.0]])
    frames = [(int(0.5e9 + k * 33_333_333), 15_000_000) for k in range(8)]
    cal = Calibration(td_ns=3_000_000, focal_px=300.0, readout_ns=20_000_000, bias_rad_s=np.array([1e-3, 0, -2e-3]))
    sigma = {"td_ms": 0.3, "focal_px": 2.0, "readout_ms": 0.5, "bias_x_rad_s": 1e-3, "bias_z_rad_s": 2e-3,
             "exposure_rel": 0.05}
    calls = []
    monkeypatch.setattr(KC, "orientation_track", lambda *a, **k: calls.append(1) or orientation_track(*a, **k))
    shared = KC.kernel_cost(gyro, np.eye(3), K, 320, 240, frames, cal, sigma)
    assert len(calls) == 1 + 2 * 2, len(calls)         # base + (bias x, bias z) at ±σ
    monkeypatch.setattr(KC._Tracks, "at", lambda self, c: orientation_track(self.gyro, c, self.C))
    fresh = KC.kernel_cost(gyro, np.eye(3), K, 320, 240, frames, cal, sigma)
    assert shared.as_dict() == fresh.as_dict() and shared.px > 0.05


def test_variance_factor_never_shrinks_the_filter_sigma(session):
    # small residuals would shrink the EKF covariance; the stated one-sigma stays at least the EKF's
    from phonedeblur.sync.offline import _variance_factor
    tiny = np.full((200, 2), 0.01)
    assert _variance_factor(SyncConfig().ekf, tiny) < 1e-2
    f = SyncFilter.for_session(session, SyncConfig(live_init_s=1.5))
    f.add_gyro(session.gyro)
    for frame in session.frames:
        f.add_frame(frame)
    r = f.result()
    assert np.all(np.diag(r.covariance) >= np.diag(f.ekf.P) * (1 - 1e-12))
    # the live result is cross-validated and priced in kernel pixels like the offline one
    cv = r.cross_validation
    assert cv["blocks"] == 5 and len(cv["jack_std"]) == 6 and "live" in cv["scale_check"]["skipped"]
    assert r.calibration.std["td_ns"] >= cv["jack_std"][0] * 1e6 - 1
    assert r.calibration.std["td_ns"] >= np.sqrt(f.ekf.P[0, 0]) * 1e6 - 1
    assert r.kernel_cost["frames"] > 0 and np.isfinite(r.kernel_cost["px"])


def test_bias_is_claimed_only_where_observable(result):
    # pure rotation: the regions agree on the bias, which is then claimed
    assert result.bias_observable and "observable" in result.bias_note
    assert np.abs(result.calibration.bias_rad_s - np.array(TRUE["bias_rad_s"])).max() < 2e-3
    # walking past near planes: a steady translation looks like a bias; not claimed, the std says so
    from phonedeblur.simulate import Layer
    cfg = SimConfig(width=320, height=240, n_frames=60, focal_px=300.0, exposure_ns=6_000_000, nominal_td_ns=0,
                    camera_velocity_m_s=(0.2, 0.0, 0.1), background_depth_m=20.0,
                    layers=(Layer(5.0, (0.05, 0.1, 0.45, 0.5), "coffee"), Layer(10.0, (0.55, 0.45, 0.95, 0.9), "brick")))
    s, _ = simulate_session("astronaut", cfg, rng=3)
    r = synchronise(s)
    assert not r.bias_observable and "not observable" in r.bias_note, (r.verdict, r.bias_note)
    assert r.cross_validation["region_bias"]["spread_rad_s"] > 2e-3
    err = np.abs(r.calibration.bias_rad_s - s.truth.calibration.bias_rad_s).max()
    assert max(r.calibration.std[f"bias_{a}_rad_s"] for a in "xyz") >= min(err, 2e-3)
    assert r.summary()["bias_observable"] is False


def test_stated_lens_distortion_is_undone_before_the_fit():
    from phonedeblur.sync import undistort_pairs
    cfg = SimConfig(width=320, height=240, n_frames=45, focal_px=300, exposure_ns=8_000_000, nominal_td_ns=0,
                    distortion=(-0.15, 0.04))
    s, _ = simulate_session("astronaut", cfg, rng=6)
    assert s.camera.distortion is not None
    r = synchronise(s)
    tr = s.truth.calibration
    assert r.verdict == "good", r.reason
    assert abs(r.calibration.focal_px / tr.focal_px - 1) < 0.01 and abs(r.calibration.td_ns - tr.td_ns) < 0.5e6
    # the same tracks taken as pinhole pixels bias the focal
    plain = dataclasses.replace(s, camera=dataclasses.replace(s.camera, distortion=None))
    rp = synchronise(plain)
    assert abs(rp.calibration.focal_px / tr.focal_px - 1) > abs(r.calibration.focal_px / tr.focal_px - 1)
    # undistortion (barrel, k1 < 0) moves a corner point outward and keeps the centre
    c = s.camera.K[:2, 2]
    pts = np.array([c, [10.0, 10.0]])
    p = dataclasses.replace(r.pairs[0], pts0=pts, pts1=pts)
    q = undistort_pairs([p], s.camera)[0]
    assert np.allclose(q.pts0[0], c, atol=1e-6)
    assert np.linalg.norm(q.pts0[1] - c) > np.linalg.norm(pts[1] - c) + 2
    assert undistort_pairs([p], plain.camera)[0] is p


def test_calibrate_saves_a_profile_that_calibrates_a_five_frame_burst(tmp_path, capsys, monkeypatch):
    from phonedeblur.cli import main
    from phonedeblur.recording import read_session, write_session
    from phonedeblur.sync.profile import load_profile

    phone = dict(width=240, height=180, focal_px=220.0, td_ns=-23_000_000, readout_ns=21_000_000,
                 exposure_ns=8_000_000, nominal_focal_px=250.0, nominal_td_ns=0, nominal_readout_ns=16_700_000)
    paths = []
    for k, scene in enumerate(("astronaut", "coffee")):
        s, enc = simulate_session(scene, SimConfig(n_frames=50, **phone), rng=40 + k)
        paths.append(tmp_path / f"rec{k}.mcap")
        write_session(paths[-1], s)
    prof_path = tmp_path / "phone.json"
    assert main(["calibrate", *map(str, paths), "--save-profile", str(prof_path)]) == 0
    prof = load_profile(prof_path)
    assert abs(prof.td_ms + 23.0) < 0.5 and abs(prof.focal_px / 220.0 - 1) < 0.01
    assert abs(prof.readout_ms - 21.0) < 1.0 and len(prof.recordings) == 2
    # an existing profile is replaced only with --force, and then as a whole file
    assert main(["calibrate", str(paths[0]), "--save-profile", str(prof_path)]) == 2
    assert len(load_profile(prof_path).recordings) == 2
    assert main(["calibrate", str(paths[0]), "--save-profile", str(prof_path), "--force"]) == 0
    assert len(load_profile(prof_path).recordings) == 1 and not list(tmp_path.glob(".*partial*"))
    assert main(["calibrate", *map(str, paths), "--save-profile", str(prof_path), "--force"]) == 0
    burst, _ = simulate_session("chelsea", SimConfig(n_frames=5, **phone), rng=99)
    bpath = tmp_path / "burst.mcap"
    write_session(bpath, burst)
    capsys.readouterr()
    # alone: a clear refusal that says what is missing and how to get it
    assert main(["sync", str(bpath), "-o", str(tmp_path / "x.mcap")]) == 1
    text = capsys.readouterr().out
    assert "failed" in text and "--save-profile" in text and not (tmp_path / "x.mcap").exists()
    # with the profile: written with the profile's calibration, provenance says so
    out = tmp_path / "burst_cal.mcap"
    assert main(["sync", str(bpath), "--profile", str(prof_path), "-o", str(out)]) == 0
    assert "profile" in capsys.readouterr().out
    s, _ = read_session(out)
    assert abs(s.calibration.td_ns - burst.truth.calibration.td_ns) < 0.5e6
    assert abs(s.calibration.focal_px / 220.0 - 1) < 0.01 and abs(s.camera.focal_px / 220.0 - 1) < 0.01
    assert s.metadata["provenance.td"].startswith("estimated: ") and "profile" in s.metadata["provenance.td"]
    # a profile of another video mode is refused, naming why
    other, _ = simulate_session("chelsea", SimConfig(n_frames=5, **{**phone, "width": 200}), rng=98)
    write_session(tmp_path / "other.mcap", other)
    assert main(["sync", str(tmp_path / "other.mcap"), "--profile", str(prof_path)]) == 2
    (tmp_path / "bad.json").write_text('{"format": "something else"}')
    assert main(["sync", str(bpath), "--profile", str(tmp_path / "bad.json")]) == 2
    # a folder of profiles: the one of the recording's device model and image size is picked
    from phonedeblur.sync.profile import PROFILE_DIR_ENV, find_profile, save_profile
    folder = tmp_path / "profiles"
    folder.mkdir()
    save_profile(folder / "a_other_mode.json", dataclasses.replace(prof, width=160))
    save_profile(folder / "b_other_phone.json", dataclasses.replace(prof, device_model="another phone"))
    (folder / "c_broken.json").write_text("{")
    save_profile(folder / "phone.json", prof)
    path, picked, notes = find_profile(burst, folder)
    assert path == folder / "phone.json" and picked.focal_px == prof.focal_px
    assert any("160x180" in n for n in notes) and any("another phone" in n for n in notes) and len(notes) == 3
    capsys.readouterr()
    assert main(["sync", str(bpath), "--profile", str(folder), "-o", str(tmp_path / "d.mcap")]) == 0
    assert "picked by the device metadata" in capsys.readouterr().out
    # and without --profile, from $PHONEDEBLUR_PROFILES; --no-profile: the burst alone, refused
    monkeypatch.setenv(PROFILE_DIR_ENV, str(folder))
    assert main(["sync", str(bpath), "-o", str(tmp_path / "e.mcap")]) == 0
    assert "phone.json picked by the device metadata" in capsys.readouterr().out
    assert abs(read_session(tmp_path / "e.mcap")[0].calibration.td_ns - burst.truth.calibration.td_ns) < 0.5e6
    assert main(["sync", str(bpath), "--no-profile", "-o", str(tmp_path / "f.mcap")]) == 1
    assert not (tmp_path / "f.mcap").exists()
    # a folder where nothing fits: said, with why
    code = main(["sync", str(tmp_path / "other.mcap"), "--profile", str(folder)])
    assert code == 2 and "no profile fits" in capsys.readouterr().err


def test_good_needs_the_rotation_to_explain_most_of_the_motion(session, result):
    assert result.coarse.score > 0.95 and result.verdict == "good"
    assert result.method == "ekf" and "skipped" in result.coplanar, result.coplanar
    r = synchronise(session, SyncConfig(min_good_score=0.999, passes=1, coplanar="off"))
    assert r.verdict == "failed" and "explains only" in r.reason and "parallax" in r.reason, r.reason
    assert r.method == "ekf" and r.coplanar == {"skipped": "off (SyncConfig.coplanar)"}


def test_coplanarity_stage_judges_its_own_estimate_where_the_ekf_failed(session):
    """The EKF refused (rotation explains "too little" at an impossible 0.999 rule): the
    coplanarity stage runs, cross-validates its own estimate against the nominal calibration on
    held-out pairs, and replaces the EKF's result only when judged good, within the truth's bounds."""
    r = synchronise(session, SyncConfig(min_good_score=0.999, passes=1, coplanar="auto"))
    cp = r.coplanar
    assert cp["ekf_verdict"] == "failed" and "explains only" in cp["ekf_reason"]
    cv = cp["cross_validation"]
    assert cv["method"] == "coplanarity" and cv["blocks"] == 5 and len(cv["td_ms"]) == 5
    assert cv["stalled_refits"] < 5 and min(cv["jack_std"][:3]) > 0, cv
    # the nominal calibration (td 100 ms, focal 14 %, readout 6 ms off) fits the held-out pairs far worse
    assert cv["heldout_median_px"] * 1.5 < cv["nominal_median_px"], cv
    if cp["verdict"] == "good":
        assert r.verdict == "good" and r.method == "coplanarity"
    else:      # the EKF's refusal stands, and says what the refinement found
        assert r.verdict == "failed" and r.method == "ekf" and "coplanarity refinement" in r.reason
        assert f": {cp['verdict']}, " in r.reason and r.calibration.focal_px != cp["focal_px"]
    # 75 frames at 320x240: the refinement's focal one-sigma is about 1 % (its Gauss–Newton σ with the
    # residual floored at the EKF's pixel sigma), so with a 3 % hard bound it is judged good
    cfg = SyncConfig(min_good_score=0.999, passes=1, hard_accuracy={"td_ms": 2.0, "focal_rel": 0.03},
                     coplanar="auto")
    r = synchronise(session, cfg)
    assert r.verdict == "good" and r.method == "coplanarity", r.reason
    assert "the rotation-only EKF had failed" in r.reason and "held-out Sampson distance median" in r.reason
    td, f, ro, _ = _errors(r.calibration, session.truth.calibration)
    assert td <= 0.5 and f <= 0.01 and ro <= 1.0, (td, f, ro)
    cv = r.coplanar["cross_validation"]
    sd = r.calibration.std          # the stated one-sigma is at least the jackknife's
    assert sd["td_ns"] / 1e6 >= cv["jack_std"][0] - 1e-9 and sd["focal_px"] >= cv["jack_std"][1] - 1e-9
    assert not r.bias_observable and "does not claim a gyro bias" in r.bias_note
    with pytest.raises(ValueError, match="coplanar"):
        SyncConfig(coplanar="always")


def test_sync_config_imports_light_and_every_public_name_stays_where_it_was():
    # issue 14-2: naming or checking a SyncConfig must not import OpenCV, filterpy or scipy
    code = ("import sys, phonedeblur.sync, phonedeblur.sync.config\n"
            "from phonedeblur.sync import SyncConfig, TrackConfig, EKFConfig\n"
            "SyncConfig(min_pairs=4)\n"
            "print(sorted(m for m in ('cv2', 'filterpy', 'scipy') if m in sys.modules))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])})
    assert out.stdout.strip() == "[]", out.stdout + out.stderr
    import phonedeblur.sync as S
    from phonedeblur.sync import config, ekf, offline, tracks
    assert S.SyncConfig is config.SyncConfig and tracks.TrackConfig is config.TrackConfig
    assert ekf.EKFConfig is config.EKFConfig and S.synchronise is offline.synchronise
    assert all(hasattr(S, n) for n in S.__all__)
    with pytest.raises(AttributeError):
        S.no_such_name


def test_strong_blur_focal_bias_is_removed_by_like_with_like_tracking():
    # 30 ms exposures, 3x shake: blur up to 12 px at 480x320. Plain half-resolution tracks put the
    # focal 2.4 % high (a 'good' with a wrong focal in session 14); re-tracking each feature between
    # patches re-blurred by the other frame's kernel (the default) brings it within 0.6 %
    from phonedeblur.sync.config import ReblurConfig, TrackConfig

    cfg = dataclasses.replace(SimConfig(), width=480, height=320, focal_px=480 * 0.97, n_frames=20,
                              latent_frames=1, shake=ShakeConfig(shake_scale=3.0), td_ns=-3_000_000,
                              readout_ns=17_000_000, noise_std=0.01)
    s, _ = simulate_session("chelsea", cfg, rng=101)
    tr = s.truth.calibration
    plain = synchronise(s, SyncConfig(reblur=ReblurConfig(iterations=0)))
    assert plain.calibration.focal_px / tr.focal_px - 1 > 0.02, plain.calibration.focal_px
    assert "skipped" in plain.reblur
    r = synchronise(s)
    assert abs(r.calibration.focal_px / tr.focal_px - 1) < 0.006, r.calibration.focal_px
    assert abs(r.calibration.td_ns - tr.td_ns) < 0.5e6 and abs(r.calibration.readout_ns - tr.readout_ns) < 1e6
    it = r.reblur["iterations"]
    assert len(it) == 1 and it[0]["features_kept"] > 0.9 and it[0]["delta"][1] < 0, it
    assert r.verdict == "good", r.reason
    # the tracking-scale check (off by default now) still runs when asked: with plain tracks the
    # quarter-resolution ones disagree beyond noise, so their estimate is used and the change joins
    # the one-sigma
    r = synchronise(s, SyncConfig(reblur=ReblurConfig(iterations=0), scale_check=True,
                                  tracking=TrackConfig(track_level=1)))
    sc = r.cross_validation["scale_check"]
    assert sc["level"] == 2 and sc["adopted"] and sc["significant"][1], sc
    assert abs(r.calibration.focal_px / tr.focal_px - 1) < 0.012
    assert r.calibration.std["focal_px"] >= 0.5 * abs(sc["delta"][1]) - 1e-9
    if r.verdict == "good":     # never good beyond the issue's hard bounds
        assert abs(r.calibration.focal_px / tr.focal_px - 1) < 0.02 and abs(r.calibration.td_ns - tr.td_ns) < 2e6
    # images too small for a coarser level: the check says it did not run
    small = synchronise(simulate_session("astronaut", SimConfig(width=160, height=120, n_frames=30, focal_px=160,
                                                                exposure_ns=8_000_000, nominal_td_ns=0), rng=2)[0],
                        SyncConfig(scale_check=True))
    assert "skipped" in small.cross_validation.get("scale_check", {"skipped": ""}) or small.verdict == "failed"


def test_feature_kernel_paths_of_a_steady_pan_are_a_centred_line():
    # a constant rate about the camera's y axis pans the image along u: the kernel of every
    # feature is a straight segment of length f·ω·e about its centroid, in the pan direction
    from phonedeblur.model import GyroSeries
    from phonedeblur.sync.reblur import feature_kernel_paths, splat_kernel

    t = np.arange(0, 400) * 5_000_000
    w = 0.5
    gyro = GyroSeries(t.astype(np.int64), np.tile([0.0, w, 0.0], (t.size, 1)))
    track = RawGyroTrack.from_gyro(gyro)
    pts = np.array([[160.0, 120.0], [40.0, 30.0]])
    e, f = 20_000_000, 300.0
    d = feature_kernel_paths(track, pts, np.array([5e8, 6e8]), e, 0.0, f, np.zeros(3), np.eye(3), 160.0, 120.0, 16)
    assert d.shape == (2, 16, 2)
    np.testing.assert_allclose(d.mean(axis=1), 0.0, atol=1e-9)
    length = d[0, -1, 0] - d[0, 0, 0]
    assert abs(abs(length) - f * w * e * 1e-9 * 15 / 16) < 0.02, length    # samples at (j + 1/2)/M
    assert np.max(np.abs(d[0, :, 1])) < 1e-6 and np.max(np.abs(d[1, :, 1])) < 0.2
    # a bias equal to the rate stops the pan: no blur
    d0 = feature_kernel_paths(track, pts, np.array([5e8, 6e8]), e, 0.0, f, np.array([0.0, w, 0.0]), np.eye(3),
                              160.0, 120.0, 16)
    assert np.max(np.abs(d0)) < 1e-3
    k = splat_kernel(d[0], 5)
    assert abs(k.sum() - 1) < 1e-12 and k.shape == (11, 11)
    yy, xx = np.mgrid[-5:6, -5:6]
    assert abs((k * xx).sum()) < 1e-9 and abs((k * yy).sum()) < 1e-9     # centred on its centroid
