"""Consistency guard and re-blurring: the multi-frame result must explain the main observation."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy import signal

from phonedeblur import guard as G
from phonedeblur.errors import ValidationError
from phonedeblur.reblur import convolve, reblur
from phonedeblur.tiles import TileGrid

RNG = np.random.default_rng(4)


def _latent(h=120, w=160):
    import cv2

    img = cv2.GaussianBlur(RNG.random((h, w)).astype(np.float32), (0, 0), 2.0)
    return (img - img.min()) / (img.max() - img.min()) * 0.8 + 0.1


def _line_kernel(n=9, angle=0.3):
    k = np.zeros((n, n), np.float32)
    c = n // 2
    for t in np.linspace(-c, c, 4 * n):
        k[int(round(c + t * np.sin(angle))), int(round(c + t * np.cos(angle)))] += 1
    return k / k.sum()


def test_convolve_is_a_true_convolution():
    L = _latent()
    k = np.zeros((5, 5), np.float32)
    k[2, 4] = 1.0                     # latent point seen 2 px to the right
    out = convolve(L, k)
    assert np.allclose(out[:, 4:], L[:, 2:-2], atol=1e-6)
    k = _line_kernel()
    ref = signal.convolve2d(L, k, mode="same")
    assert np.allclose(convolve(L, k)[8:-8, 8:-8], ref[8:-8, 8:-8], atol=1e-5)


def test_reblur_per_tile_and_blended_without_seams():
    L = _latent()
    grid = TileGrid.uniform(120, 160, 2, 2, overlap_px=8)
    k1, k2 = _line_kernel(9, 0.0), _line_kernel(9, 1.2)
    out = reblur(L, grid, [[k1, k1], [k2, k2]])
    assert np.allclose(out[10:40, 10:60], convolve(L, k1)[10:40, 10:60], atol=1e-5)
    assert np.allclose(out[80:110, 10:60], convolve(L, k2)[80:110, 10:60], atol=1e-5)
    with pytest.raises(ValidationError):
        reblur(L, grid, [[k1]])


def _problem(noise=0.005):
    L = _latent()
    grid = TileGrid.uniform(120, 160, 1, 1)
    k = _line_kernel(11, 0.4)
    B = convolve(L, k) + noise * RNG.standard_normal(L.shape).astype(np.float32)
    return L, B, grid, [[k]]


def test_residual_energy_of_the_truth_is_the_noise_variance():
    L, B, grid, ks = _problem(0.01)
    e = G.residual_energy(L, B, grid, ks)
    assert np.median(e[20:-20, 20:-20]) == pytest.approx(1e-4, rel=0.15)


def test_guard_keeps_a_consistent_result_and_falls_back_on_a_ghost():
    L, B, grid, ks = _problem(0.005)
    single = L + 0.01 * RNG.standard_normal(L.shape).astype(np.float32)   # a noisy but consistent estimate
    kept = G.guard(L, single, B, grid, ks, 0.005)
    assert kept.fallback_fraction < 0.02                  # the truth explains B as well: kept
    ghost = L.copy()
    ghost[40:80, 60:100] += 0.5 * (np.roll(L, 7, axis=1)[40:80, 60:100] - L[40:80, 60:100]) + 0.1
    g = G.guard(ghost, single, B, grid, ks, 0.005, G.GuardConfig(window_px=6.0))
    assert g.fallback[60, 80] > 0.9                     # the ghost region goes back to single
    assert g.fallback[10, 10] < 0.05 and g.fallback[110, 150] < 0.05   # far from it, multi stays
    assert np.abs(g.image[60, 80] - single[60, 80]) < np.abs(ghost[60, 80] - single[60, 80]) * 0.15
    # smooth blend: the fallback weight changes by little between neighbouring pixels (no seams)
    assert np.abs(np.diff(g.fallback, axis=1)).max() < 0.1
    assert np.abs(np.diff(g.fallback, axis=0)).max() < 0.1


def test_guard_colour_and_validation():
    L, B, grid, ks = _problem()
    L3, B3 = np.repeat(L[..., None], 3, 2), np.repeat(B[..., None], 3, 2)
    g = G.guard(L3, L3, B3, grid, ks, 0.005)
    assert g.image.shape == L3.shape and g.fallback_fraction == pytest.approx(0.0, abs=1e-6)
    with pytest.raises(ValidationError):
        G.guard(L, L3, B, grid, ks, 0.005)
    with pytest.raises(ValidationError):
        G.guard(L, L, B, grid, ks, 0.0)
    with pytest.raises(ValidationError):
        G.GuardConfig(window_px=0)


def test_helper_consistency_tells_a_correct_helper_from_a_wrong_one_per_tile():
    L, B, _, ks = _problem(0.005)
    grid = TileGrid.uniform(120, 160, 1, 2, overlap_px=8)
    kk = [[ks[0][0], ks[0][0]]]
    single = L + 0.01 * RNG.standard_normal(L.shape).astype(np.float32)
    valid = np.ones(L.shape, bool)
    rho, rho_f = G.helper_consistency(L, valid, single, B, grid, kk)
    assert rho.shape == (1, 2) and np.all(rho < 1.2) and rho_f < 1.2      # the truth: as good as single
    wrong = np.roll(L, 5, axis=1)                                          # misregistered by 5 px
    rho_w, rho_wf = G.helper_consistency(wrong, valid, single, B, grid, kk)
    assert np.all(rho_w > 3) and rho_wf > 3
    # wrong only on the right half: only the right tile is judged wrong
    half = L.copy()
    half[:, 90:] = wrong[:, 90:]
    small = G.HelperCheckConfig(window_px=3.0)                          # little spill across the seam
    rho_h, _ = G.helper_consistency(half, valid, single, B, grid, kk, small)
    assert rho_h[0, 0] < 1.5 < 3 < rho_h[0, 1]
    # the wrong half not valid: it does not count; that tile takes the whole-frame value
    v = np.zeros(L.shape, bool)
    v[:, :70] = True
    rho_v, rho_vf = G.helper_consistency(half, v, single, B, grid, kk, small)
    assert rho_v[0, 0] < 1.5 and rho_v[0, 1] == pytest.approx(rho_vf)
    with pytest.raises(ValidationError):
        G.helper_consistency(L[:, :100], valid, single, B, grid, kk)
    with pytest.raises(ValidationError):
        G.HelperCheckConfig(scale=0)


def test_consistency_factor_and_the_main_frames_share():
    q = G.consistency_factor(np.array([0.5, 1.0, 4.0, 7.0, 100.0]), scale=3.0)
    assert q[0] == 1.0 and q[1] == 1.0 and q[2] == pytest.approx(0.5) and q[3] == pytest.approx(0.2)
    assert np.all(np.diff(q) <= 0) and q[4] < 1e-3
    b0 = np.array([[40.0, 40.0]])
    # two consistent helpers as sharp as the main frame: they carry the full weight
    mus, mu0 = G.helper_weights([1 / b0, 1 / b0], b0)
    assert mu0 is None and np.allclose(mus[0], 1 / 40)
    # one helper, twice as blurred, half consistent: it gets a quarter of the penalty
    mus, mu0 = G.helper_weights([np.array([[0.5 / 80, 0.0]])], b0)
    share = mus[0] / (mus[0] + mu0)
    assert share[0, 0] == pytest.approx(0.25) and share[0, 1] == 0.0
    _, none = G.helper_weights([np.array([[0.0, 0.0]])], b0, main_share=False)
    assert none is None
    with pytest.raises(ValidationError):
        G.helper_weights([np.array([[-1.0, 0.0]])], b0)


def test_poor_helpers_pull_less_with_the_main_share():
    """A helper that is consistently wrong: normalised weights pull the result to it, the
    main frame's share keeps the single-frame result."""
    from phonedeblur.deconv import DeconvConfig, deconvolve_tiles

    L, B, grid, ks = _problem(0.005)
    cfg = DeconvConfig(lam=800.0)
    single = deconvolve_tiles(B, grid, ks, cfg)
    wrong = np.roll(L, 4, axis=1) * 0.8 + 0.1
    valid = np.ones(L.shape, bool)
    rho, _ = G.helper_consistency(wrong, valid, single, B, grid, ks)
    b0 = np.array([[1 / float(np.sum(ks[0][0] ** 2))]])
    mu = G.consistency_factor(rho) / b0                  # as blurred as the main frame
    mus, mu0 = G.helper_weights([mu], b0)
    assert mu0 is not None
    plain = deconvolve_tiles(B, grid, ks, cfg, helpers=[wrong], helper_weights=[mu], main_estimate=single)
    shared = deconvolve_tiles(B, grid, ks, cfg, helpers=[wrong, single], helper_weights=[mus[0], mu0],
                              main_estimate=single)
    err = lambda x: float(np.mean((x[15:-15, 15:-15] - L[15:-15, 15:-15]) ** 2))  # noqa: E731
    assert err(shared) < 0.7 * err(plain)
    assert err(shared) < 1.2 * err(single)


def test_helper_consistency_floors_the_single_frame_residual_at_the_noise_variance():
    """Little blur: the single-frame result is almost the observation and fits it more
    closely than the noise; a helper with its own noise is then judged against σ², not 0."""
    L = _latent()
    grid = TileGrid.uniform(120, 160, 1, 1)
    k = np.zeros((3, 3), np.float32)
    k[1, 1] = 1.0
    sigma = 0.01
    B = L + sigma * RNG.standard_normal(L.shape).astype(np.float32)
    helper = L + sigma * RNG.standard_normal(L.shape).astype(np.float32)   # independent noise
    valid = np.ones(L.shape, bool)
    rho_raw, _ = G.helper_consistency(helper, valid, B, B, grid, [[k]])
    rho, rho_f = G.helper_consistency(helper, valid, B, B, grid, [[k]], noise_std=sigma)
    assert rho_raw[0, 0] > 1e6                       # the single frame's residual is 0: no scale
    assert rho[0, 0] == pytest.approx(2.0, rel=0.15) and rho_f == pytest.approx(2.0, rel=0.15)


def test_select_joint_keeps_a_consistent_joint_solve_and_takes_the_penalty_where_it_fails():
    """The joint solve is kept where it explains the main observation about as well as the
    single-frame result; where it does not (here: a region ghosted by a misregistered
    helper) the penalty's result is taken, smoothly."""
    L, B, grid, ks = _problem(0.005)
    single = L + 0.01 * RNG.standard_normal(L.shape).astype(np.float32)
    penalty = L + 0.005 * RNG.standard_normal(L.shape).astype(np.float32)
    kept = G.select_joint(L, penalty, single, B, grid, ks, 0.005)
    assert kept.fallback_fraction < 0.02 and np.allclose(kept.image, L, atol=0.01)
    joint = L.copy()
    joint[40:80, 60:100] = 0.5 * (L + np.roll(L, 6, axis=1))[40:80, 60:100]     # two helpers 6 px apart
    s = G.select_joint(joint, penalty, single, B, grid, ks, 0.005, G.SelectConfig(window_px=6.0))
    assert s.fallback[60, 80] > 0.9 and s.fallback[10, 10] < 0.05 and s.fallback[110, 150] < 0.05
    assert abs(s.image[60, 80] - penalty[60, 80]) < 0.15 * abs(joint[60, 80] - penalty[60, 80]) + 1e-3
    assert np.abs(np.diff(s.fallback, axis=1)).max() < 0.1
    # the fallback goes to the penalty's result, not to the single frame's
    assert np.abs(s.image[55:65, 75:85] - penalty[55:65, 75:85]).mean() < \
        0.5 * np.abs(s.image[55:65, 75:85] - single[55:65, 75:85]).mean()
    with pytest.raises(ValidationError):
        G.select_joint(L, penalty[:, :100], single, B, grid, ks, 0.005)
    with pytest.raises(ValidationError):
        G.select_joint(L, penalty, single, B, grid, ks, 0.0)
    with pytest.raises(ValidationError):
        G.SelectConfig(ramp=0)


def test_select_joint_against_the_penalty_too_takes_it_where_the_joint_solve_fits_worse():
    """``penalty_tolerance``: where the single-frame result fits the main observation poorly
    itself, a joint solve off by a fraction of a pixel passes the single-frame test; the
    penalty's result, fitting better, is taken there when the joint solve is also compared
    with it (and only there)."""
    L, B, grid, ks = _problem(0.005)
    single = L + 0.04 * RNG.standard_normal(L.shape).astype(np.float32)      # a poor single-frame fit
    penalty = L + 0.004 * RNG.standard_normal(L.shape).astype(np.float32)
    joint = L + 0.004 * RNG.standard_normal(L.shape).astype(np.float32)
    joint[40:80, 60:100] = 0.5 * (L + np.roll(L, 1, axis=1))[40:80, 60:100]     # half a pixel off there
    cfg = G.SelectConfig(window_px=6.0)
    plain = G.select_joint(joint, penalty, single, B, grid, ks, 0.005, cfg)
    both = G.select_joint(joint, penalty, single, B, grid, ks, 0.005, replace(cfg, penalty_tolerance=0.1))
    assert plain.fallback[60, 80] < 0.05                  # the single-frame test passes it
    assert both.fallback[60, 80] > 0.9 and both.fallback[10, 10] < 0.3 and both.fallback[110, 150] < 0.3
    assert np.all(both.fallback >= plain.fallback - 1e-6)
    with pytest.raises(ValidationError, match="penalty_tolerance"):
        G.SelectConfig(penalty_tolerance=-1.0)
