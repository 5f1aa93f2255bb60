"""Reading a recording from its MCAP summary and message indexes (``phonedeblur info``).

The indexed read must say exactly what the full scan says (``read_session(decode=False)``)
while reading a small part of the file, and fall back to the scan, saying why, whenever
the summary or an index cannot be trusted."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st
from mcap.reader import make_reader
from mcap.writer import CompressionType, IndexType, Writer

from phonedeblur.cli import main
from phonedeblur.errors import RecordingError
from phonedeblur.mcap_index import IMAGE_PREFIX_BYTES, read_session_from_index
from phonedeblur.recording import read_session, write_session
from phonedeblur.summary import summarize

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = sorted(str(p.relative_to(ROOT)) for p in (ROOT / "recordings").rglob("*.mcap"))


def _both(path):
    scan = summarize(*read_session(path, decode=False))
    session, report = read_session_from_index(path)
    return scan, summarize(session, report), report


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_recordings_read_from_the_index_say_what_the_scan_says(name):
    scan, indexed, report = _both(ROOT / name)
    assert report.read_mode == "summary" and not report.summary_unusable
    assert indexed == scan
    size = (ROOT / name).stat().st_size
    assert 0 < report.bytes_read < size / 10      # measured: 2.8-8.2 % of these files


def test_small_recording_from_the_index(small_recording):
    scan, indexed, report = _both(small_recording)
    assert report.read_mode == "summary" and indexed == scan
    assert indexed["frames"]["count"] == 6 and indexed["ground_truth"]["latent_images"] == 6
    assert indexed["frames"]["jpeg_quality"] == scan["frames"]["jpeg_quality"] != []


def test_jpeg_header_behind_a_large_exif_block_is_found_by_a_second_read(small_sim, tmp_path):
    """A camera JPEG may carry tens of KiB of EXIF before its tables and frame header: the
    first read (IMAGE_PREFIX_BYTES) misses them, the second finds them; same summary."""
    session, encoded = small_sim
    app1 = b"\xff\xe1" + struct.pack(">H", 3 * IMAGE_PREFIX_BYTES + 2) + bytes(3 * IMAGE_PREFIX_BYTES)
    exif = [e[:2] + app1 + e[2:] for e in encoded]
    path = tmp_path / "exif.mcap"
    write_session(path, session, encoded_frames=exif)
    scan, indexed, report = _both(path)
    assert report.read_mode == "summary" and indexed == scan
    assert indexed["frames"]["count"] == 6 and indexed["frames"]["jpeg_quality"] == scan["frames"]["jpeg_quality"]
    assert report.bytes_read > 6 * 3 * IMAGE_PREFIX_BYTES   # the images were read past the EXIF


def _rewrite(src: Path, dst: Path, **writer_options) -> None:
    """Copy a recording record by record with the mcap library's writer and other options."""
    with open(src, "rb") as f, open(dst, "wb") as out:
        reader = make_reader(f)
        summary = reader.get_summary()
        w = Writer(out, **writer_options)
        w.start(profile="", library="test rewrite")
        for name, meta in ((m.name, m.metadata) for m in reader.iter_metadata()):
            w.add_metadata(name, meta)
        schema_ids = {sid: w.register_schema(s.name, s.encoding, s.data) for sid, s in summary.schemas.items()}
        channel_ids = {cid: w.register_channel(c.topic, c.message_encoding, schema_ids[c.schema_id])
                       for cid, c in summary.channels.items()}
        for _, channel, msg in reader.iter_messages(log_time_order=False):
            w.add_message(channel_ids[channel.id], msg.log_time, msg.data, msg.publish_time, msg.sequence)
        w.finish()


@pytest.mark.parametrize("options, why", [
    ({"compression": CompressionType.ZSTD}, "zstd-compressed"),
    ({"compression": CompressionType.NONE, "index_types": IndexType.CHUNK}, "no message indexes"),
    ({"compression": CompressionType.NONE, "use_summary_offsets": False, "use_statistics": False},
     "no statistics"),
    ({"compression": CompressionType.NONE, "use_chunking": False}, "no chunk indexes"),
])
def test_files_the_index_cannot_serve_are_scanned_saying_why(small_recording, tmp_path, options, why):
    path = tmp_path / "other.mcap"
    _rewrite(small_recording, path, **options)
    scan, indexed, report = _both(path)
    assert report.read_mode == "scan" and why in report.summary_unusable
    assert indexed == scan and indexed["frames"]["count"] == 6


def test_truncated_and_damaged_summaries_fall_back_to_the_scan(small_recording, tmp_path):
    data = small_recording.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    session, report = read_session_from_index(cut)
    assert report.read_mode == "scan" and report.truncated and "closing magic" in report.summary_unusable
    assert 0 < len(report.frames) < 6
    # one byte of the summary section changed: its CRC says so
    start = struct.unpack_from("<Q", data, len(data) - 8 - 20)[0]   # the footer's summary_start
    bad = bytearray(data)
    bad[start + 20] ^= 0x01
    path = tmp_path / "bad_summary.mcap"
    path.write_bytes(bytes(bad))
    session, report = read_session_from_index(path)
    assert report.read_mode == "scan" and "summary CRC mismatch" in report.summary_unusable
    assert len(report.frames) == 6


def test_an_index_that_does_not_match_its_message_falls_back(small_recording, tmp_path):
    data = bytearray(small_recording.read_bytes())
    with open(small_recording, "rb") as f:
        chunk = make_reader(f).get_summary().chunk_indexes[0]
    off = min(chunk.message_index_offsets.values())
    # the first entry's offset inside the chunk: point it one byte further
    entry = off + 9 + 2 + 4 + 8
    struct.pack_into("<Q", data, entry, struct.unpack_from("<Q", data, entry)[0] + 1)
    path = tmp_path / "bad_index.mcap"
    path.write_bytes(bytes(data))
    scan, indexed, report = _both(path)
    assert report.read_mode == "scan" and "does not match" in report.summary_unusable
    assert indexed == scan


def test_info_reads_the_summary_and_scan_checks_the_chunk_crcs(small_sim, tmp_path, capsys):
    """Damage inside an image is the trade: the summary read does not see it (and says it
    checked no CRC); ``--scan`` reports it."""
    src = tmp_path / "chunks.mcap"
    write_session(src, small_sim[0], encoded_frames=small_sim[1], chunk_size=16 * 1024)
    data = bytearray(src.read_bytes())
    middle = small_sim[1][3]
    at = bytes(data).find(middle)
    data[at + len(middle) // 2] ^= 0xFF
    path = tmp_path / "bad_chunk.mcap"
    path.write_bytes(bytes(data))
    assert main(["info", str(path), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["read"]["mode"] == "summary" and s["read"]["chunk_crcs_checked"] is False
    assert s["read"]["bytes_read"] < s["read"]["file_bytes"] and s["frames"]["count"] == 6
    assert main(["info", str(path), "--json", "--scan"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["read"]["mode"] == "scan" and s["read"]["chunk_crcs_checked"] is True
    assert any("CRC mismatch" in p for p in s["problems"]) and s["frames"]["count"] < 6
    assert main(["info", str(path)]) == 0
    assert "chunk CRCs not checked (--scan checks them)" in capsys.readouterr().out


def test_info_on_a_cut_file_says_it_read_record_by_record(small_recording, tmp_path, capsys):
    cut = tmp_path / "cut.mcap"
    data = small_recording.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    assert main(["info", str(cut)]) == 0
    out = capsys.readouterr().out
    assert "read record by record (summary not used: no closing magic" in out and "truncated" in out
    assert main(["info", str(cut), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["truncated"] and s["read"]["mode"] == "scan" and s["provenance"][0].startswith("the gyro covers")


def test_info_names_the_gyro_coverage_of_the_frames_it_did_not_decode(small_recording, capsys):
    assert main(["info", str(small_recording), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["provenance"][0] == "the gyro covers all 6 frames"


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(flips=st.lists(st.integers(0, 10**9), min_size=1, max_size=4), tail=st.booleans())
def test_damaged_files_never_crash_the_indexed_read(small_recording, tmp_path, flips, tail):
    """Bytes flipped anywhere (``tail``: in the last 2 KiB, where the summary and the last
    message indexes are): a result or a RecordingError, never another exception."""
    data = bytearray(small_recording.read_bytes())
    for f in flips:
        data[len(data) - 1 - f % 2048 if tail else f % len(data)] ^= 0x5A
    path = tmp_path / "fuzz.mcap"
    path.write_bytes(bytes(data))
    try:
        read_session_from_index(path)
    except RecordingError:
        pass
