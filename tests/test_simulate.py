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


# --------------------------------------------------------------------------- what real phones add (#15.6)
def _still(t):
    return np.zeros((t.size, 3))


def _sharp_cfg(**kw):
    base = dict(width=W, height=H, focal_px=F, n_frames=5, exposure_ns=200_000, readout_ns=0, noise_std=0.0,
                gyro_noise_rad_s=0.0, jpeg_quality=100)
    return replace(SimConfig(), **{**base, **kw})


def _shift(a, b, region):
    """Median displacement of the dots of ``a`` inside ``region`` (u0, v0, u1, v1) to their nearest in ``b``."""
    pa, pb = _dot_centroids(a), _dot_centroids(b)
    u0, v0, u1, v1 = region
    sel = pa[(pa[:, 0] > u0) & (pa[:, 0] < u1) & (pa[:, 1] > v0) & (pa[:, 1] < v1)]
    d = np.array([pb[np.argmin(np.linalg.norm(pb - p, axis=1))] - p for p in sel])
    return np.median(d, axis=0), len(sel)


def test_translation_gives_depth_dependent_parallax():
    from phonedeblur.simulate import Layer
    vx, depth = 0.3, 2.0
    cfg = _sharp_cfg(camera_velocity_m_s=(vx, 0.0, 0.0), layers=(Layer(depth, (0.05, 0.1, 0.45, 0.9), "dots"),))
    s, _ = simulate_session("dots", cfg, rng=1, motion=_still)
    f0, f4 = s.frames[0], s.frames[4]
    dt = (f4.timestamp_ns - f0.timestamp_ns) * 1e-9
    # the near plane moves by -f·vx·Δt/d; the background at infinity does not move
    near, n_near = _shift(f0.image, f4.image, (0.1 * W, 0.15 * H, 0.35 * W, 0.85 * H))
    far, n_far = _shift(f0.image, f4.image, (0.6 * W, 0.1 * H, 0.95 * W, 0.9 * H))
    assert n_near >= 6 and n_far >= 6
    assert near[0] == pytest.approx(-F * vx * dt / depth, abs=0.15) and abs(near[1]) < 0.15
    assert np.abs(far).max() < 0.1
    assert "simulator_translation" in s.metadata


def test_moving_object_moves_by_its_own_velocity_and_background_depth_counts():
    from phonedeblur.simulate import Layer
    vy, depth = 0.2, 3.0
    cfg = _sharp_cfg(background_depth_m=6.0, camera_velocity_m_s=(0.0, 0.1, 0.0),
                     layers=(Layer(depth, (0.55, 0.1, 0.95, 0.9), "dots", velocity_m_s=(0.0, vy, 0.0)),))
    s, _ = simulate_session("dots", cfg, rng=2, motion=_still)
    f0, f4 = s.frames[0], s.frames[4]
    dt = (f4.timestamp_ns - f0.timestamp_ns) * 1e-9
    obj, n_obj = _shift(f0.image, f4.image, (0.6 * W, 0.2 * H, 0.9 * W, 0.8 * H))
    bg, n_bg = _shift(f0.image, f4.image, (0.05 * W, 0.2 * H, 0.45 * W, 0.8 * H))
    assert n_obj >= 6 and n_bg >= 6
    # object: seen from c − o, relative velocity 0.1 − 0.2 m/s; background plane at 6 m: camera 0.1 m/s
    assert obj[1] == pytest.approx(-F * (0.1 - vy) * dt / depth, abs=0.15)
    assert bg[1] == pytest.approx(-F * 0.1 * dt / 6.0, abs=0.1)


def test_lens_distortion_moves_pixels_as_opencv_projects_them():
    import cv2
    k = (-0.12, 0.03)
    cfg = _sharp_cfg(n_frames=2)
    plain, _ = simulate_session("dots", cfg, rng=3, motion=_still)
    dist, _ = simulate_session("dots", replace(cfg, distortion=k), rng=3, motion=_still)
    K = plain.camera.K
    ideal = _dot_centroids(plain.frames[0].image)
    seen = _dot_centroids(dist.frames[0].image)
    rays = np.column_stack([(ideal - K[:2, 2]) / F, np.ones(len(ideal))])
    pred, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), K, np.array([*k, 0, 0, 0]))
    pred = pred.reshape(-1, 2)
    inside = (pred[:, 0] > 6) & (pred[:, 0] < W - 6) & (pred[:, 1] > 6) & (pred[:, 1] < H - 6)
    err = np.array([np.linalg.norm(seen - p, axis=1).min() for p in pred[inside]])
    moved = np.linalg.norm(pred[inside] - ideal[inside], axis=1)
    assert inside.sum() > 20 and moved.max() > 3          # the distortion is visible
    assert np.median(err) < 0.1 and err.max() < 0.3
    np.testing.assert_allclose(dist.camera.distortion, [*k])
    hidden, _ = simulate_session("dots", replace(cfg, distortion=k, distortion_in_metadata=False), rng=3,
                                 motion=_still)
    assert hidden.camera.distortion is None and hidden.metadata["provenance.distortion"].startswith("assumed")


def test_misstated_exposure_is_what_the_frames_say_and_marked_assumed():
    cfg = replace(SimConfig(), width=64, height=48, focal_px=60.0, n_frames=2, exposure_ns=30_000_000,
                  nominal_exposure_ns=10_000_000)
    s, _ = simulate_session("coffee", cfg, rng=4)
    assert {f.exposure_ns for f in s.frames} == {10_000_000}
    assert s.metadata["provenance.exposure"].startswith("assumed: 10 ms")
    assert int(s.metadata["simulator_true_exposure_ns"]) == 30_000_000
    # the blur is the true exposure's: the same session with the true exposure stated has the same pixels
    t, _ = simulate_session("coffee", replace(cfg, nominal_exposure_ns=None), rng=4)
    assert all(np.array_equal(a.image, b.image) for a, b in zip(s.frames, t.frames))
