"""One ingest: a session assembled from time-ordered messages, whatever their source.

A recording read from a file (:func:`phonedeblur.recording.read_session`), a live link
and a replay (:class:`phonedeblur.live.LiveState`) all feed the same
:class:`SessionAssembler` message by message: topic dispatch, the schema check, the image
size check (from the encoded header, before anything is decoded), frame pairing and gyro
clean-up live here once, so a file and a device are held to the same rules.

Rules (``docs/recording-format.md``, "Reading rules"):

* A message whose schema is not the topic's, or that does not decode, is skipped.
* A frame is the pair (``/camera/frame_info``, ``/camera/image``) with the same
  timestamp. Its image header must say JPEG or PNG, at most ``max_image_pixels``, and the
  size that ``frame_info`` and the camera calibration say; otherwise the frame is skipped
  (never decoded). Frames must come in time order; a later part of an older frame, or
  parts that never find their partner (at most ``max_pending_parts`` wait), are dropped.
* Gyro samples must be finite, within ``max_gyro_rate_rad_s`` on every axis, and
  strictly increasing across and within batches: a
  sample not after the last kept one is dropped, and so is a lone sample that jumps
  ahead of its successor (a spike: judged against the samples kept, not against raw
  neighbours), so one bad timestamp costs one sample.
* The first camera calibration wins; the last sync calibration wins.
* Format 1.1: a further camera's topics (``/cameras/<name>/...``) feed that camera's own
  assembler under the same rules (its frames are paired, checked and decoded alike; the
  gyro is the session's); at most ``MAX_CAMERAS`` names, the rest counted as unknown. A
  further camera that cannot be read (a required topic missing, no extrinsics in the
  ``phonedeblur.cameras`` record) is dropped with a problem; the main camera is kept.

Every skip is counted in :attr:`SessionAssembler.problems` (by kind) and described,
naming the topic and time, in ``report.problems`` (at most ``max_listed_problems``
descriptions: a hostile stream cannot grow the list without bound).
"""

from __future__ import annotations

import collections
import json
import logging
import time
from dataclasses import dataclass

import numpy as np

from recorder_protocol import CameraCalibration, FrameInfo

from .errors import PhonedeblurError, RecordingError, ValidationError
from .model import Calibration, CameraModel, CameraStream, DeviceInfo, Frame, GroundTruth, GyroSeries, Session
from .recording import (
    FILE_TOPICS,
    MAX_CAMERAS,
    MAX_IMAGE_PIXELS,
    META_CAMERAS,
    META_DEVICE,
    TOPIC_TRUTH_DEPTH,
    META_RECORDING,
    REQUIRED_TOPICS,
    TOPIC_CAMERA_CALIBRATION,
    TOPIC_FRAME_INFO,
    TOPIC_GYRO,
    TOPIC_IMAGE,
    TOPIC_SYNC_CALIBRATION,
    TOPIC_TRUTH_CALIBRATION,
    TOPIC_TRUTH_GYRO,
    TOPIC_TRUTH_LATENT,
    TOPICS,
    VIEW_TOPICS,
    ImageHeader,
    ReadReport,
    batch_to_arrays,
    check_image_header,
    decode_image,
    jpeg_quality,
    metadata_to_device,
    metadata_to_extrinsics,
    msg_to_calibration,
    msg_to_camera,
    split_camera_topic,
)

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class IngestLimits:
    """Bounds of the assembler (what a file or a device can make it hold).

    Attributes
    ----------
    max_image_pixels : int
        Largest image accepted (from its header; never decoded beyond this).
    keep_images : int or None
        Encoded images kept (the newest); older frames keep their metadata only.
        ``None``: all (reading a file).
    max_pending_parts : int
        Frame halves (a ``frame_info`` or an image) waiting for their partner.
    max_listed_problems : int
        Problem descriptions kept in ``report.problems`` (all are counted).
    keep_image_data : bool
        False: images are checked and their quality read, then their bytes dropped
        (``phonedeblur info``: nothing is decoded).
    keep_truth : bool
        Keep the simulator's ground truth (latent images, truth gyro); the live path
        counts those topics without keeping them.
    max_gyro_rate_rad_s : float
        A gyro sample with an axis beyond this is dropped and counted (assumed bound:
        1000 rad/s, 14× the widest phone gyro range of ±4000 °/s ≈ 70 rad/s; such a value
        is no measurement, and integrating it overflows).
    """

    max_image_pixels: int = MAX_IMAGE_PIXELS
    keep_images: int | None = None
    max_pending_parts: int = 64
    max_listed_problems: int = 200
    keep_image_data: bool = True
    keep_truth: bool = True
    max_gyro_rate_rad_s: float = 1000.0


@dataclass
class FrameRecord:
    """A complete frame as received: its ``FrameInfo``, encoded bytes (``None`` once
    released), what the image header says, and its JPEG quality."""

    info: FrameInfo
    data: bytes | None
    header: ImageHeader
    jpeg_quality: int | None
    arrival_s: float

    @property
    def timestamp_ns(self) -> int:
        return self.info.timestamp_ns

    @property
    def sequence(self) -> int:
        return self.info.sequence

    @property
    def exposure_ns(self) -> int:
        return self.info.exposure_ns

    @property
    def readout_ns(self) -> int:
        return self.info.readout_ns


class _GyroStore:
    """Gyro samples kept strictly increasing, appended batch by batch."""

    def __init__(self):
        self._t: list[np.ndarray] = []
        self._w: list[np.ndarray] = []
        self._cache: GyroSeries | None = None
        self.samples = 0
        self.end_ns: int | None = None

    def add(self, t: np.ndarray, w: np.ndarray, max_rate: float = np.inf) -> tuple[GyroSeries | None, int, int, int]:
        """Append a batch; returns (the samples kept or None, non-finite dropped, beyond
        ``max_rate`` dropped, out of order dropped)."""
        finite = np.all(np.isfinite(w), axis=1)
        bad_value = int((~finite).sum())
        in_range = finite & np.all(np.abs(np.where(np.isfinite(w), w, 0.0)) <= max_rate, axis=1)
        beyond = int((finite & ~in_range).sum())
        t, w = t[in_range], w[in_range]
        keep = np.ones(t.size, bool)
        last = self.end_ns
        if t.size and (last is not None and t[0] <= last or t.size > 1 and np.any(np.diff(t) <= 0)):
            for i in range(t.size):
                ti = int(t[i])
                if last is not None and ti <= last:
                    keep[i] = False
                elif i + 1 < t.size and ti >= int(t[i + 1]) and (last is None or int(t[i + 1]) > last):
                    keep[i] = False      # a spike ahead of its successor, which is itself in order
                else:
                    last = ti
        bad_order = int((~keep).sum())
        t, w = t[keep], w[keep]
        if not t.size:
            return None, bad_value, beyond, bad_order
        self._t.append(t)
        self._w.append(w)
        self._cache = None
        self.samples += int(t.size)
        self.end_ns = int(t[-1])
        return GyroSeries(t, w), bad_value, beyond, bad_order

    def series(self) -> GyroSeries:
        if self._cache is None:
            if len(self._t) > 1:  # compact
                self._t, self._w = [np.concatenate(self._t)], [np.concatenate(self._w)]
            self._cache = (GyroSeries(self._t[0], self._w[0]) if self._t
                           else GyroSeries(np.zeros(0, np.int64), np.zeros((0, 3))))
        return self._cache


def orthonormalised(values, where: str, *, tolerance: float = 0.02) -> tuple[np.ndarray, str | None]:
    """A rotation from 9 row-major numbers: exact ones as they are, ones within
    ``tolerance`` (max |R Rᵀ − I|, e.g. rounded to 4 decimals) snapped to the nearest
    rotation (SVD polar factor) with a note; else :class:`ValidationError`."""
    R = np.asarray(values, np.float64).reshape(3, 3)
    if not np.all(np.isfinite(R)):
        raise ValidationError(f"{where}: R_cam_imu has non-finite values")
    err = float(np.abs(R @ R.T - np.eye(3)).max())
    if err <= 1e-6 and np.linalg.det(R) > 0:
        return R, None
    if err > tolerance or np.linalg.det(R) <= 0:
        raise ValidationError(f"{where}: R_cam_imu is not a rotation (|R Rᵀ − I| = {err:.3g}, "
                              f"det {np.linalg.det(R):.3f}): {R.round(6).tolist()}")
    u, _, vt = np.linalg.svd(R)
    return u @ vt, (f"{where}: R_cam_imu was {err:.1e} from a rotation (rounded?); re-orthonormalised to "
                    f"the nearest rotation")


class SessionAssembler:
    """Builds a session from messages in time order (see the module docstring).

    Parameters
    ----------
    where : str
        Named in problems (a file path, a port).
    limits : IngestLimits
    report : ReadReport, optional
        Filled as messages come (counts, problems); a new one by default.
    """

    def __init__(self, where: str, limits: IngestLimits = IngestLimits(), report: ReadReport | None = None):
        self.where = where
        self.limits = limits
        self.report = report if report is not None else ReadReport(where)
        self.problems: collections.Counter = collections.Counter()
        self.device = DeviceInfo()
        self.metadata: dict = {}
        self.camera_msg: CameraCalibration | None = None
        self.camera: CameraModel | None = None
        self.sync_msg = None
        self.truth_msg = None
        self.frames: list[FrameRecord] = []
        self._info_by_t: dict[int, FrameInfo] = {}
        self._image_by_t: dict[int, tuple[bytes | None, ImageHeader, int | None]] = {}
        self._latent_by_t: dict[int, bytes] = {}
        self.gyro_store = _GyroStore()
        self.truth_gyro_store = _GyroStore()
        self._decoded: collections.OrderedDict = collections.OrderedDict()
        self.decoded_cache = 8
        self._nominal: CameraModel | None = None
        self._refused: collections.deque = collections.deque(maxlen=64)  # times of refused images
        self._depth_by_t: dict[int, bytes] = {}
        self.streams: dict[str, SessionAssembler] = {}   # further cameras (format 1.1), by name
        self.cameras_meta: dict = {}

    # ------------------------------------------------------------------ problems
    def problem(self, kind: str, detail: str) -> None:
        """Count a problem of ``kind`` and keep its description (bounded)."""
        self.problems[kind] += 1
        listed = self.report.problems
        if len(listed) < self.limits.max_listed_problems:
            listed.append(detail)
        elif len(listed) == self.limits.max_listed_problems:
            listed.append(f"... further problems are only counted (see the counts by kind)")
        log.debug("%s", detail)

    # ------------------------------------------------------------------ device
    def set_device(self, meta: dict, where: str) -> None:
        """Device from recording-style metadata (``model``, ``clock_source``, ``r_cam_imu``).
        A rotation off by rounding is re-orthonormalised with a problem noted; one that is
        no rotation at all is replaced by the identity, named as assumed."""
        meta = dict(meta)
        try:
            r = json.loads(meta.get("r_cam_imu", "null"))
            if r is not None:
                R, note = orthonormalised(r, where)
                if note:
                    self.problem("R_cam_imu re-orthonormalised", note)
                meta["r_cam_imu"] = json.dumps(R.ravel().tolist())
        except (ValueError, TypeError) as e:
            self.problem("R_cam_imu unusable", f"{where}: {e}; R_cam_imu assumed to be the identity "
                                               f"(the sync detects the axis mapping)")
            meta.pop("r_cam_imu", None)
            meta["r_cam_imu_assumed"] = "identity"
        self.device = metadata_to_device(meta)

    def add_metadata(self, name: str, meta: dict) -> None:
        """An MCAP metadata record (file sources)."""
        self.report.metadata[name] = dict(meta)
        if name == META_DEVICE:
            self.set_device(meta, f"{self.where}: metadata {META_DEVICE}")
        elif name == META_RECORDING:
            self.metadata = dict(meta)
        elif name == META_CAMERAS:
            self.cameras_meta = dict(meta)

    # ------------------------------------------------------------------ messages
    def add(self, topic: str, data: bytes, log_time_ns: int, schema_name: str | None = None):
        """Take one message. Returns the :class:`GyroSeries` of new (main) gyro samples,
        the index of a frame it completed, or ``None``."""
        split = split_camera_topic(topic)
        if split is not None:
            return self._stream_add(split, topic, data, log_time_ns, schema_name)
        cls = TOPICS.get(topic) or FILE_TOPICS.get(topic)
        if topic in VIEW_TOPICS:  # derived for Foxglove; the data come from the format topics
            self.report.counts[topic] = self.report.counts.get(topic, 0) + 1
            return None
        if cls is None:
            self.report.ignored_topics[topic] = self.report.ignored_topics.get(topic, 0) + 1
            return None
        where = f"{self.where}: {topic} message at log time {log_time_ns} ns"
        if schema_name is not None and schema_name != cls.DESCRIPTOR.full_name:
            self.problem(f"wrong schema on {topic}", f"{where}: schema {schema_name!r}, expected "
                                                     f"{cls.DESCRIPTOR.full_name!r}; skipped")
            return None
        try:
            msg = cls.FromString(data)
        except Exception as e:  # protobuf raises DecodeError and others
            self.problem(f"undecodable {topic}", f"{where}: undecodable ({e}); skipped")
            return None
        self.report.counts[topic] = self.report.counts.get(topic, 0) + 1
        if topic in (TOPIC_TRUTH_GYRO, TOPIC_TRUTH_LATENT, TOPIC_TRUTH_DEPTH) and not self.limits.keep_truth:
            return None
        if topic == TOPIC_GYRO or topic == TOPIC_TRUTH_GYRO:
            return self._gyro(msg, topic, where)
        if topic == TOPIC_FRAME_INFO:
            return self._frame_part(msg.timestamp_ns, info=msg, where=where)
        if topic == TOPIC_IMAGE:
            return self._frame_part(msg.timestamp.ToNanoseconds(), image=msg.data, where=where)
        if topic == TOPIC_TRUTH_LATENT:
            self._latent_by_t[msg.timestamp.ToNanoseconds()] = msg.data
        elif topic == TOPIC_TRUTH_DEPTH:
            self._depth_by_t[msg.timestamp.ToNanoseconds()] = msg.data
        elif topic == TOPIC_CAMERA_CALIBRATION and self.camera_msg is None:
            self._set_camera(msg, where)
        elif topic == TOPIC_SYNC_CALIBRATION:
            self.sync_msg = msg  # the last one wins: later estimates supersede earlier ones
        elif topic == TOPIC_TRUTH_CALIBRATION:
            self.truth_msg = msg
        return None

    def _stream_add(self, split, topic, data, log_time_ns, schema_name):
        """A further camera's message: to its own assembler, under the main camera's topic name
        (so the same rules apply); counted under its own topic. Returns None (the main frame
        index is what callers of :meth:`add` act on)."""
        name, base = split
        sub = self.streams.get(name)
        if sub is None:
            if len(self.streams) >= MAX_CAMERAS:
                self.report.ignored_topics[topic] = self.report.ignored_topics.get(topic, 0) + 1
                return None
            sub = SessionAssembler(f"{self.where} camera {name}", self.limits, ReadReport(self.report.path))
            sub.report.problems = self.report.problems          # one list of problems
            sub.problems = self.problems
            self.streams[name] = sub
        before = sub.report.counts.get(base, 0)
        sub.add(base, data, log_time_ns, schema_name)
        if sub.report.counts.get(base, 0) > before:
            self.report.counts[topic] = self.report.counts.get(topic, 0) + 1
        return None

    def _truth_images(self, by_t: dict, frames, what: str, size, decode: bool, convert=None) -> dict:
        """Truth images stamped like a frame → by the frame's sequence (decoded when ``decode``)."""
        by_ts = {r.timestamp_ns: r.sequence for r in frames}
        out = {}
        for ts, data in by_t.items():
            if ts in by_ts and decode:
                try:
                    img = decode_image(data, f"{self.where}: {what} at t={ts} ns",
                                       max_pixels=self.limits.max_image_pixels, size=size)
                    out[by_ts[ts]] = img if convert is None else convert(img)
                except RecordingError as e:
                    self.problem(f"{what} undecodable", str(e))
        return out

    def _finish_streams(self, decode: bool, truth: bool) -> tuple:
        """The further cameras as :class:`CameraStream` (one that cannot be read is dropped, with a problem)."""
        names = [n.strip() for n in self.cameras_meta.get("names", "").split(",") if n.strip()]
        out = []
        for name in sorted(self.streams):
            sub = self.streams[name]
            try:
                if name not in names:
                    raise RecordingError(f"{self.where}: camera {name!r} is not in the {META_CAMERAS} metadata "
                                         f"(names: {names or 'none'}): its extrinsics are unknown")
                R, t = metadata_to_extrinsics(self.cameras_meta, name)
                s = sub.finish(decode=decode, require_gyro=False)
                latent = s.truth.latent if (truth and s.truth is not None) else {}
                depth = sub._truth_images(sub._depth_by_t, sub.frames, "depth", (s.camera.width, s.camera.height),
                                          decode, _depth_m) if truth else {}
                out.append(CameraStream(name, s.camera, s.calibration, s.frames, R, t, truth_latent=latent,
                                        truth_depth_m=depth))
            except (RecordingError, ValidationError) as e:
                self.problem("camera unreadable", f"{e}; camera {name!r} dropped, the main camera kept")
        return tuple(out)

    def _set_camera(self, msg: CameraCalibration, where: str) -> bool:
        try:
            cam = msg_to_camera(msg)
            if cam.width * cam.height > self.limits.max_image_pixels:
                raise RecordingError(f"camera {cam.width}x{cam.height} exceeds the image limit of "
                                     f"{self.limits.max_image_pixels} pixels")
        except (RecordingError, ValidationError) as e:
            self.problem("bad camera calibration", f"{where}: {e}; skipped")
            return False
        self.camera_msg, self.camera = msg, cam
        return True

    def _gyro(self, msg, topic: str, where: str):
        try:
            t, w = batch_to_arrays(msg, where)
        except RecordingError as e:
            self.problem(f"bad {topic} batch", str(e))
            return None
        store = self.gyro_store if topic == TOPIC_GYRO else self.truth_gyro_store
        kept, bad_value, beyond, bad_order = store.add(t, w, self.limits.max_gyro_rate_rad_s)
        if bad_value:
            self.problem(f"{topic}: non-finite samples", f"{where}: {bad_value} non-finite sample(s) dropped")
        if beyond:
            self.problem(f"{topic}: samples beyond the gyro range",
                         f"{where}: {beyond} sample(s) beyond ±{self.limits.max_gyro_rate_rad_s:g} rad/s dropped "
                         f"(IngestLimits.max_gyro_rate_rad_s)")
        if bad_order:
            self.problem(f"{topic}: samples out of order or repeated",
                         f"{where}: {bad_order} sample(s) out of order or repeated dropped")
        return kept if topic == TOPIC_GYRO else None

    def _frame_part(self, t: int, *, info: FrameInfo | None = None, image: bytes | None = None, where: str):
        if self.frames and t <= self.frames[-1].timestamp_ns:
            self.problem("frame out of order", f"{where}: frame time {t} ns is not after the last complete "
                                               f"frame's; skipped")
            return None
        if info is not None:
            if t in self._refused:
                return None  # its image was refused (counted once, there)
            self._info_by_t[t] = info
        else:
            try:
                head = check_image_header(image, where, max_pixels=self.limits.max_image_pixels)
            except RecordingError as e:
                self.problem("image refused from its header", f"{e}; skipped (with its frame_info)")
                self._info_by_t.pop(t, None)
                self._refused.append(t)
                return None
            q = jpeg_quality(image) if head.format == "jpeg" else None
            self._image_by_t[t] = (image if self.limits.keep_image_data else None, head, q)
        for d in (self._info_by_t, self._image_by_t):
            while len(d) > self.limits.max_pending_parts:
                old = min(d)
                del d[old]
                self.problem("frame with a missing part", f"{self.where}: frame part at t={old} ns never "
                                                          f"found its partner; dropped")
        if t not in self._info_by_t or t not in self._image_by_t:
            return None
        info = self._info_by_t.pop(t)
        data, head, q = self._image_by_t.pop(t)
        fwhere = f"{self.where}: frame {info.sequence} (t={t} ns)"
        if (head.width, head.height) != (info.width, info.height) or (
                self.camera is not None and (head.width, head.height) != (self.camera.width, self.camera.height)):
            cam = f", camera {self.camera.width}x{self.camera.height}" if self.camera is not None else ""
            self.problem("image size disagrees", f"{fwhere}: image is {head.width}x{head.height}, frame_info "
                                                 f"says {info.width}x{info.height}{cam}; skipped")
            return None
        self.frames.append(FrameRecord(info, data, head, q, time.monotonic()))
        keep = self.limits.keep_images
        if keep is not None and len(self.frames) > keep:
            self.frames[-keep - 1].data = None
            self._decoded.pop(len(self.frames) - keep - 1, None)
        # orphans (a lost image or info) must not pile up
        for d in (self._info_by_t, self._image_by_t):
            for old in [k for k in d if k < t]:
                del d[old]
                self.problem("frame with a missing part", f"{self.where}: frame part at t={old} ns without "
                                                          f"its partner; dropped")
        return len(self.frames) - 1

    # ------------------------------------------------------------------ views
    @property
    def n_frames(self) -> int:
        return len(self.frames)

    @property
    def gyro_samples(self) -> int:
        return self.gyro_store.samples

    @property
    def gyro_end_ns(self) -> int | None:
        return self.gyro_store.end_ns

    def gyro(self) -> GyroSeries:
        """All (main) gyro samples so far (gyro clock, IMU frame)."""
        return self.gyro_store.series()

    def nominal_camera(self) -> CameraModel | None:
        """The camera, or (until a calibration message comes, if ever) the device's nominal
        intrinsics from the metadata/hello; their use is noted as a problem once."""
        if self.camera is not None:
            return self.camera
        if self._nominal is None:
            meta = self.metadata
            try:
                cam = msg_to_camera(CameraCalibration(width=int(meta["nominal_width"]),
                                                      height=int(meta["nominal_height"]),
                                                      K=json.loads(meta["nominal_k"])))
            except (KeyError, ValueError, TypeError, RecordingError, ValidationError):
                return None
            if cam.width * cam.height > self.limits.max_image_pixels:
                return None
            self._nominal = cam
        return self._nominal

    def _note_nominal_camera(self) -> None:
        if self.camera is None and self._nominal is not None:
            self.problem("camera from nominal metadata", f"{self.where}: no {TOPIC_CAMERA_CALIBRATION} message; "
                                                         f"using the device's nominal intrinsics from the "
                                                         f"metadata (nominal_k)")

    def calibration(self) -> Calibration:
        """The recorded sync calibration (the last), else the nominal one: the camera's
        focal, the first frame's readout, td 0, no bias."""
        if self.sync_msg is not None:
            try:
                cal = msg_to_calibration(self.sync_msg)
                lim = self.limits.max_gyro_rate_rad_s
                if np.any(np.abs(cal.bias_rad_s) > lim):
                    raise ValidationError(f"bias {cal.bias_rad_s.tolist()} rad/s beyond ±{lim:g} rad/s "
                                          f"(IngestLimits.max_gyro_rate_rad_s)")
                return cal
            except ValidationError as e:
                self.problem("bad sync calibration", f"{self.where}: {TOPIC_SYNC_CALIBRATION}: {e}; using the "
                                                     f"nominal camera")
                self.sync_msg = None
        cam = self.nominal_camera()
        return Calibration(focal_px=cam.focal_px if cam is not None else 1.0,
                           readout_ns=max(int(self.frames[0].readout_ns), 0) if self.frames else 0,
                           source="nominal")

    def frame(self, index: int) -> Frame:
        """Frame ``index`` decoded (cached; :class:`PhonedeblurError` if its image was released)."""
        if index in self._decoded:
            self._decoded.move_to_end(index)
            return self._decoded[index]
        r = self.frames[index]
        where = f"{self.where}: frame {r.sequence} (t={r.timestamp_ns} ns)"
        if r.data is None:
            raise PhonedeblurError(f"{where}: its image is no longer kept (the newest "
                                   f"{self.limits.keep_images} are)")
        img = decode_image(r.data, where, max_pixels=self.limits.max_image_pixels,
                           size=(r.header.width, r.header.height))
        f = Frame(img, r.sequence, r.timestamp_ns, r.exposure_ns, r.readout_ns, r.jpeg_quality)
        self._decoded[index] = f
        if len(self._decoded) > self.decoded_cache:
            self._decoded.popitem(last=False)
        return f

    def _check_camera(self) -> CameraModel:
        cam = self.nominal_camera()
        if cam is None:
            raise RecordingError(f"{self.where}: no {TOPIC_CAMERA_CALIBRATION} message received"
                                 + (" (the file is truncated)" if self.report.truncated else ""))
        bad = [i for i, r in enumerate(self.frames) if (r.header.width, r.header.height) != (cam.width, cam.height)]
        for i in reversed(bad):  # frames that arrived before the camera said its size
            r = self.frames.pop(i)
            self.problem("image size disagrees", f"{self.where}: frame {r.sequence} (t={r.timestamp_ns} ns): image "
                                                 f"is {r.header.width}x{r.header.height}, camera "
                                                 f"{cam.width}x{cam.height}; skipped")
        if bad:
            self._decoded.clear()
        return cam

    def window_session(self, indices, calibration: Calibration | None = None) -> Session:
        """A :class:`Session` of the frames ``indices`` (decoded; those whose size is not
        the camera's are left out) with all gyro so far."""
        cam = self.nominal_camera()
        if cam is None:
            raise PhonedeblurError(f"{self.where}: no {TOPIC_CAMERA_CALIBRATION} message received yet")
        if self.camera is None and not self.problems["camera from nominal metadata"]:
            self._note_nominal_camera()
        frames = tuple(self.frame(i) for i in indices
                       if (self.frames[i].header.width, self.frames[i].header.height) == (cam.width, cam.height))
        return Session(camera=cam, device=self.device, calibration=calibration or self.calibration(),
                       frames=frames, gyro=self.gyro(), metadata=dict(self.metadata))

    def finish(self, *, decode: bool = True, require_gyro: bool = True) -> Session:
        """The whole session (a file's end): checks the required topics, decodes every
        frame (a frame that fails is skipped with a problem) and assembles the ground
        truth. Raises :class:`RecordingError` for a missing required topic.
        ``require_gyro=False``: a recording without the gyro topic (frames only) is read,
        with an empty ``session.gyro``, for the paths that need no gyro (``deblur --blind``)."""
        rep = self.report
        for t in sorted(self._info_by_t):
            self.problem("frame with a missing part", f"{self.where}: frame_info at t={t} ns without image; skipped")
        for t in sorted(self._image_by_t):
            self.problem("frame with a missing part", f"{self.where}: image at t={t} ns without frame_info; skipped")
        self._info_by_t.clear()
        self._image_by_t.clear()
        cam = self.nominal_camera()
        missing = [t for t in REQUIRED_TOPICS if not rep.counts.get(t)
                   and not (t == TOPIC_CAMERA_CALIBRATION and cam is not None)
                   and not (t == TOPIC_GYRO and not require_gyro)]
        if missing:
            cut = " (the file is truncated)" if rep.truncated else ""
            damaged = [p for p in rep.problems if "CRC mismatch" in p or "chunk skipped" in p]
            lost = f"; {len(damaged)} damaged chunk(s) were dropped and may have held it" if damaged else ""
            only_frames = (" — frames only, no gyro: `phonedeblur deblur --blind` (or `--fallback blind`) deblurs "
                           "it without one" if missing == [TOPIC_GYRO] else "")
            raise RecordingError(f"{self.where}: required topic(s) missing: {', '.join(missing)}{cut}{lost}"
                                 f"{only_frames}")
        cam = self._check_camera()
        self._note_nominal_camera()
        frames = []
        if decode:
            for i in range(len(self.frames)):
                try:
                    frames.append(self.frame(i))
                except (RecordingError, ValidationError) as e:
                    self.problem("image undecodable", f"{e}; skipped")
                self._decoded.clear()  # the session holds them; no second copy
        calibration = self.calibration()
        truth = None
        if self.truth_msg is not None:
            try:
                truth_cal = msg_to_calibration(self.truth_msg)
            except ValidationError as e:
                self.problem("bad truth calibration", f"{self.where}: {TOPIC_TRUTH_CALIBRATION}: {e}; ground "
                                                      f"truth dropped")
                truth_cal = None
            if truth_cal is not None:
                by_ts = {r.timestamp_ns: r.sequence for r in self.frames}
                rep.latent_images = sum(ts in by_ts for ts in self._latent_by_t)
                if not decode:
                    by_ts = {}
                latent = {}
                for ts, data in self._latent_by_t.items():
                    if ts in by_ts:
                        try:
                            latent[by_ts[ts]] = decode_image(data, f"{self.where}: latent at t={ts} ns",
                                                             max_pixels=self.limits.max_image_pixels,
                                                             size=(cam.width, cam.height))
                        except RecordingError as e:
                            self.problem("latent image undecodable", str(e))
                truth_gyro = self.truth_gyro_store.series() if self.truth_gyro_store.samples else None
                depth = self._truth_images(self._depth_by_t, self.frames, "depth", (cam.width, cam.height),
                                           decode, _depth_m)
                pivot = None
                if "truth.pivot_m" in self.cameras_meta:
                    try:
                        pivot = np.asarray(json.loads(self.cameras_meta["truth.pivot_m"]), np.float64).reshape(3)
                    except (ValueError, TypeError) as e:
                        self.problem("bad truth pivot", f"{self.where}: {META_CAMERAS} truth.pivot_m: {e}; dropped")
                truth = GroundTruth(calibration=truth_cal, latent=latent, gyro=truth_gyro, depth_m=depth,
                                    pivot_m=pivot)
        cameras = self._finish_streams(decode, truth is not None) if self.streams else ()
        return Session(camera=cam, device=self.device, calibration=calibration, frames=tuple(frames),
                       gyro=self.gyro(), truth=truth, metadata=dict(self.metadata), cameras=cameras)


def _depth_m(img: np.ndarray) -> np.ndarray:
    """A truth depth PNG (uint16 millimetres, 0 unknown) in metres (``nan`` unknown)."""
    mm = np.asarray(img)
    if mm.ndim == 3:
        mm = mm[..., 0]
    return np.where(mm > 0, mm.astype(np.float32) / 1000.0, np.nan).astype(np.float32)


__all__ = ["IngestLimits", "FrameRecord", "SessionAssembler", "orthonormalised"]
