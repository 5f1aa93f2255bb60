"""Dual-lens phones (issue #20): depth-variant kernels, the simulator, depth, the joint pipeline."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy import signal

from phonedeblur.dual.deblur import (DualConfig, blurred_pair, deblur_pair, depth_psnr, lens_kernels,
                                     plane_homography, session_lenses, stereo_depth)
from phonedeblur.dual.simulate import TELE, WIDE, DualSimConfig, simulate_dual_session, varied_config
from phonedeblur.errors import ValidationError
from phonedeblur.kernels import render_kernel, render_kernels
from phonedeblur.metrics import psnr
from phonedeblur.model import CameraModel, CameraStream, Frame
from phonedeblur.motion import OrientationTrack, quat_from_rotvec
from phonedeblur.response import GammaResponse
from phonedeblur.simulate import Layer, ShakeConfig

SMALL = DualSimConfig(wide=replace(WIDE, width=192, height=144), tele=replace(TELE, width=160, height=120),
                      layers=(Layer(1.0, (0.0, 0.05, 0.5, 0.6), "coffee"), Layer(3.0, (0.45, 0.4, 1.0, 1.0), "rocket")),
                      background_depth_m=10.0, n_frames=3)


@pytest.fixture(scope="module")
def small_session():
    session, encoded = simulate_dual_session("astronaut", SMALL, rng=5)
    return session, encoded


def _track(rate_rad_s=(0.0, 0.5, 0.0)):
    t = np.arange(0, 200_000_001, 2_000_000)
    return OrientationTrack(t, quat_from_rotvec(np.outer(t * 1e-9, rate_rad_s)), 20_000_000)


def test_lever_at_infinite_depth_is_the_pure_rotation_kernel():
    track = _track()
    f = Frame(np.zeros((101, 101), np.uint8), 0, 50_000_000, 20_000_000)
    K = np.array([[500.0, 0, 50], [0, 500.0, 50], [0, 0, 1]])
    k0 = render_kernel(track, K, f, (50, 50), readout_ns=0)
    k_inf = render_kernels(track, K, f, [(50, 50)], readout_ns=0, lever_m=(0.0, 0.0, 0.1), depth_m=np.inf)[0]
    np.testing.assert_array_equal(k0, k_inf)
    with pytest.raises(ValidationError, match="depth_m"):
        render_kernels(track, K, f, [(50, 50)], readout_ns=0, lever_m=(0.0, 0.0, 0.1))
    with pytest.raises(ValidationError, match="depths > 0"):
        render_kernels(track, K, f, [(50, 50)], readout_ns=0, lever_m=(0.0, 0.0, 0.1), depth_m=-1.0)


def test_lever_lengthens_the_streak_by_one_plus_lever_over_depth():
    """Seed 000 eq. 12 about y with the pivot 10 cm behind the lens: the lens moves sideways by
    0.1·θ, so a point at depth Z streaks f·θ·(1 + 0.1/Z) instead of f·θ."""
    track = _track((0.0, 2.0, 0.0))                         # 2 rad/s over 20 ms: 0.04 rad
    f = Frame(np.zeros((101, 101), np.uint8), 0, 50_000_000, 20_000_000)
    K = np.array([[500.0, 0, 50], [0, 500.0, 50], [0, 0, 1]])
    lengths = {}
    for Z in (np.inf, 0.5, 0.25):
        k = render_kernels(track, K, f, [(50, 50)], readout_ns=0, lever_m=(0.0, 0.0, 0.1), depth_m=Z)[0]
        cols = np.flatnonzero(k.sum(axis=0) > 1e-3)
        lengths[Z] = cols[-1] - cols[0]
    assert lengths[np.inf] == pytest.approx(500 * 0.04, abs=1.5)
    assert lengths[0.5] == pytest.approx(500 * 0.04 * 1.2, abs=1.5)
    assert lengths[0.25] == pytest.approx(500 * 0.04 * 1.4, abs=1.5)


def test_simulated_pair_has_both_views_truth_depth_and_the_rig(small_session):
    session, encoded = small_session
    assert len(session.cameras) == 1
    tele = session.cameras[0]
    assert tele.name == "tele" and set(encoded) == {"wide", "tele"}
    np.testing.assert_allclose(tele.t_main_cam_m, TELE.position_m)
    assert session.camera.focal_px == pytest.approx(26 / 36 * 192)
    assert tele.camera.focal_px == pytest.approx(77 / 36 * 160)
    assert tele.frames[1].exposure_ns == TELE.exposure_ns and session.frames[1].exposure_ns == WIDE.exposure_ns
    np.testing.assert_allclose(session.truth.pivot_m, SMALL.pivot_m)
    d = tele.truth_depth_m[1]
    # the three planes are there, the near layer nearest
    for z in (1.0, 3.0, 10.0):
        assert np.mean(np.abs(d - z) < 0.01) > 0.05
    assert session.truth.depth_m[1].shape == session.frames[1].image.shape[:2]


def test_depth_variant_kernels_explain_the_simulated_blur_better(small_session):
    """Reblur the tele's true latent with the kernel of its near layer (1 m): the kernel with the
    true lever arm about the pivot matches the simulator's frame better than the pure rotation."""
    session, _ = small_session
    main, tele = session_lenses(session, 1)
    resp = GammaResponse(2.2)
    L = resp.to_linear(session.cameras[0].truth_latent[1]).mean(axis=2)
    B = resp.to_linear(tele.frame.image).mean(axis=2)
    depth = session.cameras[0].truth_depth_m[1]
    t_ref = main.frame.mid_exposure_ns(main.calibration.readout_ns)
    lever = tele.position_m - np.asarray(SMALL.pivot_m)
    errs = {}
    ys, xs = np.nonzero(np.abs(depth - 1.0) < 0.01)
    cy, cx = int(np.median(ys)), int(np.median(xs))
    win = (slice(cy - 12, cy + 13), slice(cx - 12, cx + 13))
    for name, lv in (("rotation", None), ("lever", lever)):
        k = render_kernels(tele.track, tele.K, tele.frame, [(cx, cy)], readout_ns=tele.calibration.readout_ns,
                           t_ref_ns=t_ref, lever_m=lv, depth_m=None if lv is None else 1.0)[0]
        reblur = signal.fftconvolve(L, k, mode="same")
        errs[name] = float(np.sqrt(np.mean((reblur[win] - B[win]) ** 2)))
    assert errs["lever"] < 0.8 * errs["rotation"], errs


def test_stereo_depth_recovers_the_layers_from_the_sharp_pair(small_session):
    session, _ = small_session
    main, tele = session_lenses(session, 1)
    resp = GammaResponse(2.2)
    rho = stereo_depth(resp.to_linear(session.truth.latent[1]), resp.to_linear(session.cameras[0].truth_latent[1]),
                       main.K, tele.K, tele.position_m)
    z = session.cameras[0].truth_depth_m[1]
    good = depth_psnr(rho, z, border_px=8)
    flat = depth_psnr(np.full_like(rho, np.median(1 / z)), z, border_px=8)
    assert good > flat + 6.0, (good, flat)
    # the near layer reads near
    near = np.abs(z - 1.0) < 0.01
    assert np.median(rho[near]) == pytest.approx(1.0, rel=0.25)
    with pytest.raises(ValidationError, match="x or y axis"):
        stereo_depth(session.truth.latent[1], session.cameras[0].truth_latent[1], main.K, tele.K, (0.01, 0.01, 0.0))


def test_plane_homography_maps_a_point_at_its_depth():
    Kw = CameraModel.from_focal(200.0, 160, 120).K
    Kt = CameraModel.from_focal(500.0, 160, 120).K
    b = np.array([0.015, 0.0, 0.0])
    X_t = np.array([0.1, -0.05, 2.0])                       # tele frame; the wide sees X_t + b
    x_t = Kt @ X_t / X_t[2]
    x_w = Kw @ (X_t + b) / X_t[2]
    y = plane_homography(Kw, Kt, b, 1.0 / X_t[2]) @ x_t
    np.testing.assert_allclose(y[:2] / y[2], x_w[:2] / x_w[2], atol=1e-9)


def test_joint_deblur_gains_over_blurred_and_the_prior_keeps_depth(small_session):
    session, _ = small_session
    tele = session.cameras[0]

    def scores(images, rho):
        return (psnr(images["main"], session.truth.latent[1], border_px=8),
                psnr(images["tele"], tele.truth_latent[1], border_px=8),
                depth_psnr(rho["tele"], tele.truth_depth_m[1], border_px=8))

    blurred = scores(*[getattr(blurred_pair(session, 1), a) for a in ("images", "inverse_depth")])
    full = deblur_pair(session, 1, DualConfig())
    nop = deblur_pair(session, 1, DualConfig(prior=False, cor=False, helpers=False))
    ours = scores(full.images, full.inverse_depth)
    noprior = scores(nop.images, nop.inverse_depth)
    assert list(full.stages) == ["rotation", "cor", "helpers"]
    assert ours[0] > blurred[0] + 1.0 and ours[1] > blurred[1] + 2.0, (blurred, ours)
    assert ours[2] > blurred[2] + 1.0, (blurred, ours)
    # without the prior the tele is referred to its own pose: worse image and depth
    assert ours[1] > noprior[1] + 1.0 and ours[2] > noprior[2] + 1.0, (noprior, ours)
    assert full.t_ref_ns["main"] == full.t_ref_ns["tele"] != nop.t_ref_ns["tele"]
    assert full.info["pivot_m (assumed)"] == list(DualConfig().pivot_m)
    depth = full.depth_m("tele")
    assert depth.shape == tele.frames[1].image.shape[:2] and np.all(depth[np.isfinite(depth)] > 0)


def test_bad_input_is_refused_with_a_clear_message(small_session):
    session, _ = small_session
    with pytest.raises(ValidationError, match="near < far"):
        DualConfig(depth_range_m=(5.0, 1.0))
    with pytest.raises(ValidationError, match="pivot_m"):
        DualConfig(pivot_m=(0.0, np.nan, 0.0))
    with pytest.raises(ValidationError, match="one camera"):
        session_lenses(replace(session, cameras=()))
    with pytest.raises(KeyError, match="no camera 'ultra'"):
        session_lenses(session, tele="ultra")
    with pytest.raises(KeyError, match="sequence 99"):
        session_lenses(session, 99)
    stream = session.cameras[0]
    with pytest.raises(ValidationError, match="not 'main'"):
        replace(session, cameras=(replace(stream, name="main"),))
    with pytest.raises(ValidationError, match="t_main_cam_m"):
        CameraStream("tele", stream.camera, stream.calibration, stream.frames, t_main_cam_m=(0.0, 1.0))
    with pytest.raises(ValidationError, match="is 192x144"):
        CameraStream("tele", stream.camera, stream.calibration, session.frames)


def test_varied_config_draws_within_the_stated_ranges():
    for seed in range(6):
        scene, cfg = varied_config(seed)
        assert 0.010 <= cfg.tele.position_m[0] <= 0.020
        assert -0.15 <= cfg.pivot_m[2] <= -0.05 and max(abs(cfg.pivot_m[0]), abs(cfg.pivot_m[1])) <= 0.03
        assert 2 <= len(cfg.layers) <= 3 and all(1.0 <= la.depth_m <= 8.0 for la in cfg.layers)
        assert 8.0 <= cfg.background_depth_m <= 15.0
    assert varied_config(3) == varied_config(3)
