"""Blur kernels: closed forms for constant rates, the rolling-shutter window, tile grids, and
the white-dots accuracy against the simulator's ground truth."""

from __future__ import annotations

import functools
from dataclasses import replace

import numpy as np
import pytest

from phonedeblur.errors import GyroCoverageError, ValidationError
from phonedeblur.kernels import (KernelConfig, TileKernels, blurriness, choose_tile_grid, frame_kernels,
                                 kernel_spread_px, max_block_rows, pose_overlap, render_kernel, render_kernels)
from phonedeblur.model import Frame
from phonedeblur.motion import OrientationTrack, integrate_rates, orientation_track
from phonedeblur.response import GammaResponse
from phonedeblur.simulate import ShakeConfig, SimConfig, simulate_session
from phonedeblur.tiles import TileGrid

from benchmarks.white_dots import match_dots

F = 800.0
W, H = 641, 481
K = np.array([[F, 0, (W - 1) / 2], [0, F, (H - 1) / 2], [0, 0, 1]])
T0 = 1_000_000_000


def constant_track(omega, *, t0=0, duration_ns=2_000_000_000, step_ns=1_000_000):
    t = t0 + np.arange(0, duration_ns + 1, step_ns, dtype=np.int64)
    return OrientationTrack(t, integrate_rates(t, np.tile(np.asarray(omega, float), (t.size, 1))), 4.0 * step_ns)


def frame(exposure_ns=20_000_000, readout_ns=0, t=T0):
    return Frame(np.zeros((H, W), np.uint8), 3, t, exposure_ns, readout_ns)


def centroid(k):
    r, c = (k.shape[0] - 1) // 2, (k.shape[1] - 1) // 2
    yy, xx = np.mgrid[-r:r + 1, -c:c + 1]
    return float((k * xx).sum()), float((k * yy).sum())


def test_pan_kernel_is_a_uniform_line_with_the_closed_form_length_and_sign():
    w = 1.5                                   # rad/s about camera +y
    te = 20_000_000
    f = frame(te)
    track = constant_track((0, w, 0))
    k = render_kernel(track, K, f, ((W - 1) / 2, (H - 1) / 2), readout_ns=0, t_ref_ns=f.timestamp_ns,
                      config=KernelConfig(weighting="time"))
    assert k.dtype == np.float32 and k.shape[0] % 2 == 1 and k.shape[1] % 2 == 1
    assert np.isclose(k.sum(), 1.0, atol=1e-6)
    assert k.shape[0] == 1                    # exactly horizontal at the principal point
    r, c = 0, (k.shape[1] - 1) // 2
    # latent at exposure start: the point moves to −x by f·tan(ω t): offsets in [−L, 0]
    L = F * np.tan(w * te * 1e-9)
    dx = np.arange(-c, c + 1)
    assert k[r, dx > 0.5].sum() == 0.0
    assert np.isclose(-dx[k[r] > 0].min(), np.ceil(L), atol=1.0)
    cx, cy = centroid(k)
    tau = (np.arange(100000) + 0.5) / 100000
    assert np.isclose(cx, -np.mean(F * np.tan(w * te * 1e-9 * tau)), atol=0.01)
    assert cy == 0.0
    # enough sub-steps: the interior of the line is flat (no holes from coarse sampling)
    inner = k[r, (dx < -1) & (dx > -np.floor(L) + 1)]
    assert inner.min() > 0.97 * inner.max()
    assert np.isclose(blurriness(k), L, rtol=0.08)


def test_default_reference_is_mid_exposure_so_a_pan_is_centred():
    f = frame()
    k = render_kernel(constant_track((0, 1.0, 0)), K, f, (320, 240), readout_ns=0)
    assert abs(centroid(k)[0]) < 0.02
    assert k[:, ::-1].shape == k.shape and np.allclose(k, k[:, ::-1], atol=1e-4)


def test_roll_blur_grows_with_distance_from_the_axis():
    """Rotation about the optical axis: a tangential arc of length r·ω·t_e."""
    w, te = 3.0, 20_000_000
    f = frame(te)
    ks = render_kernels(constant_track((0, 0, w)), K, f, [(320, 240), (320 + 100, 240), (320, 240 - 200)],
                        readout_ns=0)
    assert ks[0].shape == (1, 1) and ks[0][0, 0] == 1.0           # the axis itself does not move
    assert np.isclose(blurriness(ks[1]), 100 * w * te * 1e-9, rtol=0.25)
    assert ks[1].shape[1] <= 3                                     # vertical streak at (+100, 0)
    assert ks[2].shape[0] <= 3                                     # horizontal streak at (0, −200)
    assert np.isclose(kernel_spread_px(ks[2]), 200 * w * te * 1e-9 / np.sqrt(12), rtol=0.15)


def test_rolling_shutter_shifts_each_rows_window():
    """Constant pan with readout: row v is exposed (v − v_c)·t_row later than the centre row."""
    w, te, ro = 1.0, 10_000_000, 30_000_000
    f = frame(te, ro)
    t_row = ro / (H - 1)
    ks = render_kernels(constant_track((0, w, 0)), K, f, [(320, 0), (320, 240), (320, 480)], readout_ns=ro)
    for k, v in zip(ks, (0, 240, 480)):
        expect = -F * w * (v - 240) * t_row * 1e-9            # first order in the angle
        assert np.isclose(centroid(k)[0], expect, atol=0.05), (v, centroid(k), expect)
    # global shutter: all three the same
    gs = render_kernels(constant_track((0, w, 0)), K, f, [(320, 0), (320, 480)], readout_ns=0)
    assert abs(centroid(gs[0])[0] - centroid(gs[1])[0]) < 0.05


def test_observed_row_window_follows_a_point_that_runs_with_the_shutter():
    """A tilt moves points vertically at v_y px/ns. A point is seen while t − y(t)·t_row lies in
    [a, a + t_e], i.e. for t_e/(1 − v_y·t_row): longer when it runs down with the shutter,
    shorter when it runs up against it; the latent-row window says t_e either way."""
    te, ro = 20_000_000, 48_000_000
    t_row = ro / (H - 1)                       # 100 µs per row
    f = frame(te, ro)
    cfg = KernelConfig(weighting="time")
    ext = lambda k: np.ptp(np.flatnonzero(k.any(axis=1))) - 1          # noqa: E731 (support minus splat)
    for w in (2.5, -2.5):                      # about +x: +w moves the centre down (+y)
        vy = np.sign(w) * F * abs(w) * 1e-9    # px / ns
        track = constant_track((w, 0, 0))
        k_obs = render_kernel(track, K, f, (320, 240), readout_ns=ro, config=cfg)
        k_lat = render_kernel(track, K, f, (320, 240), readout_ns=ro, config=replace(cfg, row_window="latent"))
        assert np.isclose(ext(k_lat), abs(vy) * te, atol=1.5)
        assert np.isclose(ext(k_obs), abs(vy) * te / (1 - vy * t_row), atol=1.5), (w, ext(k_obs))
        # the kernel points the way the point moves (observed minus latent)
        assert np.sign(centroid(render_kernel(track, K, f, (320, 240), readout_ns=0,
                                              t_ref_ns=f.timestamp_ns))[1]) == np.sign(w)


def test_batched_projection_gives_the_same_kernels():
    f = frame(20_000_000, 20_000_000)
    track = constant_track((0.4, -0.8, 0.6))
    pts = [(10, 10), (320, 240), (600, 450), (50, 400)]
    whole = render_kernels(track, K, f, pts, readout_ns=20_000_000)
    parts = render_kernels(track, K, f, pts, readout_ns=20_000_000, chunk_samples=50)
    assert all(a.shape == b.shape and np.array_equal(a, b) for a, b in zip(whole, parts))


def test_errors_name_the_problem():
    f = frame()
    track = constant_track((0, 1.0, 0), t0=T0 + 5_000_000)          # starts after the exposure does
    with pytest.raises(GyroCoverageError, match="outside the gyro span"):
        render_kernel(track, K, f, (320, 240), readout_ns=0)
    with pytest.raises(ValidationError, match=r"max_kernel_px=401"):
        render_kernel(constant_track((0, 40.0, 0)), K, f, (320, 240), readout_ns=0)
    with pytest.raises(ValidationError, match="row_window"):
        KernelConfig(row_window="middle")
    with pytest.raises(ValidationError, match="points_uv"):
        render_kernels(constant_track((0, 1.0, 0)), K, f, np.zeros((3, 3)), readout_ns=0)


def test_pose_overlap_rule_of_seed_000():
    te, ro, h = 30_000_000, 25_000_000, 480
    t_row = ro / (h - 1)
    assert np.isclose(pose_overlap(1, te, ro, h), 1.0)
    assert np.isclose(pose_overlap(11, te, ro, h), (te - 10 * t_row) / te)
    assert pose_overlap(10_000, te, ro, h) == 0.0
    r = max_block_rows(te, ro, h, 0.8)
    assert r == 115
    assert pose_overlap(r, te, ro, h) >= 0.8 > pose_overlap(r + 1, te, ro, h)
    assert max_block_rows(te, 0, h) == h


def test_tile_rows_obey_the_gamma_rule():
    te, ro = 10_000_000, 30_000_000                     # short exposure, long readout: thin blocks
    f = frame(te, ro)
    track = constant_track((0.1, 0.2, 0.0))
    grid = choose_tile_grid(track, K, f, readout_ns=ro)
    h_max = max_block_rows(te, ro, H, 0.8)
    assert h_max < H // 4
    assert np.diff(grid.row_edges).max() <= h_max
    gs = choose_tile_grid(track, K, f, readout_ns=0)
    assert gs.shape[0] < grid.shape[0]


def test_more_tiles_where_kernels_differ_more():
    f = frame(30_000_000)
    calm = choose_tile_grid(constant_track((0, 0, 0.02)), K, f, readout_ns=0)
    roll = choose_tile_grid(constant_track((0, 0, 0.6)), K, f, readout_ns=0)
    assert calm.shape == (1, 1)
    assert roll.shape[0] > 2 and roll.shape[1] > 2
    # a fast pan at wide angle: blur changes fastest at the left and right edges
    wide = np.array([[300.0, 0, 320], [0, 300.0, 240], [0, 0, 1]])
    pan = choose_tile_grid(constant_track((0, 3.0, 0)), wide, f, readout_ns=0)
    widths = np.diff(pan.col_edges)
    assert pan.shape[1] >= 3
    assert widths[len(widths) // 2] > widths[0] and widths[len(widths) // 2] > widths[-1]
    # limits
    capped = choose_tile_grid(constant_track((0, 0, 3.0)), K, f, readout_ns=0,
                              config=KernelConfig(max_tiles=(3, 4)))
    assert capped.shape == (3, 4)


def test_frame_kernels_from_a_track_and_from_a_session(dots_case_small):
    session, cfg = dots_case_small
    truth = session.truth
    track = orientation_track(truth.gyro, truth.calibration, session.device.R_cam_imu)
    K_true = session.camera_for(truth.calibration).K
    f = session.frames[0]
    tk = frame_kernels(track, f, truth.calibration, K_true)
    assert isinstance(tk, TileKernels) and isinstance(tk.grid, TileGrid)
    ny, nx = tk.shape
    assert len(tk.kernels) == ny and all(len(row) == nx for row in tk.kernels)
    assert tk.blurriness.shape == (ny, nx) and np.all(tk.blurriness >= 1.0)
    assert tk.t_ref_ns == f.mid_exposure_ns(truth.calibration.readout_ns)
    for i in range(ny):
        for j in range(nx):
            k = tk.kernel(i, j)
            assert k.dtype == np.float32 and k.shape[0] % 2 == 1 and k.shape[1] % 2 == 1
            assert np.isclose(k.sum(), 1.0, atol=1e-5)
            assert np.isclose(tk.blurriness[i, j], blurriness(k))
    # the session path (measured gyro, given calibration) on the same grid is close to the oracle
    ts = frame_kernels(session, 0, truth.calibration, grid=tk.grid)
    assert ts.grid is tk.grid
    cx = np.array([[centroid(k) for k in row] for row in tk.kernels])
    cs = np.array([[centroid(k) for k in row] for row in ts.kernels])
    assert np.abs(cx - cs).max() < 0.5
    with pytest.raises(ValidationError, match="K is required"):
        frame_kernels(track, f, truth.calibration)


# --------------------------------------------------------------------------- white dots
#: (shake_scale, exposure_ns, seed, dot spacing, width, blur band in px): about 5, 12, 25 and 40 px.
DOT_CASES = {
    "5px": (6, 30_000_000, 2, 64, 240, (4, 9)),
    "12px": (10, 40_000_000, 3, 64, 240, (8, 14)),
    "25px": (16, 60_000_000, 5, 80, 240, (20, 34)),
    "40px": (20, 60_000_000, 6, 96, 320, (34, 56)),
}


def dots_config(scale, exposure_ns, spacing, width=240, **kw):
    return replace(SimConfig(), width=width, height=width * 3 // 4, n_frames=1, focal_px=300.0,
                   exposure_ns=exposure_ns,
                   readout_ns=15_000_000, noise_std=0.0002, jpeg_quality=98, gyro_margin_ns=100_000_000,
                   shake=replace(ShakeConfig(), shake_scale=scale), dots_spacing_px=spacing, **kw)


def dots_match(session, calibration, *, gyro=None, config=KernelConfig()):
    resp = GammaResponse(session.metadata["simulator_gamma"])
    truth = session.truth
    track = orientation_track(gyro or truth.gyro, calibration, session.device.R_cam_imu)
    f = session.frames[0]
    obs = resp.to_linear(f.image).mean(axis=2)
    lat = resp.to_linear(truth.latent[f.sequence]).mean(axis=2)
    K_cal = session.camera.with_focal(calibration.focal_px).K
    # the latent image is referred to the truth's mid-exposure; kernels must use the same reference
    return match_dots(obs, lat, track, K_cal, f, readout_ns=calibration.readout_ns,
                      t_ref_ns=f.mid_exposure_ns(truth.calibration.readout_ns), config=config)


@functools.lru_cache(maxsize=None)
def dots_session(name):
    """The simulated white-dots session of ``DOT_CASES[name]`` (made once per test run)."""
    scale, te, seed, spacing, width, _ = DOT_CASES[name]
    return simulate_session("dots", dots_config(scale, te, spacing, width), rng=seed)[0]


@pytest.fixture(scope="module")
def dots_case_small():
    return dots_session("12px"), None


@pytest.mark.parametrize("name", sorted(DOT_CASES))
def test_white_dots_match_rendered_kernels(name):
    session, band = dots_session(name), DOT_CASES[name][-1]
    m = dots_match(session, session.truth.calibration)
    assert len(m.ncc) >= 3
    assert band[0] <= m.extent_px.min() and m.extent_px.max() <= band[1]
    assert m.ncc.min() >= 0.9, m.ncc
    assert m.centroid_err_px.max() <= 0.3, m.centroid_err_px


@pytest.mark.parametrize("name", ["25px", "40px"])
def test_white_dots_detect_a_wrong_clock_offset(name):
    session = dots_session(name)
    cal = replace(session.truth.calibration, td_ns=session.truth.calibration.td_ns + 20_000_000)
    m = dots_match(session, cal)
    assert m.ncc.min() < 0.9 or m.centroid_err_px.max() > 0.3


@pytest.mark.parametrize("name", ["25px", "40px"])
def test_white_dots_need_the_rolling_shutter_model(name):
    session = dots_session(name)
    cal = replace(session.truth.calibration, readout_ns=0)
    m = dots_match(session, cal)
    assert m.centroid_err_px.max() > 0.3


def test_plot_kernel_grid_draws_every_tile(dots_case_small, tmp_path):
    from matplotlib.figure import Figure

    from phonedeblur.plots import plot_kernel, plot_kernel_grid

    session, _ = dots_case_small
    truth = session.truth
    track = orientation_track(truth.gyro, truth.calibration, session.device.R_cam_imu)
    f = session.frames[0]
    tk = frame_kernels(track, f, truth.calibration, session.camera_for(truth.calibration).K)
    fig = plot_kernel_grid(f.image, tk)
    assert isinstance(fig, Figure)
    ax = fig.axes[0]
    ny, nx = tk.shape
    assert len(ax.images) == 1 + ny * nx                      # the frame plus one kernel per tile
    assert len(ax.lines) == (ny - 1) + (nx - 1)               # interior tile edges
    assert ax.get_xlim() == (-0.5, f.width - 0.5)
    fig.savefig(tmp_path / "grid.png")
    assert (tmp_path / "grid.png").stat().st_size > 1000
    # into a given axes, true scale, grey float image
    fig2 = Figure()
    ax2 = fig2.add_subplot()
    assert plot_kernel_grid(f.image.mean(axis=2) / 255.0, tk, ax=ax2, true_scale=True) is fig2
    assert isinstance(plot_kernel(tk.kernel(0, 0)), Figure)
    with pytest.raises(ValidationError, match="grid is"):
        plot_kernel_grid(f.image[:-2], tk)
