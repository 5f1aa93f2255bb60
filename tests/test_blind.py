"""Blind rolling-shutter deblurring (seed 000): the MDF machinery, the estimate, the Γ prior, the CLI.

All measured against the simulator's ground truth on small frames (160×160, wide field of
view, 20 ms readout, ~15 px blur), one session and one blind run shared by the module.
"""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from phonedeblur.blind import (BlindConfig, MDF, block_overlap_weights, block_rows, deblur_frame_blind, mdf_blur,
                               mdf_from_track, refine_mdf)
from phonedeblur.blind.compare import aligned_psnr, kernel_ncc
from phonedeblur.blind.estimate import _prior_matrix
from phonedeblur.cli import main
from phonedeblur.kernels import pose_overlap, render_kernel
from phonedeblur.metrics import psnr
from phonedeblur.model import GyroSeries
from phonedeblur.motion import orientation_track
from phonedeblur.recording import write_session
from phonedeblur.response import GammaResponse
from phonedeblur.simulate import ShakeConfig, SimConfig, simulate_session

SIZE = 160


@pytest.fixture(scope="module")
def case():
    cfg = SimConfig(width=SIZE, height=SIZE, n_frames=3, focal_px=0.875 * SIZE, readout_ns=20_000_000,
                    shake=ShakeConfig(shake_scale=20.0), gyro_margin_ns=200_000_000)
    s, enc = simulate_session("coffee", cfg, rng=1000)
    t = s.truth
    track = orientation_track(t.gyro, t.calibration, s.device.R_cam_imu)
    f = s.frames[1]
    K = s.camera_for(t.calibration).K
    truth = mdf_from_track(track, K, f, t.calibration.readout_ns, source="truth")
    blind = deblur_frame_blind(s, 1)
    blockwise = deblur_frame_blind(s, 1, BlindConfig(prior_weight=0.0))
    return dict(session=s, encoded=enc, track=track, frame=f, K=K, truth=truth, blind=blind, blockwise=blockwise)


def _centre(m: MDF, b: int) -> tuple[float, float]:
    return ((m.width - 1) / 2, 0.5 * (m.blocks[b, 0] + m.blocks[b, 1] - 1))


def test_blocks_follow_the_gamma_rule():
    blocks = block_rows(480, 30_000_000, 25_000_000, 0.8)
    heights = blocks[:, 1] - blocks[:, 0]
    assert blocks[0, 0] == 0 and blocks[-1, 1] == 480 and np.all(blocks[1:, 0] == blocks[:-1, 1])
    assert np.all(pose_overlap(heights, 30_000_000, 25_000_000, 480) >= 0.8)
    assert pose_overlap(heights.max() * 1.5, 30_000_000, 25_000_000, 480) < 0.8   # not needlessly small
    G = block_overlap_weights(blocks, 30_000_000, 25_000_000, 480)
    assert np.all(np.diff(G[0, 1:]) <= 0) and G[0, 1] < 1 and np.all(np.tril(G) == 0)   # decays with distance


def test_prior_is_the_seed_sum_as_a_psd_quadratic_form(rng=np.random.default_rng(0)):
    G = block_overlap_weights(block_rows(400, 30e6, 33e6), 30e6, 33e6, 400)
    Q = _prior_matrix(G)
    w = rng.random((len(G), 50))
    direct = sum(G[i, j] ** 2 * np.sum((w[i] - w[j]) ** 2) for i in range(len(G)) for j in range(i + 1, len(G)))
    assert np.isclose(np.einsum("ij,ik,jk->", Q, w, w), direct)
    assert np.linalg.eigvalsh(Q).min() > -1e-12                     # convex (seed 000, claim 2)


def test_mdf_kernels_match_the_gyro_rendered_kernels(case):
    m, f = case["truth"], case["frame"]
    for b in range(m.n_blocks):
        u, v = _centre(m, b)
        k_render = render_kernel(case["track"], case["K"], f, (u, v), readout_ns=f.readout_ns)
        assert kernel_ncc(m.kernel(b, (u, v)), k_render, max_shift_px=1) > 0.9


def test_sum_of_warps_reproduces_the_simulated_frame(case):
    resp = GammaResponse(2.2)
    L = resp.to_linear(case["session"].truth.latent[1])
    B = resp.to_linear(case["frame"].image)
    model = np.clip(mdf_blur(L, case["truth"]), 0, 1)
    assert psnr(model, np.clip(B, 0, 1), border_px=12) > psnr(np.clip(L, 0, 1), np.clip(B, 0, 1), border_px=12) + 8


def test_blind_kernels_recover_the_simulated_motion(case):
    m, r = case["truth"], case["blind"]
    delta = np.ones((1, 1), np.float32)
    got, base = [], []
    for b in range(m.n_blocks):
        c = _centre(m, b)
        got.append(kernel_ncc(r.mdf.kernel(b, c), m.kernel(b, c)))
        base.append(kernel_ncc(delta, m.kernel(b, c)))
    assert np.mean(got) > 0.7 and np.mean(got) > np.mean(base) + 0.3, (got, base)   # measured 0.80 vs 0.37


def test_blind_gains_psnr_over_the_blurred_frame(case):
    ref = case["session"].truth.latent[1]
    blurred = aligned_psnr(case["frame"].image, ref, border_px=12)[0]
    blind = aligned_psnr(case["blind"].image, ref, border_px=12)[0]
    assert blind > blurred + 0.75, (blind, blurred)                # measured +1.1 dB
    assert "focal_px" in case["blind"].assumed and "readout_ms" in case["blind"].assumed


def test_prior_ties_the_blocks(case):
    """The Γ prior's value (how far neighbouring blocks' MDFs differ) is smaller with it on,
    and the blind result beats block-wise estimation without it."""
    G = block_overlap_weights(case["truth"].blocks, case["frame"].exposure_ns, case["frame"].readout_ns, SIZE)

    def prior_value(m):
        return sum(G[i, j] ** 2 * np.sum((m.weights[i] - m.weights[j]) ** 2)
                   for i in range(m.n_blocks) for j in range(i + 1, m.n_blocks))

    assert prior_value(case["blind"].mdf) < 0.5 * prior_value(case["blockwise"].mdf)
    ref = case["session"].truth.latent[1]
    assert aligned_psnr(case["blind"].image, ref, border_px=12)[0] > \
        aligned_psnr(case["blockwise"].image, ref, border_px=12)[0] + 0.5     # measured +1.2 dB


def test_refinement_from_the_gyro_mdf_stays_near_it(case):
    m, f = case["truth"], case["frame"]
    lin = GammaResponse(2.2).to_linear(f.image)
    est = refine_mdf(lin, m, f.exposure_ns, f.readout_ns)
    assert est.mdf.source == "refined truth" and np.array_equal(est.mdf.blocks, m.blocks)
    nccs = [kernel_ncc(est.mdf.kernel(b, _centre(m, b)), m.kernel(b, _centre(m, b))) for b in range(m.n_blocks)]
    assert min(nccs) > 0.7, nccs


def test_bad_input_is_refused():
    from phonedeblur.errors import ValidationError
    with pytest.raises(ValidationError, match="prior_weight"):
        BlindConfig(prior_weight=-1)
    from phonedeblur.blind import estimate_mdf
    with pytest.raises(ValidationError, match="sides"):
        estimate_mdf(np.zeros((8, 8), np.float32), np.eye(3), 1_000_000, 0)


def test_cli_blind_and_fallback_on_a_frames_only_recording(case, tmp_path, capsys):
    """A recording with no gyro topic at all (frames, camera and calibration only, as
    ``write_session`` writes a session whose gyro is empty) is refused by the gyro paths with
    a message naming ``--blind``, and deblurred by ``--blind`` and ``--fallback blind``."""
    from phonedeblur.errors import RecordingError
    from phonedeblur.recording import TOPIC_GYRO, read_session
    s = case["session"]
    frames_only = replace(s, gyro=GyroSeries(np.zeros(0, np.int64), np.zeros((0, 3))), truth=None)
    rec = tmp_path / "frames_only.mcap"
    write_session(rec, frames_only)
    with pytest.raises(RecordingError, match="--blind"):
        read_session(rec)
    read, report = read_session(rec, require_gyro=False)
    assert TOPIC_GYRO not in report.counts and len(read.gyro) == 0 and len(read.frames) == len(s.frames)
    out = tmp_path / "gyro.png"
    assert main(["deblur", str(rec), "-o", str(out), "--frame", "1"]) == 2          # refuses without a gyro
    err = capsys.readouterr().err
    assert TOPIC_GYRO in err and "--blind" in err and "Traceback" not in err
    assert not out.exists()
    for extra in (["--blind"], ["--fallback", "blind"]):
        out = tmp_path / f"out{len(extra)}.png"
        assert main(["deblur", str(rec), "-o", str(out), "--frame", "1", "--json"] + extra) == 0
        summary = json.loads(capsys.readouterr().out)
        assert summary["method"] == "blind" and out.exists() and summary["blocks"] >= 2
        assert ("fallback" in summary["reason"]) == (extra[0] == "--fallback")
        assert "focal_px" in summary["assumed"]
    assert "frames only" in summary["reason"]


def test_cli_fallback_when_the_gyro_misses_the_frames(case, tmp_path, capsys):
    """A gyro topic whose one sample lies long after the frames: the fallback deblurs blind."""
    s = case["session"]
    t0 = s.frames[-1].timestamp_ns + 10_000_000_000
    late = replace(s, gyro=GyroSeries(np.array([t0], np.int64), np.zeros((1, 3))), truth=None)
    rec = tmp_path / "late_gyro.mcap"
    write_session(rec, late)
    out = tmp_path / "out.png"
    assert main(["deblur", str(rec), "-o", str(out), "--frame", "1", "--json", "--fallback", "blind"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["method"] == "blind" and "1 gyro samples" in summary["reason"] and out.exists()


def test_l0_latent_restores_step_edges():
    """Xu et al. 2013's L0 latent of a blurred piecewise-constant image has its step edges
    back: far closer to the sharp image and with far fewer non-zero gradients than the input."""
    import scipy.fft as sfft

    from phonedeblur.blind.latent import _psf2otf, l0_deconvolve, l0_deconvolve_tiles
    from phonedeblur.tiles import TileGrid
    rng = np.random.default_rng(3)
    S = np.full((64, 64), 0.1)
    S[16:48, 20:44] = 0.6
    S[30:40, 8:56] += 0.3
    k = np.zeros((9, 9))
    k[4, :] = 1 / 9
    B = sfft.irfft2(sfft.rfft2(S) * _psf2otf(k, S.shape), s=S.shape) + rng.normal(0, 0.003, S.shape)

    def p(a):
        return 10 * np.log10(1 / np.mean((a - S) ** 2))

    L = l0_deconvolve(B, k, 2e-3)
    assert p(L) > p(B) + 8, (p(L), p(B))                                     # measured 35.5 vs 24.9 dB
    edges = lambda a: np.mean(np.abs(np.diff(a, axis=1)) > 0.02)  # noqa: E731
    assert edges(L) < 0.5 * edges(B), (edges(L), edges(B))                   # 0.05 vs 0.19 (truth 0.02)
    Lt = l0_deconvolve_tiles(B.astype(np.float32), TileGrid.uniform(64, 64, 2, 2, 8), [[k, k], [k, k]], 2e-3)
    assert p(Lt) > p(B) + 4, (p(Lt), p(B))                                   # 30.4 dB (edges replicated, not circular)


def test_closed_form_start_spreads_the_mdf_where_a_delta_start_stays_compact(case):
    """With the true latent, the MDF step started from the patches' closed-form kernels
    matches the true kernels better than the same iterations started from a delta (the
    optimiser's no-blur bias)."""
    from phonedeblur.blind.estimate import _closed_form_start, _mdf_step, _patches, _prune_normalise
    from phonedeblur.blind.mdf import grid_indices
    m, f = case["truth"], case["frame"]
    resp = GammaResponse(2.2)
    B = resp.to_linear(f.image).mean(axis=2)
    L = resp.to_linear(case["session"].truth.latent[1]).mean(axis=2)
    cfg = BlindConfig()
    idx = np.flatnonzero(np.ones(m.weights.shape[1:], bool).ravel())
    rot = grid_indices(m.half)[idx] * m.step
    patches, _ = _patches(B, L, m.blocks, m.K, rot, cfg.patch_px)
    Q = np.zeros((m.n_blocks, m.n_blocks))
    delta = np.zeros((m.n_blocks, len(idx)))
    delta[:, np.flatnonzero((grid_indices(m.half) == 0).all(axis=1))[0]] = 1.0
    starts = {"delta": delta, "closed form": _closed_form_start(patches, m.n_blocks, len(idx), cfg.closed_form_eps)}
    ncc = {}
    for name, w0 in starts.items():
        w, _ = _mdf_step(patches, w0, Q, cfg, np.random.default_rng(0))
        est = MDF(m.K, m.width, m.height, m.blocks, m.step, m.half,
                  _prune_normalise(w.reshape(m.weights.shape), cfg.prune))
        ncc[name] = np.mean([kernel_ncc(est.kernel(b, _centre(m, b)), m.kernel(b, _centre(m, b)))
                             for b in range(m.n_blocks)])
    assert ncc["closed form"] > ncc["delta"] + 0.1 and ncc["closed form"] > 0.7, ncc


def test_the_measured_options_run_and_recover_the_motion(case):
    """The L0 latent with closed-form MDF starts and three alternations (options measured in
    docs/blind.md, off by default) still recover the motion: kernels far closer to the truth
    than a delta."""
    m, f = case["truth"], case["frame"]
    lin = GammaResponse(2.2).to_linear(f.image)
    from phonedeblur.blind import estimate_mdf
    cfg = BlindConfig(latent_prior="l0", shock_iters=0, edge_fraction=1.0, mdf_start="closed-form",
                      alternations=3, final_alternations=2, fista_restart=True, prune_components=0.02)
    est = estimate_mdf(lin, case["session"].camera.with_focal(case["session"].calibration.focal_px).K,
                       f.exposure_ns, f.readout_ns, cfg)
    delta = np.ones((1, 1), np.float32)
    got = [kernel_ncc(est.mdf.kernel(b, _centre(m, b)), m.kernel(b, _centre(m, b))) for b in range(m.n_blocks)]
    base = [kernel_ncc(delta, m.kernel(b, _centre(m, b))) for b in range(m.n_blocks)]
    assert np.mean(got) > np.mean(base) + 0.2, (got, base)                  # measured 0.68 vs 0.37
    from phonedeblur.errors import ValidationError
    with pytest.raises(ValidationError, match="latent_prior"):
        BlindConfig(latent_prior="tv")


def test_with_the_true_latent_the_mdf_step_recovers_the_kernels(case):
    """The MDF step alone (the simulator's sharp latent in place of the latent step, over the
    whole pyramid from a delta) recovers the true kernels; the wrong-sized latent is refused."""
    from phonedeblur.blind import estimate_mdf
    from phonedeblur.errors import ValidationError
    m, f, s = case["truth"], case["frame"], case["session"]
    resp = GammaResponse(2.2)
    lin = resp.to_linear(f.image)
    L = resp.to_linear(s.truth.latent[1]).mean(axis=2)
    K = s.camera.with_focal(s.calibration.focal_px).K
    est = estimate_mdf(lin, K, f.exposure_ns, f.readout_ns, BlindConfig(shock_iters=0, edge_fraction=1.0),
                       fixed_latent=L)
    got = [kernel_ncc(est.mdf.kernel(b, _centre(m, b)), m.kernel(b, _centre(m, b))) for b in range(m.n_blocks)]
    assert np.mean(got) > 0.85, got                                          # measured 0.88 (0.76-0.94)
    blind = [kernel_ncc(case["blind"].mdf.kernel(b, _centre(m, b)), m.kernel(b, _centre(m, b)))
             for b in range(m.n_blocks)]
    assert np.mean(got) > np.mean(blind) + 0.03, (got, blind)                # blind 0.80
    with pytest.raises(ValidationError, match="fixed_latent"):
        estimate_mdf(lin, K, f.exposure_ns, f.readout_ns, BlindConfig(), fixed_latent=L[:-1])


def test_masked_data_term_gradient_and_recovery(case):
    """The masked (exact linear-convolution) data term: its gradient matches finite
    differences of its objective, and with the true latent it recovers the kernels as the
    circular one does."""
    import scipy.fft as sfft

    from phonedeblur.blind.estimate import _data_grad, _patches
    from phonedeblur.blind.mdf import grid_indices
    m, f, s = case["truth"], case["frame"], case["session"]
    resp = GammaResponse(2.2)
    B = resp.to_linear(f.image).mean(axis=2)
    L = resp.to_linear(s.truth.latent[1]).mean(axis=2)
    half = np.array([3, 3, 1])
    rot = grid_indices(half) * m.step
    patches, _ = _patches(B, L, m.blocks, m.K, rot, 80, masked=True)
    rng = np.random.default_rng(1)
    w = rng.random((m.n_blocks, len(rot)))

    def objective(w):
        tot = 0.0
        for p in patches:
            k = np.zeros(p.shape[0] * p.shape[1])
            k[p.map] = p.P @ w[p.block]
            R = sfft.irfft2(p.FL * sfft.rfft2(k.reshape(p.shape))[None], s=p.shape, axes=(1, 2)) * p.M[None] - p.Bm
            tot += float((R ** 2).sum())
        return tot

    g = _data_grad(patches, w)
    for b, i in ((0, 3), (1, 20), (m.n_blocks - 1, len(rot) - 1)):
        e = np.zeros_like(w)
        e[b, i] = 1e-5
        fd = (objective(w + e) - objective(w - e)) / 2e-5
        assert abs(fd - g[b, i]) <= 1e-4 * max(abs(fd), 1e-3), (b, i, fd, g[b, i])
    from phonedeblur.blind import estimate_mdf
    K = s.camera.with_focal(s.calibration.focal_px).K
    est = estimate_mdf(resp.to_linear(f.image), K, f.exposure_ns, f.readout_ns,
                       BlindConfig(shock_iters=0, edge_fraction=1.0, data_term="masked"), fixed_latent=L)
    got = [kernel_ncc(est.mdf.kernel(b, _centre(m, b)), m.kernel(b, _centre(m, b))) for b in range(m.n_blocks)]
    assert np.mean(got) > 0.85, got                                          # measured 0.88


def test_edge_usefulness_is_high_on_an_edge_and_low_on_texture():
    """Xu & Jia's r-map: a lone step edge scores near 1, a fine checkerboard near 0."""
    from phonedeblur.blind.estimate import edge_usefulness
    img = np.zeros((64, 64), np.float32)
    img[:, 32:] = 1.0
    checker = (np.indices((64, 64)).sum(axis=0) % 2).astype(np.float32)
    img[:, :16] = checker[:, :16]
    r = edge_usefulness(img, 5)
    assert r[32, 31] > 0.5, r[32, 31]
    assert r[32, 8] < 0.2, r[32, 8]
