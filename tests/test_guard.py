"""Consistency guard and re-blurring: the multi-frame result must explain the main observation."""

from __future__ import annotations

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
