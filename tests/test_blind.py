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
