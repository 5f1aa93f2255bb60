"""Tile split/blend: partition of unity, exact reassembly, no seams after tiled deconvolution."""

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter
from scipy.signal import fftconvolve

from phonedeblur.deconv import DeconvConfig, deconvolve_tiles
from phonedeblur.errors import ValidationError
from phonedeblur.job import Job
from phonedeblur.tiles import TileGrid, blend_tiles, split_tiles, tile_region, tile_window


@pytest.mark.parametrize("shape,n,overlap", [((100, 130), (3, 4), 8), ((64, 64), (1, 1), 16),
                                             ((90, 70), (2, 3), 0), ((50, 200), (2, 5), 30)])
def test_windows_partition_of_unity(shape, n, overlap):
    grid = TileGrid.uniform(*shape, *n, overlap_px=overlap)
    acc = np.zeros(shape)
    for i in range(n[0]):
        for j in range(n[1]):
            w = tile_window(grid, i, j)
            acc[grid.extent(i, j)] += w
            assert w.min() >= 0 and w.max() <= 1 + 1e-6
    np.testing.assert_allclose(acc, 1.0, atol=1e-5)


def test_windows_are_smooth_ramps():
    grid = TileGrid.uniform(64, 256, 1, 2, overlap_px=16)
    w = tile_window(grid, 0, 0)[0]
    d = np.diff(w)
    assert np.all(d <= 1e-7)                       # monotone fall-off
    assert np.abs(d).max() < 2.5 / (2 * 16)        # no jump: raised cosine over 32 px
    assert w[: 128 - 16].min() == pytest.approx(1.0)


def test_split_blend_roundtrip_colour():
    rng = np.random.default_rng(3)
    img = rng.random((77, 91, 3)).astype(np.float32)
    grid = TileGrid.uniform(77, 91, 3, 2, overlap_px=6)
    tiles = split_tiles(img, grid)                 # margin 0: tile == extent
    out = blend_tiles(tiles, grid)
    np.testing.assert_allclose(out, img, atol=1e-6)


def test_tile_region_margin_and_inner():
    grid = TileGrid.uniform(100, 100, 2, 2, overlap_px=5)
    region, inner = tile_region(grid, 1, 0, (7, 9))
    ey, ex = grid.extent(1, 0)
    assert region[0].start == ey.start - 7 and region[0].stop == 100       # clipped at the image
    assert region[1].start == 0 and region[1].stop == ex.stop + 9
    img = np.arange(100 * 100).reshape(100, 100)
    np.testing.assert_array_equal(img[region][inner], img[ey, ex])


def test_blend_rejects_bad_tile_shape():
    grid = TileGrid.uniform(40, 40, 2, 2, overlap_px=4)
    tiles = [[np.zeros((3, 3))] * 2] * 2
    with pytest.raises(ValidationError, match=r"tile \(0, 0\)"):
        blend_tiles(tiles, grid)


def _grad_energy_ratio(img, grid):
    """Mean squared gradient on pixel pairs straddling core borders / elsewhere."""
    gx = np.diff(img, axis=1) ** 2
    gy = np.diff(img, axis=0) ** 2
    bx = np.zeros(gx.shape, bool)
    by = np.zeros(gy.shape, bool)
    for e in grid.col_edges[1:-1]:
        bx[:, e - 1] = True
    for e in grid.row_edges[1:-1]:
        by[e - 1, :] = True
    across = np.concatenate([gx[bx], gy[by]]).mean()
    inside = np.concatenate([gx[~bx], gy[~by]]).mean()
    return across / inside


def _line_kernel(length, angle_deg):
    r = length // 2 + 1
    k = np.zeros((2 * r + 1, 2 * r + 1), np.float32)
    t = np.linspace(-length / 2, length / 2, 8 * length)
    a = np.deg2rad(angle_deg)
    for x, y in zip(t * np.cos(a), t * np.sin(a)):
        k[int(round(r + y)), int(round(r + x))] += 1
    return k / k.sum()


def test_tiled_deconvolution_has_no_seams_on_smooth_image():
    rng = np.random.default_rng(7)
    h, w = 160, 200
    big = gaussian_filter(rng.normal(size=(h + 40, w + 40)), 6)
    big = (0.5 + 0.4 * big / np.abs(big).max()).astype(np.float32)
    yy, xx = np.mgrid[:h + 40, :w + 40]
    big += 0.1 * (xx / (w + 40)).astype(np.float32)            # a gentle ramp
    grid = TileGrid.uniform(h, w, 2, 3, overlap_px=12)
    # each tile with a slightly different kernel (spatially varying blur)
    kernels = [[_line_kernel(9 + 2 * (i + j), 10 + 25 * i + 15 * j) for j in range(3)] for i in range(2)]
    blurred = fftconvolve(big, kernels[0][0], mode="same")[20:20 + h, 20:20 + w].astype(np.float32)
    blurred += rng.normal(scale=0.002, size=blurred.shape).astype(np.float32)
    cfg = DeconvConfig(lam=3000.0)
    done = []
    out = deconvolve_tiles(blurred, grid, kernels, cfg, job=Job(progress=lambda s, d, t: done.append((s, d, t))))
    assert done[-1] == ("tiles", 6, 6) and len(done) == 6
    ratio = _grad_energy_ratio(out, grid)
    assert 0.9 < ratio < 1.1, ratio
    # the ratio is sensitive: hard-pasting the tiles' own results creates seams
    pasted = np.zeros_like(out)
    for i in range(2):
        for j in range(3):
            sub = deconvolve_tiles(blurred, TileGrid.uniform(h, w, 1, 1, 0), [[kernels[i][j]]], cfg)
            pasted[grid.core(i, j)] = sub[grid.core(i, j)]
    assert _grad_energy_ratio(pasted, grid) > ratio


def test_hole_config_only_on_tiles_whose_region_holds_a_hole():
    """hole_config goes to the tiles whose solve region holds a hole, config to the others:
    each tile's core (away from the blend overlaps) equals the run with that tile's settings
    everywhere, and the two runs differ there (the test can fail)."""
    rng = np.random.default_rng(5)
    h, w = 72, 120
    big = gaussian_filter(rng.normal(size=(h + 20, w + 20)), 3)
    big = (0.5 + 0.4 * big / np.abs(big).max()).astype(np.float32)
    k = _line_kernel(7, 30)
    blurred = fftconvolve(big, k, mode="same")[10:10 + h, 10:10 + w].astype(np.float32)
    grid = TileGrid.uniform(h, w, 1, 3, overlap_px=6)
    kernels = [[k, k, k]]
    holes = np.zeros((h, w), bool)
    holes[30:34, 100:104] = True                  # in tile (0, 2)'s region only
    mask = (~holes).astype(np.float32)
    fast, slow = DeconvConfig(lam=3000.0, tile_threads=2), DeconvConfig(lam=3000.0, tile_threads=2, inner_iters=4)
    mixed = deconvolve_tiles(blurred, grid, kernels, fast, data_mask=mask, hole_config=slow, holes=holes)
    all_fast = deconvolve_tiles(blurred, grid, kernels, fast, data_mask=mask)
    all_slow = deconvolve_tiles(blurred, grid, kernels, slow, data_mask=mask)
    core = lambda j: (slice(None), slice(int(grid.col_edges[j]) + 6, int(grid.col_edges[j + 1]) - 6))
    np.testing.assert_array_equal(mixed[core(0)], all_fast[core(0)])
    np.testing.assert_array_equal(mixed[core(2)], all_slow[core(2)])
    assert np.abs(all_fast[core(2)] - all_slow[core(2)]).max() > 1e-3
    with pytest.raises(ValidationError, match="go together"):
        deconvolve_tiles(blurred, grid, kernels, fast, hole_config=slow)
    with pytest.raises(ValidationError, match="holes has shape"):
        deconvolve_tiles(blurred, grid, kernels, fast, hole_config=slow, holes=holes[:10])


def test_overlap_disagreement_measures_the_step_between_neighbouring_tiles():
    """Tiles cut from one image agree (0); a tile offset by c disagrees by c with each
    neighbour and only with them; a weight selects the pixels; bad shapes raise."""
    from phonedeblur.tiles import overlap_disagreement

    grid = TileGrid.uniform(60, 90, 3, 3, overlap_px=5)
    img = np.random.default_rng(0).random((60, 90))
    tiles = [[img[grid.extent(i, j)].copy() for j in range(3)] for i in range(3)]
    rows, cols = overlap_disagreement(tiles, grid)
    assert rows.shape == (2, 3) and cols.shape == (3, 2) and rows.max() == 0 and cols.max() == 0
    tiles[1][1] = tiles[1][1] + 0.25
    rows, cols = overlap_disagreement(tiles, grid)
    assert np.allclose(rows[:, 1], 0.25) and np.allclose(cols[1], 0.25)
    assert rows[:, [0, 2]].max() == 0 and cols[[0, 2]].max() == 0
    w = np.zeros((60, 90))
    w[:20] = 1                                     # only the top tile row's core
    rows, cols = overlap_disagreement(tiles, grid, weight=w)
    assert np.allclose(rows[0, 1], 0.25) and np.isnan(rows[1, 1]) and np.allclose(cols[1, 0], 0.25)
    assert np.isnan(cols[2, 0])
    with pytest.raises(ValidationError):
        overlap_disagreement(tiles[:2], grid)
    with pytest.raises(ValidationError):
        overlap_disagreement(tiles, grid, weight=np.ones((5, 5)))
