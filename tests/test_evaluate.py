"""Offline evaluation: numbers against truth, oracle and baselines; one self-contained HTML report."""

from __future__ import annotations

import base64
import json
import re
from dataclasses import replace

import numpy as np
import pytest

from phonedeblur.cli import main
from phonedeblur.evaluate import METHODS, EvalConfig, evaluate_session, overall
from phonedeblur.pipeline import PipelineConfig
from phonedeblur.recording import write_session
from phonedeblur.simulate import ShakeConfig, SimConfig, simulate_session

# 17 frames: with 14 the sync's cross-validation (5 blocks of 2-3 pairs) leaves focal ±0.58 % and
# refuses `good` (2σ must be within 1 %); the multi-frame check below needs a good sync
CFG = replace(SimConfig(), width=240, height=160, focal_px=250.0, n_frames=17, latent_frames=1,
              shake=ShakeConfig(shake_scale=4.0))


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    session, enc = simulate_session("coffee", CFG, rng=5)
    path = tmp_path_factory.mktemp("eval") / "coffee.mcap"
    write_session(path, session, encoded_frames=enc)
    return session, path


def test_evaluate_session_scores_every_method(recording):
    session, _ = recording
    numbers, images = evaluate_session(session, EvalConfig(pipeline=replace(PipelineConfig(), helpers=2)))
    m = numbers["methods"]
    assert set(m) == set(METHODS)
    assert numbers["sequence"] in session.truth.latent
    for name in METHODS:
        assert np.isfinite(m[name]["psnr"]) and 0 < m[name]["ssim"] <= 1
    assert m["single"]["psnr"] > m["blurred"]["psnr"]
    assert m["multi"]["psnr"] > m["oracle_multi"]["psnr"] - 1.0
    assert abs(numbers["sync"]["errors"]["td_error_ms"]) < 2.0
    assert images["truth"].shape == session.frames[0].image.shape
    assert set(numbers["timings_s"]) >= {"kernels", "deconv_main", "align", "multiframe", "total"}


def test_evaluate_cli_writes_a_self_contained_report(recording, tmp_path, capsys):
    _, path = recording
    report = tmp_path / "r.html"
    assert main(["evaluate", str(path), "--report", str(report), "--helpers", "2", "--no-baselines"]) == 0
    html = report.read_text()
    assert "<img" in html and "http://" not in html and "https://" not in html  # opens offline
    imgs = re.findall(r"base64,([A-Za-z0-9+/=]+)", html)
    assert len(imgs) >= 4 and all(base64.b64decode(b)[:4] == b"\x89PNG" or base64.b64decode(b)[:3] == b"\xff\xd8\xff"
                                  for b in imgs)
    data = json.loads(report.with_suffix(".json").read_text())
    assert data["overall"]["multi"]["sessions"] == 1
    assert "time per stage" in html and "oracle_multi" in html


def test_overall_means():
    per = [{"methods": {"blurred": {"psnr": 20.0}, "multi": {"psnr": 30.0}}},
           {"methods": {"blurred": {"psnr": 22.0}}}]
    o = overall(per)
    assert o["blurred"] == {"psnr": 21.0, "sessions": 2}
    assert o["multi"] == {"psnr": 30.0, "sessions": 1}


def test_sessions_without_truth_get_sharpness_only(recording):
    session, _ = recording
    numbers, _ = evaluate_session(replace(session, truth=None),
                                  EvalConfig(pipeline=replace(PipelineConfig(), helpers=1), baselines=False))
    assert not numbers["has_truth"] and "errors" not in numbers["sync"]
    assert set(numbers["methods"]) == {"blurred", "single", "multi"}
    assert all("psnr" not in v and v["sharpness"] > 0 for v in numbers["methods"].values())
    assert numbers["methods"]["single"]["sharpness"] > numbers["methods"]["blurred"]["sharpness"]


def test_a_failed_sync_is_reported_not_fatal(recording):
    session, _ = recording
    short = replace(session, frames=session.frames[5:9], truth=None)
    numbers, _ = evaluate_session(short, EvalConfig(pipeline=replace(PipelineConfig(), helpers=1), baselines=False))
    assert numbers["sync"]["failed"] and "Refusing" in numbers["sync"]["failed"]
    assert numbers["sync"]["calibration"]["source"] == "nominal"


def test_sharpness_ranks_blur_below_truth_despite_noise(recording):
    from phonedeblur.metrics import sharpness

    session, _ = recording
    seq = next(iter(session.truth.latent))
    blurred = session.frames[seq].image
    truth = session.truth.latent[seq]
    noisy_truth = np.clip(truth + np.random.default_rng(0).normal(0, 4, truth.shape), 0, 255).astype(np.uint8)
    assert sharpness(blurred) < sharpness(truth)
    assert sharpness(blurred) < sharpness(noisy_truth)
    assert abs(sharpness(noisy_truth) - sharpness(truth)) < 0.2 * sharpness(truth)
