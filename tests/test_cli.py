"""The command line, run in-process: simulate → info → deblur, and errors."""

from __future__ import annotations

import json

import cv2
import pytest

from phonedeblur.cli import main


def test_info_json(small_recording, capsys):
    assert main(["info", str(small_recording), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["frames"]["count"] == 6
    assert s["frames"]["rate_hz"] == pytest.approx(30.0, rel=1e-3)
    assert s["gyro"]["rate_hz"] == pytest.approx(200.0, rel=1e-3)
    assert s["topics"]["/camera/image"] == 6
    assert s["ground_truth"]["latent_images"] == 6
    assert not s["truncated"]


def test_info_text(small_recording, capsys):
    assert main(["info", str(small_recording)]) == 0
    out = capsys.readouterr().out
    assert "/imu/gyro" in out and "200.0 Hz" in out and "30.00 Hz" in out


def test_simulate_then_deblur(tmp_path, capsys):
    rec = tmp_path / "s.mcap"
    assert main(["simulate", "-o", str(rec), "--width", "96", "--height", "64", "--focal-px", "90",
                 "--frames", "3", "--seed", "5"]) == 0
    out = tmp_path / "d.png"
    # three frames are too few for the sync: it refuses, saying why
    assert main(["deblur", str(rec), "-o", str(out), "--frame", "1"]) == 2
    assert "sync failed" in capsys.readouterr().err
    assert not out.exists()
    assert main(["deblur", str(rec), "-o", str(out), "--frame", "1", "--sync", "recording", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["calibration"]["source"] == "nominal" and len(summary["helpers"]) == 2
    img = cv2.imread(str(out))
    assert img.shape == (64, 96, 3)


def test_errors_exit_nonzero_with_a_message(tmp_path, capsys):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"nope")
    assert main(["info", str(bad)]) == 2
    assert "not an MCAP" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["deblur"])
    assert e.value.code != 0


def test_deblur_all_sharpest_and_time(small_recording, tmp_path, capsys):
    base = ["--sync", "recording", "--helpers", "0", "--json"]
    outdir = tmp_path / "all"
    assert main(["deblur", str(small_recording), "-o", str(outdir), "--all"] + base) == 0
    summary = json.loads(capsys.readouterr().out)
    assert len(summary) == 6 and len(list(outdir.glob("frame_*.png"))) == 6
    assert main(["deblur", str(small_recording), "-o", str(tmp_path / "s.png"), "--sharpest"] + base) == 0
    sharp = json.loads(capsys.readouterr().out)
    assert 0 <= sharp["frame_index"] < 6
    from phonedeblur.recording import read_session

    s, _ = read_session(small_recording)
    t = s.frames[4].mid_exposure_ns() * 1e-9
    assert main(["deblur", str(small_recording), "-o", str(tmp_path / "t.png"), "--time", f"{t:.6f}"] + base) == 0
    assert json.loads(capsys.readouterr().out)["frame_index"] == 4
    assert main(["deblur", str(small_recording), "-o", str(tmp_path / "x.png"), "--frame", "99"] + base) == 2
    assert "out of range" in capsys.readouterr().err


def test_deblur_human_summary_says_the_calibration_decision(small_recording, tmp_path, capsys):
    out = tmp_path / "h.png"
    assert main(["deblur", str(small_recording), "-o", str(out), "--frame", "2", "--sync", "recording",
                 "--helpers", "0"]) == 0
    text = capsys.readouterr().out
    assert "calib     forced" in text and "used as it is" in text and out.is_file()
    assert main(["deblur", str(small_recording), "-o", str(out), "--frame", "2", "--sync", "recording",
                 "--helpers", "0", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["calibration_decision"].startswith("forced") and {"td_ms", "std"} <= set(summary["calibration"])
