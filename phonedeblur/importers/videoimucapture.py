"""VideoIMUCapture-Android recordings: a video plus ``video_meta.pb3``.

The app (github.com/DavidGillsjo/VideoIMUCapture-Android) writes the video and a
protobuf file of schema ``videoimu.VideoCaptureData`` (its ``protobuf/recording.proto``):
camera info (intrinsics ``[fx, fy, cx, cy, s]`` at ``resolution``, distortion, sensor
orientation, timestamp source), IMU info, IMU samples (``time_ns``, uncalibrated
``gyro`` rad/s, the phone's ``gyro_drift`` estimate) and per-frame metadata (``time_ns``
= SENSOR_TIMESTAMP, exposure, ``frame_readout_ns`` = ROLLING_SHUTTER_SKEW). Newer app
versions write a stream of length-delimited ``MessageWrapper`` messages instead; both are
read. The schema is declared below with protobuf descriptors (field numbers from the
app's ``recording.proto``), so no generated code is needed.

Conversions:

* Frames: the sensor reads out along its own rows; Android rotates the picture by
  ``sensor_orientation`` (clockwise) to be upright. A portrait video of a 90° sensor is
  therefore rotated back counter-clockwise so that the readout runs top to bottom along
  rows, as our rolling-shutter model assumes (``rotate="auto"``; ``"none"`` keeps the
  stored orientation, and then the readout runs along columns — our model cannot use it).
* ``R_cam_imu``: Android's device frame (x right, y up, z out of the screen in the
  natural portrait orientation) to the upright rear camera is ``diag(1, -1, -1)``; the
  rotation back to the sensor orientation is applied after it.
* Bias: the median of the recorder's ``gyro_drift`` (Android's uncalibrated gyroscope
  reports ``rate + drift`` and the drift estimate; our bias is what to subtract).
* Video ↔ metadata: the video may hold more frames than the metadata. A re-encode to a
  constant frame rate fills a picture the phone's encoder lost by repeating its
  predecessor; repeated frames (no image motion at all) are found, and by default
  (``repeats="lost"``) each stands in for a lost picture: it is dropped together with its
  record, and video and records are offset by a constant (the extra frames sit at the
  ends), chosen as the offset whose frame-to-frame image motion the gyro explains best
  (:func:`choose_video_offset`). ``repeats="extra"`` treats the repeats as inserted frames
  instead (drop them, map the rest one to one); ``video_offset`` fixes
  ``video index = record + offset``.

  Measured on the sevivi sample (635 video frames, 633 records at a regular 33.32 ms, so
  no record is missing; repeats at video frames 2 and 103): with the "extra" mapping the
  coarse gyro-camera offset jumps by one frame period across frame 103 (td −1.8 ms on
  records 0–59, +27 ms on 110–199, +38 ms on 520–632), which one clock (REALTIME) cannot
  do; with ``video index = record + 1`` throughout it is −1.8, −6.1 and +5.1 ms, and the
  gyro explains the image motion best at that offset (see docs/importers.md).
"""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory, timestamp_pb2
from google.protobuf.message import DecodeError

from ..errors import ImportFormatError
from ..model import Calibration, CameraModel, DeviceInfo
from ._common import (
    FrameSpec,
    Imported,
    base_metadata,
    focal_check,
    format_axis_map,
    frames_from_specs,
    iter_video,
    make_gyro,
    mark,
    repeated_video_frames,
    rotate_camera,
    rotation_camera_frame,
    video_images,
    video_info,
    warn,
)

log = logging.getLogger(__name__)

META_NAMES = ("video_meta.pb3",)
#: Android device frame → upright rear-camera frame (OpenCV axes).
R_UPRIGHT_DEVICE = np.diag([1.0, -1.0, -1.0])
#: sensor_orientation (degrees clockwise to upright) → rotation of the upright image back.
UNDO_SENSOR_ORIENTATION = {0: "none", 90: "ccw", 180: "180", 270: "cw"}

_F = descriptor_pb2.FieldDescriptorProto
_TIMESTAMP_SOURCE = {0: "UNKNOWN", 1: "REALTIME"}
_FOCUS_CALIBRATION = {0: "UNCALIBRATED", 1: "APPROXIMATE", 2: "CALIBRATED"}


def _schema():
    """Message classes ``(VideoCaptureData, MessageWrapper)`` of the app's recording.proto."""
    fd = descriptor_pb2.FileDescriptorProto(name="phonedeblur_import/videoimu_recording.proto",
                                            package="videoimu", syntax="proto3",
                                            dependency=["google/protobuf/timestamp.proto"])

    def msg(name, fields, nested=()):
        m = descriptor_pb2.DescriptorProto(name=name)
        for fname, num, ftype, label, tname in fields:
            f = m.field.add(name=fname, number=num, type=ftype, label=label)
            if tname:
                f.type_name = tname
        for n in nested:
            m.nested_type.add().CopyFrom(n)
        return m

    O, R = _F.LABEL_OPTIONAL, _F.LABEL_REPEATED
    FL, I64, I32, B, S, M = _F.TYPE_FLOAT, _F.TYPE_INT64, _F.TYPE_INT32, _F.TYPE_BOOL, _F.TYPE_STRING, _F.TYPE_MESSAGE
    size = msg("Size", [("width", 1, I32, O, None), ("height", 2, I32, O, None)])
    camera = msg("CameraInfo", [
        ("intrinsic_params", 1, FL, R, None), ("distortion_params", 2, FL, R, None),
        ("optical_image_stabilization", 3, B, O, None), ("video_stabilization", 4, B, O, None),
        ("focus_calibration", 5, I32, O, None), ("timestamp_source", 6, I32, O, None),
        ("lens_pose_reference", 7, I32, O, None), ("lens_pose_rotation", 8, FL, R, None),
        ("lens_pose_translation", 9, FL, R, None), ("distortion_correction", 10, B, O, None),
        ("resolution", 11, M, O, ".videoimu.CameraInfo.Size"),
        ("pre_correction_active_array_size", 12, M, O, ".videoimu.CameraInfo.Size"),
        ("original_intrinsic_params", 13, FL, R, None), ("sensor_orientation", 14, I32, O, None)], [size])
    frame_time = msg("VideoFrameToTimestamp", [("time_us", 1, I64, O, None), ("frame_nbr", 2, I64, O, None)])
    ois = msg("OISSample", [("time_ns", 1, I64, O, None), ("x_shift", 2, FL, O, None), ("y_shift", 3, FL, O, None)])
    frame = msg("VideoFrameMetaData", [
        ("time_ns", 1, I64, O, None), ("frame_number", 2, I64, O, None), ("exposure_time_ns", 3, I64, O, None),
        ("frame_duration_ns", 4, I64, O, None), ("frame_readout_ns", 5, I64, O, None), ("iso", 6, I32, O, None),
        ("focal_length_mm", 7, FL, O, None), ("est_focal_length_pix", 8, FL, O, None),
        ("focus_distance_diopters", 9, FL, O, None),
        ("OIS_samples", 10, M, R, ".videoimu.VideoFrameMetaData.OISSample"), ("focus_locked", 11, B, O, None)], [ois])
    imu_info = msg("IMUInfo", [("gyro_info", 1, S, O, None), ("gyro_resolution", 2, FL, O, None),
                               ("accel_info", 3, S, O, None), ("accel_resolution", 4, FL, O, None),
                               ("sample_frequency", 5, FL, O, None), ("placement", 6, FL, R, None)])
    imu = msg("IMUData", [("time_ns", 1, I64, O, None), ("gyro", 2, FL, R, None), ("gyro_drift", 3, FL, R, None),
                          ("accel", 4, FL, R, None), ("accel_bias", 5, FL, R, None),
                          ("gyro_accuracy", 6, I32, O, None), ("accel_accuracy", 7, I32, O, None)])
    capture = msg("VideoCaptureData", [
        ("time", 1, M, O, ".google.protobuf.Timestamp"), ("camera_meta", 2, M, O, ".videoimu.CameraInfo"),
        ("imu_meta", 3, M, O, ".videoimu.IMUInfo"), ("imu", 4, M, R, ".videoimu.IMUData"),
        ("video_meta", 5, M, R, ".videoimu.VideoFrameMetaData")])
    wrapper = msg("MessageWrapper", [
        ("camera_meta", 1, M, O, ".videoimu.CameraInfo"), ("imu_data", 2, M, O, ".videoimu.IMUData"),
        ("imu_meta", 3, M, O, ".videoimu.IMUInfo"), ("frame_meta", 4, M, O, ".videoimu.VideoFrameMetaData"),
        ("frame_time", 5, M, O, ".videoimu.VideoFrameToTimestamp")])
    wrapper.oneof_decl.add(name="msg")
    for f in wrapper.field:
        f.oneof_index = 0
    for m in (camera, frame_time, frame, imu_info, imu, capture, wrapper):
        fd.message_type.add().CopyFrom(m)
    pool = descriptor_pool.DescriptorPool()
    ts = descriptor_pb2.FileDescriptorProto()
    timestamp_pb2.DESCRIPTOR.CopyToProto(ts)
    pool.Add(ts)
    pool.Add(fd)
    get = message_factory.GetMessageClass
    return (get(pool.FindMessageTypeByName("videoimu.VideoCaptureData")),
            get(pool.FindMessageTypeByName("videoimu.MessageWrapper")))


VideoCaptureData, MessageWrapper = _schema()


def _read_varint(data: bytes, pos: int) -> tuple[int, int]:
    shift = value = 0
    while True:
        if pos >= len(data):
            raise ImportFormatError("length prefix runs past the end of the file")
        b = data[pos]
        pos += 1
        value |= (b & 0x7F) << shift
        if not b & 0x80:
            return value, pos
        shift += 7
        if shift > 63:
            raise ImportFormatError("length prefix is longer than 10 bytes")


def read_metadata(path: str | Path):
    """Parse ``video_meta.pb3`` (one ``VideoCaptureData`` or a delimited ``MessageWrapper``
    stream) into a ``VideoCaptureData`` message."""
    path = Path(path)
    data = path.read_bytes()
    if not data:
        raise ImportFormatError(f"{path}: empty file")
    try:
        whole = VideoCaptureData.FromString(data)
        if len(whole.video_meta) or len(whole.imu):
            return whole
        whole_err = "no frame or IMU records"
    except DecodeError as e:
        whole_err = str(e)
    out = VideoCaptureData()
    pos, n = 0, 0
    try:
        while pos < len(data):
            start = pos
            length, pos = _read_varint(data, pos)
            if pos + length > len(data):
                raise ImportFormatError(f"message {n} at byte {start} claims {length} bytes; "
                                        f"only {len(data) - pos} remain")
            w = MessageWrapper.FromString(data[pos:pos + length])
            pos += length
            n += 1
            kind = w.WhichOneof("msg")
            if kind == "camera_meta":
                out.camera_meta.CopyFrom(w.camera_meta)
            elif kind == "imu_meta":
                out.imu_meta.CopyFrom(w.imu_meta)
            elif kind == "imu_data":
                out.imu.add().CopyFrom(w.imu_data)
            elif kind == "frame_meta":
                out.video_meta.add().CopyFrom(w.frame_meta)
    except (ImportFormatError, DecodeError) as e:
        raise ImportFormatError(
            f"{path}: not VideoIMUCapture metadata: as one VideoCaptureData: {whole_err}; as a "
            f"delimited MessageWrapper stream: {e}") from None
    if not (len(out.video_meta) and len(out.imu)):
        raise ImportFormatError(f"{path}: no frame or IMU records (as VideoCaptureData: {whole_err})")
    return out


def find_files(src: str | Path, video: str | None = None) -> tuple[Path, Path]:
    """``(video, metadata)`` of a recording folder (or of the metadata file itself)."""
    src = Path(src)
    root = src.parent if src.is_file() else src
    meta = src if src.is_file() and src.suffix == ".pb3" else next(
        (root / n for n in META_NAMES if (root / n).is_file()), None)
    if meta is None:
        pb3 = sorted(root.glob("*.pb3"))
        if len(pb3) != 1:
            raise ImportFormatError(f"{root}: expected one VideoIMUCapture metadata file (*.pb3), found {len(pb3)}")
        meta = pb3[0]
    if video:
        v = Path(video) if Path(video).is_absolute() else root / video
    elif src.is_file() and src.suffix.lower() in (".mp4", ".mov"):
        v = src
    else:
        vids = sorted(p for p in root.iterdir() if p.suffix.lower() in (".mp4", ".mov"))
        if len(vids) != 1:
            raise ImportFormatError(f"{root}: expected one video (*.mp4), found {len(vids)}: pass video=NAME")
        v = vids[0]
    if not v.is_file():
        raise ImportFormatError(f"{v}: video not found")
    return v, meta


def video_flows(path: Path) -> np.ndarray:
    """Median corner displacement ``(du, dv)`` (px of the stored video) from each frame to the next.

    (N-1, 2) float64 for N frames; NaN where fewer than 10 corners track forward and back
    to within 1 px (a blurred or featureless pair). Lucas–Kanade on a half-size grey image,
    as :func:`~phonedeblur.importers._common.repeated_video_frames`, scaled to full size.
    """
    out = []
    prev = None
    for _, g in iter_video(path, gray_small=2):
        if prev is not None:
            v = np.array([np.nan, np.nan])
            p = cv2.goodFeaturesToTrack(prev, 300, 0.01, 8)
            if p is not None and len(p) >= 10:
                q, st, _ = cv2.calcOpticalFlowPyrLK(prev, g, p, None, winSize=(21, 21), maxLevel=4)
                r, st2, _ = cv2.calcOpticalFlowPyrLK(g, prev, q, None, winSize=(21, 21), maxLevel=4)
                ok = (st[:, 0] == 1) & (st2[:, 0] == 1) & (np.linalg.norm((r - p)[:, 0], axis=1) < 1.0)
                if ok.sum() >= 10:
                    v = 2.0 * np.median((q - p)[ok, 0], axis=0)
            out.append(v)
        prev = g
    return np.array(out).reshape(-1, 2)


def choose_video_offset(flows: np.ndarray, repeats: set, record_mid_ns: np.ndarray, gyro_t_ns: np.ndarray,
                        gyro_w: np.ndarray, candidates) -> tuple[int, dict]:
    """The offset ``c`` (``video index = record + c``) whose image motion the gyro explains best.

    For each candidate, the median flow of every consecutive video pair that maps to two
    records (neither frame a repeat) is regressed on the gyro rotation vector between the
    two records' mid-exposure times (trapezoid integral of the rate, IMU frame) with a
    free 3x2 gain matrix and an intercept, so no axis mapping or focal is assumed; the
    score is the mean R² of the two image axes. A wrong offset pairs each image motion
    with the rotation of a neighbouring frame interval and explains less.

    Returns ``(best c, {c: R²})``.
    """
    t = np.asarray(gyro_t_ns, dtype=np.float64)
    w = np.asarray(gyro_w, dtype=np.float64)
    cum = np.vstack([np.zeros((1, 3)), np.cumsum(0.5 * (w[1:] + w[:-1]) * (np.diff(t) * 1e-9)[:, None], axis=0)])
    Om = np.stack([np.interp(record_mid_ns, t, cum[:, k]) for k in range(3)], 1)
    n_m = len(record_mid_ns)
    scores = {}
    for c in candidates:
        X, Y = [], []
        for v in range(flows.shape[0]):
            r0, r1 = v - c, v + 1 - c
            if (0 <= r0 and r1 < n_m and v not in repeats and v + 1 not in repeats
                    and np.all(np.isfinite(flows[v]))):
                X.append(Om[r1] - Om[r0])
                Y.append(flows[v])
        if len(X) < 10:
            scores[c] = float("nan")
            continue
        X, Y = np.array(X), np.array(Y)
        A = np.hstack([X, np.ones((len(X), 1))])
        sol, *_ = np.linalg.lstsq(A, Y, rcond=None)
        res = Y - A @ sol
        r2 = 1.0 - (res ** 2).sum(0) / np.maximum(((Y - Y.mean(0)) ** 2).sum(0), 1e-12)
        scores[c] = float(np.mean(r2))
    finite = {c: v for c, v in scores.items() if np.isfinite(v)}
    if not finite:
        raise ImportFormatError("cannot choose the video/metadata offset: too few frame pairs with tracked "
                                "motion; pass video_offset")
    return max(finite, key=finite.get), scores


def detect(path: str | Path) -> bool:
    p = Path(path)
    if p.is_file():
        return p.suffix == ".pb3"
    return p.is_dir() and any(p.glob("*.pb3")) and any(q.suffix.lower() == ".mp4" for q in p.iterdir())


def load(src: str | Path, *, video: str | None = None, video_offset: int | None = None,
         rotate: str = "auto", td_ms: float = 0.0, repeats: str = "lost") -> Imported:
    """Import a VideoIMUCapture recording (see the module docstring).

    Parameters
    ----------
    src : folder with the video and ``video_meta.pb3`` (or either file)
    video : video file name in the folder, if there are several
    video_offset : int or None
        ``video index = metadata record index + video_offset``; ``None``: equal counts map
        one to one, more video frames are matched as ``repeats`` says.
    repeats : {"lost", "extra"}
        With more video frames than records: ``"lost"`` (default) — each repeated
        picture stands in for one the encoder lost and is dropped with its record, and
        the constant offset is chosen by :func:`choose_video_offset` (or is
        ``video_offset``); ``"extra"`` — the repeats are inserted frames, dropped, and the
        rest map one to one.
    rotate : {"auto", "none", "cw", "ccw", "180"}
        Image rotation; ``auto`` undoes the sensor orientation of a portrait video.
    td_ms : float
        Assumed clock offset (REALTIME: camera and IMU on one clock, so 0).
    """
    video_path, meta_path = find_files(src, video)
    cap = read_metadata(meta_path)
    cam = cap.camera_meta
    meta = base_metadata("videoimucapture", Path(src), **{
        "import.video": video_path.name, "import.metadata_file": meta_path.name,
        "import.capture_time": cap.time.ToJsonString() if cap.HasField("time") else "unknown",
        "import.gyro_sensor": cap.imu_meta.gyro_info or "unknown",
        "import.imu_sample_frequency_hz": f"{cap.imu_meta.sample_frequency:g}",
        "import.optical_image_stabilization": str(cam.optical_image_stabilization),
        "import.video_stabilization": str(cam.video_stabilization),
        "import.sensor_orientation_deg": str(cam.sensor_orientation),
    })
    if cam.optical_image_stabilization or cam.video_stabilization:
        log.warning("%s: OIS/DVS was on during capture: the intrinsics change from frame to frame", meta_path)

    # --- video ↔ metadata records
    records = sorted(cap.video_meta, key=lambda r: r.time_ns)
    info = video_info(video_path)
    n_v, n_m = info["count"], len(records)
    if n_v == 0:
        raise ImportFormatError(f"{video_path}: no frames could be decoded")
    if repeats not in ("lost", "extra"):
        raise ImportFormatError(f"repeats={repeats!r}: one of lost, extra")
    if video_offset is not None and not (n_v > n_m and repeats == "lost"):
        vidx = [k + video_offset for k in range(n_m)]
        keep = [k for k in range(n_m) if 0 <= vidx[k] < n_v]
        mapping = f"given: video index = record + {video_offset}"
    elif n_v == n_m:
        vidx, keep, mapping = list(range(n_m)), list(range(n_m)), "measured: one to one (equal counts)"
    elif n_v > n_m and repeats == "extra":
        rep = set(repeated_video_frames(video_path, n_v - n_m))
        vidx = [v for v in range(n_v) if v not in rep]
        keep = list(range(n_m))
        mapping = (f"measured: the video has {n_v} frames, the metadata {n_m}; video frames "
                   f"{sorted(rep)} repeat their predecessor (no image motion) and were dropped as inserted frames, "
                   f"the rest map one to one")
    elif n_v > n_m:
        flows = video_flows(video_path)
        moved = np.linalg.norm(flows, axis=1)
        rep = {int(k) + 1 for k in np.flatnonzero(moved < 0.05)}   # NaN (undecided) is never a repeat
        t_imu = np.array([x.time_ns for x in cap.imu], dtype=np.float64)
        order_imu = np.argsort(t_imu, kind="stable")
        w_imu = np.array([list(x.gyro[:3]) for x in cap.imu], dtype=np.float64)[order_imu]
        mid = np.array([r.time_ns + 0.5 * r.exposure_time_ns + 0.5 * max(r.frame_readout_ns, 0) for r in records],
                       dtype=np.float64)
        if video_offset is not None:
            c, scores, how = int(video_offset), {}, "given"
        else:
            c, scores = choose_video_offset(flows, rep, mid, t_imu[order_imu], w_imu, range(0, n_v - n_m + 1))
            how = "measured"
        pairs = [(k, k + c) for k in range(n_m) if 0 <= k + c < n_v and (k + c) not in rep]
        keep = [k for k, _ in pairs]
        vidx = [0] * n_m
        for k, v in pairs:
            vidx[k] = v
        lost = sorted(v - c for v in rep if 0 <= v - c < n_m)
        mapping = (f"{how}: the video has {n_v} frames, the metadata {n_m}; video frames {sorted(rep)} repeat their "
                   f"predecessor (no image motion): pictures the encoder lost, dropped with records {lost}; "
                   f"video index = record + {c}"
                   + (" (the offset whose image motion the gyro explains best, R² by offset: "
                      + ", ".join(f"+{k} {v:.3f}" for k, v in scores.items()) + ")" if scores else ""))
        log.info("%s: %s", video_path, mapping)
    else:
        raise ImportFormatError(f"{video_path}: {n_v} video frames but {meta_path.name} has {n_m} frame records: "
                                f"pass video_offset to map them")
    dropped_records = n_m - len(keep)

    # --- orientation and camera
    W, H = info["width"], info["height"]
    so = int(cam.sensor_orientation) % 360
    if rotate == "auto":
        rotation = UNDO_SENSOR_ORIENTATION.get(so, "none") if (H > W and so in (90, 270)) else "none"
    else:
        rotation = rotate
    if rotation not in ("none", "cw", "ccw", "180"):
        raise ImportFormatError(f"rotate={rotate!r}: one of auto, none, cw, ccw, 180")
    p = list(cam.intrinsic_params)
    res = (cam.resolution.width, cam.resolution.height)
    if len(p) >= 4 and p[0] > 0 and p[1] > 0:
        fx, fy, cx, cy = p[:4]
        if res == (W, H) or res == (0, 0):
            stored = CameraModel(K=[[fx, 0, cx], [0, fy, cy], [0, 0, 1]], width=W, height=H)
            camera = rotate_camera(stored, rotation)
            where = "stored-video"
        elif res == (H, W) and rotation in ("cw", "ccw"):
            camera = CameraModel(K=[[fx, 0, cx], [0, fy, cy], [0, 0, 1]], width=H, height=W)
            where = "sensor"
        else:
            raise ImportFormatError(f"{meta_path}: camera_meta.resolution {res[0]}x{res[1]} does not match the "
                                    f"video {W}x{H}")
        d = list(cam.distortion_params)
        if any(d):
            k = (d + [0.0] * 5)[:5]  # recorder order: k1, k2, k3 radial, k4, k5 tangential
            dist = np.array([k[0], k[1], k[3], k[4], k[2]])
            if rotation != "none" and (k[3] or k[4]):
                log.warning("%s: tangential distortion is not rotated with the image; dropped", meta_path)
                dist[2:4] = 0
            camera = CameraModel(K=camera.K, width=camera.width, height=camera.height, distortion=dist)
            mark(meta, "distortion", "recorder", f"camera_meta.distortion_params {np.round(d, 6).tolist()} "
                                                 f"(LENS_DISTORTION) as OpenCV {np.round(dist, 6).tolist()}")
        else:
            mark(meta, "distortion", "assumed", "none (camera_meta.distortion_params absent or zero)")
        mark(meta, "focal_px", "recorder", f"camera_meta.intrinsic_params (LENS_INTRINSIC_CALIBRATION scaled "
                                           f"to {res[0]}x{res[1]}, focus_calibration "
                                           f"{_FOCUS_CALIBRATION.get(cam.focus_calibration, cam.focus_calibration)}), "
                                           f"in {where} orientation, rotated '{rotation}'")
        op = list(cam.original_intrinsic_params)
        arr = (cam.pre_correction_active_array_size.width, cam.pre_correction_active_array_size.height)
        problems = focal_check(camera.focal_px, camera.width, camera.height,
                               reference_focal_px=0.5 * (op[0] + op[1]) if len(op) >= 2 and op[0] > 0 else None,
                               reference_size=arr if min(arr) > 0 else None)
        for w in problems:
            log.warning("%s: %s", meta_path, w)
            warn(meta, "focal_px", w)
        focal_measured = True
    else:
        f0 = float(np.median([r.est_focal_length_pix for r in records])) if records else 0.0
        if f0 <= 0:
            f0 = float(max(W, H))
        camera = rotate_camera(CameraModel.from_focal(f0, W, H), rotation)
        mark(meta, "focal_px", "assumed", f"{f0:g} px (no intrinsics in the metadata)")
        mark(meta, "distortion", "assumed", "none (no intrinsics in the metadata)")
        focal_measured = False
    R = rotation_camera_frame(rotation) @ R_UPRIGHT_DEVICE

    # --- frames
    specs = []
    for k in keep:
        r = records[k]
        if r.exposure_time_ns <= 0:
            raise ImportFormatError(f"{meta_path}: frame record {k} (frame_number {r.frame_number}): "
                                    f"exposure_time_ns {r.exposure_time_ns}")
        specs.append(FrameSpec(sequence=int(r.frame_number), timestamp_ns=int(r.time_ns),
                               exposure_ns=int(r.exposure_time_ns), readout_ns=int(max(r.frame_readout_ns, 0)),
                               source_index=vidx[k]))
    frames = frames_from_specs(specs)
    readouts = [s.readout_ns for s in frames]
    readout_ns = int(np.median(readouts))

    # --- gyro
    t, w, drift = [], [], []
    for i, s in enumerate(cap.imu):
        if len(s.gyro) < 3:
            raise ImportFormatError(f"{meta_path}: imu record {i} (time_ns {s.time_ns}) has {len(s.gyro)} gyro values")
        t.append(int(s.time_ns))
        w.append(list(s.gyro[:3]))
        if len(s.gyro_drift) >= 3:
            drift.append(list(s.gyro_drift[:3]))
    order = np.argsort(np.array(t), kind="stable")
    gyro = make_gyro(np.array(t)[order], np.array(w)[order], f"{meta_path}: imu", meta=meta)
    bias = np.median(np.array(drift), axis=0) if len(drift) == len(t) and drift else np.zeros(3)

    clock = _TIMESTAMP_SOURCE.get(cam.timestamp_source, str(cam.timestamp_source))
    device = DeviceInfo(model=f"VideoIMUCapture-Android ({cap.imu_meta.gyro_info.split(',')[0].strip('{') or 'unknown IMU'})",
                        R_cam_imu=R, clock_source=clock)
    calibration = Calibration(td_ns=int(round(td_ms * 1e6)), focal_px=camera.focal_px, readout_ns=readout_ns,
                              bias_rad_s=bias, source="recorder" if focal_measured else "assumed")
    meta.update({
        "provenance.timestamps": "recorder: video_meta.time_ns (SENSOR_TIMESTAMP: start of exposure of the top row)",
        "provenance.frame_mapping": mapping + (f"; {dropped_records} records without a video frame skipped"
                                               if dropped_records else ""),
        "provenance.exposure": "recorder: video_meta.exposure_time_ns",
        "provenance.readout": f"recorder: video_meta.frame_readout_ns (ROLLING_SHUTTER_SKEW), median "
                              f"{readout_ns / 1e6:.3f} ms",
        "provenance.readout_direction": f"assumed: along sensor rows, top to bottom after rotating the video "
                                        f"'{rotation}' (sensor_orientation {so} deg)",
        "provenance.td": f"assumed: {td_ms} ms (timestamp_source {clock})",
        "provenance.bias": ("recorder: median of imu.gyro_drift (the phone's drift estimate)" if drift
                            else "assumed: 0 (no gyro_drift in the metadata)"),
        "provenance.R_cam_imu": f"assumed: Android device axes, rear camera, then the image rotation: "
                                f"{format_axis_map(R)}",
        "provenance.gyro": "recorder: imu.gyro (uncalibrated rate, rad/s, IMU clock)",
    })
    return Imported(camera=camera, device=device, calibration=calibration, gyro=gyro, frames=frames,
                    images=video_images(video_path, rotation), metadata=meta)


__all__ = [
    "META_NAMES", "R_UPRIGHT_DEVICE", "UNDO_SENSOR_ORIENTATION", "choose_video_offset", "detect",
    "find_files", "load", "read_metadata", "video_flows"
]
