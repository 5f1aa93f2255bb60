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
    assert list(full.stages) == ["rotation", "cor", "neighbours"]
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


# --------------------------------------------------------------------------- format 1.1 and the CLI
@pytest.fixture(scope="module")
def dual_recording(small_session, tmp_path_factory):
    from phonedeblur.recording import write_session

    session, encoded = small_session
    path = tmp_path_factory.mktemp("dual") / "dual.mcap"
    write_session(path, session, encoded_frames=encoded["wide"], camera_encoded={"tele": encoded["tele"]})
    return path


def test_a_dual_recording_reads_back_every_camera(small_session, dual_recording):
    from phonedeblur.mcap_index import read_session_from_index
    from phonedeblur.recording import FORMAT_VERSION, read_session

    session, _ = small_session
    back, report = read_session(dual_recording)
    assert report.problems == [] and report.ignored_topics == {}
    assert back.metadata["format_version"] == "%d.%d" % FORMAT_VERSION == "1.1"
    assert [c.name for c in back.cameras] == ["tele"]
    a, b = back.cameras[0], session.cameras[0]
    np.testing.assert_array_equal(a.t_main_cam_m, b.t_main_cam_m)
    np.testing.assert_array_equal(a.R_main_cam, b.R_main_cam)
    np.testing.assert_allclose(a.camera.K, b.camera.K)
    assert a.calibration.readout_ns == b.calibration.readout_ns and a.calibration.td_ns == b.calibration.td_ns
    assert [f.exposure_ns for f in a.frames] == [f.exposure_ns for f in b.frames]
    assert all(np.array_equal(x.image, y.image) for x, y in zip(a.frames, b.frames))
    assert all(np.array_equal(a.truth_latent[k], b.truth_latent[k]) for k in b.truth_latent)
    for k in b.truth_depth_m:                                     # millimetres in the file
        assert np.nanmax(np.abs(a.truth_depth_m[k] - b.truth_depth_m[k])) <= 0.0005
        assert np.nanmax(np.abs(back.truth.depth_m[k] - session.truth.depth_m[k])) <= 0.0005
    np.testing.assert_allclose(back.truth.pivot_m, session.truth.pivot_m)
    assert report.counts["/cameras/tele/image"] == 3 and report.counts["/camera/image"] == 3
    # the summary read (phonedeblur info) sees the same cameras and frame records, decoding nothing
    idx, rep2 = read_session_from_index(dual_recording)
    assert rep2.read_mode == "summary" and [c.name for c in idx.cameras] == ["tele"]
    assert len(rep2.camera_frames["tele"]) == 3 and rep2.counts == report.counts


def test_a_camera_without_extrinsics_is_dropped_and_the_main_camera_kept(small_session, tmp_path):
    """A file whose cameras record lacks the tele's baseline: the tele is dropped with a
    problem naming the key; the wide reads as before."""
    from phonedeblur import recording as rec

    session, encoded = small_session
    path = tmp_path / "noextr.mcap"
    orig = rec.cameras_to_metadata
    try:
        rec.cameras_to_metadata = lambda cams, pivot=None: {"names": "tele"}
        rec.write_session(path, session, encoded_frames=encoded["wide"], camera_encoded={"tele": encoded["tele"]})
    finally:
        rec.cameras_to_metadata = orig
    back, report = rec.read_session(path)
    assert back.cameras == () and len(back.frames) == 3
    assert any("tele.R_main_cam" in p and "dropped" in p for p in report.problems), report.problems


def test_one_camera_files_still_read_and_say_so_for_the_dual_cli(small_recording, tmp_path, capsys):
    from phonedeblur.cli import main
    from phonedeblur.recording import read_session

    s, _ = read_session(small_recording)                           # a one-camera file (conftest)
    assert s.cameras == ()
    assert main(["deblur", str(small_recording), "--all-cameras", "-o", str(tmp_path / "o.png")]) == 2
    err = capsys.readouterr().err
    assert "one camera only" in err and "Traceback" not in err
    assert main(["deblur", str(small_recording), "--depth", str(tmp_path / "d.png"), "--all",
                 "-o", str(tmp_path / "x")]) == 2
    assert "--all is not available" in capsys.readouterr().err


def test_info_shows_the_cameras_and_deblur_writes_both_views_and_depth(small_session, dual_recording, tmp_path,
                                                                      capsys):
    import cv2

    from phonedeblur.cli import main

    assert main(["info", str(dual_recording)]) == 0
    out = capsys.readouterr().out
    assert "camera    tele: 160x120" in out and "[0.016, 0.0, 0.0] m from the main camera" in out
    assert main(["info", str(dual_recording), "--json"]) == 0
    import json

    s = json.loads(capsys.readouterr().out)
    assert s["cameras"][0]["name"] == "tele" and s["cameras"][0]["frames"]["exposure_ms"] == [50.0]
    out_png, depth_png = tmp_path / "pair.png", tmp_path / "depth.png"
    assert main(["deblur", str(dual_recording), "--all-cameras", "--depth", str(depth_png), "-o", str(out_png),
                 "--frame", "1", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["sequence"] == 1 and any("assumed: centre of rotation" in n for n in summary["notes"])
    wide = cv2.imread(str(out_png))
    tele = cv2.imread(str(tmp_path / "pair_tele.png"))
    depth = cv2.imread(str(depth_png), cv2.IMREAD_UNCHANGED)
    assert wide.shape == (144, 192, 3) and tele.shape == (120, 160, 3)
    assert depth.dtype == np.uint16 and depth.shape == (120, 160)
    # the near layer (1 m) reads near, the background (10 m) far
    truth = small_session[0].cameras[0].truth_depth_m[1]
    near, far = np.abs(truth - 1.0) < 0.01, np.abs(truth - 10.0) < 0.01
    assert np.median(depth[near]) == pytest.approx(1000, rel=0.3), np.median(depth[near])
    assert np.median(depth[far][depth[far] > 0]) > 4000
    # outputs are not overwritten without --force
    assert main(["deblur", str(dual_recording), "--depth", str(depth_png), "-o", str(tmp_path / "b.png")]) == 2
    assert "--force" in capsys.readouterr().err


def test_own_neighbours_help_and_the_cross_view_helper_runs(small_session):
    """The default pipeline's neighbour pass (seed 001's penalty, depth-aware warp) beats the
    single views; the cross-view helper (off by default: it lost) still runs and is recorded."""
    session, _ = small_session
    tele = session.cameras[0]
    r = deblur_pair(session, 1, DualConfig(helpers=True))
    assert list(r.stages) == ["rotation", "cor", "neighbours", "helpers"]
    assert r.info["neighbours"] == {"main": 2, "tele": 2}
    sc = {st: (psnr(im["main"], session.truth.latent[1], border_px=8), psnr(im["tele"], tele.truth_latent[1],
                                                                             border_px=8))
          for st, (im, _) in r.stages.items()}
    assert sc["neighbours"][0] > sc["cor"][0] + 0.5 and sc["neighbours"][1] > sc["cor"][1] + 1.0, sc
    assert all(0.8 < g < 1.25 for g in r.info["helper_gains"]["tele"])


def test_warp_pose_is_the_rotation_homography_without_a_lever():
    from phonedeblur.align import gyro_homography
    import cv2

    from phonedeblur.dual.deblur import warp_pose
    from phonedeblur.motion import quat_to_matrix

    K = CameraModel.from_focal(150.0, 96, 72).K
    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur(rng.random((72, 96)).astype(np.float32), (0, 0), 2.0)
    R_src = quat_to_matrix(quat_from_rotvec(np.array([0.01, -0.02, 0.005])))
    R_dst = quat_to_matrix(quat_from_rotvec(np.array([-0.005, 0.01, 0.0])))
    warped, valid = warp_pose(img, K, R_src, R_dst, None, np.zeros((72, 96), np.float32))
    H = gyro_homography(K, R_dst, R_src)                  # source pixels -> destination pixels
    ref = cv2.warpPerspective(img, H, (96, 72), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    m = valid > 0
    assert m.mean() > 0.6 and np.abs(warped - ref)[m].max() < 1e-3
    # with a lever and a near point the warp moves further than the rotation alone
    moved, _ = warp_pose(img, K, R_src, R_dst, (0.0, 0.0, 0.1), np.full((72, 96), 2.0, np.float32))
    assert np.abs(moved - warped)[m].mean() > 0.1 * np.abs(warped - img)[m].mean()


def test_simulate_dual_writes_a_strictly_ordered_two_camera_recording(tmp_path, capsys):
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    from phonedeblur.cli import main
    from phonedeblur.recording import read_session

    out = tmp_path / "d.mcap"
    assert main(["simulate", "--dual", "-o", str(out), "--seed", "1", "--frames", "1", "--json"]) == 0
    s, report = read_session(out)
    assert [c.name for c in s.cameras] == ["tele"] and len(s.frames) == len(s.cameras[0].frames) == 1
    assert report.problems == []
    exe = shutil.which("pymcap-cli") or str(Path(sys.executable).parent / "pymcap-cli")
    r = subprocess.run([exe, "doctor", "--strict-message-order", str(out)], capture_output=True, text=True,
                       timeout=300, env={"COLUMNS": "200", "PATH": str(Path(sys.executable).parent)})
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    capsys.readouterr()
    assert main(["simulate", "--dual", "-o", str(tmp_path / "e.mcap"), "--width", "100"]) == 2
    assert "--width does not apply with --dual" in capsys.readouterr().err


def test_the_coarse_lens_seen_in_fine_pixels_is_its_own_blur_scaled_by_the_focal_ratio(small_session):
    """The virtual lens's kernel at a tele pixel has the wide kernel's centroid at the pixel the
    wide sees it on, times the focal ratio (same rotation, the wide's row timing and exposure)."""
    from phonedeblur.dual.deblur import coarse_in_fine_lens

    session, _ = small_session
    main, tele = session_lenses(session, 1)
    virtual = coarse_in_fine_lens(main, tele)
    assert virtual.frame.exposure_ns == main.frame.exposure_ns
    assert virtual.frame.image.shape[:2] == tele.frame.image.shape[:2]
    ratio = tele.K[0, 0] / main.K[0, 0]
    t_ref = main.frame.mid_exposure_ns(main.calibration.readout_ns)

    def centroid(k):
        yy, xx = np.mgrid[:k.shape[0], :k.shape[1]]
        return np.array([(k * xx).sum() - k.shape[1] // 2, (k * yy).sum() - k.shape[0] // 2]) / k.sum()

    for u, v in ((20, 15), (80, 60), (140, 105)):
        p = main.K @ np.linalg.inv(tele.K) @ np.array([u, v, 1.0])
        uw, vw = p[0] / p[2], p[1] / p[2]
        kv = render_kernels(virtual.track, virtual.K, virtual.frame, [(u, v)], readout_ns=virtual.frame.readout_ns,
                            t_ref_ns=t_ref)[0]
        kw = render_kernels(main.track, main.K, main.frame, [(round(uw), round(vw))],
                            readout_ns=main.calibration.readout_ns, t_ref_ns=t_ref)[0]
        kt = render_kernels(tele.track, tele.K, tele.frame, [(u, v)], readout_ns=tele.calibration.readout_ns,
                            t_ref_ns=t_ref)[0]
        np.testing.assert_allclose(centroid(kv), ratio * centroid(kw), atol=0.35)
        # and it is not the tele's own (longer, 50 ms) blur
        assert np.abs(centroid(kv) - centroid(kt)).max() > 0.5 or kt.size > 2 * kv.size


def test_the_wide_observation_model_explains_the_warped_wide_frame(small_session):
    """``W(B_w) ≈ G ⊛ k_w' ⊛ I_t`` on the simulator (true latent and depth): the virtual lens's
    kernels with the pixel footprint fit the warped wide frame better than its kernels without
    the footprint and far better than the tele's own kernels (a wrong model)."""
    from phonedeblur.dual.deblur import CoarseObservation, wide_observation
    from phonedeblur.kernels import choose_tile_grid
    from phonedeblur.reblur import reblur

    session, _ = small_session
    main, tele = session_lenses(session, 1)
    resp = GammaResponse(2.2)
    It = resp.to_linear(session.cameras[0].truth_latent[1])
    Bw = resp.to_linear(main.frame.image)
    rho = {"tele": (1.0 / session.cameras[0].truth_depth_m[1]).astype(np.float32),
           "main": (1.0 / session.truth.depth_m[1]).astype(np.float32)}
    cfg = DualConfig(pivot_m=SMALL.pivot_m, joint=True)
    lever = main.position_m - np.asarray(SMALL.pivot_m)
    ob, gains = wide_observation(main, tele, Bw, It, rho, lever, cfg, {"main": 0.01, "tele": 0.01})
    assert all(0.95 < g < 1.05 for g in gains) and ob.mask.mean() > 0.5
    t_ref = main.frame.mid_exposure_ns(main.calibration.readout_ns)
    grid = choose_tile_grid(tele.track, tele.K, tele.frame, readout_ns=tele.calibration.readout_ns, t_ref_ns=t_ref)
    m = ob.mask > 0.5
    z = float(np.median(session.cameras[0].truth_depth_m[1]))

    def residual(obs):
        pred = reblur(It, grid, obs.terms(grid, t_ref, z, cfg.kernels).kernels)
        return float(np.sqrt(np.mean((pred - ob.image)[m] ** 2)))

    fitted = residual(ob)
    no_footprint = residual(CoarseObservation(ob.image, ob.mask, ob.lens, ob.lever_m, ob.weight, 0.0))
    wrong = residual(CoarseObservation(ob.image, ob.mask, tele, tele.position_m - np.asarray(SMALL.pivot_m),
                                       ob.weight, ob.lowpass_px))
    assert fitted < 0.9 * no_footprint and fitted < 0.7 * wrong, (fitted, no_footprint, wrong)


def test_the_blind_prior_undoes_a_relative_pose_error_of_the_tele(small_session):
    """The true sharp pair with the tele re-referred to a pose 2.5 px right and 1.5 px up: the
    correction measures the across-baseline part and, with the true far depth, the along part."""
    from phonedeblur.dual.blind import BlindDualConfig, pose_correction, rotate_view

    session, _ = small_session
    tele = session.cameras[0]
    resp = GammaResponse(2.2)
    W, T = resp.to_linear(session.truth.latent[1]), resp.to_linear(tele.truth_latent[1])
    Kw, Kt = session.camera_for().K, tele.camera_for().K
    moved = rotate_view(T, Kt, (2.5, -1.5))
    yy, xx = np.mgrid[:120, :160].astype(np.float32)
    blob = np.exp(-((xx - Kt[0, 2]) ** 2 + (yy - Kt[1, 2]) ** 2) / 8.0)
    mb = rotate_view(blob, Kt, (2.5, -1.5))
    np.testing.assert_allclose([(mb * xx).sum() / mb.sum() - Kt[0, 2], (mb * yy).sum() / mb.sum() - Kt[1, 2]],
                               (2.5, -1.5), atol=0.02)
    c = pose_correction(W, moved, Kw, Kt, tele.t_main_cam_m, BlindDualConfig(far_m=SMALL.background_depth_m))
    np.testing.assert_allclose(c["shift_px"], [-2.5, 1.5], atol=0.4)
    assumed = pose_correction(W, moved, Kw, Kt, tele.t_main_cam_m, BlindDualConfig())
    assert assumed["far_m (assumed)"] == 50.0
    # the assumed 50 m instead of 10 m leaves f·b·(1/10 − 1/50) px along the baseline
    expect = Kt[0, 0] * tele.t_main_cam_m[0] * (1 / 10 - 1 / 50)
    assert abs(assumed["shift_px"][0] - c["shift_px"][0] - expect) < 0.4
    with pytest.raises(ValidationError, match="far_m"):
        BlindDualConfig(far_m=0.0)


def test_blind_pair_with_the_prior_keeps_depth_that_a_pose_error_breaks(small_session):
    """Blind estimates whose latents are the truth at two different poses (what a blind MDF
    leaves free): depth without the prior is worse than with it, and the prior gets back most of
    what the pose error cost (not all: its along-baseline pin is good to ~0.1–0.3 px)."""
    from types import SimpleNamespace

    from phonedeblur.dual.blind import BlindDualConfig, blind_pair, rotate_view

    session, _ = small_session
    tele = session.cameras[0]
    resp = GammaResponse(2.2)
    W, T = resp.to_linear(session.truth.latent[1]), resp.to_linear(tele.truth_latent[1])
    est = {"main": SimpleNamespace(latent=W, timings_s={}),
           "tele": SimpleNamespace(latent=rotate_view(T, tele.camera_for().K, (1.0, 2.0)), timings_s={})}
    true = stereo_depth(W, T, session.camera_for().K, tele.camera_for().K, tele.t_main_cam_m)
    score = {}
    for prior in (False, True):
        r = blind_pair(session, 1, BlindDualConfig(prior=prior, far_m=SMALL.background_depth_m), estimates=dict(est))
        assert list(r.stages) == (["blind", "prior"] if prior else ["blind"])
        score[prior] = depth_psnr(r.inverse_depth["tele"], tele.truth_depth_m[1], border_px=8)
    ref = depth_psnr(true, tele.truth_depth_m[1], border_px=8)
    assert score[True] > score[False] + 1.5 and score[True] > ref - 2.5, (score, ref)


def test_the_farthest_disparity_is_the_lowest_populated_peak_not_a_stray_match():
    from phonedeblur.dual.blind import farthest_disparity

    rng = np.random.default_rng(0)
    d = np.concatenate([rng.normal(1.0, 0.05, 3000), rng.normal(4.0, 0.1, 6000), rng.uniform(-6, 8, 200)])
    assert abs(farthest_disparity(d, 0.03) - 1.0) < 0.1
    few = np.concatenate([rng.normal(1.0, 0.05, 60), rng.normal(4.0, 0.1, 6000)])
    assert abs(farthest_disparity(few, 0.03) - 4.0) < 0.1  # 1 % at 1 px is not a surface
    assert abs(farthest_disparity(rng.uniform(0, 10, 1000), 0.5) - 1.0) < 0.2   # no peak: 10th percentile
