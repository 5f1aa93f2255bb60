"""Read a recording from its MCAP summary section and message indexes (``mcap info``-style).

:func:`read_session_from_index` gives the same :class:`~phonedeblur.model.Session` and
:class:`~phonedeblur.recording.ReadReport` as ``read_session(path, decode=False)`` (what
``phonedeblur info`` shows) while reading a small part of the file:

* the footer (the last 37 bytes before the closing magic) locates the summary section;
  its schema, channel, statistics, chunk-index and metadata-index records are read, and
  its CRC checked (MCAP specification: from the summary start through the footer's
  ``summary_offset_start``);
* each chunk's message index records (written after the chunk) give every message's
  offset inside the chunk; the header of the file, the metadata records and every message
  of the small topics (frame info, gyro, calibrations) are read from there;
* of an image message only the first :data:`IMAGE_PREFIX_BYTES` are read — its timestamp
  and the JPEG/PNG header and quantisation tables that the ingest checks — and more (up to
  the header scan's 1 MiB, then the whole message) only when those are not within them (of
  a ground-truth latent image, only its timestamp);
* messages of the views for Foxglove and of unknown topics are counted from the index,
  not read.

Every message goes through the one ingest (:class:`~phonedeblur.ingest.SessionAssembler`)
in file order, as the scan does. What is not done: chunk CRCs are not checked (the chunks
are not read whole), so a chunk damaged inside an image goes unnoticed here;
``read_session`` (the scan) checks and reports it. The summary path is used only for files
whose summary is intact and covers everything: a missing or cut footer (a truncated file),
a summary CRC mismatch, a compressed chunk, a chunk without message indexes, an index that
does not match the message it points at, or index counts that disagree with the
statistics all fall back to the scan, with the reason in ``report.summary_unusable``.
"""

from __future__ import annotations

import io
import struct
import zlib
from pathlib import Path
from typing import BinaryIO

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, ChunkIndex, Metadata, MetadataIndex, Schema, Statistics

from recorder_protocol import CompressedImage

from .model import Session
from .recording import (
    FILE_TOPICS,
    MAX_RECORD_BYTES,
    MCAP_MAGIC,
    TOPIC_IMAGE,
    TOPIC_TRUTH_DEPTH,
    TOPIC_TRUTH_LATENT,
    TOPICS,
    split_camera_topic,
    ReadReport,
    _finish_read,
    image_header,
    jpeg_quality,
    open_mcap,
    read_session,
)

__all__ = ["IMAGE_PREFIX_BYTES", "read_session_from_index"]

#: Bytes of an image message read first: its timestamp and the start of its data, where an
#: encoder's JPEG puts its quantisation tables and frame header (OpenCV's: the first 700
#: bytes) and a PNG its IHDR. A camera JPEG with a large EXIF block needs the second read.
IMAGE_PREFIX_BYTES = 4096
#: Bytes of a latent (ground-truth) image message read: its timestamp is all that is used.
_LATENT_PREFIX_BYTES = 64
#: The ingest's JPEG header scan reads at most 1 MiB (``recording.image_header``); with the
#: 10 bytes of the frame header that bounds the second read.
_IMAGE_SCAN_BYTES = (1 << 20) + 16
_FOOTER = struct.Struct("<BQQQI")      # opcode, length, summary_start, summary_offset_start, summary_crc
_MSG_HEAD = struct.Struct("<BQHIQQ")   # opcode, length, channel id, sequence, log time, publish time
_RECORD_HEAD = struct.Struct("<BQ")


class _Unusable(Exception):
    """The summary or an index cannot be trusted: read the file by the scan instead."""


class _File:
    """Seek-and-read with a count of the bytes read."""

    def __init__(self, f: BinaryIO, size: int):
        self.f, self.size, self.bytes_read = f, size, 0

    def read(self, offset: int, n: int) -> bytes:
        if offset < 0 or n < 0 or offset + n > self.size:
            raise _Unusable(f"offset {offset}+{n} is outside the file ({self.size} bytes)")
        self.f.seek(offset)
        b = self.f.read(n)
        self.bytes_read += len(b)
        if len(b) != n:
            raise _Unusable(f"short read at offset {offset}")
        return b


def _records(buf: bytes):
    """``(opcode, body)`` of the records in a byte string (the summary section)."""
    pos = 0
    while pos < len(buf):
        if pos + 9 > len(buf):
            raise _Unusable("summary section ends inside a record header")
        opcode, length = _RECORD_HEAD.unpack_from(buf, pos)
        if pos + 9 + length > len(buf):
            raise _Unusable(f"summary record (opcode 0x{opcode:02x}) runs past the summary section")
        yield opcode, buf[pos + 9:pos + 9 + length]
        pos += 9 + length


def _summary(rf: _File):
    """Schemas, channels, statistics, chunk and metadata indexes of an intact summary."""
    if rf.size < 2 * len(MCAP_MAGIC) + _FOOTER.size:
        raise _Unusable("too short for a footer")
    if rf.read(rf.size - len(MCAP_MAGIC), len(MCAP_MAGIC)) != MCAP_MAGIC:
        raise _Unusable("no closing magic (the file is cut or still being written)")
    foot_at = rf.size - len(MCAP_MAGIC) - _FOOTER.size
    foot = rf.read(foot_at, _FOOTER.size)
    opcode, length, start, _offsets, crc = _FOOTER.unpack(foot)
    if opcode != Opcode.FOOTER or length != 20:
        raise _Unusable("no footer record before the closing magic")
    if start == 0:
        raise _Unusable("the file has no summary section")
    if not len(MCAP_MAGIC) < start <= foot_at or foot_at - start > MAX_RECORD_BYTES:
        raise _Unusable(f"summary start {start} is not inside the file before the footer")
    buf = rf.read(start, foot_at - start)
    if crc and zlib.crc32(foot[:-4], zlib.crc32(buf)) != crc:
        raise _Unusable("summary CRC mismatch")
    schemas, channels, chunks, metadata, stats = {}, {}, [], [], None
    try:
        for opcode, body in _records(buf):
            stream = ReadDataStream(io.BytesIO(body))
            if opcode == Opcode.SCHEMA:
                sch = Schema.read(stream)
                schemas[sch.id] = sch.name
            elif opcode == Opcode.CHANNEL:
                ch = Channel.read(stream)
                channels[ch.id] = ch
            elif opcode == Opcode.CHUNK_INDEX:
                chunks.append(ChunkIndex.read(stream))
            elif opcode == Opcode.METADATA_INDEX:
                metadata.append(MetadataIndex.read(stream))
            elif opcode == Opcode.STATISTICS:
                stats = Statistics.read(stream)
    except (struct.error, UnicodeDecodeError, ValueError, EOFError, IndexError, McapError) as e:
        raise _Unusable(f"malformed summary record: {e}") from None
    if stats is None:
        raise _Unusable("no statistics record (message counts cannot be cross-checked)")
    if stats.message_count and not chunks:
        raise _Unusable("no chunk indexes")
    return schemas, channels, sorted(chunks, key=lambda c: c.chunk_start_offset), metadata, stats, start


def _message_index(rf: _File, offset: int, chunk: ChunkIndex, channel_id: int) -> np.ndarray:
    """(N, 2) uint64 ``(log_time, offset in the chunk's records)`` of one message index record."""
    if offset < chunk.chunk_start_offset + chunk.chunk_length:
        raise _Unusable(f"message index at {offset} is not after its chunk")
    opcode, length = _RECORD_HEAD.unpack(rf.read(offset, 9))
    if opcode != Opcode.MESSAGE_INDEX or length < 6 or length > MAX_RECORD_BYTES:
        raise _Unusable(f"no message index record at offset {offset}")
    body = rf.read(offset + 9, length)
    ch, n = struct.unpack_from("<HI", body, 0)
    if ch != channel_id or n % 16 or 6 + n > length:
        raise _Unusable(f"message index at offset {offset} is not channel {channel_id}'s")
    return np.frombuffer(body, "<u8", count=n // 8, offset=6).reshape(-1, 2)


def _image_message(body: bytes, total: int) -> tuple[bytes, bool] | None:
    """A ``CompressedImage`` with the timestamp and the available prefix of the data of a
    serialised message cut at ``len(body)`` of ``total`` bytes; ``(message, data_cut)``,
    or None where the prefix cannot be parsed (fields in another order, damage)."""
    pos, stamp, data, cut = 0, None, None, False
    try:
        while pos < len(body) and data is None:
            tag, pos = _varint(body, pos)
            field, wire = tag >> 3, tag & 7
            if wire != 2:
                return None
            n, pos = _varint(body, pos)
            if field == 1:
                if pos + n > len(body):
                    return None
                stamp = body[pos:pos + n]
            elif field == 2:
                data = body[pos:pos + n]
                cut = pos + n > len(body)   # fields after the data (format, frame_id) are not needed
            elif pos + n > len(body):
                return None
            pos += n
    except IndexError:
        return None
    if data is None:
        return None if len(body) < total else (body, False)
    msg = CompressedImage(data=data)
    if stamp is not None:
        msg.timestamp.ParseFromString(stamp)
    return msg.SerializeToString(), cut


def _varint(b: bytes, pos: int) -> tuple[int, int]:
    shift = value = 0
    while True:
        c = b[pos]
        pos += 1
        value |= (c & 0x7F) << shift
        if c < 0x80:
            return value, pos
        shift += 7
        if shift > 63:
            raise IndexError("varint too long")


def _read_indexed(path: str, f: BinaryIO, size: int, limits, report: ReadReport):
    from .ingest import IngestLimits, SessionAssembler

    rf = _File(f, size)
    schemas, channels, chunks, metadata, stats, data_end = _summary(rf)
    head = rf.read(len(MCAP_MAGIC), min(9 + 4096, size - len(MCAP_MAGIC)))
    if head[0] != Opcode.HEADER:
        raise _Unusable("no header record after the magic")
    try:
        s = ReadDataStream(io.BytesIO(head[9:]))
        s.read_prefixed_string()
        library = s.read_prefixed_string()
    except (EOFError, UnicodeDecodeError, struct.error, McapError):
        library = ""
    parts = []                        # per message index: chunk, offset in its records, channel id, log time
    for ci, c in enumerate(chunks):
        if c.compression:
            raise _Unusable(f"chunk at offset {c.chunk_start_offset} is {c.compression}-compressed "
                            f"(its messages cannot be read one by one)")
        if c.chunk_start_offset + c.chunk_length > data_end or (ci and c.chunk_start_offset < (
                chunks[ci - 1].chunk_start_offset + chunks[ci - 1].chunk_length)):
            raise _Unusable(f"chunk index at {c.chunk_start_offset} overlaps another chunk or the summary")
        if not c.message_index_offsets and c.uncompressed_size:
            raise _Unusable(f"chunk at offset {c.chunk_start_offset} has no message indexes")
        for ch, off in c.message_index_offsets.items():
            if ch not in channels:
                raise _Unusable(f"message index of unknown channel {ch}")
            idx = _message_index(rf, off, c, ch)
            if np.any(idx[:, 1] >= c.uncompressed_size):
                raise _Unusable(f"message index of channel {ch} points past its chunk")
            parts.append((np.full(len(idx), ci, np.uint64), idx[:, 1], np.full(len(idx), ch, np.uint64), idx[:, 0]))
    cols = [np.concatenate([p[k] for p in parts]) if parts else np.zeros(0, np.uint64) for k in range(4)]
    if cols[0].size != stats.message_count:
        raise _Unusable(f"the message indexes list {cols[0].size} messages, the statistics "
                        f"{stats.message_count} (messages outside chunks?)")
    order = np.lexsort((cols[1], cols[0]))          # file order: by chunk, then offset in it
    entries = zip(*(c[order].tolist() for c in cols))
    report.library = library
    limits = limits or IngestLimits(keep_image_data=False)
    asm = SessionAssembler(report.path, limits, report)
    for m in sorted(metadata, key=lambda m: m.offset):
        if m.length > MAX_RECORD_BYTES:
            raise _Unusable(f"metadata record {m.name!r} of {m.length} bytes")
        rec = rf.read(m.offset, m.length)
        try:
            if rec[0] != Opcode.METADATA:
                raise _Unusable(f"metadata index {m.name!r} does not point at a metadata record")
            md = Metadata.read(ReadDataStream(io.BytesIO(rec[9:])))
        except (struct.error, UnicodeDecodeError, ValueError, EOFError, IndexError, McapError) as e:
            raise _Unusable(f"metadata record {m.name!r}: {e}") from None
        report.metadata[md.name] = dict(md.metadata)
        asm.add_metadata(md.name, md.metadata)
    bases = [c.chunk_start_offset + 9 + 8 * 3 + 4 + 4 + len(c.compression) + 8 for c in chunks]
    for ci, off, ch_id, log_time in entries:
        ch = channels[ch_id]
        topic, schema = ch.topic, schemas.get(ch.schema_id, "")
        split = split_camera_topic(topic)
        base = topic if split is None else split[1]     # a further camera's topic reads like the main one's
        if base not in TOPICS and base not in FILE_TOPICS:   # views and foreign topics: the ingest only counts them
            asm.add(topic, b"", log_time, schema)
            continue
        at = bases[ci] + off
        end = bases[ci] + chunks[ci].uncompressed_size
        if at + _MSG_HEAD.size > end:
            raise _Unusable(f"message of {topic} at offset {at} runs past its chunk")
        opcode, length, got_ch, _seq, got_t, _pub = _MSG_HEAD.unpack(rf.read(at, _MSG_HEAD.size))
        if opcode != Opcode.MESSAGE or got_ch != ch_id or got_t != log_time or at + 9 + length > end \
                or not _MSG_HEAD.size - 9 <= length <= MAX_RECORD_BYTES:
            raise _Unusable(f"the message index of {topic} does not match the message at offset {at}")
        total = length - (_MSG_HEAD.size - 9)
        if base in (TOPIC_IMAGE, TOPIC_TRUTH_LATENT, TOPIC_TRUTH_DEPTH):
            main = base == TOPIC_IMAGE
            body = rf.read(at + _MSG_HEAD.size, min(total, IMAGE_PREFIX_BYTES if main else _LATENT_PREFIX_BYTES))
            data = _image_data(rf, at, body, total, main)
        else:
            data = rf.read(at + _MSG_HEAD.size, total)
        asm.add(topic, data, log_time, schema)
    report.bytes_read = rf.bytes_read
    report.read_mode = "summary"
    return asm


def _image_data(rf: _File, at: int, body: bytes, total: int, check_header: bool) -> bytes:
    """The (shortened) serialised image message the ingest needs: enough of the data for
    its header and JPEG quality (identical results to the whole message), else all of it."""
    for _ in range(2):
        parsed = _image_message(body, total)
        if parsed is None:
            break
        msg, cut = parsed
        if not cut or not check_header:    # the latent images: only their timestamp is used
            return msg
        prefix = CompressedImage.FromString(msg).data
        if image_header(prefix) is not None and (prefix[:2] != b"\xff\xd8" or jpeg_quality(prefix) is not None):
            return msg
        if len(body) >= min(total, _IMAGE_SCAN_BYTES):
            break
        body = rf.read(at + _MSG_HEAD.size, min(total, _IMAGE_SCAN_BYTES))
    return body if len(body) == total else rf.read(at + _MSG_HEAD.size, total)


def read_session_from_index(path: str | Path, *, limits=None) -> tuple[Session, ReadReport]:
    """Read a recording from its summary and message indexes, without decoding any image
    (module docstring); falls back to ``read_session(path, decode=False)`` where the
    summary cannot be used, saying why in ``report.summary_unusable``.

    ``report.read_mode`` is ``"summary"`` or ``"scan"``; ``report.bytes_read`` the bytes
    read. Raises :class:`~phonedeblur.errors.RecordingError` as ``read_session`` does.
    """
    path = str(path)
    report = ReadReport(path)
    f, size = open_mcap(path)
    with f:
        try:
            asm = _read_indexed(path, f, size, limits, report)
        except _Unusable as e:
            why = str(e)
        else:
            return _finish_read(asm, report, False)
    session, report = read_session(path, limits=limits, decode=False)
    report.summary_unusable = why
    return session, report
