"""Frame alignment against simulator ground truth: features, gyro fallback, gyro check, warping."""

from __future__ import annotations

import logging
from dataclasses import replace

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from phonedeblur import align as A
from phonedeblur.errors import AlignmentError, ValidationError
from phonedeblur.model import Calibration, Frame, GyroSeries
from phonedeblur.motion import orientation_track, quat_from_rotvec, quat_to_matrix
from phonedeblur.simulate import ShakeConfig, SimConfig, simulate_session

W, H = 320, 240
BASE = SimConfig(width=W, height=H, n_frames=5, focal_px=320.0, exposure_ns=2_000_000, readout_ns=0)


class Pairs:
    """A simulated session with, for each helper frame, the true and the gyro homography
    (helper → main = the middle frame), and the frames' blur extents."""

    def __init__(self, scene: str, config: SimConfig, seed: int):
        self.session, _ = simulate_session(scene, config, rng=seed)
        s = self.session
        cal = s.truth.calibration
        self.K = s.camera_for(cal).K
        true_track = orientation_track(s.truth.gyro, cal, s.device.R_cam_imu)
        # the measured (noisy) gyro after a perfect sync: what the pipeline would have
        self.track = orientation_track(s.gyro, cal, s.device.R_cam_imu)
        self.main = s.frames[len(s.frames) // 2]
        self.helpers = [f for f in s.frames if f is not self.main]
        self.H_true = [A.frame_gyro_homography(true_track, self.K, self.main, f) for f in self.helpers]
        self.H_gyro = [A.frame_gyro_homography(self.track, self.K, self.main, f) for f in self.helpers]
        self.blur = [(A.frame_blur_extent_px(self.track, self.K, self.main),
                      A.frame_blur_extent_px(self.track, self.K, f)) for f in self.helpers]

    def errors(self, alignments, attr="H"):
        return np.array([A.corner_error_px(getattr(a, attr), Ht, W, H) for a, Ht in zip(alignments, self.H_true)])


@pytest.fixture(scope="module")
def sharp():
    return Pairs("astronaut", BASE, seed=3)


@pytest.fixture(scope="module")
def blurred():
    cfg = replace(BASE, exposure_ns=60_000_000, shake=ShakeConfig(shake_scale=4.0))
    return Pairs("astronaut", cfg, seed=3)


# --------------------------------------------------------------------------- conventions
def test_gyro_homography_direction_on_latent_images(sharp):
    """The true gyro homography carries the helper's sharp latent image onto the main's."""
    lat = sharp.session.truth.latent
    main = lat[sharp.main.sequence].astype(np.float32)
    for f, Ht in zip(sharp.helpers, sharp.H_true):
        assert A.corner_error_px(Ht, np.eye(3), W, H) > 0.5  # there is motion to undo
        warped, valid = A.warp_to_main(lat[f.sequence], Ht, main.shape)
        inner = valid.copy()
        inner[:8], inner[-8:], inner[:, :8], inner[:, -8:] = False, False, False, False
        good = np.abs(warped - main)[inner].mean()
        unwarped = np.abs(lat[f.sequence].astype(np.float32) - main)[inner].mean()
        wrong_way, vw = A.warp_to_main(lat[f.sequence], np.linalg.inv(Ht), main.shape)
        bad = np.abs(wrong_way - main)[inner & vw].mean()
        assert good < 2.0 < unwarped and good < 0.5 * bad


def test_gyro_homography_identity_and_composition():
    K = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])
    R1 = quat_to_matrix(quat_from_rotvec(np.array([0.01, -0.02, 0.005])))
    R2 = quat_to_matrix(quat_from_rotvec(np.array([-0.015, 0.01, 0.0])))
    R3 = quat_to_matrix(quat_from_rotvec(np.array([0.0, 0.03, -0.01])))
    assert np.allclose(A.gyro_homography(K, R1, R1), np.eye(3))
    # main ← helper = (main ← mid) (mid ← helper)
    H13 = A.gyro_homography(K, R1, R3)
    H12, H23 = A.gyro_homography(K, R1, R2), A.gyro_homography(K, R2, R3)
    C = H12 @ H23
    assert np.allclose(H13, C / C[2, 2])
    # small rotation about camera y (x right, y down, z forward): R_helper = R_y(+a) with
    # R_main = I means the helper looked further right, so its pixels appear further right
    # in the main frame: u increases by about f·a
    a = 0.01
    Ry = quat_to_matrix(quat_from_rotvec(np.array([0.0, a, 0.0])))
    du = A.apply_homography(A.gyro_homography(K, np.eye(3), Ry), [[159.5, 119.5]])[0] - [159.5, 119.5]
    assert du[0] == pytest.approx(300.0 * np.tan(a), rel=1e-6) and abs(du[1]) < 1e-9


@settings(max_examples=50, deadline=None)
@given(st.floats(-50, 50), st.floats(-50, 50), st.floats(-50, 50), st.floats(-50, 50),
       st.integers(8, 2000), st.integers(8, 2000))
def test_corner_error_of_translations(ax, ay, bx, by, w, h):
    Ta = np.array([[1.0, 0, ax], [0, 1, ay], [0, 0, 1]])
    Tb = np.array([[1.0, 0, bx], [0, 1, by], [0, 0, 1]])
    e = A.corner_error_px(Ta, Tb, w, h)
    assert e == pytest.approx(np.hypot(ax - bx, ay - by), abs=1e-9)
    assert A.corner_error_px(Tb, Ta, w, h) == pytest.approx(e, abs=1e-12)
    assert A.corner_error_px(Ta, 3.0 * Ta, w, h) == pytest.approx(0.0, abs=1e-9)  # scale-free


def test_corner_error_definition():
    S = np.diag([1.01, 1.01, 1.0])  # 1 % zoom about the origin (top-left pixel centre)
    c = A.image_corners(101, 51)
    expected = np.linalg.norm(0.01 * c, axis=1)
    assert A.corner_error_px(S, np.eye(3), 101, 51) == pytest.approx(expected.mean())
    assert A.corner_error_px(S, np.eye(3), 101, 51, reduce="max") == pytest.approx(expected.max())
    behind = np.array([[1.0, 0, 0], [0, 1, 0], [-0.02, 0, 1]])  # w < 0 at u = 100
    assert A.corner_error_px(behind, np.eye(3), 101, 51) == np.inf
    with pytest.raises(ValidationError):
        A.corner_error_px(S, S, 10, 10, reduce="median")


# --------------------------------------------------------------------------- features
def test_features_on_sharp_frames(sharp):
    al = [A.align_pair(sharp.main.image, f.image, Hg) for f, Hg in zip(sharp.helpers, sharp.H_gyro)]
    assert [a.method for a in al] == ["features"] * len(al), [a.reason for a in al]
    err = sharp.errors(al)
    motion = np.array([A.corner_error_px(np.eye(3), Ht, W, H) for Ht in sharp.H_true])
    assert np.median(err) <= 0.5 and err.max() <= 1.0
    assert np.median(motion) > 4 * np.median(err)
    for a in al:
        assert a.n_inliers >= 25 and a.inlier_rms_px < 0.6 and a.reason == ""
        assert a.gyro_disagreement_px < 1.0 and a.detector == "orb"


def test_features_without_gyro_and_on_float_linear_images(sharp):
    """No gyro at all; float [0, 1] linear images (what deblurring outputs)."""
    lin = lambda im: (im.astype(np.float32) / 255.0) ** 2.2
    al = [A.align_pair(lin(sharp.main.image), lin(f.image)) for f in sharp.helpers]
    assert all(a.method == "features" and a.H_gyro is None for a in al)
    assert np.median(sharp.errors(al)) <= 0.5


def test_sift(sharp):
    assert "sift" in A.available_detectors()
    cfg = A.AlignConfig(detector="sift")
    al = [A.align_pair(sharp.main.image, f.image, Hg, cfg) for f, Hg in zip(sharp.helpers, sharp.H_gyro)]
    assert all(a.method == "features" and a.detector == "sift" for a in al)
    assert np.median(sharp.errors(al)) <= 0.5


def test_surf_falls_back_when_missing(caplog):
    names = A.available_detectors()
    assert names[0] == "orb"
    if "surf" in names:
        pytest.skip("this OpenCV has the non-free SURF")
    A._warned_fallback.discard("surf")
    with caplog.at_level(logging.WARNING, logger="phonedeblur.align"):
        assert A.resolve_detector("surf") == "sift"
        assert A.resolve_detector("SURF") == "sift"
    assert sum("surf" in r.getMessage() for r in caplog.records) == 1  # logged once
    with pytest.raises(ValidationError, match="detector"):
        A.AlignConfig(detector="brisk-ish")


# --------------------------------------------------------------------------- fallback
def test_heavy_blur_takes_the_gyro(blurred):
    # the frames are blurred by 6-9 px; features register the blurred content, off by pixels
    assert min(max(b) for b in blurred.blur) > 6.0  # (max_blur_px is 4)
    raw = [A.align_pair(blurred.main.image, f.image, None, A.AlignConfig(max_inlier_rms_px=10.0))
           for f in blurred.helpers]
    assert np.median(blurred.errors(raw)) > 1.0
    al = [A.align_pair(blurred.main.image, f.image, Hg, blur_extent_px=b)
          for f, Hg, b in zip(blurred.helpers, blurred.H_gyro, blurred.blur)]
    assert [a.method for a in al] == ["gyro"] * len(al)
    assert all("blurred" in a.reason for a in al)
    err = blurred.errors(al)
    assert err.max() <= 2.0


def test_blur_extent_of_a_constant_rate():
    """Global shutter, constant rate ω about camera y: the centre moves f·ω·T, corners more."""
    w_rad_s, f_px, T_ns = 0.5, 300.0, 20_000_000
    t = np.arange(0, 200_000_001, 1_000_000, dtype=np.int64)
    gyro = GyroSeries(t, np.tile([0.0, w_rad_s, 0.0], (t.size, 1)))
    track = orientation_track(gyro, Calibration(focal_px=f_px), np.eye(3))
    K = np.array([[f_px, 0, 159.5], [0, f_px, 119.5], [0, 0, 1]])
    frame = Frame(np.zeros((240, 320), np.uint8), 0, 50_000_000, T_ns, 0)
    e = A.frame_blur_extent_px(track, K, frame)
    centre = f_px * w_rad_s * T_ns * 1e-9
    assert centre < e < 1.5 * centre


def test_flat_scene_takes_the_gyro():
    p = Pairs("flat", BASE, seed=5)
    al = [A.align_pair(p.main.image, f.image, Hg) for f, Hg in zip(p.helpers, p.H_gyro)]
    assert [a.method for a in al] == ["gyro"] * len(al)
    assert all("too few matches" in a.reason for a in al)
    assert p.errors(al).max() <= 2.0
    with pytest.raises(AlignmentError, match="no gyro homography"):
        A.align_pair(p.main.image, p.helpers[0].image)


# --------------------------------------------------------------------------- gyro check
def test_corrupted_match_set_is_rejected_by_the_gyro_check(sharp):
    f, Hg, Ht = sharp.helpers[0], sharp.H_gyro[0], sharp.H_true[0]
    m = A.match_features(sharp.main.image, f.image, A.AlignConfig(n_features=3000), Hg)   # many matches
    assert len(m) > 100
    # every match moved by the same offset: a clean, consistent, wrong homography
    wrong = m.pts_main + np.array([30.0, -20.0])
    unchecked = A.align_points(m.pts_helper, wrong, W, H, None)
    assert unchecked.method == "features" and A.corner_error_px(unchecked.H, Ht, W, H) > 30
    checked = A.align_points(m.pts_helper, wrong, W, H, Hg)
    assert checked.method == "gyro" and "disagrees with the gyro" in checked.reason
    assert checked.gyro_disagreement_px > 30
    assert A.corner_error_px(checked.H, Ht, W, H) <= 2.0
    # the untouched matches pass the same check
    ok = A.align_points(m.pts_helper, m.pts_main, W, H, Hg)
    assert ok.method == "features" and A.corner_error_px(ok.H, Ht, W, H) < 1.0


def test_repetitive_scene(sharp):
    p = Pairs("checker", BASE, seed=3)
    guided = [A.align_pair(p.main.image, f.image, Hg) for f, Hg in zip(p.helpers, p.H_gyro)]
    assert all(a.method == "features" for a in guided)
    assert np.median(p.errors(guided)) <= 0.5
    # without the gyro window, the checkerboard's identical corners are matched to the
    # wrong squares; whatever homography RANSAC makes of it is refused
    cfg = A.AlignConfig(gyro_guided=False, ratio=1.0)
    unguided = [A.align_pair(p.main.image, f.image, Hg, cfg) for f, Hg in zip(p.helpers, p.H_gyro)]
    assert all(a.method == "gyro" for a in unguided), [a.reason for a in unguided]
    assert p.errors(unguided).max() <= 2.0


def test_decide_reasons():
    fit = A.HomographyFit(np.eye(3), np.ones(40, bool), 0.1, 0.5, refined=True)
    cfg = A.AlignConfig()
    assert A.decide(fit, 40, np.eye(3), W, H, cfg).method == "features"
    assert "too few inliers" in A.decide(replace(fit, inliers=np.ones(10, bool)), 40, np.eye(3), W, H).reason
    assert "poor fit" in A.decide(replace(fit, inlier_rms_px=2.0), 40, np.eye(3), W, H).reason
    assert "cover" in A.decide(replace(fit, coverage=0.01), 40, np.eye(3), W, H).reason
    assert "inlier fraction" in A.decide(fit, 400, np.eye(3), W, H).reason
    flip = np.diag([-1.0, 1.0, 1.0])
    assert "area" in A.decide(replace(fit, H=flip), 40, np.eye(3), W, H).reason
    with pytest.raises(ValidationError, match="H_gyro"):
        A.decide(fit, 40, np.full((3, 3), np.nan), W, H)


# --------------------------------------------------------------------------- warping
def test_warp_to_main_translation_and_mask():
    rng = np.random.default_rng(1)
    img = cv2.GaussianBlur(rng.random((60, 80)).astype(np.float32), (0, 0), 2.0)
    T = np.array([[1.0, 0, 10.25], [0, 1, -5.5], [0, 0, 1]])
    out, valid = A.warp_to_main(img, T, (60, 80))
    assert out.dtype == np.float32 and valid.dtype == bool
    # main u comes from helper u - 10.25 ∈ [0, 79] → u ∈ [10.25, 89.25]; v from v + 5.5 ∈ [0, 59]
    cols = np.flatnonzero(valid.any(axis=0))
    rows = np.flatnonzero(valid.any(axis=1))
    assert (cols[0], cols[-1]) == (11, 79) and (rows[0], rows[-1]) == (0, 53)
    assert not np.any(out[~valid])
    # bilinear value at a valid pixel
    u, v = 40, 20
    x, y = u - 10.25, v + 5.5
    x0, y0 = int(x), int(y)
    fx, fy = x - x0, y - y0
    ref = ((1 - fx) * (1 - fy) * img[y0, x0] + fx * (1 - fy) * img[y0, x0 + 1]
           + (1 - fx) * fy * img[y0 + 1, x0] + fx * fy * img[y0 + 1, x0 + 1])
    assert out[v, u] == pytest.approx(ref, abs=2e-3)
    # cubic needs one more pixel each side
    _, vc = A.warp_to_main(img, T, (60, 80), interpolation="cubic")
    assert np.count_nonzero(vc) < np.count_nonzero(valid) and not np.any(vc & ~valid)
    # invalid helper pixels invalidate what they touch; colour keeps its channels
    hm = np.ones((60, 80), bool)
    hm[30, 40] = False
    rgb = np.repeat(img[..., None], 3, axis=2)
    out3, v3 = A.warp_to_main(rgb, T, (60, 80), helper_mask=hm)
    assert out3.shape == (60, 80, 3)
    assert not v3[30 - 5, 40 + 10] and v3[30 - 5, 40 + 20]
    assert np.allclose(out3[..., 0], np.where(v3, out, 0), atol=1e-6)


def test_warp_to_main_identity_keeps_everything():
    img = (np.arange(12 * 16).reshape(12, 16) % 251).astype(np.uint8)
    out, valid = A.warp_to_main(img, np.eye(3), img.shape)
    assert valid.all() and np.array_equal(out, img.astype(np.float32))


def test_bad_inputs_are_named():
    with pytest.raises(ValidationError, match="main image"):
        A.align_pair(np.zeros((4, 4), np.uint8), np.zeros((40, 40), np.uint8), np.eye(3))
    with pytest.raises(ValidationError, match="helper image"):
        A.align_pair(np.zeros((40, 40), np.uint8), np.full((40, 40), np.nan, np.float32), np.eye(3))
    with pytest.raises(ValidationError, match="mask shape"):
        A.align_pair(np.zeros((40, 40), np.uint8), np.zeros((40, 40), np.uint8), np.eye(3),
                     mask=np.ones((10, 10), bool))
    with pytest.raises(ValidationError, match="3x3"):
        A.gyro_homography(np.eye(3), np.eye(2), np.eye(3))
    with pytest.raises(ValidationError, match="helper points"):
        A.align_points(np.zeros((5, 2)), np.zeros((6, 2)), W, H)


def test_rms_limit_depends_on_refinement():
    cfg = A.AlignConfig()
    assert cfg.inlier_rms_limit_px(True) == 0.6
    assert cfg.inlier_rms_limit_px(False) == pytest.approx(0.6 * cfg.ransac_reproj_px)
    raw = A.HomographyFit(np.eye(3), np.ones(40, bool), 1.0, 0.5, refined=False)
    assert A.decide(raw, 40, np.eye(3), W, H).method == "features"
    assert A.decide(replace(raw, refined=True), 40, np.eye(3), W, H).method == "gyro"
    assert A.AlignConfig(max_inlier_rms_px=2.0).inlier_rms_limit_px(True) == 2.0


def test_align_frames_uses_the_blur_extent_unless_deblurred(sharp, blurred):
    a = A.align_frames(blurred.main, blurred.helpers[1], blurred.track, blurred.K)
    assert a.method == "gyro" and "blurred" in a.reason
    assert A.corner_error_px(a.H, blurred.H_true[1], W, H) <= 2.0
    # the sharp latent images stand in for deblurred frames: features again
    lat = blurred.session.truth.latent
    d = A.align_frames(blurred.main, blurred.helpers[1], blurred.track, blurred.K, deblurred=True,
                       main_image=lat[blurred.main.sequence], helper_image=lat[blurred.helpers[1].sequence])
    assert d.method == "features" and A.corner_error_px(d.H, blurred.H_true[1], W, H) <= 0.5
    s = A.align_frames(sharp.main, sharp.helpers[0], sharp.track, sharp.K)
    assert s.method == "features"


def test_agreement_mask_drops_what_moved():
    rng = np.random.default_rng(3)
    from phonedeblur.simulate import make_canvas
    from phonedeblur.response import GammaResponse
    scene = GammaResponse().to_display(make_canvas("astronaut", 240, 180, GammaResponse()))
    main = scene + rng.normal(scale=0.005, size=scene.shape).astype(np.float32)
    helper = scene + rng.normal(scale=0.005, size=scene.shape).astype(np.float32)
    helper[60:120, 80:160] = scene[60:120, 92:172]          # an object moved by 12 px
    valid = np.ones(scene.shape[:2], bool)
    valid[:, :10] = False
    w = A.agreement_mask(main, helper, valid, factor=8.0)
    assert w.dtype == np.float32 and np.all(w[:, :10] == 0)
    outside = valid.copy()
    outside[50:130, 70:170] = False
    assert w[outside].mean() > 0.98, w[outside].mean()
    assert w[70:110, 95:145].mean() < 0.3, w[70:110, 95:145].mean()   # flat parts may still agree
    with pytest.raises(ValidationError, match="shapes differ"):
        A.agreement_mask(main, helper[:-1], valid)


# --------------------------------------------------------------------------- photometric refinement
def _smooth_scene(seed=0):
    """A band-limited random scene, sampled exactly (bicubic on a smooth canvas) in any geometry."""
    rng = np.random.default_rng(seed)
    canvas = cv2.GaussianBlur(rng.random((450, 600)).astype(np.float32), (0, 0), 3.0)
    canvas = (canvas - canvas.min()) / (canvas.max() - canvas.min())

    def view(Hm, shape=(240, 320)):
        yy, xx = np.mgrid[0:shape[0], 0:shape[1]].astype(np.float64)
        p = A.apply_homography(Hm, np.stack([xx.ravel(), yy.ravel()], 1)) + [140.0, 105.0]
        return cv2.remap(canvas, p[:, 0].astype(np.float32).reshape(shape), p[:, 1].astype(np.float32).reshape(shape),
                         cv2.INTER_CUBIC)
    return view


T_TRUE = np.array([[1.0, 0.01, 3.3], [-0.01, 1.0, -2.2], [2e-5, -1e-5, 1.0]])


def test_photometric_refinement_recovers_the_homography_and_measures_its_uncertainty():
    view = _smooth_scene()
    target, source = view(np.eye(3)), view(T_TRUE)          # source(y) = scene(T y): H = T
    H0 = T_TRUE.copy()
    H0[0, 2] += 1.5
    H0[1, 2] -= 1.0
    assert A.corner_error_px(H0, T_TRUE, W, H) > 1.5
    fit = A.refine_photometric(target, 0.8 * source + 0.05, H0)   # gain and bias differ too
    assert fit.accepted, fit.reason
    assert A.corner_error_px(fit.H, T_TRUE, W, H) < 0.1
    assert 0 < fit.sigma_px < 0.2 and fit.gain == pytest.approx(1.25, rel=0.02)
    # a strong prior at the wrong place holds the estimate back (MAP, not a free fit)
    tight = A.refine_photometric(target, source, H0, A.PhotometricConfig(prior_sigma_px=1e-3))
    assert A.corner_error_px(tight.H, H0, W, H) < 0.05


def test_photometric_refinement_refuses_a_flat_image_and_keeps_the_prior():
    rng = np.random.default_rng(1)
    flat = [np.full((240, 320), 0.4, np.float32) + 0.01 * rng.standard_normal((240, 320)).astype(np.float32)
            for _ in range(2)]                            # independent noise: nothing to register
    H0 = np.array([[1.0, 0, 2.0], [0, 1.0, 1.0], [0, 0, 1]])
    fit = A.refine_photometric(flat[0], flat[1], H0)
    assert not fit.accepted and fit.reason and np.allclose(fit.H, H0)
    assert fit.sigma_px == A.PhotometricConfig().prior_sigma_px


def test_refine_helper_registers_a_heavily_blurred_helper_like_with_like():
    """A 41-px motion blur: the main latent re-blurred with the helper's kernel against the
    helper's observation gives the latent-to-latent homography."""
    from types import SimpleNamespace

    from phonedeblur.reblur import convolve
    from phonedeblur.tiles import TileGrid

    view = _smooth_scene(2)
    k = np.zeros((41, 41), np.float32)
    for t in np.linspace(0, 1, 200):                     # a curved 40-px trail, off-centre
        k[int(round(20 + 12 * np.sin(3 * t))), int(round(t * 40))] += 1
    k /= k.sum()
    main_latent = view(np.eye(3))
    helper_obs = convolve(view(T_TRUE), k)
    kernels = SimpleNamespace(grid=TileGrid.uniform(H, W, 1, 1), kernels=[[k]])
    H0 = T_TRUE.copy()
    H0[0, 2] -= 1.2
    H0[1, 2] += 0.9
    fit = A.refine_helper(main_latent, helper_obs, kernels, H0)
    assert fit.accepted, fit.reason
    assert A.corner_error_px(fit.H, T_TRUE, W, H) < 0.3 < A.corner_error_px(H0, T_TRUE, W, H)
    # features on the blurred pair would register the blurred content: the kernel's
    # centroid is far off its centre, so comparing the blurred helper with the sharp main
    # directly is off by about that much
    direct = A.refine_photometric(main_latent, helper_obs, H0, A.PhotometricConfig(max_shift_px=50))
    assert A.corner_error_px(direct.H, T_TRUE, W, H) > 1.0


K_ROT = np.array([[320.0, 0, 159.5], [0, 320.0, 119.5], [0, 0, 1]])


def _rot_h(rotvec):
    """``K R K⁻¹``: the homography of a camera rotation (rad), the pipeline's model between frames."""
    return K_ROT @ cv2.Rodrigues(np.asarray(rotvec, np.float64))[0] @ np.linalg.inv(K_ROT)


def _trail(size, amp, freq, phase=0.0, vertical=False):
    k = np.zeros((size, size), np.float32)
    c = size // 2
    for t in np.linspace(0, 1, 300):
        a, b = int(round(c + amp * np.sin(freq * t + phase))), int(round(t * (size - 1)))
        k[(b, a) if vertical else (a, b)] += 1
    return k / k.sum()


def test_rotation_basis_is_the_linearised_corner_motion_of_a_camera_rotation():
    Hp = _rot_h([0.002, -0.001, 0.003])
    B = A.rotation_basis(Hp, K_ROT, W, H)
    assert B.shape == (8, 3)
    assert np.allclose(np.sqrt(np.mean(B.reshape(4, 2, 3) ** 2, axis=(0, 1)) * 2), 1.0)
    c = A.image_corners(W, H)
    w = np.array([4e-4, -3e-4, 5e-4])                  # rad: corner moves of about a pixel
    moved = A.apply_homography(Hp @ _rot_h(w), c) - A.apply_homography(Hp, c)
    theta, *_ = np.linalg.lstsq(B, moved.ravel(), rcond=None)
    assert np.abs(B @ theta - moved.ravel()).max() < 0.01 < np.abs(moved).max()


def test_photometric_refinement_restricted_to_a_rotation_stays_a_rotation():
    """With ``K`` the correction is ``K R K⁻¹``: three parameters, and the result is such a
    homography exactly (up to the linearisation), where the eight-corner fit is free."""
    view = _smooth_scene(3)
    T = _rot_h([0.003, -0.004, 0.006])
    target, source = view(np.eye(3)), view(T)
    H0 = T @ _rot_h([0.004, -0.003, 0.0])                # about 1.5 px off
    assert A.corner_error_px(H0, T, W, H) > 1.0
    fit = A.refine_photometric(target, source, H0, K=K_ROT)
    assert fit.accepted, fit.reason
    assert A.corner_error_px(fit.H, T, W, H) < 0.1
    R = np.linalg.inv(K_ROT) @ np.linalg.inv(H0) @ fit.H @ K_ROT
    R = R / np.cbrt(np.linalg.det(R))
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-4)     # the correction is a rotation
    free = A.refine_photometric(target, source, H0)
    Rf = np.linalg.inv(K_ROT) @ np.linalg.inv(H0) @ free.H @ K_ROT
    Rf = Rf / np.cbrt(np.linalg.det(Rf))
    assert not np.allclose(Rf @ Rf.T, np.eye(3), atol=1e-4)


def test_refine_cross_registers_two_differently_blurred_observations():
    """Main and helper each blurred by its own 31-/41-px curved trail: each observation
    re-blurred with the other's kernel carries the same blur, so the fit finds the
    latent-to-latent homography without any deblurred estimate."""
    from types import SimpleNamespace

    from phonedeblur.reblur import convolve
    from phonedeblur.tiles import TileGrid

    view = _smooth_scene(4)
    k_m, k_h = _trail(31, 7, 4.0), _trail(41, 10, 3.0, 0.5, vertical=True)
    T = _rot_h([0.002, 0.003, -0.005])
    B_m, B_h = convolve(view(np.eye(3)), k_m), convolve(view(T), k_h)
    grid = TileGrid.uniform(H, W, 1, 1)
    tk_m, tk_h = SimpleNamespace(grid=grid, kernels=[[k_m]]), SimpleNamespace(grid=grid, kernels=[[k_h]])
    H0 = T @ _rot_h([-0.003, 0.004, 0.002])
    assert A.corner_error_px(H0, T, W, H) > 1.0
    for K in (None, K_ROT):
        fit = A.refine_cross(B_m, tk_m, B_h, tk_h, H0, K=K)
        assert fit.accepted, fit.reason
        assert A.corner_error_px(fit.H, T, W, H) < 0.3, K
    # the blurred pair compared directly is off by the kernels' different centroids
    direct = A.refine_photometric(B_m, B_h, H0, A.PhotometricConfig(max_shift_px=50), K=K_ROT)
    assert A.corner_error_px(direct.H, T, W, H) > 1.0
    with pytest.raises(ValidationError):
        A.refine_cross(B_m[:100], tk_m, B_h, tk_h, H0)


def test_alignment_confidence():
    assert A.alignment_confidence(None) == 1.0 and A.alignment_confidence(float("nan")) == 1.0
    assert A.alignment_confidence(0.5) == pytest.approx(0.5)
    assert A.alignment_confidence(0.05) > 0.98 > A.alignment_confidence(0.2) > A.alignment_confidence(2.0)


def test_features_are_skipped_on_deblurred_frames_that_were_heavily_blurred(sharp):
    f = sharp.helpers[0]
    img_m, img_h = sharp.main.image, f.image
    a = A.align_pair(img_m, img_h, sharp.H_gyro[0], deblurred_blur_extent_px=(3.0, 40.0))
    assert a.method == "gyro" and "after deblurring" in a.reason
    b = A.align_pair(img_m, img_h, sharp.H_gyro[0], deblurred_blur_extent_px=(3.0, 5.0))
    assert b.method == "features"
    with pytest.raises(ValidationError):
        A.AlignConfig(max_deblurred_blur_px=0)
    with pytest.raises(ValidationError):
        A.PhotometricConfig(prior_sigma_px=0)


def test_gyro_homographies_from_a_cubic_rate_track_are_closer_to_the_truth(blurred):
    # heavy hand tremor sampled at 200 Hz: the trapezoid's angle error over a frame gap is
    # what limited the gyro homography (issue 19); a spline through the rates removes it
    from phonedeblur.pipeline import PipelineConfig, _align_track

    s = blurred.session
    cal = s.truth.calibration
    ids = list(range(len(s.frames)))
    main = len(s.frames) // 2
    cubic = _align_track(s, ids, blurred.track, cal, s.device.R_cam_imu, PipelineConfig())
    assert cubic is not blurred.track and cubic.times_ns.size > blurred.track.times_ns.size
    assert _align_track(s, ids, blurred.track, cal, s.device.R_cam_imu,
                        PipelineConfig(align_rates="linear")) is blurred.track
    e_lin = np.array([A.corner_error_px(Hg, Ht, W, H) for Hg, Ht in zip(blurred.H_gyro, blurred.H_true)])
    e_cub = np.array([A.corner_error_px(A.frame_gyro_homography(cubic, blurred.K, s.frames[main], f), Ht, W, H)
                      for f, Ht in zip(blurred.helpers, blurred.H_true)])
    # measured: linear 0.06-0.15 px, cubic 0.005-0.016 px
    assert np.max(e_cub) < 0.3 * np.max(e_lin)
    assert np.median(e_cub) < 0.05


def test_gyro_noise_std_reads_the_white_noise_under_hand_tremor():
    rng = np.random.default_rng(4)
    t = np.arange(400) / 200.0
    motion = np.stack([0.8 * np.sin(2 * np.pi * 11 * t), 0.5 * np.cos(2 * np.pi * 9 * t + 1), 0.3 * t], axis=1)
    for sigma in (0.001, 0.003, 0.01):
        est = A.gyro_noise_std(motion + sigma * rng.standard_normal(motion.shape))
        assert 0.8 * sigma < est < 1.25 * sigma, (sigma, est)
    assert np.isnan(A.gyro_noise_std(motion[:10]))


def test_gyro_homography_sigma_matches_the_spread_of_noisy_gyro_homographies():
    # Monte Carlo: the same tremor, noise of std 0.01 rad/s on 200-Hz samples, integrated
    # (cubic rates) over a 150-ms gap; the corners' spread against the noise-free homography
    from phonedeblur.model import Calibration as Cal

    rng = np.random.default_rng(5)
    period = 5_000_000
    t = np.arange(200, dtype=np.int64) * period
    tt = t * 1e-9
    w = np.stack([0.8 * np.sin(2 * np.pi * 11 * tt), 0.5 * np.cos(2 * np.pi * 9 * tt), 0.2 * np.sin(3 * tt)], axis=1)
    K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
    t_a, t_b = 400_000_000, 550_000_000

    def hom(omega):
        tr = orientation_track(GyroSeries(t, omega), Cal(), np.eye(3), rates="cubic")
        return A.gyro_homography(K, tr.matrix_at(t_a), tr.matrix_at(t_b))

    H0 = hom(w)
    sq = []
    for _ in range(40):
        Hn = hom(w + 0.01 * rng.standard_normal(w.shape))
        c0, cn = A.apply_homography(H0, A.image_corners(W, H)), A.apply_homography(Hn, A.image_corners(W, H))
        sq.append(np.mean(np.sum((cn - c0) ** 2, axis=1)))
    spread = float(np.sqrt(np.mean(sq)))                          # RMS over corners and draws
    sigma = A.gyro_homography_sigma_px(H0, K, W, H, 0.01, period * 1e-9, (t_b - t_a) * 1e-9)
    assert 0.7 * spread < sigma < 1.4 * spread, (spread, sigma)
    assert np.isclose(A.gyro_homography_sigma_px(H0, K, W, H, 0.02, period * 1e-9, 0.6), 4 * sigma, rtol=0.02)
    assert np.isnan(A.gyro_homography_sigma_px(H0, K, W, H, float("nan"), 0.005, 0.1))
