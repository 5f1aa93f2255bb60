"""Deblurred frames as a video (phonedeblur.video, ``deblur --all --video``): written by PyAV, read back."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from phonedeblur.errors import ValidationError
from phonedeblur.metrics import psnr
from phonedeblur.video import TIME_BASE, flicker, nominal_rate, read_video, write_video


def _frames(n=5, h=47, w=65, seed=1):
    rs = np.random.default_rng(seed)
    base = cv2.GaussianBlur(rs.random((h + 8 * n, w + 8 * n, 3)).astype(np.float32), (0, 0), 3.0)
    base = (base - base.min()) / (base.max() - base.min())
    return [(255 * base[2 * i:2 * i + h, 3 * i:3 * i + w]).astype(np.uint8) for i in range(n)]


def test_write_video_round_trip_keeps_each_frame_and_its_time(tmp_path):
    frames = _frames()
    t = np.array([0, 33_366_667, 66_733_333, 133_466_667, 166_833_333], np.int64) + 5_000_000_000  # a skipped frame
    rec = write_video(tmp_path / "v.mp4", frames, t)
    assert (rec.width, rec.height, rec.padded, rec.frames) == (66, 48, (1, 1), 5)
    assert rec.rate_hz == pytest.approx(29.97, abs=0.01) and rec.duration_s == pytest.approx(0.1668, abs=1e-4)
    got, pts = read_video(tmp_path / "v.mp4")
    assert len(got) == 5 and got[0].shape == (48, 66, 3)
    # each frame at its own time (the gap of the skipped frame kept), to the time base
    assert np.all(np.abs(pts - (t - t[0])) <= float(TIME_BASE) * 1e9 / 2 + 1)
    for a, b in zip(frames, got):
        assert psnr(b[:47, :65], a) > 30            # crf 16, 4:2:0 chroma of random colours: close to the input
        d = lambda x, y: np.abs(x.astype(int) - y.astype(int)).mean()  # noqa: E731
        assert d(b[47, :65], a[46]) < 0.5 * d(a[26], a[46])             # padding repeats the last row
        assert d(b[:47, 65], a[:, 64]) < 0.5 * d(a[:, 44], a[:, 64])    # ... and the last column
    grey = [cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in frames[:2]]
    rec = write_video(tmp_path / "g.mkv", grey, t[:2])
    got, _ = read_video(tmp_path / "g.mkv")
    assert len(got) == 2 and psnr(cv2.cvtColor(got[1], cv2.COLOR_RGB2GRAY)[:47, :65], grey[1]) > 35


def test_write_video_refuses_bad_input(tmp_path):
    f = _frames(2)
    with pytest.raises(ValidationError, match="no frame"):
        write_video(tmp_path / "a.mp4", [], [])
    with pytest.raises(ValidationError, match="increase"):
        write_video(tmp_path / "a.mp4", f, [10, 10])
    with pytest.raises(ValidationError, match="timestamps for"):
        write_video(tmp_path / "a.mp4", f, [10])
    with pytest.raises(ValidationError, match="frame 1"):
        write_video(tmp_path / "a.mp4", [f[0], f[1][:20]], [0, 1_000_000])
    with pytest.raises(ValidationError, match="frame 0"):
        write_video(tmp_path / "a.mp4", [f[0].astype(np.float32), f[1]], [0, 1_000_000])
    with pytest.raises(ValidationError, match="unknown video type"):
        write_video(tmp_path / "a.avi", f, [0, 1_000_000])
    with pytest.raises(ValidationError, match="crf"):
        write_video(tmp_path / "a.mp4", f, [0, 1_000_000], crf=99)
    assert not list(tmp_path.iterdir())


def test_flicker_and_nominal_rate():
    a = np.zeros((4, 4), np.uint8)
    assert flicker([a, a, a]) == 0.0
    assert flicker([a, a + 2, a + 6]) == pytest.approx(3.0)       # (2 + 4) / 2
    with pytest.raises(ValidationError):
        flicker([a])
    with pytest.raises(ValidationError):
        flicker([a, np.zeros((3, 4), np.uint8)])
    assert float(nominal_rate([0, 40_000_000, 80_000_000, 200_000_000])) == pytest.approx(25.0)
    assert nominal_rate([0]) == 30


def test_deblur_all_writes_the_frames_as_a_video(small_recording, tmp_path, capsys):
    from phonedeblur.cli import main

    out, video = tmp_path / "all", tmp_path / "all.mp4"
    argv = ["deblur", str(small_recording), "-o", str(out), "--all", "--video", str(video), "--sync", "recording",
            "--helpers", "0", "--json"]
    assert main(argv) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["video"]["frames"] == len(summary["frames"]) == 6 and summary["video"]["path"] == str(video)
    got, pts = read_video(video)
    assert len(got) == 6 and np.all(np.diff(pts) > 0)
    for fr, img in zip(summary["frames"], got):
        png = cv2.imread(fr["output"], cv2.IMREAD_UNCHANGED)
        png = cv2.cvtColor(png, cv2.COLOR_BGR2RGB) if png.ndim == 3 else cv2.cvtColor(png, cv2.COLOR_GRAY2RGB)
        assert psnr(img[:png.shape[0], :png.shape[1]], png) > 33
    assert not list(tmp_path.glob(".*partial*"))
    # the video exists: refused without --force before anything is deblurred
    argv[3] = str(tmp_path / "again")
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "--video" in err and "exists" in err and not (tmp_path / "again").exists()
    # --video without --all, or with an unknown type: refused with what and where
    assert main(["deblur", str(small_recording), "-o", str(tmp_path / "x.png"), "--video", str(tmp_path / "x.mp4"),
                 "--sync", "recording"]) == 2
    assert "--video needs --all" in capsys.readouterr().err
    assert main(["deblur", str(small_recording), "-o", str(tmp_path / "d"), "--all", "--video",
                 str(tmp_path / "x.avi"), "--sync", "recording"]) == 2
    assert "unknown or missing file type" in capsys.readouterr().err
