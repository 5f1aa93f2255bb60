"""Simulator: the conventions of DESIGN.md hold on the rendered frames; determinism; shake model."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy import ndimage
from scipy.spatial.transform import Rotation

from phonedeblur.motion import orientation_track
from phonedeblur.simulate import ShakeConfig, SimConfig, hand_shake, simulate_session

W, H, F = 320, 240, 300.0
OMEGA = np.array([0.05, 0.3, 0.1])  # rad/s, camera frame: mostly yaw, some pitch and roll


def _dot_centroids(img: np.ndarray) -> np.ndarray:
    g = img.astype(np.float64).mean(axis=2) if img.ndim == 3 else img.astype(np.float64)
    g = g - np.median(g)
    peaks = (g == ndimage.maximum_filter(g, size=9)) & (g > 0.3 * g.max())
    out = []
    for v, u in zip(*np.nonzero(peaks)):
        if 4 <= v < g.shape[0] - 4 and 4 <= u < g.shape[1] - 4:
            win = np.clip(g[v - 3:v + 4, u - 3:u + 4], 0, None)
            yy, xx = np.mgrid[-3:4, -3:4]
            out.append((u + (win * xx).sum() / win.sum(), v + (win * yy).sum() / win.sum()))
    return np.array(out)


@pytest.fixture(scope="module")
def constant_rate_session():
    cfg = replace(SimConfig(), width=W, height=H, focal_px=F, n_frames=5, exposure_ns=200_000,
                  readout_ns=20_000_000, noise_std=0.0, gyro_noise_rad_s=0.0, jpeg_quality=100)
    session, _ = simulate_session("dots", cfg, rng=3, motion=lambda t: np.tile(OMEGA, (t.size, 1)))
    return session, cfg


def _row_time(frame, v, cfg):
    return frame.timestamp_ns + v / (H - 1) * cfg.readout_ns + cfg.exposure_ns / 2


def test_rendered_frames_follow_the_rotation_convention(constant_rate_session):
    """x ~ K R(t)ᵀ R(t0) K⁻¹ x0 with R(t) = exp([ω]× t), each row at its own time."""
    session, cfg = constant_rate_session
    K = session.camera.K
    Kinv = np.linalg.inv(K)
    f0 = session.frames[0]
    dots0 = _dot_centroids(f0.image)
    assert len(dots0) > 20
    track = orientation_track(session.gyro, session.truth.calibration, session.device.R_cam_imu)
    for frame in session.frames[1:]:
        dots = _dot_centroids(frame.image)
        errs, errs_gyro = [], []
        for u0, v0 in dots0:
            t0 = _row_time(f0, v0, cfg)
            x = np.array([u0, v0, 1.0])
            v = v0
            for _ in range(4):  # the row of the dot in the new frame fixes its time
                dt = (_row_time(frame, v, cfg) - t0) * 1e-9
                R_rel = Rotation.from_rotvec(OMEGA * dt).as_matrix().T  # R(t)ᵀ R(t0)
                p = K @ R_rel @ Kinv @ x
                v = p[1] / p[2]
            pred = p[:2] / p[2]
            if not (8 < pred[0] < W - 8 and 8 < pred[1] < H - 8):
                continue
            d = np.linalg.norm(dots - pred, axis=1)
            errs.append(d.min())
            q = K @ track.relative(t0, _row_time(frame, v, cfg)) @ Kinv @ x
            errs_gyro.append(np.linalg.norm(q[:2] / q[2] - pred))
        errs = np.array(errs)
        assert len(errs) > 20
        assert np.median(errs) < 0.1 and errs.max() < 0.3, (frame.sequence, np.median(errs), errs.max())
        # the gyro, integrated with the true calibration, predicts the same motion
        assert np.max(errs_gyro) < 0.05


def test_gyro_samples_follow_the_imu_convention(constant_rate_session):
    session, cfg = constant_rate_session
    truth = session.truth.calibration
    w_cam = (session.gyro.omega_rad_s - truth.bias_rad_s) @ session.device.R_cam_imu.T
    assert np.allclose(w_cam, OMEGA, atol=1e-9)
    # gyro clock = camera clock + td: the gyro covers the frames shifted by td
    assert session.gyro.timestamps_ns[0] - truth.td_ns < session.frames[0].timestamp_ns
    assert truth.td_ns == cfg.td_ns


def test_latent_is_the_sharp_view_at_the_reference_time(constant_rate_session):
    session, cfg = constant_rate_session
    f = session.frames[2]
    lat = _dot_centroids(session.truth.latent[f.sequence])
    obs = _dot_centroids(f.image)
    # with negligible blur, the centre row is seen at the reference time: same dots there
    centre = np.abs(lat[:, 1] - (H - 1) / 2) < 20
    d = [np.linalg.norm(obs - p, axis=1).min() for p in lat[centre]]
    assert len(d) >= 3 and max(d) < 0.5


def test_simulation_is_deterministic_from_the_seed():
    cfg = replace(SimConfig(), width=64, height=48, focal_px=60.0, n_frames=2)
    a, _ = simulate_session("coffee", cfg, rng=11)
    b, _ = simulate_session("coffee", cfg, rng=11)
    c, _ = simulate_session("coffee", cfg, rng=12)
    assert all(np.array_equal(x.image, y.image) for x, y in zip(a.frames, b.frames))
    assert np.array_equal(a.gyro.omega_rad_s, b.gyro.omega_rad_s)
    assert not np.array_equal(a.gyro.omega_rad_s, c.gyro.omega_rad_s)


def test_hand_shake_amplitudes_and_spectrum():
    rng = np.random.default_rng(0)
    t, w = hand_shake(20.0, ShakeConfig(), rng)
    rms = np.sqrt(np.mean(w**2, axis=0))
    assert np.allclose(rms[:2], np.hypot(0.04, 0.10), rtol=0.15)
    assert rms[2] == pytest.approx(rms[0] / 2, rel=0.3)
    assert np.abs(w).max() < 0.6  # a few tenths of a rad/s at most
    spec = np.abs(np.fft.rfft(w[:, 0])) ** 2
    freqs = np.fft.rfftfreq(t.size, t[1] - t[0])
    tremor = spec[(freqs > 7) & (freqs < 13)].sum()
    assert tremor / spec.sum() > 0.5  # the rate is dominated by the 8–12 Hz tremor


def test_every_listed_scene_loads_offline():
    from phonedeblur.simulate import SKIMAGE_SCENES, load_scene_image

    for name in SKIMAGE_SCENES:
        img = load_scene_image(name)
        assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3, name
