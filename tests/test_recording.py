"""Recording format: round trip, truncation, corruption, foreign files, independent validator."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st
from mcap.reader import make_reader
from mcap.writer import Writer

from phonedeblur.errors import RecordingError, UnsupportedVersionError
from phonedeblur.recording import (
    TOPIC_GYRO,
    RecordingWriter,
    ReadReport,
    iter_raw_messages,
    jpeg_quality,
    read_session,
    write_session,
)


def _message_ends(path: Path) -> list[tuple[int, bytes]]:
    """(end offset, data) of every message, found with the mcap library's own reader."""
    data = path.read_bytes()
    out, pos = [], 0
    with open(path, "rb") as f:
        for _, _, msg in make_reader(f).iter_messages(log_time_order=False):
            at = data.find(msg.data, pos)
            assert at >= 0
            pos = at + len(msg.data)
            out.append((pos, msg.data))
    return out


def test_round_trip_png_is_bit_identical(small_session, tmp_path):
    path = tmp_path / "png.mcap"
    write_session(path, small_session, encoding="png")
    s2, report = read_session(path)
    assert not report.truncated and not report.problems
    assert len(s2.frames) == len(small_session.frames)
    for a, b in zip(small_session.frames, s2.frames):
        assert (a.sequence, a.timestamp_ns, a.exposure_ns, a.readout_ns) == (b.sequence, b.timestamp_ns, b.exposure_ns, b.readout_ns)
        assert a.image.dtype == b.image.dtype and np.array_equal(a.image, b.image)
    assert np.array_equal(s2.gyro.timestamps_ns, small_session.gyro.timestamps_ns)
    assert np.array_equal(s2.gyro.omega_rad_s, small_session.gyro.omega_rad_s)
    assert np.array_equal(s2.camera.K, small_session.camera.K)
    assert np.array_equal(s2.device.R_cam_imu, small_session.device.R_cam_imu)
    assert s2.calibration.td_ns == small_session.calibration.td_ns
    t1, t2 = small_session.truth, s2.truth
    assert t2.calibration.td_ns == t1.calibration.td_ns and t2.calibration.readout_ns == t1.calibration.readout_ns
    assert np.array_equal(t2.calibration.bias_rad_s, t1.calibration.bias_rad_s)
    assert np.array_equal(t2.gyro.timestamps_ns, t1.gyro.timestamps_ns)
    for k in t1.latent:
        assert np.array_equal(t1.latent[k], t2.latent[k])


def test_jpeg_round_trip_keeps_the_encoded_bytes(small_sim, small_recording):
    session, encoded = small_sim
    s2, _ = read_session(small_recording)
    for a, b in zip(session.frames, s2.frames):
        assert np.array_equal(a.image, b.image)  # the session holds the decoded JPEG
    blobs = small_recording.read_bytes()
    assert all(e in blobs for e in encoded)


def test_jpeg_quality_is_read_from_the_quantisation_table(small_sim, small_recording, tmp_path, small_session):
    import cv2
    img = np.random.default_rng(0).integers(0, 255, (40, 48, 3), dtype=np.uint8)
    for q in (30, 50, 75, 80, 90, 92, 95, 98):
        data = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, q])[1].tobytes()
        assert abs(jpeg_quality(data) - q) <= 1, q
        assert jpeg_quality(data[:12]) is None                     # cut before the table
    assert jpeg_quality(cv2.imencode(".png", img)[1].tobytes()) is None
    session, _ = small_sim
    s2, _ = read_session(small_recording)
    assert all(f.jpeg_quality == session.frames[0].jpeg_quality is not None for f in s2.frames)
    path = tmp_path / "png.mcap"
    write_session(path, small_session, encoding="png")
    assert all(f.jpeg_quality is None for f in read_session(path)[0].frames)


@pytest.mark.parametrize("fraction", [0.05, 0.3, 0.5, 0.77, 0.999])
def test_truncated_file_keeps_every_complete_message(small_recording, tmp_path, fraction):
    ends = _message_ends(small_recording)
    data = small_recording.read_bytes()
    cut = int(len(data) * fraction)
    path = tmp_path / "cut.mcap"
    path.write_bytes(data[:cut])
    report = ReadReport(str(path))
    got = [m.data for m in iter_raw_messages(path, report)]
    expected = [d for end, d in ends if end <= cut]
    assert report.truncated
    assert got == expected
    if fraction >= 0.3:
        session, report = read_session(path)
        assert report.truncated and 0 < len(session.frames) <= 6


def test_truncated_before_content_is_a_clear_error(small_recording, tmp_path):
    path = tmp_path / "tiny.mcap"
    path.write_bytes(small_recording.read_bytes()[:40])
    with pytest.raises(RecordingError, match="truncated"):
        read_session(path)


def test_corrupted_chunk_is_dropped_and_reported(small_sim, tmp_path):
    src = tmp_path / "small_chunks.mcap"
    write_session(src, small_sim[0], encoded_frames=small_sim[1], chunk_size=16 * 1024)
    data = bytearray(src.read_bytes())
    ends = _message_ends(src)
    # flip one byte inside the image data of the middle frame
    i = len(ends) // 2
    data[ends[i][0] - 10] ^= 0xFF
    path = tmp_path / "bad.mcap"
    path.write_bytes(bytes(data))
    report = ReadReport(str(path))
    got = list(iter_raw_messages(path, report))
    assert any("CRC" in p for p in report.problems)
    assert len(ends) - 12 < len(got) < len(ends)  # a 16 KiB chunk holds at most a few frames
    intact = {d for _, d in ends}
    assert all(m.data in intact for m in got)  # nothing misread
    session, rep = read_session(path)
    assert len(session.frames) >= 1 and rep.problems


def test_unknown_topics_are_ignored(small_session, tmp_path):
    path = tmp_path / "extra.mcap"
    w = RecordingWriter(path)
    w.start(small_session.device)
    w.add_camera(small_session.camera, 0)
    sid = w._writer.register_schema("x.Foreign", "jsonschema", b"{}")
    cid = w._writer.register_channel("/other/thing", "json", sid)
    w._writer.add_message(cid, log_time=1, data=b"{}", publish_time=1)
    for f in small_session.frames:
        w.add_frame(f)
    w.add_gyro(small_session.gyro)
    w.finish()
    s, report = read_session(path)
    assert report.ignored_topics == {"/other/thing": 1}
    assert len(s.frames) == len(small_session.frames)


def test_missing_required_topic_is_an_error(small_session, tmp_path):
    path = tmp_path / "nogyro.mcap"
    w = RecordingWriter(path)
    w.start(small_session.device)
    w.add_camera(small_session.camera, 0)
    for f in small_session.frames:
        w.add_frame(f)
    w.finish()
    with pytest.raises(RecordingError, match=TOPIC_GYRO):
        read_session(path)


def test_newer_major_version_is_refused(small_session, tmp_path):
    path = tmp_path / "v2.mcap"
    w = RecordingWriter(path)
    w.start(small_session.device, extra_metadata={"format_version": "2.0"})
    w.add_camera(small_session.camera, 0)
    w.finish()
    with pytest.raises(UnsupportedVersionError, match="2.0"):
        read_session(path)


def test_newer_minor_version_is_read_with_a_note(small_session, tmp_path):
    path = tmp_path / "v1_9.mcap"
    write_session(path, replace(small_session, metadata={"format_version": "1.9"}))
    s, report = read_session(path)
    assert len(s.frames) == len(small_session.frames)
    assert any("1.9" in p for p in report.problems)


def test_not_mcap_and_foreign_mcap(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"hello world, not an mcap file at all")
    with pytest.raises(RecordingError, match="not an MCAP"):
        read_session(junk)
    foreign = tmp_path / "foreign.mcap"
    with open(foreign, "wb") as f:
        w = Writer(f)
        w.start(library="someone-else")
        sid = w.register_schema("x", "jsonschema", b"{}")
        cid = w.register_channel("/a", "json", sid)
        w.add_message(cid, log_time=1, data=b"{}", publish_time=1)
        w.finish()
    with pytest.raises(RecordingError, match="not a phonedeblur recording.*someone-else"):
        read_session(foreign)
    with pytest.raises(RecordingError, match="cannot open"):
        read_session(tmp_path / "missing.mcap")


def _doctor() -> list[str]:
    exe = shutil.which("pymcap-cli") or str(Path(sys.executable).with_name("pymcap-cli"))
    if not os.path.exists(exe):
        pytest.fail("pymcap-cli (the independent MCAP validator) is not installed: pip install '.[test]'")
    return [exe, "doctor"]


def test_independent_validator_accepts_our_files(small_recording):
    r = subprocess.run(_doctor() + [str(small_recording)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "error" not in r.stdout.lower().split("passed")[0] or "0 errors" in r.stdout


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(cut=st.integers(min_value=0, max_value=10**9), flips=st.lists(st.integers(0, 10**9), max_size=4))
def test_damaged_files_never_crash(small_recording, tmp_path, cut, flips):
    data = bytearray(small_recording.read_bytes())
    for f in flips:
        data[f % len(data)] ^= 0x5A
    path = tmp_path / "fuzz.mcap"
    path.write_bytes(bytes(data[: cut % (len(data) + 1)]))
    try:
        read_session(path)
    except RecordingError:
        pass


def test_lost_camera_calibration_falls_back_to_nominal_metadata(small_session, tmp_path):
    import json as _json

    path = tmp_path / "nocam.mcap"
    w = RecordingWriter(path)
    w.start(small_session.device, extra_metadata={
        "nominal_k": _json.dumps(small_session.camera.K.ravel().tolist()),
        "nominal_width": str(small_session.camera.width), "nominal_height": str(small_session.camera.height)})
    for f in small_session.frames:
        w.add_frame(f)
    w.add_gyro(small_session.gyro)
    w.finish()
    s, report = read_session(path)
    assert np.array_equal(s.camera.K, small_session.camera.K)
    assert any("nominal intrinsics" in p for p in report.problems)
