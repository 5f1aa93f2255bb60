"""The joint multi-frame solve: the helpers' own observations and kernels as data terms ([CJLS09])."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.signal import fftconvolve

from phonedeblur.deconv import DeconvConfig, deconvolve, deconvolve_tiles
from phonedeblur.deconv.noise import default_lambda
from phonedeblur.deconv.solver import deconvolve_with_target
from phonedeblur.deconv.spectral import check_kernel
from phonedeblur.deconv.tiled import HelperObservation
from phonedeblur.errors import ValidationError
from phonedeblur.response import GammaResponse
from phonedeblur.simulate import make_canvas
from phonedeblur.tiles import TileGrid

SIGMA = 0.01


def _line(n, angle):
    k = np.zeros((n, n), np.float32)
    c = n // 2
    for t in np.linspace(-c, c, 4 * n):
        k[int(round(c + t * np.sin(angle))), int(round(c + t * np.cos(angle)))] += 1
    return k / k.sum()


def _case(shape=(96, 120), seed=0):
    rng = np.random.default_rng(seed)
    truth = make_canvas("camera", shape[1], shape[0], GammaResponse(2.2)).mean(axis=2).astype(np.float32)
    kernels = [_line(15, 0.3), _line(21, 1.7), _line(9, 2.5)]     # main, a blurrier and a sharper helper
    obs = [(fftconvolve(truth, k, mode="same") + rng.normal(0, SIGMA, shape)).astype(np.float32) for k in kernels]
    return truth, obs, kernels


def _psnr(x, truth, b=16):
    sl = (slice(b, x.shape[0] - b), slice(b, x.shape[1] - b))
    d = np.clip(x, 0, 1)[sl] - truth[sl]
    return float(10 * np.log10(1 / np.mean(d * d)))


def test_a_blurrier_helper_adds_information_in_the_joint_solve():
    """Each helper alone raises the PSNR by more than 2 dB, the blurrier one included, and both
    together more than either; the penalty towards the deblurred helpers gains less."""
    truth, (b0, b1, b2), (k0, k1, k2) = _case()
    lam = default_lambda(SIGMA)
    cfg = DeconvConfig()
    single = deconvolve_with_target(b0, check_kernel(k0, "t"), cfg, lam)
    p_single = _psnr(single, truth)
    t1, t2 = (b1, None, check_kernel(k1, "t"), lam), (b2, None, check_kernel(k2, "t"), lam)
    p1 = _psnr(deconvolve_with_target(b0, check_kernel(k0, "t"), cfg, lam, observations=[t1], main_estimate=single),
               truth)
    p2 = _psnr(deconvolve_with_target(b0, check_kernel(k0, "t"), cfg, lam, observations=[t2], main_estimate=single),
               truth)
    p12 = _psnr(deconvolve_with_target(b0, check_kernel(k0, "t"), cfg, lam, observations=[t1, t2],
                                       main_estimate=single), truth)
    assert p1 > p_single + 2 and p2 > p_single + 2, (p_single, p1, p2)
    assert p12 > max(p1, p2) + 0.5, (p1, p2, p12)
    helpers = [deconvolve(b1, k1, noise_std=SIGMA), deconvolve(b2, k2, noise_std=SIGMA)]
    penalty = _psnr(deconvolve(b0, k0, helpers=helpers, noise_std=SIGMA), truth)
    assert p12 > penalty + 1, (penalty, p12)


def test_a_helper_masked_out_where_it_has_no_data_does_not_pull_there():
    truth, (b0, b1, _), (k0, k1, _) = _case()
    lam = default_lambda(SIGMA)
    cfg = DeconvConfig()
    k0c, k1c = check_kernel(k0, "t"), check_kernel(k1, "t")
    single = deconvolve_with_target(b0, k0c, cfg, lam)
    m = np.ones(b1.shape, np.float32)
    m[:, :60] = 0
    bad = b1 * m                                      # no data (zeros) on the left half
    masked = deconvolve_with_target(b0, k0c, cfg, lam, observations=[(bad, m, k1c, lam)], main_estimate=single)
    unmasked = deconvolve_with_target(b0, k0c, cfg, lam, observations=[(bad, None, k1c, lam)], main_estimate=single)
    left, right = (slice(16, -16), slice(16, 40)), (slice(16, -16), slice(80, 104))
    p = lambda x, sl: float(10 * np.log10(1 / np.mean((np.clip(x[sl], 0, 1) - truth[sl]) ** 2)))  # noqa: E731
    assert p(masked, left) > p(unmasked, left) + 5
    assert p(masked, left) > p(single, left) - 0.3         # nothing pulls where the helper has no data
    assert p(masked, right) > p(single, right) + 1.5       # and it helps where it has


def test_tiles_with_zero_weight_observations_are_the_single_frame_solve_bit_for_bit():
    truth, (b0, b1, _), (k0, k1, _) = _case()
    grid = TileGrid.uniform(b0.shape[0], b0.shape[1], 2, 2, overlap_px=8)
    ks = [[k0, k0], [k0, k0]]
    single = deconvolve_tiles(b0, grid, ks, noise_std=SIGMA)
    off = HelperObservation(image=b1, mask=None, kernels=[[k1, k1], [k1, k1]], weight=np.zeros((2, 2)))
    same = deconvolve_tiles(b0, grid, ks, noise_std=SIGMA, main_estimate=single, observations=[off])
    assert np.array_equal(same, single)
    on = HelperObservation(image=b1, mask=None, kernels=[[k1, k1], [k1, k1]], weight=np.ones((2, 2)))
    joint = deconvolve_tiles(b0, grid, ks, noise_std=SIGMA, main_estimate=single, observations=[on])
    assert _psnr(joint, truth) > _psnr(single, truth) + 2
    # one tile on, the others off: that tile gains, the far corner stays the single-frame result
    part = HelperObservation(image=b1, mask=None, kernels=[[k1, k1], [k1, k1]], weight=np.array([[1.0, 0], [0, 0]]))
    one = deconvolve_tiles(b0, grid, ks, noise_std=SIGMA, main_estimate=single, observations=[part])
    corner = (slice(16, 40), slice(16, 50))
    far = (slice(72, 96), slice(90, 120))
    assert _psnr(one[corner], truth[corner], 0) > _psnr(single[corner], truth[corner], 0) + 1
    assert np.allclose(one[far], single[far], atol=1e-6)


def test_observations_are_checked():
    _, (b0, b1, _), (k0, k1, _) = _case((48, 64))
    grid = TileGrid.uniform(48, 64, 2, 2, overlap_px=8)
    ks = [[k0, k0], [k0, k0]]
    with pytest.raises(ValidationError, match="observations\\[0\\] image"):
        deconvolve_tiles(b0, grid, ks, noise_std=SIGMA,
                         observations=[HelperObservation(b1[:40], None, ks, np.ones((2, 2)))])
    with pytest.raises(ValidationError, match="tile grid"):
        deconvolve_tiles(b0, grid, ks, noise_std=SIGMA,
                         observations=[HelperObservation(b1, None, [[k1]], np.ones((2, 2)))])


def test_pipeline_joint_mode_beats_the_single_frame_with_the_true_calibration():
    from dataclasses import replace

    from phonedeblur.metrics import psnr
    from phonedeblur.pipeline import PipelineConfig, deblur_frame
    from phonedeblur.simulate import ShakeConfig, SimConfig, simulate_session

    cfg = replace(SimConfig(), width=240, height=180, focal_px=233.0, n_frames=3, latent_frames=0, fps=10.0,
                  exposure_ns=80_000_000, readout_ns=15_000_000, noise_std=0.01, shake=ShakeConfig(shake_scale=3.0))
    s = simulate_session("astronaut", cfg, rng=3)[0]
    cal, R = s.truth.calibration, s.device.R_cam_imu
    r = deblur_frame(s, 1, PipelineConfig(multi_frame="joint"), calibration=cal, R_cam_imu=R)
    ref = s.truth.latent[s.frames[1].sequence]
    p_single, p_joint = psnr(r.single_image, ref), psnr(r.image, ref)
    assert p_joint > p_single + 0.5, (p_single, p_joint)
    assert len(r.helpers) == 2 and all(0 < h.weight_mean <= 1 for h in r.helpers), r.helpers
    assert "multiframe" in r.timings_s and "helper_check" not in r.timings_s
    # "select": both solves; with a tolerance nothing exceeds it is the joint solve bit for bit
    from phonedeblur.guard import SelectConfig

    every = deblur_frame(s, 1, PipelineConfig(multi_frame="select", select=SelectConfig(tolerance=1e9)),
                         calibration=cal, R_cam_imu=R)
    assert np.array_equal(every.image, r.image) and every.joint_fraction == 1.0
    sel = deblur_frame(s, 1, PipelineConfig(multi_frame="select"), calibration=cal, R_cam_imu=R)
    assert 0 <= sel.joint_fraction <= 1 and "select" in sel.timings_s and "helper_check" in sel.timings_s
    assert psnr(sel.image, ref) > p_single + 0.5, (p_single, psnr(sel.image, ref))
    assert all(np.isfinite(h.joint_consistency) and np.isfinite(h.consistency) for h in sel.helpers), sel.helpers
    with pytest.raises(ValidationError, match="multi_frame"):
        PipelineConfig(multi_frame="blend")


def test_a_helper_blurred_beyond_the_kernel_limit_is_left_out_not_fatal():
    """A helper whose kernels would exceed max_kernel_px (strong-blur session k161's frame 1:
    449 px) used to abort the whole frame; it is left out and recorded, the main frame deblurred."""
    from dataclasses import replace

    from phonedeblur.kernels import KernelConfig, frame_kernels
    from phonedeblur.pipeline import PipelineConfig, deblur_frame
    from phonedeblur.simulate import ShakeConfig, SimConfig, simulate_session

    cfg = replace(SimConfig(), width=240, height=180, focal_px=233.0, n_frames=3, latent_frames=0, fps=10.0,
                  exposure_ns=80_000_000, readout_ns=15_000_000, noise_std=0.01, shake=ShakeConfig(shake_scale=3.0))
    s = simulate_session("astronaut", cfg, rng=3)[0]
    cal, R = s.truth.calibration, s.device.R_cam_imu
    from phonedeblur.motion import orientation_track

    track = orientation_track(s.gyro, cal, R)
    K = s.camera_for(cal).K
    side = [max(max(k.shape) for row in frame_kernels(track, f, cal, K).kernels for k in row) for f in s.frames]
    limit = side[1] + 2                                   # the main frame's kernels fit
    assert max(side[0], side[2]) > limit, side            # a helper's do not (this session, seed 3)
    r = deblur_frame(s, 1, PipelineConfig(kernels=replace(KernelConfig(), max_kernel_px=limit)),
                     calibration=cal, R_cam_imu=R)
    skipped = [h for h in r.helpers if h.method == "skipped"]
    assert skipped and all("max_kernel_px" in h.reason and h.weight_mean == 0 for h in skipped)
    assert r.image.shape == r.single_image.shape


def test_gyro_aligned_helpers_carry_the_gyro_sigma_and_a_noisy_gyro_weighs_them_less():
    from dataclasses import replace

    from phonedeblur.pipeline import PipelineConfig, deblur_frame
    from phonedeblur.simulate import ShakeConfig, SimConfig, simulate_session

    out = {}
    for noise in (0.002, 0.2):
        cfg = replace(SimConfig(), width=160, height=120, focal_px=155.0, n_frames=3, latent_frames=0, fps=10.0,
                      exposure_ns=60_000_000, readout_ns=10_000_000, noise_std=0.01, gyro_noise_rad_s=noise,
                      shake=ShakeConfig(shake_scale=2.0))
        s = simulate_session("astronaut", cfg, rng=4)[0]
        r = deblur_frame(s, 1, PipelineConfig(align_mode="gyro", multi_frame="penalty", helper_check=None),
                         calibration=s.truth.calibration, R_cam_imu=s.device.R_cam_imu)
        assert len(r.helpers) == 2 and all(h.method == "gyro" for h in r.helpers), r.helpers
        out[noise] = r.helpers
    # σ from the measured noise over the 100-ms gaps: ~0.01 px at 0.002 rad/s, 100x at 0.2
    lo, hi = ([h.align_sigma_px for h in out[n]] for n in (0.002, 0.2))
    assert all(0.001 < x < 0.1 for x in lo), lo
    assert all(50 < b / a < 200 for a, b in zip(lo, hi)), (lo, hi)
    # the weight takes alignment_confidence(σ): a σ of pixels costs most of it
    assert all(b.weight_mean < 0.5 * a.weight_mean for a, b in zip(out[0.002], out[0.2])), out
