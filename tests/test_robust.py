"""Robustness to real-world errors (issue 16): saturated highlights kept out of the data term."""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from phonedeblur.deconv import DeconvConfig, deconvolve
from phonedeblur.errors import ValidationError
from phonedeblur.pipeline import PipelineConfig, deblur_frame
from phonedeblur.response import GammaResponse
from phonedeblur.saturation import (SaturationConfig, clipped_pixels, combine_weights, deconvolve_saturated,
                                    saturated_config, saturation_weight)

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from bench_robust import saturation_case, scores  # noqa: E402

RESP = GammaResponse(2.2)


def test_saturation_weight_marks_clipped_pixels_and_grows_them():
    img = np.full((40, 50, 3), 0.3, np.float32)
    img[10:14, 20:25, 1] = 1.0                       # one channel clipped is enough
    w = saturation_weight(img, SaturationConfig(grow_px=1, min_fraction=0.0))
    assert w.dtype == np.float32 and w.shape == (40, 50)
    assert np.all(w[9:15, 19:26] == 0) and w.sum() == 40 * 50 - 6 * 7
    w0 = saturation_weight(img, SaturationConfig(grow_px=0, min_fraction=0.0))
    assert np.array_equal(w0 == 0, clipped_pixels(img))
    assert saturation_weight(img, SaturationConfig(min_fraction=0.05)) is None     # 1 % clipped < 5 %
    assert saturation_weight(np.full((8, 8), 0.5, np.float32)) is None
    with pytest.raises(ValidationError, match="every pixel is clipped"):
        saturation_weight(np.ones((8, 8), np.float32))
    for bad in (dict(threshold=0.0), dict(threshold=1.5), dict(grow_px=-1), dict(min_fraction=1.0),
                dict(inner_iters=0)):
        with pytest.raises(ValidationError):
            SaturationConfig(**bad)


def test_combine_weights_and_saturated_config():
    a = np.array([[1, 0.5]], np.float32)
    assert combine_weights(None, None) is None
    assert np.array_equal(combine_weights(None, a), a)
    assert np.array_equal(combine_weights(a, a), a * a)
    assert saturated_config(DeconvConfig(), SaturationConfig(inner_iters=16)).inner_iters == 16
    assert saturated_config(DeconvConfig(inner_iters=20), SaturationConfig(inner_iters=16)).inner_iters == 20


def test_without_clipped_pixels_nothing_changes():
    truth, obs, obs_nc, k, hl = saturation_case("camera", 3, 96)
    dim = obs * 0.5
    assert saturation_weight(dim) is None
    assert np.array_equal(deconvolve_saturated(dim, k, noise_std=0.01), deconvolve(dim, k, noise_std=0.01))


def test_clipped_highlights_deblur_like_the_unclipped_scene():
    """A 128 px scene with point lights and windows above white, blurred 20–60 px, clipped:
    as data the clipped pixels cost ≥ 3 dB near the highlights (and a halo); excluded, the
    result is within 1 dB of the same scene observed without clipping and the halo ring's
    error no larger than the unclipped one's (×1.1)."""
    got = []
    for seed in (1, 4):
        truth, obs, obs_nc, k, hl = saturation_case("camera", seed, 128)
        assert (obs >= 0.98).mean() >= 0.02
        ref = scores(deconvolve(obs_nc, k, noise_std=0.01), truth, hl)
        plain = scores(deconvolve(obs, k, noise_std=0.01), truth, hl)
        sat = scores(deconvolve_saturated(obs, k, noise_std=0.01), truth, hl)
        got.append((ref, plain, sat))
        assert plain["near"] < ref["near"] - 3, got
        assert sat["near"] > ref["near"] - 1, got
        assert sat["halo"] < 1.1 * ref["halo"], got


def test_the_pipeline_excludes_clipped_pixels(small_session):
    """Overexposed frames (display ×1.8, a quarter of the pixels at 255): with the default
    ``saturation`` the clipped areas stay white and the result differs from treating them
    as data; a frame without clipping (display ×0.8) gives the identical result either way."""
    idx = 3
    base = dict(helpers=0, rectify="none")
    cal = small_session.truth.calibration
    scaled = lambda f, g: replace(f, image=np.clip(f.image.astype(np.float32) * g, 0, 255).astype(np.uint8))  # noqa: E731
    s = replace(small_session, frames=[scaled(f, 0.8) for f in small_session.frames])
    same = [deblur_frame(s, idx, PipelineConfig(**base, saturation=sat), calibration=cal).image
            for sat in (SaturationConfig(), None)]
    assert saturation_weight(RESP.to_linear(s.frames[idx].image)) is None
    assert np.array_equal(same[0], same[1])
    bright = [scaled(f, 1.8) for f in small_session.frames]
    sb = replace(small_session, frames=bright)
    clipped = np.all(bright[idx].image >= 251, axis=2)
    assert clipped.mean() > 0.05
    out = {name: deblur_frame(sb, idx, PipelineConfig(**base, saturation=sat), calibration=cal).image
           for name, sat in (("excluded", SaturationConfig()), ("data", None))}
    assert not np.array_equal(out["excluded"], out["data"])
    core = ~np.asarray(__import__("cv2").dilate(~clipped * np.uint8(1), np.ones((7, 7), np.uint8)), bool)
    assert core.sum() > 50
    assert out["excluded"][core].mean() >= out["data"][core].mean() - 1.0
    assert out["excluded"][core].mean() > 240


def test_flat_ringing_ratio_sees_ripples_on_flat_areas_only():
    from phonedeblur.ringing import flat_ringing_ratio

    rng = np.random.default_rng(0)
    h, w = 160, 192
    base = np.full((h, w), 0.5, np.float32)
    base[:, w // 2:] = 0.3
    base[40:120, 20:60] += 0.3 * np.sin(np.arange(40)[None, :] / 2.0)     # textured block
    noisy = np.clip(base + rng.normal(scale=0.01, size=base.shape), 0, 1).astype(np.float32)
    same = flat_ringing_ratio(noisy, noisy)
    assert same.ratio == pytest.approx(1.0) and same.n_patches > 0
    assert not same.flat_mask[40:120, 20:60].any()       # the textured block is not "flat"
    ripples = noisy + 0.03 * np.sin(np.arange(w)[None, :] * 1.3).astype(np.float32)
    assert flat_ringing_ratio(noisy, ripples).ratio > 2.0
    smoother = np.clip(base + rng.normal(scale=0.005, size=base.shape), 0, 1).astype(np.float32)
    assert flat_ringing_ratio(noisy, smoother).ratio < 0.7
    u8 = (noisy * 255).round().astype(np.uint8)
    assert flat_ringing_ratio(np.dstack([u8] * 3), np.dstack([u8] * 3)).ratio == pytest.approx(1.0)
    with pytest.raises(ValidationError):
        flat_ringing_ratio(noisy, noisy[:-1])
    with pytest.raises(ValidationError):
        flat_ringing_ratio(noisy[:40, :40], noisy[:40, :40])




def test_ringing_guard_takes_the_safe_estimate_on_flat_areas_and_keeps_recovered_detail():
    """Half textured, half flat; a 15 px motion blur: the guard gives the flat half to the
    more regularised estimate and keeps the sharper one on the texture, so the result rings
    less on the flat half than the estimate and is as close to the truth on the texture."""
    from phonedeblur.ringing import RingingGuardConfig, flat_ringing_ratio, ringing_guard
    from phonedeblur.tiles import TileGrid

    rng = np.random.default_rng(3)
    h, w = 96, 128
    truth, _, _, _, _ = saturation_case("camera", 5, 160)
    latent = np.full((h, w), 0.35, np.float32)
    latent[:, :w // 2] = np.clip(truth[:h, :w // 2], 0, 0.9)
    k = np.zeros((3, 15), np.float32)
    k[1, :] = 1 / 15
    import cv2
    blurred = cv2.filter2D(latent, -1, k[::-1, ::-1], borderType=cv2.BORDER_REFLECT)
    blurred = (blurred + rng.normal(scale=0.01, size=blurred.shape)).astype(np.float32)
    grid = TileGrid.uniform(h, w, 1, 1)
    sharp = deconvolve(blurred, k, DeconvConfig(lam=1500.0))     # the pipeline's λ = 15/σ
    safe = deconvolve(blurred, k, DeconvConfig(lam=375.0))       # lam_factor 0.25
    g = ringing_guard(sharp, safe, blurred, grid, [[k]], 0.01, RingingGuardConfig())
    flat, tex = (slice(16, h - 16), slice(w // 2 + 16, w - 16)), (slice(16, h - 16), slice(16, w // 2 - 16))
    assert g.safe_weight[flat].mean() > 0.8 > g.safe_weight[tex].mean(), (g.safe_weight[flat].mean(),
                                                                           g.safe_weight[tex].mean())
    assert np.std(g.image[flat]) < 0.9 * np.std(sharp[flat])
    err = lambda x: float(np.sqrt(np.mean((x[tex] - latent[tex]) ** 2)))      # noqa: E731
    assert err(g.image) <= err(sharp) * 1.05 and err(g.image) < err(safe)
    disp = lambda x: (np.clip(x, 0, 1) ** (1 / 2.2) * 255).round().astype(np.uint8)  # noqa: E731
    assert flat_ringing_ratio(disp(blurred), disp(g.image)).ratio < flat_ringing_ratio(disp(blurred), disp(sharp)).ratio
    with pytest.raises(ValidationError):
        ringing_guard(sharp, safe[:-1], blurred, grid, [[k]], 0.01)
    with pytest.raises(ValidationError):
        ringing_guard(sharp, safe, blurred, grid, [[k]], 0.0)
    for bad in (dict(lam_factor=1.0), dict(ramp=0.0), dict(window_px=-1.0)):
        with pytest.raises(ValidationError):
            RingingGuardConfig(**bad)


@pytest.mark.parametrize("interpolation", ["linear", "cubic"])
def test_warp_to_main_does_not_depend_on_opencv_thread_count(interpolation):
    """cv2.warpPerspective's output changed with cv2.setNumThreads (by 1–2 float32 ulps on most
    of these random homographies, enough for the batch runner's bit-exact check to fail after a
    long solve); warp_to_main's must not change at all."""
    import cv2
    from phonedeblur.align import warp_to_main
    rng = np.random.default_rng(0)
    old = cv2.getNumThreads()
    for _ in range(4):
        h, w = int(rng.integers(200, 500)), int(rng.integers(200, 700))
        img = cv2.GaussianBlur(rng.random((h, w, 3)).astype(np.float32), (0, 0), 1.0)
        H = np.eye(3) + np.array([[0.02, 0.02, 5], [0.02, 0.02, 5], [2e-5, 2e-5, 0]]) * rng.standard_normal((3, 3))
        mask = rng.random((h, w)) > 0.002
        outs = []
        try:
            for n in (1, 2, 3, 8):
                cv2.setNumThreads(n)
                outs.append(warp_to_main(img, H, (h, w), interpolation=interpolation, helper_mask=mask))
        finally:
            cv2.setNumThreads(old)
        for wp, v in outs[1:]:
            assert np.array_equal(wp, outs[0][0]) and np.array_equal(v, outs[0][1])
        # and it is the same warp as before (cv2.warpPerspective, to float rounding) ...
        w0, v0 = outs[0]
        flag = cv2.INTER_LINEAR if interpolation == "linear" else cv2.INTER_CUBIC
        ref_cv = cv2.warpPerspective(img, np.linalg.inv(H), (w, h), flags=flag | cv2.WARP_INVERSE_MAP)
        assert np.abs(w0 - ref_cv)[v0].max() < 1e-4
        if interpolation == "cubic":
            continue
        # ... which is helper(π(H⁻¹ x)): a bilinear reference at 200 valid pixels
        ys, xs = np.nonzero(v0)
        pick = rng.choice(len(xs), 200, replace=False)
        p = np.linalg.inv(H) @ np.stack([xs[pick], ys[pick], np.ones(200)])
        sx, sy = p[0] / p[2], p[1] / p[2]
        x0, y0 = np.floor(sx).astype(int), np.floor(sy).astype(int)
        fx, fy = (sx - x0)[:, None], (sy - y0)[:, None]
        x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
        ref = (1 - fy) * ((1 - fx) * img[y0, x0] + fx * img[y0, x1]) + fy * ((1 - fx) * img[y1, x0] + fx * img[y1, x1])
        assert np.abs(w0[ys[pick], xs[pick]] - ref).max() < 1e-2     # remap quantises positions to 1/32 px


def _jpeg_frame(sigma: float, quality: int, seed: int = 0):
    """A smooth blurred colour scene (linear) + white noise σ, γ 2.2, 8 bits, OpenCV JPEG (4:2:0)."""
    import cv2
    rng = np.random.default_rng(seed)
    base = cv2.GaussianBlur(rng.random((48, 64, 3)).astype(np.float32), (0, 0), 2.0)
    lin = cv2.resize(base, (256, 192), interpolation=cv2.INTER_CUBIC) * 0.6 + 0.15
    lin = lin + sigma * rng.standard_normal(lin.shape).astype(np.float32)
    ok, buf = cv2.imencode(".jpg", RESP.to_display_u8(lin)[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality])
    return RESP.to_linear(cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1])


def test_noise_level_survives_jpeg_where_the_fine_scale_estimate_reads_low():
    from phonedeblur.deconv.noise import estimate_noise_level, estimate_noise_std
    for sigma in (0.006, 0.012):
        for q in (92, 98):
            img = _jpeg_frame(sigma, q, seed=int(sigma * 1000) + q)
            fine, level = estimate_noise_std(img) / sigma, estimate_noise_level(img) / sigma
            assert 0.7 < level < 1.5, (sigma, q, level)
            if q == 92:
                assert fine < 0.75 and level > fine + 0.25, (sigma, q, fine, level)
    # lossless white noise: both read it (luma-normalised, so per-channel units)
    rng = np.random.default_rng(5)
    noise = 0.5 + 0.01 * rng.standard_normal((200, 240, 3))
    assert estimate_noise_level(noise) == pytest.approx(0.01, rel=0.1)
    assert estimate_noise_level(noise[..., 1]) == pytest.approx(0.01, rel=0.1)
    with pytest.raises(ValidationError, match="too small"):
        estimate_noise_level(np.zeros((12, 40)))
    with pytest.raises(ValidationError):
        estimate_noise_level(np.zeros((40, 40, 4)))


def test_lambda_rules_are_what_the_pipeline_solves_with(small_session):
    """'measured': deconv.lam = LAMBDA_COEF / max(σ_c, floor); 'auto' (default): the JPEG-quality
    rule capped at LAMBDA_COEF / floor (a floor above every estimate makes both that constant)."""
    from phonedeblur.deconv.noise import LAMBDA_COEF, estimate_noise_level
    assert PipelineConfig().lambda_per_noise == "auto"
    idx = 3
    cal = small_session.truth.calibration
    lin = RESP.to_linear(small_session.frames[idx].image)
    base = dict(helpers=0, rectify="none")
    lam = LAMBDA_COEF / max(estimate_noise_level(lin), 0.008)
    a = deblur_frame(small_session, idx, PipelineConfig(**base, lambda_per_noise="measured"), calibration=cal).image
    b = deblur_frame(small_session, idx, PipelineConfig(**base, deconv=replace(DeconvConfig(), lam=lam)),
                     calibration=cal).image
    assert np.array_equal(a, b)
    c = deblur_frame(small_session, idx, PipelineConfig(**base, lambda_noise_floor=0.5), calibration=cal).image
    d = deblur_frame(small_session, idx, PipelineConfig(**base, deconv=replace(DeconvConfig(), lam=LAMBDA_COEF / 0.5)),
                     calibration=cal).image
    assert np.array_equal(c, d) and not np.array_equal(a, c)
    for bad in (dict(lambda_noise_floor=0.0), dict(lambda_noise_floor=float("nan")), dict(lambda_per_noise="guess"),
                dict(lambda_per_noise=True)):
        with pytest.raises(ValidationError):
            PipelineConfig(**bad)


# --------------------------------------------------------------------------- calibration refinement (item 1)
@pytest.fixture(scope="module")
def strong_burst():
    """A strong-blur burst (``bench_multi.strong_session`` k=1: chelsea, 49 px of blur at 300 px),
    at 240×180, with its true calibration and the pipeline's helpers."""
    from bench_multi import strong_session

    from phonedeblur.motion import orientation_track
    from phonedeblur.pipeline import choose_helpers
    s, _ = strong_session(1, 240, 180)
    idx = len(s.frames) // 2
    true = s.truth.calibration
    track = orientation_track(s.gyro, true, s.device.R_cam_imu)
    return s, idx, true, choose_helpers(s, idx, 4, track, true)


def _refine(burst, cal, config=None):
    from phonedeblur.motion import orientation_track
    from phonedeblur.refine import RefineConfig, refine_calibration
    s, idx, _, helpers = burst
    track = orientation_track(s.gyro, cal, s.device.R_cam_imu)
    return refine_calibration(s, idx, helpers, track, cal, config or RefineConfig())


def test_refinement_brings_a_wrong_focal_back(strong_burst):
    s, idx, true, _ = strong_burst
    r = _refine(strong_burst, replace(true, focal_px=true.focal_px * 1.05))
    assert r.accepted, r.reason
    assert r.n_patches >= 6 and r.n_frames >= 3
    err = r.calibration.focal_px / true.focal_px - 1
    assert abs(err) < 0.015, r.summary()                        # 5 % off → within 1.5 %
    assert r.moved["focal_pct"] == pytest.approx(100 * (r.calibration.focal_px / (true.focal_px * 1.05) - 1))
    assert r.residual_refined < r.residual_initial
    assert r.initial.focal_px == pytest.approx(true.focal_px * 1.05)


def test_refinement_leaves_the_true_calibration_alone(strong_burst):
    s, idx, true, _ = strong_burst
    r = _refine(strong_burst, true)
    c = r.calibration
    assert abs(c.focal_px / true.focal_px - 1) < 0.005 and abs(c.td_ns - true.td_ns) < 5e5 and \
        abs(c.readout_ns - true.readout_ns) < 5e5, r.summary()


def test_refinement_that_ends_at_the_edge_of_its_box_is_not_used(strong_burst):
    """5 % off in focal with a prior box of ±1.5 % (σ 0.5 %): the search runs into the box's
    edge, where the images do not bound it, and the initial calibration is kept."""
    from phonedeblur.refine import RefineConfig
    s, idx, true, _ = strong_burst
    wrong = replace(true, focal_px=true.focal_px * 1.05)
    r = _refine(strong_burst, wrong, RefineConfig(sigma_focal=0.005))
    assert not r.accepted and r.calibration is wrong and "edge of its box" in r.reason and "focal" in r.reason, r.reason
    assert r.moved["focal_pct"] == pytest.approx(-1.5, abs=0.05)


def test_refinement_without_neighbours_or_patches_changes_nothing(strong_burst):
    from phonedeblur.motion import orientation_track
    from phonedeblur.refine import RefineConfig, refine_calibration
    s, idx, true, helpers = strong_burst
    track = orientation_track(s.gyro, true, s.device.R_cam_imu)
    r = refine_calibration(s, idx, [], track, true)
    assert not r.accepted and r.calibration is true and "nothing to compare" in r.reason
    r = _refine(strong_burst, true, RefineConfig(min_patches=1000))
    assert not r.accepted and r.calibration is true and "min_patches" in r.reason
    for bad in (dict(max_side_px=8), dict(max_patches=0), dict(patch_px=4), dict(sigma_td_ms=0.0), dict(helpers=0),
                dict(max_clipped=2.0), dict(max_frequency=-1.0)):
        with pytest.raises(ValidationError):
            RefineConfig(**bad)


def test_the_pipeline_deblurs_with_the_refined_calibration(strong_burst):
    from phonedeblur.refine import RefineConfig
    s, idx, true, _ = strong_burst
    wrong = replace(true, focal_px=true.focal_px * 1.05)
    cfg = PipelineConfig(helpers=2, refine=RefineConfig())
    out = deblur_frame(s, idx, cfg, calibration=wrong, R_cam_imu=s.device.R_cam_imu)
    assert out.refinement is not None and out.refinement.accepted
    assert out.calibration is out.refinement.calibration and out.calibration.focal_px != wrong.focal_px
    assert "refine" in out.timings_s
    assert deblur_frame(s, idx, PipelineConfig(helpers=0, refine=RefineConfig()), calibration=wrong,
                        R_cam_imu=s.device.R_cam_imu).refinement is None      # no helper: nothing to compare


# --------------------------------------------------------------------------- λ by cross-validation (item 3)
def _cv_problem(seed=3, size=96, sigma=0.02):
    """A grey scene blurred by three different motion kernels with independent noise: the main
    observation and two helpers (already in the main frame's geometry), on a 1×1 grid."""
    from bench_deconv import blur_valid, motion_kernel

    from phonedeblur.deconv.tiled import HelperObservation
    from phonedeblur.simulate import make_canvas
    from phonedeblur.tiles import TileGrid
    rng = np.random.default_rng(seed)
    ks = [motion_kernel(int(n), rng) for n in (15, 11, 13)]
    r = max(k.shape[0] for k in ks) // 2
    big = make_canvas("camera", size + 2 * r, size + 2 * r, RESP).mean(axis=2)
    truth = big[r:r + size, r:r + size]
    obs = []
    for k in ks:
        c = (r - k.shape[0] // 2)
        b = blur_valid(big[c:c + size + k.shape[0] - 1, c:c + size + k.shape[0] - 1], k)
        obs.append((b + rng.normal(scale=sigma, size=b.shape)).astype(np.float32))
    grid = TileGrid(size, size, np.array([0, size]), np.array([0, size]))
    helpers = [HelperObservation(image=o, mask=None, kernels=[[k]], weight=np.ones((1, 1))) for o, k in zip(obs[1:], ks[1:])]
    return truth, obs[0], grid, [[ks[0]]], helpers


def test_cross_validated_lambda_recovers_from_a_rule_that_trusts_the_data_too_much():
    """With λ 8× too large for the noise (as the rule gives denoised video frames), the helpers'
    held-out error picks a smaller λ and the estimate gains ≥ 1 dB over the rule's, within
    0.5 dB of the grid's best against the truth (measured on seeds 3, 5, 7: the best of the
    grid each time, +6.7 to +7.6 dB)."""
    from phonedeblur.deconv import deconvolve_tiles
    from phonedeblur.lambda_select import LambdaSelectConfig, cross_validated_lambda
    from phonedeblur.metrics import psnr
    truth, main, grid, kern, helpers = _cv_problem()

    def solve(lam):
        return deconvolve_tiles(main, grid, kern, replace(DeconvConfig(), lam=lam), noise_std=0.02)

    lam_rule, cfg = 8 * 15 / 0.02, LambdaSelectConfig()
    ch = cross_validated_lambda(solve, lam_rule, grid, helpers, cfg)
    p = {f: psnr(np.clip(solve(lam_rule * f), 0, 1), np.clip(truth, 0, 1), border_px=8) for f in cfg.factors}
    assert ch.factor < 1 and ch.lam == pytest.approx(ch.factor * lam_rule) and ch.helpers == 2
    assert ch.factor == pytest.approx(ch.minimum * 2 ** cfg.shift_octaves) and not ch.at_edge
    p_chosen = psnr(np.clip(ch.estimate, 0, 1), np.clip(truth, 0, 1), border_px=8)
    assert p_chosen >= p[1.0] + 1.0, (ch.summary(), p)
    assert p_chosen >= max(p.values()) - 0.5, (ch.summary(), p)
    assert np.array_equal(ch.estimate, solve(ch.lam))
    assert ch.scores[ch.factors.index(1.0)] == pytest.approx(1.0)
    assert ch.scores[ch.factors.index(ch.minimum)] == min(ch.scores)
    # the walk scored the rule's factor and went down only while the score fell
    assert ch.factors[-1] <= 2.0 and ch.factors.index(ch.minimum) in (0, 1), ch.summary()
    # the other way: λ 8× too small (over-smoothed) → up the grid to its largest factor, then
    # one octave beyond it (extend=1), where the score still falls: at the edge, and said so
    up = cross_validated_lambda(solve, 15 / 0.02 / 8, grid, helpers, cfg)
    assert up.factors == (0.5, 1.0, 2.0, 4.0) and up.minimum == 4.0 and up.at_edge and not up.fallback, up.summary()
    # ... or, asked to keep the rule where the score does not bound λ, the rule's own estimate
    kept = cross_validated_lambda(solve, 15 / 0.02 / 8, grid, helpers, replace(cfg, at_edge="rule"))
    assert kept.fallback and kept.factor == 1.0 and np.array_equal(kept.estimate, solve(15 / 0.02 / 8))
    assert kept.scores == up.scores
    # without the step and the extension: the grid's own minimum, its estimate reused
    flat = cross_validated_lambda(solve, 15 / 0.02 / 8, grid, helpers, LambdaSelectConfig(extend=0, shift_octaves=0))
    assert flat.factors == (0.5, 1.0, 2.0) and flat.factor == flat.minimum == 2.0 and flat.at_edge


def test_cross_validated_lambda_refuses_bad_settings_and_empty_helpers():
    from phonedeblur.deconv import deconvolve_tiles
    from phonedeblur.lambda_select import LambdaSelectConfig, cross_validated_lambda
    for bad in ((1.0,), (1.0, 1.0), (0.5, -1.0), (0.5, float("nan"))):
        with pytest.raises(ValidationError):
            LambdaSelectConfig(factors=bad)
    for bad in (dict(extend=-1), dict(extend=1.5), dict(shift_octaves=float("inf")), dict(at_edge="clip")):
        with pytest.raises(ValidationError):
            LambdaSelectConfig(**bad)
    _, main, grid, kern, helpers = _cv_problem(size=48)

    def solve(lam):
        return deconvolve_tiles(main, grid, kern, replace(DeconvConfig(), lam=lam), noise_std=0.02)

    empty = [replace(h, mask=np.zeros(main.shape, np.float32)) for h in helpers]
    with pytest.raises(ValidationError, match="helper"):
        cross_validated_lambda(solve, 500.0, grid, empty)
    with pytest.raises(ValidationError, match="lam_rule"):
        cross_validated_lambda(solve, 0.0, grid, helpers)


def test_the_pipeline_solves_with_the_cross_validated_lambda(small_session):
    """``lambda_select``: the single-frame result is the main frame solved with the chosen λ
    (bit for bit the pipeline with that λ fixed), the choice is recorded, and the multi-frame
    solve runs with it."""
    from phonedeblur.lambda_select import LambdaSelectConfig
    idx, cal = 3, small_session.truth.calibration
    base = dict(rectify="none")
    r = deblur_frame(small_session, idx, PipelineConfig(**base, helpers=2,
                                                        lambda_select=LambdaSelectConfig(factors=(0.25, 1.0))),
                     calibration=cal)
    ch = r.lambda_choice
    assert ch is not None and ch.helpers >= 1 and ch.minimum in ch.factors and len(ch.scores) == len(ch.factors) >= 2
    assert ch.factor == pytest.approx(ch.minimum * 2 ** 0.5)
    fixed = deblur_frame(small_session, idx, PipelineConfig(**base, helpers=0, deconv=replace(DeconvConfig(), lam=ch.lam)),
                         calibration=cal)
    assert np.array_equal(r.single_image, fixed.single_image)
    assert deblur_frame(small_session, idx, PipelineConfig(**base, helpers=2), calibration=cal).lambda_choice is None
