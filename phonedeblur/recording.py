"""Read and write phonedeblur recordings (MCAP + protobuf), format version 1.1.

1.1 adds further cameras (wide + tele...): each on its own topics under
``/cameras/<name>/`` (:func:`camera_topic`), the extrinsics in the ``phonedeblur.cameras``
metadata record (:data:`META_CAMERAS`), and the simulator's truth depth maps
(:data:`TOPIC_TRUTH_DEPTH`). A 1.0 file is a 1.1 file with one camera; a 1.0 reader
reads a 1.1 file's main camera and counts the rest as unknown topics.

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
import os
import struct
import zlib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import BinaryIO, Iterator

import cv2
import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Metadata, Schema
from mcap.writer import CompressionType, IndexType, Writer

from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3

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
    GyroSeries,
    Session,
)

log = logging.getLogger(__name__)

MCAP_MAGIC = b"\x89MCAP0\r\n"
FORMAT_NAME = "phonedeblur-recording"
FORMAT_VERSION = (1, 1)

TOPIC_IMAGE = "/camera/image"
TOPIC_FRAME_INFO = "/camera/frame_info"
TOPIC_CAMERA_CALIBRATION = "/camera/calibration"
TOPIC_GYRO = "/imu/gyro"
TOPIC_SYNC_CALIBRATION = "/calibration/sync"
TOPIC_TRUTH_LATENT = "/truth/latent"
TOPIC_TRUTH_GYRO = "/truth/gyro"
TOPIC_TRUTH_CALIBRATION = "/truth/calibration"
#: Simulator truth (1.1): the depth map of a frame, a 16-bit PNG of millimetres along the
#: camera axis (0: unknown), stamped with the frame's timestamp.
TOPIC_TRUTH_DEPTH = "/truth/depth"
#: Views for Foxglove, derived from the topics above and not read back: one
#: ``foxglove.Vector3`` per gyro sample (rad/s, IMU frame, log time = sample time) so the
#: Plot panel draws ``/imu/gyro_sample.x`` as a line, and the ``foxglove.FrameTransform``
#: of ``R_cam_imu`` (parent ``imu``, child the camera frame) for the 3D panel.
TOPIC_GYRO_SAMPLE = "/imu/gyro_sample"
TOPIC_TF = "/tf"
#: Parent frame of :data:`TOPIC_TF`.
IMU_FRAME_ID = "imu"

META_RECORDING = "phonedeblur.recording"
META_DEVICE = "phonedeblur.device"
#: 1.1: the further cameras. Keys: ``names`` (comma-separated), and per name
#: ``<name>.R_main_cam`` (JSON, 9 numbers, row-major) and ``<name>.t_main_cam_m`` (JSON, 3
#: numbers, metres): ``x_main = R_main_cam x_cam + t_main_cam_m``; ``truth.pivot_m``
#: (simulator truth: the centre of rotation in the main camera's frame, m).
META_CAMERAS = "phonedeblur.cameras"
#: 1.1: the topics of camera ``<name>`` are ``/cameras/<name>/<suffix>``.
CAMERAS_PREFIX = "/cameras/"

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
#: topic → message class of the topics only files carry (simulator truth the live link has
#: no message type for): read and written like :data:`TOPICS`.
FILE_TOPICS = {
    TOPIC_TRUTH_DEPTH: CompressedImage,
}
#: suffix of a further camera's topic → the main camera's topic it mirrors (same schema).
CAMERA_TOPIC_SUFFIXES = {
    "image": TOPIC_IMAGE,
    "frame_info": TOPIC_FRAME_INFO,
    "calibration": TOPIC_CAMERA_CALIBRATION,
    "sync": TOPIC_SYNC_CALIBRATION,
    "truth/latent": TOPIC_TRUTH_LATENT,
    "truth/calibration": TOPIC_TRUTH_CALIBRATION,
    "truth/depth": TOPIC_TRUTH_DEPTH,
}
_SUFFIX_OF = {v: k for k, v in CAMERA_TOPIC_SUFFIXES.items()}
#: Most further cameras one session may declare (a bound on what a file can make a reader hold).
MAX_CAMERAS = 8


def camera_topic(name: str, topic: str) -> str:
    """Topic of further camera ``name`` that mirrors the main camera's ``topic``
    (``camera_topic("tele", TOPIC_IMAGE) == "/cameras/tele/image"``)."""
    if topic not in _SUFFIX_OF:
        raise ValidationError(f"{topic!r} has no per-camera form (one of {sorted(_SUFFIX_OF)})")
    return f"{CAMERAS_PREFIX}{name}/{_SUFFIX_OF[topic]}"


def split_camera_topic(topic: str) -> tuple[str, str] | None:
    """``(name, main topic)`` of a further camera's topic, None for any other topic."""
    if not topic.startswith(CAMERAS_PREFIX):
        return None
    name, _, suffix = topic[len(CAMERAS_PREFIX):].partition("/")
    base = CAMERA_TOPIC_SUFFIXES.get(suffix)
    if not name or base is None or not all(c.isalnum() or c in "_-" for c in name) or name == "main":
        return None
    return name, base


def topic_class(topic: str):
    """Message class of a format topic (a further camera's too, a file-only one), None if not one."""
    cls = TOPICS.get(topic) or FILE_TOPICS.get(topic)
    if cls is None:
        split = split_camera_topic(topic)
        cls = (TOPICS.get(split[1]) or FILE_TOPICS.get(split[1])) if split else None
    return cls
#: topic → message class of the views for Foxglove (written by :class:`RecordingWriter`,
#: counted but never decoded by :func:`read_session`; not part of the live link).
VIEW_TOPICS = {
    TOPIC_GYRO_SAMPLE: Vector3,
    TOPIC_TF: FrameTransform,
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


#: Largest image (pixels) decoded by default: 50 MP, a phone's full-resolution still
#: (8192×6144 = 50.3 MP). Anything larger is refused from its header, before decoding.
MAX_IMAGE_PIXELS = 50_331_648

_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_PNG_CHANNELS = {0: 1, 2: 3, 3: 3, 4: 2, 6: 4}
_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


@dataclass(frozen=True)
class ImageHeader:
    """What an encoded image's header says: ``format`` (``"jpeg"``/``"png"``), size in
    pixels, channels and bytes per sample of the decoded array."""

    format: str
    width: int
    height: int
    channels: int
    bytes_per_sample: int = 1

    @property
    def decoded_bytes(self) -> int:
        return self.width * self.height * self.channels * self.bytes_per_sample


def image_header(data: bytes) -> ImageHeader | None:
    """Parse the size of JPEG (the SOF segment) or PNG (IHDR) bytes without decoding;
    ``None`` for anything else or a header cut short."""
    b = bytes(data[:8]) if len(data) >= 8 else bytes(data)
    if b.startswith(_PNG_MAGIC):
        if len(data) < 26 or bytes(data[12:16]) != b"IHDR":
            return None
        w, h = struct.unpack_from(">II", data, 16)
        depth, colour = data[24], data[25]
        return ImageHeader("png", w, h, _PNG_CHANNELS.get(colour, 4), 2 if depth == 16 else 1)
    if not b.startswith(b"\xff\xd8"):
        return None
    i, n = 2, min(len(data), 1 << 20)  # the SOF comes before the scan, in the first segments
    while i + 4 <= n:
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0x01,) or 0xD0 <= marker <= 0xD7:  # standalone markers
            i += 2
            continue
        length = int.from_bytes(data[i + 2:i + 4], "big")
        if marker in _JPEG_SOF:
            if i + 10 > len(data):
                return None
            h, w = struct.unpack_from(">HH", data, i + 5)
            return ImageHeader("jpeg", w, h, data[i + 9], 1)
        if marker == 0xDA or length < 2:
            return None
        i += 2 + length
    return None


def check_image_header(data: bytes, where: str, *, max_pixels: int = MAX_IMAGE_PIXELS,
                       size: tuple[int, int] | None = None) -> ImageHeader:
    """The header of encoded image bytes, checked before any decoding: JPEG or PNG, at
    most ``max_pixels``, and ``size`` = (width, height) if given. Raises
    :class:`RecordingError` naming ``where``."""
    head = image_header(data)
    if head is None:
        raise RecordingError(f"{where}: image data is not a JPEG or PNG with a readable header "
                             f"({len(data)} bytes)")
    if head.width * head.height > max_pixels or not head.width or not head.height:
        raise RecordingError(f"{where}: image header says {head.width}x{head.height} "
                             f"(limit {max_pixels} pixels); not decoded")
    if size is not None and (head.width, head.height) != tuple(size):
        raise RecordingError(f"{where}: image is {head.width}x{head.height}, expected {size[0]}x{size[1]}")
    return head


def decode_image(data: bytes, where: str, *, max_pixels: int = MAX_IMAGE_PIXELS,
                 size: tuple[int, int] | None = None) -> np.ndarray:
    """Decode JPEG/PNG bytes to an RGB (or grey) uint8/uint16 array.

    The size is read from the header and checked first (:func:`check_image_header`), so
    a decompression bomb (a small file announcing a huge image) is refused without
    allocating it."""
    head = check_image_header(data, where, max_pixels=max_pixels, size=size)
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise RecordingError(f"{where}: image data could not be decoded ({len(data)} bytes)")
    if img.shape[:2] != (head.height, head.width):
        raise RecordingError(f"{where}: decoded {img.shape[1]}x{img.shape[0]}, header said "
                             f"{head.width}x{head.height}")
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


def quaternion_from_matrix(R: np.ndarray) -> tuple[float, float, float, float]:
    """Unit quaternion ``(x, y, z, w)`` (Hamilton) of a rotation matrix, ``w >= 0``
    (Shepperd's method: the largest of the four squared components first)."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    cands = np.array([1 + tr, 1 + 2 * R[0, 0] - tr, 1 + 2 * R[1, 1] - tr, 1 + 2 * R[2, 2] - tr])
    k = int(np.argmax(cands))
    r = np.sqrt(max(cands[k], 0.0))
    if k == 0:
        q = [(R[2, 1] - R[1, 2]) / (2 * r), (R[0, 2] - R[2, 0]) / (2 * r), (R[1, 0] - R[0, 1]) / (2 * r), r / 2]
    elif k == 1:
        q = [r / 2, (R[0, 1] + R[1, 0]) / (2 * r), (R[0, 2] + R[2, 0]) / (2 * r), (R[2, 1] - R[1, 2]) / (2 * r)]
    elif k == 2:
        q = [(R[0, 1] + R[1, 0]) / (2 * r), r / 2, (R[1, 2] + R[2, 1]) / (2 * r), (R[0, 2] - R[2, 0]) / (2 * r)]
    else:
        q = [(R[0, 2] + R[2, 0]) / (2 * r), (R[1, 2] + R[2, 1]) / (2 * r), r / 2, (R[1, 0] - R[0, 1]) / (2 * r)]
    q = np.array(q) / np.linalg.norm(q)
    if q[3] < 0:
        q = -q
    return tuple(float(v) for v in q)


def frame_transform(R_cam_imu: np.ndarray, timestamp_ns: int, camera_frame_id: str) -> FrameTransform:
    """``foxglove.FrameTransform`` from the IMU frame (parent) to the camera frame (child).

    Foxglove (like ROS TF) gives the child's pose in the parent frame, ``p_parent = R p_child
    + t``, so the rotation is ``R_imu_cam = R_cam_imuᵀ``; the translation is unknown to the
    recording and written as 0.
    """
    x, y, z, w = quaternion_from_matrix(np.asarray(R_cam_imu).T)
    msg = FrameTransform(parent_frame_id=IMU_FRAME_ID, child_frame_id=camera_frame_id)
    msg.rotation.x, msg.rotation.y, msg.rotation.z, msg.rotation.w = x, y, z, w
    msg.timestamp.FromNanoseconds(int(timestamp_ns))
    return msg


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


def cameras_to_metadata(cameras, truth_pivot_m=None) -> dict[str, str]:
    """The :data:`META_CAMERAS` record of further cameras (:class:`~phonedeblur.model.CameraStream`)."""
    meta = {"names": ",".join(c.name for c in cameras)}
    for c in cameras:
        meta[f"{c.name}.R_main_cam"] = json.dumps(np.asarray(c.R_main_cam).ravel().tolist())
        meta[f"{c.name}.t_main_cam_m"] = json.dumps(np.asarray(c.t_main_cam_m).ravel().tolist())
    if truth_pivot_m is not None:
        meta["truth.pivot_m"] = json.dumps(np.asarray(truth_pivot_m, dtype=np.float64).ravel().tolist())
    return meta


def metadata_to_extrinsics(meta: dict[str, str], name: str) -> tuple[np.ndarray, np.ndarray]:
    """``(R_main_cam, t_main_cam_m)`` of camera ``name`` from a :data:`META_CAMERAS` record.

    Raises :class:`RecordingError` naming the key if one is missing or not numbers."""
    out = []
    for key, shape in ((f"{name}.R_main_cam", (3, 3)), (f"{name}.t_main_cam_m", (3,))):
        if key not in meta:
            raise RecordingError(f"metadata {META_CAMERAS}: no {key!r}")
        try:
            a = np.asarray(json.loads(meta[key]), dtype=np.float64).reshape(shape)
        except (ValueError, TypeError) as e:
            raise RecordingError(f"metadata {META_CAMERAS}: {key} is not {int(np.prod(shape))} numbers: {e}") from e
        if not np.all(np.isfinite(a)):
            raise RecordingError(f"metadata {META_CAMERAS}: {key} has non-finite values")
        out.append(a)
    return out[0], out[1]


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
    gyro_samples : bool
        Also write :data:`TOPIC_GYRO_SAMPLE` (one message per gyro sample, for Foxglove's
        Plot panel). Each sample is written just before the first later-stamped message,
        so a file written in log-time order stays in log-time order.
    """

    def __init__(self, output: str | Path | BinaryIO, *, chunk_size: int = DEFAULT_CHUNK_SIZE,
                 frame_id: str = "camera", gyro_samples: bool = True):
        self.frame_id = frame_id or "camera"
        self.gyro_samples = gyro_samples
        self._pending_samples: list[tuple[int, float, float, float]] = []
        self._device: DeviceInfo | None = None
        self._tf_written = False
        #: messages whose (negative) log time was written as 0: MCAP times are unsigned
        self.negative_times = 0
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

    def start(self, device: DeviceInfo, *, extra_metadata: dict[str, str] | None = None,
              cameras: tuple = (), truth_pivot_m=None) -> None:
        """Write the header and the format/device metadata records (and, with further
        cameras — :class:`~phonedeblur.model.CameraStream` — their :data:`META_CAMERAS` record)."""
        self._writer.start(profile="", library=f"phonedeblur {__version__}")
        meta = {"format": FORMAT_NAME, "format_version": "%d.%d" % FORMAT_VERSION,
                "writer": f"phonedeblur {__version__}"}
        meta.update(extra_metadata or {})
        self._writer.add_metadata(META_RECORDING, meta)
        self._writer.add_metadata(META_DEVICE, device_to_metadata(device))
        if cameras:
            self._writer.add_metadata(META_CAMERAS, cameras_to_metadata(cameras, truth_pivot_m))
        self._device = device
        self._started = True

    def _channel(self, topic: str) -> int:
        if topic not in self._channels:
            cls = topic_class(topic) or VIEW_TOPICS[topic]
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
        if topic_class(topic) is None:
            raise RecordingError(f"{self.path}: {topic!r} is not a topic of the recording format")
        if log_time_ns < 0:
            # MCAP log times are unsigned; the message keeps its own (signed) timestamps
            self.negative_times += 1
            log_time_ns = 0
            publish_time_ns = None
        if self._pending_samples:
            self._write_samples(int(log_time_ns))
        seq = self._seq.get(topic, 0)
        self._seq[topic] = seq + 1
        self._writer.add_message(self._channel(topic), log_time=int(log_time_ns), data=data,
                                 publish_time=int(log_time_ns if publish_time_ns is None else publish_time_ns),
                                 sequence=seq)
        if topic == TOPIC_CAMERA_CALIBRATION and self._device is not None and not self._tf_written:
            self._tf_written = True
            tf = frame_transform(self._device.R_cam_imu, log_time_ns, self.frame_id)
            self._writer.add_message(self._channel(TOPIC_TF), log_time=int(log_time_ns), data=tf.SerializeToString(),
                                     publish_time=int(log_time_ns), sequence=0)
        if topic == TOPIC_GYRO and self.gyro_samples:
            try:
                t, w = batch_to_arrays(GyroBatch.FromString(data), f"{self.path}: {topic}")
            except Exception:  # noqa: BLE001 - a damaged batch is the reader's to report; no view of it
                return
            self._pending_samples.extend(zip(t.tolist(), *w.T.tolist()))

    def _write_samples(self, until_ns: int | None = None) -> None:
        """Write the pending per-sample gyro messages stamped ``<= until_ns`` (all: None)."""
        pending = self._pending_samples
        n = len(pending) if until_ns is None else next((i for i, s in enumerate(pending) if s[0] > until_ns),
                                                       len(pending))
        if not n:
            return
        ch = self._channel(TOPIC_GYRO_SAMPLE)
        seq = self._seq.get(TOPIC_GYRO_SAMPLE, 0)
        for t, x, y, z in pending[:n]:
            if t < 0:  # MCAP log times are unsigned; the batch itself carries it
                continue
            self._writer.add_message(ch, log_time=int(t), publish_time=int(t), sequence=seq,
                                     data=Vector3(x=x, y=y, z=z).SerializeToString())
            seq += 1
        self._seq[TOPIC_GYRO_SAMPLE] = seq
        del pending[:n]

    def write(self, topic: str, message, log_time_ns: int) -> None:
        """Write one protobuf message on a format topic."""
        cls = topic_class(topic)
        if cls is None or not isinstance(message, cls):
            raise RecordingError(f"{self.path}: topic {topic} carries "
                                 f"{cls.DESCRIPTOR.full_name if cls else 'nothing (not a format topic)'}")
        self.write_raw(topic, message.SerializeToString(), log_time_ns)

    def _topic(self, topic: str, camera: str | None) -> str:
        return topic if camera is None else camera_topic(camera, topic)

    def add_camera(self, camera: CameraModel, timestamp_ns: int, *, name: str | None = None) -> None:
        """The intrinsics (followed, the first time, by the device's ``R_cam_imu`` as a
        :data:`TOPIC_TF` transform). ``name``: of a further camera (its own topic)."""
        self.write(self._topic(TOPIC_CAMERA_CALIBRATION, name),
                   camera_to_msg(camera, timestamp_ns, name or self.frame_id), timestamp_ns)

    def add_calibration(self, calibration: Calibration, timestamp_ns: int, *, truth: bool = False,
                        name: str | None = None) -> None:
        topic = TOPIC_TRUTH_CALIBRATION if truth else TOPIC_SYNC_CALIBRATION
        self.write(self._topic(topic, name), calibration_to_msg(calibration), timestamp_ns)

    def add_frame(self, frame: Frame, *, encoding: str = "jpeg", quality: int = 95,
                  encoded: bytes | None = None, name: str | None = None) -> None:
        """Write a frame's metadata and image (``encoded`` bytes are written as given);
        ``name``: a further camera's frame."""
        info = FrameInfo(sequence=frame.sequence, timestamp_ns=frame.timestamp_ns,
                         exposure_ns=frame.exposure_ns, readout_ns=frame.readout_ns,
                         width=frame.width, height=frame.height)
        self.write(self._topic(TOPIC_FRAME_INFO, name), info, frame.timestamp_ns)
        self._image(self._topic(TOPIC_IMAGE, name), frame.image, frame.timestamp_ns, encoding, quality, encoded,
                    name)

    def add_latent(self, timestamp_ns: int, image: np.ndarray, *, name: str | None = None) -> None:
        """Ground truth: the sharp latent image of the frame with this timestamp (PNG)."""
        self._image(self._topic(TOPIC_TRUTH_LATENT, name), image, timestamp_ns, "png", 0, None, name)

    def add_depth(self, timestamp_ns: int, depth_m: np.ndarray, *, name: str | None = None) -> None:
        """Ground truth (1.1): the depth map (m) of the frame with this timestamp, as a 16-bit
        PNG of millimetres (0: unknown; beyond 65.535 m clipped)."""
        d = np.asarray(depth_m, dtype=np.float64)
        mm = np.where(np.isfinite(d) & (d > 0), np.clip(np.round(d * 1000.0), 1, 65535), 0).astype(np.uint16)
        self._image(self._topic(TOPIC_TRUTH_DEPTH, name), mm, timestamp_ns, "png", 0, None, name)

    def _image(self, topic, image, timestamp_ns, encoding, quality, encoded, name=None):
        data = encoded if encoded is not None else encode_image(image, encoding, quality)
        msg = CompressedImage(frame_id=name or self.frame_id, data=data, format=encoding)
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
        self._write_samples()
        self._writer.flush()
        if fsync and hasattr(self._stream, "fileno"):
            import os

            os.fsync(self._stream.fileno())

    def finish(self) -> None:
        """Write the summary and close (the stream too, if this writer opened it)."""
        self._write_samples()
        self._writer.finish()
        if self._own:
            self._stream.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self._started:
            self.finish()


def write_session(path: str | Path, session: Session, *, encoding: str = "jpeg", quality: int = 95,
                  encoded_frames: list[bytes] | None = None, chunk_size: int = DEFAULT_CHUNK_SIZE,
                  camera_encoded: dict | None = None) -> None:
    """Write a whole :class:`Session` (its further cameras and ground truth, if any) to one MCAP file.

    Messages are written in log-time order so that a reader streaming the file sees time
    move forward. ``encoded_frames`` (one per frame) are written as given instead of
    re-encoding ``frame.image``; ``camera_encoded`` (camera name → one per frame) likewise
    for the further cameras.
    """
    starts = [f.timestamp_ns for f in session.frames[:1]] + [int(t) for t in session.gyro.timestamps_ns[:1]]
    if session.truth is not None and session.truth.gyro is not None and len(session.truth.gyro):
        starts.append(int(session.truth.gyro.timestamps_ns[0]))  # the calibrations precede every message
    starts += [c.frames[0].timestamp_ns for c in session.cameras if c.frames]
    t0 = min(starts, default=0)
    w = RecordingWriter(path, chunk_size=chunk_size,
                        frame_id=str(session.metadata.get("import.camera_frame_id", "camera")))
    truth = session.truth
    w.start(session.device, extra_metadata={k: str(v) for k, v in session.metadata.items()
                                            if isinstance(v, (str, int, float))},
            cameras=session.cameras, truth_pivot_m=None if truth is None else truth.pivot_m)
    w.add_camera(session.camera, t0)
    w.add_calibration(session.calibration, t0)
    if truth is not None:
        w.add_calibration(truth.calibration, t0, truth=True)
    for c in session.cameras:
        w.add_camera(c.camera, t0, name=c.name)
        w.add_calibration(c.calibration, t0, name=c.name)
        if c.truth_latent or c.truth_depth_m:
            w.add_calibration(c.calibration if truth is None else replace(c.calibration, source="truth"), t0,
                              truth=True, name=c.name)
    # interleave by time: events are (time, kind, payload); kind 1: main frame, 2: a further camera's
    events = [(f.timestamp_ns, 1, i) for i, f in enumerate(session.frames)]
    events += [(f.timestamp_ns, 2, (k, i)) for k, c in enumerate(session.cameras) for i, f in enumerate(c.frames)]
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
            if truth is not None and f.sequence in truth.latent:
                w.add_latent(f.timestamp_ns, truth.latent[f.sequence])
            if truth is not None and f.sequence in truth.depth_m:
                w.add_depth(f.timestamp_ns, truth.depth_m[f.sequence])
        elif kind == 2:
            c = session.cameras[payload[0]]
            f = c.frames[payload[1]]
            enc = None if camera_encoded is None else camera_encoded.get(c.name)
            w.add_frame(f, encoding=encoding, quality=quality, encoded=None if enc is None else enc[payload[1]],
                        name=c.name)
            if f.sequence in c.truth_latent:
                w.add_latent(f.timestamp_ns, c.truth_latent[f.sequence], name=c.name)
            if f.sequence in c.truth_depth_m:
                w.add_depth(f.timestamp_ns, c.truth_depth_m[f.sequence], name=c.name)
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
        Messages that decoded, per format topic.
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
    #: problems counted by kind (``report.problems`` lists the first descriptions)
    problem_counts: dict = field(default_factory=dict)
    #: the complete frames read (:class:`phonedeblur.ingest.FrameRecord`: info, image header, quality)
    frames: list = field(default_factory=list)
    #: the same for each further camera (format 1.1), by name
    camera_frames: dict = field(default_factory=dict)
    #: ground-truth latent images that belong to a frame
    latent_images: int = 0
    #: how the file was read: ``"scan"`` (every record, chunk CRCs checked) or
    #: ``"summary"`` (the summary section and message indexes: :func:`read_summary_session`)
    read_mode: str = "scan"
    #: why the summary could not be used (``read_summary_session`` fell back to the scan)
    summary_unusable: str = ""
    #: bytes of the file read (``read_summary_session``; the scan reads them all)
    bytes_read: int = 0


_U64 = struct.Struct("<Q")
_MSG_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time

#: Largest record the reader loads (a chunk, its decompressed records, a message or a
#: metadata record): 64 MiB. Our writer's chunks are 256 KiB; larger records are skipped
#: and reported, so a file can never make the reader allocate more than this at once.
MAX_RECORD_BYTES = 64 * 1024 * 1024
#: Top-level records the reader does not need (indexes, statistics, attachments): seeked over.
_SKIP_OPCODES = frozenset({Opcode.MESSAGE_INDEX, Opcode.CHUNK_INDEX, Opcode.ATTACHMENT, Opcode.ATTACHMENT_INDEX,
                           Opcode.STATISTICS, Opcode.METADATA_INDEX, Opcode.SUMMARY_OFFSET, Opcode.DATA_END})
#: The only records a chunk may hold (MCAP specification).
_CHUNK_OPCODES = frozenset({Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE})


def _parse_chunk_records(buf: memoryview, base: int, report: ReadReport, where: str, *,
                         partial: bool) -> Iterator:
    """Yield ``(opcode, body, offset)`` for the records inside a chunk.

    A record that a chunk may not hold (anything but schema, channel, message) or a record
    cut short ends the chunk with a problem (or, for ``partial`` chunks salvaged from a cut
    file, silently: the cut is already reported as truncation)."""
    pos, n = 0, len(buf)
    while pos < n:
        if pos + 9 > n:
            if not partial:
                report.problems.append(f"{where}: {n - pos} stray bytes at the end of the chunk")
            return
        opcode = buf[pos]
        length = _U64.unpack_from(buf, pos + 1)[0]
        end = pos + 9 + length
        if opcode not in _CHUNK_OPCODES:
            report.problems.append(f"{where}: record with opcode 0x{opcode:02x} at offset {base + pos} "
                                   f"cannot be in a chunk; the rest of the chunk was skipped")
            return
        if end > n:
            if not partial:
                report.problems.append(f"{where}: record at offset {base + pos} runs past the chunk's end; "
                                       f"the rest of the chunk was skipped")
            return
        yield opcode, buf[pos + 9:end], base + pos
        pos = end


def _chunk_header(body: memoryview):
    start, end, usize = struct.unpack_from("<QQQ", body, 0)
    crc = struct.unpack_from("<I", body, 24)[0]
    clen = struct.unpack_from("<I", body, 28)[0]
    compression = bytes(body[32:32 + clen]).decode("utf-8", "replace")
    rlen = _U64.unpack_from(body, 32 + clen)[0]
    return crc, compression, usize, rlen, 40 + clen


def _decompress(compression: str, data: memoryview, usize: int) -> bytes:
    """Decompress a chunk's records to at most ``usize`` bytes (the size its header
    declares, already checked against :data:`MAX_RECORD_BYTES`); raises ``ValueError``
    for an unknown compression, garbage, or output of another size."""
    if compression == "zstd":
        import zstandard

        try:
            with zstandard.ZstdDecompressor().stream_reader(io.BytesIO(bytes(data))) as r:
                out = r.read(usize + 1)
        except zstandard.ZstdError as e:
            raise ValueError(f"zstd: {e}") from None
    elif compression == "lz4":
        import lz4.frame

        try:
            out = lz4.frame.LZ4FrameDecompressor().decompress(bytes(data), max_length=usize + 1)
        except RuntimeError as e:
            raise ValueError(f"lz4: {e}") from None
    else:
        raise ValueError(f"unknown compression {compression!r}")
    if len(out) != usize:
        raise ValueError(f"{compression} data decompresses to {'more than ' if len(out) > usize else ''}"
                         f"{min(len(out), usize + 1) - (len(out) > usize)} bytes, the chunk declares {usize}")
    return out


def _open_chunk(body: memoryview, offset: int, report: ReadReport, *, partial: bool = False):
    """``(records, damaged)`` of a chunk; ``damaged`` when its CRC does not match. A chunk
    that cannot be opened (header, size bound, decompression) gives no records and a problem."""
    where = f"chunk at offset {offset}"
    try:
        crc, compression, usize, rlen, hdr = _chunk_header(body)
    except struct.error:
        if not partial:
            report.problems.append(f"{where}: malformed chunk header; chunk skipped")
        return iter(()), False
    data = body[hdr:hdr + rlen]
    if compression == "":
        raw = data
    elif partial:
        report.problems.append(f"{where}: truncated {compression} chunk cannot be salvaged")
        return iter(()), False
    elif usize > MAX_RECORD_BYTES:
        report.problems.append(f"{where}: declares {usize} bytes uncompressed (limit {MAX_RECORD_BYTES}); "
                               f"chunk skipped")
        return iter(()), False
    else:
        try:
            raw = memoryview(_decompress(compression, data, usize))
        except ValueError as e:
            report.problems.append(f"{where}: cannot decompress: {e}; chunk skipped")
            return iter(()), False
    damaged = bool(crc) and not partial and zlib.crc32(raw) != crc
    return _parse_chunk_records(raw, offset + hdr, report, where, partial=partial), damaged


def _top_records(f: BinaryIO, size: int, report: ReadReport) -> Iterator:
    """Yield ``(opcode, body, offset, partial)`` for the top-level records of an open MCAP
    file positioned after its magic, reading one record at a time (memory: one record,
    at most :data:`MAX_RECORD_BYTES`). A cut sets ``report.truncated``; a chunk cut short
    is yielded with ``partial=True`` so that its complete records can be salvaged."""
    pos = len(MCAP_MAGIC)
    while True:
        head = f.read(9)
        if len(head) < 9:
            report.truncated = True
            return
        opcode, length = head[0], _U64.unpack_from(head, 1)[0]
        end = pos + 9 + length
        skip = opcode in _SKIP_OPCODES or opcode > Opcode.DATA_END or opcode == 0
        if not skip and length > MAX_RECORD_BYTES:
            report.problems.append(f"offset {pos}: record (opcode 0x{opcode:02x}) of {length} bytes exceeds the "
                                   f"reader's limit of {MAX_RECORD_BYTES}; skipped")
            skip = True
        if skip:
            if end > size:
                report.truncated = True
                return
            f.seek(end)
            pos = end
            continue
        body = f.read(length)
        if len(body) < length:
            report.truncated = True
            if opcode == Opcode.CHUNK:
                yield opcode, memoryview(body), pos, True
            return
        yield opcode, memoryview(body), pos, False
        pos = end
        if opcode == Opcode.FOOTER:
            if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                report.truncated = True  # the closing magic is cut
            return


def open_mcap(path: str) -> tuple[BinaryIO, int]:
    """``(file positioned after the magic, size in bytes)`` of an MCAP file; raises
    :class:`RecordingError` for a file that cannot be opened or read, is empty, or does
    not start with the MCAP magic."""
    try:
        f = open(path, "rb")
    except OSError as e:
        raise RecordingError(f"{path}: cannot open: {e.strerror}") from e
    try:
        size = os.fstat(f.fileno()).st_size
        magic = f.read(len(MCAP_MAGIC))
    except OSError as e:
        f.close()
        raise RecordingError(f"{path}: cannot read: {e.strerror}") from e
    if size == 0 or magic != MCAP_MAGIC:
        f.close()
        raise RecordingError(f"{path}: empty file (0 bytes): nothing was recorded" if size == 0 else
                             f"{path}: not an MCAP file (starts with {magic!r})")
    return f, size


def iter_raw_messages(path: str | Path, report: ReadReport | None = None) -> Iterator[RawMessage]:
    """Yield every complete message of an MCAP file in file order, lazily.

    The file is read record by record (memory: one chunk, at most
    :data:`MAX_RECORD_BYTES`), never whole. Fills ``report`` (truncation, problems,
    metadata, header library). Raises :class:`RecordingError` if the file is not an MCAP
    file at all.
    """
    path = str(path)
    report = report if report is not None else ReadReport(path)
    f, size = open_mcap(path)
    with f:
        if size == len(MCAP_MAGIC):
            report.truncated = True
            report.problems.append(f"the file holds only the MCAP magic ({size} bytes): it is empty, or was cut "
                                   f"right after it was opened")
        schemas: dict[int, str] = {}
        channels: dict[int, tuple[str, str]] = {}

        def walk(records, damaged=False, chunk_offset=0):
            dropped: dict[str, int] = {}
            for opcode, body, offset in records:
                try:
                    if opcode == Opcode.HEADER:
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
                        channel_id, seq, log_time, publish_time = _MSG_HEAD.unpack_from(body, 0)
                        if channel_id not in channels:
                            report.problems.append(f"offset {offset}: message on unknown channel {channel_id}")
                            continue
                        topic, schema_name = channels[channel_id]
                        if damaged:
                            dropped[topic] = dropped.get(topic, 0) + 1
                            continue
                        yield RawMessage(topic, schema_name, log_time, publish_time, seq,
                                         bytes(body[_MSG_HEAD.size:]))
                except (struct.error, UnicodeDecodeError, ValueError, EOFError, IndexError, McapError) as e:
                    report.problems.append(f"offset {offset}: malformed record (opcode 0x{opcode:02x}): {e}")
            if damaged:
                report.problems.append(
                    f"chunk at offset {chunk_offset}: CRC mismatch; its messages "
                    f"were dropped ({', '.join(f'{t}: {n}' for t, n in dropped.items()) or 'none'}), "
                    f"its schema/channel records kept")

        for opcode, body, offset, partial in _top_records(f, size, report):
            if opcode == Opcode.CHUNK:
                records, damaged = _open_chunk(body, offset, report, partial=partial)
                yield from walk(records, damaged, offset)
            elif opcode != Opcode.FOOTER:
                yield from walk([(opcode, body, offset)])


def _check_format(report: ReadReport) -> None:
    meta = report.metadata.get(META_RECORDING)
    if meta is None:
        if report.truncated and not report.counts:
            why = f" ({report.problems[0]})" if report.problems else ""
            raise RecordingError(f"{report.path}: truncated before any phonedeblur content{why}")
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


def read_session(path: str | Path, *, limits=None, decode: bool = True,
                 require_gyro: bool = True) -> tuple[Session, ReadReport]:
    """Read a recording into a :class:`Session` and a :class:`ReadReport`.

    The messages go through the one ingest (:class:`phonedeblur.ingest.SessionAssembler`),
    the same rules as the live link. Complete, truncated and partly damaged files are
    read; what was skipped is listed in ``report.problems`` and a cut is flagged by
    ``report.truncated``. Unknown topics are counted in ``report.ignored_topics``. Raises
    :class:`RecordingError` for a file that is not MCAP, not a phonedeblur recording,
    lacks a required topic, or has an unsupported major version
    (:class:`UnsupportedVersionError`). ``decode=False``: frames are checked from their
    headers but not decoded (``session.frames`` is empty; ``phonedeblur info``).
    ``require_gyro=False``: a recording without the gyro topic (frames only) is read with an
    empty ``session.gyro`` (``deblur --blind``); by default it is refused, saying so.
    """
    from .ingest import IngestLimits, SessionAssembler

    report = ReadReport(str(path))
    limits = limits or IngestLimits(keep_image_data=decode)
    asm = SessionAssembler(report.path, limits, report)
    seen: set[str] = set()

    def new_metadata():
        for name in [n for n in report.metadata if n not in seen]:
            seen.add(name)
            asm.add_metadata(name, report.metadata[name])

    for m in iter_raw_messages(path, report):
        if len(report.metadata) != len(seen):  # metadata records precede the messages in our files
            new_metadata()
        asm.add(m.topic, m.data, m.log_time_ns, m.schema_name)
    new_metadata()
    try:
        report.bytes_read = os.path.getsize(report.path)
    except OSError:
        pass
    return _finish_read(asm, report, decode, require_gyro)


def _finish_read(asm, report: ReadReport, decode: bool, require_gyro: bool = True) -> tuple[Session, ReadReport]:
    """The end of a read (either way): format check, the assembler's session, the report."""
    _check_format(report)
    session = asm.finish(decode=decode, require_gyro=require_gyro)
    if report.truncated:
        log.warning("%s is truncated: read %d frames and %d gyro samples before the cut",
                    report.path, asm.n_frames, len(session.gyro))
    for p in report.problems:
        log.warning("%s", p)
    report.frames = asm.frames
    report.camera_frames = {name: sub.frames for name, sub in asm.streams.items()}
    report.problem_counts = dict(asm.problems)
    return session, report


__all__ = [
    "CAMERAS_PREFIX", "CAMERA_TOPIC_SUFFIXES", "FILE_TOPICS", "MAX_CAMERAS", "META_CAMERAS", "TOPIC_TRUTH_DEPTH", "camera_topic",
    "cameras_to_metadata", "metadata_to_extrinsics", "split_camera_topic", "topic_class",
    "DEFAULT_CHUNK_SIZE", "ImageHeader", "MAX_IMAGE_PIXELS", "MAX_RECORD_BYTES", "check_image_header",
    "image_header", "FORMAT_NAME", "FORMAT_VERSION", "GYRO_BATCH", "IMU_FRAME_ID", "MCAP_MAGIC",
    "META_DEVICE", "META_RECORDING", "REQUIRED_TOPICS", "RawMessage", "ReadReport", "RecordingWriter",
    "TOPICS", "TOPIC_CAMERA_CALIBRATION", "TOPIC_FRAME_INFO", "TOPIC_GYRO", "TOPIC_GYRO_SAMPLE",
    "TOPIC_IMAGE", "TOPIC_SYNC_CALIBRATION", "TOPIC_TF", "TOPIC_TRUTH_CALIBRATION", "TOPIC_TRUTH_GYRO",
    "TOPIC_TRUTH_LATENT", "VIEW_TOPICS", "batch_to_arrays", "calibration_to_msg", "camera_to_msg",
    "decode_image", "device_to_metadata", "distortion_model_name", "encode_image", "frame_transform",
    "gyro_to_batch", "iter_raw_messages", "jpeg_quality", "metadata_to_device", "msg_to_calibration",
    "msg_to_camera", "open_mcap", "quaternion_from_matrix", "read_session", "write_session"
]
