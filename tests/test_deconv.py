"""Non-blind deconvolution (Krishnan & Fergus 2009) with masked boundary and multi-frame penalty."""

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.signal import fftconvolve

from phonedeblur.deconv import (DeconvConfig, default_lambda, deconvolve, deconvolve_display, deconvolve_tiles,
                                estimate_noise_std, shrink)
from phonedeblur.deconv import prior as P
from phonedeblur.deconv.boundary import BandCompletion, FFTCompletion
from phonedeblur.deconv.solver import Solver
from phonedeblur.kernels import blurriness
from phonedeblur.errors import Cancelled, ValidationError
from phonedeblur.job import Job
from phonedeblur.response import GammaResponse
from phonedeblur.simulate import make_canvas
from phonedeblur.tiles import TileGrid

RESP = GammaResponse(2.2)


def motion_kernel(size_px, rng):
    """Random smooth motion path spanning ``size_px``, splatted bilinearly (odd, sum 1)."""
    n = 300
    vel = np.cumsum(rng.normal(size=(n, 2)), 0) * 0.05 + rng.normal(size=2)
    path = np.cumsum(vel, 0)
    path -= 0.5 * (path.max(0) + path.min(0))
    path *= (size_px - 1) / max((path.max(0) - path.min(0)).max(), 1e-9)
    r = int(np.ceil(np.abs(path).max())) + 1
    k = np.zeros((2 * r + 1, 2 * r + 1))
    for dx, dy in path:
        ix, iy = int(np.floor(dx)), int(np.floor(dy))
        fx, fy = dx - ix, dy - iy
        k[r + iy:r + iy + 2, r + ix:r + ix + 2] += np.outer([1 - fy, fy], [1 - fx, fx])
    return (k / k.sum()).astype(np.float32)


def physical_case(shape, k, sigma, rng, scene="camera", colour=False):
    """Truth crop (linear) and an observation blurred on a larger canvas ('valid': not circular)."""
    h, w = shape
    R = 24
    canvas = make_canvas(scene, w + 2 * R, h + 2 * R, RESP)
    canvas = canvas if colour else canvas.mean(axis=2)
    r = k.shape[0] // 2
    src = canvas[R - r:R + h + r, R - r:R + w + r]
    if colour:
        blurred = np.stack([fftconvolve(src[..., c], k, mode="valid") for c in range(3)], -1)
    else:
        blurred = fftconvolve(src, k, mode="valid")
    noisy = blurred + rng.normal(scale=sigma, size=blurred.shape)
    obs = RESP.to_linear(RESP.to_display_u8(noisy.astype(np.float32)))
    return canvas[R:R + h, R:R + w].astype(np.float32), obs


def psnr(a, b):
    return 10 * np.log10(1 / np.mean((np.clip(a, 0, 1) - np.clip(b, 0, 1)) ** 2))


# ----------------------------------------------------------------------------- w-subproblem

def _brute(v, beta, alpha):
    w = np.linspace(min(0, v) - 0.1, max(0, v) + 0.1, 200001)
    e = np.abs(w) ** alpha + beta / 2 * (w - v) ** 2
    return w[np.argmin(e)], e.min()


@pytest.mark.parametrize("alpha", [0.5, 2 / 3, 0.8, 1.0])
@pytest.mark.parametrize("method", ["exact", "lut"])
def test_shrink_matches_brute_force(alpha, method):
    beta = 7.0
    vs = np.array([-1.3, -0.6, -0.31, -0.05, 0.0, 0.02, 0.2, 0.33, 0.5, 0.9, 2.0], np.float32)
    w = shrink(vs, beta, alpha, method)
    for v, wi in zip(vs, w):
        wb, eb = _brute(float(v), beta, alpha)
        e = abs(float(wi)) ** alpha + beta / 2 * (float(wi) - float(v)) ** 2
        assert e <= eb + 1e-5, (v, wi, wb)


@settings(max_examples=60, deadline=None)
@given(v=st.floats(-3, 3, allow_nan=False), beta=st.floats(0.5, 5000), alpha=st.sampled_from([0.5, 2 / 3, 0.7]))
def test_shrink_is_a_global_minimiser(v, beta, alpha):
    w = float(shrink(np.array([v], np.float32), beta, alpha)[0])
    v32 = float(np.float32(v))
    e = lambda x: abs(x) ** alpha + beta / 2 * (x - v32) ** 2
    grid = np.linspace(-abs(v32) - 0.01, abs(v32) + 0.01, 4001)
    assert e(w) <= np.min(np.abs(grid) ** alpha + beta / 2 * (grid - v32) ** 2) + 1e-4 * (1 + beta * v32 * v32)
    assert w == 0 or np.sign(w) == np.sign(v32)


def test_closed_forms_agree_with_lookup_table():
    s = np.linspace(-30, 30, 100001).astype(np.float32)
    for alpha in (0.5, 2 / 3):
        a, b = shrink(s, 1.0, alpha, "exact"), shrink(s, 1.0, alpha, "lut")
        thr = P._threshold(alpha)
        away = np.abs(np.abs(s) - thr) > 1e-2            # the jump at the threshold
        np.testing.assert_allclose(a[away], b[away], atol=2e-4)


# ----------------------------------------------------------------------------- deconvolution

@pytest.fixture(scope="module")
def case():
    rng = np.random.default_rng(5)
    k = motion_kernel(15, rng)
    truth, obs = physical_case((96, 112), k, 0.01, rng)
    return truth, obs, k


def test_deconvolve_improves_physical_blur(case):
    truth, obs, k = case
    out = deconvolve(obs, k, noise_std=0.01)
    assert out.shape == obs.shape and out.dtype == np.float32
    gain = psnr(RESP.to_display(out), RESP.to_display(truth)) - psnr(RESP.to_display(obs), RESP.to_display(truth))
    assert gain > 3.0, gain


def test_masked_boundary_beats_replicate_and_circular(case):
    truth, obs, k = case
    p = {b: psnr(deconvolve(obs, k, DeconvConfig(boundary=b), noise_std=0.01), truth)
         for b in ("masked", "replicate", "circular")}
    assert p["masked"] > p["replicate"] + 0.5 and p["masked"] > p["circular"] + 1.0, p


def test_band_completion_equals_fft_reference(case):
    """The two boundary-completion variants solve the same problem (the FFT one is the reference)."""
    _, obs, k = case
    cfg = DeconvConfig(lam=1500.0)
    a = Solver(obs.shape, k, cfg, 1500.0, 0.0, completion="band")
    b = Solver(obs.shape, k, cfg, 1500.0, 0.0, completion="fft")
    assert isinstance(a.completion, BandCompletion) and isinstance(b.completion, FFTCompletion)
    ia, ib = a.solve(obs[None])[0], b.solve(obs[None])[0]
    assert np.abs(ia - ib).mean() < 1e-4 and np.abs(ia - ib).max() < 0.02
    # a data mask (holes inside the frame) needs the FFT variant whatever is asked
    hole = np.ones(obs.shape, np.float32)
    hole[10:20, 10:20] = 0
    assert isinstance(Solver(obs.shape, k, cfg, 1500.0, 0.0, completion="band", data_mask=hole).completion,
                      FFTCompletion)
    assert Solver(obs.shape, k, DeconvConfig(boundary="circular"), 1500.0, 0.0).completion is None
    with pytest.raises(ValidationError, match="completion"):
        deconvolve(obs, k, completion="spatial")


def test_stats_count_transforms(case):
    _, obs, k = case
    n = len(DeconvConfig().betas())
    st_ = {}
    deconvolve(obs, k, noise_std=0.01, completion="band", stats=st_)
    assert st_["n_fft"] == 2 + n and st_["n_ifft"] == n
    st_ = {}
    deconvolve(obs, k, noise_std=0.01, completion="fft", stats=st_)   # two more transforms per β
    assert st_["n_fft"] == 3 + 2 * n and st_["n_ifft"] == 2 * n
    assert st_["domain_shape"][0] >= obs.shape[0] + k.shape[0] - 1


def test_colour_batched_equals_per_channel():
    rng = np.random.default_rng(2)
    k = motion_kernel(9, rng)
    _, obs = physical_case((48, 64), k, 0.01, rng, scene="astronaut", colour=True)
    cfg = DeconvConfig(lam=1500.0)
    rgb = deconvolve(obs, k, cfg)
    for c in range(3):
        np.testing.assert_allclose(rgb[..., c], deconvolve(obs[..., c], k, cfg), atol=1e-4)


def test_helpers_improve_and_masks_exclude_bad_data():
    rng = np.random.default_rng(11)
    k = motion_kernel(21, rng)
    truth, obs = physical_case((80, 96), k, 0.01, rng, scene="coffee")
    helpers, mus = [], []
    for _ in range(3):
        kh = motion_kernel(21, rng)
        _, hobs = physical_case((80, 96), kh, 0.01, rng, scene="coffee")
        helpers.append(deconvolve(hobs, kh, noise_std=0.01))
        mus.append(1 / blurriness(kh))
    single = psnr(deconvolve(obs, k, noise_std=0.01), truth)
    multi = psnr(deconvolve(obs, k, helpers=helpers, helper_weights=mus, noise_std=0.01), truth)
    assert multi > single + 0.5, (single, multi)
    # helpers with no data (zeros) on the left half: masked out there, they must not pull to 0
    bad = [h.copy() for h in helpers]
    masks = []
    for h in bad:
        h[:, :48] = 0
        m = np.ones(h.shape, np.float32)
        m[:, :48] = 0
        masks.append(m)
    cfg = DeconvConfig(mu=3.0)
    masked = deconvolve(obs, k, cfg, helpers=bad, helper_weights=mus, helper_masks=masks, noise_std=0.01)
    unmasked = deconvolve(obs, k, cfg, helpers=bad, helper_weights=mus, noise_std=0.01)
    left = (slice(None), slice(8, 40))
    assert psnr(masked[left], truth[left]) > psnr(unmasked[left], truth[left]) + 3
    assert psnr(masked[left], truth[left]) > single - 1.5
    right = (slice(None), slice(56, 96))
    assert psnr(masked[right], truth[right]) > psnr(deconvolve(obs, k, noise_std=0.01)[right], truth[right])


def test_noise_estimate_and_default_lambda():
    rng = np.random.default_rng(0)
    k = motion_kernel(11, rng)
    canvas = make_canvas("astronaut", 300, 300, RESP).mean(axis=2)
    clean = fftconvolve(canvas, k, mode="valid")
    for sigma, rel in ((0.005, 0.25), (0.01, 0.12), (0.03, 0.05)):   # image detail biases low σ up
        obs = clean + rng.normal(scale=sigma, size=clean.shape)
        assert estimate_noise_std(obs) == pytest.approx(sigma, rel=rel)
        assert estimate_noise_std(np.stack([obs] * 3, -1)) == pytest.approx(sigma, rel=rel)
    assert default_lambda(0.005) > default_lambda(0.01) > default_lambda(0.02) > 0
    assert np.isfinite(default_lambda(0.0))
    with pytest.raises(ValidationError):
        default_lambda(float("nan"))


def test_validation_errors(case):
    _, obs, k = case
    with pytest.raises(ValidationError, match="odd"):
        deconvolve(obs, np.ones((4, 5), np.float32))
    with pytest.raises(ValidationError, match="non-finite"):
        bad = obs.copy()
        bad[3, 4] = np.nan
        deconvolve(bad, k)
    with pytest.raises(ValidationError, match="helper 0"):
        deconvolve(obs, k, helpers=[obs[:10]])
    with pytest.raises(ValidationError, match="alpha"):
        DeconvConfig(alpha=1.5)
    with pytest.raises(ValidationError, match="boundary"):
        DeconvConfig(boundary="mirror")


def test_tiles_single_tile_equals_deconvolve_and_cancel(case):
    _, obs, k = case
    grid = TileGrid.uniform(*obs.shape, 1, 1, overlap_px=8)
    np.testing.assert_allclose(deconvolve_tiles(obs, grid, [[k]], noise_std=0.01),
                               deconvolve(obs, k, noise_std=0.01), atol=1e-5)
    grid2 = TileGrid.uniform(*obs.shape, 2, 2, overlap_px=8)
    calls = []
    job = Job(cancel=lambda: calls.append(1) or len(calls) > 1)
    with pytest.raises(Cancelled, match=r"tile"):
        deconvolve_tiles(obs, grid2, [[k, k], [k, k]], noise_std=0.01, job=job)
    with pytest.raises(ValidationError, match="kernels"):
        deconvolve_tiles(obs, grid2, [[k]])


def test_tiles_with_helpers_and_weights(case):
    truth, obs, k = case
    grid = TileGrid.uniform(*obs.shape, 2, 2, overlap_px=8)
    helper = truth + np.random.default_rng(1).normal(scale=0.01, size=truth.shape).astype(np.float32)
    w = np.ones((2, 2))
    out = deconvolve_tiles(obs, grid, [[k, k], [k, k]], helpers=[helper], helper_weights=[w], noise_std=0.01)
    single = deconvolve_tiles(obs, grid, [[k, k], [k, k]], noise_std=0.01)
    assert psnr(out, truth) > psnr(single, truth) + 1
    with pytest.raises(ValidationError, match="helper_weights"):
        deconvolve_tiles(obs, grid, [[k, k], [k, k]], helpers=[helper], helper_weights=[np.ones((3, 2))])


def test_display_roundtrip_through_response():
    rng = np.random.default_rng(4)
    img = (rng.random((40, 50, 3)) * 255).astype(np.uint8)
    grid = TileGrid.uniform(40, 50, 1, 1)
    delta = np.ones((1, 1), np.float32)
    out = deconvolve_display(img, grid, [[delta]], DeconvConfig(lam=1e6))
    assert out.dtype == np.uint8 and np.abs(out.astype(int) - img).max() <= 2


# ----------------------------------------------------------------------------- fast paths

@pytest.mark.parametrize("alpha", [0.5, 2 / 3, 0.8])
def test_w_table_matches_exact_shrink(alpha):
    """The solver's per-β table (β·w, nearest entry) agrees with shrink() to within the
    table step away from the threshold jump."""
    rng = np.random.default_rng(0)
    v = (rng.standard_normal(20000) * 0.05).astype(np.float32)
    for beta in (4.0, 90.5, 4096.0):
        table, inv_h, n = P.w_table(alpha, beta, 1.0)
        j = np.clip(np.rint(v * inv_h) + n, 0, 2 * n).astype(np.int64)
        w_tab = table[j] / beta
        w_ref = shrink(v, beta, alpha)
        thr = P._threshold(alpha) / beta ** (1 / (2 - alpha))
        away = np.abs(np.abs(v) - thr) > 2 / inv_h
        assert away.mean() > 0.9
        np.testing.assert_allclose(w_tab[away], w_ref[away], atol=2 / inv_h)


def test_w_div_rows_equals_reference_divergence():
    """Chunked, wrap-aware β ∂ᵀ w*(∂I) equals the whole-array reference (any chunking)."""
    rng = np.random.default_rng(1)
    I = np.cumsum(rng.normal(size=(37, 53)).astype(np.float32) * 0.05, 1)
    beta, alpha = 90.5, 2 / 3
    table, inv_h, n = P.w_table(alpha, beta, P.table_vmax(I.min(), I.max()))
    vx = np.roll(I, -1, 1) - I
    vy = np.roll(I, -1, 0) - I
    q = lambda g: table[np.clip(np.rint(g * inv_h) + n, 0, 2 * n).astype(np.int64)]
    wx, wy = q(vx), q(vy)
    ref = (np.roll(wx, 1, 1) - wx) + (np.roll(wy, 1, 0) - wy)
    for chunk in (53, 5 * 53, 10 ** 6):
        out = np.full_like(I, np.nan)
        sc = {}
        P.w_div_rows(I, out, 0, 20, table, inv_h, n, sc, chunk_elems=chunk)
        P.w_div_rows(I, out, 20, 37, table, inv_h, n, sc, chunk_elems=chunk)
        # rounding of the index may differ by one entry on exact ties
        assert np.abs(out - ref).max() < 4 * beta / inv_h


def test_threaded_solve_equals_serial():
    rng = np.random.default_rng(3)
    k = motion_kernel(13, rng)
    _, obs = physical_case((160, 200), k, 0.01, rng, scene="astronaut", colour=True)
    planes = np.ascontiguousarray(np.moveaxis(obs, 2, 0))
    k = k / k.sum()
    a = Solver(obs.shape[:2], k, DeconvConfig(workers=2), 1500.0, 0.0, thread_min_pixels=1)
    b = Solver(obs.shape[:2], k, DeconvConfig(workers=1), 1500.0, 0.0, thread_min_pixels=1)
    np.testing.assert_allclose(a.solve(planes), b.solve(planes), atol=1e-4)


def test_initial_completion_strips_match_fft():
    """The zero-phase initial completion kᵀ⋆k⊛I on the band strips equals the FFT version."""
    rng = np.random.default_rng(4)
    k = motion_kernel(9, rng)
    S = Solver((60, 70), k, DeconvConfig(), 100.0, 0.0, completion="band")
    band = S.completion
    I = rng.random((2,) + S.shape).astype(np.float32)
    full = S._ifft(S.K2_lam / np.float32(100.0) * S._fft(I))
    h, v = band.band_blur(I, S.kk)
    np.testing.assert_allclose(h, full[:, band.h_rows][:, :, band.all_cols], atol=1e-5)
    np.testing.assert_allclose(v, full[:, band.v_rows][:, :, band.v_cols], atol=1e-5)


def test_table_range_follows_the_iterate():
    assert P.table_vmax(0.0, 0.7) == 1.0
    assert P.table_vmax(-0.5, 1.2) == 2.0
    assert P.table_vmax(0.0, 100.0) == 128.0
    with pytest.raises(ValidationError, match="non-finite"):
        P.table_vmax(0.0, float("nan"))
    # a bright (HDR-like) image still deconvolves: the table widens, entries stay bounded
    rng = np.random.default_rng(5)
    k = motion_kernel(7, rng)
    truth, obs = physical_case((48, 56), k, 0.01, rng)
    out = deconvolve(obs * 50, k, DeconvConfig(lam=30.0))
    assert np.all(np.isfinite(out)) and psnr(out / 50, truth) > psnr(obs, truth)


def test_data_mask_treats_holes_as_unobserved(case):
    truth, obs, k = case
    assert np.array_equal(deconvolve(obs, k, noise_std=0.01), deconvolve(obs, k, noise_std=0.01,
                                                                          data_mask=np.ones(obs.shape)))
    h, w = obs.shape
    yy, xx = np.mgrid[:h, :w]
    hole = xx < 0.25 * yy                       # a rectification wedge along the left edge
    bad = obs.copy()
    bad[hole] = 0.9                             # whatever filled it is not data
    keep = ~hole & (xx > k.shape[1])            # judge away from the frame border

    def p(out):
        return psnr(RESP.to_display(out)[keep], RESP.to_display(truth)[keep])

    as_data = p(deconvolve(bad, k, noise_std=0.01))
    masked = p(deconvolve(bad, k, noise_std=0.01, data_mask=~hole))
    clean = p(deconvolve(obs, k, noise_std=0.01))
    assert masked > as_data + 2.0, (masked, as_data, clean)
    # tiles cut the mask with the image: one tile equals the whole-frame solve
    grid = TileGrid.uniform(h, w, 1, 1, overlap_px=0)
    cfg = DeconvConfig(workers=1)
    assert np.allclose(deconvolve_tiles(bad, grid, [[k]], cfg, noise_std=0.01, data_mask=~hole),
                       deconvolve(bad, k, cfg, noise_std=0.01, data_mask=~hole), atol=1e-5)
    for m, msg in ((np.ones((3, 3)), "shape"), (np.full(obs.shape, 2.0), r"\[0, 1\]"),
                   (np.zeros(obs.shape), "no pixel")):
        with pytest.raises(ValidationError, match=msg):
            deconvolve(obs, k, data_mask=m)
    with pytest.raises(ValidationError, match="masked"):
        deconvolve(obs, k, DeconvConfig(boundary="replicate"), data_mask=~hole)


def _multi_case(rng, shape=(72, 88)):
    k = motion_kernel(11, rng)
    truth, obs = physical_case(shape, k, 0.01, rng, scene="coffee")
    helpers, mus = [], []
    for _ in range(2):
        kh = motion_kernel(11, rng)
        _, hobs = physical_case(shape, kh, 0.01, rng, scene="coffee")
        helpers.append(deconvolve(hobs, kh, noise_std=0.01))
        mus.append(1 / blurriness(kh))
    return truth, obs, k, helpers, mus


def test_tiles_helper_terms_once_per_frame_equal_per_tile_deconvolve():
    """deconvolve_tiles combines the helpers' masked images once for the frame; the result
    equals solving each tile with deconvolve on its own cut of helpers, masks and weights."""
    from phonedeblur.deconv.spectral import check_kernel
    from phonedeblur.tiles import blend_tiles, tile_region
    rng = np.random.default_rng(5)
    truth, obs, k, helpers, mus = _multi_case(rng)
    k = check_kernel(check_kernel(k, ""), "")        # normalised: a second normalisation is exact
    helpers[1][5, 7] = np.nan                         # a non-finite helper pixel is left out
    masks = [np.ones(obs.shape, np.float32), np.ones(obs.shape, np.float32)]
    masks[0][:, :30] = 0
    masks[1][40:, 50:] = 0.5
    grid = TileGrid.uniform(*obs.shape, 2, 2, overlap_px=6)
    weights = [np.array([[1.0, 2.0], [0.5, 1.0]]) * mu for mu in mus]
    kernels = [[k] * 2 for _ in range(2)]
    cfg = DeconvConfig(tile_threads=1, workers=1, margin_in_overlap=False)   # the regions cut below
    main = deconvolve_tiles(obs, grid, kernels, cfg, noise_std=0.01)
    for est in (main, None):
        out = deconvolve_tiles(obs, grid, kernels, cfg, helpers=helpers, helper_weights=weights, helper_masks=masks,
                               main_estimate=est, noise_std=0.01)
        tiles = [[None] * 2 for _ in range(2)]
        for i in range(2):
            for j in range(2):
                region, inner = tile_region(grid, i, j, (k.shape[0] // 2 + cfg.pad_px, k.shape[1] // 2 + cfg.pad_px))
                kw = {} if est is None else {"main_estimate": est[region]}
                tiles[i][j] = deconvolve(obs[region], k, cfg, helpers=[h[region] for h in helpers],
                                         helper_weights=[w[i, j] for w in weights],
                                         helper_masks=[m[region] for m in masks], noise_std=0.01, **kw)[inner]
        ref = blend_tiles(tiles, grid)
        assert np.all(np.isfinite(out))
        np.testing.assert_allclose(out, ref, atol=2e-4)
        assert psnr(out, truth) > psnr(main, truth) + 0.3


def test_warm_started_multi_frame_skips_betas_at_equal_quality():
    rng = np.random.default_rng(8)
    truth, obs, k, helpers, mus = _multi_case(rng, (80, 96))
    single = deconvolve(obs, k, noise_std=0.01)
    n = len(DeconvConfig().betas())
    res = {}
    for skip in (0, 2, 3):
        st_ = {}
        out = deconvolve(obs, k, DeconvConfig(warm_start_betas=skip), helpers=helpers, helper_weights=mus,
                         main_estimate=single, noise_std=0.01, completion="band", stats=st_)
        assert st_["n_ifft"] == n - skip             # one inverse transform per alternation
        res[skip] = psnr(out, truth)
    assert res[0] > psnr(single, truth) + 0.5
    assert abs(res[2] - res[0]) < 0.1 and abs(res[3] - res[0]) < 0.1, res
    # without a starting estimate (helpers cover every pixel, none given) nothing is skipped
    st_ = {}
    a = deconvolve(obs, k, DeconvConfig(warm_start_betas=3), helpers=helpers, helper_weights=mus, noise_std=0.01,
                   completion="band", stats=st_)
    b = deconvolve(obs, k, DeconvConfig(warm_start_betas=0), helpers=helpers, helper_weights=mus, noise_std=0.01,
                   completion="band")
    assert st_["n_ifft"] == n
    np.testing.assert_array_equal(a, b)
    with pytest.raises(ValidationError, match="warm_start_betas"):
        DeconvConfig(warm_start_betas=-1)
    # with several alternations per β (the saturation path) whole β values are skipped:
    # the same as a schedule that starts two β values later
    from dataclasses import replace

    cfg = DeconvConfig(warm_start_betas=2, inner_iters=3, lam=2000.0)
    later = DeconvConfig(warm_start_betas=0, inner_iters=3, lam=2000.0, beta0=cfg.beta0 * cfg.beta_rate * cfg.beta_rate)
    assert later.betas() == cfg.betas()[6:]
    sa, sb = (Solver(obs.shape, k / k.sum(), c, 2000.0, 0.0) for c in (cfg, later))
    I0 = np.ascontiguousarray(single[None])
    np.testing.assert_array_equal(sa.solve(obs[None], init=I0), sb.solve(obs[None], init=I0))
    full = Solver(obs.shape, k / k.sum(), replace(cfg, warm_start_betas=0), 2000.0, 0.0)
    full.solve(obs[None], init=I0)
    assert sa.n_ifft * len(cfg.betas()) == full.n_ifft * (len(cfg.betas()) - 6)     # 6 alternations fewer


def test_tile_margin_in_overlap_solves_smaller_tiles_at_a_measured_cost(monkeypatch):
    from phonedeblur.deconv import tiled
    rng = np.random.default_rng(9)
    k = motion_kernel(15, rng)
    truth, obs = physical_case((96, 112), k, 0.01, rng)
    grid = TileGrid.uniform(*obs.shape, 2, 2, overlap_px=8)
    kernels = [[k] * 2 for _ in range(2)]
    shapes = []
    real = tiled.deconvolve_with_target
    monkeypatch.setattr(tiled, "deconvolve_with_target", lambda B, *a, **kw: shapes.append(B.shape) or real(B, *a, **kw))
    out = {}
    for flag in (False, True):
        shapes.clear()
        out[flag] = deconvolve_tiles(obs, grid, kernels, DeconvConfig(margin_in_overlap=flag, tile_threads=1),
                                     noise_std=0.01)
        out[flag, "px"] = sum(h * w for h, w in shapes)
    r = k.shape[0] // 2 + DeconvConfig().pad_px
    # each tile loses min(overlap, r) rows and columns of data margin on its inner sides
    assert out[True, "px"] < out[False, "px"] and r > 8
    blurred = psnr(obs, truth)
    assert psnr(out[True], truth) > blurred + 2
    # small tiles and a large kernel: the cut margin costs 0.33 dB here (why it is off by default)
    assert -0.5 < psnr(out[True], truth) - psnr(out[False], truth) < 0.1


def test_pipeline_gives_saturated_alternations_only_to_tiles_with_clipped_pixels(small_session):
    """SaturationConfig.per_tile: a frame with one clipped corner. Pixels that only tiles
    without an excluded pixel in their solve region cover come out exactly as with
    saturation off (same data, same settings), and differ from per_tile=False there (all
    tiles saturated: the behaviour before); pixels only clipped tiles cover equal per_tile=False."""
    from dataclasses import replace

    from phonedeblur.pipeline import PipelineConfig, deblur_frame
    from phonedeblur.saturation import SaturationConfig, kernel_radius, saturation_weight
    from phonedeblur.tiles import tile_region

    idx = 3

    def lit(f):
        img = (f.image.astype(np.float32) * 0.8).astype(np.uint8)    # no clipping (test_robust.py)
        img[:8, :12] = 255
        return replace(f, image=img)

    s = replace(small_session, frames=[lit(f) for f in small_session.frames])
    cal = s.truth.calibration
    out = {name: deblur_frame(s, idx, PipelineConfig(helpers=0, rectify="none", saturation=sat), calibration=cal)
           for name, sat in (("tile", SaturationConfig()), ("all", SaturationConfig(per_tile=False)), ("off", None))}
    tk = out["tile"].kernels
    grid = tk.grid
    ny, nx = grid.shape
    assert ny * nx > 2
    w = saturation_weight(GammaResponse(2.2).to_linear(s.frames[idx].image), kernel_radius_px=kernel_radius(tk.kernels))
    assert w is not None
    pad = DeconvConfig().pad_px
    by_hole = np.zeros(w.shape, bool)       # pixels some clipped tile's extent covers
    by_plain = np.zeros(w.shape, bool)
    for i in range(ny):
        for j in range(nx):
            k = tk.kernels[i][j]
            region, _ = tile_region(grid, i, j, (k.shape[0] // 2 + pad, k.shape[1] // 2 + pad))
            (by_hole if (w[region] < 1).any() else by_plain)[grid.extent(i, j)] = True
    plain_only, hole_only = by_plain & ~by_hole, by_hole & ~by_plain
    assert plain_only.mean() > 0.3 and hole_only.sum() > 100
    img = {k: v.single_image.astype(int) for k, v in out.items()}
    assert np.array_equal(img["tile"][plain_only], img["off"][plain_only])
    assert np.abs(img["tile"][plain_only] - img["all"][plain_only]).max() > 0
    assert np.array_equal(img["tile"][hole_only], img["all"][hole_only])


def test_hole_args_of_the_pipeline_follow_the_saturation_switches():
    """Which settings a frame with clipped pixels gets: per tile (default), every tile
    (per_tile=False), none for a helper (helpers=False, default); none without clipped pixels."""
    from phonedeblur.pipeline import PipelineConfig, _hole_args
    from phonedeblur.saturation import SaturationConfig

    dc = DeconvConfig()
    clipped = np.ones((8, 8), np.float32)
    clipped[2:4, 2:4] = 0
    cfg, extra = _hole_args(PipelineConfig(), dc, clipped)
    assert cfg == dc and extra["hole_config"].inner_iters == SaturationConfig().inner_iters
    assert np.array_equal(extra["holes"], clipped < 1)
    cfg, extra = _hole_args(PipelineConfig(saturation=SaturationConfig(per_tile=False)), dc, clipped)
    assert cfg.inner_iters == SaturationConfig().inner_iters and extra == {}
    assert _hole_args(PipelineConfig(), dc, None) == (dc, {})
    assert _hole_args(PipelineConfig(), dc, clipped, helper=True) == (dc, {})          # helpers=False
    assert "hole_config" in _hole_args(PipelineConfig(saturation=SaturationConfig(helpers=True)), dc, clipped,
                                       helper=True)[1]


# ----------------------------------------------------------------------------- CG I-step (issue 18)

@pytest.mark.parametrize("with_mask", [False, True])
def test_cg_i_step_solves_the_masked_quadratic_that_mm_converges_to(monkeypatch, with_mask):
    """With the w-step held at w = 0 the alternations only repeat the I-step: majorise–minimise
    then converges (slowly: 2000 steps) to the masked quadratic's minimiser, and the conjugate
    gradients must reach the same point in far fewer transforms (band and holes alike)."""
    rng = np.random.default_rng(3)
    k = motion_kernel(7, rng)
    truth, obs = physical_case((40, 48), k, 0.01, rng)
    mask = None
    if with_mask:
        mask = np.ones(obs.shape, np.float32)
        mask[10:20, 12:30] = 0
    monkeypatch.setattr(Solver, "_pixel_step", lambda self, I, D, *a, **kw: D.fill(0.0))
    base = dict(beta0=1024.0, beta_max=1024.0, workers=1)
    mm, mm_half = (deconvolve(obs, k, DeconvConfig(inner_iters=n, **base), noise_std=0.01, data_mask=mask)
                   for n in (2000, 1000))
    assert np.abs(mm - mm_half).max() < 1e-4               # the reference has converged
    st = {}
    cg = deconvolve(obs, k, DeconvConfig(i_step="cg", cg_iters=40, **base), noise_std=0.01, data_mask=mask, stats=st)
    assert np.abs(cg - mm).max() < 1e-5, np.abs(cg - mm).max()
    assert st["n_fft"] + st["n_ifft"] < 100
    short = deconvolve(obs, k, DeconvConfig(i_step="cg", cg_iters=3, **base), noise_std=0.01, data_mask=mask)
    assert np.abs(short - mm).max() > 1e-3                 # so the comparison can fail


def test_border_cg_changes_only_tiles_at_the_image_border_and_improves_them():
    """``border_i_step="cg"``: tiles whose solve region touches the frame edge take the CG
    I-step; an interior tile (its region clear of the edge) is bit-identical, and on a large
    kernel the border converges better than with one MM step per β."""
    rng = np.random.default_rng(5)
    k = motion_kernel(21, rng)
    truth, obs = physical_case((150, 150), k, 0.01, rng, scene="coffee")
    grid = TileGrid.uniform(150, 150, 5, 5, overlap_px=4)
    ks = [[k] * 5 for _ in range(5)]
    mm = deconvolve_tiles(obs, grid, ks, DeconvConfig(workers=1, tile_threads=1), noise_std=0.01)
    cg = deconvolve_tiles(obs, grid, ks, DeconvConfig(workers=1, tile_threads=1, border_i_step="cg"), noise_std=0.01)
    core = grid.core(2, 2)                                 # regions of the centre tile: 12 + 2 px from the edge
    inner = (slice(core[0].start + 4, core[0].stop - 4), slice(core[1].start + 4, core[1].stop - 4))
    assert np.array_equal(mm[inner], cg[inner])
    edge = np.zeros(obs.shape, bool)
    edge[:15], edge[-15:], edge[:, :15], edge[:, -15:] = True, True, True, True
    assert not np.array_equal(mm[edge], cg[edge])
    t = RESP.to_display(truth)
    p_mm, p_cg = psnr(RESP.to_display(mm)[edge], t[edge]), psnr(RESP.to_display(cg)[edge], t[edge])
    assert p_cg > p_mm + 0.1, (p_mm, p_cg)
    # the radius rule: a kernel smaller than border_min_radius_px keeps the MM step everywhere
    big = DeconvConfig(workers=1, tile_threads=1, border_i_step="cg", border_min_radius_px=k.shape[0] // 2 + 1)
    assert np.array_equal(deconvolve_tiles(obs, grid, ks, big, noise_std=0.01), mm)
    for bad in (dict(i_step="x"), dict(border_i_step="fft"), dict(cg_iters=0), dict(border_min_radius_px=-1)):
        with pytest.raises(ValidationError):
            DeconvConfig(**bad)


def test_warm_inner_iters_sets_the_alternations_of_a_warm_started_solve():
    """``warm_inner_iters``: the β values left after the warm start's skip, each that many
    times: with 1 the saturated settings' warm-started solve is exactly the one-alternation
    solve, with ``inner_iters`` (or None) exactly the solve before; a cold solve ignores it."""
    from dataclasses import replace

    from phonedeblur.saturation import SaturationConfig, saturated_config

    rng = np.random.default_rng(12)
    truth, obs, k, helpers, mus = _multi_case(rng, (64, 72))
    single = deconvolve(obs, k, noise_std=0.01)
    kw = dict(helpers=helpers, helper_weights=mus, main_estimate=single, noise_std=0.01)
    sat = DeconvConfig(inner_iters=4)
    one = deconvolve(obs, k, DeconvConfig(), **kw)
    four = deconvolve(obs, k, sat, **kw)
    assert not np.array_equal(one, four)
    np.testing.assert_array_equal(deconvolve(obs, k, replace(sat, warm_inner_iters=1), **kw), one)
    np.testing.assert_array_equal(deconvolve(obs, k, replace(sat, warm_inner_iters=4), **kw), four)
    cold = deconvolve(obs, k, sat, noise_std=0.01)
    np.testing.assert_array_equal(deconvolve(obs, k, replace(sat, warm_inner_iters=1), noise_std=0.01), cold)
    assert saturated_config(DeconvConfig(), SaturationConfig(warm_inner_iters=3)).warm_inner_iters == 3
    for bad in (lambda: DeconvConfig(warm_inner_iters=0), lambda: SaturationConfig(warm_inner_iters=0)):
        with pytest.raises(ValidationError, match="warm_inner_iters"):
            bad()


def test_border_cg_leaves_no_seam_where_a_border_tile_meets_an_interior_one():
    """The CG border step converges a tile differently from its MM neighbours (one global
    line search per tile), so where a CG tile meets an MM tile their solutions disagree over
    the blending overlap: a seam (docs/speed.md, *CG border seams*). With ``border_reach``
    the CG solution is used only near the image edge, and the tiles' mean disagreement
    (:func:`overlap_disagreement`) is no larger than with MM everywhere; without it, it is
    (so the test can fail on a seam). Pixels farther than ``(reach + 1)·r`` from the edge
    are bit-identical to the MM path."""
    from phonedeblur.tiles import overlap_disagreement

    rng = np.random.default_rng(0)
    k = motion_kernel(25, rng)
    truth, obs = physical_case((160, 160), k, 0.01, rng, scene="coffee")
    mask = np.ones(obs.shape, np.float32)
    yy, xx = np.mgrid[:160, :160]
    mask[xx - 130 > 0.6 * yy] = 0                          # an unobserved wedge, as rectification leaves
    grid = TileGrid.uniform(160, 160, 4, 4, overlap_px=8)
    ks = [[k] * 4 for _ in range(4)]
    base = DeconvConfig(workers=1, tile_threads=1)
    disp = lambda x: RESP.to_display(np.clip(x, 0, None)) * 255

    def run(cfg):
        st = {}
        out = deconvolve_tiles(obs, grid, ks, cfg, noise_std=0.01, data_mask=mask, stats=st)
        rows, cols = overlap_disagreement(st["tiles"], grid, transform=disp)
        return out, float(np.mean(np.r_[rows.ravel(), cols.ravel()])), st["settings"]

    mm, seam_mm, s_mm = run(base)
    whole, seam_whole, s_whole = run(replace(base, border_i_step="cg"))
    near, seam_near, s_near = run(replace(base, border_i_step="cg", border_reach=0.5))
    assert (s_mm == "mm").all() and (s_whole == "cg").sum() == 12 and (s_near == s_whole).all()
    assert seam_whole > 1.1 * seam_mm, (seam_mm, seam_whole)    # the seam session 17's CG step made
    assert seam_near <= seam_mm, (seam_mm, seam_near)
    r = k.shape[0] // 2
    deep = np.minimum.reduce([yy, xx, 159 - yy, 159 - xx]) >= 1.5 * r
    assert np.array_equal(near[deep], mm[deep])
    assert not np.array_equal(near[~deep], mm[~deep])
    with pytest.raises(ValidationError):
        DeconvConfig(border_reach=-1.0)


def test_tiles_only_solves_the_chosen_tiles_exactly_and_fills_the_rest():
    """``only``/``fill``: the solved tiles' pixels that no skipped tile's extent reaches are
    bit-identical to the full solve; the pixels only skipped tiles cover are ``fill``."""
    from phonedeblur.tiles import tiles_reaching

    rng = np.random.default_rng(2)
    k = motion_kernel(7, rng)
    truth, obs = physical_case((60, 90), k, 0.01, rng)
    grid = TileGrid.uniform(60, 90, 2, 3, overlap_px=6)
    ks = [[k] * 3 for _ in range(2)]
    cfg = DeconvConfig(workers=1, tile_threads=1)
    full = deconvolve_tiles(obs, grid, ks, cfg, noise_std=0.01)
    want = np.zeros((60, 90), bool)
    want[5:10, 5:10] = True                                # reaches tile (0, 0) only
    only = tiles_reaching(want, grid)
    assert only.tolist() == [[True, False, False], [False, False, False]]
    st = {}
    part = deconvolve_tiles(obs, grid, ks, cfg, noise_std=0.01, only=only, fill=np.full_like(obs, 7.0), stats=st)
    assert (st["settings"] == "skipped").sum() == 5
    assert np.array_equal(part[:24, :24], full[:24, :24])     # core (0, 0) less the overlap
    assert np.allclose(part[36:, 36:], 7.0) and not np.array_equal(part, full)
    with pytest.raises(ValidationError, match="go together"):
        deconvolve_tiles(obs, grid, ks, cfg, noise_std=0.01, only=only)
    with pytest.raises(ValidationError, match="only has shape"):
        deconvolve_tiles(obs, grid, ks, cfg, noise_std=0.01, only=only[:1], fill=obs)


def test_select_solves_the_penalty_only_where_its_choice_takes_it_bit_identically(monkeypatch):
    """``multi_frame="select"`` keeps the joint solve exactly where the fallback weight is 0,
    so the pipeline solves the penalty only on the tiles that reach a pixel with weight > 0:
    the image is bit-identical to solving it on every tile, with tiles skipped."""
    import phonedeblur.pipeline as pl
    from phonedeblur.guard import SelectConfig
    from phonedeblur.simulate import ShakeConfig, SimConfig, simulate_session

    cfg = replace(SimConfig(), width=240, height=180, focal_px=233.0, n_frames=3, latent_frames=0, fps=10.0,
                  exposure_ns=80_000_000, readout_ns=15_000_000, noise_std=0.01, shake=ShakeConfig(shake_scale=3.0))
    s = simulate_session("astronaut", cfg, rng=3)[0]
    pc = pl.PipelineConfig(select=SelectConfig(window_px=3.0, tolerance=2.0))   # a local fallback: 1 of 4 tiles
    calls = []
    solve = pl.deconvolve_tiles

    def spy(*a, **kw):
        if "only" in kw:
            calls.append(kw["only"].copy())
        return solve(*a, **kw)

    monkeypatch.setattr(pl, "deconvolve_tiles", spy)
    part = pl.deblur_frame(s, 1, pc, calibration=s.truth.calibration, R_cam_imu=s.device.R_cam_imu)
    assert len(calls) == 1 and 0 < calls[0].sum() < calls[0].size, calls   # some tiles skipped, not all
    monkeypatch.setattr(pl, "tiles_reaching", lambda p, grid: np.ones(grid.shape, bool))
    every = pl.deblur_frame(s, 1, pc, calibration=s.truth.calibration, R_cam_imu=s.device.R_cam_imu)
    assert calls[1].all()
    assert np.array_equal(part.image, every.image) and part.joint_fraction == every.joint_fraction
