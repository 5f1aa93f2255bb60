"""Read and write phonedeblur recordings (MCAP + protobuf), format version 1.0.

The format is documented in ``docs/recording-format.md``; this module is its reference
implementation. Writing follows the mcap library's lifecycle (``start`` … ``finish``).
Reading walks the file record by record, so that a truncated file (a crash, a pulled
cable) yields every complete message before the cut and says it was truncated, and a
chunk whose CRC does not match is dropped and reported instead of misread.

Chunks are written uncompressed (images are already JPEG/PNG) and small, so that a
partially written chunk can be salvaged message by message.
"""

from __future__ import annotations

import io
import json
import logging
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO, Iterator

import cv2
import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Message, Metadata, Schema
from mcap.writer import CompressionType, IndexType, Writer

from recorder_protocol import (
    CameraCalibration,
    CompressedImage,
    FrameInfo,
    GyroBatch,
    SyncCalibration,
    file_descriptor_set,
)

from . import __version__
from .errors import RecordingError, UnsupportedVersionError, ValidationError
from .model import (
    Calibration,
    CameraModel,
    DeviceInfo,
    Frame,
    GroundTruth,
    GyroSeries,
    Session,
)

log = logging.getLogger(__name__)

MCAP_MAGIC = b"\x89MCAP0\r\n"
FORMAT_NAME = "phonedeblur-recording"
FORMAT_VERSION = (1, 0)

TOPIC_IMAGE = "/camera/image"
TOPIC_FRAME_INFO = "/camera/frame_info"
TOPIC_CAMERA_CALIBRATION = "/camera/calibration"
TOPIC_GYRO = "/imu/gyro"
TOPIC_SYNC_CALIBRATION = "/calibration/sync"
TOPIC_TRUTH_LATENT = "/truth/latent"
TOPIC_TRUTH_GYRO = "/truth/gyro"
TOPIC_TRUTH_CALIBRATION = "/truth/calibration"

META_RECORDING = "phonedeblur.recording"
META_DEVICE = "phonedeblur.device"

#: topic → message class. Every topic of the format, with the schema it must carry.
TOPICS = {
    TOPIC_IMAGE: CompressedImage,
    TOPIC_FRAME_INFO: FrameInfo,
    TOPIC_CAMERA_CALIBRATION: CameraCalibration,
    TOPIC_GYRO: GyroBatch,
    TOPIC_SYNC_CALIBRATION: SyncCalibration,
    TOPIC_TRUTH_LATENT: CompressedImage,
    TOPIC_TRUTH_GYRO: GyroBatch,
    TOPIC_TRUTH_CALIBRATION: SyncCalibration,
}
REQUIRED_TOPICS = (TOPIC_IMAGE, TOPIC_FRAME_INFO, TOPIC_CAMERA_CALIBRATION, TOPIC_GYRO)

#: Default chunk size in bytes: small, so a crash loses little and chunks salvage well.
DEFAULT_CHUNK_SIZE = 256 * 1024
#: Gyro samples per GyroBatch message written by :meth:`RecordingWriter.add_gyro`.
GYRO_BATCH = 20


# --------------------------------------------------------------------------- conversions
def encode_image(image: np.ndarray, encoding: str = "jpeg", quality: int = 95) -> bytes:
    """Encode an RGB or grey uint8/uint16 image as JPEG or PNG bytes."""
    img = image[..., ::-1] if image.ndim == 3 else image
    if encoding == "jpeg":
        if image.dtype != np.uint8:
            raise ValidationError(f"JPEG needs uint8, got {image.dtype}")
        ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(img), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    elif encoding == "png":
        ok, buf = cv2.imencode(".png", np.ascontiguousarray(img), [cv2.IMWRITE_PNG_COMPRESSION, 3])
    else:
        raise ValidationError(f"unknown image encoding {encoding!r} (jpeg or png)")
    if not ok:
        raise RecordingError(f"OpenCV failed to encode a {image.shape} image as {encoding}")
    return buf.tobytes()


#: JPEG Annex K luminance quantisation table (IJG quality 50), natural order.
_JPEG_LUMA_Q50 = np.array([
    16, 11, 10, 16, 24, 40, 51, 61, 12, 12, 14, 19, 26, 58, 60, 55, 14, 13, 16, 24, 40, 57, 69, 56,
    14, 17, 22, 29, 51, 87, 80, 62, 18, 22, 37, 56, 68, 109, 103, 77, 24, 35, 55, 64, 81, 104, 113, 92,
    49, 64, 78, 87, 103, 121, 120, 101, 72, 92, 95, 98, 112, 100, 103, 99], np.float64)


def jpeg_quality(data: bytes) -> int | None:
    """IJG-equivalent quality (1–100) of JPEG bytes, from their luminance quantisation
    table (the scale of table 0 against the Annex K table); None for anything that is not
    a baseline JPEG with such a table (PNG, truncated data). Encoders with their own tables
    get the IJG quality whose table has the same sum."""
    b = bytes(data[:65536])
    if b[:2] != b"\xff\xd8":
        return None
    i = 2
    while i + 4 <= len(b) and b[i] == 0xFF:
        marker, length = b[i + 1], int.from_bytes(b[i + 2:i + 4], "big")
        if marker == 0xDB:                                   # DQT: one or more tables
            j, end = i + 4, min(i + 2 + length, len(b))
            while j < end:
                precision, table_id = b[j] >> 4, b[j] & 15
                n = 128 if precision else 64
                if j + 1 + n > end:
                    return None
                vals = np.frombuffer(b[j + 1:j + 1 + n], np.dtype(">u2") if precision else np.uint8)
                if table_id == 0:
                    scale = 100.0 * vals.astype(np.float64).sum() / _JPEG_LUMA_Q50.sum()
                    q = 5000.0 / scale if scale > 100 else (200.0 - scale) / 2.0
                    return int(np.clip(round(q), 1, 100))
                j += 1 + n
        if marker == 0xDA:                                   # start of scan: no table found
            return None
        i += 2 + length
    return None


def decode_image(data: bytes, where: str) -> np.ndarray:
    """Decode JPEG/PNG bytes to an RGB (or grey) uint8/uint16 array."""
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise RecordingError(f"{where}: image data could not be decoded ({len(data)} bytes)")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else cv2.COLOR_BGR2RGB)
    return img


def gyro_to_batch(gyro: GyroSeries, first_index: int = 0) -> GyroBatch:
    w = gyro.omega_rad_s
    return GyroBatch(timestamp_ns=gyro.timestamps_ns.tolist(), omega_x_rad_s=w[:, 0].tolist(),
                     omega_y_rad_s=w[:, 1].tolist(), omega_z_rad_s=w[:, 2].tolist(),
                     first_sample_index=first_index)


def batch_to_arrays(msg: GyroBatch, where: str) -> tuple[np.ndarray, np.ndarray]:
    n = len(msg.timestamp_ns)
    if not (len(msg.omega_x_rad_s) == len(msg.omega_y_rad_s) == len(msg.omega_z_rad_s) == n):
        raise RecordingError(f"{where}: GyroBatch arrays have different lengths")
    t = np.array(msg.timestamp_ns, dtype=np.int64)
    w = np.stack([np.array(msg.omega_x_rad_s), np.array(msg.omega_y_rad_s),
                  np.array(msg.omega_z_rad_s)], axis=1) if n else np.zeros((0, 3))
    return t, w


def calibration_to_msg(c: Calibration) -> SyncCalibration:
    return SyncCalibration(td_ns=c.td_ns, focal_px=c.focal_px, readout_ns=c.readout_ns,
                           bias_x_rad_s=float(c.bias_rad_s[0]), bias_y_rad_s=float(c.bias_rad_s[1]),
                           bias_z_rad_s=float(c.bias_rad_s[2]), source=c.source,
                           std={k: float(v) for k, v in c.std.items()})


def msg_to_calibration(m: SyncCalibration) -> Calibration:
    return Calibration(td_ns=m.td_ns, focal_px=m.focal_px, readout_ns=m.readout_ns,
                       bias_rad_s=[m.bias_x_rad_s, m.bias_y_rad_s, m.bias_z_rad_s],
                       source=m.source or "nominal", std=dict(m.std))


def distortion_model_name(distortion) -> str:
    """The ROS/Foxglove name of OpenCV coefficients ``(k1, k2, p1, p2[, k3[, k4, k5, k6]])``:
    ``plumb_bob`` for up to 5, ``rational_polynomial`` for 8 (more are OpenCV-only)."""
    n = 0 if distortion is None else len(distortion)
    return "plumb_bob" if n <= 5 else "rational_polynomial"


def camera_to_msg(cam: CameraModel, timestamp_ns: int, frame_id: str = "camera") -> CameraCalibration:
    msg = CameraCalibration(frame_id=frame_id, width=cam.width, height=cam.height,
                            distortion_model=distortion_model_name(cam.distortion),
                            D=[] if cam.distortion is None else cam.distortion.tolist(),
                            K=cam.K.ravel().tolist(), R=np.eye(3).ravel().tolist(),
                            P=np.hstack([cam.K, np.zeros((3, 1))]).ravel().tolist())
    msg.timestamp.FromNanoseconds(int(timestamp_ns))
    return msg


def msg_to_camera(m: CameraCalibration) -> CameraModel:
    if len(m.K) != 9:
        raise RecordingError(f"{TOPIC_CAMERA_CALIBRATION}: K has {len(m.K)} values, expected 9")
    return CameraModel(K=np.array(m.K).reshape(3, 3), width=m.width, height=m.height,
                       distortion=np.array(m.D) if len(m.D) else None)


def device_to_metadata(device: DeviceInfo) -> dict[str, str]:
    return {"model": device.model, "clock_source": device.clock_source,
            "r_cam_imu": json.dumps(device.R_cam_imu.ravel().tolist())}


def metadata_to_device(meta: dict[str, str]) -> DeviceInfo:
    try:
        R = np.array(json.loads(meta.get("r_cam_imu", "null")) or np.eye(3).ravel().tolist()).reshape(3, 3)
    except (ValueError, TypeError) as e:
        raise RecordingError(f"metadata {META_DEVICE}: r_cam_imu is not 9 numbers: {e}") from e
    return DeviceInfo(model=meta.get("model", "unknown"), R_cam_imu=R,
                      clock_source=meta.get("clock_source", "unknown"))


# --------------------------------------------------------------------------- writing
class RecordingWriter:
    """Writes one recording. Lifecycle: ``start(...)``, ``add_*`` in time order, ``finish()``.

    Parameters
    ----------
    output : path or binary stream
    chunk_size : int
        Chunk size in bytes (uncompressed chunks).
    frame_id : str
        The camera's coordinate frame name in the image and calibration messages (an
        imported ROS bag keeps its source ``frame_id``).
    """

    def __init__(self, output: str | Path | BinaryIO, *, chunk_size: int = DEFAULT_CHUNK_SIZE,
                 frame_id: str = "camera"):
        self.frame_id = frame_id or "camera"
        self._own = isinstance(output, (str, Path))
        self._stream = open(output, "wb") if self._own else output
        self.path = str(output) if self._own else getattr(output, "name", "<stream>")
        self._writer = Writer(self._stream, chunk_size=chunk_size, compression=CompressionType.NONE,
                              index_types=IndexType.CHUNK | IndexType.MESSAGE | IndexType.METADATA,
                              enable_data_crcs=True)
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self._gyro_index = {TOPIC_GYRO: 0, TOPIC_TRUTH_GYRO: 0}
        self._started = False

    def start(self, device: DeviceInfo, *, extra_metadata: dict[str, str] | None = None) -> None:
        """Write the header and the format/device metadata records."""
        self._writer.start(profile="", library=f"phonedeblur {__version__}")
        meta = {"format": FORMAT_NAME, "format_version": "%d.%d" % FORMAT_VERSION,
                "writer": f"phonedeblur {__version__}"}
        meta.update(extra_metadata or {})
        self._writer.add_metadata(META_RECORDING, meta)
        self._writer.add_metadata(META_DEVICE, device_to_metadata(device))
        self._started = True

    def _channel(self, topic: str) -> int:
        if topic not in self._channels:
            cls = TOPICS[topic]
            name = cls.DESCRIPTOR.full_name
            if name not in self._schemas:
                self._schemas[name] = self._writer.register_schema(
                    name=name, encoding="protobuf", data=file_descriptor_set(cls.DESCRIPTOR))
            self._channels[topic] = self._writer.register_channel(
                topic=topic, message_encoding="protobuf", schema_id=self._schemas[name])
        return self._channels[topic]

    def write_raw(self, topic: str, data: bytes, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        """Write one already-serialised message on a format topic (used by the live link)."""
        if not self._started:
            raise RecordingError(f"{self.path}: write before start()")
        if topic not in TOPICS:
            raise RecordingError(f"{self.path}: {topic!r} is not a topic of the recording format")
        seq = self._seq.get(topic, 0)
        self._seq[topic] = seq + 1
        self._writer.add_message(self._channel(topic), log_time=int(log_time_ns), data=data,
                                 publish_time=int(log_time_ns if publish_time_ns is None else publish_time_ns),
                                 sequence=seq)

    def write(self, topic: str, message, log_time_ns: int) -> None:
        """Write one protobuf message on a format topic."""
        if not isinstance(message, TOPICS.get(topic, ())):
            raise RecordingError(f"{self.path}: topic {topic} carries {TOPICS[topic].DESCRIPTOR.full_name}")
        self.write_raw(topic, message.SerializeToString(), log_time_ns)

    def add_camera(self, camera: CameraModel, timestamp_ns: int) -> None:
        self.write(TOPIC_CAMERA_CALIBRATION, camera_to_msg(camera, timestamp_ns, self.frame_id), timestamp_ns)

    def add_calibration(self, calibration: Calibration, timestamp_ns: int, *, truth: bool = False) -> None:
        topic = TOPIC_TRUTH_CALIBRATION if truth else TOPIC_SYNC_CALIBRATION
        self.write(topic, calibration_to_msg(calibration), timestamp_ns)

    def add_frame(self, frame: Frame, *, encoding: str = "jpeg", quality: int = 95,
                  encoded: bytes | None = None) -> None:
        """Write a frame's metadata and image (``encoded`` bytes are written as given)."""
        info = FrameInfo(sequence=frame.sequence, timestamp_ns=frame.timestamp_ns,
                         exposure_ns=frame.exposure_ns, readout_ns=frame.readout_ns,
                         width=frame.width, height=frame.height)
        self.write(TOPIC_FRAME_INFO, info, frame.timestamp_ns)
        self._image(TOPIC_IMAGE, frame.image, frame.timestamp_ns, encoding, quality, encoded)

    def add_latent(self, timestamp_ns: int, image: np.ndarray) -> None:
        """Ground truth: the sharp latent image of the frame with this timestamp (PNG)."""
        self._image(TOPIC_TRUTH_LATENT, image, timestamp_ns, "png", 0, None)

    def _image(self, topic, image, timestamp_ns, encoding, quality, encoded):
        data = encoded if encoded is not None else encode_image(image, encoding, quality)
        msg = CompressedImage(frame_id=self.frame_id, data=data, format=encoding)
        msg.timestamp.FromNanoseconds(int(timestamp_ns))
        self.write(topic, msg, timestamp_ns)

    def add_gyro(self, gyro: GyroSeries, *, truth: bool = False, batch: int = GYRO_BATCH) -> None:
        """Write gyro samples in batches; log time of a batch is its first sample's."""
        topic = TOPIC_TRUTH_GYRO if truth else TOPIC_GYRO
        for i in range(0, len(gyro), batch):
            part = GyroSeries(gyro.timestamps_ns[i:i + batch], gyro.omega_rad_s[i:i + batch])
            self.write(topic, gyro_to_batch(part, self._gyro_index[topic]), int(part.timestamps_ns[0]))
            self._gyro_index[topic] += len(part)

    def flush(self, *, fsync: bool = False) -> None:
        """Write out the chunk in progress and flush the file (used by live recording).

        After ``flush`` a crash or ``kill -9`` loses nothing written so far: the file is
        a valid MCAP prefix that :func:`read_session` reads as truncated. ``fsync`` also
        asks the OS to put it on disk (survives power loss; slow). Each flush ends a chunk,
        so flushing more often than every few hundred ms makes many small chunks.
        """
        self._writer.flush()
        if fsync and hasattr(self._stream, "fileno"):
            import os

            os.fsync(self._stream.fileno())

    def finish(self) -> None:
        """Write the summary and close (the stream too, if this writer opened it)."""
        self._writer.finish()
        if self._own:
            self._stream.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self._started:
            self.finish()


def write_session(path: str | Path, session: Session, *, encoding: str = "jpeg", quality: int = 95,
                  encoded_frames: list[bytes] | None = None, chunk_size: int = DEFAULT_CHUNK_SIZE) -> None:
    """Write a whole :class:`Session` (and its ground truth, if any) to one MCAP file.

    Messages are written in log-time order so that a reader streaming the file sees time
    move forward. ``encoded_frames`` (one per frame) are written as given instead of
    re-encoding ``frame.image``.
    """
    starts = [f.timestamp_ns for f in session.frames[:1]] + [int(t) for t in session.gyro.timestamps_ns[:1]]
    t0 = min(starts, default=0)
    w = RecordingWriter(path, chunk_size=chunk_size)
    w.start(session.device, extra_metadata={k: str(v) for k, v in session.metadata.items()
                                            if isinstance(v, (str, int, float))})
    w.add_camera(session.camera, t0)
    w.add_calibration(session.calibration, t0)
    if session.truth is not None:
        w.add_calibration(session.truth.calibration, t0, truth=True)
    # interleave by time: events are (time, kind, payload)
    events = [(f.timestamp_ns, 1, i) for i, f in enumerate(session.frames)]
    gt = session.gyro.timestamps_ns
    events += [(int(gt[i]), 0, ("gyro", i)) for i in range(0, len(gt), GYRO_BATCH)]
    if session.truth is not None and session.truth.gyro is not None:
        tt = session.truth.gyro.timestamps_ns
        events += [(int(tt[i]), 0, ("truth", i)) for i in range(0, len(tt), 5 * GYRO_BATCH)]
    events.sort(key=lambda e: (e[0], e[1]))
    for _, kind, payload in events:
        if kind == 1:
            f = session.frames[payload]
            w.add_frame(f, encoding=encoding, quality=quality,
                        encoded=None if encoded_frames is None else encoded_frames[payload])
            if session.truth is not None and f.sequence in session.truth.latent:
                w.add_latent(f.timestamp_ns, session.truth.latent[f.sequence])
        else:
            which, i = payload
            g = session.gyro if which == "gyro" else session.truth.gyro
            n = GYRO_BATCH if which == "gyro" else 5 * GYRO_BATCH
            w.add_gyro(GyroSeries(g.timestamps_ns[i:i + n], g.omega_rad_s[i:i + n]),
                       truth=which == "truth", batch=n)
    w.finish()


# --------------------------------------------------------------------------- reading
@dataclass
class RawMessage:
    """One message as stored: its topic, schema name, times (ns) and serialised bytes."""

    topic: str
    schema_name: str
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    data: bytes


@dataclass
class ReadReport:
    """What reading a file found besides the messages.

    Attributes
    ----------
    truncated : bool
        The file ends before its footer (everything complete before the cut was read).
    problems : list of str
        Damaged or inconsistent parts that were skipped, each naming where.
    ignored_topics : dict
        Topics outside the format (counted, not read).
    counts : dict
        Messages read per format topic.
    metadata : dict
        MCAP metadata records by name.
    library : str
        The writing library named in the MCAP header.
    """

    path: str
    truncated: bool = False
    problems: list = field(default_factory=list)
    ignored_topics: dict = field(default_factory=dict)
    counts: dict = field(default_factory=dict)
    metadata: dict = field(default_factory=dict)
    library: str = ""


_U64 = struct.Struct("<Q")


def _parse_records(buf: memoryview, base: int, report: ReadReport, *, in_chunk: bool) -> Iterator:
    """Yield ``(opcode, body, offset)`` for every complete record in ``buf``.

    A partial record at the end sets ``report.truncated``; a partial uncompressed chunk is
    opened and its complete records are yielded too.
    """
    pos, n = 0, len(buf)
    while pos < n:
        if pos + 9 > n:
            report.truncated = True
            return
        opcode = buf[pos]
        length = _U64.unpack_from(buf, pos + 1)[0]
        end = pos + 9 + length
        if end > n:
            report.truncated = True
            if opcode == Opcode.CHUNK and not in_chunk:
                yield from _salvage_chunk(buf[pos + 9:], base + pos, report)
            return
        yield opcode, buf[pos + 9:end], base + pos
        pos = end
        if opcode == Opcode.FOOTER and not in_chunk:
            return


def _chunk_header(body: memoryview):
    start, end, usize = struct.unpack_from("<QQQ", body, 0)
    crc = struct.unpack_from("<I", body, 24)[0]
    clen = struct.unpack_from("<I", body, 28)[0]
    compression = bytes(body[32:32 + clen]).decode("utf-8", "replace")
    rlen = _U64.unpack_from(body, 32 + clen)[0]
    return crc, compression, rlen, 40 + clen


def _salvage_chunk(body: memoryview, offset: int, report: ReadReport) -> Iterator:
    try:
        crc, compression, rlen, hdr = _chunk_header(body)
    except struct.error:
        return
    if compression:
        report.problems.append(f"offset {offset}: truncated {compression} chunk cannot be salvaged")
        return
    yield from _parse_records(body[hdr:hdr + rlen], offset + hdr, report, in_chunk=True)


def _open_chunk(body: memoryview, offset: int, report: ReadReport):
    """``(records, damaged)`` of a complete chunk; ``damaged`` when its CRC does not match."""
    crc, compression, rlen, hdr = _chunk_header(body)
    data = body[hdr:hdr + rlen]
    if compression == "":
        raw = data
    else:
        from mcap.records import Chunk
        from mcap.stream_reader import get_chunk_data_stream

        chunk = Chunk.read(ReadDataStream(io.BytesIO(bytes(body))))
        stream, length = get_chunk_data_stream(chunk)
        raw = memoryview(stream.read(length))
    damaged = bool(crc) and zlib.crc32(raw) != crc
    return _parse_records(raw, offset + hdr, report, in_chunk=True), damaged


def iter_raw_messages(path: str | Path, report: ReadReport | None = None) -> Iterator[RawMessage]:
    """Yield every complete message of an MCAP file in file order, lazily.

    Fills ``report`` (truncation, problems, metadata, header library). Raises
    :class:`RecordingError` if the file is not an MCAP file at all.
    """
    path = str(path)
    report = report if report is not None else ReadReport(path)
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as e:
        raise RecordingError(f"{path}: cannot open: {e.strerror}") from e
    if data[:8] != MCAP_MAGIC:
        raise RecordingError(f"{path}: not an MCAP file (starts with {data[:8]!r})")
    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, str]] = {}

    def walk(records, damaged=False, chunk_offset=0):
        dropped: dict[str, int] = {}
        for opcode, body, offset in records:
            try:
                if opcode == Opcode.CHUNK:
                    yield from walk(*_open_chunk(body, offset, report), offset)
                elif opcode == Opcode.HEADER:
                    s = ReadDataStream(io.BytesIO(bytes(body)))
                    s.read_prefixed_string()
                    report.library = s.read_prefixed_string()
                elif opcode == Opcode.SCHEMA:
                    sch = Schema.read(ReadDataStream(io.BytesIO(bytes(body))))
                    schemas[sch.id] = sch.name
                elif opcode == Opcode.CHANNEL:
                    ch = Channel.read(ReadDataStream(io.BytesIO(bytes(body))))
                    channels[ch.id] = (ch.topic, schemas.get(ch.schema_id, ""))
                elif opcode == Opcode.METADATA:
                    md = Metadata.read(ReadDataStream(io.BytesIO(bytes(body))))
                    report.metadata[md.name] = dict(md.metadata)
                elif opcode == Opcode.MESSAGE:
                    m = Message.read(ReadDataStream(io.BytesIO(bytes(body))), len(body))
                    if m.channel_id not in channels:
                        report.problems.append(f"offset {offset}: message on unknown channel {m.channel_id}")
                        continue
                    topic, schema_name = channels[m.channel_id]
                    if damaged:
                        dropped[topic] = dropped.get(topic, 0) + 1
                        continue
                    yield RawMessage(topic, schema_name, m.log_time, m.publish_time, m.sequence, m.data)
            except (struct.error, UnicodeDecodeError, ValueError, EOFError, IndexError, McapError) as e:
                report.problems.append(f"offset {offset}: malformed record (opcode 0x{opcode:02x}): {e}")
        if damaged:
            report.problems.append(
                f"chunk at offset {chunk_offset}: CRC mismatch; its messages "
                f"were dropped ({', '.join(f'{t}: {n}' for t, n in dropped.items()) or 'none'}), "
                f"its schema/channel records kept")

    yield from walk(_parse_records(memoryview(data)[8:], 8, report, in_chunk=False))
    if not report.truncated and not data.endswith(MCAP_MAGIC):
        report.truncated = True


def _check_format(report: ReadReport) -> None:
    meta = report.metadata.get(META_RECORDING)
    if meta is None:
        if report.truncated and not report.counts:
            raise RecordingError(f"{report.path}: truncated before any phonedeblur content")
        raise RecordingError(
            f"{report.path}: an MCAP file, but not a phonedeblur recording (no '{META_RECORDING}' "
            f"metadata; written by {report.library or 'an unknown library'}). "
            f"Use `phonedeblur import` for other formats")
    version = meta.get("format_version", "")
    try:
        major, minor = (int(x) for x in version.split("."))
    except ValueError:
        raise RecordingError(f"{report.path}: format_version {version!r} is not MAJOR.MINOR") from None
    if major != FORMAT_VERSION[0]:
        raise UnsupportedVersionError(
            f"{report.path}: recording format {version} (written by {meta.get('writer', '?')}); this "
            f"phonedeblur reads {FORMAT_VERSION[0]}.x — upgrade phonedeblur or convert the file")
    if minor > FORMAT_VERSION[1]:
        report.problems.append(f"format {version} is newer than {FORMAT_VERSION[0]}.{FORMAT_VERSION[1]}: "
                               f"fields added since are ignored")


def read_session(path: str | Path) -> tuple[Session, ReadReport]:
    """Read a recording into a :class:`Session` and a :class:`ReadReport`.

    Complete, truncated and partly damaged files are read; what was skipped is listed in
    ``report.problems`` and a cut is flagged by ``report.truncated``. Unknown topics are
    counted in ``report.ignored_topics``. Raises :class:`RecordingError` for a file that is
    not MCAP, not a phonedeblur recording, lacks a required topic, or has an unsupported
    major version (:class:`UnsupportedVersionError`).
    """
    report = ReadReport(str(path))
    infos: dict[int, FrameInfo] = {}
    images: dict[int, bytes] = {}
    latents: dict[int, bytes] = {}
    gyro_parts, truth_parts = [], []
    camera = calib = truth_calib = None
    for m in iter_raw_messages(path, report):
        cls = TOPICS.get(m.topic)
        if cls is None:
            report.ignored_topics[m.topic] = report.ignored_topics.get(m.topic, 0) + 1
            continue
        where = f"{report.path}: {m.topic} message at log time {m.log_time_ns} ns"
        if m.schema_name != cls.DESCRIPTOR.full_name:
            report.problems.append(f"{where}: schema {m.schema_name!r}, expected "
                                   f"{cls.DESCRIPTOR.full_name!r}; skipped")
            continue
        try:
            msg = cls.FromString(m.data)
        except Exception as e:  # protobuf raises DecodeError and others
            report.problems.append(f"{where}: undecodable ({e}); skipped")
            continue
        report.counts[m.topic] = report.counts.get(m.topic, 0) + 1
        if m.topic == TOPIC_IMAGE:
            images[msg.timestamp.ToNanoseconds()] = msg.data
        elif m.topic == TOPIC_TRUTH_LATENT:
            latents[msg.timestamp.ToNanoseconds()] = msg.data
        elif m.topic == TOPIC_FRAME_INFO:
            infos[msg.timestamp_ns] = msg
        elif m.topic in (TOPIC_GYRO, TOPIC_TRUTH_GYRO):
            try:
                (gyro_parts if m.topic == TOPIC_GYRO else truth_parts).append(batch_to_arrays(msg, where))
            except RecordingError as e:
                report.problems.append(str(e))
        elif m.topic == TOPIC_CAMERA_CALIBRATION and camera is None:
            camera = msg
        elif m.topic == TOPIC_SYNC_CALIBRATION:
            calib = msg  # the last one wins: later estimates supersede earlier ones
        elif m.topic == TOPIC_TRUTH_CALIBRATION:
            truth_calib = msg
    _check_format(report)
    if camera is None:
        camera = _nominal_camera(report)
    missing = [t for t in REQUIRED_TOPICS if not report.counts.get(t)
               and not (t == TOPIC_CAMERA_CALIBRATION and camera is not None)]
    if missing:
        cut = " (the file is truncated)" if report.truncated else ""
        raise RecordingError(f"{report.path}: required topic(s) missing: {', '.join(missing)}{cut}")
    try:
        cam = msg_to_camera(camera)
    except ValidationError as e:
        raise RecordingError(f"{report.path}: {TOPIC_CAMERA_CALIBRATION}: {e}") from e
    try:
        device = metadata_to_device(report.metadata.get(META_DEVICE, {}))
    except ValidationError as e:
        raise RecordingError(f"{report.path}: metadata {META_DEVICE}: {e}") from e

    frames = []
    for ts in sorted(infos):
        info = infos[ts]
        where = f"{report.path}: frame {info.sequence} (t={ts} ns)"
        if ts not in images:
            report.problems.append(f"{where}: frame_info without image; skipped")
            continue
        try:
            data = images.pop(ts)
            img = decode_image(data, where)
            if img.shape[:2] != (info.height, info.width) or img.shape[:2] != (cam.height, cam.width):
                raise RecordingError(f"{where}: image is {img.shape[1]}x{img.shape[0]}, frame_info says "
                                     f"{info.width}x{info.height}, camera {cam.width}x{cam.height}")
            frames.append(Frame(img, info.sequence, ts, info.exposure_ns, info.readout_ns, jpeg_quality(data)))
        except (RecordingError, ValidationError) as e:
            report.problems.append(f"{e}; skipped")
    for ts in sorted(images):
        report.problems.append(f"{report.path}: image at t={ts} ns without frame_info; skipped")

    gyro = _merge_gyro(gyro_parts, report, TOPIC_GYRO)
    calibration = Calibration(focal_px=cam.focal_px, readout_ns=frames[0].readout_ns if frames else 0,
                              source="nominal")
    if calib is not None:
        try:
            calibration = msg_to_calibration(calib)
        except ValidationError as e:
            report.problems.append(f"{report.path}: {TOPIC_SYNC_CALIBRATION}: {e}; using the nominal camera")
    truth = None
    if truth_calib is not None:
        try:
            msg_to_calibration(truth_calib)
        except ValidationError as e:
            report.problems.append(f"{report.path}: {TOPIC_TRUTH_CALIBRATION}: {e}; ground truth dropped")
            truth_calib = None
    if truth_calib is not None:
        by_ts = {f.timestamp_ns: f.sequence for f in frames}
        latent = {}
        for ts, data in latents.items():
            if ts in by_ts:
                try:
                    latent[by_ts[ts]] = decode_image(data, f"{report.path}: latent at t={ts} ns")
                except RecordingError as e:
                    report.problems.append(str(e))
        truth = GroundTruth(calibration=msg_to_calibration(truth_calib), latent=latent,
                            gyro=_merge_gyro(truth_parts, report, TOPIC_TRUTH_GYRO) if truth_parts else None)
    meta = dict(report.metadata.get(META_RECORDING, {}))
    session = Session(camera=cam, device=device, calibration=calibration, frames=tuple(frames),
                      gyro=gyro, truth=truth, metadata=meta)
    if report.truncated:
        log.warning("%s is truncated: read %d frames and %d gyro samples before the cut",
                    report.path, len(frames), len(gyro))
    for p in report.problems:
        log.warning("%s", p)
    return session, report


def _nominal_camera(report: ReadReport) -> CameraCalibration | None:
    """The device's nominal intrinsics from the recording metadata, if the topic was lost."""
    meta = report.metadata.get(META_RECORDING, {})
    try:
        k = json.loads(meta["nominal_k"])
        msg = CameraCalibration(width=int(meta["nominal_width"]), height=int(meta["nominal_height"]), K=k)
    except (KeyError, ValueError, TypeError):
        return None
    report.problems.append(f"{report.path}: no {TOPIC_CAMERA_CALIBRATION} message; using the device's nominal "
                           f"intrinsics from the metadata (nominal_k)")
    return msg


def _merge_gyro(parts, report: ReadReport, topic: str) -> GyroSeries:
    """Concatenate gyro batches, sort by time, drop exact duplicates and non-finite samples."""
    if not parts:
        return GyroSeries(np.zeros(0, np.int64), np.zeros((0, 3)))
    t = np.concatenate([p[0] for p in parts])
    w = np.concatenate([p[1] for p in parts])
    finite = np.all(np.isfinite(w), axis=1)
    if not finite.all():
        bad = np.flatnonzero(~finite)
        report.problems.append(f"{report.path}: {topic}: {bad.size} non-finite samples dropped, "
                               f"first at t={t[bad[0]]} ns")
        t, w = t[finite], w[finite]
    order = np.argsort(t, kind="stable")
    t, w = t[order], w[order]
    keep = np.concatenate([[True], np.diff(t) > 0])
    if not keep.all():
        report.problems.append(f"{report.path}: {topic}: {int((~keep).sum())} samples with repeated "
                               f"timestamps dropped")
    return GyroSeries(t[keep], w[keep])
