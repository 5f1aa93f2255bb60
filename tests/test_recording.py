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


# --------------------------------------------------------------------------- bombs (#23.3)
def _png_bomb(width: int, height: int) -> bytes:
    """A real PNG of ``width`` x ``height`` grey zeros, a few KB on disk (compressed row by row)."""
    import struct as _s
    import zlib as _z

    def chunk(kind, body):
        return _s.pack(">I", len(body)) + kind + body + _s.pack(">I", _z.crc32(kind + body))

    comp = _z.compressobj(9)
    row = b"\0" * (width + 1)
    idat = b"".join(comp.compress(row) for _ in range(height)) + comp.flush()
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", _s.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0))
            + chunk(b"IDAT", idat) + chunk(b"IEND", b""))


def _chunk_record(compression: str, records: bytes, usize: int, crc: int = 0) -> bytes:
    import struct as _s

    c = compression.encode()
    body = _s.pack("<QQQI", 0, 0, usize, crc) + _s.pack("<I", len(c)) + c + _s.pack("<Q", len(records)) + records
    return b"\x06" + _s.pack("<Q", len(body)) + body


def _insert_after_header(path: Path, out: Path, record: bytes) -> None:
    import struct as _s

    data = path.read_bytes()
    end = 8 + 9 + _s.unpack_from("<Q", data, 9)[0]
    out.write_bytes(data[:end] + record + data[end:])


def _read_bounded(path):
    import time as _t
    import tracemalloc

    tracemalloc.start()
    t = _t.perf_counter()
    try:
        session, report = read_session(path)
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    return session, report, peak, _t.perf_counter() - t


@pytest.fixture(scope="module")
def bomb_corpus(small_sim, tmp_path_factory):
    """Files that claim or unpack to far more than they hold; each must read with a problem
    reported, the small session's frames intact, and Python allocations far below the claim."""
    import zstandard

    d = tmp_path_factory.mktemp("bombs")
    src = d / "src.mcap"
    write_session(src, small_sim[0], encoded_frames=small_sim[1])
    corpus = {}
    zeros = zstandard.ZstdCompressor(level=19).compress(b"\0" * (32 << 20))     # 32 MiB of opcode-0 records
    corpus["zstd_bomb"] = _chunk_record("zstd", zeros, 32 << 20)
    corpus["zstd_claims_64GiB"] = _chunk_record("zstd", zeros, 64 << 30)
    corpus["zstd_garbage"] = _chunk_record("zstd", os.urandom(4096), 1 << 20)
    corpus["lz4_garbage"] = _chunk_record("lz4", os.urandom(4096), 1 << 20)
    corpus["brotli_unknown"] = _chunk_record("brotli", b"x" * 100, 100)
    corpus["record_claims_1TiB"] = b"\x0c" + (1 << 40).to_bytes(8, "little")   # a metadata record
    paths = {}
    for name, rec in corpus.items():
        paths[name] = d / f"{name}.mcap"
        _insert_after_header(src, paths[name], rec)
    return paths


@pytest.mark.parametrize("name", ["zstd_bomb", "zstd_claims_64GiB", "zstd_garbage", "lz4_garbage", "brotli_unknown"])
def test_chunk_bombs_are_reported_not_unpacked_without_bound(bomb_corpus, small_session, name):
    session, report, peak, seconds = _read_bounded(bomb_corpus[name])
    print(f"\n{name}: {seconds * 1e3:.0f} ms, peak Python allocation {peak / 1e6:.1f} MB; {report.problems[:1]}")
    assert len(session.frames) == len(small_session.frames)
    assert any("chunk" in p for p in report.problems)
    # the stated bound: one chunk (at most MAX_RECORD_BYTES = 64 MiB) plus the session itself
    assert peak < 40e6 + (64 << 20 if name == "zstd_bomb" else 0)


def test_a_record_claiming_a_terabyte_is_a_clear_error_without_allocating_it(bomb_corpus):
    import tracemalloc

    tracemalloc.start()
    with pytest.raises(RecordingError, match="truncated before any phonedeblur content.*exceeds"):
        read_session(bomb_corpus["record_claims_1TiB"])
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 10e6


def _recording_with_image(small_session, path, image_bytes, size):
    from recorder_protocol import CompressedImage, FrameInfo

    from phonedeblur.recording import TOPIC_FRAME_INFO, TOPIC_IMAGE

    w = RecordingWriter(path)
    w.start(small_session.device)
    w.add_camera(small_session.camera, 0)
    w.add_gyro(small_session.gyro)
    for f in small_session.frames:
        w.add_frame(f)
    t = small_session.frames[-1].timestamp_ns + 33_000_000
    w.write(TOPIC_FRAME_INFO, FrameInfo(sequence=99, timestamp_ns=t, exposure_ns=1, width=size[0], height=size[1]), t)
    msg = CompressedImage(frame_id="camera", data=image_bytes, format="png")
    msg.timestamp.FromNanoseconds(t)
    w.write(TOPIC_IMAGE, msg, t)
    w.finish()


def test_png_bomb_is_refused_from_its_header_without_decoding(small_session, tmp_path):
    """Was: a 389 KB 20000x20000 PNG was decoded (918 MB) before its size was compared.
    Now the header's size is checked first: an 8000x8000 bomb (64 MP, above the 50 MP
    limit) costs nothing; so does one of the right pixel count but the wrong size."""
    bomb = _png_bomb(8000, 8000)
    path = tmp_path / "bomb.mcap"
    _recording_with_image(small_session, path, bomb, (8000, 8000))
    session, report, peak, seconds = _read_bounded(path)
    print(f"\nPNG bomb {len(bomb)} B claiming 8000x8000: {seconds * 1e3:.0f} ms, peak {peak / 1e6:.1f} MB")
    assert len(session.frames) == len(small_session.frames)
    assert any("8000x8000" in p and "not decoded" in p for p in report.problems)
    assert peak < 30e6
    path2 = tmp_path / "wrongsize.mcap"
    _recording_with_image(small_session, path2, _png_bomb(320, 240), (320, 240))
    session, report = read_session(path2)
    assert len(session.frames) == len(small_session.frames)
    assert report.problem_counts == {"image size disagrees": 1}


# --------------------------------------------------------------------------- reports (#23.6)
def test_a_file_with_only_the_magic_is_called_empty_not_foreign(tmp_path):
    """Was: a file holding only the MCAP magic was 'not a phonedeblur recording'."""
    from phonedeblur.recording import MCAP_MAGIC

    path = tmp_path / "magic.mcap"
    path.write_bytes(MCAP_MAGIC)
    with pytest.raises(RecordingError) as e:
        read_session(path)
    msg = str(e.value)
    assert "not a phonedeblur recording" not in msg
    assert "truncated before any phonedeblur content" in msg and "only the MCAP magic" in msg
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(RecordingError, match="empty file"):
        read_session(empty)
    # the CLI: a data error (exit 2) with that message, no traceback
    r = subprocess.run([sys.executable, "-m", "phonedeblur", "info", str(path)], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2 and "only the MCAP magic" in r.stderr and "Traceback" not in r.stderr


def test_missing_topic_hint_names_the_damaged_chunk_that_may_have_held_it(small_sim, tmp_path):
    """Was: 'required topic(s) missing: /camera/calibration' when a CRC-damaged chunk held
    it, with no word about the damage. The calibration is alone in the first chunk (a
    small chunk size); one flipped byte in it drops that chunk."""
    from phonedeblur.recording import TOPIC_CAMERA_CALIBRATION

    src = tmp_path / "chunks.mcap"
    write_session(src, small_sim[0], encoded_frames=small_sim[1], chunk_size=256)
    cam_end = None
    with open(src, "rb") as f:
        for _, channel, msg in make_reader(f).iter_messages(log_time_order=False):
            if channel.topic == TOPIC_CAMERA_CALIBRATION:
                cam_end = src.read_bytes().find(msg.data) + len(msg.data)
    assert cam_end is not None
    data = bytearray(src.read_bytes())
    data[cam_end - 3] ^= 0xFF
    path = tmp_path / "damaged.mcap"
    path.write_bytes(bytes(data))
    with pytest.raises(RecordingError) as e:
        read_session(path)
    msg = str(e.value)
    assert f"required topic(s) missing: {TOPIC_CAMERA_CALIBRATION}" in msg
    assert "1 damaged chunk(s) were dropped and may have held it" in msg
    # the undamaged file reads; the damage alone makes the difference
    assert len(read_session(src)[0].frames) == len(small_sim[0].frames)


def test_a_sync_calibration_with_an_absurd_bias_is_refused(small_session, tmp_path):
    """Found by ``fuzz_framing.py --pipeline``: a recorded bias of 1e300 rad/s (finite, so
    accepted) overflowed the integration and crashed the kernels (ValueError: NaN). A
    bias beyond ``IngestLimits.max_gyro_rate_rad_s`` makes the sync calibration 'bad'
    (counted; the nominal calibration is used)."""
    bad = replace(small_session.calibration, bias_rad_s=np.array([1e300, 0.0, 0.0]))
    path = tmp_path / "bias.mcap"
    write_session(path, replace(small_session, calibration=bad))
    s, report = read_session(path)
    assert report.problem_counts.get("bad sync calibration") == 1
    assert np.all(s.calibration.bias_rad_s == 0) and s.calibration.source == "nominal"
