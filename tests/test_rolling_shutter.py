"""Rolling-shutter rectification: CPU reference vs truth, GL vs CPU, fallback, lifecycle, CLI.

Ground truth comes from our simulator: with a very short exposure (1 ms, negligible blur)
and a long readout (30 ms) under scaled-up hand shake, every frame is visibly skewed,
and ``session.truth.latent`` is the global-shutter view at the centre row's mid-exposure.
"""

from __future__ import annotations

import logging
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.ndimage import binary_erosion

from phonedeblur import rolling_shutter as rs
from phonedeblur.errors import GyroCoverageError, ValidationError
from phonedeblur.model import Frame
from phonedeblur.motion import orientation_track
from phonedeblur.recording import read_session
from phonedeblur.rolling_shutter import cpu, geometry
from phonedeblur.simulate import ShakeConfig, SimConfig, simulate_session

HAVE_GL = rs.gl_available()
needs_gl = pytest.mark.skipif(not HAVE_GL, reason="no OpenGL context (EGL) on this machine")

STRONG_RS = replace(SimConfig(), width=720, height=480, n_frames=3, focal_px=700.0, exposure_ns=1_000_000,
                    readout_ns=30_000_000, noise_std=0.002, jpeg_quality=98,
                    shake=ShakeConfig(shake_scale=4.0))


def psnr(a, b, mask):
    d = (np.asarray(a, np.float64) - np.asarray(b, np.float64))[mask]
    return 10 * np.log10(255.0**2 / np.mean(d**2))


def interior(*masks, border=2):
    m = np.logical_and.reduce(masks)
    return binary_erosion(m, iterations=border)


class Case:
    """A simulated session with the true orientation track and intrinsics."""

    def __init__(self, scene, config, seed):
        self.session, _ = simulate_session(scene, config, rng=seed)
        c = self.session.truth.calibration
        self.readout_ns = c.readout_ns
        self.track = orientation_track(self.session.truth.gyro, c, self.session.device.R_cam_imu)
        self.K = self.session.camera_for(c).K

    def rectify(self, i, backend, image=None, **kw):
        f = self.session.frames[i]
        return rs.rectify_frame(f.image if image is None else image, self.track, self.K, f,
                                readout_ns=self.readout_ns, backend=backend, **kw)


@pytest.fixture(scope="module")
def strong():
    return Case("astronaut", STRONG_RS, 3)


@pytest.fixture(scope="module")
def hd():
    cfg = replace(STRONG_RS, width=1920, height=1080, focal_px=1500.0, n_frames=1)
    return Case("astronaut", cfg, 5)


@pytest.fixture(scope="module")
def checker():
    return Case("checker", replace(STRONG_RS, n_frames=1), 11)


# --------------------------------------------------------------------------- geometry / CPU
def test_no_motion_is_identity():
    cfg = replace(STRONG_RS, width=96, height=64, n_frames=1, focal_px=90.0)
    case = Case("astronaut", cfg, 0)
    case.track = replace(case.track, quats=np.tile([1.0, 0, 0, 0], (case.track.quats.shape[0], 1)))
    f = case.session.frames[0]
    for backend in ("cpu",) + (("gl",) if HAVE_GL else ()):
        out, valid = case.rectify(0, backend)
        assert valid.all(), backend
        np.testing.assert_allclose(out, f.image.astype(np.float32), atol=1e-3, err_msg=backend)


def test_inverse_map_solves_the_row_equation(strong):
    """The fixed point: the source of x_out lies in the row whose pose was used, and the
    forward map of the source returns x_out."""
    f = strong.session.frames[0]
    H, W = f.height, f.width
    warp = geometry.row_warp(strong.track, strong.K, f, cpu.table_rows(H), readout_ns=strong.readout_ns,
                             t_ref_ns=f.mid_exposure_ns(strong.readout_ns))
    mu, mv, valid = cpu.inverse_map(warp)
    vs, us = np.nonzero(valid)
    pick = np.random.default_rng(0).choice(vs.size, 100, replace=False)
    for j in pick:
        u_out, v_out = float(us[j]), float(vs[j])
        u_src, v_src = float(mu[vs[j], us[j]]), float(mv[vs[j], us[j]])
        # the homography of the solved row, straight from the track (no table interpolation)
        M = geometry.row_warp(strong.track, strong.K, f, [v_src, v_src + 1.0], readout_ns=strong.readout_ns,
                              t_ref_ns=warp.t_ref_ns).M[0]
        x, y = geometry.apply_homographies(M, u_out, v_out)
        assert abs(y - v_src) < 5e-3 and abs(x - u_src) < 5e-3, (u_out, v_out, x - u_src, y - v_src)
    # the skew is real: sources are several pixels away from their output positions
    assert np.max(np.hypot(mu - np.arange(W), mv - np.arange(H)[:, None])[valid]) > 4.0


@settings(max_examples=12, deadline=None)
@given(st.lists(st.floats(-2.5, 2.5), min_size=3, max_size=3), st.integers(0, 40_000_000),
       st.integers(0, 47))
def test_inverse_map_round_trip_constant_rate(omega, readout_ns, ref_row):
    """Property: for any constant rate and readout, mapping the solved source forward with
    the pose of its own row gives back the output pixel."""
    from phonedeblur.model import Calibration, GyroSeries

    t = np.arange(0, 200_000_001, 1_000_000, dtype=np.int64)
    gyro = GyroSeries(t, np.tile(omega, (t.size, 1)))
    track = orientation_track(gyro, Calibration(), np.eye(3))
    f = Frame(np.zeros((48, 64), np.uint8), 0, 50_000_000, 2_000_000, readout_ns)
    K = np.array([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]])
    t_ref = int(geometry.row_times_ns(f, ref_row, readout_ns))
    warp = geometry.row_warp(track, K, f, cpu.table_rows(48), readout_ns=readout_ns, t_ref_ns=t_ref)
    mu, mv, valid = cpu.inverse_map(warp)
    fwd = np.linalg.inv(warp.interpolate(mv.astype(np.float64)))
    x, y = geometry.apply_homographies(fwd, mu.astype(np.float64), mv.astype(np.float64))
    uu, vv = np.meshgrid(np.arange(64.0), np.arange(48.0))
    assert np.abs(x - uu)[valid].max(initial=0) < 0.01
    assert np.abs(y - vv)[valid].max(initial=0) < 0.01
    # the reference row itself is unmoved
    row = valid[ref_row]
    np.testing.assert_allclose(mv[ref_row][row], ref_row, atol=0.01)


def test_cpu_matches_global_shutter_truth(strong):
    """PSNR against the true global-shutter latent, and the unrectified frame is far worse."""
    for i, f in enumerate(strong.session.frames):
        out, valid = strong.rectify(i, "cpu")
        lat = strong.session.truth.latent[f.sequence]
        m = interior(valid)
        assert m.mean() > 0.9
        p_rect, p_raw = psnr(out, lat, m), psnr(f.image, lat, m)
        assert p_rect >= 35.0, (i, p_rect)
        assert p_raw < 26.0, (i, p_raw)


def test_wrong_readout_is_detectably_wrong(strong):
    """Undoing no rolling shutter (readout 0) leaves the skew: the truth test can fail."""
    f = strong.session.frames[1]
    out, valid = rs.rectify_frame(f.image, strong.track, strong.K, f, readout_ns=0,
                                  t_ref_ns=f.mid_exposure_ns(strong.readout_ns), backend="cpu")
    assert psnr(out, strong.session.truth.latent[f.sequence], interior(valid)) < 30.0


def local_shift(a, b, iters=6):
    """Translation ``d`` (px) with ``b(x + d) ≈ a(x)`` on a patch: Lucas–Kanade, Gauss–Newton."""
    import cv2
    from scipy.ndimage import gaussian_filter

    a = gaussian_filter(a, 1.0)
    b = gaussian_filter(b, 1.0)
    yy, xx = np.mgrid[:a.shape[0], :a.shape[1]].astype(np.float32)
    inner = np.s_[4:-4, 4:-4]
    d = np.zeros(2)
    for _ in range(iters):
        bw = cv2.remap(b, xx + np.float32(d[0]), yy + np.float32(d[1]), cv2.INTER_LINEAR)
        gy, gx = (g[inner] for g in np.gradient(bw))
        r = (a - bw)[inner]
        A = np.array([[np.sum(gx * gx), np.sum(gx * gy)], [np.sum(gx * gy), np.sum(gy * gy)]])
        d += np.linalg.solve(A, [np.sum(gx * r), np.sum(gy * r)])
    return d


def test_checker_edges_land_where_global_shutter_puts_them(checker):
    """Geometry on straight edges: local shifts between the rectified checkerboard and the
    global-shutter truth (whose lines are straight), on 80×80 patches, are < 0.3 px; the
    raw frame is off by pixels."""
    f = checker.session.frames[0]
    lat = checker.session.truth.latent[f.sequence].mean(axis=2).astype(np.float32)
    out, valid = checker.rectify(0, "cpu")
    rect = out.mean(axis=2)
    raw = f.image.mean(axis=2).astype(np.float32)
    shifts = {"rect": [], "raw": []}
    for y in range(20, f.height - 100, 40):
        for x in range(20, f.width - 100, 40):
            sl = np.s_[y:y + 80, x:x + 80]
            if valid[sl].all():
                shifts["rect"].append(np.hypot(*local_shift(lat[sl], np.ascontiguousarray(rect[sl]))))
                shifts["raw"].append(np.hypot(*local_shift(lat[sl], np.ascontiguousarray(raw[sl]))))
    assert len(shifts["rect"]) > 30
    assert max(shifts["rect"]) < 0.3, max(shifts["rect"])
    assert max(shifts["raw"]) > 2.0, max(shifts["raw"])


def test_reference_time_lands_in_another_frames_geometry(strong):
    """Rectified to frame 1's reference, frame 0 matches frame 1's latent image."""
    f1 = strong.session.frames[1]
    lat1 = strong.session.truth.latent[f1.sequence]
    out, valid = strong.rectify(0, "cpu", t_ref_ns=f1.mid_exposure_ns(strong.readout_ns))
    m = interior(valid)
    assert psnr(out, lat1, m) >= 33.0
    own, own_valid = strong.rectify(0, "cpu")
    assert psnr(own, lat1, interior(own_valid)) < psnr(out, lat1, m) - 5


def test_gyro_coverage_error_names_the_frame(strong):
    f = strong.session.frames[0]
    late = Frame(f.image, 99, strong.track.end_ns + 1_000_000, f.exposure_ns, f.readout_ns)
    with pytest.raises(GyroCoverageError, match="frame 99"):
        rs.rectify_frame(late.image, strong.track, strong.K, late, readout_ns=strong.readout_ns, backend="cpu")


def test_bad_input_is_refused(strong):
    f = strong.session.frames[0]
    with pytest.raises(ValidationError, match="frame 0"):
        rs.rectify_frame(f.image[:, :-1], strong.track, strong.K, f, readout_ns=strong.readout_ns)
    with pytest.raises(ValidationError, match="backend"):
        rs.rectify_frame(f.image, strong.track, strong.K, f, readout_ns=strong.readout_ns, backend="vulkan")


# --------------------------------------------------------------------------- GL
@needs_gl
def test_gl_mesh_is_exact(strong, hd):
    """The rasterised piecewise-linear inverse equals the fixed-point inverse to < 0.05 px."""
    for case in (strong, hd):
        f = case.session.frames[0]
        t_ref = f.mid_exposure_ns(case.readout_ns)
        warp_c = geometry.row_warp(case.track, case.K, f, cpu.table_rows(f.height),
                                   readout_ns=case.readout_ns, t_ref_ns=t_ref)
        mu, mv, mval = cpu.inverse_map(warp_c)
        gl = rs.default_gl_rectifier()
        gu, gv, gval = gl.source_map(gl.warp_for(case.track, case.K, f, readout_ns=case.readout_ns,
                                                 t_ref_ns=t_ref))
        both = mval & gval
        assert np.mean(mval != gval) < 1e-3
        err = np.hypot(gu - mu, gv - mv)[both]
        assert err.max() < 0.05, err.max()


@needs_gl
@pytest.mark.parametrize("which", ["strong", "hd"])
def test_gl_equals_cpu_on_real_sized_frames(which, request):
    case = request.getfixturevalue(which)
    f = case.session.frames[0]
    oc, vc = case.rectify(0, "cpu")
    og, vg = case.rectify(0, "gl")
    assert og.dtype == np.float32 and og.shape == f.image.shape
    assert np.mean(vc != vg) < 1e-3
    d = np.abs(oc - og)[interior(vc, vg)]
    assert d.mean() < 0.5 and np.percentile(d, 99) < 2.0, (d.mean(), np.percentile(d, 99))
    assert psnr(og, case.session.truth.latent[f.sequence], interior(vg)) >= 35.0


@needs_gl
def test_gl_equals_cpu_grey_and_float(strong):
    f = strong.session.frames[2]
    grey = f.image.mean(axis=2).astype(np.float32) / 255.0  # linear-ish float in [0, 1]
    oc, vc = strong.rectify(2, "cpu", image=grey)
    og, vg = strong.rectify(2, "gl", image=grey)
    assert og.shape == grey.shape and og.dtype == np.float32
    d = np.abs(oc - og)[interior(vc, vg)]
    assert d.mean() < 0.5 / 255 and np.percentile(d, 99) < 2 / 255


@needs_gl
def test_gl_rectifier_lifecycle(strong):
    f = strong.session.frames[0]
    small = f.image[:240, :360]
    fs = Frame(small, 0, f.timestamp_ns, f.exposure_ns, f.readout_ns)
    K2 = strong.K.copy()
    K2[0, 2], K2[1, 2] = 179.5, 119.5
    with rs.GLRectifier() as gl:
        a, va = gl.rectify(f.image, strong.track, strong.K, f, readout_ns=strong.readout_ns)
        b, vb = gl.rectify(small, strong.track, K2, fs, readout_ns=strong.readout_ns)  # second size
        a2, _ = gl.rectify(f.image, strong.track, strong.K, f, readout_ns=strong.readout_ns)  # reused
        assert b.shape == small.shape
        np.testing.assert_array_equal(a, a2)
        assert len(gl._meshes) == 2
    assert gl._ctx is None and not gl._meshes and not gl._textures
    c, _ = gl.rectify(f.image, strong.track, strong.K, f, readout_ns=strong.readout_ns)  # usable again
    np.testing.assert_array_equal(a, c)
    gl.release()


def test_auto_falls_back_to_cpu_and_says_so_once(strong, monkeypatch, caplog):
    import moderngl

    def no_gl(*a, **k):
        raise RuntimeError("no EGL display (test)")

    rs.release_default()
    monkeypatch.delenv("PHONEDEBLUR_NO_GL", raising=False)
    monkeypatch.setattr(moderngl, "create_standalone_context", no_gl)
    try:
        with caplog.at_level(logging.WARNING, logger="phonedeblur.rolling_shutter"):
            a, va = strong.rectify(0, "auto")
            b, vb = strong.rectify(0, "auto")
        warnings = [r for r in caplog.records if "no GL context" in r.getMessage()]
        assert len(warnings) == 1
        c, vc = strong.rectify(0, "cpu")
        np.testing.assert_array_equal(a, c)
        np.testing.assert_array_equal(b, c)
        with pytest.raises(rs.GLUnavailableError, match="no EGL display"):
            strong.rectify(0, "gl")
    finally:
        rs.release_default()  # forget the simulated failure


# --------------------------------------------------------------------------- sessions and CLI
def test_rectify_session_is_a_global_shutter_session(small_session):
    out, report = rs.rectify_session(small_session, calibration=small_session.truth.calibration,
                                     gyro=small_session.truth.gyro, backend="cpu")
    assert report.backend == "cpu" and not report.skipped
    assert len(out.frames) == len(small_session.frames)
    for f_in, f_out in zip(small_session.frames, out.frames):
        assert f_out.readout_ns == 0 and f_out.image.dtype == np.uint8
        assert f_out.mid_exposure_ns() == pytest.approx(f_in.mid_exposure_ns(report.readout_ns), abs=1)
        assert report.masks[f_out.sequence].shape == f_in.image.shape[:2]
    assert out.calibration.readout_ns == 0 and out.truth.calibration.readout_ns == 0


def test_cli_rectify_to_mcap_and_dir(small_recording, tmp_path):
    import json

    from phonedeblur.cli import main

    out = tmp_path / "rect.mcap"
    assert main(["rectify", str(small_recording), "-o", str(out), "--truth", "--backend", "cpu"]) == 0
    session, report = read_session(out)
    src, _ = read_session(small_recording)
    assert len(session.frames) == len(src.frames) and not report.problems
    assert all(f.readout_ns == 0 for f in session.frames)
    assert session.truth is not None and len(session.truth.latent) == len(src.frames)

    d = tmp_path / "frames"
    assert main(["rectify", str(small_recording), "-o", str(d), "--frame", "1", "--frame", "3"]) == 0
    index = json.loads((d / "index.json").read_text())
    assert [e["sequence"] for e in index["frames"]] == [1, 3]
    assert (d / "frame_000001.png").exists() and (d / "frame_000003_mask.png").exists()
    assert main(["rectify", str(small_recording), "-o", str(d), "--frame", "99"]) == 2


@needs_gl
def test_default_rectifier_is_not_used_from_another_thread(strong):
    """A GL context belongs to its thread: 'auto' from another thread runs on the CPU."""
    import threading

    assert rs.default_gl_rectifier() is not None  # created in this thread
    result = {}

    def work():
        result["default"] = rs.default_gl_rectifier()
        result["out"] = strong.rectify(0, "auto")

    t = threading.Thread(target=work)
    t.start()
    t.join()
    assert result["default"] is None
    np.testing.assert_array_equal(result["out"][0], strong.rectify(0, "cpu")[0])
