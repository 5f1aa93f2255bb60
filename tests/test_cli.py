"""The command line, run in-process: simulate → info → deblur, and errors."""

from __future__ import annotations

import json
import shutil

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


# --------------------------------------------------------------------------- boundary (#23.4, #23.5)
def _code(argv, capsys):
    """Exit code and stderr of ``phonedeblur ARGV`` run in-process (usage errors exit)."""
    try:
        code = main(argv)
    except SystemExit as e:
        code = e.code
    err = capsys.readouterr().err
    return code, err


def _bad_cases(rec, tmp):
    """(argv, text the message must hold) for bad arguments; each must fail before any work."""
    missing = str(tmp / "no" / "such" / "dir" / "out.mcap")
    return [
        (["simulate", "-o", missing], "does not exist"),
        (["simulate", "-o", str(tmp)], "is a directory"),
        (["simulate", "-o", str(tmp / "x.txt")], "file type"),
        (["simulate", "-o", str(tmp / "a.mcap"), "--frames", "0"], "--frames"),
        (["simulate", "-o", str(tmp / "a.mcap"), "--fps", "0"], "--fps"),
        (["simulate", "-o", str(tmp / "a.mcap"), "--fps", "nan"], "--fps"),
        (["simulate", "-o", str(tmp / "a.mcap"), "--jpeg-quality", "500"], "--jpeg-quality"),
        (["simulate", "-o", str(tmp / "a.mcap"), "--width", "-3"], "--width"),
        (["deblur", rec, "-o", str(tmp / "out")], "file type"),
        (["deblur", rec, "-o", str(tmp / "out.xyz")], "file type"),
        (["deblur", rec, "-o", str(tmp / "o.png"), "--time", "1e30"], "--time"),
        (["deblur", rec, "-o", str(tmp / "o.png"), "--time", "nan"], "--time"),
        (["deblur", rec, "-o", str(tmp / "o.png"), "--gamma", "0"], "--gamma"),
        (["deblur", rec, "-o", str(tmp / "o.png"), "--frame", "-1"], "--frame"),
        (["deblur", rec, "-o", missing.replace(".mcap", ".png")], "does not exist"),
        (["deblur", rec, "-o", str(tmp / "o.png"), "--single-out", str(tmp / "s.bad")], "file type"),
        (["rectify", rec, "-o", rec], "is the input"),
        (["rectify", rec, "-o", str(tmp / "r.mcap"), "--readout-ms", "-1"], "--readout-ms"),
        (["rectify", rec, "-o", str(tmp / "r.mcap"), "--frame", "-1"], "--frame"),
        (["replay", rec, "--record", rec], "is the input"),
        (["replay", rec, "--record", str(tmp / "x.mcap"), "--flush-interval", "-1"], "--flush-interval"),
        (["replay", rec, "--speed", "nan"], "--speed"),
        (["replay", rec, "--deblur-dir", rec], "is the input"),
        (["replay", rec, "--deblur-dir", str(tmp / "f.mcap"), "--record", str(tmp / "f.mcap")], "another output"),
        (["live", "--port", "loop://", "--duration", "-1"], "--duration"),
        (["live", "--port", "loop://", "--duration", "nan"], "--duration"),
        (["live", "--port", "loop://", "--record", missing], "does not exist"),
        (["stream", rec, "--port", "socket://127.0.0.1:99999"], "port must be"),
        (["stream", rec, "--port", "pty", "--chunk-bytes", "0"], "--chunk-bytes"),
        (["stream", rec, "--port", "loop://"], "loop://"),
        (["import", rec, "-o", rec], "is the input"),
        (["import", rec, "-o", str(tmp / "i.mcap"), "--quality", "500"], "--quality"),
        (["import", rec, "-o", str(tmp / "i.mcap"), "--step", "0"], "--step"),
        (["sync", rec, "-o", rec], "is the input"),
        (["sync", rec, "--search-ms", "0"], "--search-ms"),
        (["calibrate", rec, "--save-profile", rec], "is the input"),
        (["calibrate", rec, "--save-profile", str(tmp / "p.txt")], "file type"),
        (["calibrate", rec, "--save-profile", missing.replace(".mcap", ".json")], "does not exist"),
        (["calibrate", rec, "--save-profile", str(tmp)], "is a directory"),
        (["calibrate", rec, "--min-pairs", "1"], "--min-pairs"),
        (["evaluate", rec, "--report", str(tmp / "r.txt")], "file type"),
        (["evaluate", rec, "--report", missing.replace(".mcap", ".html")], "does not exist"),
    ]


def test_bad_arguments_fail_at_the_boundary_with_a_message(small_recording, tmp_path, capsys):
    """Was: 28 of 86 bad-argument cases gave a traceback (some only after the whole
    computation) and others were accepted. Each now fails before any work: a usage error
    (64) naming the option, or a refused output (2) naming the path; nothing is written."""
    rec = str(tmp_path / "rec.mcap")
    shutil.copy(small_recording, rec)
    before = open(rec, "rb").read()
    work = tmp_path / "work"
    work.mkdir()
    for argv, text in _bad_cases(rec, work):
        code, err = _code(argv, capsys)
        assert code in (2, 64), (argv, code, err)
        assert "Traceback" not in err and text in err, (argv, err)
    assert open(rec, "rb").read() == before            # no input was touched
    assert sorted(p.name for p in work.iterdir()) == []  # and nothing was written


def test_outputs_never_overwrite_without_force_and_are_renamed_into_place(small_recording, tmp_path, capsys):
    """Was: `replay r.mcap --record r.mcap` truncated the source, `rectify REC -o REC`
    replaced it silently. Now an existing output needs --force, and is replaced only by a
    complete file (temporary file + rename)."""
    out = tmp_path / "s.mcap"
    args = ["simulate", "-o", str(out), "--width", "64", "--height", "48", "--frames", "3", "--latent-frames", "1"]
    assert main(args) == 0
    first = out.read_bytes()
    code, err = _code(args + ["--seed", "1"], capsys)
    assert code == 2 and "--force" in err and out.read_bytes() == first
    assert main(args + ["--seed", "1", "--force"]) == 0
    assert out.read_bytes() != first and not list(tmp_path.glob(".*partial*"))
    rect = tmp_path / "r.mcap"
    assert main(["rectify", str(out), "-o", str(rect), "--backend", "cpu"]) == 0
    code, err = _code(["rectify", str(out), "-o", str(rect), "--backend", "cpu"], capsys)
    assert code == 2 and "exists" in err


def test_calibrate_never_overwrites_a_profile_without_force(small_recording, tmp_path, capsys):
    prof = tmp_path / "phone.json"
    prof.write_text("{}")
    code, err = _code(["calibrate", str(small_recording), "--save-profile", str(prof)], capsys)
    assert code == 2 and "exists" in err and "--force" in err and prof.read_text() == "{}"


def test_a_symlink_to_the_input_is_the_input(small_recording, tmp_path, capsys):
    rec = tmp_path / "rec.mcap"
    shutil.copy(small_recording, rec)
    link = tmp_path / "alias.mcap"
    link.symlink_to(rec)
    before = rec.read_bytes()
    code, err = _code(["replay", str(rec), "--record", str(link), "--force", "--no-sync", "--quiet"], capsys)
    assert code == 2 and "is the input" in err and rec.read_bytes() == before


def test_deblur_human_summary_says_the_calibration_decision(small_recording, tmp_path, capsys):
    out = tmp_path / "h.png"
    assert main(["deblur", str(small_recording), "-o", str(out), "--frame", "2", "--sync", "recording",
                 "--helpers", "0"]) == 0
    text = capsys.readouterr().out
    assert "calib     forced" in text and "used as it is" in text and out.is_file()
    assert main(["deblur", str(small_recording), "-o", str(out), "--frame", "2", "--sync", "recording",
                 "--helpers", "0", "--json", "--force"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["calibration_decision"].startswith("forced") and {"td_ms", "std"} <= set(summary["calibration"])


def test_deblur_lambda_auto_cross_validates_frames_decoded_from_a_video(small_sim, tmp_path, capsys):
    """``--lambda auto`` (the default) cross-validates λ where the importer recorded a source
    video (``import.video``) and keeps the noise rule elsewhere; ``--lambda rule`` overrides."""
    from dataclasses import replace

    from phonedeblur.recording import write_session
    session, encoded = small_sim
    rec = tmp_path / "from_video.mcap"
    write_session(rec, replace(session, metadata={**session.metadata, "import.video": "clip.mp4"}),
                  encoded_frames=encoded)
    base = ["--frame", "2", "--sync", "recording", "--helpers", "1", "--json", "--force"]
    assert main(["deblur", str(rec), "-o", str(tmp_path / "a.png"), *base]) == 0
    assert json.loads(capsys.readouterr().out)["lambda_choice"]["helpers"] >= 1
    assert main(["deblur", str(rec), "-o", str(tmp_path / "a.png"), *base, "--lambda", "rule"]) == 0
    assert json.loads(capsys.readouterr().out)["lambda_choice"] is None
    plain = tmp_path / "camera.mcap"
    write_session(plain, session, encoded_frames=encoded)
    assert main(["deblur", str(plain), "-o", str(tmp_path / "a.png"), *base]) == 0
    assert json.loads(capsys.readouterr().out)["lambda_choice"] is None
    assert main(["deblur", str(rec), "-o", str(tmp_path / "a.png"), *base[:-2], "--force"]) == 0
    assert "frames decoded from the video clip.mp4" in capsys.readouterr().out


def test_deblur_refine_calibration_reports_what_it_did(small_recording, tmp_path, capsys):
    """``--refine-calibration`` runs the cross-frame refinement and says whether it used it,
    what the search found and which prior one-sigmas were assumed; without the flag (or
    without helpers) there is no refinement record."""
    out = tmp_path / "r.png"
    base = ["deblur", str(small_recording), "-o", str(out), "--frame", "2", "--sync", "recording", "--force"]
    assert main(base + ["--helpers", "2", "--refine-calibration", "--json"]) == 0
    rec = json.loads(capsys.readouterr().out)["refinement"]
    assert isinstance(rec["accepted"], bool) and rec["reason"] and set(rec["moved"]) == {"focal_pct", "td_ms", "readout_ms"}
    assert main(base + ["--helpers", "2", "--refine-calibration"]) == 0
    text = capsys.readouterr().out
    assert ("refine    used:" if rec["accepted"] else "refine    not used") in text
    assert main(base + ["--helpers", "2", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["refinement"] is None
    assert main(base + ["--helpers", "0", "--refine-calibration", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["refinement"] is None


def test_deblur_lambda_cross_reports_its_choice_or_says_it_had_no_helper(small_recording, tmp_path, capsys):
    out = tmp_path / "l.png"
    base = ["deblur", str(small_recording), "-o", str(out), "--frame", "2", "--sync", "recording", "--lambda", "cross"]
    assert main(base + ["--helpers", "1", "--json"]) == 0
    ch = json.loads(capsys.readouterr().out)["lambda_choice"]
    assert ch["helpers"] >= 1 and ch["lam"] == pytest.approx(ch["factor"] * ch["lam_rule"])
    assert len(ch["scores"]) == len(ch["factors"]) >= 2 and ch["minimum"] in ch["factors"]
    assert main(base + ["--helpers", "1", "--force"]) == 0
    text = capsys.readouterr().out
    assert f"×{ch['minimum']:g}" in text and (("the edge of the factors tried" in text) == ch["at_edge"])
    assert main(base + ["--helpers", "0", "--force"]) == 0
    assert "--lambda cross, but no usable helper frame" in capsys.readouterr().out
